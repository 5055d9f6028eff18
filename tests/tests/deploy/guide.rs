//! docs/deployment.md, run as written from the release bundle.
//!
//! The bundle is made from the debug build by the same script as `make
//! dist` (`scripts/dist.sh --profile debug --no-build`), so that `make
//! test` builds nothing in release. Each of the guide's hosts is a network
//! namespace on one bridge, with a home directory of its own outside the
//! clone, into which the tarball is copied. Every ```sh block of the guide
//! carries a marker comment saying where it runs:
//!
//! * `<!-- deploy-test: on=A,B -->`: in each of those hosts' namespaces;
//! * `background="TEXT"`: left running until the section ends, once TEXT
//!   shows in its output;
//! * `online`: it needs PyPI, so it runs outside the namespaces (still from
//!   the host's home, with the clone hidden);
//! * `expect="TEXT"` (repeatable): its output must show TEXT;
//! * `<!-- deploy-test: skip: WHY -->`: not run (site-specific values, file
//!   copies between hosts, systemd); the test does the copies itself.
//!
//! Each block runs under `env -i` (HOME, PATH and the guide's address
//! variables only), with tmpfs mounted over the clone's `.mujoco/` and
//! `target/` in a mount namespace of its own, so that nothing outside the
//! bundle can be found.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::sh;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// One ```sh block of the guide and the marker above it.
#[derive(Debug)]
struct Block {
    line: usize,
    section: String,
    hosts: Vec<String>,
    background: Option<String>,
    online: bool,
    expect: Vec<String>,
    skip: Option<String>,
    code: String,
}

/// The guide's shell blocks, in order. A block without a marker, or a
/// marker it does not understand, is an error: the test must run every
/// command the guide shows, or say why not.
fn blocks(text: &str) -> Result<Vec<Block>, String> {
    let mut out = Vec::new();
    let (mut section, mut marker): (String, Option<(usize, String)>) = (String::new(), None);
    let mut lines = text.lines().enumerate();
    while let Some((i, line)) = lines.next() {
        if let Some(h) = line.strip_prefix("## ") {
            section = h.trim().to_string();
        } else if let Some(m) = line.trim().strip_prefix("<!-- deploy-test:") {
            let m = m
                .strip_suffix("-->")
                .ok_or(format!("line {}: unclosed marker", i + 1))?;
            marker = Some((i + 1, m.trim().to_string()));
        } else if line.trim_start().starts_with("```sh") {
            let (at, m) = marker.take().ok_or(format!(
                "line {}: a sh block without a deploy-test marker",
                i + 1
            ))?;
            let mut code = String::new();
            loop {
                let (_, l) = lines
                    .next()
                    .ok_or(format!("line {}: unclosed block", i + 1))?;
                if l.trim_start().starts_with("```") {
                    break;
                }
                code.push_str(l);
                code.push('\n');
            }
            out.push(parse_marker(at, &m, &section, code)?);
        } else if line.trim_start().starts_with("```") {
            marker = None;
        }
    }
    Ok(out)
}

fn parse_marker(line: usize, m: &str, section: &str, code: String) -> Result<Block, String> {
    let mut b = Block {
        line,
        section: section.to_string(),
        hosts: Vec::new(),
        background: None,
        online: false,
        expect: Vec::new(),
        skip: None,
        code,
    };
    if let Some(why) = m.strip_prefix("skip:") {
        b.skip = Some(why.trim().to_string());
        return Ok(b);
    }
    let mut rest = m;
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("on=") {
            let end = r.find(' ').unwrap_or(r.len());
            b.hosts = r[..end].split(',').map(str::to_string).collect();
            rest = r[end..].trim_start();
        } else if let Some(r) = rest.strip_prefix("background=\"") {
            let end = r
                .find('"')
                .ok_or(format!("line {line}: unclosed background text"))?;
            b.background = Some(r[..end].to_string());
            rest = r[end + 1..].trim_start();
        } else if let Some(r) = rest.strip_prefix("expect=\"") {
            let end = r
                .find('"')
                .ok_or(format!("line {line}: unclosed expect text"))?;
            b.expect.push(r[..end].to_string());
            rest = r[end + 1..].trim_start();
        } else if let Some(r) = rest.strip_prefix("online") {
            b.online = true;
            rest = r.trim_start();
        } else {
            return Err(format!(
                "line {line}: marker part {rest:?} is not on=, background=, expect=, online or skip:"
            ));
        }
    }
    if b.hosts.is_empty() {
        return Err(format!("line {line}: a marker without on=HOSTS"));
    }
    Ok(b)
}

