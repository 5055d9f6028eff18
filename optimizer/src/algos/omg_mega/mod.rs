//! OMG-MEGA's emitter (Fontaine & Nikolaidis 2021) as the paper runs it:
//! the gradients of fitness and of each descriptor dimension come from TD3
//! critics instead of the simulator (the official code's
//! `omg_mega_rl_emitter`). Objective 0 is fitness, objective `1 + j`
//! descriptor dimension `j`.
//!
//! # What a generation does
//!
//! * ask, in batch order:
//!   1. Iso-LineDD for `batch - offspring`;
//!   2. `offspring - 1` gradient-arborescence offspring of uniform archive
//!      parents (`offspring` without `omg.greedy`). Each draws its
//!      [`coefficients`] `c` once, then takes `pg_steps` Adam steps (fresh
//!      state, rate `pga.pg_lr`) along `sum_i c_i g_i / rms(g_i)`, `g_i`
//!      the gradient of `-mean Q1_i(s, pi(s))` on its own minibatch;
//!   3. the greedy actor (when `omg.greedy`).
//! * tell:
//!   1. the transitions enter the replay buffer;
//!   2. `critic_steps` TD3 steps, one minibatch each, of every objective's
//!      twin critic: fitness on the rewards, dimension `j` on feature `j`
//!      of the state descriptor (the per-step part of the descriptor).
//!      Each has its own target noise; all value the one greedy actor;
//!   3. on every `policy_delay`-th step (the first included), the greedy
//!      actor moves along a combination with fresh coefficients, through
//!      the critics as they were before the step's update.
//!
//! # Deviations from QDax
//!
//! QDax 0.5's `OMGMEGAEmitter` (`qdax/core/emitters/omg_mega_emitter.py`)
//! is the original, differentiable form. The scoring function returns the
//! gradients of fitness and descriptors (`extra_scores["gradients"]`),
//! kept in a second repertoire. Every offspring of the batch is one step
//! from its parent, `x + sum_i c_i g_i`, with each `g_i` divided by its
//! L2 norm, `c ~ N(0, sigma_g I)` and `c_0 = |c_0|`. It has no critics,
//! no Adam steps, no Iso-LineDD and no greedy actor. This emitter is the
//! official CCQD code's RL form instead (below). Its TD3 steps keep QDax
//! 0.2.2's order and its offspring their own minibatches, as PGA-ME's
//! ([`crate::algos::pga_me`]).
//!
//! # Deviations from the official code
//!
//! The reference is the official CCQD code's `OMGMEGARLEmitter`
//! (`src/emitters/omg_mega_rl_emitter.py`, `src/env.py`). As there: the
//! coefficients (`_get_grad_dir`), the RMS over all parameters
//! (`_reduce_gradients`), a key per offspring, and the greedy actor's
//! step through the critics before their update, on fresh coefficients.
//! The differences:
//!
//! * The descriptor critic. The official code learns the descriptor with
//!   one single critic of `d` outputs on a reward that is the episode's
//!   descriptor at its last step (discount 1). Here each dimension has a
//!   twin critic (the TD3 piece the fitness critic is) on the per-step
//!   features, the terms the descriptor averages, discounted by
//!   `td3.discount` as the fitness critic's rewards: `Q_j` values the
//!   discounted sum of feature `j` to come, which rises with the
//!   descriptor without waiting for the episode's end.
//! * A zero gradient stays zero here. The official code divides by its
//!   RMS unguarded.
//! * The greedy actor starts as a random policy; the official code starts
//!   it as the first initial policy (QDax 0.2.2's `QualityPGEmitter.init`).
//! * Batch order. The official `MultiEmitter` puts the arborescence
//!   offspring and the greedy actor before the Iso-LineDD offspring.

use candle_core::backprop::GradStore;
use candle_core::{Device, Module, Result, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::algos::{registered, Algo, RunEmitter, Setup};
use crate::learn::replay::buffer::{Batch, ReplayBuffer};
use crate::learn::td3::{
    q_value, td_targets, train_offspring, LiveTwin, MiniBatch, NoiseDraws, TwinCritic,
};
use crate::nn::{Adam, MlpNet, Param, ParamSet, Trainable};
use crate::policy::{LayoutInit, MlpLayout};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::variation::parents_and_seeds;
mod config;
mod stacked;

use crate::algos::config::{Composition, Configs};
use crate::algos::pga_me::Td3Base;
pub use config::OmgMegaConfig;

/// What OMG-MEGA learns across generations (all of it is checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OmgMegaState {
    /// One twin critic per objective: fitness, then each descriptor dimension.
    pub critics: Vec<TwinCritic>,
    pub actor: Param,
    pub actor_target: Param,
    pub actor_adam: Adam,
    /// TD3 steps taken so far (drives the policy delay).
    pub steps: u64,
    pub buffer: ReplayBuffer,
}

