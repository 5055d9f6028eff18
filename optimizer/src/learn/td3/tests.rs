use super::*;
use crate::learn::replay::transition::Transition;
use crate::policy::LayoutInit;
use crate::testing::{assert_close, column, fill, flat_grads, reference, reference_batch};

fn config() -> Td3Config {
    Td3Config {
        critic_hidden: vec![1],
        critic_lr: 3e-4,
        greedy_lr: 3e-4,
        batch_size: 4,
        discount: 0.99,
        reward_scale: 1.0,
        policy_noise: 0.2,
        noise_clip: 0.5,
        tau: 0.005,
        policy_delay: 2,
    }
}

/// A critic `[s, a] -> ReLU(a + 10) -> c * h - 10 c`, i.e. `Q = c * a` on [-1, 1].
fn linear_in_action(c: f32) -> Vec<f32> {
    // layer 1: W [2, 1] = [0, 1], b = 10; layer 2: W [1, 1] = c, b = -10 c
    vec![0.0, 1.0, 10.0, c, -10.0 * c]
}

fn batch_of(rows: &[(f32, f32, f32, f32)]) -> Batch {
    // (reward, done, truncation, next_obs)
    Batch {
        size: rows.len(),
        obs: vec![0.0; rows.len()],
        actions: vec![0.0; rows.len()],
        rewards: rows.iter().map(|r| r.0).collect(),
        dones: rows.iter().map(|r| r.1).collect(),
        truncations: rows.iter().map(|r| r.2).collect(),
        next_obs: rows.iter().map(|r| r.3).collect(),
        state_descs: Vec::new(),
    }
}

/// A twin whose target critics are `q1` and `q2`.
fn twin_of(nets: &Td3Nets, q1: Vec<f32>, q2: Vec<f32>) -> LiveTwin {
    let n = q1.len();
    let c = TwinCritic {
        online: [Param(q1.clone()), Param(q2.clone())],
        target: [Param(q1), Param(q2)],
        adam: [Adam::new(n, 1e-3), Adam::new(n, 1e-3)],
    };
    LiveTwin::load(nets, &c).unwrap()
}

#[test]
fn td_target_takes_the_twin_minimum_masks_dones_and_clips_noise() {
    let layout = MlpLayout::new(1, &[], 1);
    let nets = Td3Nets::new(&layout, &[1]);
    let twin = twin_of(&nets, linear_in_action(1.0), linear_in_action(2.0));
    let batch = batch_of(&[
        (1.0, 0.0, 0.0, 0.3),
        (1.0, 0.0, 0.0, -0.7),
        (1.0, 0.0, 0.0, 0.0),
        (5.0, 1.0, 0.0, 0.0),
    ]);
    let mb = MiniBatch::new(&nets, &batch).unwrap();
    // pi'(s') = 0 everywhere:
    // noise 0.3 -> a' = 0.3, min(0.3, 0.6) = 0.3
    // noise -0.3 -> min(-0.3, -0.6) = -0.6
    // noise 2.0 -> clipped to 0.5 -> min(0.5, 1.0) = 0.5
    // done: y = r whatever the critics say
    let noise = nets.rows(&[0.3, -0.3, 2.0, 0.4], 1).unwrap();
    let zero = nets.rows(&[0.0; 4], 1).unwrap();
    let y = column(&td_targets(&config(), &zero, &twin, &mb, &noise).unwrap());
    let want = [1.0 + 0.99 * 0.3, 1.0 - 0.99 * 0.6, 1.0 + 0.99 * 0.5, 5.0];
    for (g, w) in y.iter().zip(want) {
        assert!((g - w).abs() < 1e-5, "{y:?} vs {want:?}");
    }
    // the noisy action is clipped to the action bounds too
    let actor = nets
        .actor
        .build(&constants(&nets.actor.shapes(), &[0.0, 3.0], &nets.device).unwrap())
        .unwrap();
    let next = actor.forward(&mb.next_obs).unwrap();
    let half = nets.rows(&[0.5; 4], 1).unwrap();
    let y = column(&td_targets(&config(), &next, &twin, &mb, &half).unwrap());
    assert!(
        (y[0] - (1.0 + 0.99 * 1.0)).abs() < 1e-5,
        "tanh(3) + 0.5 clipped to 1: {y:?}"
    );
}

