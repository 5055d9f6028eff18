use super::*;
use crate::algos::config::Composition;
use crate::eval::evaluator::Evaluation;
use crate::learn::replay::frames::PackedFrames;
use crate::learn::replay::transition::{Observation, Transition};
use crate::runs::config::RunConfig;
use crate::testing::{archive_of, small_config};
use ccqd_schemas::nets::conv::Nonlinearity::{LeakyRelu, Relu};

/// 2 convs, a dense layer, the outputs: 4 layers on 2 x 12 x 15 frames, 3 actions.
fn conv() -> Conv {
    Conv::new(crate::nn::conv::small_test_layout(Relu, LeakyRelu)).unwrap()
}

fn config() -> RunConfig {
    let mut c = small_config("ccqd");
    c.me.batch_size = 8;
    c.ccqd.n_reps = 2;
    c.ccqd.split = 2;
    c.ccqd.pg_offspring = 2;
    c.ccqd.pg_steps = 3;
    c.ccqd.train_steps = 4;
    c.ccqd.pevfa_cells = 3;
    c.dqn.batch_size = 6;
    c.dqn.target_period = 3;
    c
}

fn emitter(c: &RunConfig) -> CcqdConvEmitter {
    CcqdConvEmitter::new(&c.algo_configs(), conv(), &Device::Cpu).unwrap()
}

fn units(state: &CcqdConvState) -> &[ConvRepUnit] {
    {
        let s = state;
        &s.units
    }
}

/// One episode of `n` random frames (packed as the evaluator packs them).
fn episode(n: usize, seed: u64) -> Evaluation {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let frames: Vec<PackedFrames> = (0..=n)
        .map(|_| {
            let v: Vec<f32> = (0..2 * 12 * 15)
                .map(|_| rng.random_range(0..=255u8) as f32)
                .collect();
            PackedFrames::pack(&v).unwrap()
        })
        .collect();
    Evaluation {
        transitions: (0..n)
            .map(|k| Transition {
                obs: Observation::Frames(frames[k].clone()),
                action: vec![(k % 3) as f32],
                reward: if k % 3 == 0 { 1.0 } else { -0.5 },
                next_obs: Observation::Frames(frames[k + 1].clone()),
                terminated: k == n - 1,
                truncated: false,
                state_desc: vec![0.0],
            })
            .collect(),
        ..Default::default()
    }
}

/// The first generation told: `initial`'s policies in a one-cell archive
/// (the first of them), the episode's transitions in the buffer.
fn first_generation(e: &CcqdConvEmitter, seed: u64) -> (CcqdConvState, Archive, ChaCha8Rng) {
    use crate::qd::archive::AddStatus::{New, NotAdded};
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut state = e.init_state(&mut rng);
    let layout = PolicyLayout::Conv(conv().layout);
    let first = e.initial(&mut state, &layout, 4, &mut rng).unwrap();
    let archive = archive_of(first[0].clone(), 1);
    let ev = episode(20, seed + 1);
    let feedback = Feedback {
        archive: &archive,
        evaluation: &ev,
        statuses: &[New, NotAdded, NotAdded, NotAdded],
        slots: &[Some(0), None, None, None],
        envs: &mut crate::eval::evaluator::NoEnvs,
    };
    e.tell(&mut state, feedback, &mut rng).unwrap();
    (state, archive, rng)
}

#[test]
fn splits_are_checked_against_the_conv_policy() {
    for k in 1..4 {
        let s = ConvSplit::new(conv(), k).unwrap();
        assert_eq!(s.rep_len, conv().params_before(k));
    }
    for k in [0, 4] {
        let e = ConvSplit::new(conv(), k).err().unwrap();
        assert!(e.contains("the conv policy has 4 layers"), "{e}");
    }
    // The emitter is refused at construction, before any generation.
    let mut c = config();
    c.ccqd.split = 4;
    let err = CcqdConvEmitter::new(&c.algo_configs(), conv(), &Device::Cpu)
        .err()
        .unwrap();
    assert!(err.to_string().contains("ccqd.split = 4"), "{err}");
}

#[test]
fn offspring_are_iso_then_dqn_on_frozen_representations_then_the_greedy_policies() {
    let e = emitter(&config());
    assert_eq!(
        e.composition(),
        Composition {
            iso: 4,
            gradient: 2,
            greedy: 2
        }
    );
    let (mut state, archive, mut rng) = first_generation(&e, 3);
    let parent = archive.elites().next().unwrap().1.params.clone();
    let off = e.ask(&mut state, &archive, &mut rng).unwrap();
    assert_eq!(off.len(), 8);
    let split = &e.split;
    let s = &state;
    assert_eq!(s.pending.len(), 8);
    for (child, &r) in off[4..6].iter().zip(&s.pending[4..6]) {
        let (rep, dec) = child.split_at(split.rep_len);
        assert_eq!(
            rep, s.units[r as usize].rep.0,
            "a DQN offspring keeps its paired representation"
        );
        assert_ne!(
            dec,
            &parent[split.rep_len..],
            "and trains its decision part"
        );
    }
    for (i, u) in s.units.iter().enumerate() {
        assert_eq!(off[6 + i], split.join(&u.rep.0, &u.greedy.0));
        assert_eq!(s.pending[6 + i], i as u32);
    }
}

