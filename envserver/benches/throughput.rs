//! Env-steps/s for each task with 100 envs, three ways, in one run:
//! (a) a single-threaded loop over the envs (MuJoCo through mujoco-rs plus
//!     our observation/reward code, no server);
//! (b) the server's batched stepping in process, on all cores;
//! (c) the same over zenoh, from this process to a `ccqd-envserver` child
//!     process on loopback;
//! (p) the same envs over zenoh as two half-batch sessions, each stepped by
//!     its own client thread: one half's request is in flight while the
//!     other's reply is read and its next request sent (pipelined).
//! Beside them, the machine's own ceiling: the same envs split over
//! independent threads that never synchronise ("ideal"); on shared virtual
//! cores it is often well below 2x, and it bounds (b)/(a). And the ceiling
//! of (c) and (p) where (b) keeps every core busy: the CPU seconds per
//! env-step of (b) (this process) over those of (c) (this process and the
//! server's together), "cpu (b)/(c)": however the transport's work is
//! overlapped with stepping, it has to run on the same cores.
//! Random actions, Gymnasium next-step autoreset; only simulated steps count.
//! `cargo bench -p ccqd-envserver --bench throughput [-- --reps 5 --steps 200 --tasks a,b]`

use std::sync::Arc;
use std::time::{Duration, Instant};

use ccqd_envserver::env::{env_seed, Env};
use ccqd_envserver::{builtin, session::Session};
use ccqd_schemas::messages::env::{AutoresetMode, OpenRequest};
use ccqd_schemas::wire::net::EnvClient;
use ccqd_schemas::{Array, PROTOCOL_VERSION};
use rand::{Rng, SeedableRng};

mod support;
use support::{arg, cpu_seconds, Server};

const N: usize = 100;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let reps: usize = arg("--reps").and_then(|s| s.parse().ok()).unwrap_or(5);
    let steps: usize = arg("--steps").and_then(|s| s.parse().ok()).unwrap_or(200);
    let tasks: Vec<String> = arg("--tasks")
        .map(|s| s.split(',').map(String::from).collect())
        .unwrap_or_else(|| builtin::names().map(String::from).collect());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cores)
        .build()
        .unwrap();

    // (c)'s server: a separate process on a loopback port.
    let server = Server::start(
        "bench",
        &["--threads", &cores.to_string()],
        Duration::from_secs(30),
    );
    let client = &server.client;

    println!("{N} envs, {steps} steps x {reps} reps (median), {cores} cores; env-steps/s");
    println!("| task | (a) 1 thread, no server | (b) in process, {cores} threads | (c) over zenoh | (p) over zenoh, pipelined | (b)/(a) | (c)/(b) | (p)/(b) | ideal/(a) | (b)/ideal | cpu (b)/(c) |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let (me, server_pid) = (std::process::id(), server.child.id());
    for name in &tasks {
        let task = Arc::new(builtin::task(name).unwrap());
        let a_dim = task.act_dim();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let actions: Vec<Vec<f32>> = (0..steps)
            .map(|_| {
                (0..N * a_dim)
                    .map(|_| rng.random_range(-1.0..1.0))
                    .collect()
            })
            .collect();

        // Modes interleave rep by rep so that machine drift hits all three
        // alike; the ratios are medians of per-rep ratios.
        let (mut single, mut batched, mut remote, mut ba, mut cb, mut ia) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        let (mut piped, mut pb, mut bi) = (vec![], vec![], vec![]);
        // CPU seconds and env-steps of (b) and of (c), summed over the reps.
        let (mut cpu_b, mut cpu_c) = ((0.0, 0usize), (0.0, 0usize));
        for rep in 0..reps {
            let a = run_single(&task, &actions, rep as u64);
            let both = || cpu_seconds(me) + cpu_seconds(server_pid);
            let before = cpu_seconds(me);
            let (steps, b) = run_batched(&task, &pool, &actions, rep as u64);
            cpu_b = (cpu_b.0 + cpu_seconds(me) - before, cpu_b.1 + steps);
            let before = both();
            let (steps, secs) = remote_steps(client, name, a_dim, &actions, rep as u64, 0..N);
            cpu_c = (cpu_c.0 + both() - before, cpu_c.1 + steps);
            let c = steps as f64 / secs;
            let p = run_pipelined(client, name, a_dim, &actions, rep as u64);
            piped.push(p);
            pb.push(p / b);
            single.push(a);
            batched.push(b);
            remote.push(c);
            ba.push(b / a);
            cb.push(c / b);
            let ideal = run_ideal(&task, &actions, rep as u64, cores);
            ia.push(ideal / a);
            bi.push(b / ideal);
        }
        let (a, b, c, p) = (
            median(single),
            median(batched),
            median(remote),
            median(piped),
        );
        let per_step = |(cpu, steps): (f64, usize)| cpu / steps as f64;
        println!(
            "| {name} | {a:.0} | {b:.0} | {c:.0} | {p:.0} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            median(ba),
            median(cb),
            median(pb),
            median(ia),
            median(bi),
            per_step(cpu_b) / per_step(cpu_c)
        );
    }
}

