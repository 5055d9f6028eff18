//! Many env servers at once, and the faults a fleet must survive: a run
//! spread over several servers, or losing one mid-generation, or talking to
//! one that replies garbage or too slowly, ends with the archive of a run
//! on one healthy server.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

use ccqd_optimizer::runs::rundir::{ArchiveFile, RunDir};
use ccqd_tests::{
    ccqd, faulty_server, tmp, wait_for_checkpoint, EnvServerProcess, SMALL, SMALL_PGA,
};

const BUDGET: &str = "40000";

/// `ccqd run` of small PGA-ME (it keeps transitions, so their order across
/// servers matters too) on hopper_uni against `servers`.
fn run_on(out: &Path, servers: &[&EnvServerProcess], extra: &[&str]) -> Command {
    let mut c = ccqd();
    c.args([
        "run",
        "--task",
        "hopper_uni",
        "--budget",
        BUDGET,
        "--seed",
        "11",
    ])
    .arg("--out")
    .arg(out)
    .args(SMALL)
    .args(SMALL_PGA)
    .args(extra)
    .env("RUST_LOG", "info,zenoh=warn")
    .stdout(Stdio::null())
    .stderr(Stdio::piped());
    // Short limits unless the test sets its own.
    for (flag, value) in [("--env-timeout", "3"), ("--env-wait", "20")] {
        if !extra.contains(&flag) {
            c.args([flag, value]);
        }
    }
    for s in servers {
        c.args(["--env-server", &s.endpoint()]);
    }
    c
}

fn finish(mut c: Command) -> (Output, String) {
    let out = c.output().unwrap();
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "run failed:\n{log}");
    (out, log)
}

fn archive(dir: &Path) -> ArchiveFile {
    RunDir::read_archive(&dir.join("archive.msgpack")).unwrap()
}

/// The reference: the same run on one healthy server (computed once).
fn reference() -> &'static ArchiveFile {
    static REF: OnceLock<ArchiveFile> = OnceLock::new();
    REF.get_or_init(|| {
        let server = EnvServerProcess::start("fleet-ref", &["--tasks", "hopper_uni"]);
        let out = tmp("fleet-ref");
        finish(run_on(&out, &[&server], &[]));
        archive(&out)
    })
}

/// Episodes each server evaluated, from the run's summary log lines.
fn episodes_by_server(log: &str) -> Vec<(String, u64)> {
    log.lines()
        .filter(|l| l.contains("env server summary"))
        .map(|l| {
            let field = |name: &str| {
                let at = l.find(&format!("{name}=")).unwrap() + name.len() + 1;
                l[at..].split_whitespace().next().unwrap().to_string()
            };
            (field("server"), field("episodes").parse().unwrap())
        })
        .collect()
}

fn assert_same_archive(dir: &Path, what: &str) {
    let got = archive(dir);
    let want = reference();
    assert_eq!(got.elites.len(), want.elites.len(), "{what}: archive size");
    assert!(
        &got == want,
        "{what}: the archive differs from the one-server run"
    );
}

#[test]
fn a_run_over_two_servers_uses_both_and_ends_with_the_one_server_archive() {
    let a = EnvServerProcess::start("fleet-two-a", &["--tasks", "hopper_uni", "--threads", "1"]);
    let b = EnvServerProcess::start("fleet-two-b", &["--tasks", "hopper_uni", "--threads", "1"]);
    let out = tmp("fleet-two");
    let (_, log) = finish(run_on(&out, &[&a, &b], &[]));
    let used = episodes_by_server(&log);
    assert_eq!(used.len(), 2, "two servers joined:\n{log}");
    assert!(
        used.iter().all(|(_, e)| *e > 100),
        "both evaluated episodes: {used:?}"
    );
    assert_same_archive(&out, "two servers");
}

/// Two healthy servers and a run with `extra` flags end with the one-server archive.
fn two_servers_give_the_reference(name: &str, extra: &[&str], what: &str) -> String {
    let a = EnvServerProcess::start(&format!("{name}-a"), &["--tasks", "hopper_uni"]);
    let b = EnvServerProcess::start(&format!("{name}-b"), &["--tasks", "hopper_uni"]);
    let out = tmp(name);
    let (_, log) = finish(run_on(&out, &[&a, &b], extra));
    assert_same_archive(&out, what);
    log
}

#[test]
fn server_side_rollouts_end_with_the_step_by_step_archive() {
    two_servers_give_the_reference("fleet-roll", &["--server-rollouts"], "server-side rollouts");
}

#[test]
fn pipelined_steps_end_with_the_lock_step_archive() {
    // Each server with two half-shares in flight: four sessions.
    let log = two_servers_give_the_reference("fleet-pipe", &["--pipeline"], "pipelined steps");
    assert!(
        log.contains("two half-batches in flight"),
        "the run pipelines its steps:\n{log}"
    );
}

