//! `ccqd report`, `export`, `reps`, `profile`, `corrected` and `rerun`: what a finished run's archive holds.

use std::path::PathBuf;

use ccqd_optimizer::runs::config::{self};
use ccqd_optimizer::runs::run::{self};
use ccqd_optimizer::runs::rundir::RunDir;
use ccqd_optimizer::runs::{analysis, report};
use clap::Args;

use crate::args::EnvArgs;

/// Figures (PNG + SVG) and a summary page per run in RUN_DIR/report/; with
/// several runs, also a comparison (median and interquartile band).
#[derive(Args, Debug)]
pub struct Report {
    #[arg(required = true)]
    run_dirs: Vec<PathBuf>,
    /// Where the comparison of several runs goes.
    #[arg(long, default_value = "runs/report")]
    out: PathBuf,
}

impl Report {
    pub fn execute(self) -> anyhow::Result<()> {
        let Report { run_dirs, out } = self;
        let records = run_dirs
            .iter()
            .map(|d| report::RunRecord::load(d))
            .collect::<Result<Vec<_>, _>>()?;
        for r in &records {
            let rep = report::write_run_report(r, &r.history.dir.join("report"))?;
            println!("report: {}", rep.page.display());
        }
        if records.len() > 1 {
            let histories: Vec<_> = records.into_iter().map(|r| r.history).collect();
            let page = report::write_comparison(&histories, &out)?;
            println!("comparison: {}", page.display());
        }
        Ok(())
    }
}

/// The archive in formats other tools read: OUT/archive.safetensors
/// (every elite's policy tensors, descriptor and fitness; layout and
/// task as metadata), OUT/cells.csv and OUT/cells.json.
#[derive(Args, Debug)]
pub struct Export {
    run_dir: PathBuf,
    /// Output directory (default: RUN_DIR/export).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl Export {
    pub fn execute(self) -> anyhow::Result<()> {
        let Export { run_dir, out } = self;
        let r = report::RunRecord::load(&run_dir)?;
        let out = out.unwrap_or_else(|| run_dir.join("export"));
        let e = ccqd_optimizer::runs::export::export(&r.archive, &out)?;
        println!(
                "exported {} elites of {}: {} (policy tensors, descriptors, fitness; layout and task in the metadata), {}, {}",
                e.elites,
                run_dir.display(),
                e.safetensors.display(),
                e.csv.display(),
                e.json.display()
            );
        Ok(())
    }
}

/// CCQD's representation archive: how many elites use each representation.
#[derive(Args, Debug)]
pub struct Reps {
    run_dir: PathBuf,
}

impl Reps {
    pub fn execute(self) -> anyhow::Result<()> {
        let Reps { run_dir } = self;
        let r = report::RunRecord::load(&run_dir)?;
        anyhow::ensure!(
            r.history.config.algo == config::Algo::Ccqd,
            "{} is a {} run; only CCQD runs have representations",
            run_dir.display(),
            r.history.config.algo.name()
        );
        let uses = analysis::representation_use(&r.archive, r.history.config.ccqd.n_reps);
        println!("representation,elites,best_fitness,mean_fitness");
        for (i, u) in uses.iter().enumerate() {
            println!("{i},{},{},{}", u.elites, u.best_fitness, u.mean_fitness);
        }
        eprintln!(
            "{} elites, {} of {} representations in use",
            r.archive.elites.len(),
            uses.iter().filter(|u| u.elites > 0).count(),
            uses.len()
        );
        Ok(())
    }
}

/// The archive profile: elites at or above each fitness threshold (CSV on stdout).
#[derive(Args, Debug)]
pub struct Profile {
    run_dir: PathBuf,
    /// Number of thresholds, evenly spaced from the lowest to the highest fitness.
    #[arg(long, default_value_t = 20)]
    points: usize,
}

impl Profile {
    pub fn execute(self) -> anyhow::Result<()> {
        let Profile { run_dir, points } = self;
        let r = report::RunRecord::load(&run_dir)?;
        let fitness: Vec<f64> = r.archive.elites.iter().map(|e| e.fitness).collect();
        println!("threshold,elites_at_or_above");
        for (t, n) in analysis::archive_profile(&fitness, points) {
            println!("{t},{n}");
        }
        Ok(())
    }
}

