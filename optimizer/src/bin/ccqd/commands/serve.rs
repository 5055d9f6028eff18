//! `ccqd serve`, `router` and `act`: archives served, and queried.

use std::path::PathBuf;

use anyhow::Context;
use ccqd_optimizer::runs::{report, serve};
use ccqd_schemas::messages::policy::{ActRequest, EliteSelector};
use ccqd_schemas::wire::net::{NetConfig, DEFAULT_POLICY_ENDPOINT, DEFAULT_ROUTER_ENDPOINT};
use ccqd_schemas::{Array, DType, PROTOCOL_VERSION};
use clap::Args;

/// Serve a run's archive over zenoh (list elites, fetch parameters, act)
/// until stopped; see schemas/PROTOCOL.md, "Policy service".
#[derive(Args, Debug)]
pub struct Serve {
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
}

impl Serve {
    pub fn execute(self) -> anyhow::Result<()> {
        let Serve {
            run_dir,
            listen,
            connect,
            run_id,
            zenoh_config,
            zenoh_mode,
            exit_with_stdin,
        } = self;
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
            r.archive.cell_elites().len(),
            run_dir.display(),
            reach.join(", ")
        );
        wait_until_stopped(exit_with_stdin);
        Ok(())
    }
}

/// A zenoh router and nothing else: the one address that env servers,
/// optimizers, policy services and their clients on other networks
/// connect to (docs/deployment.md). Runs until stopped.
#[derive(Args, Debug)]
pub struct Router {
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
}

impl Router {
    pub fn execute(self) -> anyhow::Result<()> {
        let Router {
            zenoh_config,
            listen,
            connect,
            exit_with_stdin,
        } = self;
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
        Ok(())
    }
}

/// Actions of one elite for observations given as JSON with --obs, or read
/// from standard input until it closes (`[[o1, o2, ...], ...]`, or one
/// `[o1, o2, ...]`; a conv policy's: frame values 0 to 255); prints
/// `{"actions": [[..], ..], "cell": ..}` (a conv policy's actions: `[[index], ..]`).
/// The same arithmetic as evaluation and the policy service.
#[derive(Args, Debug)]
pub struct Act {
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
}

impl Act {
    pub fn execute(self) -> anyhow::Result<()> {
        let Act {
            run_dir,
            obs,
            cell,
            nearest,
            best: _,
        } = self;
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
        let reply = service.act(&req)?;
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
        Ok(())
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