#[test]
fn pipelined_evaluation_keeps_two_sessions_per_server_and_matches_lock_step() {
    use ccqd_optimizer::policy::{LayoutInit, MlpLayout, PolicyLayout};
    use ccqd_optimizer::runs::run::{self, EnvSource};
    use rand::SeedableRng;
    let server = EnvServerProcess::start("fleet-lanes", &["--tasks", "hopper_uni"]);
    let cfg = ccqd_optimizer::runs::config::resolve(
        "cpu",
        None,
        &[ccqd_optimizer::runs::config::parse_override("task=hopper_uni").unwrap()],
    )
    .unwrap();
    let source = EnvSource {
        endpoints: vec![server.endpoint()],
        zenoh_config: None,
        fleet: ccqd_optimizer::eval::fleet::FleetOptions {
            only: vec!["fleet-lanes".into()],
            ..Default::default()
        },
        server_rollouts: false,
        pipeline: false,
    };
    let layout = PolicyLayout::Mlp(MlpLayout::new(11, &[8], 3));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let params: Vec<Vec<f32>> = (0..9).map(|_| layout.init(&mut rng)).collect();
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let seeds: Vec<u64> = (0..9).collect();
    let mut lock = run::evaluator(&source, &cfg).unwrap();
    lock.keep_transitions = true;
    let want = lock.evaluate(&layout, &refs, &seeds).unwrap();
    let mut piped = run::evaluator(&source, &cfg).unwrap();
    piped.keep_transitions = true;
    piped.lanes = 2;
    let got = piped.evaluate(&layout, &refs, &seeds).unwrap();
    let sessions = &piped.fleet().member(0).sessions;
    assert!(
        sessions.len() == 2 && sessions.iter().all(|s| s.is_some_and(|(_, n)| n >= 4)),
        "two half-shares (5 + 4 envs), each on its own session: {sessions:?}"
    );
    assert_eq!(got.fitness, want.fitness);
    assert_eq!(got.descriptors, want.descriptors);
    assert_eq!(got.env_steps, want.env_steps);
    assert!(
        got.transitions == want.transitions,
        "transitions in one server's order"
    );
}

/// A healthy server and one that exits without replying at its 300th step
/// request (mid-generation): the run, with `extra` flags, logs the lost
/// share's rerun and ends with the one-server archive.
fn a_dying_server_changes_nothing(name: &str, extra: &[&str]) {
    let good = EnvServerProcess::start(&format!("{name}-good"), &["--tasks", "hopper_uni"]);
    let bad = format!("{name}-bad");
    let dying = faulty_server(
        &bad,
        &["--tasks", "hopper_uni", "--fault", "exit", "--after", "300"],
    );
    let out = tmp(name);
    let (_, log) = finish(run_on(&out, &[&good, &dying], extra));
    assert!(
        log.contains(&bad) && log.contains("rerunning its"),
        "the lost share is rerun, with a log line:\n{log}"
    );
    assert_same_archive(
        &out,
        &format!("a server exiting mid-generation ({extra:?})"),
    );
}

#[test]
fn a_server_dying_mid_generation_changes_nothing() {
    a_dying_server_changes_nothing("fleet-die", &[]);
}

#[test]
fn a_server_dying_under_pipelined_steps_changes_nothing() {
    // Both halves of its share are rerun.
    a_dying_server_changes_nothing("fleet-pipe-die", &["--pipeline"]);
}

#[test]
fn a_server_killed_while_the_run_goes_on_changes_nothing() {
    let good = EnvServerProcess::start("fleet-kill-good", &["--tasks", "hopper_uni"]);
    let mut victim = EnvServerProcess::start("fleet-kill-victim", &["--tasks", "hopper_uni"]);
    let out = tmp("fleet-kill");
    let mut child = run_on(&out, &[&good, &victim], &[]).spawn().unwrap();
    // SIGKILL the second server once the run is a few generations in.
    wait_for_checkpoint(&out, 3, Some(&mut child));
    victim.kill();
    let out_put = child.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&out_put.stderr);
    assert!(out_put.status.success(), "run failed:\n{log}");
    assert!(
        log.contains("env server left") || log.contains("rerunning its"),
        "{log}"
    );
    assert_same_archive(&out, "a server killed mid-run");
}

/// A run beside a healthy server and one that starts `fault` after 50
/// steps: returns the log line about the faulty one, checks that its share
/// was rerun and that the run ends with the one-server archive.
fn bad_replies_are_rerun(name: &str, fault: &str) -> String {
    let good = EnvServerProcess::start(&format!("{name}-good"), &["--tasks", "hopper_uni"]);
    let bad_id = format!("{name}-bad");
    let bad = faulty_server(
        &bad_id,
        &["--tasks", "hopper_uni", "--fault", fault, "--after", "50"],
    );
    let out = tmp(name);
    let (_, log) = finish(run_on(&out, &[&good, &bad], &[]));
    let line = log
        .lines()
        .find(|l| l.contains(&bad_id) && l.contains("env server failed"))
        .unwrap_or_else(|| panic!("no log line about the {fault} server:\n{log}"))
        .to_string();
    assert!(line.contains("rerunning its"), "{line}");
    assert_same_archive(&out, &format!("a server with fault {fault}"));
    line
}

