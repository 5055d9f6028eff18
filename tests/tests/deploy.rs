//! Deployments beyond one loopback peer: the documented zenoh
//! configurations of `configs/zenoh/`, used verbatim, and the deployment
//! guide run from the release bundle ([`guide`]). TLS with access
//! control admits the optimizer and refuses an outsider; an optimizer in
//! one network namespace uses env servers in another through a router.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use ccqd_optimizer::eval::envproc::{self, EnvServerProcess};
use ccqd_schemas::wire::net::{self, EnvClient, NetConfig, NetError};
use ccqd_tests::{ccqd, tmp, SMALL};

/// docs/deployment.md, run from the release bundle.
#[path = "deploy/guide.rs"]
mod guide;

fn configs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh")
}

fn envserver() -> PathBuf {
    envproc::envserver_binary().expect("ccqd-envserver built")
}

fn sh(cmd: &mut Command) -> Result<(), String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{cmd:?}: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Certificates from the shipped script (docs/deployment.md): for each
/// `(host, role)` a folder `work/<host>/certs` holding the CA's certificate
/// and the role's, with 127.0.0.1 as subjectAltName.
fn make_certs(work: &Path, hosts: &[(&str, &str)]) -> Result<(), String> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/make-certs.sh");
    for (host, role) in hosts {
        sh(Command::new(&script)
            .arg(work.join("pki"))
            .args([host, role, "127.0.0.1"])
            .stdout(Stdio::null()))?;
        let certs = work.join(host).join("certs");
        std::fs::create_dir_all(work.join(host)).map_err(|e| e.to_string())?;
        let _ = std::fs::remove_dir_all(&certs);
        std::fs::rename(work.join("pki").join(host), &certs).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// An env server as `id` under the shipped secure config, run from host
/// "env"'s folder, on a fresh loopback port: (process, port, endpoint).
fn secure_envserver(work: &Path, id: &str) -> (EnvServerProcess, u16, String) {
    let port = envproc::free_port().unwrap();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let mut cmd = Command::new(envserver());
    cmd.current_dir(work.join("env"))
        .arg("--zenoh-config")
        .arg(configs().join("secure-envserver.json5"))
        .args(["--id", id, "--listen", &endpoint, "--tasks", "hopper_uni"]);
    let server = EnvServerProcess::spawn(cmd, id, port).unwrap_or_else(|e| panic!("{e}"));
    (server, port, endpoint)
}

/// A session and client for `server_id` over TLS, from host `host`'s
/// folder with the shipped config `config`.
fn tls_client(
    work: &Path,
    host: &str,
    config: &str,
    endpoint: &str,
    server_id: &str,
) -> (zenoh::Session, EnvClient) {
    let text = std::fs::read_to_string(configs().join(config))
        .unwrap()
        .replace(
            "\"certs/",
            &format!("\"{}/certs/", work.join(host).display()),
        );
    let path = work.join(format!("client-{host}.json5"));
    std::fs::write(&path, text).unwrap();
    let session = NetConfig {
        mode: None,
        config_file: Some(path),
        listen: Vec::new(),
        connect: vec![endpoint.to_string()],
    }
    .open()
    .unwrap();
    let client = EnvClient::new(&session, server_id, Duration::from_secs(3)).unwrap();
    (session, client)
}

#[test]
fn tls_with_access_control_admits_the_optimizer_and_refuses_an_outsider() {
    let work = tmp("deploy-tls");
    if let Err(e) = make_certs(
        &work,
        &[
            ("env", "ccqd-envserver"),
            ("opt", "ccqd-optimizer"),
            // Signed by the same CA, in the read-only role that env servers refuse.
            ("reader", "ccqd-policy-client"),
        ],
    ) {
        eprintln!("skipping: cannot make test certificates with openssl ({e})");
        return;
    }
    let (_server, port, endpoint) = secure_envserver(&work, "secure-env");

    // The optimizer's certificate: the server answers, and a run goes through.
    let (s1, ok) = tls_client(
        &work,
        "opt",
        "secure-optimizer.json5",
        &endpoint,
        "secure-env",
    );
    let start = std::time::Instant::now();
    let info = loop {
        match ok.info() {
            Ok(i) => break i,
            Err(_) if start.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(100))
            }
            Err(e) => panic!("the allowed optimizer gets no answer: {e}"),
        }
    };
    assert_eq!(info.server_id, "secure-env");
    let out = work.join("run");
    let run = ccqd()
        .current_dir(work.join("opt"))
        .args([
            "run",
            "--task",
            "hopper_uni",
            "--budget",
            "3000",
            "--seed",
            "1",
        ])
        .arg("--out")
        .arg(&out)
        .args(SMALL)
        .arg("--zenoh-config")
        .arg(configs().join("secure-optimizer.json5"))
        .args(["--env-server", &endpoint, "--env-wait", "20"])
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(out.join("archive.msgpack").exists());
    drop(s1);

    // Another role's certificate the same CA signed: connected, but refused.
    let (s2, outsider) = tls_client(
        &work,
        "reader",
        "secure-policy-client.json5",
        &endpoint,
        "secure-env",
    );
    std::thread::sleep(Duration::from_millis(500));
    for _ in 0..3 {
        match outsider.info() {
            Err(NetError::NoReply { .. }) => {}
            other => panic!("the outsider must get no reply, got {other:?}"),
        }
    }
    assert!(
        net::discover(&s2, Duration::from_secs(1))
            .unwrap()
            .is_empty(),
        "the outsider does not even see the server"
    );
    // Plain TCP, no certificate: no connection at all.
    let plain = NetConfig {
        mode: None,
        config_file: None,
        listen: vec!["tcp/127.0.0.1:0".into()],
        connect: vec![format!("tcp/127.0.0.1:{port}")],
    }
    .open()
    .unwrap();
    let c = EnvClient::new(&plain, "secure-env", Duration::from_secs(1)).unwrap();
    assert!(matches!(c.info(), Err(NetError::NoReply { .. })));
}

