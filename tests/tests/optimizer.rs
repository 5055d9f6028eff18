//! `ccqd run` / `ccqd resume` as separate processes against env servers.

use std::path::Path;
use std::process::{Command, Stdio};

use ccqd_optimizer::runs::rundir::RunDir;
use ccqd_tests::{ccqd, tmp, wait_for_checkpoint, EnvServerProcess, SMALL, SMALL_PGA};

fn qd_scores(dir: &Path) -> Vec<f64> {
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    csv.lines()
        .skip(1)
        .map(|l| l.split(',').nth(3).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn a_short_me_run_across_two_processes_raises_the_qd_score() {
    let server = EnvServerProcess::start("e2e-me", &["--tasks", "hopper_uni"]);
    let out = tmp("me-run");
    let status = ccqd()
        .args([
            "run",
            "--task",
            "hopper_uni",
            "--algo",
            "me",
            "--budget",
            "30000",
            "--seed",
            "1",
            "--out",
            out.to_str().unwrap(),
            "--env-server",
            &server.endpoint(),
        ])
        .args(SMALL)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let qd = qd_scores(&out);
    assert!(qd.len() >= 3, "{qd:?}");
    assert!(qd.last().unwrap() > &qd[0], "QD-score did not rise: {qd:?}");
    assert!(
        qd.windows(2).all(|w| w[1] >= w[0]),
        "QD-score never falls under elitism: {qd:?}"
    );
    let archive = RunDir::read_archive(&out.join("archive.msgpack")).unwrap();
    assert_eq!(archive.task, "hopper_uni");
    assert!(!archive.elites.is_empty());
    assert!(archive
        .elites
        .iter()
        .all(|e| e.params.len() == archive.layout.num_params()));
    let jsonl = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(jsonl.lines().count(), qd.len());
}

/// `ccqd run` of the SMALL configuration (plus `extra`) on hopper_uni, seed 7, into `out`.
fn small_run(budget: &str, out: &Path, extra: &[&str]) -> Command {
    let mut c = ccqd();
    c.args([
        "run",
        "--task",
        "hopper_uni",
        "--budget",
        budget,
        "--seed",
        "7",
        "--out",
        out.to_str().unwrap(),
    ])
    .args(SMALL)
    .args(extra);
    c
}

#[test]
fn a_killed_and_resumed_me_run_ends_with_the_archive_of_an_uninterrupted_one() {
    kill_and_resume("me", &[]);
}

/// PGA-ME's checkpoint holds the critics, the greedy actor, their Adam
/// states and the replay buffer: without any of them the resumed run would
/// diverge from the uninterrupted one.
#[test]
fn a_killed_and_resumed_pga_me_run_ends_with_the_archive_of_an_uninterrupted_one() {
    kill_and_resume("pga", &SMALL_PGA);
}

/// Small runs of another gradient-based `algo`: the SMALL_PGA critics and
/// steps, plus `sets` (its own counts).
fn small_gradient(algo: &'static str, sets: &[&'static str]) -> Vec<&'static str> {
    let mut args = SMALL_PGA[..SMALL_PGA.len() - 2].to_vec();
    for set in sets {
        args.extend(["--set", set]);
    }
    args.extend(["--algo", algo]);
    args
}

/// Small QD-PG runs: 8 + 8 PG offspring.
fn small_qdpg() -> Vec<&'static str> {
    small_gradient(
        "qd-pg",
        &["qdpg.quality_offspring=8", "qdpg.diversity_offspring=8"],
    )
}

/// QD-PG's checkpoint holds both critics and greedy actors, the replay
/// buffer with its state descriptors, and the novelty archive. Server-side
/// rollouts carry the same state descriptors as steps: the run ends with
/// the same archive either way.
#[test]
fn a_killed_and_resumed_qd_pg_run_ends_with_the_archive_of_an_uninterrupted_one() {
    let whole = kill_and_resume("qdpg", &small_qdpg());
    let rolled = tmp("qdpg-rollouts");
    let st = small_run("60000", &rolled, &small_qdpg())
        .arg("--server-rollouts")
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let a = RunDir::read_archive(&whole.join("archive.msgpack")).unwrap();
    let b = RunDir::read_archive(&rolled.join("archive.msgpack")).unwrap();
    assert!(a == b, "server-side rollouts changed the QD-PG run");
}

