use super::*;
use crate::algos::config::Composition;
use crate::nn::Shapes;
use crate::runs::config::RunConfig;
use crate::testing::{evaluation, one_elite_archive, small_config, the_elite};

fn config() -> RunConfig {
    let mut c = small_config("omg-mega");
    c.omg.offspring = 5;
    c
}

/// Two descriptor dimensions: one foot's contact in turn, and a constant.
fn features(k: usize) -> Vec<f32> {
    vec![(k % 2) as f32, 0.5]
}

#[test]
fn coefficients_never_weigh_against_fitness_and_have_unit_length() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let draws: Vec<Vec<f32>> = (0..500).map(|_| coefficients(3, &mut rng)).collect();
    for c in &draws {
        assert!(c[0] >= 0.0);
        let norm: f32 = c.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "{c:?}");
    }
    // The descriptor weights take both signs, and the draws are not all alike.
    for j in 1..3 {
        assert!(draws.iter().any(|c| c[j] > 0.1) && draws.iter().any(|c| c[j] < -0.1));
    }
}

/// Gradients `k` of the loss `sum(p * k)`, for parameters `p` of `actor`.
fn known_gradient(actor: &Trainable, k: &[f32]) -> GradStore {
    let p = actor.params.vars()[0].as_tensor();
    let k = Tensor::from_slice(k, p.shape(), p.device()).unwrap();
    (p * k).unwrap().sum_all().unwrap().backward().unwrap()
}

#[test]
fn the_step_follows_the_weighted_sum_of_rms_normalised_gradients() {
    let shapes: Shapes = vec![("w".into(), vec![4])];
    let mut actor = Trainable::load(&shapes, &[0.0; 4], &Adam::new(4, 1e-3), &Device::Cpu).unwrap();
    // RMS 2.5 and 1; a third objective whose gradient is zero.
    let g0 = known_gradient(&actor, &[3.0, 0.0, 0.0, 4.0]);
    let g1 = known_gradient(&actor, &[1.0, 1.0, 1.0, 1.0]);
    let g2 = known_gradient(&actor, &[0.0; 4]);
    assert_eq!(actor.grad_rms(&g0).unwrap(), 2.5);
    step_along(&mut actor, &[g0, g1, g2], &[0.6, -0.8, 0.5]).unwrap();
    let (mut flat, mut adam) = (Vec::new(), Adam::new(4, 1e-3));
    actor.store(&mut flat, &mut adam).unwrap();
    // Adam's first moment after one step is (1 - beta1) times the direction
    // 0.6 * g0 / 2.5 - 0.8 * g1 (the zero gradient adds nothing, no NaN).
    let want = [0.6 * 1.2 - 0.8, -0.8, -0.8, 0.6 * 1.6 - 0.8];
    for (m, w) in adam.first_moment().iter().zip(want) {
        assert!((m - 0.1 * w).abs() < 1e-6, "{m} vs {}", 0.1 * w);
    }
    assert!(flat.iter().all(|p| p.is_finite()));
}

#[test]
fn descriptor_critics_learn_their_feature_and_fitness_the_reward() {
    let mut batch = Batch::default();
    let mut b = ReplayBuffer::with_state_descs(100, 3, 2, 2);
    b.push(&evaluation(40, features).transitions).unwrap();
    b.sample_into(&mut ChaCha8Rng::seed_from_u64(1), 20, &mut batch);
    let second = descriptor_rewards(&batch, 2, 1);
    assert_eq!(second, vec![0.5; 20]);
    let first = descriptor_rewards(&batch, 2, 0);
    assert_eq!(
        first,
        batch
            .state_descs
            .iter()
            .step_by(2)
            .copied()
            .collect::<Vec<_>>()
    );
    assert!(first.contains(&0.0) && first.contains(&1.0));
}

/// A `tell` of 40 transitions with [`features`] as their descriptors.
fn tell_40_steps(
    emitter: &OmgMegaEmitter,
    state: &mut OmgMegaState,
    archive: &Archive,
    rng: &mut ChaCha8Rng,
) {
    let ev = evaluation(40, features);
    let feedback = crate::testing::transitions_only(archive, &ev);
    emitter.tell(state, feedback, rng).unwrap();
}

#[test]
fn offspring_are_iso_then_arborescence_then_the_greedy_actor() {
    let layout = MlpLayout::new(3, &[4], 2);
    let emitter = OmgMegaEmitter::new(&config().algo_configs(), &layout, 2, &Device::Cpu);
    assert_eq!(
        emitter.composition(),
        Composition {
            iso: 5,
            gradient: 4,
            greedy: 1
        }
    );
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut state = emitter.init_state(&mut rng);
    let archive = one_elite_archive(&layout, 2, &mut rng);
    let parent = the_elite(&archive).to_vec();
    let before = state.clone();
    tell_40_steps(&emitter, &mut state, &archive, &mut rng);
    let off = emitter.ask(&mut state, &archive, &mut rng).unwrap();
    assert_eq!(off.len(), 10);
    let (s, s0) = (&state, &before);
    assert_eq!(off[9], s.actor.0, "the greedy actor comes last");
    assert!(off[5..9].iter().all(|p| *p != parent), "every parent moved");
    assert_ne!(off[5], off[6]);
    // Three objectives (fitness, two descriptor dimensions), each critic
    // trained; the greedy actor stepped on steps 0 and 2.
    assert_eq!(s.critics.len(), 3);
    assert!(s
        .critics
        .iter()
        .zip(&s0.critics)
        .all(|(a, b)| a.online != b.online));
    assert_eq!((s.steps, s.actor_adam.step), (4, 2));
    assert_ne!(s.actor, s0.actor);
}