#[test]
fn a_minibatch_makes_its_obs_actions_once_and_anew_for_replaced_actions() {
    let layout = MlpLayout::new(1, &[], 1);
    let nets = Td3Nets::new(&layout, &[1]);
    let mut batch = batch_of(&[(1.0, 0.0, 0.0, 0.3), (2.0, 1.0, 0.0, -0.7)]);
    (batch.obs, batch.actions) = (vec![0.25, -1.5], vec![0.5, 0.75]);
    let mut mb = MiniBatch::new(&nets, &batch).unwrap();
    let sa = mb.obs_actions().unwrap();
    assert_eq!(sa.to_vec2::<f32>().unwrap(), [[0.25, 0.5], [-1.5, 0.75]]);
    assert_eq!(mb.obs_actions().unwrap().id(), sa.id(), "made once");
    let other = mb.with_rewards(nets.rows(&[9.0, 9.0], 1).unwrap());
    assert_eq!(
        other.obs_actions().unwrap().id(),
        sa.id(),
        "a clone shares it"
    );
    assert_eq!(other.rewards.to_vec2::<f32>().unwrap(), [[9.0], [9.0]]);
    mb.actions = nets.rows(&[-1.0, 1.0], 1).unwrap();
    assert_eq!(
        mb.obs_actions().unwrap().to_vec2::<f32>().unwrap(),
        [[0.25, -1.0], [-1.5, 1.0]],
        "replaced actions"
    );
}