/// OMG-MEGA's checkpoint holds the fitness and descriptor critics, the
/// greedy actor, their Adam states and the replay buffer with its state
/// descriptors.
#[test]
fn a_killed_and_resumed_omg_mega_run_ends_with_the_archive_of_an_uninterrupted_one() {
    // 8 arborescence offspring.
    kill_and_resume("omg", &small_gradient("omg-mega", &["omg.offspring=8"]));
}

/// PBT-ME's checkpoint holds every agent (actor, critics, temperature,
/// hyperparameters, its own replay buffer) and every archived elite's
/// agent; its agents' training episodes are seeded, so they rerun alike.
#[test]
fn a_killed_and_resumed_pbt_me_run_ends_with_the_archive_of_an_uninterrupted_one() {
    // 10 agents (one top agent to copy), 22 children, one training episode each.
    kill_and_resume(
        "pbt",
        &small_gradient(
            "pbt-me",
            &[
                "pbt.agents=10",
                "pbt.ga_offspring=22",
                "pbt.train_episodes=1",
                "pbt.replay_capacity=20000",
            ],
        ),
    );
}

/// Small DCRL-ME runs: 8 conditioned PG offspring and 4 injected actors,
/// small critics and few steps.
fn small_dcrl() -> Vec<&'static str> {
    small_gradient(
        "dcrl-me",
        &[
            "dcrl.pg_offspring=8",
            "dcrl.ai_offspring=4",
            "dcrl.critic_steps=20",
            "dcrl.pg_steps=5",
            "dcrl.batch_size=64",
            "dcrl.replay_capacity=20000",
        ],
    )
}

/// DCRL-ME's checkpoint holds the conditioned critics and actor, their
/// Adam states and the replay buffer of conditioned transitions.
#[test]
fn a_killed_and_resumed_dcrl_me_run_ends_with_the_archive_of_an_uninterrupted_one() {
    kill_and_resume("dcrl", &small_dcrl());
}

/// DCG-ME's settings: no injected actors, and 4 episodes of the
/// conditioned actor per generation that only feed the buffer, their
/// steps spent from the budget.
#[test]
fn a_killed_and_resumed_dcg_me_run_ends_as_an_uninterrupted_one_and_spends_its_actor_steps() {
    let mut args = small_dcrl();
    args.extend([
        "--set",
        "dcrl.ai_offspring=0",
        "--set",
        "dcrl.actor_episodes=4",
    ]);
    let whole = kill_and_resume("dcg", &args);
    // The same first generation without actor episodes: the same 32
    // random policies and archive, fewer steps spent.
    let plain = tmp("dcg-plain");
    let mut plain_args = small_dcrl();
    plain_args.extend(["--set", "dcrl.ai_offspring=0", "--set", "max_generations=1"]);
    let st = small_run("60000", &plain, &plain_args)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let first = |dir: &Path| -> serde_json::Value {
        let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        serde_json::from_str(text.lines().next().unwrap()).unwrap()
    };
    let (with, without) = (first(&whole), first(&plain));
    assert_eq!(with["qd_score"], without["qd_score"]);
    let steps = |v: &serde_json::Value| v["env_steps"].as_u64().unwrap();
    assert!(steps(&with) > steps(&without), "{with} vs {without}");
}

/// Small CCQD runs: 4 representations, small critics and PeVFAs.
const SMALL_CCQD: [&str; 18] = [
    "--set",
    "td3.critic_hidden=[32, 32]",
    "--set",
    "td3.batch_size=64",
    "--set",
    "ccqd.n_reps=4",
    "--set",
    "ccqd.pg_offspring=8",
    "--set",
    "ccqd.train_steps=10",
    "--set",
    "ccqd.pg_steps=5",
    "--set",
    "ccqd.pevfa_hidden=[32]",
    "--set",
    "ccqd.replay_capacity=20000",
    "--algo",
    "ccqd",
];

