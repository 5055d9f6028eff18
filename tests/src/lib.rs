//! Helpers for tests that span processes. Starting a server and connecting
//! to it is the optimizer's embedded default ([`ccqd_optimizer::envproc`]);
//! tests use the same code, with panics in place of errors.

use std::time::Duration;

use ccqd_optimizer::envproc;
use ccqd_schemas::net::EnvClient;
use zenoh::Session;

/// A `ccqd-envserver` child process, killed when dropped.
pub struct EnvServerProcess(pub envproc::EnvServerProcess);

impl EnvServerProcess {
    /// Starts the server as `id` with `extra` flags on a fresh loopback port.
    pub fn start(id: &str, extra: &[&str]) -> Self {
        EnvServerProcess(
            envproc::EnvServerProcess::start(id, extra).unwrap_or_else(|e| panic!("{e}")),
        )
    }

    pub fn endpoint(&self) -> String {
        self.0.endpoint()
    }

    /// A client session connected to this server only.
    pub fn client_session(&self) -> Session {
        client_session(&[self.endpoint()])
    }

    /// An [`EnvClient`] for this server, once it answers.
    pub fn client(&self, session: &Session) -> EnvClient {
        connect(session, &self.0.id)
    }

    pub fn is_running(&mut self) -> bool {
        self.0.is_running()
    }
}

pub fn client_session(endpoints: &[String]) -> Session {
    envproc::client_session(endpoints).expect("open zenoh client session")
}

pub fn connect(session: &Session, server_id: &str) -> EnvClient {
    envproc::connect(session, server_id, Duration::from_secs(10)).unwrap_or_else(|e| panic!("{e}"))
}