#[test]
fn truncated_steps_are_masked_out_of_the_critic_loss() {
    let layout = MlpLayout::new(1, &[], 1);
    let nets = Td3Nets::new(&layout, &[1]);
    let q = nets.frozen_critic(&linear_in_action(1.0)).unwrap(); // Q(s, 0) = 0
    let mb = MiniBatch::new(
        &nets,
        &batch_of(&[(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)]),
    )
    .unwrap();
    let loss = |y: &[f32]| {
        critic_loss(&q, &mb, &nets.rows(y, 1).unwrap())
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let l = loss(&[1.0, 1000.0]);
    assert!(
        (l - 0.5).abs() < 1e-5,
        "only the first row counts: (0-1)^2 / 2 = {l}"
    );
    assert_eq!(
        l,
        loss(&[1.0, 0.0]),
        "the truncated row's target is irrelevant"
    );
}

/// `L(theta) = -mean Q1(s, pi_theta(s))` and its gradient, with Q1 frozen.
fn policy_loss_and_grad(nets: &Td3Nets, theta: &[f32], q1: &[f32], obs: &[f32]) -> (f32, Vec<f32>) {
    let actor = ParamSet::from_flat(&nets.actor.shapes(), theta, &nets.device).unwrap();
    let net = nets.actor.build(&actor.trainable()).unwrap();
    let critic = nets.frozen_critic(q1).unwrap();
    let loss = policy_loss(&net, &critic, &nets.rows(obs, nets.obs_dim).unwrap()).unwrap();
    let g = loss.backward().unwrap();
    (loss.to_scalar::<f32>().unwrap(), flat_grads(&actor, &g))
}

#[test]
fn policy_gradient_through_the_critic_matches_finite_differences() {
    let layout = MlpLayout::new(3, &[5], 2);
    let nets = Td3Nets::new(&layout, &[6, 4]);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut theta = layout.init(&mut rng);
    theta
        .iter_mut()
        .for_each(|v| *v += rng.random_range(-0.1..0.1));
    let q1 = nets.critic.init(&mut rng);
    let obs: Vec<f32> = (0..4 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (_, g) = policy_loss_and_grad(&nets, &theta, &q1, &obs);
    let h = 1e-2;
    for k in 0..theta.len() {
        let (mut hi, mut lo) = (theta.clone(), theta.clone());
        hi[k] += h;
        lo[k] -= h;
        let f = |t: &[f32]| policy_loss_and_grad(&nets, t, &q1, &obs).0 as f64;
        let fd = (f(&hi) - f(&lo)) / (2.0 * h as f64);
        assert!(
            (g[k] as f64 - fd).abs() < 2e-3 * (1.0 + fd.abs()),
            "param {k}: {} vs {fd}",
            g[k]
        );
    }
}

#[test]
fn losses_and_gradients_equal_the_previous_implementation() {
    let layout = MlpLayout::new(3, &[5], 2);
    let nets = Td3Nets::new(&layout, &[6, 4]);
    let theta = fill(layout.num_params(), 0.1, 0.5);
    let q1 = fill(nets.critic.num_params(), 0.2, 0.5);
    let q2 = fill(nets.critic.num_params(), 0.3, 0.5);
    let batch = reference_batch();
    let (loss, g) = policy_loss_and_grad(&nets, &theta, &q1, &batch.obs);
    assert_close(&[loss], &reference("td3_policy_loss"), "greedy / PG loss");
    assert_close(&g, &reference("td3_policy_grad"), "greedy / PG gradient");
    let cfg = Td3Config {
        critic_hidden: vec![6, 4],
        batch_size: 4,
        reward_scale: 1.5,
        ..config()
    };
    let mb = MiniBatch::new(&nets, &batch).unwrap();
    let twin = twin_of(&nets, q1.clone(), q2);
    let actor = nets
        .actor
        .build(&constants(&nets.actor.shapes(), &theta, &nets.device).unwrap())
        .unwrap();
    let noise = nets.rows(&fill(8, 0.8, 0.6), 2).unwrap();
    let y = td_targets(
        &cfg,
        &actor.forward(&mb.next_obs).unwrap(),
        &twin,
        &mb,
        &noise,
    )
    .unwrap();
    assert_close(&column(&y), &reference("td3_targets"), "TD targets");
    let critic = ParamSet::from_flat(&nets.critic.shapes(), &q1, &nets.device).unwrap();
    let loss = critic_loss(&nets.critic.build(&critic.trainable()).unwrap(), &mb, &y).unwrap();
    let g = flat_grads(&critic, &loss.backward().unwrap());
    assert_close(
        &[loss.to_scalar::<f32>().unwrap()],
        &reference("td3_critic_loss"),
        "critic loss",
    );
    assert_close(&g, &reference("td3_critic_grad"), "critic gradient");
}

#[test]
fn critic_regression_converges_on_a_known_function() {
    let layout = MlpLayout::new(2, &[], 1);
    let nets = Td3Nets::new(&layout, &[64, 64]);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let q0 = nets.critic.init(&mut rng);
    let mut q = Trainable::load(
        &nets.critic.shapes(),
        &q0,
        &Adam::new(q0.len(), 3e-3),
        &nets.device,
    )
    .unwrap();
    let net = nets.critic.build(&q.params.trainable()).unwrap();
    let f = |s: &[f32], a: f32| (2.0 * s[0]).sin() + s[1] * a;
    fn draw(rng: &mut ChaCha8Rng, n: usize) -> Batch {
        let mut b = batch_of(&vec![(0.0, 0.0, 0.0, 0.0); n]);
        b.obs = (0..2 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        b.actions = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        b
    }
    let loss = |rng: &mut ChaCha8Rng, n: usize| {
        let b = draw(rng, n);
        let y: Vec<f32> = (0..n)
            .map(|i| f(&b.obs[2 * i..2 * i + 2], b.actions[i]))
            .collect();
        let mb = MiniBatch::new(&nets, &b).unwrap();
        critic_loss(&net, &mb, &nets.rows(&y, 1).unwrap()).unwrap()
    };
    let before = loss(&mut rng, 512).to_scalar::<f32>().unwrap();
    for _ in 0..1500 {
        let l = loss(&mut rng, 128);
        q.step(&l.backward().unwrap()).unwrap();
    }
    let after = loss(&mut rng, 512).to_scalar::<f32>().unwrap();
    assert!(before > 0.2 && after < 0.01, "MSE {before} -> {after}");
}

fn buffer_of(n: usize, rng: &mut ChaCha8Rng) -> ReplayBuffer {
    let mut buf = ReplayBuffer::new(10_000, 3, 2);
    let ts: Vec<Transition> = (0..n)
        .map(|_| Transition {
            obs: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
            action: (0..2).map(|_| rng.random_range(-1.0..1.0)).collect(),
            reward: rng.random_range(-1.0..1.0),
            next_obs: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
            terminated: rng.random_bool(0.1),
            truncated: rng.random_bool(0.05),
            state_desc: Vec::new(),
        })
        .collect();
    buf.push(&ts).unwrap();
    buf
}

/// Five parents of (16) under a (32, 32) critic, and a buffer of 500.
struct PgFixture {
    nets: Td3Nets,
    q1: Vec<f32>,
    buf: ReplayBuffer,
    parents: Vec<Vec<f32>>,
}

fn pg_fixture() -> PgFixture {
    let layout = MlpLayout::new(3, &[16], 2);
    let nets = Td3Nets::new(&layout, &[32, 32]);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let q1 = nets.critic.init(&mut rng);
    let buf = buffer_of(500, &mut rng);
    let parents: Vec<Vec<f32>> = (0..5).map(|_| layout.init(&mut rng)).collect();
    PgFixture {
        nets,
        q1,
        buf,
        parents,
    }
}

/// `steps` PG steps at rate 1e-3 on minibatches of 64.
fn pg_settings(steps: usize) -> PgSettings {
    PgSettings {
        steps,
        lr: 1e-3,
        batch_size: 64,
    }
}

#[test]
fn pg_steps_raise_q_under_a_fixed_critic() {
    let PgFixture {
        nets,
        q1,
        buf,
        parents,
    } = pg_fixture();
    let mean_q = |theta: &[f32]| {
        let mut b = Batch::default();
        buf.sample_into(&mut ChaCha8Rng::seed_from_u64(99), 400, &mut b);
        -policy_loss_and_grad(&nets, theta, &q1, &b.obs).0
    };
    let seeds: Vec<u64> = (0..5).collect();
    let pg = pg_settings(50);
    let children = pg_variation(&nets, &q1, &buf, parents.clone(), &seeds, pg).unwrap();
    for (p, c) in parents.iter().zip(&children) {
        assert!(
            mean_q(c) > mean_q(p) + 1e-3,
            "Q {} -> {}",
            mean_q(p),
            mean_q(c)
        );
    }
}

/// The stacked offspring (the path off the CPU, run here on the CPU) are
/// the offspring trained one by one, to rounding: each draws the same
/// minibatches and steps on its own gradient. A non-finite gradient is
/// named by the offspring it reaches.
#[test]
fn stacked_pg_offspring_are_the_offspring_trained_alone() {
    let f = pg_fixture();
    let (nets, q1, buf, parents) = (f.nets, f.q1, f.buf, f.parents);
    let seeds: Vec<u64> = (10..15).collect();
    let pg = pg_settings(20);
    let alone = pg_variation(&nets, &q1, &buf, parents.clone(), &seeds, pg).unwrap();
    let critic = nets.frozen_critic(&q1).unwrap();
    let stacked =
        stacked_pg_variation(&nets, &critic, &buf, parents.clone(), &seeds, pg, None).unwrap();
    let mut worst = 0f32;
    for (a, s) in alone.iter().zip(&stacked) {
        for (x, y) in a.iter().zip(s) {
            worst = worst.max((x - y).abs());
        }
    }
    assert!(
        worst < 1e-4,
        "stacked offspring {worst} from their lone selves"
    );
    assert_ne!(stacked, parents, "they trained");
    // One offspring's parameters NaN: only it is named.
    let mut sick = parents.clone();
    sick[3][0] = f32::NAN;
    let e = stacked_pg_variation(&nets, &critic, &buf, sick, &seeds, pg, None).unwrap_err();
    assert!(
        e.to_string().contains("PG offspring 3 of a stack of 5"),
        "{e}"
    );
    // A NaN observation in every minibatch: all of them.
    let mut bad = ReplayBuffer::new(10, 3, 2);
    bad.push(&[Transition {
        obs: vec![f32::NAN, 0.0, 0.0].into(),
        action: vec![0.0, 0.0],
        reward: 0.0,
        next_obs: vec![0.0; 3].into(),
        terminated: false,
        truncated: false,
        state_desc: Vec::new(),
    }])
    .unwrap();
    let e = stacked_pg_variation(&nets, &critic, &bad, parents, &seeds, pg, None).unwrap_err();
    assert!(
        e.to_string()
            .contains("PG offspring 0, 1, 2, 3, 4 of a stack of 5"),
        "{e}"
    );
}

#[test]
fn training_is_deterministic_across_thread_counts_and_lowers_the_critic_loss() {
    let layout = MlpLayout::new(3, &[16], 2);
    let nets = Td3Nets::new(&layout, &[32, 32]);
    let mut cfg = config();
    cfg.critic_hidden = vec![32, 32];
    cfg.batch_size = 64;
    cfg.critic_lr = 1e-3;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let buf = buffer_of(2000, &mut rng);
    let init = Td3State::new(&nets, &cfg, layout.init(&mut rng), &mut rng);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut s = init.clone();
            let first = s
                .train(&nets, &cfg, &buf, 20, &mut ChaCha8Rng::seed_from_u64(1))
                .unwrap();
            let last = s
                .train(&nets, &cfg, &buf, 400, &mut ChaCha8Rng::seed_from_u64(2))
                .unwrap();
            (s, first.critic_loss, last.critic_loss)
        })
    };
    let (a, first, last) = run(1);
    let (b, _, _) = run(2);
    assert_eq!(a, b, "bit-identical on 1 and 2 threads");
    assert_eq!(a.steps, 420);
    assert_ne!(a.actor, init.actor, "the greedy actor moved");
    assert_ne!(
        a.critic.target, init.critic.target,
        "targets were soft-updated"
    );
    assert!(last < first, "critic loss {first} -> {last}");
}