/// Two network namespaces joined by a veth pair, removed when dropped.
struct Namespaces {
    names: [String; 2],
}

impl Namespaces {
    fn create(tag: &str) -> Result<Self, String> {
        let pid = std::process::id();
        let names = [format!("ccqd-{tag}-o-{pid}"), format!("ccqd-{tag}-e-{pid}")];
        let ns = Namespaces { names };
        let [o, e] = &ns.names;
        let (vo, ve) = (
            format!("vo{}", pid % 100_000),
            format!("ve{}", pid % 100_000),
        );
        for n in [o, e] {
            sh(Command::new("ip").args(["netns", "add", n]))?;
            sh(Command::new("ip").args(["-n", n, "link", "set", "lo", "up"]))?;
        }
        sh(Command::new("ip").args([
            "link", "add", &vo, "netns", o, "type", "veth", "peer", "name", &ve, "netns", e,
        ]))?;
        sh(Command::new("ip").args(["-n", o, "addr", "add", "10.231.0.1/24", "dev", &vo]))?;
        sh(Command::new("ip").args(["-n", e, "addr", "add", "10.231.0.2/24", "dev", &ve]))?;
        sh(Command::new("ip").args(["-n", o, "link", "set", &vo, "up"]))?;
        sh(Command::new("ip").args(["-n", e, "link", "set", &ve, "up"]))?;
        Ok(ns)
    }

    fn exec(&self, which: usize, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.names[which]]).arg(program);
        c
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        for n in &self.names {
            let _ = Command::new("ip").args(["netns", "del", n]).status();
        }
    }
}