/// The guide's hosts: a namespace each, all on one bridge in a namespace of
/// its own; removed when dropped.
struct Lan {
    bridge: String,
    hosts: BTreeMap<String, (String, String)>,
}

impl Lan {
    fn create(names: &[&str]) -> Result<Lan, String> {
        let pid = std::process::id();
        let bridge = format!("ccqd-guide-lan-{pid}");
        let mut lan = Lan {
            bridge: bridge.clone(),
            hosts: BTreeMap::new(),
        };
        sh(Command::new("ip").args(["netns", "add", &bridge]))?;
        let ipn = |ns: &str, args: &[&str]| sh(Command::new("ip").arg("-n").arg(ns).args(args));
        ipn(&bridge, &["link", "add", "br0", "type", "bridge"])?;
        ipn(&bridge, &["link", "set", "br0", "up"])?;
        for (k, name) in names.iter().enumerate() {
            let ns = format!("ccqd-guide-{}-{pid}", name.to_lowercase());
            let ip = format!("10.232.0.{}", k + 1);
            sh(Command::new("ip").args(["netns", "add", &ns]))?;
            lan.hosts.insert(name.to_string(), (ns.clone(), ip.clone()));
            ipn(&ns, &["link", "set", "lo", "up"])?;
            let (inner, outer) = (format!("h{k}"), format!("p{k}"));
            sh(Command::new("ip").args([
                "link", "add", &inner, "netns", &ns, "type", "veth", "peer", "name", &outer,
                "netns", &bridge,
            ]))?;
            ipn(&bridge, &["link", "set", &outer, "master", "br0"])?;
            ipn(&bridge, &["link", "set", &outer, "up"])?;
            ipn(&ns, &["addr", "add", &format!("{ip}/24"), "dev", &inner])?;
            ipn(&ns, &["link", "set", &inner, "up"])?;
        }
        Ok(lan)
    }

    fn ip(&self, host: &str) -> &str {
        &self.hosts[host].1
    }
}

impl Drop for Lan {
    fn drop(&mut self) {
        for (ns, _) in self.hosts.values() {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
        let _ = Command::new("ip")
            .args(["netns", "del", &self.bridge])
            .status();
    }
}

/// A process group started for a block; killed, with all it started, when dropped.
struct Running {
    child: Child,
    output: Arc<Mutex<String>>,
}

impl Running {
    fn output(&self) -> String {
        self.output.lock().unwrap().clone()
    }

