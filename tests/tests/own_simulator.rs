//! Your own simulator: a general descriptor on a user model, the task's own
//! episode length, elites that replay to their stored scores, and the
//! errors a newcomer meets first.

use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use ccqd_optimizer::runs::rundir::{ArchiveFile, RunDir};
use ccqd_schemas::messages::env::{AutoresetMode, DescriptorKind, OpenRequest};
use ccqd_schemas::{Array, PROTOCOL_VERSION};
use ccqd_tests::{ccqd, tmp, EnvServerProcess, SMALL};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(name)
}

/// fixtures/cart.{xml,toml}: a cart on a rail, descriptor `max` of (x, speed).
fn cart_server(id: &str) -> EnvServerProcess {
    let (model, task) = (fixture("cart.xml"), fixture("cart.toml"));
    EnvServerProcess::start(
        id,
        &[
            "--model",
            model.to_str().unwrap(),
            "--task",
            task.to_str().unwrap(),
        ],
    )
}

fn run(args: &[&str], out: &Path, server: &EnvServerProcess) -> Output {
    ccqd()
        .arg("run")
        .args(args)
        .arg("--out")
        .arg(out)
        .args(["--env-server", &server.endpoint()])
        .args(SMALL)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn ok(out: Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn archive(dir: &Path) -> ArchiveFile {
    RunDir::read_archive(&dir.join("archive.msgpack")).unwrap()
}

#[test]
fn a_general_descriptor_is_served_clipped_and_optimised_over_the_tasks_episode_length() {
    let server = cart_server("own-cart");
    let session = server.client_session();
    let client = server.client(&session);
    let spec = client.info().unwrap().tasks[0].clone();
    let d = &spec.descriptor;
    assert_eq!(d.kind, DescriptorKind::Max);
    assert_eq!(d.names, ["x", "speed"]);
    assert_eq!(
        (d.low.clone(), d.high.clone()),
        (vec![-0.5, -2.0], vec![0.5, 2.0])
    );

    // Full throttle for a whole episode: the cart passes x = 0.5 and 2 m/s,
    // and the features stop at the bounds.
    let o = client
        .open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: "cart".into(),
            num_envs: 1,
            seed: 0,
            episode_len: None,
            autoreset: AutoresetMode::Disabled,
        })
        .unwrap();
    assert_eq!(o.episode_len, 30);
    client.reset(o.session_id, None).unwrap();
    let mut features = Vec::new();
    for _ in 0..30 {
        let r = client
            .step(o.session_id, Array::from_f32(vec![1, 1], &[1.0]))
            .unwrap();
        features.push(r.features.to_f32().unwrap());
    }
    assert!(features
        .iter()
        .all(|f| (-0.5..=0.5).contains(&f[0]) && (-2.0..=2.0).contains(&f[1])));
    assert_eq!(
        features.last().unwrap(),
        &vec![0.5, 2.0],
        "clipped at the bounds"
    );
    assert!(features[1][0] < 0.5, "not clipped before it gets there");

    // ME on it, the episode length left to the task.
    let dir = tmp("own-cart-run");
    let text = ok(run(
        &["--task", "cart", "--budget", "3000", "--seed", "1"],
        &dir,
        &server,
    ));
    assert!(
        text.contains("episodes of 30 steps (the task's default")
            && text.contains("QD-score offset 15 = reward offset 0.5 x 30 steps"),
        "{text}"
    );
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(
        config.contains("episode_len = 30"),
        "recorded for resume:\n{config}"
    );
    let a = archive(&dir);
    assert_eq!((a.qd_offset, a.episode_len), (15.0, Some(30)));
    assert_eq!(a.task_spec_hash, Some(spec.hash_hex()));
    assert!(a.elites.len() > 1);
    for e in &a.elites {
        assert!((-0.5..=0.5).contains(&e.descriptor[0]) && (-2.0..=2.0).contains(&e.descriptor[1]));
        assert!(e.reset_seed.is_some());
    }
}

