//! What the env-server benches share: their `--flag value` arguments and a
//! `ccqd-envserver` child process on a loopback port with a client of it.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ccqd_schemas::wire::net::{EnvClient, NetConfig};

/// CPU seconds (user + system, all threads, exited ones too) process `pid`
/// has used so far, from `/proc/PID/stat` (clock ticks of 1/100 s).
#[allow(dead_code)] // each bench compiles this module; only throughput reads CPU time
pub fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the parenthesised command name: state is field 3, utime 14, stime 15.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap();
    ticks as f64 / 100.0
}

/// The value after `--name` on the bench's command line.
pub fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// A `ccqd-envserver` child, killed when dropped, and a client of it.
pub struct Server {
    pub child: Child,
    pub client: EnvClient,
    _session: zenoh::Session,
}

impl Server {
    /// Starts the server as `id` with `extra` flags; replies must come within `timeout`.
    pub fn start(id: &str, extra: &[&str], timeout: Duration) -> Server {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut child = Command::new(env!("CARGO_BIN_EXE_ccqd-envserver"))
            .args(["--id", id, "--listen", &format!("tcp/127.0.0.1:{port}")])
            .args(extra)
            // The server ends with this process, even when a panic skips the kill.
            .arg("--exit-with-stdin")
            .stdin(Stdio::piped())
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .expect("start ccqd-envserver");
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        while let Some(Ok(line)) = lines.next() {
            if line.starts_with("ccqd-envserver ready") {
                break;
            }
        }
        let session = NetConfig {
            mode: None,
            config_file: None,
            listen: vec!["tcp/127.0.0.1:0".into()],
            connect: vec![format!("tcp/127.0.0.1:{port}")],
        }
        .open()
        .unwrap();
        let client = EnvClient::new(&session, id, timeout).unwrap();
        let t0 = Instant::now();
        while client.info().is_err() && t0.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(50));
        }
        Server {
            child,
            client,
            _session: session,
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
