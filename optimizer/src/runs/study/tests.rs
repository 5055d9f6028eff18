use super::table::{ranks_descending, side_of};
use super::*;

fn study_of(arms: Vec<Arm>) -> StudySpec {
    StudySpec {
        tasks: vec!["hopper_uni".into()],
        arms,
        seeds: vec![1, 2],
        preset: "cpu".into(),
        budget: 1000,
        overrides: vec![],
        out: PathBuf::new(),
        jobs: 1,
    }
}

fn result(arm: &str, algo: Algo, seed: u64, qd: f64) -> RunResult {
    RunResult {
        task: "hopper_uni".into(),
        arm: arm.into(),
        algo,
        seed,
        last: Metrics {
            generation: 3,
            env_steps: 1000,
            wall_s: 1.0,
            qd_score: qd,
            coverage: 10.0,
            max_fitness: 5.0,
            mean_fitness: 2.0,
            archive_size: 7,
        },
        qd_score_auc: 1.0,
        curve: vec![(500, 0.5, qd / 2.0), (1000, 1.0, qd)],
    }
}

#[test]
fn table_has_one_row_per_task_and_algorithm() {
    let spec = study_of(vec![Arm::plain(Algo::Me), Arm::plain(Algo::PgaMe)]);
    let r = |algo: Algo, seed, qd| result(algo.name(), algo, seed, qd);
    let mut runs = vec![
        r(Algo::Me, 1, 10.0),
        r(Algo::Me, 2, 20.0),
        r(Algo::PgaMe, 1, 30.0),
    ];
    let t = summary_table(&spec, &runs);
    assert!(t.contains("| hopper_uni | me | 2 | 15 [12, 18] |"), "{t}");
    assert!(
        t.contains("| hopper_uni | pga-me | 1 | 30 [30, 30] |"),
        "{t}"
    );
    // PGA-ME has one of its two runs: the task is not ranked yet.
    assert!(
        t.contains("(not ranked until every algorithm has all its runs there: hopper_uni)"),
        "{t}"
    );
    assert!(!t.contains("| me | 1 |"), "{t}");
    assert!(t.contains("median: no task yet (not ranked"), "{t}");
    runs.push(r(Algo::PgaMe, 2, 30.0));
    let t = summary_table(&spec, &runs);
    assert!(!t.contains("not ranked"), "{t}");
    // One task: ME's medians are below PGA-ME's on QD-score (15 < 30),
    // tie on the rest.
    assert!(t.contains("| me | 1 | 1.50 | 2.00 | 1.50 | 1.50 |"), "{t}");
    assert!(
        t.contains("| pga-me | 1 | 1.50 | 1.00 | 1.50 | 1.50 |"),
        "{t}"
    );
    // Time to PGA-ME's final (30): ME never, PGA-ME at its last generation.
    assert!(
        t.contains("| hopper_uni | 30 | me | 0/2 | - | - | - |"),
        "{t}"
    );
    assert!(
        t.contains("| hopper_uni | 30 | pga-me | 2/2 | 1000 | 1.00 | 1 |"),
        "{t}"
    );
    assert!(!t.contains("Variants"), "{t}");
    // Run time: one second per run (`result`), summed per arm and in all.
    assert!(
        t.ends_with("| me | 2 | 2 |\n| pga-me | 2 | 2 |\n| all | 4 | 4 |\n"),
        "{t}"
    );
    assert_eq!(
        ranks_descending(&[3.0, 1.0, 3.0, 2.0]),
        vec![1.5, 4.0, 1.5, 3.0]
    );
    assert_eq!(
        spec.config("walker2d_uni", &Arm::plain(Algo::PgaMe), 2)
            .unwrap()
            .task,
        "walker2d_uni"
    );
}

