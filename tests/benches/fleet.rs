//! Evaluation across env-server processes, two measurements in one run:
//!
//! 1. **Scaling**: env-steps/s of one evaluation of 100 hopper_uni policies
//!    (the cpu preset's (64, 64)) with 1, 2 and 4 `ccqd-envserver`
//!    processes on this machine, each with `max(1, cores / k)` stepping
//!    threads, and the ratio to one server.
//! 2. **Link latency**: seconds per evaluation, step by step against
//!    server-side rollouts, with 0, 1 and 5 ms added to every reply
//!    (`faulty-envserver --delay-ms`, the same server with a delay in front).
//! 3. **Pipelining** (`ccqd run --pipeline`): seconds per evaluation of 100
//!    policies of the paper's (256, 256), lock-step against two half-batches
//!    in flight, with identical results checked. Once with optimizer and
//!    server sharing every core, once as two one-core hosts (the optimizer
//!    pinned to core 0, a one-thread server to core 1, with `taskset`).
//!    Beside them, the bound: two lanes can at best hide the shorter of the
//!    lock-step evaluation's inference time I and step round trips S, so
//!    lock-step T over pipelined is at most T / (T - min(I, S)). The two
//!    alternate evaluation by evaluation, and every pipelined result is
//!    checked against its lock-step twin.
//!    (`--delay-ms` cannot stand in for a link here: the server answers
//!    steps on zenoh's receiving thread, so a delay inside it holds back the
//!    other half's request too, which a real link's latency would not.)
//!
//! Medians over `--repeats` evaluations (default 5), same policies and seeds.
//! `cargo build --release --workspace --bins && cargo bench -p ccqd-tests --bench fleet`

use std::path::PathBuf;
use std::time::{Duration, Instant};

use ccqd_optimizer::eval::envproc::EnvServerProcess;
use ccqd_optimizer::eval::evaluator::Evaluator;
use ccqd_optimizer::eval::fleet::FleetOptions;
use ccqd_optimizer::policy::{LayoutInit, MlpLayout, PolicyLayout};
use ccqd_optimizer::runs::config;
use ccqd_optimizer::runs::run::{self, EnvSource};
use rand::SeedableRng;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn release(name: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../target/release")
        .join(name);
    assert!(
        p.exists(),
        "{} missing: cargo build --release --workspace --bins",
        p.display()
    );
    p
}

/// An evaluator using exactly `servers`.
fn evaluator(servers: &[&EnvServerProcess], rollouts: bool) -> Evaluator {
    let mut cfg = config::resolve(
        "cpu",
        None,
        &[config::parse_override("task=hopper_uni").unwrap()],
    )
    .unwrap();
    cfg.episode_len = Some(1000);
    let source = EnvSource {
        endpoints: servers.iter().map(|s| s.endpoint()).collect(),
        zenoh_config: None,
        fleet: FleetOptions {
            only: servers.iter().map(|s| s.id.clone()).collect(),
            request_timeout: Duration::from_secs(60),
            ..FleetOptions::default()
        },
        server_rollouts: rollouts,
        pipeline: false,
    };
    let mut ev = run::evaluator(&source, &cfg).expect("connect to the servers");
    // Every server joins before timing starts.
    let start = Instant::now();
    while ev.fleet().members().len() < servers.len() && start.elapsed() < Duration::from_secs(20) {
        let _ = ev.evaluate(&MlpLayout::new(11, &[4], 3).into(), &[&[0.0; 63]], &[0]);
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        ev.fleet().members().len(),
        servers.len(),
        "every server joined"
    );
    ev
}

