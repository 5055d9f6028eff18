//! Soft actor-critic (Haarnoja et al. 2018) as QDax's PBT-SAC trains its
//! agents (`baselines/sac_pbt.py`, `losses/sac_loss.py`): a squashed
//! Gaussian actor, twin critics with soft targets, and the temperature
//! tuned towards a target entropy.
//!
//! Networks: the actor is the run's policy MLP with its last layer doubled
//! ([`crate::policy::stochastic`]: mean and pre-std, `std = softplus + 1e-3`, actions
//! `tanh`-squashed); the critics are TD3's (`td3::Td3Nets::critic`). QDax's
//! actor has ReLU hidden layers; ours has the run's tanh ones, so that the
//! archived policy `tanh(mean)` is the protocol's MLP like every other
//! method's.
//!
//! One update, every loss from the state before it (as QDax):
//! * temperature: `L(log a) = mean(a * sg(-log pi(a~|s) - H))`, `H = -A/2`;
//! * critics: `y = scale r + (1 - done) g (min Q'(s', a') - a log pi(a'|s'))`,
//!   `L = 0.5 mean over both critics ((Q(s, a) - y)^2 (1 - truncation))`,
//!   targets Polyak-averaged with `td3.tau` after the step;
//! * actor: `L = mean(a log pi(a~|s) - min(Q1, Q2)(s, a~))`;
//!
//! each with its own noise draw. Shapes: rows are minibatch entries,
//! `dist [batch, 2A]`, `noise [batch, A]`, per-row scalars `[batch, 1]`.

use candle_core::{Device, Module, Result, Tensor, D};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::learn::replay::buffer::{Batch, ReplayBuffer};
use crate::learn::td3::{q_value, regression_loss, LiveTwin, MiniBatch, Td3Nets, TwinCritic};
use crate::nn::{Activation, Adam, Mlp, MlpNet, Param, Trainable};
use crate::policy::stochastic::{actor_layout, policy_of};
use crate::policy::MlpLayout;

/// The floor of the actor's std (brax's `NormalTanhDistribution`).
pub const MIN_STD: f32 = 1e-3;
/// The initial temperature (QDax's `alpha_init`).
pub const ALPHA_INIT: f32 = 1.0;

/// An agent's hyperparameters: what PBT resamples, uniformly in QDax's
/// ranges (`PBTSacTrainingState.resample_hyperparams`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hyper {
    pub discount: f32,
    pub policy_lr: f32,
    pub critic_lr: f32,
    pub alpha_lr: f32,
    pub reward_scale: f32,
}

impl Hyper {
    /// Discount U(0.9, 1), the three rates U(3e-5, 3e-3), reward scale U(0.1, 10).
    pub fn sample(rng: &mut impl Rng) -> Self {
        Hyper {
            discount: rng.random_range(0.9..1.0),
            policy_lr: rng.random_range(3e-5..3e-3),
            critic_lr: rng.random_range(3e-5..3e-3),
            alpha_lr: rng.random_range(3e-5..3e-3),
            reward_scale: rng.random_range(0.1..10.0),
        }
    }
}

/// An agent but its replay buffer: what the archive keeps of it. Optimiser
/// states and target critics are not kept: every training call starts them
/// afresh, as PBT-ME does each generation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Genome {
    /// `[actor_layout(layout).num_params()]`.
    pub actor: Param,
    pub critic: [Param; 2],
    pub log_alpha: f32,
    pub hyper: Hyper,
}

impl Genome {
    /// The evolvable parameters back to back: actor, both critics, log alpha
    /// (what Iso-LineDD varies in PBT-ME, as QDax's `sac_pbt_variation_fn`).
    pub fn flat(&self) -> Vec<f32> {
        let mut v = self.actor.0.clone();
        v.extend_from_slice(&self.critic[0].0);
        v.extend_from_slice(&self.critic[1].0);
        v.push(self.log_alpha);
        v
    }

    /// This genome with its evolvable parameters replaced by `flat` (as
    /// [`Genome::flat`] lays them out); the hyperparameters stay.
    pub fn with_flat(&self, flat: &[f32]) -> Genome {
        let (a, c) = (self.actor.0.len(), self.critic[0].0.len());
        assert_eq!(flat.len(), a + 2 * c + 1, "a genome's length");
        Genome {
            actor: Param(flat[..a].to_vec()),
            critic: [
                Param(flat[a..a + c].to_vec()),
                Param(flat[a + c..a + 2 * c].to_vec()),
            ],
            log_alpha: flat[a + 2 * c],
            hyper: self.hyper,
        }
    }
}