#[test]
fn tell_trains_every_representation_and_copies_the_targets_every_period() {
    // 4 steps, period 3: copies after steps 0 and 3 (the last), so the
    // targets end equal to the networks; with 5 steps they lag one update.
    for (steps, equal) in [(4, true), (5, false)] {
        let mut c = config();
        c.ccqd.train_steps = steps;
        let e = emitter(&c);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let before = units(&e.init_state(&mut rng)).to_vec();
        let (state, _, _) = first_generation(&e, 5);
        let s = &state;
        assert_eq!(s.train_steps, steps as u64);
        for (u, b) in s.units.iter().zip(&before) {
            assert_ne!(u.rep, b.rep, "the representation trained");
            assert_eq!(u.rep_target == u.rep, equal, "{steps} steps");
            assert_eq!(u.greedy_target == u.greedy, equal, "{steps} steps");
        }
    }
}

#[test]
fn without_greedy_policies_nothing_trains_as_in_the_official_code() {
    let mut c = config();
    c.ccqd.greedy = false;
    c.ccqd.survivor_check = false; // which would copy representations
    let e = emitter(&c);
    assert_eq!(
        e.composition(),
        Composition {
            iso: 6,
            gradient: 2,
            greedy: 0
        }
    );
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let before = units(&e.init_state(&mut rng)).to_vec();
    let (state, _, _) = first_generation(&e, 5);
    let s = &state;
    assert_eq!(s.train_steps, 0);
    assert!(
        !s.buffer.is_empty(),
        "the DQN offspring's replay still fills"
    );
    for (u, b) in s.units.iter().zip(&before) {
        assert_eq!(u.rep, b.rep);
        assert_eq!(u.rep_target, b.rep_target);
    }
}

#[test]
fn archive_decision_parts_train_the_representations_but_not_the_greedy_parts() {
    // One step: the greedy parts' gradients come from their own loss alone,
    // the representations' also from the sampled archive decision parts.
    let run = |cells: usize| {
        let mut c = config();
        c.ccqd.train_steps = 1;
        c.ccqd.pevfa_cells = cells;
        units(&first_generation(&emitter(&c), 7).0).to_vec()
    };
    let (with, without) = (run(6), run(0));
    for (a, b) in with.iter().zip(&without) {
        assert_eq!(a.greedy, b.greedy);
    }
    assert!(with.iter().zip(&without).any(|(a, b)| a.rep != b.rep));
}

#[test]
fn the_state_through_msgpack_continues_exactly() {
    let e = emitter(&config());
    let (mut state, archive, mut rng) = first_generation(&e, 9);
    let bytes = rmp_serde::to_vec_named(&state).unwrap();
    let mut resumed: CcqdConvState = rmp_serde::from_slice(&bytes).unwrap();
    assert_eq!(resumed, state);
    let mut rng2 = rng.clone();
    let a = e.ask(&mut state, &archive, &mut rng).unwrap();
    let b = e.ask(&mut resumed, &archive, &mut rng2).unwrap();
    assert_eq!(a, b);
    assert_eq!(resumed, state);
}

