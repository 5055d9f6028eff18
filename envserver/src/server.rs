//! The zenoh front of a [`Service`]: one queryable per operation, a few
//! dispatcher threads pulling queries, a liveliness token for discovery and
//! a janitor thread expiring idle sessions.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use ccqd_schemas::keys::{self, EnvOp};
use ccqd_schemas::net::{NetConfig, NetError};
use zenoh::{Session, Wait};

use crate::service::Service;
use crate::Error;

/// A running env server. Dropping it (or [`Server::stop`]) shuts it down.
pub struct Server {
    service: Arc<Service>,
    session: Session,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

fn zerr(e: impl std::fmt::Display) -> Error {
    Error::Net(NetError::Zenoh(e.to_string()))
}

impl Server {
    /// Opens a zenoh session and serves `service` on it.
    pub fn start(service: Service, net: &NetConfig) -> Result<Server, Error> {
        let id = service.config().server_id.clone();
        if !keys::valid_server_id(&id) {
            return Err(Error::Config(format!(
                "server id {id:?} must be letters, digits, '-', '_' or '.' (at most 128)"
            )));
        }
        let session = net.open()?;
        let service = Arc::new(service);
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        for op in EnvOp::ALL {
            let queryable = session
                .declare_queryable(keys::env_op(&id, op))
                .wait()
                .map_err(zerr)?;
            let queryable = Arc::new(queryable);
            // Step and reset carry the work; give them a dispatcher per core so
            // sessions of different clients step concurrently.
            let dispatchers = match op {
                EnvOp::Step | EnvOp::Reset => service.config().threads.max(2),
                _ => 1,
            };
            for k in 0..dispatchers {
                let (queryable, service, stop) = (queryable.clone(), service.clone(), stop.clone());
                let t = std::thread::Builder::new()
                    .name(format!("env-{}-{k}", op.as_str()))
                    .spawn(move || {
                        while !stop.load(Ordering::Relaxed) {
                            let query = match queryable.recv_timeout(Duration::from_millis(200)) {
                                Ok(Some(q)) => q,
                                Ok(None) => continue,
                                Err(_) => break, // queryable undeclared
                            };
                            let payload = query
                                .payload()
                                .map(|p| p.to_bytes().into_owned())
                                .unwrap_or_default();
                            let reply = service.handle(op, &payload);
                            if let Err(e) = query.reply(query.key_expr().clone(), reply).wait() {
                                tracing::warn!(op = op.as_str(), "could not send reply: {e}");
                            }
                        }
                    })
                    .map_err(|e| Error::Config(format!("cannot spawn dispatcher: {e}")))?;
                threads.push(t);
            }
        }
        {
            let (service, stop) = (service.clone(), stop.clone());
            threads.push(
                std::thread::Builder::new()
                    .name("env-janitor".into())
                    .spawn(move || {
                        while !stop.load(Ordering::Relaxed) {
                            std::thread::sleep(Duration::from_millis(250));
                            service.expire_idle();
                        }
                    })
                    .map_err(|e| Error::Config(format!("cannot spawn janitor: {e}")))?,
            );
        }
        // Declared last: once visible, every operation already answers.
        let token = session
            .liveliness()
            .declare_token(keys::env_alive(&id))
            .wait()
            .map_err(zerr)?;
        std::mem::forget(token); // lives as long as the session; undeclared when it closes
        tracing::info!(server_id = %id, tasks = service.tasks().len(), "env server ready");
        Ok(Server {
            service,
            session,
            stop,
            threads,
        })
    }

    pub fn service(&self) -> &Service {
        &self.service
    }

    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Blocks until the process is asked to stop (never returns on its own).
    pub fn wait(&self) {
        for t in &self.threads {
            while !t.is_finished() {
                std::thread::sleep(Duration::from_millis(500));
            }
        }
    }

    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        let _ = self.session.close().wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if !self.threads.is_empty() {
            self.shutdown();
        }
    }
}
