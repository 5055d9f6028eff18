use super::*;
use crate::algos::config::Composition;
use crate::eval::evaluator::Evaluation;
use crate::learn::replay::frames::PackedFrames;
use crate::learn::replay::transition::{Observation, Transition};
use crate::runs::config::RunConfig;

/// A small conv Q-network: 2 frames of 12 x 15, 3 actions.
fn conv() -> Conv {
    use ccqd_schemas::nets::conv::Nonlinearity::{LeakyRelu, Relu};
    Conv::new(crate::nn::conv::small_test_layout(Relu, LeakyRelu)).unwrap()
}

const OBS: usize = 2 * 12 * 15;
const ACTIONS: usize = 3;

fn config() -> RunConfig {
    let mut c = crate::testing::small_config("dqn-me");
    c.me.batch_size = 8;
    c.dqn.dqn_offspring = 3;
    c.dqn.greedy_steps = 7;
    c.dqn.mutation_steps = 4;
    c.dqn.batch_size = 6;
    c.dqn.target_period = 3;
    c
}

/// `n` steps of one episode of frames (the last terminal), packed as the
/// evaluator packs them: each step's next observation is the next step's.
fn episode(n: usize, seed: u64) -> Evaluation {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = OBS;
    let frames: Vec<PackedFrames> = (0..=n)
        .map(|_| {
            let v: Vec<f32> = (0..d).map(|_| rng.random_range(0..=255u8) as f32).collect();
            PackedFrames::pack(&v).unwrap()
        })
        .collect();
    Evaluation {
        transitions: (0..n)
            .map(|k| Transition {
                obs: Observation::Frames(frames[k].clone()),
                action: vec![(k % ACTIONS) as f32],
                reward: if k % 4 == 0 { 1.0 } else { -0.25 },
                next_obs: Observation::Frames(frames[k + 1].clone()),
                terminated: k == n - 1,
                truncated: false,
                state_desc: vec![0.0],
            })
            .collect(),
        ..Default::default()
    }
}

fn one_elite_archive(params: Vec<f32>) -> Archive {
    crate::testing::archive_of(params, 1)
}

fn buffer_of(ev: &Evaluation) -> FrameReplay {
    let mut b = FrameReplay::new(100, OBS, ACTIONS);
    b.push(&ev.transitions).unwrap();
    b
}

#[test]
fn the_target_is_a_hard_copy_after_every_update_that_starts_at_a_multiple_of_the_period() {
    let c = conv();
    let buffer = buffer_of(&episode(20, 1));
    let s = config().dqn.settings();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    // The greedy network counts from 0: copies after updates 1, 4, 7 (period 3).
    let mut greedy = DqnLearner::new(c.init(&mut rng), 1e-2, 0);
    let mut copied = Vec::new();
    for _ in 0..7 {
        let before = greedy.target.clone();
        greedy
            .train(&c, &Device::Cpu, &buffer, 1, s, &mut rng)
            .unwrap();
        assert_ne!(greedy.online, before, "every update moves the network");
        copied.push(greedy.target == greedy.online);
        if !copied.last().unwrap() {
            assert_eq!(greedy.target, before, "between copies the target stays");
        }
    }
    assert_eq!(copied, [true, false, false, true, false, false, true]);
    assert_eq!(greedy.updates, 7);
    // An offspring counts from 1: copies after its updates 3 and 6.
    let mut child = DqnLearner::new(c.init(&mut rng), 1e-2, 1);
    let mut copied = Vec::new();
    for _ in 0..6 {
        child
            .train(&c, &Device::Cpu, &buffer, 1, s, &mut rng)
            .unwrap();
        copied.push(child.target == child.online);
    }
    assert_eq!(copied, [false, false, true, false, false, true]);
}

