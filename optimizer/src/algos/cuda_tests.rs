//! The CUDA path end to end, on a GPU host only: `scripts/check-cuda.sh`
//! runs these with `--ignored` in a build with `--features cuda`
//! (CONTRIBUTING.md, "The CUDA path"). Each MLP algorithm's generations on
//! the GPU beside the same ones on the CPU, from the same seed and data.
//!
//! `CCQD_TEST_DEVICE` (default `cuda`) names the device compared with the
//! CPU; `cpu` checks the harness itself on a host without a GPU (every
//! difference is then 0).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{emitter_for, Algo, TaskFacts};
use crate::eval::evaluator::Evaluation;
use crate::learn::replay::transition::Transition;
use crate::nn::DeviceKind;
use crate::policy::{MlpLayout, PolicyLayout};
use crate::qd::archive::{Archive, Elite, Tessellation};
use crate::qd::emitter::Feedback;
use crate::testing::{device_under_test, small_config, FakeEnvs};

/// Transitions per offspring.
const EPISODE: usize = 20;

/// The initial generation and `gens` more of `algo` on `device`; every
/// offspring's parameters. Fitness, descriptors and transitions depend on
/// the offspring's index only, so both devices fill the same cells.
fn offspring(algo: &str, device: DeviceKind, gens: usize) -> Vec<Vec<f32>> {
    let mut c = small_config(algo);
    c.device = device;
    let layout = PolicyLayout::Mlp(MlpLayout::new(3, &c.policy.hidden, 2));
    let e = emitter_for(c.algo, &c.algo_configs(), &layout, &TaskFacts::unit(1))
        .unwrap_or_else(|e| panic!("{algo} on {}: {e}", device.name()));
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut state = e.init_state(&mut rng);
    let mut archive = Archive::new(Tessellation::Grid {
        cells: vec![16],
        low: vec![0.0],
        high: vec![1.0],
    });
    // PBT-ME's agents explore on their own.
    let mut envs = FakeEnvs::default();
    let mut all = Vec::new();
    for g in 0..=gens {
        let off = match g {
            0 => e.initial(&mut state, &layout, c.me.init_size, &mut rng),
            _ => e.ask(&mut state, &archive, &mut rng),
        }
        .unwrap_or_else(|e| panic!("{algo} on {}: {e}", device.name()));
        let n = off.len();
        let cell = |k: usize| vec![((k * 7 + g) % 16) as f32 / 16.0 + 0.01];
        let evaluation = Evaluation {
            fitness: (0..n).map(|k| (k * 13 % 29) as f64).collect(),
            descriptors: (0..n).map(cell).collect(),
            env_steps: (n * EPISODE) as u64,
            transition_envs: (0..n * EPISODE).map(|t| t / EPISODE).collect(),
            transitions: (0..n * EPISODE)
                .map(|t| {
                    let x = |s: f32| vec![(t as f32 * s).sin(); 3];
                    Transition {
                        obs: x(0.37).into(),
                        action: vec![(t as f32 * 0.11).cos(), -0.2],
                        reward: (t % 5) as f64 * 0.1,
                        next_obs: x(0.41).into(),
                        terminated: false,
                        truncated: t % EPISODE == EPISODE - 1,
                        state_desc: cell(t / EPISODE),
                    }
                })
                .collect(),
            ..Evaluation::default()
        };
        let batch = off
            .iter()
            .zip(&evaluation.fitness)
            .zip(&evaluation.descriptors)
            .map(|((p, &fitness), d)| Elite {
                params: p.clone(),
                fitness,
                descriptor: d.clone(),
                reset_seed: None,
            })
            .collect();
        let added = archive.add(batch).unwrap();
        let feedback = Feedback {
            archive: &archive,
            evaluation: &evaluation,
            statuses: &added.statuses,
            slots: &added.slots,
            envs: &mut envs,
        };
        e.tell(&mut state, feedback, &mut rng)
            .unwrap_or_else(|e| panic!("{algo} on {}: {e}", device.name()));
        all.extend(off);
    }
    all
}

/// Every MLP algorithm runs on the device, and its offspring stay near the
/// CPU's. Near, not equal: cuBLAS sums in its own order and candle's tanh
/// is not the CPU kernels', and Adam's first steps turn tiny gradient
/// differences into steps of up to the learning rate, so the bound is a
/// few steps of the largest rate (the bugs this is for, a transposed
/// operand or a tensor left on the host, are errors or O(1) apart).
#[test]
#[ignore = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh"]
fn every_mlp_algorithm_trains_on_the_gpu_near_the_cpu() {
    let device = device_under_test();
    // DQN-ME's conv policies need image observations: the conv policies'
    // GPU tests are in dqn_me's and ccqd::conv's tests.
    for algo in Algo::ALL.iter().filter(|a| **a != Algo::DqnMe) {
        let name = algo.name();
        let (cpu, dev) = (
            offspring(name, DeviceKind::Cpu, 2),
            offspring(name, device, 2),
        );
        assert_eq!(cpu.len(), dev.len(), "{name}: offspring");
        let mut worst = 0f32;
        for (a, b) in cpu.iter().zip(&dev) {
            assert_eq!(a.len(), b.len(), "{name}: parameters");
            for (x, y) in a.iter().zip(b) {
                assert!(
                    y.is_finite(),
                    "{name}: a non-finite parameter on {}",
                    device.name()
                );
                worst = worst.max((x - y).abs());
            }
        }
        println!(
            "{name}: {} offspring, largest |{} - cpu| {worst:.2e}",
            dev.len(),
            device.name()
        );
        assert!(
            worst < 0.05,
            "{name}: {} is {worst} from the cpu",
            device.name()
        );
    }
}
