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
//! and the candle ops per training step (tensors created plus in-place
//! steps, during `tell`, over its training steps). Medians over
//! `BENCH_GENERATIONS` generations (default 3), after a first one of
//! random policies; the algorithms alternate generation by generation, so
//! that the machine's drift falls on both.
//!
//! A second table times the products alone: one more generation records
//! every product's shape and layout (`nn::count::recording`), and each
//! distinct one is run on its own, on every thread at once, on operands of
//! its layout. Their sum is the floor for any way of running the same
//! products (stacking networks over today's per-network products, say):
//! it says how much of the time is the products and how much everything
//! around them.

mod common;

use std::collections::BTreeMap;
use std::time::Instant;

use ccqd_optimizer::algos::{emitter_for, Algo, EmitterState, RunEmitter};
use ccqd_optimizer::eval::evaluator::{Evaluation, NoEnvs};
use ccqd_optimizer::learn::replay::transition::Transition;
use ccqd_optimizer::nn::count::{recording, Counts, Product};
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
    fn new(algo: Algo) -> Side {
        let mut config =
            ccqd_optimizer::runs::config::resolve("cpu", None, &[]).expect("the cpu preset");
        config.algo = algo;
        let layout = PolicyLayout::Mlp(MlpLayout::new(OBS, &config.policy.hidden, ACT));
        // A 1-D CVT converges to equal cells: their centres.
        let cells = config.archive.cells;
        let centroids = (0..cells)
            .map(|k| vec![(k as f32 + 0.5) / cells as f32])
            .collect();
        let archive = Archive::new(Tessellation::Cvt { centroids });
        let emitter =
            emitter_for(algo, &config.algo_configs(), &layout, 1).expect("the emitter builds");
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
        let cells: Vec<usize> = evaluation
            .descriptors
            .iter()
            .map(|d| self.archive.tessellation.cell_of(d))
            .collect();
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
        let statuses = self.archive.add(batch);
        let (c1, t1) = (Counts::now(), Instant::now());
        let feedback = Feedback {
            archive: &self.archive,
            evaluation: &evaluation,
            statuses: &statuses,
            cells: &cells,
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
            let t = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    s.spawn(|| run_product(p, reps));
                }
            });
            count as f64 * t.elapsed().as_secs_f64() / reps as f64 / threads as f64
        })
        .sum()
}

/// `reps` products of `p`'s shape and layout, as `nn::ops` calls gemm.
fn run_product(p: &Product, reps: usize) {
    let (m, k, n) = (p.m, p.k, p.n);
    let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0.0f32; m * n];
    // (column stride, row stride) of a row-major matrix of `cols`
    // columns, or of the transpose view of a row-major `[cols, rows]` one.
    let strides = |transposed: bool, rows: usize, cols: usize| match transposed {
        false => (1, cols as isize),
        true => (rows as isize, 1),
    };
    let (a_cs, a_rs) = strides(p.a_transposed, m, k);
    let (b_cs, b_rs) = strides(p.b_transposed, k, n);
    for _ in 0..reps {
        // SAFETY: a, b and c hold m k, k n and m n values, read with the
        // strides of their layouts.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                p.accumulate,
                a.as_ptr(),
                a_cs,
                a_rs,
                b.as_ptr(),
                b_cs,
                b_rs,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
    std::hint::black_box(&c);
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
    let generations: usize = std::env::var("BENCH_GENERATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let threads = rayon::current_num_threads();
    let ceiling_before = matmul_gflops(threads);
    let mut sides = [Side::new(Algo::PgaMe), Side::new(Algo::Ccqd)];
    for _ in 0..=generations {
        for side in &mut sides {
            side.generation();
        }
    }
    for side in &mut sides {
        let ((), products) = recording(|| side.generation());
        side.rows.pop();
        side.products = products;
    }
    let ceiling = median(vec![ceiling_before, matmul_gflops(threads)]);
    println!("One generation's training part at the cpu preset (hopper_uni's shapes, env replaced by random data), on {threads} threads:");
    println!();
    println!("| algo | ask s | tell s | training s | GFLOP | GFLOP/s | / ceiling | candle ops per training step | ops per generation |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for side in &sides {
        let col = |f: &dyn Fn(&(f64, f64, Counts, Counts)) -> f64| {
            median(side.rows.iter().map(f).collect())
        };
        let (ask_s, tell_s) = (col(&|r| r.0), col(&|r| r.1));
        let seconds = col(&|r| r.0 + r.1);
        let gflop = col(&|r| (r.2.flops + r.3.flops) as f64 / 1e9);
        let gflops = col(&|r| (r.2.flops + r.3.flops) as f64 / 1e9 / (r.0 + r.1));
        let per_step = col(&|r| r.3.ops as f64) / side.train_steps() as f64;
        let ops = col(&|r| (r.2.ops + r.3.ops) as f64);
        println!(
            "| {} | {ask_s:.2} | {tell_s:.2} | {seconds:.2} | {gflop:.0} | {gflops:.0} | {:.2} | {per_step:.0} | {ops:.0} |",
            side.algo.name(),
            gflops / ceiling,
        );
    }
    println!();
    println!("ceiling: matmul 256^3 on {threads} threads side by side, {ceiling:.0} GFLOP/s (median of a reading before and after); medians over {generations} generations after a random first one");
    println!();
    println!("The same generations' products alone (one recorded generation's shapes and layouts, each timed on its own on {threads} threads):");
    println!();
    println!("| algo | products | distinct shapes | products alone s | their GFLOP/s | / ceiling | training s / products alone s |");
    println!("|---|---|---|---|---|---|---|");
    for side in &sides {
        let alone = products_alone_s(&side.products, threads);
        let flops: u64 = side.products.iter().map(|(p, c)| p.flops() * c).sum();
        let count: u64 = side.products.values().sum();
        let gflops = flops as f64 / 1e9 / alone;
        let seconds = median(side.rows.iter().map(|r| r.0 + r.1).collect());
        println!(
            "| {} | {count} | {} | {alone:.2} | {gflops:.0} | {:.2} | {:.2} |",
            side.algo.name(),
            side.products.len(),
            gflops / ceiling,
            seconds / alone,
        );
    }
}
