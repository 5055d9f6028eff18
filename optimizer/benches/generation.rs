//! The training part of one generation of CCQD and of PGA-ME at the `cpu`
//! preset, side by side in one run, on hopper_uni's shapes (obs 11,
//! action 3, one descriptor, 256 cells): everything the emitter does
//! (`ask`: variation and PG offspring; `tell`: critics, PeVFAs,
//! representations, greedy actors) with the env replaced by random
//! returns, descriptors and transitions.
//!
//! ```text
//! cargo bench -p ccqd-optimizer --bench generation
//! ```
//! Per algorithm it prints the seconds, the GFLOP of the products
//! (counted as they run, from their shapes: `nn::count`), the GFLOP/s
//! achieved beside the machine's matmul ceiling measured in the same run,
//! and the candle ops per training step (tensors created plus writes in
//! place, during `tell`, over its training steps: `nn::count`). `BENCH_GENERATIONS`
//! rounds (default 3), after a first generation of random policies and a
//! recorded one.
//!
//! The last columns time the products alone: one generation records every
//! product's shape and layout (`nn::count::recording`), and in each round
//! each distinct one is run on its own, on every thread at once, on
//! operands of its layout (a narrowed one replayed compact), weighted by
//! its count. That sum is the floor
//! for any way of running the same products (stacking networks over
//! today's per-network products, say): it says how much of the time is
//! the products and how much everything around them. Every column is a
//! median over rounds of (ceiling, one generation of each algorithm, its
//! products alone), measured close together because the machine drifts.
//!
//! A last CPU table runs one more generation of each algorithm beside one
//! trained on stacked networks (PGA-ME's PG offspring, CCQD's
//! `algos/ccqd/stacked.rs`: the path off the CPU, forced onto the CPU
//! here): the seconds and the candle ops of each one's ask and tell,
//! the counts that off the CPU are kernel launches. `BENCH_STACKED=0`
//! leaves it out (scripts/generation-avx512.sh, which times the first
//! table only).
//!
//! `BENCH_DEVICE=cuda` (or `cuda-tf32`, in a build with `--features cuda`:
//! CONTRIBUTING.md, "The CUDA path") adds a table of each algorithm's
//! generation on that device beside one on the CPU, in alternation: the
//! seconds, their ratio, and the GFLOP/s of the CPU side's counted GFLOP
//! (the same products, which the count sees on the CPU only).

mod common;

use std::collections::BTreeMap;
use std::time::Instant;

use ccqd_optimizer::algos::ccqd::CcqdEmitter;
use ccqd_optimizer::algos::pga_me::PgaMeEmitter;
use ccqd_optimizer::algos::{emitter_for, registered, Algo, EmitterState, RunEmitter, TaskFacts};
use ccqd_optimizer::eval::evaluator::{Evaluation, NoEnvs};
use ccqd_optimizer::learn::replay::transition::Transition;
use ccqd_optimizer::nn::count::{recording, Counts, Product};
use ccqd_optimizer::nn::ops::time_products;
use ccqd_optimizer::nn::DeviceKind;
use ccqd_optimizer::policy::{MlpLayout, PolicyLayout};
use ccqd_optimizer::qd::archive::{Archive, Elite, Tessellation};
use ccqd_optimizer::qd::emitter::Feedback;
use ccqd_optimizer::runs::config::RunConfig;
use common::{matmul_gflops, median};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// As the `ccqd` binary: candle allocates per op.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const OBS: usize = 11;
const ACT: usize = 3;
/// Transitions per offspring: hopper's early episodes are short.
const EPISODE: usize = 100;

/// One algorithm's run: its emitter, state and archive.
struct Side {
    algo: Algo,
    config: RunConfig,
    emitter: RunEmitter,
    state: EmitterState,
    archive: Archive,
    layout: PolicyLayout,
    rng: ChaCha8Rng,
    /// Per measured generation: (ask s, tell s, ask counts, tell counts).
    rows: Vec<(f64, f64, Counts, Counts)>,
    /// The products of one recorded generation, by shape.
    products: BTreeMap<Product, u64>,
}

impl Side {
    fn new(algo: Algo, device: DeviceKind) -> Side {
        Self::with(algo, device, |config, layout| {
            emitter_for(algo, &config.algo_configs(), layout, &TaskFacts::unit(1))
                .unwrap_or_else(|e| panic!("the emitter builds: {e}"))
        })
    }

