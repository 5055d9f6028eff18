use super::*;
use crate::evaluator::Transition;
use crate::policy::LayoutInit;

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
    }
}

#[test]
fn td_target_takes_the_twin_minimum_masks_dones_and_clips_noise() {
    let layout = MlpLayout::new(1, &[], 1);
    let nets = Nets::new(&layout, &[1]);
    let actor = vec![0.0, 0.0]; // pi(s) = tanh(0) = 0
    let (q1, q2) = (linear_in_action(1.0), linear_in_action(2.0));
    let batch = batch_of(&[
        (1.0, 0.0, 0.0, 0.3),
        (1.0, 0.0, 0.0, -0.7),
        (1.0, 0.0, 0.0, 0.0),
        (5.0, 1.0, 0.0, 0.0),
    ]);
    // noise 0.3 -> a' = 0.3, min(0.3, 0.6) = 0.3
    // noise -0.3 -> min(-0.3, -0.6) = -0.6
    // noise 2.0 -> clipped to 0.5 -> min(0.5, 1.0) = 0.5
    // done: y = r whatever the critics say
    let noise = [0.3, -0.3, 2.0, 0.4];
    let mut ws = Workspace::default();
    let y = td_targets(
        &nets,
        &config(),
        &actor,
        [&q1, &q2],
        &batch,
        &noise,
        &mut ws,
    );
    let want = [1.0 + 0.99 * 0.3, 1.0 - 0.99 * 0.6, 1.0 + 0.99 * 0.5, 5.0];
    for (g, w) in y.iter().zip(want) {
        assert!((g - w).abs() < 1e-5, "{y:?} vs {want:?}");
    }
    // the noisy action is clipped to the action bounds too
    let y = td_targets(
        &nets,
        &config(),
        &[0.0, 3.0],
        [&q1, &q2],
        &batch,
        &[0.5; 4],
        &mut ws,
    );
    assert!(
        (y[0] - (1.0 + 0.99 * 1.0)).abs() < 1e-5,
        "tanh(3) + 0.5 clipped to 1: {y:?}"
    );
}

#[test]
fn truncated_steps_are_masked_out_of_the_critic_loss() {
    let layout = MlpLayout::new(1, &[], 1);
    let nets = Nets::new(&layout, &[1]);
    let q = linear_in_action(1.0); // Q(s, 0) = 0
    let mut ws = Workspace::default();
    let mut g = vec![0.0; q.len()];
    let batch = batch_of(&[(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)]);
    let loss = critic_loss_and_grad(&nets, &q, &batch, &[1.0, 1000.0], &mut ws, &mut g);
    assert!(
        (loss - 0.5).abs() < 1e-5,
        "only the first row counts: (0-1)^2 / 2 = {loss}"
    );
    let loss_alone = critic_loss_and_grad(&nets, &q, &batch, &[1.0, 0.0], &mut ws, &mut g.clone());
    assert_eq!(loss, loss_alone, "the truncated row's target is irrelevant");
}