/// Every network and Adam state survives a checkpoint: training on after
/// a MessagePack round trip gives exactly what training on without it gives.
#[test]
fn a_checkpoint_round_trip_continues_training_exactly() {
    let layout = MlpLayout::new(3, &[8], 2);
    let nets = Td3Nets::new(&layout, &[16]);
    let cfg = Td3Config {
        critic_hidden: vec![16],
        batch_size: 32,
        ..config()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let buf = buffer_of(500, &mut rng);
    let mut s = Td3State::new(&nets, &cfg, layout.init(&mut rng), &mut rng);
    s.train(&nets, &cfg, &buf, 7, &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    let bytes = rmp_serde::to_vec_named(&s).unwrap();
    let mut back: Td3State = rmp_serde::from_slice(&bytes).unwrap();
    assert_eq!(back, s);
    assert_eq!(back.critic.adam[1].step, 7);
    assert_eq!(back.actor_adam.step, 4, "actor on TD3 steps 0, 2, 4, 6");
    s.train(&nets, &cfg, &buf, 5, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap();
    back.train(&nets, &cfg, &buf, 5, &mut ChaCha8Rng::seed_from_u64(2))
        .unwrap();
    assert_eq!(back, s);
}

/// PGA-ME's step order (QDax's): on a minibatch that cannot vary (one
/// transition in the buffer) and no target noise, two steps with
/// `policy_delay = 2` equal this sequence written out by hand: critics and
/// their targets move on both steps; on the first (QDax tests its step
/// counter before advancing it), the actor's gradient goes through Q1 as
/// it was before that step's critic update, and the actor's target follows.
#[test]
fn td3_steps_follow_qdax_order_critic_targets_every_step_actor_through_the_old_critic() {
    let layout = MlpLayout::new(3, &[4], 2);
    let nets = Td3Nets::new(&layout, &[8]);
    let cfg = Td3Config {
        critic_hidden: vec![8],
        batch_size: 4,
        policy_noise: 0.0,
        tau: 0.1,
        critic_lr: 1e-2,
        greedy_lr: 1e-2,
        ..config()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut buf = ReplayBuffer::new(10, 3, 2);
    buf.push(&[Transition {
        obs: vec![0.3, -0.2, 0.5].into(),
        action: vec![0.4, -0.6],
        reward: 0.7,
        next_obs: vec![0.1, 0.2, -0.3].into(),
        terminated: false,
        truncated: false,
        state_desc: Vec::new(),
    }])
    .unwrap();
    let init = Td3State::new(&nets, &cfg, layout.init(&mut rng), &mut rng);
    let mut got = init.clone();
    got.train(&nets, &cfg, &buf, 2, &mut ChaCha8Rng::seed_from_u64(4))
        .unwrap();

    // By hand, from the same start.
    let dev = &nets.device;
    let mut batch = Batch::default();
    buf.sample_into(&mut ChaCha8Rng::seed_from_u64(0), 4, &mut batch);
    let mb = MiniBatch::new(&nets, &batch).unwrap();
    let zero = nets.rows(&[0.0; 8], 2).unwrap();
    let mut twin = LiveTwin::load(&nets, &init.critic).unwrap();
    let shapes = nets.actor.shapes();
    let mut actor = Trainable::load(&shapes, &init.actor.0, &init.actor_adam, dev).unwrap();
    let actor_target = ParamSet::from_flat(&shapes, &init.actor_target.0, dev).unwrap();
    let target_net = nets.actor.build(&actor_target.frozen()).unwrap();
    let actor_net = nets.actor.build(&actor.params.trainable()).unwrap();
    for step in 1..=2 {
        let next = target_net.forward(&mb.next_obs).unwrap();
        let y = td_targets(&cfg, &next, &twin, &mb, &zero).unwrap();
        let grads = (step == 1).then(|| {
            policy_loss(&actor_net, &twin.q1, &mb.obs)
                .unwrap()
                .backward()
                .unwrap()
        });
        twin.regress(&mb, &y).unwrap();
        twin.soft_update(cfg.tau).unwrap();
        if let Some(g) = grads {
            actor.step(&g).unwrap();
            actor_target.soft_update(&actor.params, cfg.tau).unwrap();
        }
    }
    let mut want = init.clone();
    twin.store(&mut want.critic).unwrap();
    actor
        .store(&mut want.actor.0, &mut want.actor_adam)
        .unwrap();
    want.actor_target.0 = actor_target.to_flat().unwrap();
    want.steps = 2;
    assert_eq!(got, want, "TD3 steps in QDax's order");
    assert_ne!(got.actor, init.actor, "the actor stepped");
}

/// A step's noises drawn into one buffer are the ones `target_noise` draws
/// one at a time from the same stream, row after row; rows of zeros take
/// nothing from the stream, and empty rows are still counted.
#[test]
fn noise_draws_are_target_noises_in_rows() {
    let c = config();
    let nets = Td3Nets::new(&MlpLayout::new(2, &[4], 3), &[4]);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let one_at_a_time: Vec<Vec<f32>> = (0..2)
        .map(|_| {
            column(
                &target_noise(&nets, &c, 5, &mut rng)
                    .unwrap()
                    .flatten_all()
                    .unwrap(),
            )
        })
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut draws = NoiseDraws::new(5, 3);
    assert_eq!(
        (
            draws.draw(&c, &mut rng),
            draws.zeros(),
            draws.draw(&c, &mut rng)
        ),
        (0, 1, 2)
    );
    let all = draws.upload(&Device::Cpu).unwrap();
    assert_eq!(all.dims(), &[3, 5, 3]);
    let row = |r: usize| column(&all.get(r).unwrap().flatten_all().unwrap());
    assert_eq!(
        (row(0), row(2)),
        (one_at_a_time[0].clone(), one_at_a_time[1].clone())
    );
    assert_eq!(row(1), vec![0.0; 15]);

    let mut empty = NoiseDraws::new(0, 3);
    assert_eq!((empty.draw(&c, &mut rng), empty.draw(&c, &mut rng)), (0, 1));
    assert_eq!(empty.upload(&Device::Cpu).unwrap().dims(), &[2, 0, 3]);
}
