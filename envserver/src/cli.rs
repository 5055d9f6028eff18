//! The command line of `ccqd-envserver`, as a library so that launchers
//! wrapping the service (the fault-injecting test server) share it.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use ccqd_schemas::wire::keys::EnvOp;
use ccqd_schemas::wire::net::{Handler, NetConfig, DEFAULT_ENV_ENDPOINT};
use clap::Args;

use crate::service::{Service, ServiceConfig};
use crate::{builtin, server::Server};

/// Serve MuJoCo QD tasks over zenoh: batched reset/step of many envs per request.
#[derive(Args, Debug, Clone)]
pub struct ServerArgs {
    /// Server id used in key expressions (ccqd/env/<id>/...). Default: host-pid.
    #[arg(long)]
    pub id: Option<String>,
    /// zenoh endpoints to listen on (repeatable). Default: the config
    /// file's, or without one tcp/127.0.0.1:7457 (loopback only).
    #[arg(long)]
    pub listen: Vec<String>,
    /// zenoh endpoints to connect to (routers or peers).
    #[arg(long)]
    pub connect: Vec<String>,
    /// A zenoh JSON5 config file; --listen/--connect apply on top of it.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// zenoh mode over the config file's: peer, or client for a server that
    /// only connects out to a router (docs/deployment.md).
    #[arg(long, value_parser = ["peer", "client", "router"])]
    pub zenoh_mode: Option<String>,
    /// Threads stepping envs (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Cap on envs alive at once across all sessions.
    #[arg(long, default_value_t = 16_384)]
    pub max_envs: u64,
    /// Cap on the memory those envs hold, in bytes (`--list-tasks` prints
    /// each task's bytes per env). Default: three quarters of the machine's memory.
    #[arg(long)]
    pub max_env_bytes: Option<u64>,
    /// Close sessions idle for this many seconds.
    #[arg(long, default_value_t = 600.0)]
    pub idle_timeout: f64,
    /// Refuse requests larger than this many bytes (advertised to clients,
    /// which then refuse larger ones before sending).
    #[arg(long, default_value_t = 64 << 20)]
    pub max_request_bytes: usize,
    /// Free pooled env memory after this many seconds with no session and
    /// no request (closed envs' memory is kept for reuse until then).
    #[arg(long, default_value_t = 60.0)]
    pub pool_idle_timeout: f64,
    /// Serve only these built-in tasks (comma separated; default: all).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Serve your own MJCF model (needs --task).
    #[arg(long, requires = "task")]
    pub model: Option<PathBuf>,
    /// Task definition (TOML) for --model.
    #[arg(long, requires = "model")]
    pub task: Option<PathBuf>,
    /// List the built-in tasks and exit.
    #[arg(long)]
    pub list_tasks: bool,
    /// Exit when standard input closes. Launchers (the optimizer's embedded
    /// default, tests) set it so that a killed launcher takes its server along.
    #[arg(long)]
    pub exit_with_stdin: bool,
}

/// Runs the server until it is stopped (or, with `--exit-with-stdin`,
/// until standard input closes). `wrap` may put a layer around the
/// request handler (identity for the real server).
pub fn run(
    args: ServerArgs,
    wrap: impl FnOnce(Handler<EnvOp>) -> Handler<EnvOp>,
) -> anyhow::Result<()> {
    if args.list_tasks {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        for t in builtin::all()? {
            let s = &t.spec;
            // A reader that stops early (`| head`) ends the listing, not the process with a panic.
            let line = writeln!(
                out,
                "{:16} obs {:4} act {:3} desc {} offset {:8.4} bytes/env {:8}  {}",
                s.name,
                s.observation_space.dim(),
                s.action_space.dim(),
                s.descriptor.dim,
                s.reward_offset,
                t.bytes_per_env,
                s.description
            );
            if line.is_err() {
                break;
            }
        }
        return Ok(());
    }
    if !(args.idle_timeout.is_finite() && args.idle_timeout > 0.0) {
        bail!(
            "--idle-timeout must be a positive number of seconds, got {}",
            args.idle_timeout
        );
    }
    if !(args.pool_idle_timeout.is_finite() && args.pool_idle_timeout >= 0.0) {
        bail!(
            "--pool-idle-timeout must be a number of seconds >= 0, got {}",
            args.pool_idle_timeout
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
        max_env_bytes: args
            .max_env_bytes
            .unwrap_or_else(crate::service::default_max_env_bytes),
        idle_timeout: Duration::from_secs_f64(args.idle_timeout),
        max_request_bytes: args.max_request_bytes,
        pool_idle: Duration::from_secs_f64(args.pool_idle_timeout),
        ..ServiceConfig::default()
    };
    if let Some(t) = args.threads {
        config.threads = t;
    }
    let net = NetConfig {
        mode: args.zenoh_mode,
        config_file: args.zenoh_config,
        listen: args.listen,
        connect: args.connect,
    }
    .listening_by_default(DEFAULT_ENV_ENDPOINT);
    let service = Service::new(config, tasks)?;
    let server = Server::start_wrapped(service, &net, wrap).context("starting the env server")?;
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

/// Logs to stderr, `info` unless `RUST_LOG` says otherwise.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        // Colour codes only on a terminal: logs piped to files or tests stay plain.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}