/// Objective 0's critic learns the reward and objective `1 + j`'s feature
/// `j` of the state descriptor: with discount 0 each critic's value is its
/// objective's reward.
#[test]
fn each_critic_regresses_on_its_own_objective() {
    let mut c = config();
    c.td3.discount = 0.0;
    c.td3.critic_lr = 1e-2;
    let layout = MlpLayout::new(3, &[4], 2);
    let emitter = OmgMegaEmitter::new(&c.algo_configs(), &layout, 2, &Device::Cpu);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut state = emitter.init_state(&mut rng);
    let s = &mut state;
    let mut ev = evaluation(64, features);
    for t in &mut ev.transitions {
        t.state_desc = vec![0.25, -0.5];
        t.truncated = false;
    }
    s.buffer.push(&ev.transitions).unwrap();
    emitter.train(s, 400, &mut rng).unwrap();
    let nets = &emitter.base.nets;
    let obs = nets.rows(&[0.5; 3], 3).unwrap();
    let act = nets.rows(&[0.1, -0.1], 2).unwrap();
    for (critic, want) in s.critics.iter().zip([1.0, 0.25, -0.5]) {
        let q = nets.frozen_critic(&critic.online[0].0).unwrap();
        let v = q_value(&q, &obs, &act).unwrap().to_vec2::<f32>().unwrap()[0][0];
        assert!((v - want).abs() < 0.05, "{v} for {want}");
    }
}

/// An emitter of two descriptor dimensions, its state after one `tell` of
/// [`tell_40_steps`], and its one-elite archive.
fn told_once() -> (OmgMegaEmitter, OmgMegaState, Archive) {
    let layout = MlpLayout::new(3, &[4], 2);
    let emitter = OmgMegaEmitter::new(&config().algo_configs(), &layout, 2, &Device::Cpu);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut state = emitter.init_state(&mut rng);
    let archive = one_elite_archive(&layout, 2, &mut rng);
    tell_40_steps(&emitter, &mut state, &archive, &mut rng);
    (emitter, state, archive)
}

/// The stacked arborescence (the path off the CPU) gives each offspring
/// what its own task gives it on the CPU, within float rounding.
#[test]
fn stacked_offspring_are_the_per_task_ones() {
    let (emitter, state, archive) = told_once();
    let parent = the_elite(&archive).to_vec();
    let parents = vec![parent.clone(); 3];
    let seeds = [4, 5, 4];
    let q1s = state
        .critics
        .iter()
        .map(|c| emitter.base.nets.frozen_critic(&c.online[0].0))
        .collect::<Result<Vec<_>>>()
        .unwrap();
    let each = emitter
        .arborescence(&state.critics, &state.buffer, parents.clone(), &seeds)
        .unwrap();
    let stacked = emitter
        .stacked_arborescence(&q1s, &state.buffer, parents, &seeds)
        .unwrap();
    assert_ne!(each[0], parent, "trained");
    assert_ne!(each[0], each[1], "other seeds, other children");
    for (k, (a, b)) in stacked.iter().zip(&each).enumerate() {
        crate::testing::assert_close(a, b, &format!("offspring {k}"));
    }
    let e = emitter
        .stacked_arborescence(&q1s, &state.buffer, vec![parent], &seeds)
        .unwrap_err();
    assert!(e.to_string().contains("1 parents, 3 seeds"), "{e}");
}

/// The stacked critics (the path off the CPU) train every objective's
/// twin critic and the greedy actor as the CPU's per-twin tasks do, within
/// float rounding, and keep its draws: the step counts agree.
#[test]
fn stacked_critics_train_as_the_per_twin_ones() {
    let (emitter, mut state, _) = told_once();
    // Episode ends too, so that the targets' `1 - done` is compared.
    let mut ends = evaluation(40, features).transitions;
    ends.iter_mut().step_by(3).for_each(|t| t.terminated = true);
    state.buffer.push(&ends).unwrap();
    let (mut each, mut stacked) = (state.clone(), state.clone());
    emitter
        .train(&mut each, 5, &mut ChaCha8Rng::seed_from_u64(7))
        .unwrap();
    emitter
        .stacked_train(&mut stacked, 5, &mut ChaCha8Rng::seed_from_u64(7))
        .unwrap();
    assert_ne!(each.critics, state.critics, "trained");
    assert_ne!(each.actor, state.actor, "the actor stepped");
    assert_eq!(
        (stacked.steps, stacked.actor_adam.step),
        (each.steps, each.actor_adam.step)
    );
    for (i, (a, b)) in stacked.critics.iter().zip(&each.critics).enumerate() {
        for k in 0..2 {
            crate::testing::assert_close(
                &a.online[k].0,
                &b.online[k].0,
                &format!("critic {i}.{k}"),
            );
            crate::testing::assert_close(
                &a.target[k].0,
                &b.target[k].0,
                &format!("target {i}.{k}"),
            );
            assert_eq!(a.adam[k].step, b.adam[k].step);
            crate::testing::assert_close(
                a.adam[k].first_moment(),
                b.adam[k].first_moment(),
                &format!("critic {i}.{k}'s first moment"),
            );
        }
    }
    crate::testing::assert_close(&stacked.actor.0, &each.actor.0, "actor");
    crate::testing::assert_close(
        &stacked.actor_target.0,
        &each.actor_target.0,
        "actor target",
    );
}