/// CCQD's checkpoint holds every representation's critics, PeVFAs, greedy
/// part, targets, Adam states, the associations and the replay buffer.
#[test]
fn a_killed_and_resumed_ccqd_run_ends_with_the_archive_of_an_uninterrupted_one() {
    let whole = kill_and_resume("ccqd", &SMALL_CCQD);
    // Every elite carries its association; `ccqd reps` counts them.
    let archive = RunDir::read_archive(&whole.join("archive.msgpack")).unwrap();
    assert!(archive
        .elites
        .iter()
        .all(|e| e.association.is_some_and(|a| a < 4)));
    let out = ccqd().arg("reps").arg(&whole).output().unwrap();
    assert!(out.status.success());
    let counts: usize = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse::<usize>().unwrap())
        .sum();
    assert_eq!(counts, archive.elites.len());
    // The report draws the archive by representation too (Figure 4b).
    let st = ccqd()
        .arg("report")
        .arg(&whole)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let fig = whole.join("report").join("representations.png");
    assert!(std::fs::metadata(&fig).unwrap().len() > 1000);
    assert!(
        std::fs::read_to_string(whole.join("report").join("report.md"))
            .unwrap()
            .contains("representations.png")
    );
}

/// Runs once whole and once killed + resumed; checks they end equal and
/// returns the uninterrupted run's directory.
fn kill_and_resume(name: &str, extra: &[&str]) -> std::path::PathBuf {
    let budget = "60000";
    let whole = tmp(&format!("{name}-whole"));
    let st = small_run(budget, &whole, extra)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());

    let cut = tmp(&format!("{name}-cut"));
    let mut child = small_run(budget, &cut, extra)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once a checkpoint of generation >= 3 exists (bounded wait).
    wait_for_checkpoint(&cut, 3, Some(&mut child));
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !cut.join("archive.msgpack").exists(),
        "killed before the end"
    );
    let st = ccqd()
        .args(["resume", cut.to_str().unwrap()])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());

    let a = RunDir::read_archive(&whole.join("archive.msgpack")).unwrap();
    let b = RunDir::read_archive(&cut.join("archive.msgpack")).unwrap();
    assert_eq!(a.elites.len(), b.elites.len());
    assert!(a == b, "resumed archive differs from the uninterrupted one");
    // The metrics have one row per generation, none duplicated by the resume.
    let (qa, qb) = (qd_scores(&whole), qd_scores(&cut));
    assert_eq!(qa, qb);
    assert!(qa.last().unwrap() > &qa[0], "QD-score did not rise: {qa:?}");
    whole
}

/// PGA-ME on a Dominated Novelty Search population (`archive.kind =
/// "dns"`): its checkpoint holds the population, so a killed and resumed
/// run ends as the uninterrupted one; the archive file says it is a
/// population, each elite placed in its descriptor's CVT cell.
#[test]
fn a_killed_and_resumed_pga_me_run_on_a_dns_population_ends_as_an_uninterrupted_one() {
    let mut extra = SMALL_PGA.to_vec();
    extra.extend(["--set", "archive.kind=\"dns\"", "--set", "archive.dns_k=3"]);
    let whole = kill_and_resume("pga-me-dns", &extra);
    let a = RunDir::read_archive(&whole.join("archive.msgpack")).unwrap();
    assert_eq!(
        a.competition,
        ccqd_schemas::archive::Competition::Dominated { k: 3 }
    );
    assert_eq!(a.format_version, 2);
    // The population fills its 64 slots (the first generation alone has 32).
    assert_eq!(a.elites.len(), 64);
    for e in &a.elites {
        assert_eq!(e.cell as usize, a.tessellation.cell_of(&e.descriptor));
    }
    // QD-score and coverage are those of the fittest per cell.
    let mut best: std::collections::BTreeMap<u32, f64> = Default::default();
    for e in &a.elites {
        let b = best.entry(e.cell).or_insert(f64::NEG_INFINITY);
        *b = b.max(e.fitness);
    }
    let row: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(whole.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .last()
            .unwrap(),
    )
    .unwrap();
    let qd: f64 = best.values().map(|f| f + a.qd_offset).sum();
    assert!(
        (row["qd_score"].as_f64().unwrap() - qd).abs() < 1e-6 * qd.abs().max(1.0),
        "{row}"
    );
    assert_eq!(
        row["coverage"].as_f64().unwrap(),
        100.0 * best.len() as f64 / 64.0
    );
    assert_eq!(row["archive_size"].as_u64().unwrap(), 64);
}

