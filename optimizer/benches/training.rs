//! PGA-ME's, QD-PG's and PBT-ME's training parts (critics + greedy actors + PG variation) against
//! QDax's at identical hyperparameters, on hopper_uni's shapes (obs 11,
//! action 3), policies and critics (256, 256), minibatch 256.
//!
//! ```text
//! cargo bench -p ccqd-optimizer --bench training
//! QDAX_PYTHON=path/to/venv/bin/python QDAX_SCRIPT=path/to/bench_qdax.py cargo bench ...
//! ```
//! With `QDAX_PYTHON` and `QDAX_SCRIPT` set (see `../shared/peers/qdax/`),
//! QDax runs in the same invocation: its training part is its PGA-ME
//! generation minus its ME generation (both medians), and the ratio
//! ours / QDax is printed. Knobs: `BENCH_REPS` (default 3),
//! `BENCH_SETTINGS` (default `300/100,30/10`: critic / PG steps).
//! A second table does the same for QD-PG; its QDax side is
//! `benches/qdax_qdpg.py` (same `QDAX_PYTHON`). A third times PBT-ME's
//! training part, agents x SAC updates (`BENCH_PBT`, default `8/500,8/50`),
//! against `benches/qdax_pbt.py`. A fourth times DCRL-ME's (`BENCH_DCRL`,
//! default `3000/150`: critic / PG steps) against `benches/qdax_dcrl.py`.

mod common;

use std::process::Command;
use std::time::Instant;

use ccqd_optimizer::learn::replay::buffer::ReplayBuffer;
use ccqd_optimizer::learn::replay::transition::Transition;
use ccqd_optimizer::learn::td3::{pg_variation, PgSettings, Td3Nets, Td3State};
use ccqd_optimizer::policy::{LayoutInit, MlpLayout};
use common::{matmul_gflops, median};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// As the `ccqd` binary: candle allocates per op.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Multiply-add FLOPs of one critic step (target actor + twin targets
/// forward, twin forward + backward) and of one policy-gradient step
/// (actor forward/backward, Q1 forward/backward to the input only).
fn flops(nets: &Td3Nets, batch: usize) -> (f64, f64) {
    let (fa, fc) = (
        nets.actor.flops_per_row() as f64,
        nets.critic.flops_per_row() as f64,
    );
    let b = batch as f64;
    let critic = b * (fa + 2.0 * fc + 2.0 * 3.0 * fc);
    let pg = b * (3.0 * fa + 2.0 * fc);
    (critic, pg)
}

fn qdax_s_per_gen(python: &str, script: &str, args: &[&str]) -> Option<f64> {
    qdax_result(python, script, args, "median_s_per_gen")
}

/// Runs a QDax script with `args` (networks (256, 256)) and reads `key` of the JSON it writes.
fn qdax_result(python: &str, script: &str, args: &[&str], key: &str) -> Option<f64> {
    let json = std::env::temp_dir().join(format!("ccqd-qdax-{}.json", std::process::id()));
    let status = Command::new(python)
        .arg(script)
        .args(args)
        .args(["--hidden", "256,256", "--json"])
        .arg(&json)
        .status()
        .ok()?;
    if !status.success() {
        eprintln!("qdax run {args:?} failed: {status}");
        return None;
    }
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).ok()?).ok()?;
    v[key].as_f64()
}

/// QDax's training part for `algo` at (critic, PG) `steps`: its
/// generation minus its ME generation `me`.
fn qdax_training(
    python: &str,
    script: &str,
    algo: &str,
    (critic_steps, pg_steps): (usize, usize),
    me: f64,
) -> Option<f64> {
    let (cs, ps) = (critic_steps.to_string(), pg_steps.to_string());
    let gens = if critic_steps >= 100 { "3" } else { "5" };
    let args = [
        "--algo",
        algo,
        "--critic-steps",
        &cs,
        "--pg-steps",
        &ps,
        "--gens",
        gens,
    ];
    Some(qdax_s_per_gen(python, script, &args)? - me)
}

/// The QDax cell and the ours / QDax cell of a table row.
fn against(ours: f64, qdax: Option<f64>) -> (String, String) {
    match qdax {
        Some(q) => (format!("{q:.2}"), format!("{:.2}", ours / q)),
        None => ("-".into(), "-".into()),
    }
}