/// Median seconds and env-steps/s of evaluating `params` `repeats` times.
fn time(
    ev: &mut Evaluator,
    layout: &PolicyLayout,
    params: &[Vec<f32>],
    repeats: usize,
) -> (f64, f64) {
    let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
    let seeds: Vec<u64> = (0..params.len() as u64).collect();
    ev.evaluate(layout, &refs, &seeds).unwrap(); // warm-up: sessions, throughput estimates
    let (mut secs, mut rates) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        let t = Instant::now();
        let r = ev.evaluate(layout, &refs, &seeds).unwrap();
        let s = t.elapsed().as_secs_f64();
        secs.push(s);
        rates.push(r.env_steps as f64 / s);
    }
    (median(secs), median(rates))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let repeats: usize = args
        .iter()
        .position(|a| a == "--repeats")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let layout = PolicyLayout::Mlp(MlpLayout::new(11, &[64, 64], 3));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let params: Vec<Vec<f32>> = (0..100).map(|_| layout.init(&mut rng)).collect();
    let server = release("ccqd-envserver");

    println!("Evaluation of 100 hopper_uni policies (64, 64) over k env-server processes on {cores} cores; medians of {repeats}");
    println!("| servers | threads each | env-steps/s | vs 1 server |");
    println!("|---:|---:|---:|---:|");
    let mut base = 0.0;
    for k in [1usize, 2, 4] {
        let threads = (cores / k).max(1).to_string();
        let procs: Vec<EnvServerProcess> = (0..k)
            .map(|i| {
                EnvServerProcess::start_binary(
                    &server,
                    &format!("bench-scale-{k}-{i}"),
                    &["--tasks", "hopper_uni", "--threads", &threads],
                )
                .unwrap()
            })
            .collect();
        let refs: Vec<&EnvServerProcess> = procs.iter().collect();
        let mut ev = evaluator(&refs, false);
        let (_, rate) = time(&mut ev, &layout, &params, repeats);
        if k == 1 {
            base = rate;
        }
        println!("| {k} | {threads} | {rate:.0} | {:.2} |", rate / base);
    }
    println!(
        "Every server process and the optimizer's inference share this machine's {cores} \
         cores, and one server already steps on all of them: more processes can only \
         overlap transport and inference with physics, so the ratio is bounded by the \
         cores, not by the number of processes."
    );

    println!();
    println!("Seconds per evaluation (100 policies, hopper_uni, one server) with a delay added to every reply; medians of {repeats}");
    println!("| added latency | step by step | server-side rollouts | step / rollouts |");
    println!("|---:|---:|---:|---:|");
    let faulty = release("faulty-envserver");
    for ms in [0.0, 1.0, 5.0] {
        let p = EnvServerProcess::start_binary(
            &faulty,
            &format!("bench-delay-{ms}"),
            &["--tasks", "hopper_uni", "--delay-ms", &ms.to_string()],
        )
        .unwrap();
        let mut step = evaluator(&[&p], false);
        let (s_step, _) = time(&mut step, &layout, &params, repeats);
        drop(step);
        let mut roll = evaluator(&[&p], true);
        let (s_roll, _) = time(&mut roll, &layout, &params, repeats);
        println!(
            "| {ms} ms | {s_step:.3} s | {s_roll:.3} s | {:.1} |",
            s_step / s_roll
        );
    }

    println!();
    let big = PolicyLayout::Mlp(MlpLayout::new(11, &[256, 256], 3));
    let params: Vec<Vec<f32>> = (0..100).map(|_| big.init(&mut rng)).collect();
    println!("Seconds per evaluation of 100 hopper_uni policies (256, 256), one server, lock-step against two half-batches in flight (--pipeline); medians of {repeats}");
    println!(
        "| setting | lock-step | pipelined | lock-step / pipelined | overlap bound T / (T - min(I, S)) |"
    );
    println!("|---|---:|---:|---:|---:|");
    let all = cores.to_string();
    let settings: [(&str, &[&str], bool); 2] = [
        (
            "optimizer and server on all cores",
            &["--threads", &all],
            false,
        ),
        ("two one-core hosts", &["--threads", "1"], true),
    ];
    for (i, (what, flags, pinned)) in settings.into_iter().enumerate() {
        if pinned && cores < 2 {
            println!("| {what} | needs 2 cores | | | |");
            continue;
        }
        let mut args = vec!["--tasks", "hopper_uni"];
        args.extend_from_slice(flags);
        let p =
            EnvServerProcess::start_binary(&server, &format!("bench-pipeline-{i}"), &args).unwrap();
        let (me, it) = (std::process::id().to_string(), p.child.id().to_string());
        let pin = |pid: &str, core: &str| {
            let ok = std::process::Command::new("taskset")
                .args(["-a", "-p", "-c", core, pid])
                .stdout(std::process::Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
            assert!(
                ok,
                "taskset -a -p -c {core} {pid} failed (util-linux's taskset needed)"
            );
        };
        let all_cores = format!("0-{}", cores - 1);
        if pinned {
            pin(&it, "1");
            pin(&me, "0");
        }
        let mut lock = evaluator(&[&p], false);
        let mut piped = evaluator(&[&p], false);
        piped.lanes = 2;
        // Alternated evaluation by evaluation, so that drift hits both; each
        // pipelined result must equal its lock-step twin.
        let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
        let seeds: Vec<u64> = (0..100).collect();
        lock.evaluate(&big, &refs, &seeds).unwrap(); // warm-up: sessions
        piped.evaluate(&big, &refs, &seeds).unwrap();
        let (mut t_lock, mut t_piped, mut hidden) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..repeats {
            let t = Instant::now();
            let a = lock.evaluate(&big, &refs, &seeds).unwrap();
            t_lock.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let b = piped.evaluate(&big, &refs, &seeds).unwrap();
            t_piped.push(t.elapsed().as_secs_f64());
            assert!(
                a.fitness == b.fitness
                    && a.descriptors == b.descriptors
                    && a.env_steps == b.env_steps,
                "pipelined results differ from lock-step"
            );
            // Overlap can at best hide the shorter of the lock-step
            // evaluation's inference (I) and step round trips (S).
            hidden.push(a.inference_s.min(a.step_s));
        }
        let (s_lock, s_piped, hide) = (median(t_lock), median(t_piped), median(hidden));
        if pinned {
            pin(&me, &all_cores);
        }
        println!(
            "| {what} | {s_lock:.3} s | {s_piped:.3} s | {:.2} | {:.2} |",
            s_lock / s_piped,
            s_lock / (s_lock - hide)
        );
    }
}