/// Per-slot emitter state follows a DNS population's solutions: CCQD's
/// associations (every elite keeps one) and PBT-ME's agents (its ask fails
/// on a slot whose elite has none), over generations that replace members.
#[test]
fn ccqd_and_pbt_me_on_a_dns_population_keep_their_per_slot_state() {
    let dns = [
        "--set",
        "archive.kind=\"dns\"",
        "--set",
        "max_generations=4",
    ];
    let pbt = small_gradient(
        "pbt-me",
        &[
            "pbt.agents=10",
            "pbt.ga_offspring=22",
            "pbt.train_episodes=1",
            "pbt.replay_capacity=20000",
        ],
    );
    for (name, args) in [("ccqd", SMALL_CCQD.to_vec()), ("pbt-me", pbt)] {
        let out = tmp(&format!("dns-{name}"));
        let st = small_run("1000000", &out, &args)
            .args(dns)
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success(), "{name}");
        let a = RunDir::read_archive(&out.join("archive.msgpack")).unwrap();
        assert_eq!(a.elites.len(), 64, "{name}: the population is full");
        if name == "ccqd" {
            assert!(a.elites.iter().all(|e| e.association.is_some()));
        }
        let _ = std::fs::remove_dir_all(&out);
    }
}

#[test]
fn an_invalid_config_names_the_field() {
    let out = ccqd()
        .args([
            "run",
            "--set",
            "me.batch_sise=3",
            "--out",
            tmp("bad").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("batch_sise") && err.contains("batch_size"),
        "{err}"
    );
    let out = ccqd()
        .args([
            "run",
            "--algo",
            "cmaes",
            "--out",
            tmp("bad2").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("cmaes") && err.contains("pga-me"),
        "{err}"
    );
    // A device this build cannot open is refused before anything starts.
    let dir = tmp("bad3");
    let out = ccqd()
        .args([
            "run",
            "--algo",
            "pga-me",
            "--device",
            "cuda",
            "--out",
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("built without CUDA") && err.contains("cpu"),
        "{err}"
    );
    assert!(!dir.exists(), "no run directory for a refused config");
    let out = ccqd()
        .args([
            "run",
            "--device",
            "tpu",
            "--out",
            tmp("bad4").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("tpu"), "{err}");
}

/// `ccqd resume` after hand-editing `config.toml`: a longer budget goes on
/// from the checkpoint; a changed network is refused with the field named,
/// the checkpoint untouched (it would otherwise be ignored in part: the
/// checkpoint's policies keep their sizes).
#[test]
fn a_resume_takes_a_longer_budget_but_refuses_a_changed_network() {
    let dir = tmp("edited");
    let st = small_run("3000", &dir, &[])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let config = dir.join("config.toml");
    let original = std::fs::read_to_string(&config).unwrap();
    let checkpoint = std::fs::read(dir.join("checkpoint.msgpack")).unwrap();
    let resume = || {
        ccqd()
            .args(["resume", dir.to_str().unwrap()])
            .env_remove("RUST_BACKTRACE")
            .output()
            .unwrap()
    };

    let edited = original.replacen("hidden = [16, 16]", "hidden = [8]", 1);
    assert_ne!(edited, original, "the policy's sizes are in the config");
    std::fs::write(&config, &edited).unwrap();
    let out = resume();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("policy.hidden [16, 16] -> [8]") && err.contains("budget"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(
        std::fs::read(dir.join("checkpoint.msgpack")).unwrap(),
        checkpoint
    );

    // A checkpoint from before configs were recorded (no `config` key at
    // all: an absent one is not written): the policies' layout is what can
    // still be checked, and is.
    let (run_dir, _) = RunDir::open(&dir).unwrap();
    let mut state = run_dir.load_checkpoint().unwrap().unwrap();
    state.config = None;
    run_dir.write_checkpoint(&state).unwrap();
    let out = resume();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("makes mlp [11, 8, 3] policies, the checkpoint's are mlp [11, 16, 16, 3]"),
        "{err}"
    );

    let generations = qd_scores(&dir).len();
    let longer = original
        .replacen("budget = 3000", "budget = 6000", 1)
        .replacen("checkpoint_every = 1", "checkpoint_every = 2", 1);
    assert_eq!(longer.lines().filter(|l| !original.contains(l)).count(), 2);
    std::fs::write(&config, &longer).unwrap();
    let out = resume();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(qd_scores(&dir).len() > generations);
}

/// A critic that diverges (a learning rate of 1e30) stops the run with
/// the reason, once, and exit code 2: no panic, no NaN policy archived.
#[test]
fn a_diverging_critic_stops_the_run_with_a_clear_error() {
    let dir = tmp("diverge");
    let out = small_run("4000", &dir, &SMALL_PGA)
        .args(["--set", "td3.critic_lr=1e30"])
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert_eq!(err.matches("training diverged").count(), 1, "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!dir.join("archive.msgpack").exists(), "{err}");
}

#[test]
fn a_study_runs_every_combination_two_at_a_time_and_writes_its_tables() {
    let out = tmp("study");
    // `ccqd study` of hopper_uni at 4000 steps with the small sizes of every algorithm.
    let study_command = |algos: &str, seeds: &str, jobs: &str, extra: &[&str]| {
        let mut c = ccqd();
        c.args([
            "study",
            "--tasks",
            "hopper_uni",
            "--algos",
            algos,
            "--seeds",
            seeds,
        ])
        .args(extra)
        .args(["--budget", "4000", "--jobs", jobs, "--out"])
        .arg(&out)
        .args(SMALL)
        .args(&SMALL_PGA[..SMALL_PGA.len() - 2])
        .args(&SMALL_CCQD[..SMALL_CCQD.len() - 2])
        .stdout(Stdio::null());
        c
    };
    let study_with = |algos: &str, seeds: &str, jobs: &str, extra: &[&str]| {
        study_command(algos, seeds, jobs, extra).status().unwrap()
    };
    let study = |algos: &str, seeds: &str, jobs: &str| study_with(algos, seeds, jobs, &[]);
    assert!(study("me,pga-me,ccqd", "2", "2").success());
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    let want = [
        "hopper_uni,me,1",
        "hopper_uni,me,2",
        "hopper_uni,pga-me,1",
        "hopper_uni,pga-me,2",
        "hopper_uni,ccqd,1",
        "hopper_uni,ccqd,2",
    ];
    assert_eq!(rows.len(), 6, "{csv}");
    for (row, w) in rows.iter().zip(want) {
        assert!(
            row.starts_with(w),
            "rows in task/algorithm/seed order: {csv}"
        );
    }
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(summary.contains("p vs CCQD") && summary.contains("Time to reach PGA-ME"));
    assert!(out.join("comparison.png").exists());
    // A finished run is its config.toml and metrics.jsonl: without its
    // checkpoint and archive (copied in from another host) it is reused as it
    // was and the tables come out the same.
    let copied = out.join("hopper_uni/pga-me/s2");
    std::fs::remove_file(copied.join("checkpoint.msgpack")).unwrap();
    std::fs::remove_file(copied.join("archive.msgpack")).unwrap();
    assert!(study("me,pga-me,ccqd", "2", "2").success());
    assert!(!copied.join("checkpoint.msgpack").exists(), "rerun");
    assert_eq!(
        std::fs::read_to_string(out.join("summary.md")).unwrap(),
        summary
    );
    assert_eq!(
        std::fs::read_to_string(out.join("results.csv")).unwrap(),
        csv
    );
    // Finished runs are reused, not rerun.
    let archive = out.join("hopper_uni/me/s1/archive.msgpack");
    let before = std::fs::metadata(&archive).unwrap().modified().unwrap();
    assert!(study("me", "1", "1").success());
    assert_eq!(
        std::fs::metadata(&archive).unwrap().modified().unwrap(),
        before
    );
    // A finished run under another setting is refused, the setting named.
    let other = study_command("me", "1", "1", &["--set", "me.iso_sigma=0.02"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success(), "{err}");
    assert!(err.contains("me.iso_sigma 0.005 -> 0.02"), "{err}");
    // A variant arm runs beside them with its own overrides, in its own directory.
    let arm = [
        "--arm",
        "me-wide=me me.iso_sigma=0.015625",
        "--arm-tasks",
        "hopper_uni",
    ];
    assert!(study_with("me", "1", "1", &arm).success());
    let config = std::fs::read_to_string(out.join("hopper_uni/me-wide/s1/config.toml")).unwrap();
    assert!(config.contains("label = \"me-wide\""), "{config}");
    assert!(config.contains("iso_sigma = 0.015625"), "{config}");
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert!(
        csv.lines()
            .nth(2)
            .unwrap()
            .starts_with("hopper_uni,me-wide,1,"),
        "{csv}"
    );
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(
        summary.contains("- `me-wide`: me with `me.iso_sigma=0.015625` (on hopper_uni)"),
        "{summary}"
    );
    assert_eq!(
        std::fs::metadata(&archive).unwrap().modified().unwrap(),
        before
    );
    // A bad arm is refused before anything runs.
    let bad = ccqd()
        .args([
            "study",
            "--tasks",
            "hopper_uni",
            "--algos",
            "me",
            "--arm",
            "ccqd=ccqd",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("an algorithm's own arm"));
}

/// A local env server that the dynamic loader cannot start (libmujoco
/// missing: exit status 127) is explained, with where the library belongs.
#[test]
fn a_local_env_server_without_libmujoco_is_explained() {
    use std::os::unix::fs::PermissionsExt;
    let dir = ccqd_tests::tmp("no-libmujoco");
    std::fs::create_dir_all(&dir).unwrap();
    // What ld.so does when libmujoco is not where the RUNPATH says.
    let fake = dir.join("ccqd-envserver");
    std::fs::write(
        &fake,
        "#!/bin/sh\necho \"$0: error while loading shared libraries: libmujoco.so.3.17.0: cannot open shared object file: No such file or directory\" >&2\nexit 127\n",
    )
    .unwrap();
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let out = ccqd_tests::ccqd()
        .args(["run", "--task", "hopper_uni", "--budget", "1000", "--out"])
        .arg(dir.join("run"))
        .env("CCQD_ENVSERVER", &fake)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("could not load a shared library, most likely libmujoco.so.3.17.0")
            && err.contains("lib/ beside bin/"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

/// The goldens of tests/golden/ (tests/golden/README.md): archives and a
/// checkpoint written before the optimizer's modules were laid out anew, so
/// that every move of code can show it changed no byte.
fn golden(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("golden")
        .join(name)
}

/// CCQD_BLESS_GOLDENS=1: the goldens are rewritten, not compared.
fn blessing() -> bool {
    std::env::var_os("CCQD_BLESS_GOLDENS").is_some_and(|v| v == "1")
}

/// Compares `bytes` with the golden file `name`, or (re)writes it when
/// blessing; returns what differs.
fn check_golden(name: &str, bytes: &[u8]) -> Option<String> {
    let path = golden(name);
    if blessing() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, bytes).unwrap();
        eprintln!("wrote {}", path.display());
        return None;
    }
    match std::fs::read(&path) {
        Ok(want) if want == bytes => None,
        Ok(want) => Some(format!(
            "{name}: {} bytes differ from the golden's {} (first at byte {})",
            bytes.len(),
            want.len(),
            bytes
                .iter()
                .zip(&want)
                .position(|(a, b)| a != b)
                .unwrap_or(bytes.len().min(want.len()))
        )),
        Err(e) => Some(format!(
            "{name}: no golden ({e}); CCQD_BLESS_GOLDENS=1 writes it"
        )),
    }
}

/// Every algorithm that runs on MuJoCo tasks, at the small sizes of the
/// kill-and-resume tests above (conv policies on an image task are the
/// Python suite's: clients/python/tests/test_atari.py).
fn golden_algorithms() -> Vec<(&'static str, Vec<&'static str>)> {
    vec![
        ("me", vec!["--algo", "me"]),
        ("pga-me", SMALL_PGA.to_vec()),
        ("qd-pg", small_qdpg()),
        ("omg-mega", small_gradient("omg-mega", &["omg.offspring=8"])),
        (
            "pbt-me",
            small_gradient(
                "pbt-me",
                &[
                    "pbt.agents=10",
                    "pbt.ga_offspring=22",
                    "pbt.train_episodes=1",
                    "pbt.replay_capacity=20000",
                ],
            ),
        ),
        ("ccqd", SMALL_CCQD.to_vec()),
        ("dcrl-me", small_dcrl()),
    ]
}

/// Three generations of each algorithm from fixed seeds write, byte for
/// byte, the archive they wrote when the goldens were made. Draws may not
/// be reordered, nor any sum: any change to what a run computes shows here.
#[test]
fn three_generations_of_every_algorithm_write_the_golden_archives() {
    let bad = golden_differences(None);
    assert!(
        bad.is_empty(),
        "archives differ from tests/golden/:\n{}",
        bad.join("\n")
    );
}

/// The same on one thread as on the machine's two (the optimizer's and its
/// env server's): every product runs on one thread and independent
/// networks are only spread over the pool, so the count should change no
/// number.
#[test]
fn on_one_thread_every_algorithm_writes_the_same_golden_archives() {
    if blessing() {
        return; // the goldens are written at the default thread count
    }
    let bad = golden_differences(Some("1"));
    assert!(
        bad.is_empty(),
        "on one thread, archives differ from tests/golden/:\n{}",
        bad.join("\n")
    );
}

/// Runs every golden algorithm for three generations (with
/// `RAYON_NUM_THREADS=threads` when given) and lists the archives that
/// differ from their goldens; blessing, writes them.
fn golden_differences(threads: Option<&str>) -> Vec<String> {
    let mut bad = Vec::new();
    let tag = threads.map_or(String::new(), |t| format!("-t{t}"));
    for (name, args) in golden_algorithms() {
        let out = tmp(&format!("golden-{name}{tag}"));
        let mut run = small_run("1000000", &out, &args);
        if let Some(t) = threads {
            run.env("RAYON_NUM_THREADS", t);
        }
        let st = run
            .args(["--set", "max_generations=3"])
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success(), "{name}");
        let bytes = std::fs::read(out.join("archive.msgpack")).unwrap();
        bad.extend(check_golden(&format!("archives/{name}.msgpack"), &bytes));
        if name == "ccqd" && blessing() {
            // The checkpoint golden: the same run, stopped after two generations.
            let two = tmp("golden-ccqd-two");
            let st = small_run("1000000", &two, &args)
                .args(["--set", "max_generations=2"])
                .stdout(Stdio::null())
                .status()
                .unwrap();
            assert!(st.success());
            for file in ["config.toml", "checkpoint.msgpack"] {
                check_golden(
                    &format!("ccqd-checkpoint/{file}"),
                    &std::fs::read(two.join(file)).unwrap(),
                );
            }
        }
        let _ = std::fs::remove_dir_all(&out);
    }
    bad
}

/// A checkpoint written before the layout moved (CCQD's: every network,
/// Adam state, association and the replay buffer) still resumes, to the
/// golden archive of the uninterrupted run.
#[test]
fn a_committed_ccqd_checkpoint_resumes_to_the_golden_archive() {
    let dir = tmp("golden-resume");
    std::fs::create_dir_all(&dir).unwrap();
    let config = std::fs::read_to_string(golden("ccqd-checkpoint/config.toml")).unwrap();
    assert!(
        config.contains("max_generations = 2"),
        "the golden checkpoint is of a two-generation run"
    );
    // A resume may raise max_generations (and the budget): one more generation.
    std::fs::write(
        dir.join("config.toml"),
        config.replace("max_generations = 2", "max_generations = 3"),
    )
    .unwrap();
    std::fs::copy(
        golden("ccqd-checkpoint/checkpoint.msgpack"),
        dir.join("checkpoint.msgpack"),
    )
    .unwrap();
    let out = ccqd().arg("resume").arg(&dir).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(dir.join("archive.msgpack")).unwrap();
    if !blessing() {
        assert_eq!(check_golden("archives/ccqd.msgpack", &bytes), None);
    }
}
