//! `ccqd run`, `config`, `resume` and `demo`: a run, from its config to its last generation.

use std::path::PathBuf;

use anyhow::Context;
use ccqd_optimizer::runs::config::RunConfig;
use ccqd_optimizer::runs::report;
use ccqd_optimizer::runs::run::{self, EnvSource};
use ccqd_optimizer::runs::rundir::RunDir;
use clap::Args;

use crate::args::{resolve, ConfigArgs, EnvArgs, ServeArgs};

/// Start a run.
#[derive(Args, Debug)]
pub struct Run {
    #[command(flatten)]
    config: ConfigArgs,
    /// Run directory (default: runs/<task>-<algo>-s<seed>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Start over in a run directory that already holds a run (its run
    /// files are removed; a run that did no generation is always restarted).
    #[arg(long)]
    overwrite: bool,
    #[command(flatten)]
    env: EnvArgs,
    #[command(flatten)]
    serve: ServeArgs,
}

impl Run {
    pub fn execute(self) -> anyhow::Result<()> {
        let Run {
            config,
            out,
            overwrite,
            env,
            serve,
        } = self;
        let config = config.resolve()?;
        let out = out.unwrap_or_else(|| {
            PathBuf::from(
                format!(
                    "runs/{}-{}-s{}",
                    config.task,
                    config.algo.name(),
                    config.seed
                )
                .to_lowercase(),
            )
        });
        let dir = RunDir::create(&out, &config, overwrite)?;
        run_to_its_budget(&dir, &config, &env, &serve, false)
    }
}

/// Runs (or with `resume` continues) the run in `dir` and prints its summary.
fn run_to_its_budget(
    dir: &RunDir,
    config: &RunConfig,
    env: &EnvArgs,
    serve: &ServeArgs,
    resume: bool,
) -> anyhow::Result<()> {
    let opts = serve.options(env.zenoh_config.clone());
    let summary = run::run(dir, config, &env.source()?, resume, opts.as_ref())?;
    println!("{}", run::describe(&dir.path, &summary));
    Ok(())
}

/// Print the whole config a run with these flags would use, as TOML
/// (every key and its value; docs/configuration.md says what each means).
#[derive(Args, Debug)]
pub struct Config {
    #[command(flatten)]
    config: ConfigArgs,
}

impl Config {
    pub fn execute(self) -> anyhow::Result<()> {
        let Config { config } = self;
        let text = toml::to_string(&config.resolve()?)?;
        // A reader that stops early (`| head`) is no error.
        let _ = std::io::Write::write_all(&mut std::io::stdout(), text.as_bytes());
        Ok(())
    }
}

/// Continue a run from its last checkpoint.
#[derive(Args, Debug)]
pub struct Resume {
    run_dir: PathBuf,
    #[command(flatten)]
    env: EnvArgs,
    #[command(flatten)]
    serve: ServeArgs,
}

impl Resume {
    pub fn execute(self) -> anyhow::Result<()> {
        let Resume {
            run_dir,
            env,
            serve,
        } = self;
        let (dir, config) = RunDir::open(&run_dir)?;
        // A hand-edited config gets the checks a new run's gets.
        config
            .validate()
            .map_err(|e| anyhow::anyhow!("{}: {e}", run_dir.join("config.toml").display()))?;
        run_to_its_budget(&dir, &config, &env, &serve, true)
    }
}

/// The README's demo: MAP-Elites on hopper_uni for a small budget, on loopback.
#[derive(Args, Debug)]
pub struct Demo {
    #[arg(long, default_value = "runs/demo")]
    out: PathBuf,
    #[arg(long, default_value_t = 2_000_000.0)]
    budget: f64,
}

impl Demo {
    pub fn execute(self) -> anyhow::Result<()> {
        let Demo { out, budget } = self;
        if out.exists() {
            std::fs::remove_dir_all(&out).with_context(|| format!("clearing {}", out.display()))?;
        }
        let config = resolve(
            Some("hopper_uni".into()),
            Some("me".into()),
            Some(budget),
            Some(1),
            None,
            "cpu",
            None,
            &[],
        )?;
        println!("demo: MAP-Elites on hopper_uni, {} env steps, policies {:?}, {} CVT cells; env server on loopback", config.budget, config.policy.hidden, config.archive.cells);
        let dir = RunDir::create(&out, &config, false)?;
        let summary = run::run(&dir, &config, &EnvSource::default(), false, None)?;
        println!("{}", run::describe(&out, &summary));
        let first = dir.load_checkpoint()?.and_then(|s| s.rows.first().cloned());
        if let Some(f) = first {
            println!(
                "  QD-score rose from {:.1} after the random first generation to {:.1}",
                f.qd_score, summary.last.qd_score
            );
        }
        let rep = report::write_run_report(&report::RunRecord::load(&out)?, &out.join("report"))?;
        println!(
            "  report (archive heatmap, learning curves, archive profile): {}",
            rep.page.display()
        );
        Ok(())
    }
}
