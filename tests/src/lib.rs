//! Helpers for tests that span processes: start a `ccqd-envserver` binary on
//! a fresh loopback port, and connect a zenoh client to it. Every wait is
//! bounded in time; a server is killed when its handle drops.

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use ccqd_schemas::net::{EnvClient, NetConfig, NetError};
use zenoh::Session;

/// The directory holding the workspace's binaries (target/<profile>/).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>
    exe.parent()
        .and_then(|d| d.parent())
        .expect("target dir")
        .to_path_buf()
}

/// Path of a workspace binary, with a clear message when it was not built.
pub fn binary(name: &str) -> PathBuf {
    let path = bin_dir().join(name);
    assert!(
        path.exists(),
        "{} is missing: build the workspace binaries first (cargo build --workspace --bins)",
        path.display()
    );
    path
}

/// A free TCP port on 127.0.0.1 (bound then released).
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// A `ccqd-envserver` child process.
pub struct EnvServerProcess {
    pub child: Child,
    pub port: u16,
    pub id: String,
}

impl EnvServerProcess {
    /// Starts the server with `extra` flags on a fresh port and waits (at
    /// most 60 s) for its ready line.
    pub fn start(id: &str, extra: &[&str]) -> Self {
        let port = free_port();
        let mut child = Command::new(binary("ccqd-envserver"))
            .args(["--id", id, "--listen", &format!("tcp/127.0.0.1:{port}")])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn ccqd-envserver");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.starts_with("ccqd-envserver ready") {
                    let _ = tx.send(line);
                }
            }
        });
        match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(_) => EnvServerProcess {
                child,
                port,
                id: id.to_string(),
            },
            Err(_) => {
                let _ = child.kill();
                panic!("ccqd-envserver {id} did not report ready within 60 s");
            }
        }
    }

    pub fn endpoint(&self) -> String {
        format!("tcp/127.0.0.1:{}", self.port)
    }

    /// A client session connected to this server only.
    pub fn client_session(&self) -> Session {
        client_session(&[self.endpoint()])
    }

    /// Connects a client and waits (at most 20 s) until the server answers.
    pub fn client(&self, session: &Session) -> EnvClient {
        connect(session, &self.id)
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for EnvServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A zenoh peer that connects to `endpoints` and listens only on loopback.
pub fn client_session(endpoints: &[String]) -> Session {
    let net = NetConfig {
        config_file: None,
        listen: vec!["tcp/127.0.0.1:0".into()],
        connect: endpoints.to_vec(),
    };
    net.open().expect("open zenoh client session")
}

/// An [`EnvClient`] for `server_id`, once the server answers (at most 20 s).
pub fn connect(session: &Session, server_id: &str) -> EnvClient {
    let client =
        EnvClient::new(session, server_id, Duration::from_secs(10)).expect("declare queriers");
    let start = Instant::now();
    loop {
        match client.info() {
            Ok(_) => return client,
            Err(NetError::NoReply { .. }) if start.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(50))
            }
            Err(e) => panic!("server {server_id} does not answer: {e}"),
        }
    }
}
