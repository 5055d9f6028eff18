//! SAC's losses against a plain f64 reference written from QDax's
//! `sac_loss.py` and brax's `NormalTanhDistribution`, their gradients
//! against finite differences of that reference, and one update against
//! Adam's first step on the gradients of the state before it.

use candle_core::{Device, Module, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::learn::replay::transition::Transition;
use crate::nn::{constants, ParamSet};

const OBS: usize = 3;
const ACT: usize = 2;
const ROWS: usize = 6;

fn nets() -> SacNets {
    SacNets::new(&MlpLayout::new(OBS, &[5], ACT), &[4, 4], &Device::Cpu)
}

/// A random genome with non-zero biases and a temperature away from 1.
fn genome(nets: &SacNets, rng: &mut ChaCha8Rng) -> Genome {
    let mut g = nets.random_genome(rng);
    let jitter = |v: &mut Vec<f32>, rng: &mut ChaCha8Rng| {
        v.iter_mut().for_each(|x| *x += rng.random_range(-0.2..0.2))
    };
    jitter(&mut g.actor.0, rng);
    jitter(&mut g.critic[0].0, rng);
    jitter(&mut g.critic[1].0, rng);
    g.log_alpha = -0.7;
    g
}

/// A buffer of `n` random transitions, some terminal, some truncated.
fn buffer(n: usize, rng: &mut ChaCha8Rng) -> ReplayBuffer {
    let mut b = ReplayBuffer::new(100, OBS, ACT);
    let t: Vec<Transition> = (0..n)
        .map(|k| Transition {
            obs: (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect(),
            action: (0..ACT).map(|_| rng.random_range(-0.9..0.9)).collect(),
            reward: rng.random_range(-1.0..2.0),
            next_obs: (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect(),
            terminated: k % 5 == 1,
            truncated: k % 7 == 3,
            state_desc: Vec::new(),
        })
        .collect();
    b.push(&t).unwrap();
    b
}

// ---- the reference, in f64 ----

fn mlp(sizes: &[usize], hidden_relu: bool, p: &[f64], x: &[f64]) -> Vec<f64> {
    let mut x = x.to_vec();
    let mut off = 0;
    let n = sizes.len() - 1;
    for l in 0..n {
        let (i, o) = (sizes[l], sizes[l + 1]);
        let (w, b) = (&p[off..off + i * o], &p[off + i * o..off + i * o + o]);
        x = (0..o)
            .map(|j| {
                let z = b[j] + (0..i).map(|k| x[k] * w[k * o + j]).sum::<f64>();
                match (l + 1 == n, hidden_relu) {
                    (true, _) => z,
                    (false, true) => z.max(0.0),
                    (false, false) => z.tanh(),
                }
            })
            .collect();
        off += i * o + o;
    }
    x
}

fn sp(x: f64) -> f64 {
    (1.0 + x.exp()).ln()
}

/// brax: `u = loc + scale eps`, `log N(u) - 2 (ln 2 - u - softplus(-2u))`, summed.
fn sample_ref(dist: &[f64], eps: &[f64]) -> (Vec<f64>, f64) {
    let mut a = vec![0.0; ACT];
    let mut lp = 0.0;
    for j in 0..ACT {
        let (loc, scale) = (dist[j], sp(dist[ACT + j]) + MIN_STD as f64);
        let u = loc + scale * eps[j];
        let z = u / scale - loc / scale;
        lp += -0.5 * z * z - 0.5 * (2.0 * std::f64::consts::PI).ln() - scale.ln();
        lp -= 2.0 * (2f64.ln() - u - sp(-2.0 * u));
        a[j] = u.tanh();
    }
    (a, lp)
}

/// The three losses of one minibatch, as QDax computes them.
struct Reference<'a> {
    batch: &'a Batch,
    noise: [Vec<f64>; 3],
    hyper: Hyper,
    target_entropy: f64,
    actor_sizes: Vec<usize>,
    critic_sizes: Vec<usize>,
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

impl Reference<'_> {
    fn row(&self, v: &[f32], r: usize, w: usize) -> Vec<f64> {
        f64s(&v[r * w..(r + 1) * w])
    }

    fn q(&self, critic: &[f64], obs: &[f64], a: &[f64]) -> f64 {
        let x: Vec<f64> = obs.iter().chain(a).copied().collect();
        mlp(&self.critic_sizes, true, critic, &x)[0]
    }

    fn alpha_loss(&self, actor: &[f64], log_alpha: f64) -> f64 {
        (0..ROWS)
            .map(|r| {
                let dist = mlp(
                    &self.actor_sizes,
                    false,
                    actor,
                    &self.row(&self.batch.obs, r, OBS),
                );
                let (_, lp) = sample_ref(&dist, &self.noise[0][r * ACT..(r + 1) * ACT]);
                log_alpha.exp() * (-lp - self.target_entropy)
            })
            .sum::<f64>()
            / ROWS as f64
    }

    /// QDax's twin loss, `0.5 mean over [batch, 2]`: the two critics' parts,
    /// with the targets at the start's critics (fresh targets).
    fn critic_loss(&self, critics: [&[f64]; 2], actor: &[f64], log_alpha: f64) -> f64 {
        critics
            .iter()
            .map(|c| self.critic_loss_online(c, critics, actor, log_alpha))
            .sum()
    }

    fn actor_loss(&self, actor: &[f64], critics: [&[f64]; 2], log_alpha: f64) -> f64 {
        (0..ROWS)
            .map(|r| {
                let obs = self.row(&self.batch.obs, r, OBS);
                let dist = mlp(&self.actor_sizes, false, actor, &obs);
                let (a, lp) = sample_ref(&dist, &self.noise[2][r * ACT..(r + 1) * ACT]);
                let q = self
                    .q(critics[0], &obs, &a)
                    .min(self.q(critics[1], &obs, &a));
                log_alpha.exp() * lp - q
            })
            .sum::<f64>()
            / ROWS as f64
    }
}

/// Central differences of `f` at `x`.
fn fd(x: &[f64], f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let h = 1e-6;
    (0..x.len())
        .map(|i| {
            let (mut up, mut down) = (x.to_vec(), x.to_vec());
            up[i] += h;
            down[i] -= h;
            (f(&up) - f(&down)) / (2.0 * h)
        })
        .collect()
}

/// The gradient candle's autograd gives `params` (one flat vector).
fn grad_of(loss: &Tensor, params: &ParamSet) -> Vec<f64> {
    let g = loss.backward().unwrap();
    params
        .vars()
        .iter()
        .flat_map(|v| {
            let t = g.get(v.as_tensor()).unwrap();
            f64s(&t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        })
        .collect()
}

fn close(got: &[f64], want: &[f64], what: &str) {
    let scale = want.iter().fold(1e-3f64, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= 2e-3 * scale, "{what}[{i}]: {g} vs {w}");
    }
}

struct Fixture {
    nets: SacNets,
    genome: Genome,
    batch: Batch,
    noise: [Vec<f32>; 3],
    settings: SacSettings,
}

fn fixture(seed: u64) -> Fixture {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nets = nets();
    let genome = genome(&nets, &mut rng);
    let mut batch = Batch::default();
    buffer(40, &mut rng).sample_into(&mut rng, ROWS, &mut batch);
    let mut draw = || -> Vec<f32> {
        (0..ROWS * ACT)
            .map(|_| rng.sample(StandardNormal))
            .collect()
    };
    let noise = [draw(), draw(), draw()];
    Fixture {
        nets,
        genome,
        batch,
        noise,
        settings: SacSettings {
            batch_size: ROWS,
            tau: 0.005,
            target_entropy: -0.5 * ACT as f32,
        },
    }
}

impl Fixture {
    fn reference(&self) -> Reference<'_> {
        Reference {
            batch: &self.batch,
            noise: self.noise.clone().map(|n| f64s(&n)),
            hyper: self.genome.hyper,
            target_entropy: self.settings.target_entropy as f64,
            actor_sizes: self.nets.actor.sizes.clone(),
            critic_sizes: self.nets.td3.critic.sizes.clone(),
        }
    }

    fn noise(&self, k: usize) -> Tensor {
        self.nets.td3.rows(&self.noise[k], ACT).unwrap()
    }

    fn net(&self, mlp: &Mlp, p: &[f32]) -> MlpNet {
        mlp.build(&constants(&mlp.shapes(), p, &Device::Cpu).unwrap())
            .unwrap()
    }
}

#[test]
fn the_squashed_sample_and_its_log_probability_match_brax() {
    let f = fixture(1);
    let mb = MiniBatch::new(&f.nets.td3, &f.batch).unwrap();
    let actor = f.net(&f.nets.actor, &f.genome.actor.0);
    let dist = actor.forward(&mb.obs).unwrap();
    let (a, lp) = squashed_sample(&dist, &f.noise(0)).unwrap();
    let (a, lp) = (a.to_vec2::<f32>().unwrap(), lp.to_vec2::<f32>().unwrap());
    let dist = dist.to_vec2::<f32>().unwrap();
    for r in 0..ROWS {
        let (want_a, want_lp) =
            sample_ref(&f64s(&dist[r]), &f64s(&f.noise[0][r * ACT..(r + 1) * ACT]));
        close(&f64s(&a[r]), &want_a, "action");
        close(&[lp[r][0] as f64], &[want_lp], "log prob");
    }
}

#[test]
fn the_three_losses_and_their_gradients_match_the_reference_and_finite_differences() {
    let f = fixture(2);
    let r = f.reference();
    let dev = Device::Cpu;
    let mb = MiniBatch::new(&f.nets.td3, &f.batch).unwrap();
    let (actor0, c0, c1) = (
        f64s(&f.genome.actor.0),
        f64s(&f.genome.critic[0].0),
        f64s(&f.genome.critic[1].0),
    );
    let la0 = f.genome.log_alpha as f64;
    let alpha = Tensor::new(&[f.genome.log_alpha.exp()], &dev).unwrap();

    // Temperature.
    let actor = f.net(&f.nets.actor, &f.genome.actor.0);
    let la =
        ParamSet::from_flat(&vec![("a".into(), vec![1])], &[f.genome.log_alpha], &dev).unwrap();
    let (_, lp) = squashed_sample(&actor.forward(&mb.obs).unwrap(), &f.noise(0)).unwrap();
    let loss = alpha_loss(la.vars()[0].as_tensor(), &lp, f.settings.target_entropy).unwrap();
    close(
        &[loss.to_scalar::<f32>().unwrap() as f64],
        &[r.alpha_loss(&actor0, la0)],
        "alpha loss",
    );
    close(
        &grad_of(&loss, &la),
        &fd(&[la0], |x| r.alpha_loss(&actor0, x[0])),
        "d alpha loss",
    );

    // Critics: the sum of the two critics' losses is QDax's twin loss.
    let shapes = f.nets.td3.critic.shapes();
    let p0 = ParamSet::from_flat(&shapes, &f.genome.critic[0].0, &dev).unwrap();
    let q0 = f.nets.td3.critic.build(&p0.trainable()).unwrap();
    let t = [
        f.net(&f.nets.td3.critic, &f.genome.critic[0].0),
        f.net(&f.nets.td3.critic, &f.genome.critic[1].0),
    ];
    let next_dist = actor.forward(&mb.next_obs).unwrap();
    let (na, nlp) = squashed_sample(&next_dist, &f.noise(1)).unwrap();
    let next_q = q_value(&t[0], &mb.next_obs, &na)
        .unwrap()
        .minimum(&q_value(&t[1], &mb.next_obs, &na).unwrap())
        .unwrap();
    let h = f.genome.hyper;
    let y = soft_targets(
        PerAgent::One(h.discount),
        PerAgent::One(h.reward_scale),
        &alpha,
        &mb,
        &next_q,
        &nlp,
    )
    .unwrap();
    let l0 = critic_loss(&q0, &mb, &y).unwrap();
    let l1 = critic_loss(&t[1], &mb, &y).unwrap();
    let total = (l0.to_scalar::<f32>().unwrap() + l1.to_scalar::<f32>().unwrap()) as f64;
    close(
        &[total],
        &[r.critic_loss([&c0, &c1], &actor0, la0)],
        "critic loss",
    );
    // Targets are held at the start's critics while critic 0 moves.
    let want = fd(&c0, |x| r.critic_loss_online(x, [&c0, &c1], &actor0, la0));
    close(&grad_of(&l0, &p0), &want, "d critic loss");

    // Actor, through both critics frozen.
    let pa = ParamSet::from_flat(&f.nets.actor.shapes(), &f.genome.actor.0, &dev).unwrap();
    let actor_t = f.nets.actor.build(&pa.trainable()).unwrap();
    let dist = actor_t.forward(&mb.obs).unwrap();
    let loss = actor_loss(&dist, &f.noise(2), [&t[0], &t[1]], &mb.obs, &alpha).unwrap();
    close(
        &[loss.to_scalar::<f32>().unwrap() as f64],
        &[r.actor_loss(&actor0, [&c0, &c1], la0)],
        "actor loss",
    );
    close(
        &grad_of(&loss, &pa),
        &fd(&actor0, |x| r.actor_loss(x, [&c0, &c1], la0)),
        "d actor loss",
    );
}

impl Reference<'_> {
    /// Critic `online`'s part of the twin loss, targets from `targets`.
    fn critic_loss_online(
        &self,
        online: &[f64],
        targets: [&[f64]; 2],
        actor: &[f64],
        log_alpha: f64,
    ) -> f64 {
        let b = self.batch;
        let mut sum = 0.0;
        for r in 0..ROWS {
            let next = self.row(&b.next_obs, r, OBS);
            let dist = mlp(&self.actor_sizes, false, actor, &next);
            let (na, nlp) = sample_ref(&dist, &self.noise[1][r * ACT..(r + 1) * ACT]);
            let next_q = self
                .q(targets[0], &next, &na)
                .min(self.q(targets[1], &next, &na));
            let y = b.rewards[r] as f64 * self.hyper.reward_scale as f64
                + (1.0 - b.dones[r] as f64)
                    * self.hyper.discount as f64
                    * (next_q - log_alpha.exp() * nlp);
            let (obs, a) = (self.row(&b.obs, r, OBS), self.row(&b.actions, r, ACT));
            let err = (self.q(online, &obs, &a) - y) * (1.0 - b.truncations[r] as f64);
            sum += err * err;
        }
        0.5 * sum / (2 * ROWS) as f64
    }
}

