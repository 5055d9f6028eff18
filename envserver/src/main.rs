//! `ccqd-envserver`: serve the built-in QD tasks (or your own MJCF) over zenoh.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use ccqd_envserver::service::{Service, ServiceConfig};
use ccqd_envserver::{builtin, server::Server};
use ccqd_schemas::net::{NetConfig, DEFAULT_ENV_ENDPOINT};
use clap::Parser;

/// Serve MuJoCo QD tasks over zenoh: batched reset/step of many envs per request.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Server id used in key expressions (ccqd/env/<id>/...). Default: host-pid.
    #[arg(long)]
    id: Option<String>,
    /// zenoh endpoints to listen on.
    #[arg(long, default_values_t = [DEFAULT_ENV_ENDPOINT.to_string()])]
    listen: Vec<String>,
    /// zenoh endpoints to connect to (routers or peers).
    #[arg(long)]
    connect: Vec<String>,
    /// A zenoh JSON5 config file; --listen/--connect apply on top of it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Threads stepping envs (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Cap on envs alive at once across all sessions.
    #[arg(long, default_value_t = 16_384)]
    max_envs: u64,
    /// Close sessions idle for this many seconds.
    #[arg(long, default_value_t = 600.0)]
    idle_timeout: f64,
    /// Refuse requests larger than this many bytes.
    #[arg(long, default_value_t = 64 << 20)]
    max_request_bytes: usize,
    /// Serve only these built-in tasks (comma separated; default: all).
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<String>,
    /// Serve your own MJCF model (needs --task).
    #[arg(long, requires = "task")]
    model: Option<PathBuf>,
    /// Task definition (TOML) for --model.
    #[arg(long, requires = "model")]
    task: Option<PathBuf>,
    /// List the built-in tasks and exit.
    #[arg(long)]
    list_tasks: bool,
    /// Exit when standard input closes. Launchers (the optimizer's embedded
    /// default, tests) set it so that a killed launcher takes its server along.
    #[arg(long)]
    exit_with_stdin: bool,
}

fn run(args: Args) -> anyhow::Result<()> {
    if args.list_tasks {
        for t in builtin::all()? {
            let s = &t.spec;
            println!(
                "{:16} obs {:4} act {:3} desc {} offset {:8.4}  {}",
                s.name,
                s.observation_space.dim(),
                s.action_space.dim(),
                s.descriptor.dim,
                s.reward_offset,
                s.description
            );
        }
        return Ok(());
    }
    if !(args.idle_timeout.is_finite() && args.idle_timeout > 0.0) {
        bail!(
            "--idle-timeout must be a positive number of seconds, got {}",
            args.idle_timeout
        );
    }
    let tasks = match (&args.model, &args.task) {
        (Some(model), Some(task)) => vec![Arc::new(builtin::custom(model, task)?)],
        _ if args.tasks.is_empty() => builtin::all()?,
        _ => args
            .tasks
            .iter()
            .map(|n| builtin::task(n).map(Arc::new))
            .collect::<Result<_, _>>()?,
    };
    let host = std::env::var("HOSTNAME")
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into());
    let id = args.id.unwrap_or_else(|| {
        format!(
            "{}-{}",
            host.replace(|c: char| !c.is_ascii_alphanumeric(), "-"),
            std::process::id()
        )
    });
    let mut config = ServiceConfig {
        server_id: id,
        max_envs: args.max_envs,
        idle_timeout: Duration::from_secs_f64(args.idle_timeout),
        max_request_bytes: args.max_request_bytes,
        ..ServiceConfig::default()
    };
    if let Some(t) = args.threads {
        config.threads = t;
    }
    let net = NetConfig {
        config_file: args.zenoh_config,
        listen: args.listen,
        connect: args.connect,
    };
    let service = Service::new(config, tasks)?;
    let server = Server::start(service, &net).context("starting the env server")?;
    let info = server.service().info();
    // One machine-readable line on stdout so launchers know the server is up.
    println!(
        "ccqd-envserver ready id={} tasks={} threads={} listen={}",
        info.server_id,
        info.tasks.len(),
        info.threads,
        net.listen.join(",")
    );
    if args.exit_with_stdin {
        // Blocks until the launcher's end of the pipe closes.
        let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
        tracing::info!("standard input closed; shutting down");
        server.stop();
        return Ok(());
    }
    server.wait();
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ccqd-envserver: {e:#}");
            ExitCode::from(2)
        }
    }
}