    fn wait(mut self, limit: Duration) -> Result<String, String> {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().map_err(|e| e.to_string())? {
                // The readers finish with the pipes.
                std::thread::sleep(Duration::from_millis(100));
                let out = self.output();
                return if status.success() {
                    Ok(out)
                } else {
                    Err(format!("exited with {status}:\n{out}"))
                };
            }
            if start.elapsed() > limit {
                return Err(format!("still running after {limit:?}:\n{}", self.output()));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn wait_for(&mut self, text: &str, limit: Duration) -> Result<(), String> {
        let start = Instant::now();
        while start.elapsed() < limit {
            if self.output().contains(text) {
                return Ok(());
            }
            if let Some(status) = self.child.try_wait().map_err(|e| e.to_string())? {
                return Err(format!(
                    "exited with {status} before {text:?}:\n{}",
                    self.output()
                ));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Err(format!("no {text:?} within {limit:?}:\n{}", self.output()))
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let group = format!("-{}", self.child.id());
        // A group that already ended is no error: kill's complaint is dropped.
        let kill = |signal: &str| {
            let _ = Command::new("kill")
                .args([signal, "--", &group])
                .stderr(Stdio::null())
                .status();
        };
        kill("-TERM");
        std::thread::sleep(Duration::from_millis(300));
        kill("-KILL");
        let _ = self.child.wait();
    }
}

/// Where the guide runs: the hosts, their homes, and what stays hidden.
struct Site {
    lan: Lan,
    homes: PathBuf,
    hidden: Vec<PathBuf>,
    pip_cache: Option<PathBuf>,
}

impl Site {
    fn home(&self, host: &str) -> PathBuf {
        self.homes.join(host)
    }

    /// Starts `code` for `host` as the guide says: in its namespace (or,
    /// `online`, outside them), under `env -i`, with the clone hidden.
    fn start(&self, host: &str, online: bool, code: &str) -> Result<Running, String> {
        let home = self.home(host);
        let mut cmd = if online {
            Command::new("unshare")
        } else {
            let mut c = Command::new("ip");
            c.args(["netns", "exec", &self.lan.hosts[host].0, "unshare"]);
            c
        };
        // Hide the clone's MuJoCo and builds, then forget the environment.
        let mut hide = String::new();
        for (k, _) in self.hidden.iter().enumerate() {
            hide.push_str(&format!(
                "mount -t tmpfs -o size=1m ccqd-hidden \"${}\" && ",
                k + 1
            ));
        }
        cmd.args(["--mount", "--propagation", "private", "--", "sh", "-c"])
            .arg(format!("{hide}shift {} && exec \"$@\"", self.hidden.len()))
            .arg("sh")
            .args(&self.hidden)
            .args(["env", "-i"])
            .arg(format!("HOME={}", home.display()))
            .arg("PATH=/usr/local/bin:/usr/bin:/bin")
            .arg("LANG=C.UTF-8");
        for (name, var) in [
            ("A", "A_IP"),
            ("B", "B_IP"),
            ("C", "C_IP"),
            ("R", "ROUTER_IP"),
        ] {
            cmd.arg(format!("{var}={}", self.lan.ip(name)));
        }
        if let (true, Some(cache)) = (online, &self.pip_cache) {
            cmd.arg(format!("PIP_CACHE_DIR={}", cache.display()));
        }
        cmd.args(["bash", "-euo", "pipefail", "-c", code])
            .current_dir(&home)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .process_group(0);
        let mut child = cmd.spawn().map_err(|e| format!("{cmd:?}: {e}"))?;
        let output = Arc::new(Mutex::new(String::new()));
        for pipe in [
            child
                .stdout
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
            child
                .stderr
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let output = output.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    let mut o = output.lock().unwrap();
                    o.push_str(&line);
                    o.push('\n');
                }
            });
        }
        Ok(Running { child, output })
    }

    fn run(&self, host: &str, online: bool, code: &str, limit: Duration) -> Result<String, String> {
        self.start(host, online, code)?.wait(limit)
    }
}

/// The bundle, made from the debug build as `make dist` makes it.
fn bundle(out: &Path) -> Result<PathBuf, String> {
    let made = Command::new(root().join("scripts/dist.sh"))
        .args(["--profile", "debug", "--no-build", "--out"])
        .arg(out)
        .output()
        .map_err(|e| e.to_string())?;
    if !made.status.success() {
        return Err(format!(
            "scripts/dist.sh failed:\n{}{}",
            String::from_utf8_lossy(&made.stdout),
            String::from_utf8_lossy(&made.stderr)
        ));
    }
    let text = String::from_utf8_lossy(&made.stdout);
    text.lines()
        .find(|l| l.ends_with("-x86_64-linux.tar.gz"))
        .map(PathBuf::from)
        .ok_or(format!("scripts/dist.sh named no tarball:\n{text}"))
}

/// Checks run after section 1, beyond what the guide shows: a peer without
/// a certificate gets nothing from B's env server or A's policy service,
/// and a policy client's certificate gets no answer from the env server.
const REFUSALS: &str = r#"cd ~/ccqd
~/venv/bin/python - <<'EOF'
import os
from ccqd_client import EnvClient, PolicyClient, discover, open_session
b, a = os.environ["B_IP"], os.environ["A_IP"]
plain = open_session(connect=[f"tcp/{b}:7457", f"tcp/{a}:7460"])
assert discover(plain, timeout=2.0) == [], "a peer without a certificate sees env servers"
try:
    PolicyClient(plain, "first", timeout=2.0).list()
    raise SystemExit("a peer without a certificate read the policies")
except TimeoutError:
    pass
reader = open_session(connect=[f"tls/{b}:7457"], config_file="configs/zenoh/secure-policy-client.json5")
try:
    EnvClient(reader, "env-b", timeout=2.0).info()
    raise SystemExit("a policy client's certificate was answered by the env server")
except TimeoutError:
    pass
print("refused: no certificate, and the read-only role at the env server")
EOF
"#;

#[test]
fn the_deployment_guide_runs_as_written_from_the_bundle() {
    let guide = std::fs::read_to_string(root().join("docs/deployment.md")).unwrap();
    let blocks = blocks(&guide).unwrap_or_else(|e| panic!("docs/deployment.md: {e}"));
    let lan = match Lan::create(&["A", "B", "C", "R"]) {
        Ok(lan) => lan,
        Err(e) => {
            eprintln!(
                "skipping: this machine does not let the test create network namespaces ({e})"
            );
            return;
        }
    };
    let work = ccqd_tests::tmp("deploy-guide");
    let tarball = bundle(&work.join("dist")).unwrap_or_else(|e| panic!("{e}"));
    let root = root().canonicalize().unwrap();
    let site = Site {
        lan,
        homes: work.join("hosts"),
        hidden: vec![root.join(".mujoco"), root.join("target")],
        pip_cache: std::env::var_os("HOME")
            .map(|h| PathBuf::from(h).join(".cache/pip"))
            .filter(|c| c.is_dir()),
    };
    for host in site.lan.hosts.keys() {
        let home = site.home(host);
        std::fs::create_dir_all(&home).unwrap();
        std::fs::copy(&tarball, home.join(tarball.file_name().unwrap())).unwrap();
    }
    let mut section = String::new();
    let mut background: Vec<Running> = Vec::new();
    let mut ran = 0;
    for b in &blocks {
        if b.section != section {
            if section.starts_with("1.") {
                let out = site
                    .run("C", false, REFUSALS, Duration::from_secs(60))
                    .unwrap_or_else(|e| panic!("the refusal checks after section 1: {e}"));
                eprintln!("{out}");
            }
            background.clear();
            section = b.section.clone();
        }
        let at = format!("docs/deployment.md:{} ({})", b.line, b.section);
        if let Some(why) = &b.skip {
            if why.starts_with("the test copies") {
                for host in ["a", "b", "c", "r"] {
                    let from = site.home("A").join("pki").join(host);
                    let to = site.home(&host.to_uppercase()).join("ccqd/certs");
                    let copied = Command::new("cp").arg("-r").arg(&from).arg(&to).status();
                    assert!(
                        copied.is_ok_and(|s| s.success()),
                        "{at}: copying {from:?} to {to:?}"
                    );
                }
            }
            continue;
        }
        for host in &b.hosts {
            ran += 1;
            if let Some(ready) = &b.background {
                let mut r = site
                    .start(host, b.online, &b.code)
                    .unwrap_or_else(|e| panic!("{at} on {host}: {e}"));
                r.wait_for(ready, Duration::from_secs(60))
                    .unwrap_or_else(|e| panic!("{at} on {host}: {e}"));
                background.push(r);
            } else {
                let limit = Duration::from_secs(if b.online { 400 } else { 240 });
                match site.run(host, b.online, &b.code, limit) {
                    Ok(out) => {
                        eprintln!("{at} on {host}:\n{out}");
                        for e in &b.expect {
                            assert!(
                                out.contains(e.as_str()),
                                "{at} on {host}: no {e:?} in its output"
                            );
                        }
                        // Every env server a run used evaluated episodes.
                        let idle = out.lines().find(|l| {
                            l.contains("env server summary") && l.contains("episodes=0 ")
                        });
                        assert!(
                            idle.is_none(),
                            "{at} on {host}: {}",
                            idle.unwrap_or_default()
                        );
                    }
                    Err(e) => {
                        let logs: Vec<String> = background.iter().map(Running::output).collect();
                        panic!(
                            "{at} on {host}: {e}\nbackground processes:\n{}",
                            logs.join("\n---\n")
                        );
                    }
                }
            }
        }
    }
    drop(background);
    assert!(
        ran >= 12,
        "only {ran} block runs: did the guide's markers change?"
    );
    let _ = std::fs::remove_dir_all(&work);
}

#[test]
fn the_guide_parser_refuses_unmarked_and_unknown_blocks() {
    assert!(blocks("## s\n```sh\nls\n```\n").is_err());
    assert!(blocks("## s\n<!-- deploy-test: on=A sometimes -->\n```sh\nls\n```\n").is_err());
    assert!(blocks("## s\n<!-- deploy-test: background=\"x\" -->\n```sh\nls\n```\n").is_err());
    let ok = blocks("## s\n<!-- deploy-test: on=A,B background=\"ready\" -->\n```sh\nls\n```\n```text\nx\n```\n").unwrap();
    assert_eq!(ok.len(), 1);
    assert_eq!(ok[0].hosts, ["A", "B"]);
    assert_eq!(ok[0].background.as_deref(), Some("ready"));
    assert_eq!(ok[0].code, "ls\n");
    let skip = blocks("<!-- deploy-test: skip: why -->\n```sh\nscp x y\n```\n").unwrap();
    assert_eq!(skip[0].skip.as_deref(), Some("why"));
}