/// The `a/b,c/d` pairs of the environment variable `var`, or of `default`.
fn pairs(var: &str, default: &str) -> Vec<(usize, usize)> {
    std::env::var(var)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .filter_map(|s| {
            let (a, b) = s.split_once('/')?;
            Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
        })
        .collect()
}

fn main() {
    let reps: usize = std::env::var("BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3);
    let settings = pairs("BENCH_SETTINGS", "300/100,30/10");
    let threads = rayon::current_num_threads();
    println!(
        "matmul 256^3 (nn::ops::matmul: gemm, single-threaded products): {:.1} GFLOP/s on 1 thread, {:.1} on {threads} threads side by side",
        matmul_gflops(1),
        matmul_gflops(threads)
    );

    let layout = MlpLayout::new(11, &[256, 256], 3);
    // The paper preset's TD3 hyperparameters (Table 2).
    let config = ccqd_optimizer::runs::config::resolve("paper", None, &[])
        .expect("the paper preset resolves")
        .td3;
    let nets = Td3Nets::new(&layout, &config.critic_hidden);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    // One ME generation's worth of transitions (100 episodes x 250 steps).
    let mut buffer = ReplayBuffer::new(1_000_000, 11, 3);
    let ts: Vec<Transition> = (0..25_000)
        .map(|_| Transition {
            obs: (0..11).map(|_| rng.random_range(-1.0..1.0)).collect(),
            action: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
            reward: rng.random_range(-1.0..3.0),
            next_obs: (0..11).map(|_| rng.random_range(-1.0..1.0)).collect(),
            terminated: rng.random_bool(0.01),
            truncated: false,
            state_desc: Vec::new(),
        })
        .collect();
    buffer.push(&ts).unwrap();
    let mut state = Td3State::new(&nets, &config, layout.init(&mut rng), &mut rng);
    let parents: Vec<Vec<f32>> = (0..49).map(|_| layout.init(&mut rng)).collect();
    let (critic_flops, pg_flops) = flops(&nets, config.batch_size);

    let qdax = match (std::env::var("QDAX_PYTHON"), std::env::var("QDAX_SCRIPT")) {
        (Ok(py), Ok(script)) => Some((py, script)),
        _ => {
            println!("(set QDAX_PYTHON and QDAX_SCRIPT to run QDax beside us)");
            None
        }
    };
    let qdax_me = qdax
        .as_ref()
        .and_then(|(py, s)| qdax_s_per_gen(py, s, &["--algo", "me", "--gens", "5"]));

    println!("PGA-ME's training part (a TD3 critic with its greedy actor, 49 PG offspring), against QDax 0.5's at the same hyperparameters:");
    println!();
    println!("| critic / PG steps | ours: critic + greedy s | ours: PG s | ours: training s | critic GFLOP/s | PG GFLOP/s | QDax training s | ours / QDax |");
    println!("|---|---|---|---|---|---|---|---|");
    for &(critic_steps, pg_steps) in &settings {
        let (mut tc, mut tp) = (Vec::new(), Vec::new());
        for r in 0..reps {
            let t = Instant::now();
            state
                .train(
                    &nets,
                    &config,
                    &buffer,
                    critic_steps,
                    &mut ChaCha8Rng::seed_from_u64(r as u64),
                )
                .expect("TD3 training");
            tc.push(t.elapsed().as_secs_f64());
            let seeds: Vec<u64> = (0..49).map(|k| k + 100 * r as u64).collect();
            let t = Instant::now();
            let out = pg_variation(
                &nets,
                &state.critic.online[0].0,
                &buffer,
                parents.clone(),
                &seeds,
                PgSettings {
                    steps: pg_steps,
                    lr: 1e-3,
                    batch_size: 256,
                },
            )
            .expect("PG variation");
            tp.push(t.elapsed().as_secs_f64());
            assert_eq!(out.len(), 49);
        }
        let (c, p) = (median(tc), median(tp));
        // The greedy actor adds one PG step every policy_delay critic steps.
        let c_gflops = critic_steps as f64 * (critic_flops + pg_flops / 2.0) / c / 1e9;
        let p_gflops = (49 * pg_steps) as f64 * pg_flops / p / 1e9;
        let q = qdax
            .as_ref()
            .and_then(|(py, s)| qdax_training(py, s, "pgame", (critic_steps, pg_steps), qdax_me?));
        let (qs, ratio) = against(c + p, q);
        println!(
            "| {critic_steps} / {pg_steps} | {c:.2} | {p:.2} | {:.2} | {c_gflops:.0} | {p_gflops:.0} | {qs} | {ratio} |",
            c + p
        );
    }
    println!("medians of {reps} repetitions on {threads} threads; QDax training = its PGA-ME generation - its ME generation");
    qd_pg(&nets, &config, &layout, &ts, &settings, reps, qdax.as_ref());
    pbt_me(&layout, &ts, reps, qdax.as_ref());
    dcrl_me(&layout, reps, qdax.as_ref());
}

/// DCRL-ME's training part beside QDax's (`qdax_dcrl.py`, next to this
/// file, with the same `QDAX_PYTHON`), at QDax's `DCRLMEConfig` and our
/// paper preset: 256 offspring (128 Iso-LineDD, 64 conditioned PG, 64
/// injected actors), (256, 256) policies, actor and critic, minibatch 100,
/// PG rate 5e-3. Ours is the emitter's `tell` (256 episodes of 250 steps
/// into the buffer, then the critic and actor steps) plus its `ask` (the
/// PG offspring and the injected actors) on a 1-D task; QDax's is its
/// DCRL-ME generation minus its ME generation of 256.
fn dcrl_me(layout: &MlpLayout, reps: usize, qdax: Option<&(String, String)>) {
    use ccqd_optimizer::algos::{emitter_for, Algo, TaskFacts};
    use ccqd_optimizer::eval::evaluator::{Evaluation, NoEnvs};
    use ccqd_optimizer::policy::PolicyLayout;
    use ccqd_optimizer::qd::archive::{Archive, Elite, Tessellation};
    use ccqd_optimizer::qd::emitter::Feedback;
    use ccqd_optimizer::runs::config::{parse_override, resolve};
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/qdax_dcrl.py");
    let python = qdax.map(|(py, _)| py.as_str());
    let (batch, episode) = (256, 250);
    let qdax_me =
        python.and_then(|py| qdax_s_per_gen(py, script, &["--algo", "me", "--gens", "5"]));
    println!();
    println!("DCRL-ME's training part (the conditioned critic and actor, 64 conditioned PG offspring, 64 injected actors), against QDax 0.5's at the same hyperparameters:");
    println!();
    println!("| critic / PG steps | ours: tell s | ours: ask s | ours: training s | QDax training s | ours / QDax |");
    println!("|---|---|---|---|---|---|");
    for (critic_steps, pg_steps) in pairs("BENCH_DCRL", "3000/150") {
        let sets = [
            "algo=dcrl-me".to_string(),
            "policy.hidden=[256, 256]".into(),
            format!("me.batch_size={batch}"),
            "dcrl.pg_offspring=64".into(),
            "dcrl.ai_offspring=64".into(),
            format!("dcrl.critic_steps={critic_steps}"),
            format!("dcrl.pg_steps={pg_steps}"),
        ];
        let sets: Vec<_> = sets.iter().map(|s| parse_override(s).unwrap()).collect();
        let config = resolve("paper", None, &sets).expect("the DCRL-ME settings resolve");
        let policies = PolicyLayout::Mlp(layout.clone());
        let emitter = emitter_for(
            Algo::DcrlMe,
            &config.algo_configs(),
            &policies,
            &TaskFacts::unit(1),
        )
        .expect("the DCRL-ME emitter builds");
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut state = emitter.init_state(&mut rng);
        let first = emitter
            .initial(&mut state, &policies, batch, &mut rng)
            .expect("initial");
        let cells = 1024;
        let mut archive = Archive::new(Tessellation::Cvt {
            centroids: (0..cells)
                .map(|k| vec![(k as f32 + 0.5) / cells as f32])
                .collect(),
        });
        let mut evaluation = || -> Evaluation {
            let mut values =
                |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0..1.0)).collect() };
            let transitions = (0..batch * episode)
                .map(|_| Transition {
                    obs: values(11).into(),
                    action: values(3),
                    reward: 1.0,
                    next_obs: values(11).into(),
                    terminated: false,
                    truncated: false,
                    state_desc: Vec::new(),
                })
                .collect();
            Evaluation {
                fitness: (0..batch).map(|k| k as f64).collect(),
                descriptors: (0..batch).map(|k| vec![k as f32 / batch as f32]).collect(),
                transition_envs: (0..batch * episode).map(|k| k / episode).collect(),
                transitions,
                ..Evaluation::default()
            }
        };
        let ev = evaluation();
        archive
            .add(
                first
                    .into_iter()
                    .zip(ev.descriptors.iter().zip(&ev.fitness))
                    .map(|(params, (d, &fitness))| Elite {
                        params,
                        fitness,
                        descriptor: d.clone(),
                        reset_seed: None,
                    })
                    .collect(),
            )
            .expect("descriptors of the archive's length");
        let (mut tells, mut asks) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            let feedback = Feedback {
                archive: &archive,
                evaluation: &ev,
                statuses: &[],
                slots: &[],
                envs: &mut NoEnvs,
            };
            let t = Instant::now();
            emitter
                .tell(&mut state, feedback, &mut rng)
                .expect("DCRL-ME tell");
            tells.push(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let off = emitter
                .ask(&mut state, &archive, &mut rng)
                .expect("DCRL-ME ask");
            asks.push(t.elapsed().as_secs_f64());
            assert_eq!(off.len(), batch);
        }
        let (tell, ask) = (median(tells), median(asks));
        let q = python
            .and_then(|py| qdax_training(py, script, "dcrlme", (critic_steps, pg_steps), qdax_me?));
        let (qs, ratio) = against(tell + ask, q);
        println!(
            "| {critic_steps} / {pg_steps} | {tell:.2} | {ask:.2} | {:.2} | {qs} | {ratio} |",
            tell + ask
        );
    }
    println!("medians of {reps} repetitions; QDax training = its DCRL-ME generation - its ME generation of 256 (qdax_dcrl.py)");
}

