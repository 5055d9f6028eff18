//! Where one MAP-Elites generation's wall time goes, for hopper_uni with
//! 100 policies of the paper's size (256, 256):
//! * physics: the same generation replayed in process (same reset seeds,
//!   same actions, all cores), i.e. what the env server computes;
//! * policy inference: batched candle forward passes;
//! * transport and encoding: step round trips minus physics;
//! * archive and bookkeeping: the rest (variation, insertion, metrics).
//!
//! Target: everything but physics <= 30% of the generation.
//! `cargo bench -p ccqd-tests --bench me_generation [-- --generations 7]`

use std::sync::Arc;
use std::time::Instant;

use ccqd_envserver::{builtin, session::Session};
use ccqd_optimizer::runs::config;
use ccqd_optimizer::runs::run;
use ccqd_schemas::messages::env::AutoresetMode;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let generations: usize = args
        .iter()
        .position(|a| a == "--generations")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(7);
    let cfg = config::resolve(
        "paper",
        None,
        &[config::parse_override("task=hopper_uni").unwrap()],
    )
    .unwrap();
    std::env::set_var(
        "CCQD_ENVSERVER",
        env!("CARGO_MANIFEST_DIR").to_string() + "/../target/release/ccqd-envserver",
    );
    let mut evaluator = run::evaluator(&run::EnvSource::default(), &cfg)
        .expect("start env server (cargo build --release --bins first)");
    let spec = evaluator.spec.clone();
    let state = run::initial_state(&cfg, &spec).expect("the initial state");
    let qd_offset = spec.reward_offset * evaluator.episode_len() as f64;
    let mut me = run::generation_loop(&cfg, &spec, state, qd_offset).expect("the emitter");
    evaluator.keep_actions = true;

    let task = Arc::new(builtin::task(&cfg.task).unwrap());
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let (mut total, mut physics, mut infer, mut transport, mut book, mut steps) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    // Generation 0 (random policies) warms up; the rest are measured.
    for g in 0..=generations {
        let (row, timing, ev) = me.step(&mut evaluator).unwrap();
        let n = ev.seeds.len();
        let mut session = Session::new(
            task.clone(),
            n,
            cfg.seed,
            evaluator.episode_len(),
            AutoresetMode::Disabled,
        );
        let t = Instant::now();
        session.reset(&pool, Some(&ev.seeds)).unwrap();
        for a in &ev.actions {
            session.step(&pool, a).unwrap();
        }
        let phys = t.elapsed().as_secs_f64();
        if g == 0 {
            continue;
        }
        total.push(timing.total_s);
        physics.push(phys);
        infer.push(timing.inference_s);
        transport.push((timing.step_s - phys).max(0.0));
        book.push(timing.total_s - timing.inference_s - timing.step_s);
        steps.push(row.env_steps as f64);
    }
    let t = median(total.clone());
    println!("ME generation on hopper_uni, 100 policies (256, 256), {threads} threads; medians over {generations} generations");
    println!("| part | seconds | share |");
    println!("|---|---:|---:|");
    for (name, v) in [
        ("physics (in-process replay)", &physics),
        ("policy inference", &infer),
        ("transport and encoding", &transport),
        ("archive and bookkeeping", &book),
    ] {
        let m = median(v.clone());
        println!("| {name} | {m:.3} | {:.1}% |", 100.0 * m / t);
    }
    println!("| generation | {t:.3} | 100% |");
    let shares: Vec<f64> = total
        .iter()
        .zip(&physics)
        .map(|(t, p)| 1.0 - p / t)
        .collect();
    println!(
        "everything but physics: {:.1}% of the generation (median per generation; target <= 30%)",
        100.0 * median(shares)
    );
    let _ = steps;
}
