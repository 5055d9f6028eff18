//! `ccqd`: run QD optimisation (MAP-Elites) against ccqd env servers.

// candle allocates a buffer per op; glibc's allocator pages the large ones
// in and out of the kernel on every step (see optimizer/src/nn/).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use ccqd_optimizer::eval::fleet::FleetOptions;
use ccqd_optimizer::runs::config::{self, RunConfig};
use ccqd_optimizer::runs::run::{self, EnvSource};
use ccqd_optimizer::runs::rundir::RunDir;
use ccqd_optimizer::runs::{analysis, report, serve, study};
use ccqd_schemas::keys::PolicyOp;
use ccqd_schemas::net::{NetConfig, DEFAULT_POLICY_ENDPOINT, DEFAULT_ROUTER_ENDPOINT};
use ccqd_schemas::policy::{ActReply, ActRequest, EliteSelector};
use ccqd_schemas::{codec, Array, DType, PROTOCOL_VERSION};
use clap::{Args, Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(version, about = "Quality-Diversity RL against ccqd env servers")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Debug, Clone)]
struct EnvArgs {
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
    zenoh_config: Option<PathBuf>,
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
    fn source(&self) -> anyhow::Result<EnvSource> {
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
struct ServeArgs {
    /// Serve the archive over zenoh while running, listening here (e.g.
    /// tcp/127.0.0.1:7460); see `ccqd serve`.
    #[arg(long = "serve")]
    serve: Vec<String>,
    /// Run id for --serve (default: the run directory's name).
    #[arg(long)]
    run_id: Option<String>,
}

impl ServeArgs {
    fn options(&self, zenoh_config: Option<PathBuf>) -> Option<run::ServeOptions> {
        (!self.serve.is_empty()).then(|| run::ServeOptions {
            listen: self.serve.clone(),
            zenoh_config,
            run_id: self.run_id.clone(),
        })
    }
}

/// What a run is: the preset, a file on top, then flags and --set overrides.
#[derive(Args, Debug, Clone)]
struct ConfigArgs {
    #[arg(long)]
    task: Option<String>,
    /// Algorithm: me (MAP-Elites), pga-me, qd-pg, omg-mega, pbt-me or ccqd;
    /// on image tasks (Atari) me, dqn-me or ccqd.
    #[arg(long)]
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
    /// Where the networks train: cpu, the only device supported so far (cuda
    /// is refused with an error: ccqd has no CUDA support yet).
    #[arg(long)]
    device: Option<String>,
}

impl ConfigArgs {
    fn resolve(&self) -> anyhow::Result<RunConfig> {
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

#[derive(Subcommand, Debug)]
enum Command {
    /// Start a run.
    Run {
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
    },
    /// Print the whole config a run with these flags would use, as TOML
    /// (every key and its value; docs/configuration.md says what each means).
    Config {
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Continue a run from its last checkpoint.
    Resume {
        run_dir: PathBuf,
        #[command(flatten)]
        env: EnvArgs,
        #[command(flatten)]
        serve: ServeArgs,
    },
    /// Serve a run's archive over zenoh (list elites, fetch parameters, act)
    /// until stopped; see schemas/PROTOCOL.md, "Policy service".
    Serve {
        run_dir: PathBuf,
        /// zenoh endpoint to listen on (repeatable). Default: the config
        /// file's, or without one tcp/127.0.0.1:7460 (loopback only).
        #[arg(long)]
        listen: Vec<String>,
        /// zenoh endpoints to connect to (a router, docs/deployment.md).
        #[arg(long)]
        connect: Vec<String>,
        /// Run id in the key expressions (default: the run directory's name).
        #[arg(long)]
        run_id: Option<String>,
        /// A zenoh JSON5 config file for the service's session.
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
        /// zenoh mode over the config file's: peer, or client for a service
        /// that only connects out to a router (docs/deployment.md).
        #[arg(long, value_parser = ["peer", "client", "router"])]
        zenoh_mode: Option<String>,
        /// Exit when standard input closes (for launchers and tests).
        #[arg(long)]
        exit_with_stdin: bool,
    },
    /// A zenoh router and nothing else: the one address that env servers,
    /// optimizers, policy services and their clients on other networks
    /// connect to (docs/deployment.md). Runs until stopped.
    Router {
        /// A zenoh JSON5 config file (e.g. configs/zenoh/secure-router.json5);
        /// its mode is set to router.
        #[arg(long)]
        zenoh_config: Option<PathBuf>,
        /// zenoh endpoints to listen on (repeatable). Default: the config
        /// file's, or without one tcp/127.0.0.1:7447 (loopback only).
        #[arg(long)]
        listen: Vec<String>,
        /// Other routers to connect to.
        #[arg(long)]
        connect: Vec<String>,
        /// Exit when standard input closes (for launchers and tests).
        #[arg(long)]
        exit_with_stdin: bool,
    },
    /// Actions of one elite for observations given as JSON with --obs, or read
    /// from standard input until it closes (`[[o1, o2, ...], ...]`, or one
    /// `[o1, o2, ...]`; a conv policy's: frame values 0 to 255); prints
    /// `{"actions": [[..], ..], "cell": ..}` (a conv policy's actions: `[[index], ..]`).
    /// The same arithmetic as evaluation and the policy service.
    Act {
        run_dir: PathBuf,
        /// The observations as JSON (instead of standard input).
        #[arg(long)]
        obs: Option<String>,
        /// The elite of this cell.
        #[arg(long, conflicts_with_all = ["nearest", "best"])]
        cell: Option<u32>,
        /// The elite nearest to this descriptor (comma-separated).
        #[arg(long, value_delimiter = ',', conflicts_with = "best")]
        nearest: Option<Vec<f32>>,
        /// The best elite (the default).
        #[arg(long)]
        best: bool,
    },
    /// Run every algorithm on every task for several seeds at one preset and
    /// budget, and write a table (medians and quartiles) to OUT/summary.md.
    Study {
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
    },
    /// Figures (PNG + SVG) and a summary page per run in RUN_DIR/report/; with
    /// several runs, also a comparison (median and interquartile band).
    Report {
        #[arg(required = true)]
        run_dirs: Vec<PathBuf>,
        /// Where the comparison of several runs goes.
        #[arg(long, default_value = "runs/report")]
        out: PathBuf,
    },
    /// The archive in formats other tools read: OUT/archive.safetensors
    /// (every elite's policy tensors, descriptor and fitness; layout and
    /// task as metadata), OUT/cells.csv and OUT/cells.json.
    Export {
        run_dir: PathBuf,
        /// Output directory (default: RUN_DIR/export).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// CCQD's representation archive: how many elites use each representation.
    Reps { run_dir: PathBuf },
    /// The archive profile: elites at or above each fitness threshold (CSV on stdout).
    Profile {
        run_dir: PathBuf,
        /// Number of thresholds, evenly spaced from the lowest to the highest fitness.
        #[arg(long, default_value_t = 20)]
        points: usize,
    },
    /// Corrected metrics: re-evaluate every elite with fresh reset noise,
    /// refill an archive with the mean fitness and descriptor, and report it.
    /// Writes RUN_DIR/corrected_archive.msgpack.
    Corrected {
        run_dir: PathBuf,
        /// Evaluations per elite.
        #[arg(long, default_value_t = 10)]
        repeats: usize,
        /// Seed of the reset noise.
        #[arg(long, default_value_t = 12345)]
        seed: u64,
        #[command(flatten)]
        env: EnvArgs,
    },
    /// Run elites again from the reset seeds that scored them and compare:
    /// on the same task the episodes, fitness and descriptors are the same.
    /// Prints one JSON line per elite. (`ccqd replay` before 0.2.)
    #[command(alias = "replay")]
    Rerun {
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
    },
    /// The README's demo: MAP-Elites on hopper_uni for a small budget, on loopback.
    Demo {
        #[arg(long, default_value = "runs/demo")]
        out: PathBuf,
        #[arg(long, default_value_t = 2_000_000.0)]
        budget: f64,
    },
}

fn resolve(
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

fn main_inner(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Run {
            config,
            out,
            overwrite,
            env,
            serve,
        } => {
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
            let opts = serve.options(env.zenoh_config.clone());
            let summary = run::run(&dir, &config, &env.source()?, false, opts.as_ref())?;
            println!("{}", run::describe(&out, &summary));
        }
        Command::Config { config } => {
            let text = toml::to_string(&config.resolve()?)?;
            // A reader that stops early (`| head`) is no error.
            let _ = std::io::Write::write_all(&mut std::io::stdout(), text.as_bytes());
        }
        Command::Resume {
            run_dir,
            env,
            serve,
        } => {
            let (dir, config) = RunDir::open(&run_dir)?;
            // A hand-edited config gets the checks a new run's gets.
            config
                .validate()
                .map_err(|e| anyhow::anyhow!("{}: {e}", run_dir.join("config.toml").display()))?;
            let opts = serve.options(env.zenoh_config.clone());
            let summary = run::run(&dir, &config, &env.source()?, true, opts.as_ref())?;
            println!("{}", run::describe(&run_dir, &summary));
        }
        Command::Study {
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
        } => {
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
        }
        Command::Report { run_dirs, out } => {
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
        }
        Command::Serve {
            run_dir,
            listen,
            connect,
            run_id,
            zenoh_config,
            zenoh_mode,
            exit_with_stdin,
        } => {
            let r = report::RunRecord::load(&run_dir)?;
            let id = run_id.unwrap_or_else(|| serve::run_id_for(&run_dir));
            let generation = r.history.rows.last().map_or(0, |m| m.generation);
            let snapshot = serve::Snapshot::from_export(&id, &r.archive, generation);
            let net = NetConfig {
                mode: zenoh_mode,
                config_file: zenoh_config,
                listen,
                connect,
            }
            .listening_by_default(DEFAULT_POLICY_ENDPOINT);
            let _server = serve::PolicyServer::start(
                serve::PolicyService::new(snapshot, Default::default()),
                &net,
            )?;
            let mut reach = Vec::new();
            if !net.listen.is_empty() {
                reach.push(format!("listening on {}", net.listen.join(", ")));
            }
            if !net.connect.is_empty() {
                reach.push(format!("connected to {}", net.connect.join(", ")));
            }
            if let (true, Some(f)) = (reach.is_empty(), &net.config_file) {
                reach.push(format!("on the endpoints of {}", f.display()));
            }
            println!(
                "serving {} elites of {} as run {id}, {} (keys ccqd/policy/{id}/{{list,params,act}})",
                r.archive.elites.len(),
                run_dir.display(),
                reach.join(", ")
            );
            wait_until_stopped(exit_with_stdin);
        }
        Command::Router {
            zenoh_config,
            listen,
            connect,
            exit_with_stdin,
        } => {
            let net = NetConfig {
                mode: Some("router".into()),
                config_file: zenoh_config,
                listen,
                connect,
            }
            .listening_by_default(DEFAULT_ROUTER_ENDPOINT);
            let session = net.open()?;
            println!(
                "ccqd router ready zid={} listen={}",
                session.zid(),
                net.listen.join(",")
            );
            wait_until_stopped(exit_with_stdin);
            drop(session);
        }
        Command::Act {
            run_dir,
            obs,
            cell,
            nearest,
            best: _,
        } => {
            let r = report::RunRecord::load(&run_dir)?;
            let elite = match (cell, nearest) {
                (Some(c), _) => EliteSelector::Cell(c),
                (None, Some(d)) => EliteSelector::Nearest(d),
                (None, None) => EliteSelector::Best,
            };
            let text = match obs {
                Some(text) => text,
                None => {
                    if std::io::IsTerminal::is_terminal(&std::io::stdin()) {
                        eprintln!("ccqd act: reading observations as JSON from standard input until it closes (Ctrl-D), or pass --obs '[[...]]'");
                    }
                    let mut text = String::new();
                    std::io::Read::read_to_string(&mut std::io::stdin(), &mut text)?;
                    text
                }
            };
            let rows = observation_rows(&text)?;
            let obs_dim = r.archive.layout.obs_dim();
            let flat: Vec<f32> = rows.concat();
            anyhow::ensure!(
                rows.iter().all(|o| o.len() == obs_dim),
                "every observation needs {obs_dim} values"
            );
            let service = serve::PolicyService::new(
                serve::Snapshot::from_export("local", &r.archive, 0),
                Default::default(),
            );
            let req = ActRequest {
                protocol_version: PROTOCOL_VERSION,
                elite,
                observations: Array::from_f32(vec![rows.len() as u64, obs_dim as u64], &flat),
            };
            let reply: ActReply =
                codec::decode_reply(&service.handle(PolicyOp::Act, &codec::encode(&req)?))?;
            let act_dim = r.archive.layout.act_dim();
            // Continuous actions as numbers, a conv policy's as action indices.
            let actions: Vec<serde_json::Value> = match reply.actions.dtype {
                DType::I64 => reply
                    .actions
                    .to_i64()?
                    .chunks(act_dim)
                    .map(|a| a.into())
                    .collect(),
                _ => reply
                    .actions
                    .to_f32()?
                    .chunks(act_dim)
                    .map(|a| a.into())
                    .collect(),
            };
            let out = serde_json::json!({
                "cell": reply.elite.cell,
                "actions": actions,
            });
            println!("{out}");
        }
        Command::Export { run_dir, out } => {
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
        }
        Command::Reps { run_dir } => {
            let r = report::RunRecord::load(&run_dir)?;
            anyhow::ensure!(
                r.history.config.algo == config::Algo::Ccqd,
                "{} is a {} run; only CCQD runs have representations",
                run_dir.display(),
                r.history.config.algo.name()
            );
            let n = r.history.config.ccqd.n_reps;
            let mut count = vec![0usize; n];
            let mut best = vec![f64::NEG_INFINITY; n];
            let mut sum = vec![0.0; n];
            for e in &r.archive.elites {
                if let Some(a) = e.association.map(|a| a as usize).filter(|&a| a < n) {
                    count[a] += 1;
                    best[a] = best[a].max(e.fitness);
                    sum[a] += e.fitness;
                }
            }
            println!("representation,elites,best_fitness,mean_fitness");
            for i in 0..n {
                let mean = if count[i] > 0 {
                    sum[i] / count[i] as f64
                } else {
                    f64::NAN
                };
                println!("{i},{},{},{}", count[i], best[i], mean);
            }
            eprintln!(
                "{} elites, {} of {n} representations in use",
                r.archive.elites.len(),
                count.iter().filter(|&&c| c > 0).count()
            );
        }
        Command::Profile { run_dir, points } => {
            let r = report::RunRecord::load(&run_dir)?;
            let fitness: Vec<f64> = r.archive.elites.iter().map(|e| e.fitness).collect();
            println!("threshold,elites_at_or_above");
            for (t, n) in analysis::archive_profile(&fitness, points) {
                println!("{t},{n}");
            }
        }
        Command::Rerun {
            run_dir,
            cell,
            all,
            best: _,
            env,
        } => {
            let r = report::RunRecord::load(&run_dir)?;
            let elites = &r.archive.elites;
            anyhow::ensure!(!elites.is_empty(), "{} has no elites", run_dir.display());
            let chosen: Vec<usize> = match cell {
                _ if all => (0..elites.len()).collect(),
                Some(c) => vec![elites.iter().position(|e| e.cell == c).ok_or_else(|| {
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
        }
        Command::Corrected {
            run_dir,
            repeats,
            seed,
            env,
        } => {
            anyhow::ensure!(repeats >= 1, "--repeats must be at least 1");
            let r = report::RunRecord::load(&run_dir)?;
            let mut evaluator = run::evaluator(&env.source()?, &r.history.config)?;
            let c = analysis::corrected_archive(&r.archive, &mut evaluator, repeats, seed)?;
            let path = run_dir.join("corrected_archive.msgpack");
            RunDir::write_archive_to(&path, &c.archive)?;
            let last = r.history.rows.last().expect("rows are non-empty");
            println!("metric,original,corrected");
            println!("qd_score,{},{}", last.qd_score, c.qd_score);
            println!("coverage,{},{}", last.coverage, c.coverage);
            println!("max_fitness,{},{}", last.max_fitness, c.max_fitness);
            println!("mean_fitness,{},{}", last.mean_fitness, c.mean_fitness);
            println!(
                "archive_size,{},{}",
                r.archive.elites.len(),
                c.archive.elites.len()
            );
            eprintln!(
                "{} elites x {repeats} evaluations ({} env steps); corrected archive in {}",
                r.archive.elites.len(),
                c.env_steps,
                path.display()
            );
        }
        Command::Demo { out, budget } => {
            if out.exists() {
                std::fs::remove_dir_all(&out)
                    .with_context(|| format!("clearing {}", out.display()))?;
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
            let rep =
                report::write_run_report(&report::RunRecord::load(&out)?, &out.join("report"))?;
            println!(
                "  report (archive heatmap, learning curves, archive profile): {}",
                rep.page.display()
            );
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        // Colour codes only on a terminal: logs piped to files or tests stay plain.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match main_inner(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ccqd: {}", error_chain(&e));
            ExitCode::from(2)
        }
    }
}

/// `e` and its causes, `: `-separated, as `{e:#}` but leaving out a cause
/// whose text its wrapper already shows (errors that embed their source).
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !text.ends_with(&cause) {
            text = format!("{text}: {cause}");
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::error_chain;

    #[test]
    fn an_error_chain_shows_each_cause_once() {
        let embedded = ccqd_optimizer::qd::emitter::EmitterError::Nn(candle_core::Error::Msg(
            "training diverged".into(),
        ));
        assert_eq!(
            error_chain(&anyhow::Error::new(embedded).context("generation 3")),
            "generation 3: network computation failed: training diverged"
        );
        let plain = anyhow::anyhow!("no such file").context("reading run.toml");
        assert_eq!(error_chain(&plain), "reading run.toml: no such file");
    }
}

/// `ccqd act`'s observations: a JSON array of observations, or one observation.
fn observation_rows(text: &str) -> anyhow::Result<Vec<Vec<f32>>> {
    let value: serde_json::Value = serde_json::from_str(text)
        .context("observations: JSON, an array of observations ([[o1, o2, ...], ...]) or one ([o1, o2, ...])")?;
    let one = value
        .as_array()
        .is_some_and(|a| a.iter().all(|v| v.is_number()));
    let value = if one {
        serde_json::Value::Array(vec![value])
    } else {
        value
    };
    serde_json::from_value(value)
        .context("observations: an array of arrays of numbers ([[o1, o2, ...], ...])")
}

/// Blocks until the process is stopped, or with `exit_with_stdin` until
/// standard input closes (a launcher that dies takes the service along).
fn wait_until_stopped(exit_with_stdin: bool) {
    if exit_with_stdin {
        let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
    } else {
        loop {
            std::thread::sleep(std::time::Duration::from_secs(3600));
        }
    }
}
