//! `ccqd study`: many runs and their table.

use std::path::PathBuf;

use anyhow::Context;
use ccqd_optimizer::runs::config::{self};
use ccqd_optimizer::runs::study;
use clap::Args;

use crate::args::EnvArgs;

/// Run every algorithm on every task for several seeds at one preset and
/// budget, and write a table (medians and quartiles) to OUT/summary.md.
#[derive(Args, Debug)]
pub struct Study {
    /// Comma-separated tasks.
    #[arg(
        long,
        default_value = "hopper_uni,walker2d_uni,halfcheetah_uni",
        value_delimiter = ','
    )]
    tasks: Vec<String>,
    /// Comma-separated algorithms.
    #[arg(long, default_value = "me,pga-me,ccqd", value_delimiter = ',')]
    algos: Vec<String>,
    /// A variant of an algorithm beside them, for ablations: 'NAME=ALGO
    /// KEY=VALUE ...' (whitespace-separated overrides of its own, on top
    /// of --set; runs in OUT/TASK/NAME/), e.g. --arm 'ccqd-paired=ccqd
    /// ccqd.pevfa_steps_only_when_paired=true' (repeatable).
    #[arg(long = "arm")]
    arms: Vec<String>,
    /// Comma-separated tasks the --arm variants run on (default: every task).
    #[arg(long, value_delimiter = ',')]
    arm_tasks: Vec<String>,
    /// Seeds 1..=SEEDS.
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Env-step budget of every run (the defaults take about an hour on 2 cores).
    #[arg(long, default_value_t = 3e5)]
    budget: f64,
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Override any field of every run (repeatable).
    #[arg(long = "set")]
    set: Vec<String>,
    #[arg(long, default_value = "runs/study")]
    out: PathBuf,
    /// Runs at once. Each run already uses every core, so more than 1
    /// helps only where cores are to spare.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Where the networks train: cpu, the only device supported so far.
    #[arg(long)]
    device: Option<String>,
    #[command(flatten)]
    env: EnvArgs,
}

impl Study {
    pub fn execute(self) -> anyhow::Result<()> {
        let Study {
            tasks,
            algos,
            arms,
            arm_tasks,
            seeds,
            budget,
            preset,
            set,
            out,
            jobs,
            device,
            env,
        } = self;
        anyhow::ensure!(jobs >= 1, "--jobs must be at least 1");
        anyhow::ensure!(
            budget.is_finite() && budget >= 1.0,
            "--budget must be a positive number of env steps, got {budget}"
        );
        anyhow::ensure!(seeds >= 1, "--seeds must be at least 1");
        let study_arms = algos
            .iter()
            .map(|a| study::parse_algo(a).map(study::Arm::plain))
            .chain(arms.iter().map(|a| {
                study::Arm::parse(a).map(|arm| study::Arm {
                    tasks: (!arm_tasks.is_empty()).then(|| arm_tasks.clone()),
                    ..arm
                })
            }))
            .collect::<Result<Vec<_>, String>>()
            .map_err(anyhow::Error::msg)?;
        anyhow::ensure!(
            !arms.is_empty() || arm_tasks.is_empty(),
            "--arm-tasks names the tasks of --arm variants, and none is given"
        );
        let spec = study::StudySpec {
            tasks,
            arms: study_arms,
            seeds: (1..=seeds).collect(),
            preset,
            budget: budget as u64,
            overrides: set
                .iter()
                .map(|s| config::parse_override(s))
                .chain(device.map(|d| config::parse_override(&format!("device={d}"))))
                .collect::<Result<Vec<_>, _>>()?,
            out: out.clone(),
            jobs,
        };
        spec.validate().map_err(anyhow::Error::msg)?;
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        let results = study::run_study(&spec, &env.source()?)?;
        println!("{}", study::summary_table(&spec, &results));
        println!("study written to {}: summary.md (this table), results.csv (one row per run), one run directory per task/arm/seed", out.display());
        Ok(())
    }
}