#[test]
fn dqn_offspring_depend_on_their_parent_and_seed_only() {
    let c = conv();
    let buffer = buffer_of(&episode(20, 3));
    let s = config().dqn.settings();
    let m = Mutation { steps: 4, lr: 1e-3 };
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let parents = vec![c.init(&mut rng), c.init(&mut rng)];
    let both = dqn_variation(&c, &Device::Cpu, &buffer, parents.clone(), &[7, 8], m, s).unwrap();
    let second =
        dqn_variation(&c, &Device::Cpu, &buffer, parents[1..].to_vec(), &[8], m, s).unwrap();
    assert_eq!(both[1], second[0]);
    assert!(both.iter().zip(&parents).all(|(o, p)| o != p));
    let empty = FrameReplay::new(10, OBS, ACTIONS);
    let same = dqn_variation(&c, &Device::Cpu, &empty, parents.clone(), &[7, 8], m, s).unwrap();
    assert_eq!(same, parents, "nothing to learn from yet");
}

/// Off the CPU the DQN offspring train as one stack: they end where each
/// ends alone, target copies included; a parent that diverges is named.
#[test]
fn dqn_offspring_trained_as_a_stack_end_where_each_ends_alone() {
    use crate::learn::dqn::stacked::stacked_dqn_variation;
    let c = conv();
    let buffer = buffer_of(&episode(20, 3));
    let s = config().dqn.settings();
    // Past two target copies (period 3).
    let m = Mutation { steps: 7, lr: 1e-3 };
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let parents: Vec<Vec<f32>> = (0..3).map(|_| c.init(&mut rng)).collect();
    let seeds = [7, 8, 9];
    let alone = dqn_variation(&c, &Device::Cpu, &buffer, parents.clone(), &seeds, m, s).unwrap();
    let stacked =
        stacked_dqn_variation(&c, &Device::Cpu, &buffer, parents.clone(), &seeds, m, s).unwrap();
    for (k, ((a, b), p)) in alone.iter().zip(&stacked).zip(&parents).enumerate() {
        assert_ne!(b, p, "offspring {k} trained");
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-5, "offspring {k}: {worst}");
    }
    // A NaN output bias (a NaN conv weight would vanish in a ReLU).
    let mut sick = parents.clone();
    *sick[1].last_mut().unwrap() = f32::NAN;
    let e = stacked_dqn_variation(&c, &Device::Cpu, &buffer, sick, &seeds, m, s)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("DQN offspring 1 of a stack of 3") && e.contains("diverged"),
        "{e}"
    );
    let e = stacked_dqn_variation(&c, &Device::Cpu, &buffer, parents, &seeds[..2], m, s)
        .unwrap_err()
        .to_string();
    assert!(e.contains("3 parents, 2 seeds"), "{e}");
}

#[test]
fn offspring_are_iso_then_dqn_then_the_greedy_network_and_tell_trains_it() {
    let emitter = DqnMeEmitter::new(&config().algo_configs(), conv(), &Device::Cpu);
    assert_eq!(
        emitter.composition(),
        Composition {
            iso: 4,
            gradient: 3,
            greedy: 1
        }
    );
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut state = emitter.init_state(&mut rng);
    let parent = conv().init(&mut rng);
    let archive = one_elite_archive(parent.clone());
    let greedy_before = state.greedy.online.clone();
    let ev = episode(30, 6);
    let feedback = crate::testing::transitions_only(&archive, &ev);
    emitter.tell(&mut state, feedback, &mut rng).unwrap();
    let off = emitter.ask(&mut state, &archive, &mut rng).unwrap();
    let s = &state;
    assert_eq!((s.buffer.len(), s.greedy.updates), (30, 7));
    assert_ne!(
        s.greedy.online, greedy_before,
        "tell trained the greedy network"
    );
    assert_eq!(off.len(), 8);
    assert_eq!(off[7], s.greedy.online.0, "the greedy network comes last");
    assert!(
        off[4..7].iter().all(|p| *p != parent),
        "DQN moved every parent"
    );
    assert!(off.iter().all(|p| p.len() == parent.len()));
}

