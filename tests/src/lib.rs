//! Helpers for tests that span processes. Starting a server and connecting
//! to it is the optimizer's embedded default ([`ccqd_optimizer::eval::envproc`]);
//! tests use the same code, with panics in place of errors.

use std::time::Duration;

use ccqd_optimizer::eval::envproc;
use ccqd_schemas::wire::net::EnvClient;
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

    /// SIGKILL, and wait for the process to end.
    pub fn kill(&mut self) {
        let _ = self.0.child.kill();
        let _ = self.0.child.wait();
    }
}

pub fn client_session(endpoints: &[String]) -> Session {
    envproc::client_session(endpoints).expect("open zenoh client session")
}

pub fn connect(session: &Session, server_id: &str) -> EnvClient {
    envproc::connect(session, server_id, Duration::from_secs(10)).unwrap_or_else(|e| panic!("{e}"))
}

/// The `ccqd` binary built beside `ccqd-envserver`, logging warnings only,
/// with a centroid cache shared by the tests (no test depends on another's files).
pub fn ccqd() -> std::process::Command {
    let bin = envproc::envserver_binary()
        .expect("ccqd-envserver built")
        .with_file_name("ccqd");
    assert!(
        bin.exists(),
        "{} missing: cargo build --workspace --bins",
        bin.display()
    );
    let mut c = std::process::Command::new(bin);
    c.env("RUST_LOG", "warn")
        .env("CCQD_CACHE", std::env::temp_dir().join("ccqd-test-cache"));
    c
}

/// Waits (at most 120 s) until the run writing `dir` has checkpointed
/// generation `generation`; fails if `child` (when given) ends first.
pub fn wait_for_checkpoint(
    dir: &std::path::Path,
    generation: u64,
    mut child: Option<&mut std::process::Child>,
) {
    let run = ccqd_optimizer::runs::rundir::RunDir {
        path: dir.to_path_buf(),
    };
    let start = std::time::Instant::now();
    while run
        .load_checkpoint()
        .ok()
        .flatten()
        .is_none_or(|s| s.generation < generation)
    {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no checkpoint of generation {generation} within 120 s"
        );
        if let Some(c) = child.as_deref_mut() {
            assert!(
                c.try_wait().unwrap().is_none(),
                "the run ended before generation {generation} was checkpointed; raise the budget"
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A fresh temporary path for this test process.
pub fn tmp(name: &str) -> std::path::PathBuf {
    let p = std::env::temp_dir().join(format!("ccqd-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    p
}

/// `--set` flags of small, fast ME runs: policies (16, 16), 64 cells, 32 offspring.
pub const SMALL: [&str; 10] = [
    "--set",
    "policy.hidden=[16, 16]",
    "--set",
    "archive.cells=64",
    "--set",
    "me.batch_size=32",
    "--set",
    "me.init_size=32",
    "--set",
    "checkpoint_every=1",
];

/// Small PGA-ME runs: the SMALL sizes, a (32, 32) critic, few steps.
pub const SMALL_PGA: [&str; 14] = [
    "--set",
    "td3.critic_hidden=[32, 32]",
    "--set",
    "td3.batch_size=64",
    "--set",
    "pga.critic_steps=20",
    "--set",
    "pga.pg_steps=5",
    "--set",
    "pga.pg_offspring=8",
    "--set",
    "pga.replay_capacity=20000",
    "--algo",
    "pga-me",
];

/// The fault-injecting server (`faulty-envserver`: ccqd-envserver's flags
/// plus `--fault`, `--after`, `--stall-ms`, `--delay-ms`).
pub fn faulty_server(id: &str, extra: &[&str]) -> EnvServerProcess {
    let bin = envproc::envserver_binary()
        .expect("ccqd-envserver built")
        .with_file_name("faulty-envserver");
    assert!(
        bin.exists(),
        "{} missing: cargo build --workspace --bins",
        bin.display()
    );
    EnvServerProcess(
        envproc::EnvServerProcess::start_binary(&bin, id, extra).unwrap_or_else(|e| panic!("{e}")),
    )
}

/// The slider fixture (a cart on a rail, no reset noise), served by its own process.
pub fn slider_server(id: &str) -> EnvServerProcess {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures");
    EnvServerProcess::start(
        id,
        &[
            "--model",
            dir.join("slider.xml").to_str().unwrap(),
            "--task",
            dir.join("slider.toml").to_str().unwrap(),
        ],
    )
}