/// OMG-MEGA's weights of the `n` objectives' normalised gradients: as
/// QDax's, `c ~ N(0, I)` with the fitness weight `|c_0|` (never against
/// fitness); as the official code, scaled to unit length (Adam makes the
/// scale moot, but not the direction).
pub fn coefficients(n: usize, rng: &mut impl Rng) -> Vec<f32> {
    let mut c: Vec<f32> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
    c[0] = c[0].abs();
    let norm = c
        .iter()
        .map(|x| x * x)
        .sum::<f32>()
        .sqrt()
        .max(f32::MIN_POSITIVE);
    c.iter_mut().for_each(|x| *x /= norm);
    c
}

/// One Adam step of `actor` (built as `net`) along `sum_i c_i g_i / rms(g_i)`,
/// `g_i` the gradient of `-mean Q_i(s, actor(s))` for the critics `q1s`.
/// A zero gradient stays zero (no division by its zero RMS).
pub fn arborescence_step(
    actor: &mut Trainable,
    net: &MlpNet,
    q1s: &[MlpNet],
    obs: &Tensor,
    c: &[f32],
) -> Result<()> {
    let grads = arborescence_grads(net, q1s, obs)?;
    step_along(actor, &grads, c)
}

/// Each objective's gradient of `-mean Q_i(s, actor(s))` (one actor forward pass).
fn arborescence_grads(net: &MlpNet, q1s: &[MlpNet], obs: &Tensor) -> Result<Vec<GradStore>> {
    let actions = net.forward(obs)?;
    q1s.iter()
        .map(|q| q_value(q, obs, &actions)?.mean_all()?.neg()?.backward())
        .collect()
}

fn step_along(actor: &mut Trainable, grads: &[GradStore], c: &[f32]) -> Result<()> {
    let weighted: Vec<(f32, &GradStore)> = c.iter().copied().zip(grads).collect();
    actor.step_normalised(&weighted)
}

/// Descriptor dimension `j` of each row's state descriptor: its critic's rewards.
fn descriptor_rewards(batch: &Batch, desc_dim: usize, j: usize) -> Vec<f32> {
    batch.state_descs.chunks(desc_dim).map(|d| d[j]).collect()
}

/// OMG-MEGA's emitter, for MLP policies.
pub fn emitter(s: &Setup) -> std::result::Result<RunEmitter, EmitterError> {
    let layout = s.mlp(Algo::OmgMega)?;
    Ok(registered(OmgMegaEmitter::new(
        s.config,
        layout,
        s.desc_dim(),
        &s.device,
    )))
}

pub struct OmgMegaEmitter {
    base: Td3Base,
    omg: OmgMegaConfig,
    desc_dim: usize,
}

impl OmgMegaEmitter {
    pub fn new(config: &Configs<'_>, layout: &MlpLayout, desc_dim: usize, device: &Device) -> Self {
        OmgMegaEmitter {
            base: Td3Base::new(config, layout, device),
            omg: config.omg.clone(),
            desc_dim,
        }
    }

    /// Offspring counts: (Iso-LineDD, gradient arborescence, greedy).
    pub fn composition(&self) -> Composition {
        self.omg.composition(self.base.batch_size)
    }

    /// Each parent after `pg.steps` arborescence steps along coefficients
    /// of its own (drawn first from its seed, then its minibatches). On
    /// the CPU each is its own task; elsewhere they train as one stack
    /// (`stacked.rs`).
    fn arborescence(
        &self,
        critics: &[TwinCritic],
        buffer: &ReplayBuffer,
        parents: Vec<Vec<f32>>,
        seeds: &[u64],
    ) -> Result<Vec<Vec<f32>>> {
        let q1s = critics
            .iter()
            .map(|c| self.base.nets.frozen_critic(&c.online[0].0))
            .collect::<Result<Vec<_>>>()?;
        if self.base.nets.stacked {
            return self.stacked_arborescence(&q1s, buffer, parents, seeds);
        }
        train_offspring(
            &self.base.nets,
            buffer,
            parents,
            seeds,
            self.base.pg,
            |_, rng| coefficients(q1s.len(), rng),
            |c, actor, net, obs| arborescence_step(actor, net, &q1s, obs, c),
        )
    }

    /// One TD3 step's draws, in the order both training paths take them:
    /// the minibatch (into `batch`), the `m` critics' target noises (`[m,
    /// batch, A]`, critic `i`'s row `i`), and on the greedy actor's steps
    /// (every `policy_delay`-th, counted in `s.steps`) its coefficients.
    fn draw_step(
        &self,
        s: &mut OmgMegaState,
        m: usize,
        batch: &mut Batch,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor, Option<Vec<f32>>)> {
        let (nets, config) = (&self.base.nets, &self.base.td3);
        s.buffer.sample_into(rng, config.batch_size, batch);
        let mut noises = NoiseDraws::new(config.batch_size, nets.act_dim);
        for _ in 0..m {
            noises.draw(config, rng);
        }
        let noises = noises.upload(&nets.device)?;
        let actor_step = s.steps.is_multiple_of(config.policy_delay.max(1) as u64);
        s.steps += 1;
        Ok((noises, actor_step.then(|| coefficients(m, rng))))
    }