#[test]
fn an_optimizer_in_one_namespace_uses_env_servers_in_another_through_a_router() {
    let ns = match Namespaces::create("fleet") {
        Ok(ns) => ns,
        Err(e) => {
            eprintln!(
                "skipping: this machine does not let the test create network namespaces ({e})"
            );
            return;
        }
    };
    // In the env namespace: a server that is also the router, and a second
    // server joining it as a client.
    let router_ep = "tcp/10.231.0.2:7447";
    let mut cmd = ns.exec(1, &envserver());
    cmd.arg("--zenoh-config")
        .arg(configs().join("router.json5"))
        .args([
            "--id",
            "ns-router",
            "--listen",
            router_ep,
            "--tasks",
            "hopper_uni",
            "--threads",
            "1",
        ]);
    let _router = EnvServerProcess::spawn(cmd, "ns-router", 7447).unwrap_or_else(|e| panic!("{e}"));
    let mut cmd = ns.exec(1, &envserver());
    cmd.arg("--zenoh-config")
        .arg(configs().join("client.json5"))
        .args([
            "--id",
            "ns-client",
            "--connect",
            router_ep,
            "--tasks",
            "hopper_uni",
            "--threads",
            "1",
        ]);
    let _second = EnvServerProcess::spawn(cmd, "ns-client", 0).unwrap_or_else(|e| panic!("{e}"));

    // In the optimizer namespace: a client of the router.
    let bin = envserver().with_file_name("ccqd");
    let out = tmp("deploy-netns");
    let run = ns
        .exec(0, &bin)
        .args([
            "run",
            "--task",
            "hopper_uni",
            "--budget",
            "20000",
            "--seed",
            "3",
        ])
        .arg("--out")
        .arg(&out)
        .args(SMALL)
        .arg("--zenoh-config")
        .arg(configs().join("client.json5"))
        .args(["--env-server", router_ep, "--env-wait", "20"])
        .env("RUST_LOG", "info,zenoh=warn")
        .env("CCQD_CACHE", std::env::temp_dir().join("ccqd-test-cache"))
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{log}");
    let summaries: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("env server summary"))
        .collect();
    assert_eq!(
        summaries.len(),
        2,
        "both servers joined across the namespaces:\n{log}"
    );
    for s in summaries {
        assert!(
            !s.contains("episodes=0 "),
            "every server evaluated episodes: {s}"
        );
    }
}

/// The mistakes of a first deployment get errors that say what to check:
/// a certificate from another CA, a port in use, nothing at the address.
#[test]
fn a_foreign_certificate_a_port_in_use_and_an_absent_server_are_explained() {
    let work = tmp("deploy-mistakes");
    if let Err(e) = make_certs(&work, &[("env", "ccqd-envserver")]) {
        eprintln!("skipping: cannot make test certificates with openssl ({e})");
        return;
    }
    // An optimizer's certificate from a CA of its own.
    let other = tmp("deploy-mistakes-other-ca");
    if let Err(e) = make_certs(&other, &[("opt", "ccqd-optimizer")]) {
        panic!("{e}");
    }
    let (_server, _, endpoint) = secure_envserver(&work, "mistakes");
    let run = |dir: &Path, config: &str, env_server: &str| {
        let out = ccqd()
            .current_dir(dir)
            .args(["run", "--task", "hopper_uni", "--budget", "1000", "--out"])
            .arg(dir.join("run"))
            .arg("--zenoh-config")
            .arg(configs().join(config))
            .args(["--env-server", env_server, "--env-wait", "5"])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!err.contains("panicked"), "{err}");
        err
    };
    let foreign = run(&other.join("opt"), "secure-optimizer.json5", &endpoint);
    assert!(
        foreign.contains(&endpoint) && foreign.contains("one CA signed both certificates"),
        "{foreign}"
    );
    let absent = run(
        &work,
        "client.json5",
        &format!("tcp/127.0.0.1:{}", envproc::free_port().unwrap()),
    );
    assert!(
        absent.contains("nothing accepted the connection"),
        "{absent}"
    );
    // The env server's port, taken.
    let busy = Command::new(envserver())
        .current_dir(work.join("env"))
        .arg("--zenoh-config")
        .arg(configs().join("secure-envserver.json5"))
        .args(["--listen", &endpoint, "--tasks", "hopper_uni"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&busy.stderr);
    assert!(
        !busy.status.success() && err.contains("the port is in use"),
        "{err}"
    );
}