#[test]
fn every_elite_replays_from_its_reset_seed_to_exactly_its_stored_fitness() {
    // hopper_uni has reset noise: without the right seed the scores differ.
    let server = EnvServerProcess::start("own-replay", &["--tasks", "hopper_uni"]);
    let dir = tmp("own-replay");
    ok(run(
        &["--task", "hopper_uni", "--budget", "4000", "--seed", "5"],
        &dir,
        &server,
    ));
    let a = archive(&dir);
    assert!(a.elites.len() > 5);
    let out = ok(ccqd()
        .arg("rerun")
        .arg(&dir)
        .args(["--all", "--env-server", &server.endpoint()])
        .output()
        .unwrap());
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), a.elites.len());
    for (line, e) in lines.iter().zip(&a.elites) {
        let row: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(row["cell"], e.cell);
        assert_eq!(row["reset_seed"], e.reset_seed.unwrap());
        // The number as printed (serde_json's own parse may miss the last bit).
        let printed = line
            .split("\"rerun_fitness\":")
            .nth(1)
            .and_then(|rest| rest.split([',', '}']).next())
            .unwrap();
        assert_eq!(printed.parse::<f64>().unwrap(), e.fitness, "{line}");
        assert_eq!(row["identical"], true, "{line}");
    }
    // The policy service hands out the seeds with the elites.
    let best = a
        .elites
        .iter()
        .max_by(|x, y| x.fitness.total_cmp(&y.fitness))
        .unwrap();
    let one = ok(ccqd()
        // `replay`, the command's former name, still runs it.
        .arg("replay")
        .arg(&dir)
        .args(["--env-server", &server.endpoint()])
        .output()
        .unwrap());
    let row: serde_json::Value = serde_json::from_str(one.trim()).unwrap();
    assert_eq!(row["cell"], best.cell);
    assert_eq!(row["identical"], true);
}

#[test]
fn a_task_no_server_has_fails_at_once_saying_where_to_point_and_a_run_dir_says_how_to_go_on() {
    let dir = tmp("own-no-task");
    let start = Instant::now();
    let out = ccqd()
        .args(["run", "--task", "gym_hopper", "--budget", "1000", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        start.elapsed() < Duration::from_secs(30),
        "no waiting for a server that cannot come"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no env server serves task \"gym_hopper\"")
            && err.contains("hopper_uni, walker2d_uni")
            && err.contains("--env-server tcp/HOST:PORT"),
        "{err}"
    );

    // The directory it left did no generation: a plain re-run goes ahead.
    let server = cart_server("own-rerun");
    let args = ["--task", "cart", "--budget", "600", "--seed", "2"];
    ok(run(&args, &dir, &server));
    let rows = |d: &Path| {
        std::fs::read_to_string(d.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .count()
    };
    let first = rows(&dir);
    assert!(first >= 1);
    // One that holds a run is refused with what to do; --overwrite starts over.
    let out = run(&args, &dir, &server);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("already holds a run")
            && err.contains("ccqd resume")
            && err.contains("--overwrite"),
        "{err}"
    );
    let again = ok(run(&[&args[..], &["--overwrite"]].concat(), &dir, &server));
    assert!(again.contains("run finished"));
    assert_eq!(
        rows(&dir),
        first,
        "the same run again, not appended to the old one"
    );
}

#[test]
fn fixed_resets_evaluate_every_batch_position_from_one_state_for_the_whole_run() {
    let server = EnvServerProcess::start("own-fixed", &["--tasks", "hopper_uni"]);
    let seeds_of = |mode: &str| {
        let dir = tmp(&format!("own-reset-{mode}"));
        ok(run(
            &[
                "--task",
                "hopper_uni",
                "--budget",
                "6000",
                "--seed",
                "4",
                "--set",
                &format!("eval.reset=\"{mode}\""),
            ],
            &dir,
            &server,
        ));
        let a = archive(&dir);
        let elites = a.elites.len();
        let mut seeds: Vec<u64> = a.elites.iter().map(|e| e.reset_seed.unwrap()).collect();
        seeds.sort_unstable();
        seeds.dedup();
        (seeds, elites, dir)
    };
    let (fixed, elites, dir) = seeds_of("fixed");
    let batch = 32; // SMALL's me.batch_size and init_size
    let want = ccqd_optimizer::qd::seeds::fixed_reset_seeds(4, batch);
    assert!(
        fixed.iter().all(|s| want.contains(s)),
        "the run's fixed seeds"
    );
    let rows = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    assert!(rows.lines().count() >= 2, "several generations");
    assert!(fixed.len() <= batch && elites > 0);
    // Fresh noise: every evaluation its own seed.
    let (fresh, fresh_elites, _) = seeds_of("fresh");
    assert_eq!(fresh.len(), fresh_elites);
    assert!(fresh.iter().all(|s| !want.contains(s)));
}
