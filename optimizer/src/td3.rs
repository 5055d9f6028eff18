//! TD3 pieces shared by PGA-ME and CCQD: the twin critic with target
//! networks, the TD target, the critic regression step, and the
//! deterministic policy gradient `-mean Q1(s, pi(s))`.
//!
//! Networks: the policy is the run's tanh MLP; each critic is
//! `[s, a] -> Dense(256) -> ReLU -> Dense(256) -> ReLU -> Dense(1)`.
//! Shapes: `obs [batch, obs_dim]`, `actions [batch, act_dim]`, per-row
//! scalars `[batch]`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::nn::adam::serde_bytes_f32;
use crate::nn::{soft_update, Activation, Adam, Mlp, Tape};
use crate::policy::MlpLayout;
use crate::replay::{Batch, ReplayBuffer};

/// TD3 hyperparameters (paper Table 2 in the `paper` preset).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Td3Config {
    /// Hidden sizes of each critic.
    pub critic_hidden: Vec<usize>,
    pub critic_lr: f32,
    /// Learning rate of the greedy actor.
    pub greedy_lr: f32,
    /// Minibatch size of every critic, greedy and PG step.
    pub batch_size: usize,
    pub discount: f32,
    pub reward_scale: f32,
    /// Std of the target policy smoothing noise, and its clip.
    pub policy_noise: f32,
    pub noise_clip: f32,
    /// Polyak rate of the target networks.
    pub tau: f32,
    /// Greedy actor and target updates every this many critic steps.
    pub policy_delay: u32,
}

/// The actor and critic architectures of one run.
#[derive(Clone, Debug)]
pub struct Nets {
    pub actor: Mlp,
    pub critic: Mlp,
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl Nets {
    pub fn new(layout: &MlpLayout, critic_hidden: &[usize]) -> Self {
        let (obs_dim, act_dim) = (layout.obs_dim(), layout.act_dim());
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend_from_slice(critic_hidden);
        sizes.push(1);
        Nets {
            actor: Mlp::new(layout.sizes.clone(), Activation::Tanh, Activation::Tanh),
            critic: Mlp::new(sizes, Activation::Relu, Activation::Linear),
            obs_dim,
            act_dim,
        }
    }
}

/// Buffers one thread reuses across steps.
#[derive(Default)]
pub struct Workspace {
    actor_tape: Tape,
    critic_tape: Tape,
    x: Vec<f32>,
    d_out: Vec<f32>,
    d_in: Vec<f32>,
}

/// `[s, a]` rows for the critic.
fn concat(obs: &[f32], actions: &[f32], obs_dim: usize, act_dim: usize, x: &mut Vec<f32>) {
    x.clear();
    for (s, a) in obs.chunks_exact(obs_dim).zip(actions.chunks_exact(act_dim)) {
        x.extend_from_slice(s);
        x.extend_from_slice(a);
    }
}

/// `Q(s, a)` of one critic, `[batch]`.
pub fn q_values(
    nets: &Nets,
    critic: &[f32],
    obs: &[f32],
    actions: &[f32],
    ws: &mut Workspace,
) -> Vec<f32> {
    let batch = obs.len() / nets.obs_dim;
    concat(obs, actions, nets.obs_dim, nets.act_dim, &mut ws.x);
    nets.critic
        .forward(critic, &ws.x, batch, &mut ws.critic_tape);
    ws.critic_tape.output().to_vec()
}

/// The TD target per row:
/// `y = scale * r + (1 - done) * discount * min(Q1', Q2')(s', clip(pi'(s') + eps, -1, 1))`
/// with `eps = clip(noise, -noise_clip, noise_clip)` (`noise [batch, act_dim]`,
/// already scaled by the policy noise std).
pub fn td_targets(
    nets: &Nets,
    config: &Td3Config,
    target_actor: &[f32],
    target_critics: [&[f32]; 2],
    batch: &Batch,
    noise: &[f32],
    ws: &mut Workspace,
) -> Vec<f32> {
    nets.actor.forward(
        target_actor,
        &batch.next_obs,
        batch.size,
        &mut ws.actor_tape,
    );
    let next_actions: Vec<f32> = ws
        .actor_tape
        .output()
        .iter()
        .zip(noise)
        .map(|(a, n)| (a + n.clamp(-config.noise_clip, config.noise_clip)).clamp(-1.0, 1.0))
        .collect();
    let q1 = q_values(nets, target_critics[0], &batch.next_obs, &next_actions, ws);
    let q2 = q_values(nets, target_critics[1], &batch.next_obs, &next_actions, ws);
    (0..batch.size)
        .map(|i| {
            config.reward_scale * batch.rewards[i]
                + (1.0 - batch.dones[i]) * config.discount * q1[i].min(q2[i])
        })
        .collect()
}

/// One critic's loss `mean((Q(s, a) - y)^2 * (1 - truncation))` and its
/// gradient into `grads`. Time-limit steps carry no target, so they are
/// masked out (the mean still divides by the whole batch, as QDax does).
pub fn critic_loss_and_grad(
    nets: &Nets,
    critic: &[f32],
    batch: &Batch,
    targets: &[f32],
    ws: &mut Workspace,
    grads: &mut [f32],
) -> f32 {
    let q = q_values(nets, critic, &batch.obs, &batch.actions, ws);
    let b = batch.size as f32;
    let mut loss = 0.0;
    ws.d_out.clear();
    for i in 0..batch.size {
        let err = (q[i] - targets[i]) * (1.0 - batch.truncations[i]);
        loss += err * err / b;
        ws.d_out.push(2.0 * err / b);
    }
    let Workspace {
        critic_tape, d_out, ..
    } = ws;
    nets.critic
        .backward(critic, critic_tape, d_out, Some(grads), None);
    loss
}

/// `dL/da [batch, act_dim]` for `d_q [batch]` (dL/dQ), after [`q_values`]
/// on the same workspace; the critic is frozen (no parameter gradients).
pub fn d_actions(nets: &Nets, critic: &[f32], d_q: &[f32], ws: &mut Workspace) -> Vec<f32> {
    let Workspace {
        critic_tape, d_in, ..
    } = ws;
    nets.critic
        .backward(critic, critic_tape, d_q, None, Some(d_in));
    let (d, a) = (nets.obs_dim, nets.act_dim);
    d_in.chunks_exact(d + a)
        .flat_map(|row| row[d..].iter().copied())
        .collect()
}

/// The deterministic policy gradient: `L = -mean Q1(s, pi_theta(s))`;
/// writes dL/dtheta into `grads` (the critic is frozen) and returns `L`.
pub fn policy_loss_and_grad(
    nets: &Nets,
    theta: &[f32],
    q1: &[f32],
    obs: &[f32],
    ws: &mut Workspace,
    grads: &mut [f32],
) -> f32 {
    let batch = obs.len() / nets.obs_dim;
    nets.actor.forward(theta, obs, batch, &mut ws.actor_tape);
    let actions = ws.actor_tape.output().to_vec();
    let q = q_values(nets, q1, obs, &actions, ws);
    let loss = -q.iter().sum::<f32>() / batch as f32;
    let d_q = vec![-1.0 / batch as f32; batch];
    let d_action = d_actions(nets, q1, &d_q, ws);
    nets.actor
        .backward(theta, &mut ws.actor_tape, &d_action, Some(grads), None);
    loss
}

/// Twin critics, their targets and optimiser states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TwinCritic {
    pub online: [Param; 2],
    pub target: [Param; 2],
    pub adam: [Adam; 2],
}

