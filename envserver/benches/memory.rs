//! Resident memory of a `ccqd-envserver` process across sessions: opens
//! 16,000 hopper_uni envs, resets and steps them a few times, closes them,
//! ten times over, and prints the server's resident set after each cycle
//! and the ratio of the last to the first (target <= 1.5: memory is reused,
//! not leaked or fragmented), beside what the envs reserve
//! (`--list-tasks`' bytes per env).
//! `cargo bench -p ccqd-envserver --bench memory [-- --envs 16000 --cycles 10 --task hopper_uni]`

use std::time::Duration;

use ccqd_envserver::builtin;
use ccqd_schemas::messages::env::{AutoresetMode, OpenRequest};
use ccqd_schemas::{Array, PROTOCOL_VERSION};

mod support;
use support::{arg, Server};

/// Resident memory of `pid` in bytes (`VmRSS`).
fn rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .unwrap()
        * 1024
}

fn main() {
    let envs: u32 = arg("--envs").and_then(|s| s.parse().ok()).unwrap_or(16_000);
    let cycles: usize = arg("--cycles").and_then(|s| s.parse().ok()).unwrap_or(10);
    let task_name = arg("--task").unwrap_or_else(|| "hopper_uni".into());
    let task = builtin::task(&task_name).unwrap();
    let server = Server::start(
        "bench-mem",
        &["--tasks", &task_name, "--max-envs", &envs.to_string()],
        Duration::from_secs(120),
    );
    let client = &server.client;
    let pid = server.child.id();
    let idle = rss(pid);
    let actions = Array::from_f32(
        vec![envs as u64, task.act_dim() as u64],
        &vec![0.1; envs as usize * task.act_dim()],
    );
    let mut after = Vec::new();
    println!(
        "{envs} {task_name} envs opened, reset, stepped 5 times and closed, {cycles} times; server resident memory after each cycle (idle: {:.0} MB)",
        idle as f64 / 1e6
    );
    println!("| cycle | resident MB |");
    println!("|---:|---:|");
    for c in 0..cycles {
        let o = client
            .open(&OpenRequest {
                protocol_version: PROTOCOL_VERSION,
                task: task_name.clone(),
                num_envs: envs,
                seed: c as u64,
                episode_len: None,
                autoreset: AutoresetMode::NextStep,
            })
            .unwrap();
        client.reset(o.session_id, None).unwrap();
        for _ in 0..5 {
            client.step(o.session_id, actions.clone()).unwrap();
        }
        client.close(o.session_id).unwrap();
        after.push(rss(pid));
        println!("| {} | {:.0} |", c + 1, after[c] as f64 / 1e6);
    }
    println!(
        "last / first cycle: {:.2} (target <= 1.5); each env holds {} bytes ({} MB reserved for {envs}), of which about {:.0} kB resident",
        after[cycles - 1] as f64 / after[0] as f64,
        task.bytes_per_env,
        task.bytes_per_env * envs as u64 / 1_000_000,
        after[0].saturating_sub(idle) as f64 / envs as f64 / 1e3
    );
}