/// The networks of a run's agents.
#[derive(Clone, Debug)]
pub struct SacNets {
    /// Critics, shapes and device (TD3's).
    pub td3: Td3Nets,
    /// `obs -> ... -> Dense(2A)`, linear output.
    pub actor: Mlp,
    pub layout: MlpLayout,
}

impl SacNets {
    pub fn new(layout: &MlpLayout, critic_hidden: &[usize], device: &Device) -> Self {
        SacNets {
            td3: Td3Nets::new(layout, critic_hidden).on(device.clone()),
            actor: Mlp::new(
                actor_layout(layout).sizes,
                Activation::Tanh,
                Activation::Linear,
            ),
            layout: layout.clone(),
        }
    }

    /// A fresh agent: LeCun-uniform actor and critics, temperature
    /// [`ALPHA_INIT`], sampled hyperparameters.
    pub fn random_genome(&self, rng: &mut impl Rng) -> Genome {
        Genome {
            actor: Param(self.actor.init(rng)),
            critic: [
                Param(self.td3.critic.init(rng)),
                Param(self.td3.critic.init(rng)),
            ],
            log_alpha: ALPHA_INIT.ln(),
            hyper: Hyper::sample(rng),
        }
    }

    /// The agent's deterministic policy `tanh(mean)`, in the run's layout.
    pub fn policy(&self, g: &Genome) -> Vec<f32> {
        policy_of(&self.layout, &g.actor.0)
    }

    pub fn act_dim(&self) -> usize {
        self.td3.act_dim
    }

    /// `N(0, 1)` noise for `[rows, A]`, row-major.
    pub fn noise_values(&self, rows: usize, rng: &mut impl Rng) -> Vec<f32> {
        (0..rows * self.act_dim())
            .map(|_| rng.sample(StandardNormal))
            .collect()
    }
}

/// `softplus(x) = relu(x) + ln(1 + e^-|x|)`, without overflow.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    let abs = (x.relu()? + x.neg()?.relu()?)?;
    x.relu()? + (abs.neg()?.exp()? + 1.0)?.log()?
}

/// The squashed Gaussian's reparameterised sample from `dist [batch, 2A]`
/// (mean, pre-std; or `[members, batch, 2A]`, a stack's) and `noise [batch,
/// A]` (as `dist`): the action `tanh(u)`, `u = mean
/// + std * noise`, and `log pi(action | s)` `[batch, 1]`, the Gaussian's
///   log-density at `u` less the squashing's log-Jacobian
///   `2 (ln 2 - u - softplus(-2u))`. `(u - mean) / std` is the noise itself,
///   so the density's quadratic term is written with it (equal in value and
///   gradient to QDax's form).
pub fn squashed_sample(dist: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
    let a = noise.dim(D::Minus1)?;
    let (mean, pre_std) = (dist.narrow(D::Minus1, 0, a)?, dist.narrow(D::Minus1, a, a)?);
    let std = (softplus(&pre_std)? + MIN_STD as f64)?;
    let u = (mean + (&std * noise)?)?;
    let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
    let log_normal = ((noise.sqr()? * -0.5)? - std.log()?)?.affine(1.0, -half_log_2pi)?;
    let log_det = ((u.neg()? + std::f64::consts::LN_2)? - softplus(&u.affine(-2.0, 0.0)?)?)?
        .affine(2.0, 0.0)?;
    let log_prob = (log_normal - log_det)?.sum_keepdim(D::Minus1)?;
    Ok((u.tanh()?, log_prob))
}

/// The mean over a minibatch's rows `[rows, 1]`, or for a stack's
/// `[n, rows, 1]` the sum of its members' means: the same ops as
/// `mean_all` (a sum, then a scale by 1 / rows).
pub fn row_mean(x: &Tensor) -> Result<Tensor> {
    let rows = x.dim(D::Minus2)?;
    x.sum_all()? / rows as f64
}

/// A hyperparameter of the agents: one agent's, or a stack's `[n, 1, 1]`
/// (each agent's own, against its rows).
#[derive(Clone, Copy, Debug)]
pub enum PerAgent<'a> {
    One(f32),
    Each(&'a Tensor),
}

