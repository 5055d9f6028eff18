//! The zenoh front of a [`Service`]: one queryable per operation, a
//! liveliness token for discovery, and a janitor thread expiring idle
//! sessions.
//!
//! Requests are answered in the queryable's callback, on zenoh's receiving
//! thread. A handoff to dispatcher threads was measured first: it added a
//! thread wake-up per request and raised the loopback round trip of a spec
//! query from ~190 us to ~330 us on 2 cores. The step itself fans out to the
//! rayon pool, so the receiving thread only waits while the cores work.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use ccqd_schemas::wire::keys::{self, EnvOp};
use ccqd_schemas::wire::net::{self, Handler, NetConfig, NetError};
use zenoh::liveliness::LivelinessToken;
use zenoh::query::Queryable;
use zenoh::{Session, Wait};

use crate::service::Service;
use crate::Error;

/// A running env server. Dropping it (or [`Server::stop`]) shuts it down.
pub struct Server {
    service: Arc<Service>,
    session: Session,
    stop: Arc<AtomicBool>,
    janitor: Option<JoinHandle<()>>,
    _queryables: Vec<Queryable<()>>,
    _token: LivelinessToken,
}

fn zerr(e: impl std::fmt::Display) -> Error {
    Error::Net(NetError::Zenoh(e.to_string()))
}

impl Server {
    /// Opens a zenoh session and serves `service` on it.
    pub fn start(service: Service, net: &NetConfig) -> Result<Server, Error> {
        Self::start_wrapped(service, net, |h| h)
    }

    /// As [`Server::start`], answering through `wrap(handler)`: a layer
    /// around the service (the fault-injecting test server uses it).
    pub fn start_wrapped(
        service: Service,
        net: &NetConfig,
        wrap: impl FnOnce(Handler<EnvOp>) -> Handler<EnvOp>,
    ) -> Result<Server, Error> {
        let id = service.config().server_id.clone();
        if !keys::valid_server_id(&id) {
            return Err(Error::Config(format!(
                "server id {id:?} must be letters, digits, '-', '_' or '.' (at most 128)"
            )));
        }
        // Requests a little over the limit still get a typed `too_large`
        // from the service; far larger ones are dropped by the transport
        // before they are reassembled, so they cannot exhaust memory.
        let session = net.open_bounded(transport_limit(service.config().max_request_bytes))?;
        let service = Arc::new(service);
        let svc = service.clone();
        let queryables = net::declare_service(
            &session,
            EnvOp::ALL.map(|op| (op, keys::env_op(&id, op))),
            &[EnvOp::Rollout],
            wrap(Arc::new(move |op, bytes: &[u8]| svc.handle(op, bytes))),
        )?;
        let stop = Arc::new(AtomicBool::new(false));
        let janitor = {
            let (service, stop) = (service.clone(), stop.clone());
            std::thread::Builder::new()
                .name("env-janitor".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        std::thread::sleep(Duration::from_millis(250));
                        service.expire_idle();
                        service.free_idle_pools();
                    }
                })
                .map_err(|e| Error::Config(format!("cannot spawn janitor: {e}")))?
        };
        // Declared last: once visible, every operation already answers.
        let token = session
            .liveliness()
            .declare_token(keys::env_alive(&id))
            .wait()
            .map_err(zerr)?;
        tracing::info!(server_id = %id, tasks = service.tasks().len(), "env server ready");
        Ok(Server {
            service,
            session,
            stop,
            janitor: Some(janitor),
            _queryables: queryables,
            _token: token,
        })
    }

    pub fn service(&self) -> &Service {
        &self.service
    }

    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Blocks for as long as the server runs (until the process is stopped).
    pub fn wait(&self) {
        if let Some(j) = &self.janitor {
            while !j.is_finished() {
                std::thread::sleep(Duration::from_millis(500));
            }
        }
    }

    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(j) = self.janitor.take() {
            let _ = j.join();
        }
        let _ = self.session.close().wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if self.janitor.is_some() {
            self.shutdown();
        }
    }
}

/// The largest message the server's transport reassembles: the request
/// limit plus room for a request's envelope and for `too_large` replies to
/// requests just over it.
pub fn transport_limit(max_request_bytes: usize) -> usize {
    max_request_bytes.saturating_add(1 << 20)
}