/// Off the CPU the units train as stacks and the DQN offspring as one
/// (`stacked.rs`): a `tell` of 5 steps (a target copy on the way, archive
/// terms on both representations) and the next `ask` end where the
/// per-representation path ends, and a diverged representation is named.
#[test]
fn stacked_training_and_offspring_match_the_per_representation_path() {
    let mut c = config();
    c.ccqd.train_steps = 5;
    c.ccqd.pevfa_cells = 4;
    // Survivor selection would copy one representation over the other.
    c.ccqd.survivor_check = false;
    let per_unit = emitter(&c);
    let stacked = CcqdConvEmitter {
        stacked: true,
        ..emitter(&c)
    };
    let run = |e: &CcqdConvEmitter| {
        let (mut state, mut archive, mut rng) = first_generation(e, 8);
        let off = e.ask(&mut state, &archive, &mut rng).unwrap();
        // A second elite and a `tell` with no offspring to file, so that
        // the archive terms are drawn from two cells.
        let params = crate::testing::the_elite(&archive)
            .iter()
            .map(|x| -x)
            .collect();
        archive
            .add(vec![crate::qd::archive::Elite {
                params,
                fitness: 50.0,
                descriptor: vec![0.9],
                reset_seed: None,
            }])
            .unwrap();
        let ev = episode(20, 9);
        let feedback = crate::testing::transitions_only(&archive, &ev);
        e.tell(&mut state, feedback, &mut rng).unwrap();
        (state, off)
    };
    let ((a, off_a), (b, off_b)) = (run(&per_unit), run(&stacked));
    let close = |x: &[f32], y: &[f32], what: &str| {
        assert_eq!(x.len(), y.len(), "{what}");
        let worst = x
            .iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-6, "{what}: {worst}");
    };
    assert_eq!(a.train_steps, b.train_steps);
    for (i, (x, y)) in a.units.iter().zip(&b.units).enumerate() {
        assert_eq!(x.rep_adam.step, y.rep_adam.step);
        close(&x.rep.0, &y.rep.0, &format!("representation {i}"));
        close(
            &x.rep_target.0,
            &y.rep_target.0,
            &format!("target representation {i}"),
        );
        close(&x.greedy.0, &y.greedy.0, &format!("greedy part {i}"));
        close(
            &x.greedy_target.0,
            &y.greedy_target.0,
            &format!("target greedy part {i}"),
        );
        close(
            x.rep_adam.first_moment(),
            y.rep_adam.first_moment(),
            "moments",
        );
    }
    assert_eq!(a.pending, b.pending);
    assert!(
        a.pending[4..6].contains(&1),
        "a DQN offspring on representation 1"
    );
    for (k, (x, y)) in off_a.iter().zip(&off_b).enumerate() {
        close(x, y, &format!("offspring {k}"));
    }
    // A NaN output bias in representation 1's greedy part, whose loss
    // then reaches the representation too.
    let (mut state, archive, mut rng) = first_generation(&stacked, 7);
    *state.units[1].greedy.0.last_mut().unwrap() = f32::NAN;
    let before = state.units.clone();
    let ev = episode(10, 3);
    let feedback = crate::testing::transitions_only(&archive, &ev);
    state.pending.clear();
    let e = stacked
        .tell(&mut state, feedback, &mut rng)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("CCQD conv representations: representation 1") && e.contains("diverged"),
        "{e}"
    );
    // Bit for bit (the NaN compares unequal to itself).
    let bytes = |u: &[ConvRepUnit]| rmp_serde::to_vec(u).unwrap();
    assert_eq!(bytes(&state.units), bytes(&before), "nothing written");
}

/// On a GPU host only (`scripts/check-cuda.sh` runs `cuda_tests` with
/// `--ignored`): a generation trained on the GPU, on stacks, ends near
/// the CPU's, per representation. `CCQD_TEST_DEVICE=cpu` checks the test
/// itself on a host without one (the stacks on the CPU).
mod cuda_tests {
    use super::*;

    #[test]
    #[ignore = "needs a CUDA GPU and a build with --features cuda: scripts/check-cuda.sh"]
    fn a_generation_on_the_gpu_ends_near_the_cpus() {
        let kind = crate::testing::device_under_test();
        let name = kind.name();
        let mut c = config();
        c.ccqd.survivor_check = false;
        let run = |device: &Device, stacked: bool| {
            let e = CcqdConvEmitter {
                stacked,
                ..CcqdConvEmitter::new(&c.algo_configs(), conv(), device).unwrap()
            };
            let (mut state, archive, mut rng) = first_generation(&e, 8);
            let off = e.ask(&mut state, &archive, &mut rng).unwrap();
            (state, off)
        };
        // Stacked on the device under test, whatever it is.
        let ((a, off_a), (b, off_b)) = (run(&Device::Cpu, false), run(&kind.open().unwrap(), true));
        let near = crate::testing::assert_near_after_adam;
        let units: (Vec<f32>, Vec<f32>) = a
            .units
            .iter()
            .zip(&b.units)
            .flat_map(|(x, y)| [(&x.rep.0, &y.rep.0), (&x.greedy.0, &y.greedy.0)])
            .fold((Vec::new(), Vec::new()), |(mut p, mut q), (x, y)| {
                p.extend(x);
                q.extend(y);
                (p, q)
            });
        near(
            &units.0,
            &units.1,
            c.dqn.greedy_lr,
            c.ccqd.train_steps,
            &format!("CCQD conv units on {name}"),
        );
        // The DQN offspring: their representations' steps, then their own.
        let steps = c.ccqd.train_steps + c.ccqd.pg_steps;
        near(
            &off_a.concat(),
            &off_b.concat(),
            c.dqn.mutation_lr,
            steps,
            &format!("CCQD conv offspring on {name}"),
        );
    }
}