#[test]
fn a_server_replying_garbage_is_skipped_with_a_clear_log_line() {
    bad_replies_are_rerun("fleet-garbage", "garbage");
}

#[test]
fn a_server_reporting_non_finite_features_is_a_bad_reply_and_its_share_is_rerun() {
    let line = bad_replies_are_rerun("fleet-nan", "nan-features");
    assert!(
        line.contains("descriptors must be finite") && line.contains("foot_geom"),
        "the log names the feature: {line}"
    );
}

#[test]
fn a_server_too_slow_to_answer_times_out_and_its_share_is_rerun() {
    let good = EnvServerProcess::start("fleet-slow-good", &["--tasks", "hopper_uni"]);
    let slow = faulty_server(
        "fleet-slow-bad",
        &[
            "--tasks",
            "hopper_uni",
            "--fault",
            "stall",
            "--after",
            "50",
            "--stall-ms",
            "5000",
        ],
    );
    let out = tmp("fleet-slow");
    let (_, log) = finish(run_on(&out, &[&good, &slow], &["--env-timeout", "1"]));
    let line = log
        .lines()
        .find(|l| l.contains("fleet-slow-bad") && l.contains("env server failed"))
        .unwrap_or_else(|| panic!("no log line about the slow server:\n{log}"));
    assert!(line.contains("no reply") && line.contains("1s"), "{line}");
    assert_same_archive(&out, "a too-slow server");
}

#[test]
fn with_every_server_gone_the_run_stops_with_a_clear_error_and_resumes_on_a_new_one() {
    let dying = faulty_server(
        "fleet-alone-bad",
        &["--tasks", "hopper_uni", "--fault", "exit", "--after", "300"],
    );
    let out = tmp("fleet-alone");
    let mut c = run_on(&out, &[&dying], &["--env-wait", "2"]);
    let o = c.output().unwrap();
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "no server left: the run must stop");
    assert!(
        log.contains("no usable env server") && log.contains("ccqd resume"),
        "the error says what happened and what to do:\n{log}"
    );
    // A new server appears; the run resumes from its last checkpoint.
    let fresh = EnvServerProcess::start("fleet-alone-new", &["--tasks", "hopper_uni"]);
    let mut c = ccqd();
    c.args(["resume"])
        .arg(&out)
        .args(["--env-server", &fresh.endpoint()]);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_same_archive(&out, "stopped, then resumed on a new server");
}

#[test]
fn the_optimizer_killed_mid_run_resumes_on_two_servers_to_the_same_archive() {
    let a = EnvServerProcess::start("fleet-opt-a", &["--tasks", "hopper_uni"]);
    let b = EnvServerProcess::start("fleet-opt-b", &["--tasks", "hopper_uni"]);
    let out = tmp("fleet-opt-kill");
    let mut child = run_on(&out, &[&a, &b], &[]).spawn().unwrap();
    wait_for_checkpoint(&out, 3, Some(&mut child));
    child.kill().unwrap();
    child.wait().unwrap();
    let dir = RunDir { path: out.clone() };
    let saved = dir.load_checkpoint().unwrap().unwrap();
    let mut resume = ccqd();
    resume.arg("resume").arg(&out);
    for s in [&a, &b] {
        resume.args(["--env-server", &s.endpoint()]);
    }
    let o = resume.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Nothing before the checkpoint was lost or repeated.
    let done = dir.load_checkpoint().unwrap().unwrap();
    assert_eq!(done.rows[..saved.rows.len()], saved.rows[..]);
    assert_eq!(done.rows.len() as u64, done.generation);
    assert_same_archive(&out, "the optimizer killed and resumed");
}

#[test]
fn a_server_appearing_mid_run_joins_and_changes_nothing() {
    let first = EnvServerProcess::start("fleet-join-first", &["--tasks", "hopper_uni"]);
    let out = tmp("fleet-join");
    let mut child = run_on(&out, &[&first], &[]).spawn().unwrap();
    wait_for_checkpoint(&out, 1, Some(&mut child));
    // A second server joins the running network through the first one.
    let _late = EnvServerProcess::start(
        "fleet-join-late",
        &["--tasks", "hopper_uni", "--connect", &first.endpoint()],
    );
    let o = child.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{log}");
    let used = episodes_by_server(&log);
    let late = used.iter().find(|(id, _)| id == "fleet-join-late");
    assert!(
        late.is_some_and(|(_, e)| *e > 0),
        "the late server joined and evaluated episodes: {used:?}\n{log}"
    );
    assert_same_archive(&out, "a server joining mid-run");
}