    /// `algo` (PGA-ME or CCQD) on the CPU, trained on stacks as off the CPU.
    fn stacked(algo: Algo) -> Side {
        Self::with(algo, DeviceKind::Cpu, |config, layout| {
            let PolicyLayout::Mlp(mlp) = layout else {
                unreachable!("the bench's policies are MLPs")
            };
            let (configs, cpu) = (config.algo_configs(), &candle_core::Device::Cpu);
            match algo {
                Algo::PgaMe => {
                    registered(PgaMeEmitter::new(&configs, mlp, cpu).stacking_on_any_device())
                }
                Algo::Ccqd => registered(
                    CcqdEmitter::new(&configs, mlp, cpu)
                        .unwrap_or_else(|e| panic!("the emitter builds: {e}"))
                        .stacking_on_any_device(),
                ),
                _ => unreachable!("the bench stacks PGA-ME and CCQD"),
            }
        })
    }

    fn with(
        algo: Algo,
        device: DeviceKind,
        emitter: impl FnOnce(&RunConfig, &PolicyLayout) -> RunEmitter,
    ) -> Side {
        let mut config =
            ccqd_optimizer::runs::config::resolve("cpu", None, &[]).expect("the cpu preset");
        config.algo = algo;
        config.device = device;
        let layout = PolicyLayout::Mlp(MlpLayout::new(OBS, &config.policy.hidden, ACT));
        // A 1-D CVT converges to equal cells: their centres.
        let cells = config.archive.cells;
        let centroids = (0..cells)
            .map(|k| vec![(k as f32 + 0.5) / cells as f32])
            .collect();
        let archive = Archive::new(Tessellation::Cvt { centroids });
        let emitter = emitter(&config, &layout);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let state = emitter.init_state(&mut rng);
        Side {
            algo,
            config,
            emitter,
            state,
            archive,
            layout,
            rng,
            rows: Vec::new(),
            products: BTreeMap::new(),
        }
    }

    /// Training steps of one `tell`.
    fn train_steps(&self) -> usize {
        match self.algo {
            Algo::Ccqd => self.config.ccqd.train_steps,
            _ => self.config.pga.critic_steps,
        }
    }

    /// One generation; the first asks for random policies and is not recorded.
    fn generation(&mut self) {
        let first = self.archive.filled() == 0;
        let (c0, t0) = (Counts::now(), Instant::now());
        let offspring = match first {
            true => self.emitter.initial(
                &mut self.state,
                &self.layout,
                self.config.me.init_size,
                &mut self.rng,
            ),
            false => self
                .emitter
                .ask(&mut self.state, &self.archive, &mut self.rng),
        }
        .expect("ask");
        let (ask_s, ask) = (t0.elapsed().as_secs_f64(), Counts::now().since(c0));
        let evaluation = synthetic_evaluation(offspring.len(), &mut self.rng);
        let batch = offspring
            .into_iter()
            .zip(&evaluation.fitness)
            .zip(&evaluation.descriptors)
            .map(|((params, &fitness), d)| Elite {
                params,
                fitness,
                descriptor: d.clone(),
                reset_seed: None,
            })
            .collect();
        let added = self
            .archive
            .add(batch)
            .expect("descriptors of the archive's length");
        let (c1, t1) = (Counts::now(), Instant::now());
        let feedback = Feedback {
            archive: &self.archive,
            evaluation: &evaluation,
            statuses: &added.statuses,
            slots: &added.slots,
            envs: &mut NoEnvs,
        };
        self.emitter
            .tell(&mut self.state, feedback, &mut self.rng)
            .expect("tell");
        let (tell_s, tell) = (t1.elapsed().as_secs_f64(), Counts::now().since(c1));
        if !first {
            self.rows.push((ask_s, tell_s, ask, tell));
        }
    }
}

