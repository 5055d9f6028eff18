//! The policy service: `ccqd serve RUN_DIR` and `ccqd run --serve`, queried
//! over zenoh, against the archive and the optimizer's own arithmetic.

use std::io::Write;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use ccqd_optimizer::eval::envproc::free_port;
use ccqd_optimizer::policy::act_shared;
use ccqd_optimizer::runs::rundir::RunDir;
use ccqd_schemas::messages::policy::EliteSelector;
use ccqd_schemas::wire::net::{NetConfig, NetError, PolicyClient};
use ccqd_schemas::{Array, ErrorCode};
use ccqd_tests::{ccqd, tmp, EnvServerProcess, SMALL};

fn session(endpoint: &str) -> zenoh::Session {
    NetConfig {
        mode: None,
        config_file: None,
        listen: Vec::new(),
        connect: vec![endpoint.to_string()],
    }
    .open()
    .unwrap()
}

/// A client whose first `list` answers (bounded wait while the service starts).
fn client_when_up(session: &zenoh::Session, run_id: &str) -> PolicyClient {
    let start = Instant::now();
    loop {
        let c = PolicyClient::new(session, run_id, Duration::from_secs(2)).unwrap();
        if c.list().is_ok() {
            return c;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "policy service never answered"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn code(e: NetError) -> ErrorCode {
    match e {
        NetError::Codec(ccqd_schemas::CodecError::Remote(r)) => r.code,
        other => panic!("expected a typed error reply, got {other}"),
    }
}

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn a_served_archive_lists_fetches_and_acts_like_the_optimizer() {
    let env = EnvServerProcess::start("e2e-policy", &["--tasks", "hopper_uni"]);
    let dir = tmp("policy-run");
    let st = ccqd()
        .args([
            "run",
            "--task",
            "hopper_uni",
            "--budget",
            "15000",
            "--seed",
            "4",
            "--out",
        ])
        .arg(&dir)
        .args(["--env-server", &env.endpoint()])
        .args(SMALL)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let archive = RunDir::read_archive(&dir.join("archive.msgpack")).unwrap();

    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let _server = Killed(
        ccqd()
            .arg("serve")
            .arg(&dir)
            .args([
                "--listen",
                &endpoint,
                "--run-id",
                "policy-e2e",
                "--exit-with-stdin",
            ])
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let s = session(&endpoint);
    let client = client_when_up(&s, "policy-e2e");

    let list = client.list().unwrap();
    assert_eq!(list.task, "hopper_uni");
    assert_eq!(list.elites.len(), archive.elites.len());
    assert_eq!(list.layout, archive.layout.mlp_sizes());
    assert_eq!(list.network.as_ref(), Some(&archive.layout));
    let best = archive
        .elites
        .iter()
        .max_by(|a, b| a.fitness.total_cmp(&b.fitness))
        .unwrap();
    let p = client.params(EliteSelector::Best).unwrap();
    assert_eq!(p.elite.cell, best.cell);
    assert_eq!(p.params.to_f32().unwrap(), best.params);
    let near = client
        .params(EliteSelector::Nearest(best.descriptor.clone()))
        .unwrap();
    assert_eq!(near.elite.descriptor, best.descriptor);

    // Actions: bit for bit what the optimizer computes, and what `ccqd act` prints.
    let obs: Vec<f32> = (0..5 * 11)
        .map(|i| ((i * 37) % 17) as f32 / 8.0 - 1.0)
        .collect();
    let reply = client
        .act(
            EliteSelector::Cell(best.cell),
            Array::from_f32(vec![5, 11], &obs),
        )
        .unwrap();
    let want = act_shared(&archive.layout, &best.params, &obs).unwrap();
    assert_eq!(reply.actions.to_f32().unwrap(), want);
    let mut act = ccqd()
        .arg("act")
        .arg(&dir)
        .args(["--cell", &best.cell.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let rows: Vec<Vec<f32>> = obs.chunks(11).map(|r| r.to_vec()).collect();
    act.stdin
        .take()
        .unwrap()
        .write_all(serde_json::to_string(&rows).unwrap().as_bytes())
        .unwrap();
    let out = act.wait_with_output().unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let printed: Vec<f32> = v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect();
    assert_eq!(printed, want);
    // The same observations as --obs, and one observation on its own.
    let flag = ccqd()
        .arg("act")
        .arg(&dir)
        .args(["--cell", &best.cell.to_string()])
        .arg("--obs")
        .arg(serde_json::to_string(&rows).unwrap())
        .output()
        .unwrap();
    assert!(
        flag.status.success(),
        "{}",
        String::from_utf8_lossy(&flag.stderr)
    );
    assert_eq!(flag.stdout, out.stdout, "--obs prints what stdin gave");
    let one = ccqd()
        .arg("act")
        .arg(&dir)
        .args(["--cell", &best.cell.to_string()])
        .arg("--obs")
        .arg(serde_json::to_string(&rows[0]).unwrap())
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&one.stdout).unwrap();
    assert_eq!(v["actions"].as_array().unwrap().len(), 1);
    for bad in ["[[1, 2]]", "not json", "[[\"a\"]]"] {
        let r = ccqd()
            .arg("act")
            .arg(&dir)
            .args(["--obs", bad])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(
            !r.status.success() && err.contains("observation"),
            "{bad}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }

    // Bad input: typed errors, and the service keeps answering.
    let empty = (0..list.num_cells)
        .find(|c| !list.elites.iter().any(|e| e.cell == *c))
        .expect("a small run leaves some cell empty");
    assert_eq!(
        code(client.params(EliteSelector::Cell(empty)).unwrap_err()),
        ErrorCode::UnknownElite
    );
    assert_eq!(
        code(client.params(EliteSelector::Cell(1_000_000)).unwrap_err()),
        ErrorCode::UnknownElite
    );
    let bad_shape = client.act(EliteSelector::Best, Array::from_f32(vec![2, 5], &[0.0; 10]));
    assert_eq!(code(bad_shape.unwrap_err()), ErrorCode::InvalidShape);
    let mut nan = obs.clone();
    nan[3] = f32::NAN;
    let r = client.act(EliteSelector::Best, Array::from_f32(vec![5, 11], &nan));
    assert_eq!(code(r.unwrap_err()), ErrorCode::InvalidValue);
    let r = client.params(EliteSelector::Nearest(vec![0.1, 0.2]));
    assert_eq!(code(r.unwrap_err()), ErrorCode::InvalidShape);
    assert_eq!(
        client.list().unwrap().elites.len(),
        archive.elites.len(),
        "still serving"
    );

    // The Rust example against the same service (`cargo test --workspace` builds examples).
    let example = ccqd_optimizer::eval::envproc::envserver_binary()
        .unwrap()
        .with_file_name("examples")
        .join("query_policy");
    assert!(
        example.exists(),
        "{} missing: run the suite with cargo test --workspace",
        example.display()
    );
    let out = std::process::Command::new(&example)
        .args(["policy-e2e", &endpoint])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains(&format!("best elite: cell {}", best.cell)),
        "{text}"
    );
}

#[test]
fn a_running_optimizer_serves_its_archive_as_it_grows() {
    let env = EnvServerProcess::start("e2e-policy-live", &["--tasks", "hopper_uni"]);
    let dir = tmp("policy-live");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let run = Killed(
        ccqd()
            .args([
                "run",
                "--task",
                "hopper_uni",
                "--budget",
                "200000",
                "--seed",
                "5",
                "--out",
            ])
            .arg(&dir)
            .args([
                "--env-server",
                &env.endpoint(),
                "--serve",
                &endpoint,
                "--run-id",
                "live",
            ])
            .args(SMALL)
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let s = session(&endpoint);
    let client = client_when_up(&s, "live");
    let start = Instant::now();
    let first = client.list().unwrap().generation;
    loop {
        let l = client.list().unwrap();
        if l.generation >= first + 2 && !l.elites.is_empty() {
            let a = client
                .act(
                    EliteSelector::Best,
                    Array::from_f32(vec![1, 11], &[0.0; 11]),
                )
                .unwrap();
            assert_eq!(a.actions.shape, vec![1, 3]);
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the served generation never advanced"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(run);
}