#[test]
fn a_variant_arm_runs_with_its_overrides_is_compared_and_left_out_of_the_ranks() {
    let variant =
        Arm::parse("ccqd-paired=ccqd ccqd.pevfa_steps_only_when_paired=true ccqd.n_reps=4")
            .unwrap();
    assert_eq!(
        (variant.name.as_str(), variant.algo),
        ("ccqd-paired", Algo::Ccqd)
    );
    let spec = study_of(vec![
        Arm::plain(Algo::PgaMe),
        Arm::plain(Algo::Ccqd),
        variant.clone(),
    ]);
    spec.validate().unwrap();
    let c = spec.config("hopper_uni", &variant, 1).unwrap();
    assert!(c.ccqd.pevfa_steps_only_when_paired);
    assert_eq!((c.ccqd.n_reps, c.algo), (4, Algo::Ccqd));
    let plain = spec
        .config("hopper_uni", &Arm::plain(Algo::Ccqd), 1)
        .unwrap();
    assert!(!plain.ccqd.pevfa_steps_only_when_paired);
    // The variant's runs carry its name (for `ccqd report`); the plain ones none.
    assert_eq!(c.label.as_deref(), Some("ccqd-paired"));
    assert_eq!(plain.label, None);
    assert!(RunConfig {
        label: None,
        ..c.clone()
    }
    .same_run(&c));
    assert_eq!(
        spec.run_dir("hopper_uni", "ccqd-paired", 2),
        PathBuf::from("hopper_uni/ccqd-paired/s2")
    );
    let t = summary_table(
        &spec,
        &[
            result("pga-me", Algo::PgaMe, 1, 40.0),
            result("pga-me", Algo::PgaMe, 2, 40.0),
            result("ccqd", Algo::Ccqd, 1, 80.0),
            result("ccqd", Algo::Ccqd, 2, 80.0),
            result("ccqd-paired", Algo::Ccqd, 1, 100.0),
            result("ccqd-paired", Algo::Ccqd, 2, 100.0),
        ],
    );
    assert!(
        t.contains(
            "- `ccqd-paired`: ccqd with `ccqd.pevfa_steps_only_when_paired=true`, `ccqd.n_reps=4`"
        ),
        "{t}"
    );
    assert!(
        t.contains("| hopper_uni | ccqd-paired | 2 | 100 [100, 100] |"),
        "{t}"
    );
    // Ranks among PGA-ME and CCQD only, though the variant scores highest.
    assert!(t.contains("| ccqd | 1 | 1.50 | 1.00 |"), "{t}");
    assert!(!t.contains("| ccqd-paired | 1 |"), "{t}");
    // AUC ties everywhere (p = 1); CCQD's QD-scores are above PGA-ME's
    // in both runs: 2 / C(4, 2).
    assert!(t.contains("| 1.000 | 0.333 |\n"), "{t}");
    // PGA-ME's 40 is reached at 500 steps by both CCQD arms: half of PGA-ME's 1000.
    assert!(
        t.contains("| hopper_uni | 40 | ccqd | 2/2 | 500 | 0.50 | 0 |"),
        "{t}"
    );
    assert!(
        t.contains("| hopper_uni | 40 | ccqd-paired | 2/2 | 500 | 0.50 | 0 |"),
        "{t}"
    );
    // Bad arms.
    for (bad, why) in [
        ("ccqd", "NAME=ALGO"),
        ("copy=ccqd", "at least one KEY=VALUE"),
        ("ccqd=ccqd ccqd.n_reps=4", "an algorithm's own arm"),
        ("Paired=ccqd", "lower-case"),
        ("x=ccqdd", "unknown algorithm"),
        ("x=ccqd seed=3", "the study's to set"),
        ("x=ccqd ccqd.n_reps", "key=value"),
    ] {
        let e = Arm::parse(bad).unwrap_err();
        assert!(e.contains(why), "{bad}: {e}");
    }
    // A typo in an override is refused before any run.
    let typo = study_of(vec![Arm::parse("x=ccqd ccqd.nreps=4").unwrap()]);
    let e = typo.validate().unwrap_err();
    assert!(
        e.contains("the arm \"x\" on hopper_uni") && e.contains("nreps"),
        "{e}"
    );
    let twice = study_of(vec![variant.clone(), variant.clone()]);
    assert!(twice.validate().unwrap_err().contains("twice"));
    let elsewhere = study_of(vec![Arm {
        tasks: Some(vec!["ant_uni".into()]),
        ..variant
    }]);
    assert!(elsewhere.validate().unwrap_err().contains("ant_uni"));
}

