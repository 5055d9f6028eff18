//! The arguments several commands share: where the env servers are, serving
//! while running, and what a run's config is made of.

use std::path::PathBuf;

use ccqd_optimizer::algos::Algo;
use ccqd_optimizer::eval::fleet::FleetOptions;
use ccqd_optimizer::runs::config::{self, RunConfig};
use ccqd_optimizer::runs::run::{self, EnvSource};
use clap::builder::PossibleValuesParser;
use clap::Args;

#[derive(Args, Debug, Clone)]
pub struct EnvArgs {
    /// zenoh endpoint of a remote env server or router (repeatable). Every
    /// env server reachable through them that serves the task is used. With
    /// none (and no --zenoh-config), a local ccqd-envserver is started on loopback.
    #[arg(long = "env-server")]
    env_server: Vec<String>,
    /// Use only the env server with this id (repeatable; default: all serving the task).
    #[arg(long = "env-server-id")]
    env_server_id: Vec<String>,
    /// A zenoh JSON5 config file for the optimizer's session (mode,
    /// endpoints, TLS, credentials); see configs/zenoh/.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Seconds an env server may take to answer one request before its
    /// share is rerun on another server.
    #[arg(long, default_value_t = 30.0)]
    env_timeout: f64,
    /// Seconds to wait for a usable env server before giving up.
    #[arg(long, default_value_t = 60.0)]
    env_wait: f64,
    /// Run whole episodes on the env servers (one request per server per
    /// generation instead of one per step): for slow links.
    #[arg(long)]
    server_rollouts: bool,
    /// Keep two half-batches in flight per env server (actions for one
    /// inferred while the server steps the other): for servers on other
    /// hosts, where the round trip and the inference would otherwise wait on
    /// each other. Results are identical to lock-step.
    #[arg(long, conflicts_with = "server_rollouts")]
    pipeline: bool,
    /// Seconds a server-side rollout may take.
    #[arg(long, default_value_t = 600.0)]
    rollout_timeout: f64,
}

impl EnvArgs {
    pub fn source(&self) -> anyhow::Result<EnvSource> {
        let secs = |name: &str, v: f64| {
            anyhow::ensure!(
                v.is_finite() && v > 0.0,
                "--{name} must be a positive number of seconds, got {v}"
            );
            Ok(std::time::Duration::from_secs_f64(v))
        };
        Ok(EnvSource {
            endpoints: self.env_server.clone(),
            zenoh_config: self.zenoh_config.clone(),
            fleet: FleetOptions {
                only: self.env_server_id.clone(),
                request_timeout: secs("env-timeout", self.env_timeout)?,
                rollout_timeout: secs("rollout-timeout", self.rollout_timeout)?,
                wait: secs("env-wait", self.env_wait)?,
            },
            server_rollouts: self.server_rollouts,
            pipeline: self.pipeline,
        })
    }
}

#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    /// Serve the archive over zenoh while running, listening here (e.g.
    /// tcp/127.0.0.1:7460); see `ccqd serve`.
    #[arg(long = "serve")]
    serve: Vec<String>,
    /// Run id for --serve (default: the run directory's name).
    #[arg(long)]
    run_id: Option<String>,
}

impl ServeArgs {
    pub fn options(&self, zenoh_config: Option<PathBuf>) -> Option<run::ServeOptions> {
        (!self.serve.is_empty()).then(|| run::ServeOptions {
            listen: self.serve.clone(),
            zenoh_config,
            run_id: self.run_id.clone(),
        })
    }
}

/// What a run is: the preset, a file on top, then flags and --set overrides.
#[derive(Args, Debug, Clone)]
pub struct ConfigArgs {
    #[arg(long)]
    task: Option<String>,
    /// Algorithm (docs/algorithms.md). On image tasks (Atari), those that
    /// train conv policies: me, dqn-me or ccqd.
    #[arg(long, value_parser = PossibleValuesParser::new(Algo::ALL.iter().map(|a| a.name())))]
    algo: Option<String>,
    /// Env-step budget (e.g. 1e6).
    #[arg(long)]
    budget: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Preset the config starts from: paper or cpu (MuJoCo), atari or
    /// atari-cpu (Pong: the official code's counts).
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// A TOML config applied on top of the preset (e.g. configs/example-run.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override any config field: --set me.batch_size=50 (repeatable). Every
    /// field and its default: `ccqd config`, or docs/configuration.md.
    #[arg(long = "set")]
    set: Vec<String>,
    /// Where the networks train: cpu (the default), cuda or cuda-tf32 (the
    /// CUDA ones in a build with `--features cuda` only; CONTRIBUTING.md).
    #[arg(long)]
    device: Option<String>,
}

impl ConfigArgs {
    pub fn resolve(&self) -> anyhow::Result<RunConfig> {
        resolve(
            self.task.clone(),
            self.algo.clone(),
            self.budget,
            self.seed,
            self.device.clone(),
            &self.preset,
            self.config.as_deref(),
            &self.set,
        )
    }
}

pub fn resolve(
    task: Option<String>,
    algo: Option<String>,
    budget: Option<f64>,
    seed: Option<u64>,
    device: Option<String>,
    preset: &str,
    file: Option<&std::path::Path>,
    set: &[String],
) -> anyhow::Result<RunConfig> {
    let mut overrides = set
        .iter()
        .map(|s| config::parse_override(s))
        .collect::<Result<Vec<_>, _>>()?;
    let mut flag = |k: &str, v: toml::Value| {
        let mut t = toml::Table::new();
        t.insert(k.into(), v);
        overrides.push(t);
    };
    if let Some(t) = task {
        flag("task", toml::Value::String(t));
    }
    if let Some(a) = algo {
        flag("algo", toml::Value::String(a));
    }
    if let Some(b) = budget {
        anyhow::ensure!(
            b.is_finite() && b >= 1.0,
            "--budget must be a positive number of env steps, got {b}"
        );
        flag("budget", toml::Value::Integer(b as i64));
    }
    if let Some(s) = seed {
        flag("seed", toml::Value::Integer(s as i64));
    }
    if let Some(d) = device {
        flag("device", toml::Value::String(d));
    }
    Ok(config::resolve(preset, file, &overrides)?)
}