/// Seconds `products` take alone on `threads` threads: each shape run
/// `reps` times on every thread at once (each thread on its own operands),
/// its time per product weighted by its count, shared over the threads.
fn products_alone_s(products: &BTreeMap<Product, u64>, threads: usize) -> f64 {
    products
        .iter()
        .map(|(p, &count)| {
            let reps = count.clamp(20, 400) as usize;
            // Each thread's own clock, started once its operands are made.
            let seconds: Vec<f64> = std::thread::scope(|s| {
                let runs: Vec<_> = (0..threads)
                    .map(|_| s.spawn(|| time_products(p, reps)))
                    .collect();
                runs.into_iter()
                    .map(|r| r.join().expect("a product thread"))
                    .collect()
            });
            let per_product = seconds.iter().sum::<f64>() / (threads * reps) as f64;
            count as f64 * per_product / threads as f64
        })
        .sum()
}

/// Random fitness and descriptors, and `EPISODE` random transitions per policy.
fn synthetic_evaluation(n: usize, rng: &mut ChaCha8Rng) -> Evaluation {
    let mut values =
        |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let transitions = (0..n * EPISODE)
        .map(|_| Transition {
            obs: values(OBS).into(),
            action: values(ACT),
            reward: 0.0,
            next_obs: values(OBS).into(),
            terminated: false,
            truncated: false,
            state_desc: vec![0.5],
        })
        .collect();
    Evaluation {
        fitness: (0..n).map(|_| rng.random_range(0.0..1000.0)).collect(),
        descriptors: (0..n).map(|_| vec![rng.random_range(0.0..1.0)]).collect(),
        env_steps: (n * EPISODE) as u64,
        transition_envs: (0..n * EPISODE).map(|k| k / EPISODE).collect(),
        transitions,
        ..Evaluation::default()
    }
}

fn main() {
    let rounds: usize = std::env::var("BENCH_GENERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3)
        .max(1);
    let threads = rayon::current_num_threads();
    let device: DeviceKind = match std::env::var("BENCH_DEVICE") {
        Ok(name) => DeviceKind::from_name(&name)
            .unwrap_or_else(|| panic!("BENCH_DEVICE={name:?}: cpu, cuda or cuda-tf32")),
        Err(_) => DeviceKind::Cpu,
    };
    // Before the CPU's table, which takes minutes.
    if let Err(e) = device.check() {
        panic!("BENCH_DEVICE: {e}");
    }
    let mut sides = [
        Side::new(Algo::PgaMe, DeviceKind::Cpu),
        Side::new(Algo::Ccqd, DeviceKind::Cpu),
    ];
    // The random first generation, then one whose products are recorded
    // (every later generation runs the same ones).
    for side in &mut sides {
        side.generation();
        let ((), products) = recording(|| side.generation());
        side.rows.clear();
        side.products = products;
    }
    // Each round: the ceiling, a generation of each, and each one's
    // products alone, close together, since the machine's speed drifts.
    let mut ceilings = Vec::new();
    let mut alone: Vec<Vec<f64>> = vec![Vec::new(); sides.len()];
    for _ in 0..rounds {
        ceilings.push(matmul_gflops(threads));
        for (side, alone) in sides.iter_mut().zip(&mut alone) {
            side.generation();
            alone.push(products_alone_s(&side.products, threads));
        }
    }
    println!("One generation's training part at the cpu preset (hopper_uni's shapes, env replaced by random data), on {threads} threads:");
    println!();
    println!("| algo | ask s | tell s | training s | GFLOP | GFLOP/s | / ceiling | candle ops per training step | ops per generation | products alone s | their / ceiling | training s / products alone s |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (side, alone) in sides.iter().zip(&alone) {
        let rounds = side.rows.iter().zip(alone).zip(&ceilings);
        let per_round = |f: &dyn Fn(&(f64, f64, Counts, Counts), f64, f64) -> f64| {
            median(rounds.clone().map(|((r, &a), &c)| f(r, a, c)).collect())
        };
        let flops = |r: &(f64, f64, Counts, Counts)| (r.2.flops + r.3.flops) as f64 / 1e9;
        let recorded: u64 = side.products.iter().map(|(p, c)| p.flops() * c).sum();
        let recorded = recorded as f64 / 1e9;
        println!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.0} | {:.0} | {:.2} | {:.0} | {:.0} | {:.2} | {:.2} | {:.2} |",
            side.algo.name(),
            per_round(&|r, _, _| r.0),
            per_round(&|r, _, _| r.1),
            per_round(&|r, _, _| r.0 + r.1),
            per_round(&|r, _, _| flops(r)),
            per_round(&|r, _, _| flops(r) / (r.0 + r.1)),
            per_round(&|r, _, c| flops(r) / (r.0 + r.1) / c),
            per_round(&|r, _, _| r.3.ops as f64) / side.train_steps() as f64,
            per_round(&|r, _, _| (r.2.ops + r.3.ops) as f64),
            per_round(&|_, a, _| a),
            per_round(&|_, a, c| recorded / a / c),
            per_round(&|r, a, _| (r.0 + r.1) / a),
        );
    }
    println!();
    println!(
        "ceiling: matmul 256^3 on {threads} threads side by side, median {:.0} GFLOP/s; products alone: one recorded generation's {} and {} products ({} and {} distinct shapes and layouts), each shape timed on its own on {threads} threads; every column a median over {rounds} rounds of (ceiling, a generation of each algorithm, its products alone)",
        median(ceilings.clone()),
        sides[0].products.values().sum::<u64>(),
        sides[1].products.values().sum::<u64>(),
        sides[0].products.len(),
        sides[1].products.len(),
    );
    if std::env::var("BENCH_STACKED").as_deref() != Ok("0") {
        stacked_table(&mut sides);
    }
    if device != DeviceKind::Cpu {
        device_table(&mut sides, device, rounds);
    }
}

