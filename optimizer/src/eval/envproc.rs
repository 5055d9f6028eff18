//! The embedded default: start a `ccqd-envserver` child process on a free
//! loopback port and connect to it. The optimizer never links the env
//! server; it runs the binary that sits next to its own executable.

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use ccqd_schemas::wire::net::{EnvClient, NetConfig, NetError};
use zenoh::Session;

/// Why a local env server could not be started or reached.
#[derive(Debug, thiserror::Error)]
pub enum EnvProcError {
    #[error("cannot find the ccqd-envserver binary at {0} (in a clone, build the workspace binaries: make demo, or make mujoco then cargo build --workspace --bins; in the release bundle it is bin/ccqd-envserver, beside bin/ccqd)")]
    Missing(PathBuf),
    #[error("cannot start {path}: {message}")]
    Spawn { path: PathBuf, message: String },
    #[error("ccqd-envserver did not report ready within {0:?}")]
    NotReady(Duration),
    #[error("ccqd-envserver exited before it was ready ({status}; its error is above){hint}")]
    Exited { status: String, hint: String },
    #[error("env server {id} does not answer: {source}")]
    NoAnswer { id: String, source: NetError },
    #[error("no free loopback port: {0}")]
    Port(String),
}

/// The `ccqd-envserver` binary beside the running executable (for tests, one
/// directory up from `deps/`), or `CCQD_ENVSERVER` when set.
pub fn envserver_binary() -> Result<PathBuf, EnvProcError> {
    if let Some(p) = std::env::var_os("CCQD_ENVSERVER") {
        let p = PathBuf::from(p);
        return if p.exists() {
            Ok(p)
        } else {
            Err(EnvProcError::Missing(p))
        };
    }
    let exe = std::env::current_exe().map_err(|e| EnvProcError::Spawn {
        path: "current exe".into(),
        message: e.to_string(),
    })?;
    let mut dir = exe.parent().map(PathBuf::from).unwrap_or_default();
    for _ in 0..2 {
        let candidate = dir.join("ccqd-envserver");
        if candidate.exists() {
            return Ok(candidate);
        }
        dir = match dir.parent() {
            Some(d) => d.to_path_buf(),
            None => break,
        };
    }
    Err(EnvProcError::Missing(
        exe.parent().unwrap_or(&exe).join("ccqd-envserver"),
    ))
}

/// The names of the built-in tasks of the local `ccqd-envserver`
/// (`ccqd-envserver --list-tasks`).
pub fn builtin_tasks() -> Result<Vec<String>, EnvProcError> {
    let path = envserver_binary()?;
    let out = Command::new(&path)
        .arg("--list-tasks")
        .stderr(Stdio::inherit())
        .output()
        .map_err(|e| EnvProcError::Spawn {
            path: path.clone(),
            message: e.to_string(),
        })?;
    if !out.status.success() {
        return Err(EnvProcError::Exited {
            status: out.status.to_string(),
            hint: loader_hint(&path, out.status),
        });
    }
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(String::from))
        .collect())
}

/// What an env server's exit status says beyond itself: 127 is the dynamic
/// loader's, when a library the binary needs is missing.
fn loader_hint(path: &std::path::Path, status: std::process::ExitStatus) -> String {
    if status.code() != Some(127) {
        return String::new();
    }
    format!(
        "; {} could not load a shared library, most likely libmujoco.so.3.17.0: the release \
         bundle keeps it in lib/ beside bin/, a clone's build in .mujoco/ (make mujoco); \
         docs/troubleshooting.md",
        path.display()
    )
}

/// A free TCP port on 127.0.0.1 (bound, then released).
pub fn free_port() -> Result<u16, EnvProcError> {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(|e| EnvProcError::Port(e.to_string()))
}

/// A `ccqd-envserver` child process; killed when dropped.
pub struct EnvServerProcess {
    pub child: Child,
    pub port: u16,
    pub id: String,
}

impl EnvServerProcess {
    /// Starts the server as `id` with `extra` flags on a fresh loopback port
    /// and waits (at most 60 s) for its ready line.
    pub fn start(id: &str, extra: &[&str]) -> Result<Self, EnvProcError> {
        Self::start_binary(&envserver_binary()?, id, extra)
    }

    /// As [`EnvServerProcess::start`], with another binary taking the same
    /// flags (the fault-injecting test server).
    pub fn start_binary(
        path: &std::path::Path,
        id: &str,
        extra: &[&str],
    ) -> Result<Self, EnvProcError> {
        let port = free_port()?;
        let mut cmd = Command::new(path);
        cmd.args(["--id", id, "--listen", &format!("tcp/127.0.0.1:{port}")])
            .args(extra);
        Self::spawn(cmd, id, port)
    }

    /// Starts `cmd`, a server that will answer as `id` on `port` (the
    /// caller chose both flags), and waits (at most 60 s) for its ready
    /// line. `--exit-with-stdin` is added, so the server ends with us.
    pub fn spawn(mut cmd: Command, id: &str, port: u16) -> Result<Self, EnvProcError> {
        let path = PathBuf::from(cmd.get_program());
        let mut child = cmd
            .arg("--exit-with-stdin")
            .stdin(Stdio::piped())
            .env(
                "RUST_LOG",
                std::env::var("CCQD_ENVSERVER_LOG").unwrap_or_else(|_| "warn".into()),
            )
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| EnvProcError::Spawn {
                path: path.clone(),
                message: e.to_string(),
            })?;
        let stdout = child.stdout.take().expect("piped stdout");
        // true: the ready line; false: stdout closed (the server exited).
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.starts_with("ccqd-envserver ready") {
                    let _ = tx.send(true);
                }
            }
            let _ = tx.send(false);
        });
        let limit = Duration::from_secs(60);
        match rx.recv_timeout(limit) {
            Ok(true) => {}
            Ok(false) => {
                let (status, hint) = match child.wait() {
                    Ok(s) => (s.to_string(), loader_hint(&path, s)),
                    Err(e) => (e.to_string(), String::new()),
                };
                return Err(EnvProcError::Exited { status, hint });
            }
            Err(_) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(EnvProcError::NotReady(limit));
            }
        }
        Ok(EnvServerProcess {
            child,
            port,
            id: id.to_string(),
        })
    }

    pub fn endpoint(&self) -> String {
        format!("tcp/127.0.0.1:{}", self.port)
    }

    /// Is the child still running?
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

/// A zenoh peer connecting to `endpoints`, listening only on loopback.
pub fn client_session(endpoints: &[String]) -> Result<Session, NetError> {
    NetConfig {
        mode: None,
        config_file: None,
        listen: vec!["tcp/127.0.0.1:0".into()],
        connect: endpoints.to_vec(),
    }
    .open()
}

/// An [`EnvClient`] for `server_id`, once the server answers (at most 20 s).
pub fn connect(
    session: &Session,
    server_id: &str,
    timeout: Duration,
) -> Result<EnvClient, EnvProcError> {
    let client =
        EnvClient::new(session, server_id, timeout).map_err(|e| EnvProcError::NoAnswer {
            id: server_id.into(),
            source: e,
        })?;
    let start = Instant::now();
    loop {
        match client.info() {
            Ok(_) => return Ok(client),
            Err(NetError::NoReply { .. }) if start.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(50))
            }
            Err(e) => {
                return Err(EnvProcError::NoAnswer {
                    id: server_id.into(),
                    source: e,
                })
            }
        }
    }
}