impl PerAgent<'_> {
    fn times(self, x: &Tensor) -> Result<Tensor> {
        match self {
            PerAgent::One(v) => x.affine(v as f64, 0.0),
            PerAgent::Each(t) => x.broadcast_mul(t),
        }
    }
}

/// `L(log a) = mean(exp(log a) * sg(-log pi - target_entropy))`;
/// `log_alpha [1]` (a stack's `[n, 1, 1]`: the members' losses summed).
pub fn alpha_loss(log_alpha: &Tensor, log_prob: &Tensor, target_entropy: f32) -> Result<Tensor> {
    let weight = log_prob
        .neg()?
        .affine(1.0, -target_entropy as f64)?
        .detach();
    row_mean(&weight.broadcast_mul(&log_alpha.exp()?)?)
}

/// The soft TD target `y = scale r + (1 - done) discount (next_min_q - alpha
/// next_log_prob)` `[batch, 1]` (a stack's `[n, batch, 1]`), without
/// gradient; `alpha [1]` (`[n, 1, 1]`).
pub fn soft_targets(
    discount: PerAgent<'_>,
    reward_scale: PerAgent<'_>,
    alpha: &Tensor,
    batch: &MiniBatch,
    next_min_q: &Tensor,
    next_log_prob: &Tensor,
) -> Result<Tensor> {
    let next_v = (next_min_q - next_log_prob.broadcast_mul(alpha)?)?;
    let future = discount.times(&(&batch.not_done * next_v)?)?;
    Ok((reward_scale.times(&batch.rewards)? + future)?.detach())
}

/// One critic's share of QDax's twin loss `0.5 mean over [batch, 2]`:
/// `0.25 mean((Q(s, a) - y)^2 (1 - truncation))`.
pub fn critic_loss(critic: &MlpNet, batch: &MiniBatch, targets: &Tensor) -> Result<Tensor> {
    regression_loss(&critic.forward(&batch.obs_actions()?)?, batch, targets)? * 0.25
}

/// `L = mean(alpha log pi(a~|s) - min(Q1, Q2)(s, a~))` for `dist = actor(s)`;
/// `alpha [1]`, without gradient.
pub fn actor_loss(
    dist: &Tensor,
    noise: &Tensor,
    critics: [&MlpNet; 2],
    obs: &Tensor,
    alpha: &Tensor,
) -> Result<Tensor> {
    let (action, log_prob) = squashed_sample(dist, noise)?;
    let q = q_value(critics[0], obs, &action)?.minimum(&q_value(critics[1], obs, &action)?)?;
    actor_objective(&log_prob, alpha, &q)
}

/// The actor's loss from its sample's `log_prob` and the critics' minimum
/// `min_q` there (a stack's: the members' losses summed).
pub fn actor_objective(log_prob: &Tensor, alpha: &Tensor, min_q: &Tensor) -> Result<Tensor> {
    row_mean(&(log_prob.broadcast_mul(alpha)? - min_q)?)
}

/// One update's draws from `rng`, in `train`'s order: the minibatch (into
/// `batch`), then the temperature's, the critics' and the actor's noise
/// `[rows, A]` each.
pub fn draw_update(
    nets: &SacNets,
    buffer: &ReplayBuffer,
    rows: usize,
    rng: &mut impl Rng,
    batch: &mut Batch,
) -> [Vec<f32>; 3] {
    buffer.sample_into(rng, rows, batch);
    [
        nets.noise_values(rows, rng),
        nets.noise_values(rows, rng),
        nets.noise_values(rows, rng),
    ]
}

/// What one agent's training shares with every other.
#[derive(Clone, Copy, Debug)]
pub struct SacSettings {
    pub batch_size: usize,
    pub tau: f32,
    /// `-A / 2` in QDax.
    pub target_entropy: f32,
}

/// The last update's losses and temperature, for logs and tests.
#[derive(Clone, Copy, Debug, Default)]
pub struct SacStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
    pub alpha_loss: f32,
    pub alpha: f32,
}

