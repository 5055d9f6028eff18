//! Query a served archive from Rust: list its elites, fetch the best one's
//! parameters, and have the service compute actions for two observations
//! of zeros (for a conv policy: two black frames).
//!
//! ```text
//! ccqd serve runs/demo        # serves run id "demo" on tcp/127.0.0.1:7460
//! cargo run -p ccqd-optimizer --example query_policy -- [RUN_ID [ENDPOINT [ZENOH_CONFIG]]]
//! ```
//!
//! * `RUN_ID`: the served run's id, by default the run directory's name (`demo`);
//! * `ENDPOINT`: where the service listens (default `tcp/127.0.0.1:7460`),
//!   e.g. `tls/10.0.0.1:7460` for another host (docs/deployment.md);
//! * `ZENOH_CONFIG`: a zenoh config file, e.g. `configs/zenoh/secure-policy-client.json5`
//!   for a service behind TLS.

use std::time::Duration;

use anyhow::Context;
use ccqd_schemas::messages::policy::EliteSelector;
use ccqd_schemas::nets::layout::PolicyLayout;
use ccqd_schemas::nets::mlp::MlpLayout;
use ccqd_schemas::wire::net::{NetConfig, PolicyClient, DEFAULT_POLICY_ENDPOINT};
use ccqd_schemas::{Array, DType};

const USAGE: &str = "usage: query_policy [RUN_ID [ENDPOINT [ZENOH_CONFIG]]]";

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "-h" || a == "--help") {
        println!("{USAGE}");
        return Ok(());
    }
    anyhow::ensure!(args.len() <= 3, "{USAGE}");
    let run_id = args.first().cloned().unwrap_or_else(|| "demo".into());
    let endpoint = args
        .get(1)
        .cloned()
        .unwrap_or_else(|| DEFAULT_POLICY_ENDPOINT.into());
    let session = NetConfig {
        mode: None,
        config_file: args.get(2).map(Into::into),
        listen: Vec::new(),
        connect: vec![endpoint.clone()],
    }
    .open()
    .with_context(|| format!("joining {endpoint}"))?;
    let client = PolicyClient::new(&session, &run_id, Duration::from_secs(5))?;
    let list = client
        .list()
        .with_context(|| format!("listing run {run_id:?} at {endpoint}"))?;
    // Servers that predate conv policies send only the MLP's layout.
    let network = match &list.network {
        Some(n) => n.clone(),
        None => PolicyLayout::from(MlpLayout {
            sizes: list.layout.iter().map(|&s| s as usize).collect(),
        }),
    };
    println!(
        "run {} ({}): {} elites in {} cells, network {}, generation {}",
        list.run_id,
        list.task,
        list.elites.len(),
        list.num_cells,
        network.describe(),
        list.generation
    );
    let best = client.params(EliteSelector::Best)?;
    println!(
        "best elite: cell {} fitness {:.2} descriptor {:?}, {} parameters",
        best.elite.cell, best.elite.fitness, best.elite.descriptor, best.params.shape[0]
    );
    let obs_dim = network.obs_dim();
    let obs = Array::from_f32(vec![2, obs_dim as u64], &vec![0.0; 2 * obs_dim]);
    let reply = client.act(EliteSelector::Cell(best.elite.cell), obs)?;
    let actions = match reply.actions.dtype {
        DType::I64 => format!("action indices {:?}", reply.actions.to_i64()?),
        _ => format!("actions {:?}", reply.actions.to_f32()?),
    };
    println!(
        "cell {} for two observations of zeros: {actions}",
        reply.elite.cell
    );
    Ok(())
}