#[test]
fn one_update_takes_every_gradient_from_the_state_before_it() {
    // Rates so large that whichever update went first would change the
    // others' gradients: each parameter must still move by Adam's first
    // step, -lr * sign(g), of its gradient at the start.
    let f = fixture(3);
    let r = f.reference();
    let mut g = f.genome.clone();
    g.hyper = Hyper {
        discount: 0.95,
        policy_lr: 0.3,
        critic_lr: 0.5,
        alpha_lr: 0.7,
        reward_scale: 3.0,
    };
    let r = Reference {
        hyper: g.hyper,
        ..r
    };
    let (actor0, c0, c1, la0) = (
        f64s(&g.actor.0),
        f64s(&g.critic[0].0),
        f64s(&g.critic[1].0),
        g.log_alpha as f64,
    );
    // A buffer holding exactly the fixture's minibatch, drawn by the same stream.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let buffer = buffer(40, &mut rng);
    let mut draw = rng.clone();
    let mut batch = Batch::default();
    buffer.sample_into(&mut draw, ROWS, &mut batch);
    let noise: [Vec<f64>; 3] = std::array::from_fn(|_| {
        (0..ROWS * ACT)
            .map(|_| draw.sample::<f32, _>(StandardNormal) as f64)
            .collect()
    });
    let r = Reference {
        batch: &batch,
        noise,
        ..r
    };
    let mut trained = g.clone();
    train(&f.nets, &f.settings, &mut trained, &buffer, 1, &mut rng).unwrap();
    let check = |before: &[f64], after: &[f32], grad: Vec<f64>, lr: f32, what: &str| {
        let big = grad.iter().fold(0f64, |m, v| m.max(v.abs()));
        let mut checked = 0;
        for (i, ((b, a), gi)) in before.iter().zip(after).zip(&grad).enumerate() {
            if gi.abs() > 1e-3 * big {
                let want = b - lr as f64 * gi.signum();
                assert!(
                    (*a as f64 - want).abs() < 1e-3 * lr as f64 + 1e-5,
                    "{what}[{i}]: {a} vs {want} (g {gi})"
                );
                checked += 1;
            }
        }
        assert!(
            checked > before.len() / 2,
            "{what}: {checked} of {} checked",
            before.len()
        );
    };
    check(
        &[la0],
        &[trained.log_alpha],
        fd(&[la0], |x| r.alpha_loss(&actor0, x[0])),
        g.hyper.alpha_lr,
        "log alpha",
    );
    check(
        &actor0,
        &trained.actor.0,
        fd(&actor0, |x| r.actor_loss(x, [&c0, &c1], la0)),
        g.hyper.policy_lr,
        "actor",
    );
    check(
        &c0,
        &trained.critic[0].0,
        fd(&c0, |x| r.critic_loss_online(x, [&c0, &c1], &actor0, la0)),
        g.hyper.critic_lr,
        "critic 0",
    );
    check(
        &c1,
        &trained.critic[1].0,
        fd(&c1, |x| r.critic_loss_online(x, [&c0, &c1], &actor0, la0)),
        g.hyper.critic_lr,
        "critic 1",
    );
}

