//! The zenoh front of a [`PolicyService`]: one queryable per operation and
//! a liveliness token `ccqd/alive/policy/<run_id>`, answered in the
//! queryable callbacks (as the env server does).

use std::sync::Arc;

use ccqd_schemas::wire::keys::{self, PolicyOp};
use ccqd_schemas::wire::net::{self, NetConfig, NetError};
use zenoh::liveliness::LivelinessToken;
use zenoh::query::Queryable;
use zenoh::{Session, Wait};

use super::service::PolicyService;

/// A running policy service; dropping it stops serving.
pub struct PolicyServer {
    service: Arc<PolicyService>,
    session: Session,
    _queryables: Vec<Queryable<()>>,
    _token: LivelinessToken,
}

fn zerr(e: impl std::fmt::Display) -> NetError {
    NetError::Zenoh(e.to_string())
}

impl PolicyServer {
    /// Opens a zenoh session from `net` and serves `service` on it.
    pub fn start(service: PolicyService, net: &NetConfig) -> Result<Self, NetError> {
        let id = service.run_id();
        if !keys::valid_server_id(&id) {
            return Err(NetError::Zenoh(format!(
                "run id {id:?} must be letters, digits, '-', '_' or '.' (at most 128)"
            )));
        }
        let session = net.open()?;
        let service = Arc::new(service);
        let svc = service.clone();
        let queryables = net::declare_service(
            &session,
            PolicyOp::ALL.map(|op| (op, keys::policy_op(&id, op))),
            &[],
            Arc::new(move |op, bytes: &[u8]| svc.handle(op, bytes)),
        )?;
        let token = session
            .liveliness()
            .declare_token(keys::policy_alive(&id))
            .wait()
            .map_err(zerr)?;
        tracing::info!(run_id = %id, "policy service ready");
        Ok(PolicyServer {
            service,
            session,
            _queryables: queryables,
            _token: token,
        })
    }

    pub fn service(&self) -> &PolicyService {
        &self.service
    }

    pub fn session(&self) -> &Session {
        &self.session
    }
}
