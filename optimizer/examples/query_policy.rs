//! Query a served archive: list its elites, fetch the best one's
//! parameters, and have the service compute actions.
//!
//! ```text
//! ccqd serve runs/demo                       # serves run id "demo" on tcp/127.0.0.1:7460
//! cargo run -p ccqd-optimizer --example query_policy -- [RUN_ID] [ENDPOINT]
//! ```

use std::time::Duration;

use ccqd_schemas::net::{NetConfig, PolicyClient, DEFAULT_POLICY_ENDPOINT};
use ccqd_schemas::policy::EliteSelector;
use ccqd_schemas::Array;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let run_id = args.next().unwrap_or_else(|| "demo".into());
    let endpoint = args
        .next()
        .unwrap_or_else(|| DEFAULT_POLICY_ENDPOINT.into());
    let session = NetConfig {
        config_file: None,
        listen: Vec::new(),
        connect: vec![endpoint.clone()],
    }
    .open()?;
    let client = PolicyClient::new(&session, &run_id, Duration::from_secs(5))?;
    let list = client.list()?;
    println!(
        "run {} ({}): {} elites in {} cells, layout {:?}, generation {}",
        list.run_id,
        list.task,
        list.elites.len(),
        list.num_cells,
        list.layout,
        list.generation
    );
    let best = client.params(EliteSelector::Best)?;
    println!(
        "best elite: cell {} fitness {:.2} descriptor {:?}, {} parameters",
        best.elite.cell, best.elite.fitness, best.elite.descriptor, best.params.shape[0]
    );
    let obs_dim = list.layout[0] as usize;
    let obs = Array::from_f32(vec![2, obs_dim as u64], &vec![0.0; 2 * obs_dim]);
    let reply = client.act(EliteSelector::Cell(best.elite.cell), obs)?;
    println!(
        "actions of cell {} for two zero observations: {:?}",
        reply.elite.cell,
        reply.actions.to_f32()?
    );
    Ok(())
}