    /// `steps` TD3 steps of every objective's critic and the greedy actor
    /// (off the CPU with the critics as one stack: `stacked.rs`).
    fn train(&self, s: &mut OmgMegaState, steps: usize, rng: &mut ChaCha8Rng) -> Result<()> {
        if s.buffer.is_empty() {
            return Ok(());
        }
        if self.base.nets.stacked {
            return self.stacked_train(s, steps, rng);
        }
        let (nets, config, d) = (&self.base.nets, &self.base.td3, self.desc_dim);
        let dev = &nets.device;
        let shapes = nets.actor.shapes();
        let mut twins = s
            .critics
            .iter()
            .map(|c| LiveTwin::load(nets, c))
            .collect::<Result<Vec<_>>>()?;
        let mut actor = Trainable::load(&shapes, &s.actor.0, &s.actor_adam, dev)?;
        let actor_target = ParamSet::from_flat(&shapes, &s.actor_target.0, dev)?;
        let target_actor_net = nets.actor.build(&actor_target.frozen())?;
        let actor_net = nets.actor.build(&actor.params.trainable())?;
        let mut batch = Batch::default();
        for _ in 0..steps {
            let (noises, coeffs) = self.draw_step(s, twins.len(), &mut batch, rng)?;
            let noises = (0..twins.len())
                .map(|i| noises.get(i))
                .collect::<Result<Vec<_>>>()?;
            let mb = MiniBatch::new(nets, &batch)?;
            let next_actions = target_actor_net.forward(&mb.next_obs)?;
            // The actor's gradients go through the critics before they move.
            let actor_grads = match &coeffs {
                Some(_) => {
                    let q1s: Vec<MlpNet> = twins.iter().map(|t| t.q1.clone()).collect();
                    Some(arborescence_grads(&actor_net, &q1s, &mb.obs)?)
                }
                None => None,
            };
            let batches = (0..twins.len())
                .map(|i| match i {
                    0 => Ok(mb.clone()),
                    i => Ok(mb.with_rewards(nets.rows(&descriptor_rewards(&batch, d, i - 1), 1)?)),
                })
                .collect::<Result<Vec<_>>>()?;
            twins
                .par_iter_mut()
                .zip(batches.par_iter().zip(noises.par_iter()))
                .try_for_each(|(twin, (b, noise))| -> Result<()> {
                    let y = td_targets(config, &next_actions, twin, b, noise)?;
                    twin.regress(b, &y)?;
                    twin.soft_update(config.tau)
                })?;
            if let (Some(grads), Some(c)) = (actor_grads, coeffs) {
                step_along(&mut actor, &grads, &c)?;
                actor_target.soft_update(&actor.params, config.tau)?;
            }
        }
        for (twin, c) in twins.iter().zip(&mut s.critics) {
            twin.store(c)?;
        }
        actor.store(&mut s.actor.0, &mut s.actor_adam)?;
        s.actor_target.0 = actor_target.to_flat()?;
        Ok(())
    }
}

impl Emitter for OmgMegaEmitter {
    type State = OmgMegaState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> OmgMegaState {
        let actor = self.base.layout.init(rng);
        let n = actor.len();
        OmgMegaState {
            critics: (0..1 + self.desc_dim)
                .map(|_| TwinCritic::new(&self.base.nets, self.base.td3.critic_lr, rng))
                .collect(),
            actor_target: Param(actor.clone()),
            actor: Param(actor),
            actor_adam: Adam::new(n, self.base.td3.greedy_lr),
            steps: 0,
            buffer: ReplayBuffer::with_state_descs(
                self.base.pga.replay_capacity,
                self.base.layout.obs_dim(),
                self.base.layout.act_dim(),
                self.desc_dim,
            ),
        }
    }

    fn ask(
        &self,
        s: &mut OmgMegaState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> std::result::Result<Vec<Vec<f32>>, EmitterError> {
        let Composition {
            iso: n_iso,
            gradient: n_grad,
            greedy: n_greedy,
        } = self.composition();
        let mut offspring = self.base.iso.offspring(archive, n_iso, rng);
        let (parents, seeds) = parents_and_seeds(archive, n_grad, rng);
        offspring.extend(self.arborescence(&s.critics, &s.buffer, parents, &seeds)?);
        if n_greedy == 1 {
            offspring.push(s.actor.0.clone());
        }
        Ok(offspring)
    }

    fn needs_transitions(&self) -> bool {
        true
    }

    fn tell(
        &self,
        s: &mut OmgMegaState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> std::result::Result<(), EmitterError> {
        s.buffer.push(&feedback.evaluation.transitions)?;
        // A stream of its own, seeded by one number of the generation's,
        // however many the critics' minibatches draw.
        let mut train_rng = ChaCha8Rng::seed_from_u64(rng.random());
        self.train(s, self.base.pga.critic_steps, &mut train_rng)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