#[test]
fn genomes_round_trip_through_their_flat_form_and_the_policy_is_the_mean() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let nets = nets();
    let g = genome(&nets, &mut rng);
    assert_eq!(g.with_flat(&g.flat()), g);
    let layout = MlpLayout::new(OBS, &[5], ACT);
    assert_eq!(nets.policy(&g).len(), layout.num_params());
    // An empty buffer trains nothing.
    let mut same = g.clone();
    let empty = ReplayBuffer::new(10, OBS, ACT);
    let settings = SacSettings {
        batch_size: 4,
        tau: 0.005,
        target_entropy: -1.0,
    };
    train(&nets, &settings, &mut same, &empty, 5, &mut rng).unwrap();
    assert_eq!(same, g);
}

#[test]
fn hyperparameters_fall_in_qdax_ranges() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..200 {
        let h = Hyper::sample(&mut rng);
        assert!((0.9..1.0).contains(&h.discount));
        for lr in [h.policy_lr, h.critic_lr, h.alpha_lr] {
            assert!((3e-5..3e-3).contains(&lr));
        }
        assert!((0.1..10.0).contains(&h.reward_scale));
    }
}

/// Four agents, each at its own hyperparameters, on its own buffer, for
/// its own number of updates (one with none, one with an empty buffer).
fn agents_to_train(rng: &mut ChaCha8Rng) -> (Vec<Genome>, Vec<ReplayBuffer>, [usize; 4]) {
    let nets = nets();
    let genomes = (0..4).map(|_| genome(&nets, rng)).collect();
    let buffers = vec![
        buffer(9, rng),
        buffer(14, rng),
        buffer(6, rng),
        ReplayBuffer::new(10, OBS, ACT),
    ];
    (genomes, buffers, [6, 3, 0, 2])
}