/// A flat parameter vector, stored compactly in checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Param(#[serde(with = "serde_bytes_f32")] pub Vec<f32>);

impl TwinCritic {
    pub fn new(nets: &Nets, lr: f32, rng: &mut impl Rng) -> Self {
        let q1 = nets.critic.init(rng);
        let q2 = nets.critic.init(rng);
        let n = q1.len();
        TwinCritic {
            target: [Param(q1.clone()), Param(q2.clone())],
            online: [Param(q1), Param(q2)],
            adam: [Adam::new(n, lr), Adam::new(n, lr)],
        }
    }
}

/// The state TD3 training carries from generation to generation: the twin
/// critic and the greedy actor, with targets and optimiser states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Td3State {
    pub critic: TwinCritic,
    pub actor: Param,
    pub actor_target: Param,
    pub actor_adam: Adam,
    /// Critic steps taken so far (drives the policy delay).
    pub steps: u64,
}

/// Loss values of a training call, for logs and tests.
#[derive(Clone, Debug, Default)]
pub struct TrainStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
}

impl Td3State {
    /// Fresh critics; the greedy actor starts from `actor`.
    pub fn new(nets: &Nets, config: &Td3Config, actor: Vec<f32>, rng: &mut impl Rng) -> Self {
        let n = actor.len();
        Td3State {
            critic: TwinCritic::new(nets, config.critic_lr, rng),
            actor_target: Param(actor.clone()),
            actor: Param(actor),
            actor_adam: Adam::new(n, config.greedy_lr),
            steps: 0,
        }
    }