/// Each algorithm's generation on its CPU path beside one on stacked
/// networks (the path off the CPU), both run here on the CPU, one
/// generation each after a first: the seconds, and the candle ops of the
/// ask (the PG offspring) and per training step of the tell, which off
/// the CPU are kernel launches. The counts are exact, so one generation
/// says them; the stacked path's CPU seconds are candle's own CPU kernels
/// (CCQD's several times the per-representation tell), which is why the CPU
/// does not take it. The stacked path's Adam and soft updates are the
/// element-wise ops a GPU runs, here as there.
fn stacked_table(sides: &mut [Side; 2]) {
    println!();
    println!("Each generation on the CPU's path (networks side by side) and on stacked networks (the path off the CPU: PGA-ME's PG offspring; CCQD's tell and PG offspring), one generation each:");
    println!();
    println!(
        "| algo | path | ask s | candle ops per ask | tell s | candle ops per training step |"
    );
    println!("|---|---|---|---|---|---|");
    for side in sides.iter_mut() {
        let mut stacked = Side::stacked(side.algo);
        stacked.generation();
        stacked.rows.clear();
        side.rows.clear();
        side.generation();
        stacked.generation();
        for (path, s) in [("side by side", &*side), ("stacked", &stacked)] {
            let (ask_s, tell_s, ask, tell) = s.rows[0];
            println!(
                "| {} | {path} | {ask_s:.2} | {} | {tell_s:.2} | {:.0} |",
                s.algo.name(),
                ask.ops,
                tell.ops as f64 / s.train_steps() as f64,
            );
        }
    }
}

/// Each algorithm's generation on `device` beside one on the CPU, in
/// alternation over `rounds` rounds (after a first one on the device).
fn device_table(cpu: &mut [Side; 2], device: DeviceKind, rounds: usize) {
    let name = device.name();
    println!();
    println!("The same generations on {name}, each beside one on the CPU ({} threads), medians over {rounds} rounds:", rayon::current_num_threads());
    println!();
    println!(
        "| algo | cpu training s | {name} training s | {name} / cpu | GFLOP | {name} GFLOP/s |"
    );
    println!("|---|---|---|---|---|---|");
    for side in cpu.iter_mut() {
        let mut on = Side::new(side.algo, device);
        on.generation();
        on.generation();
        on.rows.clear();
        side.rows.clear();
        for _ in 0..rounds {
            side.generation();
            on.generation();
        }
        let seconds = |s: &Side| -> Vec<f64> { s.rows.iter().map(|r| r.0 + r.1).collect() };
        let (c, d) = (median(seconds(side)), median(seconds(&on)));
        let gflop = median(
            side.rows
                .iter()
                .map(|r| (r.2.flops + r.3.flops) as f64 / 1e9)
                .collect(),
        );
        println!(
            "| {} | {c:.2} | {d:.2} | {:.2} | {gflop:.0} | {:.0} |",
            side.algo.name(),
            d / c,
            gflop / d,
        );
    }
}