/// Corrected metrics: re-evaluate every elite with fresh reset noise,
/// refill an archive with the mean fitness and descriptor, and report it.
/// Writes RUN_DIR/corrected_archive.msgpack.
#[derive(Args, Debug)]
pub struct Corrected {
    run_dir: PathBuf,
    /// Evaluations per elite.
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// Seed of the reset noise.
    #[arg(long, default_value_t = 12345)]
    seed: u64,
    #[command(flatten)]
    env: EnvArgs,
}

impl Corrected {
    pub fn execute(self) -> anyhow::Result<()> {
        let Corrected {
            run_dir,
            repeats,
            seed,
            env,
        } = self;
        anyhow::ensure!(repeats >= 1, "--repeats must be at least 1");
        let r = report::RunRecord::load(&run_dir)?;
        let mut evaluator = run::evaluator(&env.source()?, &r.history.config)?;
        let c = analysis::corrected_archive(&r.archive, &mut evaluator, repeats, seed)?;
        let path = run_dir.join("corrected_archive.msgpack");
        RunDir::write_archive_to(&path, &c.archive)?;
        let last = r.history.rows.last().expect("rows are non-empty");
        // Like with like: the original's elites as its QD-score counts them
        // (of a DNS population, the fittest per cell), as the corrected
        // archive holds them.
        let cells = r.archive.cell_elites();
        let mean = cells.iter().map(|e| e.fitness).sum::<f64>() / cells.len().max(1) as f64;
        println!("metric,original,corrected");
        println!("qd_score,{},{}", last.qd_score, c.stats.qd_score);
        println!("coverage,{},{}", last.coverage, c.stats.coverage);
        println!("max_fitness,{},{}", last.max_fitness, c.stats.max_fitness);
        println!("mean_fitness,{},{}", mean, c.stats.mean_fitness);
        println!("archive_size,{},{}", cells.len(), c.archive.elites.len());
        eprintln!(
            "{} elites x {repeats} evaluations ({} env steps); corrected archive in {}",
            r.archive.elites.len(),
            c.env_steps,
            path.display()
        );
        Ok(())
    }
}

/// Run elites again from the reset seeds that scored them and compare:
/// on the same task the episodes, fitness and descriptors are the same.
/// Prints one JSON line per elite. (`ccqd replay`, its former name, still runs it.)
#[derive(Args, Debug)]
pub struct Rerun {
    run_dir: PathBuf,
    /// The elite of this cell.
    #[arg(long, conflicts_with_all = ["all", "best"])]
    cell: Option<u32>,
    /// Every elite of the archive.
    #[arg(long, conflicts_with = "best")]
    all: bool,
    /// The best elite (the default).
    #[arg(long)]
    best: bool,
    #[command(flatten)]
    env: EnvArgs,
}

impl Rerun {
    pub fn execute(self) -> anyhow::Result<()> {
        let Rerun {
            run_dir,
            cell,
            all,
            best: _,
            env,
        } = self;
        let r = report::RunRecord::load(&run_dir)?;
        let elites = &r.archive.elites;
        anyhow::ensure!(!elites.is_empty(), "{} has no elites", run_dir.display());
        let chosen: Vec<usize> = match cell {
            _ if all => (0..elites.len()).collect(),
            // A DNS population may hold several: the fittest, as served.
            Some(c) => vec![r
                .archive
                .cell_elite_indices()
                .into_iter()
                .find(|&i| elites[i].cell == c)
                .ok_or_else(|| {
                    anyhow::anyhow!("cell {c} of {} holds no elite", run_dir.display())
                })?],
            None => vec![(0..elites.len())
                .max_by(|&a, &b| elites[a].fitness.total_cmp(&elites[b].fitness))
                .expect("non-empty")],
        };
        let mut evaluator = run::evaluator(&env.source()?, &r.history.config)?;
        let served = evaluator.spec.hash_hex();
        match &r.archive.task_spec_hash {
                Some(h) if *h != served => tracing::warn!(
                    "the env server's {} is not the task this archive was scored on (spec hash {served}, archive {h}); the reruns may differ",
                    r.archive.task
                ),
                None => tracing::warn!("the archive records no task spec hash; cannot check the task is the same"),
                _ => {}
            }
        let reruns = analysis::rerun(&r.archive, &chosen, &mut evaluator)?;
        for x in &reruns {
            println!("{}", serde_json::to_string(x)?);
        }
        let same = reruns.iter().filter(|x| x.identical).count();
        eprintln!(
            "{same} of {} elites run again scored exactly their stored fitness and descriptor",
            reruns.len()
        );
        Ok(())
    }
}