/// `steps` SAC updates of `genome` on minibatches of `buffer` (nothing when
/// it is empty), with fresh Adam states at the genome's rates and target
/// critics equal to the critics at the start. `rng` draws, per update, the
/// minibatch and then the temperature's, the critics' and the actor's noise.
pub fn train(
    nets: &SacNets,
    settings: &SacSettings,
    genome: &mut Genome,
    buffer: &ReplayBuffer,
    steps: usize,
    rng: &mut impl Rng,
) -> Result<SacStats> {
    let mut stats = SacStats::default();
    if buffer.is_empty() || steps == 0 {
        return Ok(stats);
    }
    let (dev, h) = (&nets.td3.device, genome.hyper);
    let n_critic = genome.critic[0].0.len();
    let mut twin = LiveTwin::load(
        &nets.td3,
        &TwinCritic {
            online: genome.critic.clone(),
            target: genome.critic.clone(),
            adam: [
                Adam::new(n_critic, h.critic_lr),
                Adam::new(n_critic, h.critic_lr),
            ],
        },
    )?;
    let critic = &nets.td3.critic;
    let online: [MlpNet; 2] = [
        critic.build(&twin.online[0].params.trainable())?,
        critic.build(&twin.online[1].params.trainable())?,
    ];
    let frozen: [MlpNet; 2] = [
        critic.build(&twin.online[0].params.frozen())?,
        critic.build(&twin.online[1].params.frozen())?,
    ];
    let shapes = nets.actor.shapes();
    let actor_adam = Adam::new(genome.actor.0.len(), h.policy_lr);
    let mut actor = Trainable::load(&shapes, &genome.actor.0, &actor_adam, dev)?;
    let actor_net = nets.actor.build(&actor.params.trainable())?;
    let actor_frozen = nets.actor.build(&actor.params.frozen())?;
    let alpha_shapes = vec![("log_alpha".to_string(), vec![1])];
    let mut log_alpha = Trainable::load(
        &alpha_shapes,
        &[genome.log_alpha],
        &Adam::new(1, h.alpha_lr),
        dev,
    )?;
    let mut batch = Batch::default();
    // The last update's losses and temperature, read once the updates are
    // done (a read is a wait for the device).
    let mut last = None;
    for _ in 0..steps {
        let [n0, n1, n2] = draw_update(nets, buffer, settings.batch_size, rng, &mut batch)
            .map(|v| nets.td3.rows(&v, nets.act_dim()));
        let noise = [n0?, n1?, n2?];
        let mb = MiniBatch::new(&nets.td3, &batch)?;
        let la = log_alpha.params.vars()[0].as_tensor().clone();
        let alpha = la.exp()?.detach();
        // Every gradient from the state before the update.
        let (_, log_prob) = squashed_sample(&actor_frozen.forward(&mb.obs)?, &noise[0])?;
        let l_alpha = alpha_loss(&la, &log_prob, settings.target_entropy)?;
        let g_alpha = l_alpha.backward()?;
        let next_dist = actor_frozen.forward(&mb.next_obs)?;
        let (next_a, next_log_prob) = squashed_sample(&next_dist, &noise[1])?;
        let next_min_q = twin.target_min(&mb.next_obs, &next_a)?;
        let y = soft_targets(
            PerAgent::One(h.discount),
            PerAgent::One(h.reward_scale),
            &alpha,
            &mb,
            &next_min_q,
            &next_log_prob,
        )?;
        let l_critic = [
            critic_loss(&online[0], &mb, &y)?,
            critic_loss(&online[1], &mb, &y)?,
        ];
        let g_critic = [l_critic[0].backward()?, l_critic[1].backward()?];
        let dist = actor_net.forward(&mb.obs)?;
        let l_actor = actor_loss(&dist, &noise[2], [&frozen[0], &frozen[1]], &mb.obs, &alpha)?;
        let g_actor = l_actor.backward()?;
        log_alpha.step(&g_alpha)?;
        twin.online[0].step(&g_critic[0])?;
        twin.online[1].step(&g_critic[1])?;
        twin.soft_update(settings.tau)?;
        actor.step(&g_actor)?;
        last = Some([&l_critic[0], &l_critic[1], &l_actor, &l_alpha, &alpha].map(Tensor::detach));
    }
    if let Some([c1, c2, actor, alpha_loss, alpha]) = last {
        stats = SacStats {
            critic_loss: c1.to_scalar::<f32>()? + c2.to_scalar::<f32>()?,
            actor_loss: actor.to_scalar::<f32>()?,
            alpha_loss: alpha_loss.to_scalar::<f32>()?,
            alpha: alpha.to_vec1::<f32>()?[0],
        };
    }
    genome.critic = [Param(twin.online[0].flat()?), Param(twin.online[1].flat()?)];
    genome.actor = Param(actor.flat()?);
    genome.log_alpha = log_alpha.flat()?[0];
    Ok(stats)
}

pub mod stacked;

#[cfg(test)]
mod tests;