#[test]
fn the_state_through_msgpack_continues_exactly() {
    let emitter = DqnMeEmitter::new(&config().algo_configs(), conv(), &Device::Cpu);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut state = emitter.init_state(&mut rng);
    let archive = one_elite_archive(conv().init(&mut rng));
    let tell = |state: &mut DqnMeState, ev: &Evaluation, rng: &mut ChaCha8Rng| {
        let feedback = crate::testing::transitions_only(&archive, ev);
        emitter.tell(state, feedback, rng).unwrap();
    };
    tell(&mut state, &episode(12, 10), &mut rng);
    let bytes = rmp_serde::to_vec_named(&state).unwrap();
    let mut resumed: DqnMeState = rmp_serde::from_slice(&bytes).unwrap();
    assert_eq!(resumed, state);
    let mut rng2 = rng.clone();
    let ev = episode(12, 11);
    tell(&mut state, &ev, &mut rng);
    tell(&mut resumed, &ev, &mut rng2);
    let a = emitter.ask(&mut state, &archive, &mut rng).unwrap();
    let b = emitter.ask(&mut resumed, &archive, &mut rng2).unwrap();
    assert_eq!(a, b);
    assert_eq!(resumed, state);
}

#[test]
fn vector_tasks_and_foreign_states_are_typed_errors() {
    let layout = crate::policy::PolicyLayout::Mlp(crate::policy::MlpLayout::new(3, &[4], 2));
    let e = crate::algos::emitter_for(
        crate::algos::Algo::DqnMe,
        &config().algo_configs(),
        &layout,
        &crate::algos::TaskFacts::unit(1),
    )
    .err()
    .unwrap();
    assert!(
        e.to_string().contains("dqn-me trains conv Q-networks"),
        "{e}"
    );
    let conv_layout = crate::policy::PolicyLayout::Conv(conv().layout);
    let mut pga = config();
    pga.algo = crate::runs::config::Algo::PgaMe;
    let e = crate::algos::emitter_for(
        pga.algo,
        &pga.algo_configs(),
        &conv_layout,
        &crate::algos::TaskFacts::unit(1),
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("pga-me trains MLP policies"), "{e}");
    let emitter = DqnMeEmitter::new(&config().algo_configs(), conv(), &Device::Cpu);
    // A vector task's transitions cannot enter the frame buffer.
    let mut state = emitter.init_state(&mut ChaCha8Rng::seed_from_u64(1));
    let ev = crate::testing::evaluation(3, |_| vec![0.0]);
    let archive = one_elite_archive(conv().init(&mut ChaCha8Rng::seed_from_u64(2)));
    let feedback = crate::testing::transitions_only(&archive, &ev);
    let e = emitter
        .tell(&mut state, feedback, &mut ChaCha8Rng::seed_from_u64(3))
        .unwrap_err();
    assert!(matches!(e, EmitterError::Frames(_)), "{e}");
}

/// On a GPU host only (`scripts/check-cuda.sh` runs `cuda_tests` with
/// `--ignored`): DQN offspring trained as a stack on the GPU end near the
/// CPU's, each trained alone. `CCQD_TEST_DEVICE=cpu` checks the test
/// itself on a host without one (the stack on the CPU).
mod cuda_tests {
    use super::*;

    #[test]
    #[ignore = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh"]
    fn dqn_offspring_train_on_the_gpu_near_the_cpu() {
        let kind = crate::testing::device_under_test();
        let name = kind.name();
        let device = kind.open().unwrap();
        let c = conv();
        let buffer = buffer_of(&episode(30, 4));
        let s = config().dqn.settings();
        let m = Mutation { steps: 7, lr: 1e-3 };
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let parents: Vec<Vec<f32>> = (0..4).map(|_| c.init(&mut rng)).collect();
        let seeds = [1, 2, 3, 4];
        let cpu = dqn_variation(&c, &Device::Cpu, &buffer, parents.clone(), &seeds, m, s).unwrap();
        // The stacked path whatever the device (off the CPU it is the only one).
        let dev = crate::learn::dqn::stacked::stacked_dqn_variation(
            &c, &device, &buffer, parents, &seeds, m, s,
        )
        .unwrap();
        let (cpu, dev) = (cpu.concat(), dev.concat());
        crate::testing::assert_near_after_adam(
            &cpu,
            &dev,
            m.lr,
            m.steps,
            &format!("DQN offspring on {name}"),
        );
    }
}