/// PBT-ME's training part beside QDax's (`qdax_pbt.py`, next to this file,
/// with the same `QDAX_PYTHON`): `agents` SAC agents ((256, 256) actors and
/// critics, minibatch 256) taking `updates` updates each on their own
/// buffers of 5,000 transitions, side by side as the emitter trains them.
/// The agents' env steps are not part of it (brax and MuJoCo differ).
fn pbt_me(layout: &MlpLayout, ts: &[Transition], reps: usize, qdax: Option<&(String, String)>) {
    use ccqd_optimizer::learn::sac::{self, SacNets, SacSettings};
    use rayon::prelude::*;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/qdax_pbt.py");
    let settings = pairs("BENCH_PBT", "8/500,8/50");
    let nets = SacNets::new(layout, &[256, 256], &candle_core::Device::Cpu);
    let sac_settings = SacSettings {
        batch_size: 256,
        tau: 0.005,
        target_entropy: -0.5 * layout.act_dim() as f32,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    println!();
    println!("PBT-ME's training part (agents x SAC updates, each agent on its own buffer), against QDax 0.5's PBT-SAC update at the same hyperparameters:");
    println!();
    println!("| agents / updates | ours s | ours updates/s | QDax s | ours / QDax |");
    println!("|---|---|---|---|---|");
    for &(n_agents, updates) in &settings {
        let agents: Vec<_> = (0..n_agents)
            .map(|k| {
                let mut buffer = ReplayBuffer::new(100_000, 11, 3);
                buffer.push(&ts[k * 5000 % ts.len()..][..5000]).unwrap();
                (nets.random_genome(&mut rng), buffer)
            })
            .collect();
        let mut times = Vec::new();
        for r in 0..reps {
            let t = Instant::now();
            agents
                .par_iter()
                .enumerate()
                .for_each(|(k, (genome, buffer))| {
                    let mut g = genome.clone();
                    let mut rng = ChaCha8Rng::seed_from_u64((k + 100 * r) as u64);
                    sac::train(&nets, &sac_settings, &mut g, buffer, updates, &mut rng)
                        .expect("SAC training");
                });
            times.push(t.elapsed().as_secs_f64());
        }
        let ours = median(times);
        let (a, u) = (n_agents.to_string(), updates.to_string());
        let q = qdax.and_then(|(py, _)| {
            let args = ["--agents", &a, "--updates", &u, "--reps", "3"];
            qdax_result(py, script, &args, "median_s")
        });
        let (qs, ratio) = against(ours, q);
        let rate = (n_agents * updates) as f64 / ours;
        println!("| {n_agents} / {updates} | {ours:.2} | {rate:.0} | {qs} | {ratio} |");
    }
    println!("medians of {reps} repetitions (QDax: of 3, after its compile)");
}

/// QD-PG's training part beside QDax's (`qdax_qdpg.py`, next to this file,
/// with the same `QDAX_PYTHON`): the fitness and the novelty TD3 (novelty
/// of feet-contact state descriptors, recomputed per minibatch) and 33 + 32
/// PG offspring, as QDax's 34 / 33 / 33 split with its two greedy actors.
fn qd_pg(
    nets: &Td3Nets,
    config: &ccqd_optimizer::runs::config::Td3Config,
    layout: &MlpLayout,
    ts: &[Transition],
    settings: &[(usize, usize)],
    reps: usize,
    qdax: Option<&(String, String)>,
) {
    use ccqd_optimizer::qd::novelty::NoveltyArchive;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/qdax_qdpg.py");
    let python = qdax.map(|(py, _)| py.as_str());
    let qdax_me =
        python.and_then(|py| qdax_s_per_gen(py, script, &["--algo", "me", "--gens", "5"]));
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut buffer = ReplayBuffer::with_state_descs(1_000_000, 11, 3, 1);
    let with_descs: Vec<Transition> = ts
        .iter()
        .map(|t| Transition {
            state_desc: vec![rng.random_range(0..2) as f32],
            ..t.clone()
        })
        .collect();
    buffer.push(&with_descs).unwrap();
    let mut novelty = NoveltyArchive::new(1, 10_000, 0.1, 5, 1.0);
    let descs: Vec<f32> = with_descs.iter().map(|t| t.state_desc[0]).collect();
    let insert = Instant::now();
    novelty.insert(&descs);
    let insert_s = insert.elapsed().as_secs_f64();
    let mut quality = Td3State::new(nets, config, layout.init(&mut rng), &mut rng);
    let mut diversity = Td3State::new(nets, config, layout.init(&mut rng), &mut rng);
    let parents: Vec<Vec<f32>> = (0..65).map(|_| layout.init(&mut rng)).collect();
    println!();
    println!("QD-PG's training part (two TD3 critics with greedy actors, the novelty archive, 33 + 32 PG offspring), against QDax 0.5's at the same hyperparameters:");
    println!();
    println!("| critic / PG steps | ours: critics + greedy s | ours: PG s | ours: training s | QDax training s | ours / QDax |");
    println!("|---|---|---|---|---|---|");
    for &(critic_steps, pg_steps) in settings {
        let (mut tc, mut tp) = (Vec::new(), Vec::new());
        for r in 0..reps {
            let t = Instant::now();
            let seed = |k: u64| ChaCha8Rng::seed_from_u64(k + 10 * r as u64);
            quality
                .train(nets, config, &buffer, critic_steps, &mut seed(1))
                .expect("TD3 training");
            diversity
                .train_relabelled(nets, config, &buffer, critic_steps, &mut seed(2), |b| {
                    ccqd_optimizer::algos::qd_pg::novelty_rewards(&novelty, b)
                })
                .expect("TD3 training");
            tc.push(t.elapsed().as_secs_f64() + insert_s);
            let pg = PgSettings {
                steps: pg_steps,
                lr: 1e-3,
                batch_size: 256,
            };
            let t = Instant::now();
            let seeds: Vec<u64> = (0..65).map(|k| k + 100 * r as u64).collect();
            let q = &quality.critic.online[0].0;
            let d = &diversity.critic.online[0].0;
            let a = pg_variation(nets, q, &buffer, parents[..33].to_vec(), &seeds[..33], pg);
            let b = pg_variation(nets, d, &buffer, parents[33..].to_vec(), &seeds[33..], pg);
            assert_eq!(a.expect("PG").len() + b.expect("PG").len(), 65);
            tp.push(t.elapsed().as_secs_f64());
        }
        let (c, p) = (median(tc), median(tp));
        let q = python
            .and_then(|py| qdax_training(py, script, "qdpg", (critic_steps, pg_steps), qdax_me?));
        let (qs, ratio) = against(c + p, q);
        println!(
            "| {critic_steps} / {pg_steps} | {c:.2} | {p:.2} | {:.2} | {qs} | {ratio} |",
            c + p
        );
    }
    println!("medians of {reps} repetitions; ours includes inserting one generation's 25,000 state descriptors ({insert_s:.3} s); QDax training = its QD-PG generation - its ME generation (qdax_qdpg.py)");
}
