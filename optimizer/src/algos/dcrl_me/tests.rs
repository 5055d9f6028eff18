use candle_core::Module;
use rand::Rng;

use super::*;
use crate::eval::evaluator::Evaluation;
use crate::learn::replay::buffer::Batch;
use crate::learn::replay::transition::Transition;
use crate::learn::td3::{critic_loss, policy_loss, td_targets, LiveTwin, MiniBatch, TwinCritic};
use crate::nn::ParamSet;
use crate::runs::config::RunConfig;
use crate::testing::{flat_grads, one_elite_archive, small_config};

fn config() -> RunConfig {
    let mut c = small_config("dcrl-me");
    c.td3.critic_hidden = vec![6, 4];
    c.dcrl.pg_offspring = 2;
    c.dcrl.ai_offspring = 2;
    c.dcrl.pg_steps = 3;
    c.dcrl.critic_steps = 4;
    c.dcrl.batch_size = 8;
    c.dcrl.lengthscale = 0.5;
    c
}

fn layout() -> MlpLayout {
    MlpLayout::new(3, &[5], 2)
}

/// Two descriptor dimensions with bounds `[0, 1]` and `[-2, 2]`, reward offset 0.5.
fn task() -> TaskFacts {
    TaskFacts {
        desc_low: vec![0.0, -2.0],
        desc_high: vec![1.0, 2.0],
        reward_offset: 0.5,
    }
}

fn emitter(c: &RunConfig, task: &TaskFacts) -> DcrlMeEmitter {
    DcrlMeEmitter::new(&c.algo_configs(), &layout(), task, &Device::Cpu)
}

/// A dense MLP in f64, flat as `nn::Mlp` lays it out (`W [in, out]`
/// row-major, then `b`), `hidden` after each hidden layer, `out` after the last.
fn mlp64(
    sizes: &[usize],
    p: &[f64],
    x: &[f64],
    hidden: fn(f64) -> f64,
    out: fn(f64) -> f64,
) -> Vec<f64> {
    let (mut x, mut at) = (x.to_vec(), 0);
    for (l, w) in sizes.windows(2).enumerate() {
        let (i, o) = (w[0], w[1]);
        let (wt, b) = (&p[at..at + i * o], &p[at + i * o..at + i * o + o]);
        at += i * o + o;
        let f = if l + 2 == sizes.len() { out } else { hidden };
        x = (0..o)
            .map(|j| f(b[j] + (0..i).map(|k| x[k] * wt[k * o + j]).sum::<f64>()))
            .collect();
    }
    x
}

fn relu(v: f64) -> f64 {
    v.max(0.0)
}

fn linear(v: f64) -> f64 {
    v
}