/// Steps envs `range` of the batch through every action row; returns simulated steps.
fn loop_envs(
    task: &Arc<ccqd_envserver::task::Task>,
    actions: &[Vec<f32>],
    seed: u64,
    range: std::ops::Range<usize>,
) -> usize {
    let a_dim = task.act_dim();
    let mut envs: Vec<Env> = range
        .clone()
        .map(|i| Env::new(task.clone(), env_seed(seed, i as u64), 250))
        .collect();
    envs.iter_mut().for_each(|e| e.reset(None));
    let (mut o, mut f) = (vec![0.0; task.obs_dim()], vec![0.0; task.desc_dim()]);
    let mut count = 0;
    for a in actions {
        for (e, a) in envs
            .iter_mut()
            .zip(a[range.start * a_dim..range.end * a_dim].chunks(a_dim))
        {
            count += e.step(a, true, &mut o, &mut f).active as usize;
        }
    }
    count
}

/// (a): one thread loops over the envs; no rayon, no server.
fn run_single(task: &Arc<ccqd_envserver::task::Task>, actions: &[Vec<f32>], seed: u64) -> f64 {
    let start = Instant::now();
    let count = loop_envs(task, actions, seed, 0..N);
    count as f64 / start.elapsed().as_secs_f64()
}

/// The ceiling: `threads` independent threads, each looping over its share.
fn run_ideal(
    task: &Arc<ccqd_envserver::task::Task>,
    actions: &[Vec<f32>],
    seed: u64,
    threads: usize,
) -> f64 {
    let start = Instant::now();
    let count: usize = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                s.spawn(move || {
                    loop_envs(task, actions, seed, k * N / threads..(k + 1) * N / threads)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).sum()
    });
    count as f64 / start.elapsed().as_secs_f64()
}

/// (b): the server's batched step, in process; (simulated steps, steps/s).
fn run_batched(
    task: &Arc<ccqd_envserver::task::Task>,
    pool: &rayon::ThreadPool,
    actions: &[Vec<f32>],
    seed: u64,
) -> (usize, f64) {
    let mut s = Session::new(task.clone(), N, seed, 250, AutoresetMode::NextStep);
    s.reset(pool, None).unwrap();
    let (start, mut count) = (Instant::now(), 0usize);
    for a in actions {
        let r = s.step(pool, a).unwrap();
        count += r.active.data.iter().filter(|&&b| b == 1).count();
    }
    (count, count as f64 / start.elapsed().as_secs_f64())
}

/// (c): envs `range` of the batch as one session stepped over zenoh in the
/// server process; returns (simulated steps, seconds).
fn remote_steps(
    client: &EnvClient,
    name: &str,
    a_dim: usize,
    actions: &[Vec<f32>],
    seed: u64,
    range: std::ops::Range<usize>,
) -> (usize, f64) {
    let n = range.len();
    let opened = client
        .open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: name.to_string(),
            num_envs: n as u32,
            seed: seed.wrapping_add(range.start as u64),
            episode_len: Some(250),
            autoreset: AutoresetMode::NextStep,
        })
        .unwrap();
    client.reset(opened.session_id, None).unwrap();
    let (start, mut count) = (Instant::now(), 0usize);
    for a in actions {
        let r = client
            .step(
                opened.session_id,
                Array::from_f32(
                    vec![n as u64, a_dim as u64],
                    &a[range.start * a_dim..range.end * a_dim],
                ),
            )
            .unwrap();
        count += r.active.data.iter().filter(|&&b| b == 1).count();
    }
    let secs = start.elapsed().as_secs_f64();
    client.close(opened.session_id).unwrap();
    (count, secs)
}

/// (p): two half-batch sessions, each stepped by its own thread.
fn run_pipelined(
    client: &EnvClient,
    name: &str,
    a_dim: usize,
    actions: &[Vec<f32>],
    seed: u64,
) -> f64 {
    let start = Instant::now();
    let steps: usize = std::thread::scope(|s| {
        let halves = [0..N / 2, N / 2..N];
        let handles: Vec<_> = halves
            .into_iter()
            .map(|r| s.spawn(move || remote_steps(client, name, a_dim, actions, seed, r).0))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).sum()
    });
    steps as f64 / start.elapsed().as_secs_f64()
}