/// Time to target counts the runs that never get there: the steps are
/// those by which half of all the runs have reached it.
#[test]
fn time_to_target_counts_the_runs_that_miss() {
    let spec = StudySpec {
        seeds: vec![1, 2, 3],
        ..study_of(vec![
            Arm::plain(Algo::Me),
            Arm::plain(Algo::PgaMe),
            Arm::plain(Algo::Ccqd),
        ])
    };
    let mut runs = Vec::new();
    for (algo, finals) in [
        (Algo::PgaMe, [10.0, 20.0, 30.0]),
        (Algo::Ccqd, [40.0, 40.0, 15.0]),
        (Algo::Me, [10.0, 10.0, 25.0]),
    ] {
        for (seed, qd) in (1..).zip(finals) {
            runs.push(result(algo.name(), algo, seed, qd));
        }
    }
    let t = summary_table(&spec, &runs);
    // Target 20. PGA-ME: 1000, 1000, never. CCQD: 500, 500, never.
    assert!(
        t.contains("| hopper_uni | 20 | pga-me | 2/3 | 1000 | 1.00 | 1 |"),
        "{t}"
    );
    assert!(
        t.contains("| hopper_uni | 20 | ccqd | 2/3 | 500 | 0.50 | 0 |"),
        "{t}"
    );
    // ME: one run of three gets there (at 1000), so half never do.
    assert!(
        t.contains("| hopper_uni | 20 | me | 1/3 | - | - | - |"),
        "{t}"
    );
}

/// The paper's layout of a metric: medians per task and algorithm,
/// marked against CCQD, the count of marks and the average rank.
#[test]
fn a_metric_in_the_papers_layout_marks_each_algorithm_against_ccqd() {
    let spec = StudySpec {
        seeds: (1..=5).collect(),
        tasks: vec!["hopper_uni".into(), "walker2d_uni".into()],
        ..study_of(vec![
            Arm::plain(Algo::Me),
            Arm::plain(Algo::PgaMe),
            Arm::plain(Algo::Ccqd),
        ])
    };
    let mut runs = Vec::new();
    for (task, me_first) in [("hopper_uni", 6.0), ("walker2d_uni", 11.0)] {
        for (algo, first) in [(Algo::Me, me_first), (Algo::PgaMe, 1.0), (Algo::Ccqd, 6.0)] {
            for seed in 1..=5 {
                let qd = 10.0 * (first + seed as f64 - 1.0);
                runs.push(RunResult {
                    task: task.into(),
                    ..result(algo.name(), algo, seed, qd)
                });
            }
        }
    }
    let t = summary_table(&spec, &runs);
    let table = &t[t
        .find("QD-score in the layout of the paper's Table 4")
        .expect(&t)..];
    assert!(table.contains("| task | me | pga-me | ccqd |"), "{t}");
    // PGA-ME's five runs all below CCQD's (p = 2/252): "-". ME's equal
    // CCQD's on hopper (level) and are all above them on walker2d.
    assert!(table.contains("| hopper_uni | 80 ≈ | 30 - | 80 |"), "{t}");
    assert!(
        table.contains("| walker2d_uni | 130 + | 30 - | 80 |"),
        "{t}"
    );
    assert!(table.contains("| +/-/≈ | 1/0/1 | 0/2/0 | / |"), "{t}");
    // Ranks: hopper 1.5 / 3 / 1.5, walker2d 1 / 3 / 2.
    assert!(
        table.contains("| average rank | 1.25 | 3.00 | 1.75 |"),
        "{t}"
    );
    // Every run has the same AUC: level everywhere.
    assert!(
        t.contains("| hopper_uni | 1.000e0 ≈ | 1.000e0 ≈ | 1.000e0 |"),
        "{t}"
    );
    // With one task the grids would repeat the rows: left out.
    let one = StudySpec {
        tasks: vec!["hopper_uni".into()],
        ..spec
    };
    assert!(!summary_table(&one, &runs).contains("layout of the paper"));
    // The side comes from the pairs, not the medians: equal medians,
    // yet most pairs favour the first sample.
    assert_eq!(side_of(&[1.0, 5.0, 9.0], &[0.0, 5.0, 6.0]), 1);
    assert_eq!(side_of(&[0.0, 5.0, 6.0], &[1.0, 5.0, 9.0]), -1);
    assert_eq!(side_of(&[1.0, 2.0], &[2.0, 1.0]), 0);
}