fn wide(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// `Q([s, d'], a)` in f64.
fn q64(nets: &Td3Nets, p: &[f64], s_goal: &[f64], a: &[f64]) -> f64 {
    let x: Vec<f64> = s_goal.iter().chain(a).copied().collect();
    mlp64(&nets.critic.sizes, p, &x, relu, linear)[0]
}

/// The raw transitions of the reference: two episodes, each with its
/// achieved descriptor and its target (raw, in the task's bounds).
struct Episode {
    steps: Vec<Transition>,
    achieved: Vec<f32>,
    target: Vec<f32>,
}

fn episodes(rng: &mut ChaCha8Rng) -> Vec<Episode> {
    let mut step = |terminated: bool, truncated: bool| Transition {
        obs: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
        action: (0..2).map(|_| rng.random_range(-1.0..1.0)).collect(),
        reward: rng.random_range(-1.0..1.0),
        next_obs: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
        terminated,
        truncated,
        state_desc: vec![0.3, 0.1],
    };
    let first = vec![step(false, false), step(false, false), step(true, false)];
    let second = vec![step(false, false), step(false, true)];
    vec![
        Episode {
            steps: first,
            achieved: vec![0.25, 1.0],
            target: vec![0.4, 0.5],
        },
        Episode {
            steps: second,
            achieved: vec![0.9, -1.0],
            target: vec![0.9, -1.0],
        },
    ]
}

/// The paper's and QDax's DCRL losses, written out in f64 from the raw
/// transitions: the shaped reward `max(r + offset, 0) * exp(-|d^ - d^'| / l)`,
/// the TD target through the target actor and the twin minimum, the two
/// critics' masked regression, and the actor's `-mean Q1([s, d'], pi([s, d']))`.
#[test]
fn the_conditioned_critic_and_actor_losses_equal_an_f64_reference() {
    let (c, task) = (config(), task());
    let e = emitter(&c, &task);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let eps = episodes(&mut rng);
    let twin = TwinCritic::new(&e.nets, 1e-3, &mut rng);
    let mut jitter =
        |p: &[f32]| -> Vec<f32> { p.iter().map(|v| v + rng.random_range(-0.1..0.1)).collect() };
    // Targets that differ from the online networks, biases not zero.
    let twin = TwinCritic {
        target: [
            crate::nn::Param(jitter(&twin.online[0].0)),
            crate::nn::Param(jitter(&twin.online[1].0)),
        ],
        ..twin
    };
    let actor = jitter(&e.actor_layout.init(&mut ChaCha8Rng::seed_from_u64(1)));
    let actor_target = jitter(&actor);

    // The candle path: conditioned transitions, a minibatch of them in order.
    let scale = &e.scale;
    let rows: Vec<Transition> = eps
        .iter()
        .flat_map(|ep| {
            let (a, g) = (scale.normalise(&ep.achieved), scale.normalise(&ep.target));
            ep.steps
                .iter()
                .map(move |t| {
                    conditioned(t, &a, &g, task.reward_offset, c.dcrl.lengthscale).unwrap()
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let mut batch = Batch {
        size: rows.len(),
        ..Batch::default()
    };
    for t in &rows {
        batch.obs.extend(t.obs.values().unwrap());
        batch.actions.extend(&t.action);
        batch.rewards.push(t.reward as f32);
        batch.next_obs.extend(t.next_obs.values().unwrap());
        batch.dones.push(t.terminated as u8 as f32);
        batch.truncations.push(t.truncated as u8 as f32);
    }
    let noise: Vec<f32> = (0..rows.len() * 2)
        .map(|k| [0.3, -0.7, 0.1, 0.9][k % 4])
        .collect();
    let mb = MiniBatch::new(&e.nets, &batch).unwrap();
    let live = LiveTwin::load(&e.nets, &twin).unwrap();
    let target_actor = e
        .nets
        .actor
        .build(
            &ParamSet::from_flat(&e.nets.actor.shapes(), &actor_target, &Device::Cpu)
                .unwrap()
                .frozen(),
        )
        .unwrap();
    let next_actions = target_actor.forward(&mb.next_obs).unwrap();
    let noise_t = e.nets.rows(&noise, 2).unwrap();
    let y = td_targets(&e.td3, &next_actions, &live, &mb, &noise_t).unwrap();
    let critic_losses: Vec<f64> = (0..2)
        .map(|k| {
            let net = e.nets.frozen_critic(&twin.online[k].0).unwrap();
            critic_loss(&net, &mb, &y)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        })
        .collect();
    let actor_net = e
        .nets
        .actor
        .build(
            &ParamSet::from_flat(&e.nets.actor.shapes(), &actor, &Device::Cpu)
                .unwrap()
                .frozen(),
        )
        .unwrap();
    let q1 = e.nets.frozen_critic(&twin.online[0].0).unwrap();
    let actor_loss = policy_loss(&actor_net, &q1, &mb.obs)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;

    // The f64 reference, from the raw transitions.
    let norm = |d: &[f32]| -> Vec<f64> {
        d.iter()
            .zip(task.desc_low.iter().zip(&task.desc_high))
            .map(|(&v, (&lo, &hi))| 2.0 * (v as f64 - lo) / (hi - lo) - 1.0)
            .collect()
    };
    let td3 = &e.td3;
    let (gamma, clip) = (td3.discount as f64, td3.noise_clip as f64);
    let (q, qt) = (
        [wide(&twin.online[0].0), wide(&twin.online[1].0)],
        [wide(&twin.target[0].0), wide(&twin.target[1].0)],
    );
    let (pi, pit) = (wide(&actor), wide(&actor_target));
    let sizes = &e.actor_layout.sizes;
    let (mut sq, mut actor_sum, mut b) = ([0.0f64; 2], 0.0f64, 0usize);
    for ep in &eps {
        let (dh, gh) = (norm(&ep.achieved), norm(&ep.target));
        let dist = dh
            .iter()
            .zip(&gh)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt();
        let sim = (-dist / c.dcrl.lengthscale as f64).exp();
        for t in &ep.steps {
            let with =
                |o: &[f32]| -> Vec<f64> { wide(o).into_iter().chain(gh.iter().copied()).collect() };
            let (s, s2) = (
                with(t.obs.values().unwrap()),
                with(t.next_obs.values().unwrap()),
            );
            let shaped = (t.reward + task.reward_offset).max(0.0) * sim;
            let a2: Vec<f64> = mlp64(sizes, &pit, &s2, f64::tanh, f64::tanh)
                .iter()
                .enumerate()
                .map(|(j, v)| (v + (noise[b * 2 + j] as f64).clamp(-clip, clip)).clamp(-1.0, 1.0))
                .collect();
            let next = q64(&e.nets, &qt[0], &s2, &a2).min(q64(&e.nets, &qt[1], &s2, &a2));
            let y = shaped + if t.terminated { 0.0 } else { gamma * next };
            let mask = if t.truncated { 0.0 } else { 1.0 };
            for k in 0..2 {
                sq[k] += ((q64(&e.nets, &q[k], &s, &wide(&t.action)) - y) * mask).powi(2);
            }
            let a = mlp64(sizes, &pi, &s, f64::tanh, f64::tanh);
            actor_sum += q64(&e.nets, &q[0], &s, &a);
            b += 1;
        }
    }
    let n = b as f64;
    for k in 0..2 {
        let want = sq[k] / n;
        assert!(
            (critic_losses[k] - want).abs() < 1e-5 * (1.0 + want),
            "critic {k}: {} vs {want}",
            critic_losses[k]
        );
    }
    let want = -actor_sum / n;
    assert!(
        (actor_loss - want).abs() < 1e-5 * (1.0 + want.abs()),
        "actor: {actor_loss} vs {want}"
    );
}

/// `-mean Q1([s, g], pi_theta(s))` in f64, for central differences.
fn pg_loss64(e: &DcrlMeEmitter, theta: &[f64], q1: &[f64], obs: &[f32], goal: &[f32]) -> f64 {
    let rows: Vec<&[f32]> = obs.chunks(3).collect();
    let sum: f64 = rows
        .iter()
        .map(|s| {
            let a = mlp64(&e.layout.sizes, theta, &wide(s), f64::tanh, f64::tanh);
            let sg: Vec<f64> = wide(s).into_iter().chain(wide(goal)).collect();
            q64(&e.nets, q1, &sg, &a)
        })
        .sum();
    -sum / rows.len() as f64
}

/// The PG offspring's gradient through the conditioned critic at its
/// parent's descriptor, against central differences of the f64 loss; and
/// the critic's regression gradient, against those of its f64 loss.
#[test]
fn gradients_match_central_differences_of_the_f64_losses() {
    let (c, task) = (config(), task());
    let e = emitter(&c, &task);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut theta = e.layout.init(&mut rng);
    theta
        .iter_mut()
        .for_each(|v| *v += rng.random_range(-0.1..0.1));
    let mut q1 = e.nets.critic.init(&mut rng);
    q1.iter_mut()
        .for_each(|v| *v += rng.random_range(-0.1..0.1));
    let obs: Vec<f32> = (0..4 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
    let goal = e.scale.normalise(&[0.7, -0.5]);

    let params = ParamSet::from_flat(&e.pg_nets.actor.shapes(), &theta, &Device::Cpu).unwrap();
    let net = e.pg_nets.actor.build(&params.trainable()).unwrap();
    let critic = e.nets.frozen_critic(&q1).unwrap();
    let s = e.nets.rows(&obs, 3).unwrap();
    let g = Tensor::from_vec(goal.repeat(4), (4, 2), &Device::Cpu).unwrap();
    let loss = policy_loss_at(&net, &critic, &s, &g).unwrap();
    let got = flat_grads(&params, &loss.backward().unwrap());
    let (t64, q64v) = (wide(&theta), wide(&q1));
    assert!(
        (loss.to_scalar::<f32>().unwrap() as f64 - pg_loss64(&e, &t64, &q64v, &obs, &goal)).abs()
            < 1e-5
    );
    let h = 1e-5;
    for k in 0..theta.len() {
        let (mut hi, mut lo) = (t64.clone(), t64.clone());
        hi[k] += h;
        lo[k] -= h;
        let fd = (pg_loss64(&e, &hi, &q64v, &obs, &goal) - pg_loss64(&e, &lo, &q64v, &obs, &goal))
            / (2.0 * h);
        assert!(
            (got[k] as f64 - fd).abs() < 1e-4 * (1.0 + fd.abs()),
            "actor param {k}: {} vs {fd}",
            got[k]
        );
    }

    // The critic's loss on fixed targets y: mean((Q([s, d'], a) - y)^2 * (1 - trunc)).
    let n = 5;
    let rows: Vec<f32> = (0..n * 5).map(|_| rng.random_range(-1.0..1.0)).collect();
    let actions: Vec<f32> = (0..n * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
    let y: Vec<f32> = (0..n).map(|_| rng.random_range(-2.0..2.0)).collect();
    let trunc = [0.0, 1.0, 0.0, 0.0, 0.0];
    let batch = Batch {
        size: n,
        obs: rows.clone(),
        actions: actions.clone(),
        rewards: vec![0.0; n],
        next_obs: rows.clone(),
        dones: vec![0.0; n],
        truncations: trunc.to_vec(),
        state_descs: Vec::new(),
    };
    let mb = MiniBatch::new(&e.nets, &batch).unwrap();
    let cparams = ParamSet::from_flat(&e.nets.critic.shapes(), &q1, &Device::Cpu).unwrap();
    let cnet = e.nets.critic.build(&cparams.trainable()).unwrap();
    let yt = e.nets.rows(&y, 1).unwrap();
    let got = flat_grads(
        &cparams,
        &critic_loss(&cnet, &mb, &yt).unwrap().backward().unwrap(),
    );
    let closs = |p: &[f64]| -> f64 {
        (0..n)
            .map(|b| {
                let q = q64(
                    &e.nets,
                    p,
                    &wide(&rows[b * 5..b * 5 + 5]),
                    &wide(&actions[b * 2..b * 2 + 2]),
                );
                ((q - y[b] as f64) * (1.0 - trunc[b] as f64)).powi(2)
            })
            .sum::<f64>()
            / n as f64
    };
    for k in 0..q1.len() {
        let (mut hi, mut lo) = (q64v.clone(), q64v.clone());
        hi[k] += h;
        lo[k] -= h;
        let fd = (closs(&hi) - closs(&lo)) / (2.0 * h);
        assert!(
            (got[k] as f64 - fd).abs() < 1e-4 * (1.0 + fd.abs()),
            "critic param {k}: {} vs {fd}",
            got[k]
        );
    }
}

/// One evaluation of `n` offspring: offspring `i` takes two steps of
/// reward `reward(i)` and achieves descriptor `achieved(i)`.
fn evaluation(
    n: usize,
    reward: impl Fn(usize) -> f64,
    achieved: impl Fn(usize) -> Vec<f32>,
) -> Evaluation {
    let mut ev = Evaluation::default();
    for i in 0..n {
        ev.descriptors.push(achieved(i));
        ev.fitness.push(2.0 * reward(i));
        for k in 0..2 {
            ev.transitions.push(Transition {
                obs: vec![i as f32 * 0.1, k as f32, 0.5].into(),
                action: vec![0.1, -0.2],
                reward: reward(i),
                next_obs: vec![i as f32 * 0.1, k as f32 + 1.0, 0.5].into(),
                terminated: false,
                truncated: k == 1,
                state_desc: Vec::new(),
            });
            ev.transition_envs.push(i);
        }
    }
    ev
}

fn tell(
    e: &DcrlMeEmitter,
    s: &mut DcrlMeState,
    archive: &Archive,
    ev: &Evaluation,
    rng: &mut ChaCha8Rng,
) -> Result<(), EmitterError> {
    let feedback = crate::testing::transitions_only(archive, ev);
    e.tell(s, feedback, rng)
}

/// The batch is Iso-LineDD, then PG offspring, then injected actors; each
/// transition enters the buffer with its offspring's target and shaped
/// reward; the first generation's and Iso-LineDD's targets are their own.
#[test]
fn offspring_are_iso_then_conditioned_pg_then_injected_actors_each_remembered_with_its_target() {
    let c = config();
    let task = TaskFacts::unit(1);
    let e = emitter(&c, &task);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut s = e.init_state(&mut rng);
    let archive = one_elite_archive(&layout(), 1, &mut rng);
    let parent = archive.elites().next().unwrap().1.clone();
    let first = e
        .initial(&mut s, &PolicyLayout::Mlp(layout()), 3, &mut rng)
        .unwrap();
    assert_eq!((first.len(), s.targets.clone()), (3, vec![None; 3]));
    let ev = evaluation(3, |_| 1.0, |i| vec![0.2 + 0.3 * i as f32]);
    tell(&e, &mut s, &archive, &ev, &mut rng).unwrap();
    assert_eq!(s.buffer.len(), 6);
    assert!(s.targets.is_empty());

    let off = e.ask(&mut s, &archive, &mut rng).unwrap();
    assert_eq!(
        e.composition(),
        Composition {
            iso: 6,
            gradient: 2,
            greedy: 2
        }
    );
    assert_eq!(off.len(), 10);
    let goal = vec![2.0 * parent.descriptor[0] - 1.0];
    let mut want = vec![None; 6];
    want.extend(vec![Some(goal.clone()); 4]);
    assert_eq!(s.targets, want);
    assert!(
        off[6..8].iter().all(|p| *p != parent.params),
        "PG moved its parent"
    );
    for p in &off[8..] {
        assert_eq!(*p, fold_actor(&e.actor_layout.sizes, &s.td3.actor.0, &goal));
    }

    // PG offspring 6 achieves 0.5 (normalised 0): its reward is shaped by
    // its distance to its parent's descriptor; Iso-LineDD offspring 0 keeps
    // its reward (its own target).
    let ev = evaluation(10, |i| 1.0 + i as f64, |_| vec![0.5]);
    tell(&e, &mut s, &archive, &ev, &mut rng).unwrap();
    assert_eq!(s.buffer.len(), 26);
    let mut batch = Batch::default();
    s.buffer.sample_into(&mut rng, 400, &mut batch);
    let (mut saw_pg, mut saw_iso) = (false, false);
    for k in 0..batch.size {
        let row = &batch.obs[k * 4..k * 4 + 4];
        let (x, target, r) = (row[0], row[3], batch.rewards[k]);
        if x == 0.6f32 && target == goal[0] {
            // Offspring 6: reward 7, 0.8 from its target at lengthscale 0.5.
            let shaped = 7.0 * (-(0.0 - goal[0] as f64).abs() / 0.5).exp();
            assert!((r as f64 - shaped).abs() < 1e-5, "{r} vs {shaped}");
            saw_pg = true;
        }
        if x == 0.0 && target == 0.0 && r == 1.0 {
            saw_iso = true; // offspring 0, generation 2: its own target, reward 1
        }
    }
    assert!(saw_pg && saw_iso);
}

/// An evaluation that does not fit the offspring is refused before
/// anything is learned or forgotten.
#[test]
fn results_that_do_not_fit_the_offspring_are_typed_errors_that_change_nothing() {
    let c = config();
    let task = TaskFacts::unit(1);
    let e = emitter(&c, &task);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut s = e.init_state(&mut rng);
    let archive = one_elite_archive(&layout(), 1, &mut rng);
    e.initial(&mut s, &PolicyLayout::Mlp(layout()), 3, &mut rng)
        .unwrap();
    let before = s.clone();
    let short = evaluation(2, |_| 1.0, |_| vec![0.5]);
    let err = tell(&e, &mut s, &archive, &short, &mut rng)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("2 offspring") && err.contains("proposed 3"),
        "{err}"
    );
    let mut unnamed = evaluation(3, |_| 1.0, |_| vec![0.5]);
    unnamed.transition_envs.pop();
    let err = tell(&e, &mut s, &archive, &unnamed, &mut rng)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("6 transitions, but 5 name their offspring"),
        "{err}"
    );
    let mut stray = evaluation(3, |_| 1.0, |_| vec![0.5]);
    stray.transition_envs[4] = 7;
    let err = tell(&e, &mut s, &archive, &stray, &mut rng)
        .unwrap_err()
        .to_string();
    assert!(err.contains("offspring 7, of 3"), "{err}");
    assert_eq!(s, before);
}

/// Envs that run each policy for three steps (reward 2, achieved
/// descriptor 0.75) and record what they were given.
#[derive(Default)]
struct ActorEnvs {
    runs: Vec<Vec<Vec<f32>>>,
}

impl crate::eval::evaluator::Envs for ActorEnvs {
    fn explore(
        &mut self,
        _: &crate::policy::stochastic::Exploration,
    ) -> Result<Evaluation, crate::eval::evaluator::EvalError> {
        unreachable!("DCRL-ME explores nothing")
    }

    fn rollouts(
        &mut self,
        _layout: &PolicyLayout,
        params: &[&[f32]],
        _reset_seeds: &[u64],
    ) -> Result<Evaluation, crate::eval::evaluator::EvalError> {
        self.runs.push(params.iter().map(|p| p.to_vec()).collect());
        let mut ev = evaluation(params.len(), |_| 2.0, |_| vec![0.75]);
        ev.transitions
            .iter_mut()
            .for_each(|t| t.obs = vec![9.0, 9.0, 9.0].into());
        Ok(ev)
    }
}

/// DCG-ME's actor episodes (`dcrl.actor_episodes`): the folded actor at
/// archive descriptors runs in the envs, and its transitions enter the
/// buffer with their targets; without envs to run them, a typed error.
#[test]
fn actor_episodes_run_the_folded_actor_and_feed_only_the_buffer() {
    let mut c = config();
    c.dcrl.actor_episodes = 3;
    let task = TaskFacts::unit(1);
    let e = emitter(&c, &task);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut s = e.init_state(&mut rng);
    let archive = one_elite_archive(&layout(), 1, &mut rng);
    let goal = vec![2.0 * archive.elites().next().unwrap().1.descriptor[0] - 1.0];
    e.initial(&mut s, &PolicyLayout::Mlp(layout()), 2, &mut rng)
        .unwrap();
    let actor = s.td3.actor.0.clone();
    let mut envs = ActorEnvs::default();
    let ev = evaluation(2, |_| 1.0, |_| vec![0.5]);
    let feedback = Feedback {
        archive: &archive,
        evaluation: &ev,
        statuses: &[],
        slots: &[],
        envs: &mut envs,
    };
    e.tell(&mut s, feedback, &mut rng).unwrap();
    assert_eq!(envs.runs.len(), 1);
    let folded = fold_actor(&e.actor_layout.sizes, &actor, &goal);
    assert_eq!(envs.runs[0], vec![folded; 3]);
    // 2 offspring x 2 steps, then 3 actor episodes x 2 steps.
    assert_eq!(s.buffer.len(), 4 + 6);
    let mut batch = Batch::default();
    s.buffer.sample_into(&mut rng, 300, &mut batch);
    let shaped = 2.0 * (-(0.5 - goal[0] as f64).abs() / 0.5).exp();
    let actor_rows: Vec<usize> = (0..batch.size)
        .filter(|&k| batch.obs[k * 4] == 9.0)
        .collect();
    assert!(!actor_rows.is_empty());
    for k in actor_rows {
        assert_eq!(batch.obs[k * 4 + 3], goal[0]);
        assert!((batch.rewards[k] as f64 - shaped).abs() < 1e-5);
    }
    e.initial(&mut s, &PolicyLayout::Mlp(layout()), 2, &mut rng)
        .unwrap();
    let err = tell(&e, &mut s, &archive, &ev, &mut rng)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no envs to run its own policies"), "{err}");
}

/// Off the CPU the conditioned offspring train as one stack; run here on
/// the CPU, that stack gives the offspring the CPU's own path gives, to
/// rounding. Goals that do not fit are an error.
#[test]
fn stacked_conditioned_offspring_are_the_offspring_trained_alone() {
    let e = emitter(&config(), &task());
    let nets = &e.pg_nets;
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut buf = ReplayBuffer::new(200, nets.obs_dim, nets.act_dim);
    let rows: Vec<Transition> = (0..200)
        .map(|_| Transition {
            obs: (0..nets.obs_dim)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            action: (0..2).map(|_| rng.random_range(-1.0..1.0)).collect(),
            reward: rng.random_range(-1.0..1.0),
            next_obs: (0..nets.obs_dim)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            terminated: false,
            truncated: false,
            state_desc: Vec::new(),
        })
        .collect();
    buf.push(&rows).unwrap();
    let q1 = nets.critic.init(&mut rng);
    let parents: Vec<Vec<f32>> = (0..3).map(|_| e.layout.init(&mut rng)).collect();
    let (seeds, goals) = (
        [4, 5, 6],
        vec![vec![0.1, -0.5], vec![0.7, 0.2], vec![-0.9, 0.9]],
    );
    let alone = e
        .conditioned_pg(&q1, &buf, parents.clone(), &seeds, &goals)
        .unwrap();
    let critic = nets.frozen_critic(&q1).unwrap();
    let stacked = stacked_pg_variation(
        nets,
        &critic,
        &buf,
        parents.clone(),
        &seeds,
        e.pg,
        Some(&goals),
    )
    .unwrap();
    let worst = alone
        .iter()
        .flatten()
        .zip(stacked.iter().flatten())
        .map(|(a, s)| (a - s).abs())
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-4,
        "stacked offspring {worst} from their lone selves"
    );
    assert_ne!(stacked, parents, "they trained");
    let short = [goals[0].clone(), goals[1].clone(), vec![0.5]];
    let err = stacked_pg_variation(nets, &critic, &buf, parents, &seeds, e.pg, Some(&short))
        .unwrap_err()
        .to_string();
    assert!(err.contains("critic reads 2"), "{err}");
}