    /// `steps` TD3 steps on minibatches from `buffer`: both critics every
    /// step (in parallel, one per thread), then every `policy_delay`-th step
    /// the greedy actor (against the updated Q1) and a soft update of all
    /// targets. `rng` draws minibatches and target noise in a fixed order,
    /// so the result does not depend on the thread count.
    pub fn train(
        &mut self,
        nets: &Nets,
        config: &Td3Config,
        buffer: &ReplayBuffer,
        steps: usize,
        rng: &mut ChaCha8Rng,
    ) -> TrainStats {
        let mut stats = TrainStats::default();
        if buffer.is_empty() {
            return stats;
        }
        let (mut ws_a, mut ws_b) = (Workspace::default(), Workspace::default());
        let n_critic = nets.critic.num_params();
        let (mut g1, mut g2) = (vec![0.0; n_critic], vec![0.0; n_critic]);
        let mut g_actor = vec![0.0; nets.actor.num_params()];
        let mut batch = Batch::default();
        let mut noise = Vec::new();
        for _ in 0..steps {
            buffer.sample_into(rng, config.batch_size, &mut batch);
            noise.clear();
            noise.extend(
                (0..config.batch_size * nets.act_dim)
                    .map(|_| config.policy_noise * rng.sample::<f32, _>(StandardNormal)),
            );
            let y = td_targets(
                nets,
                config,
                &self.actor_target.0,
                [&self.critic.target[0].0, &self.critic.target[1].0],
                &batch,
                &noise,
                &mut ws_a,
            );
            let TwinCritic { online, adam, .. } = &mut self.critic;
            let ([p1, p2], [a1, a2]) = (online, adam);
            let (l1, l2) = rayon::join(
                || {
                    let l = critic_loss_and_grad(nets, &p1.0, &batch, &y, &mut ws_a, &mut g1);
                    a1.update(&mut p1.0, &g1);
                    l
                },
                || {
                    let l = critic_loss_and_grad(nets, &p2.0, &batch, &y, &mut ws_b, &mut g2);
                    a2.update(&mut p2.0, &g2);
                    l
                },
            );
            stats.critic_loss = l1 + l2;
            self.steps += 1;
            if self.steps.is_multiple_of(config.policy_delay.max(1) as u64) {
                stats.actor_loss = policy_loss_and_grad(
                    nets,
                    &self.actor.0,
                    &self.critic.online[0].0,
                    &batch.obs,
                    &mut ws_a,
                    &mut g_actor,
                );
                self.actor_adam.update(&mut self.actor.0, &g_actor);
                for k in 0..2 {
                    soft_update(
                        &mut self.critic.target[k].0,
                        &self.critic.online[k].0,
                        config.tau,
                    );
                }
                soft_update(&mut self.actor_target.0, &self.actor.0, config.tau);
            }
        }
        stats
    }
}

/// How PG variation trains each offspring.
#[derive(Clone, Copy, Debug)]
pub struct PgSettings {
    /// Adam steps per offspring (fresh optimiser state each).
    pub steps: usize,
    pub lr: f32,
    /// Minibatch size of every step.
    pub batch_size: usize,
}

/// Trains each of `parents` for `pg.steps` Adam steps (fresh state, rate `pg.lr`)
/// on `-mean Q1(s, pi(s))`, each on its own minibatches drawn with its own
/// seed. Offspring are independent, so they are spread over threads whole
/// (one thread per group of offspring, every product single-threaded):
/// the result is the same on any core count.
pub fn pg_variation(
    nets: &Nets,
    q1: &[f32],
    buffer: &ReplayBuffer,
    parents: Vec<Vec<f32>>,
    seeds: &[u64],
    pg: PgSettings,
) -> Vec<Vec<f32>> {
    use rayon::prelude::*;
    assert_eq!(parents.len(), seeds.len(), "one seed per parent");
    if buffer.is_empty() {
        return parents;
    }
    parents
        .into_par_iter()
        .zip(seeds.par_iter())
        .map_init(
            || (Workspace::default(), Batch::default()),
            |(ws, batch), (mut theta, &seed)| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut adam = Adam::new(theta.len(), pg.lr);
                let mut grads = vec![0.0; theta.len()];
                for _ in 0..pg.steps {
                    buffer.sample_into(&mut rng, pg.batch_size, batch);
                    policy_loss_and_grad(nets, &theta, q1, &batch.obs, ws, &mut grads);
                    adam.update(&mut theta, &grads);
                }
                theta
            },
        )
        .collect()
}

#[cfg(test)]
mod tests;