fn stack_settings() -> SacSettings {
    SacSettings {
        batch_size: 5,
        tau: 0.05,
        target_entropy: -0.5 * ACT as f32,
    }
}

/// `stacked::train` over `genomes`, agent `k` from seed `100 + k`.
fn train_stacked(
    genomes: &mut [Genome],
    buffers: &[ReplayBuffer],
    steps: &[usize],
) -> candle_core::Result<()> {
    let mut agents: Vec<stacked::AgentTraining<'_>> = genomes
        .iter_mut()
        .zip(buffers)
        .zip(steps)
        .enumerate()
        .map(|(k, ((genome, buffer), &steps))| stacked::AgentTraining {
            genome,
            buffer,
            steps,
            seed: 100 + k as u64,
        })
        .collect();
    stacked::train(&nets(), &stack_settings(), &mut agents)
}

/// The agents trained as one stack (the path off the CPU) end where each
/// ends trained alone; an agent with no update, or nothing to learn from,
/// is left as it was, bit for bit.
#[test]
fn agents_trained_as_a_stack_end_where_each_ends_alone() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (start, buffers, steps) = agents_to_train(&mut rng);
    assert!(
        start.windows(2).all(|w| w[0].hyper != w[1].hyper),
        "the agents' hyperparameters differ"
    );
    let alone: Vec<Genome> = start
        .iter()
        .enumerate()
        .map(|(k, g)| {
            let mut g = g.clone();
            let mut rng = ChaCha8Rng::seed_from_u64(100 + k as u64);
            train(
                &nets(),
                &stack_settings(),
                &mut g,
                &buffers[k],
                steps[k],
                &mut rng,
            )
            .unwrap();
            g
        })
        .collect();
    let mut stacked = start.clone();
    train_stacked(&mut stacked, &buffers, &steps).unwrap();
    for (k, (s, a)) in stacked.iter().zip(&alone).enumerate() {
        assert_eq!(s.hyper, a.hyper);
        let (s, a) = (s.flat(), a.flat());
        for (i, (x, y)) in s.iter().zip(&a).enumerate() {
            assert!((x - y).abs() < 1e-5, "agent {k}, value {i}: {x} vs {y}");
        }
        if k < 2 {
            assert_ne!(s, start[k].flat(), "agent {k} trained");
        } else {
            assert_eq!(s, start[k].flat(), "agent {k} takes no update");
        }
    }
}