#[test]
fn policy_gradient_through_the_critic_matches_finite_differences() {
    let layout = MlpLayout::new(3, &[5], 2);
    let nets = Nets::new(&layout, &[6, 4]);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut theta = layout.init(&mut rng);
    theta
        .iter_mut()
        .for_each(|v| *v += rng.random_range(-0.1..0.1));
    let q1 = nets.critic.init(&mut rng);
    let obs: Vec<f32> = (0..4 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut ws = Workspace::default();
    let mut g = vec![0.0; theta.len()];
    policy_loss_and_grad(&nets, &theta, &q1, &obs, &mut ws, &mut g);
    let h = 1e-2;
    for k in 0..theta.len() {
        let (mut hi, mut lo) = (theta.clone(), theta.clone());
        hi[k] += h;
        lo[k] -= h;
        let f = |t: &[f32]| {
            let mut ws = Workspace::default();
            policy_loss_and_grad(&nets, t, &q1, &obs, &mut ws, &mut vec![0.0; t.len()]) as f64
        };
        let fd = (f(&hi) - f(&lo)) / (2.0 * h as f64);
        assert!(
            (g[k] as f64 - fd).abs() < 2e-3 * (1.0 + fd.abs()),
            "param {k}: {} vs {fd}",
            g[k]
        );
    }
}

#[test]
fn critic_regression_converges_on_a_known_function() {
    let layout = MlpLayout::new(2, &[], 1);
    let nets = Nets::new(&layout, &[64, 64]);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut q = nets.critic.init(&mut rng);
    let mut adam = Adam::new(q.len(), 3e-3);
    let mut ws = Workspace::default();
    let mut g = vec![0.0; q.len()];
    let f = |s: &[f32], a: f32| (2.0 * s[0]).sin() + s[1] * a;
    let mse = |q: &[f32], rng: &mut ChaCha8Rng, ws: &mut Workspace| {
        let b = draw(rng, 512);
        let y: Vec<f32> = (0..512)
            .map(|i| f(&b.obs[2 * i..2 * i + 2], b.actions[i]))
            .collect();
        critic_loss_and_grad(&nets, q, &b, &y, ws, &mut vec![0.0; q.len()])
    };
    fn draw(rng: &mut ChaCha8Rng, n: usize) -> Batch {
        let mut b = batch_of(&vec![(0.0, 0.0, 0.0, 0.0); n]);
        b.obs = (0..2 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        b.actions = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        b
    }
    let before = mse(&q, &mut rng, &mut ws);
    for _ in 0..1500 {
        let b = draw(&mut rng, 128);
        let y: Vec<f32> = (0..128)
            .map(|i| f(&b.obs[2 * i..2 * i + 2], b.actions[i]))
            .collect();
        critic_loss_and_grad(&nets, &q, &b, &y, &mut ws, &mut g);
        adam.update(&mut q, &g);
    }
    let after = mse(&q, &mut rng, &mut ws);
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
        })
        .collect();
    buf.push(&ts).unwrap();
    buf
}

#[test]
fn pg_steps_raise_q_under_a_fixed_critic() {
    let layout = MlpLayout::new(3, &[16], 2);
    let nets = Nets::new(&layout, &[32, 32]);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let q1 = nets.critic.init(&mut rng);
    let buf = buffer_of(500, &mut rng);
    let parents: Vec<Vec<f32>> = (0..5).map(|_| layout.init(&mut rng)).collect();
    let mean_q = |theta: &[f32]| {
        let mut b = Batch::default();
        buf.sample_into(&mut ChaCha8Rng::seed_from_u64(99), 400, &mut b);
        let mut ws = Workspace::default();
        -policy_loss_and_grad(
            &nets,
            theta,
            &q1,
            &b.obs,
            &mut ws,
            &mut vec![0.0; theta.len()],
        )
    };
    let seeds: Vec<u64> = (0..5).collect();
    let children = pg_variation(
        &nets,
        &q1,
        &buf,
        parents.clone(),
        &seeds,
        PgSettings {
            steps: 50,
            lr: 1e-3,
            batch_size: 64,
        },
    );
    for (p, c) in parents.iter().zip(&children) {
        assert!(
            mean_q(c) > mean_q(p) + 1e-3,
            "Q {} -> {}",
            mean_q(p),
            mean_q(c)
        );
    }
}

#[test]
fn training_is_deterministic_across_thread_counts_and_lowers_the_critic_loss() {
    let layout = MlpLayout::new(3, &[16], 2);
    let nets = Nets::new(&layout, &[32, 32]);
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
            let first = s.train(&nets, &cfg, &buf, 20, &mut ChaCha8Rng::seed_from_u64(1));
            let last = s.train(&nets, &cfg, &buf, 400, &mut ChaCha8Rng::seed_from_u64(2));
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