/// A non-finite gradient in one agent stops that agent's networks: the error names
/// the agent, as the agent alone fails, and no genome is written.
#[test]
fn a_diverged_agent_of_a_stack_is_named_and_nothing_is_written() {
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let (mut start, buffers, steps) = agents_to_train(&mut rng);
    start[1].hyper.reward_scale = f32::INFINITY;
    let mut alone = start[1].clone();
    let mut seeded = ChaCha8Rng::seed_from_u64(101);
    let e = train(
        &nets(),
        &stack_settings(),
        &mut alone,
        &buffers[1],
        3,
        &mut seeded,
    )
    .unwrap_err();
    assert!(e.to_string().contains("training diverged"), "{e}");
    let mut stacked = start.clone();
    let e = train_stacked(&mut stacked, &buffers, &steps)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("PBT-ME critics: twin 1 of agent 1, twin 2 of agent 1")
            && e.contains("training diverged"),
        "{e}"
    );
    assert_eq!(stacked, start, "nothing written");
}

/// An agent that takes no update counts for nothing, even where its
/// gradients would not be finite: the others train as alone.
#[test]
fn an_agent_without_updates_is_not_checked() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let (mut start, buffers, steps) = agents_to_train(&mut rng);
    assert_eq!(steps[2], 0);
    start[2].hyper.reward_scale = f32::INFINITY;
    let mut stacked = start.clone();
    train_stacked(&mut stacked, &buffers, &steps).unwrap();
    assert_eq!(stacked[2], start[2]);
    let mut alone = start[0].clone();
    let mut seeded = ChaCha8Rng::seed_from_u64(100);
    train(
        &nets(),
        &stack_settings(),
        &mut alone,
        &buffers[0],
        steps[0],
        &mut seeded,
    )
    .unwrap();
    let worst = alone
        .flat()
        .iter()
        .zip(stacked[0].flat())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-5, "{worst}");
}
