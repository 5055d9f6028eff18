//! DCRL-ME's emitter (Faldor et al., "Synergizing Quality-Diversity with
//! Descriptor-Conditioned Reinforcement Learning", ACM TELO 2024; it
//! extends DCG-ME, GECCO 2023). One descriptor-conditioned critic
//! `Q(s, a | d')` and actor `pi(s | d')` serve the whole archive
//! ([`crate::learn::conditioned`]); the rest of the batch is MAP-Elites'
//! Iso-LineDD.
//!
//! # What a generation does
//!
//! * ask, in batch order:
//!   1. `batch - pg - ai` Iso-LineDD offspring of uniform archive parents;
//!   2. `pg` conditioned PG offspring of uniform archive parents: each
//!      takes `dcrl.pg_steps` Adam steps (fresh state, rate `dcrl.pg_lr`)
//!      on `-mean Q1([s, d^_p], pi(s))`, `d^_p` its parent's descriptor
//!      normalised, on minibatches of its own;
//!   3. `ai` injected actors: the conditioned actor at the descriptors of
//!      uniformly drawn elites, each folded into a plain policy.
//! * tell:
//!   1. every transition of offspring `i` enters the replay buffer in the
//!      augmented MDP of its target `d^'_i` (the parent's descriptor for a
//!      PG offspring, the injection target for an injected actor, its own
//!      achieved descriptor for the rest and the first generation), with
//!      reward `max(r + reward_offset, 0) * exp(-|d^_i - d^'_i| / lengthscale)`,
//!      `d^_i` its achieved descriptor;
//!   2. with `dcrl.actor_episodes` (DCG-ME), that many episodes of the
//!      conditioned actor at the descriptors of uniformly drawn elites,
//!      which enter the buffer alike and never the archive;
//!   3. `dcrl.critic_steps` TD3 steps of the conditioned critic and actor
//!      ([`Td3State::train`], PGA-ME's schedule).
//!
//! # DCG-ME
//!
//! DCG-ME (GECCO 2023), which DCRL-ME extends, is these settings:
//! `dcrl.pg_offspring = 50`, `dcrl.ai_offspring = 0`, `dcrl.actor_episodes
//! = 25` (the authors' `dcg_me_gecco.yaml`: 128 PG offspring of 256, no
//! injection, 64 actor episodes, in proportion to the batch). Its TD3
//! step is the one used here for both.
//!
//! # Deviations from QDax
//!
//! Against QDax 0.5's `DCRLMEEmitter` (`qdax/core/emitters/dcrl_me_emitter.py`,
//! `dcrl_emitter.py`):
//!
//! * TD3 schedule: PGA-ME's here (each step one critic minibatch; every
//!   `policy_delay`-th the actor on the same minibatch through Q1 before
//!   the step's critic update), which is QDax's DCG-ME emitter before its
//!   rename to DCRL. QDax 0.5's DCRL emitter takes `policy_delay` critic
//!   steps, then an actor step on a third minibatch through the updated critic.
//! * PG minibatches: each offspring draws its own, as PGA-ME's here; QDax
//!   gives all offspring the same minibatch at each step.
//! * The shaped reward is computed when a transition enters the buffer
//!   (everything it reads is fixed by then); QDax computes it when a
//!   minibatch is drawn: the same values, up to rounding.
//! * Fitness and the archive's QD-score use the env's own rewards. QDax
//!   runs DCRL-ME on `max(r + offset, 0)` rewards (its `ClipRewardWrapper`
//!   over `OffsetRewardWrapper`); here only the critic learns those.
//! * The critic's input is `[s, d', a]`, QDax's `[s, a, d']` with its
//!   first layer's rows permuted: the same functions and initial distribution.
//! * The split is QDax's 128 / 64 / 64 of 256 in proportion to the batch
//!   (50 / 25 / 25 of the paper preset's 100); `--set me.batch_size=256
//!   --set dcrl.pg_offspring=64 --set dcrl.ai_offspring=64` is QDax's.
//! * Batch order: QDax puts the PG and injected offspring before Iso-LineDD.
//! * Only the transitions of an episode's steps enter the buffer; QDax
//!   also stores the steps its fixed-length rollouts take after an
//!   episode ended.

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::algos::config::{Composition, Configs};
use crate::algos::me::IsoLineEmitter;
use crate::algos::{registered, Algo, RunEmitter, Setup, TaskFacts};
use crate::eval::evaluator::{Envs, Evaluation};
use crate::learn::conditioned::{conditioned, fold_actor, policy_loss_at, DescriptorScale};
use crate::learn::replay::buffer::{ReplayBuffer, ReplayError};
use crate::learn::replay::transition::Transition;
use crate::learn::td3::{
    stacked_pg_variation, train_offspring, PgSettings, Td3Config, Td3Nets, Td3State,
};
use crate::nn::{Activation, Mlp};
use crate::policy::{LayoutInit, MlpLayout, PolicyLayout};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::variation::parent_elites_and_seeds;

mod config;
pub use config::DcrlConfig;

/// What DCRL-ME learns across generations (all of it is checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DcrlMeState {
    /// The conditioned twin critic and actor, with targets and optimiser states.
    pub td3: Td3State,
    /// Transitions of the augmented MDP: observations `[s, d^']`, shaped rewards.
    pub buffer: ReplayBuffer,
    /// The target of each offspring of the last ask (normalised); `None`:
    /// the offspring's own achieved descriptor.
    pub targets: Vec<Option<Vec<f32>>>,
}

/// DCRL-ME's emitter, for MLP policies.
pub fn emitter(s: &Setup) -> Result<RunEmitter, EmitterError> {
    let layout = s.mlp(Algo::DcrlMe)?;
    Ok(registered(DcrlMeEmitter::new(
        s.config, layout, s.task, &s.device,
    )))
}

pub struct DcrlMeEmitter {
    /// The conditioned networks: actor `[obs + D] -> act`, critic `[obs + D + act] -> 1`.
    nets: Td3Nets,
    /// What PG offspring train on: their own (plain) actor, the
    /// conditioned critic, and the buffer's rows `[s, d^']`.
    pg_nets: Td3Nets,
    td3: Td3Config,
    dcrl: DcrlConfig,
    pg: PgSettings,
    iso: IsoLineEmitter,
    batch_size: usize,
    layout: MlpLayout,
    actor_layout: MlpLayout,
    scale: DescriptorScale,
    reward_offset: f64,
}

impl DcrlMeEmitter {
    pub fn new(
        config: &Configs<'_>,
        layout: &MlpLayout,
        task: &TaskFacts,
        device: &Device,
    ) -> Self {
        let (obs, act, d) = (layout.obs_dim(), layout.act_dim(), task.desc_dim());
        let hidden = &layout.sizes[1..layout.sizes.len() - 1];
        let actor_layout = MlpLayout::new(obs + d, hidden, act);
        let nets = Td3Nets::new(&actor_layout, &config.td3.critic_hidden).on(device.clone());
        let pg_nets = Td3Nets {
            actor: Mlp::new(layout.sizes.clone(), Activation::Tanh, Activation::Tanh),
            ..nets.clone()
        };
        let dcrl = config.dcrl.clone();
        DcrlMeEmitter {
            td3: Td3Config {
                batch_size: dcrl.batch_size,
                ..config.td3.clone()
            },
            pg: PgSettings {
                steps: dcrl.pg_steps,
                lr: dcrl.pg_lr,
                batch_size: dcrl.batch_size,
            },
            iso: IsoLineEmitter::from_config(config.me),
            batch_size: config.me.batch_size,
            layout: layout.clone(),
            actor_layout,
            scale: DescriptorScale {
                low: task.desc_low.clone(),
                high: task.desc_high.clone(),
            },
            reward_offset: task.reward_offset,
            nets,
            pg_nets,
            dcrl,
        }
    }

    /// Offspring counts: Iso-LineDD, conditioned PG, actor injection.
    pub fn composition(&self) -> Composition {
        self.dcrl.composition(self.batch_size)
    }

    /// DCG-ME's active transitions: `dcrl.actor_episodes` episodes of the
    /// conditioned actor at the descriptors of uniformly drawn elites (from
    /// fresh reset seeds, whatever `eval.reset`), each transition in the
    /// augmented MDP of its episode's target.
    fn actor_episodes(
        &self,
        s: &DcrlMeState,
        archive: &Archive,
        envs: &mut dyn Envs,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Transition>, EmitterError> {
        let goals: Vec<Vec<f32>> = archive
            .sample(rng, self.dcrl.actor_episodes)
            .into_iter()
            .map(|e| self.scale.normalise(&e.descriptor))
            .collect();
        if goals.is_empty() {
            return Ok(Vec::new()); // an empty archive: no targets yet
        }
        let policies: Vec<Vec<f32>> = goals
            .iter()
            .map(|g| fold_actor(&self.actor_layout.sizes, &s.td3.actor.0, g))
            .collect();
        let seeds = crate::qd::seeds::reset_seeds(rng, policies.len());
        let refs: Vec<&[f32]> = policies.iter().map(|p| p.as_slice()).collect();
        let layout = PolicyLayout::Mlp(self.layout.clone());
        let ev = envs.rollouts(&layout, &refs, &seeds)?;
        let targets: Vec<Option<Vec<f32>>> = goals.into_iter().map(Some).collect();
        self.conditioned_transitions(&ev, &targets, "actor episode")
    }

    /// `ev`'s transitions in the augmented MDP: those of episode `i` at
    /// target `targets[i]` (`None`: its own achieved descriptor), with
    /// their shaped rewards. `what` names an episode in errors.
    fn conditioned_transitions(
        &self,
        ev: &Evaluation,
        targets: &[Option<Vec<f32>>],
        what: &str,
    ) -> Result<Vec<Transition>, EmitterError> {
        if ev.transition_envs.len() != ev.transitions.len() {
            return Err(EmitterError::Transitions(format!(
                "{} transitions, but {} name their {what}",
                ev.transitions.len(),
                ev.transition_envs.len()
            )));
        }
        let achieved: Vec<Vec<f32>> = ev
            .descriptors
            .iter()
            .map(|d| self.scale.normalise(d))
            .collect();
        let mut augmented = Vec::with_capacity(ev.transitions.len());
        for (t, &i) in ev.transitions.iter().zip(&ev.transition_envs) {
            let (Some(own), Some(target)) = (achieved.get(i), targets.get(i)) else {
                return Err(EmitterError::Transitions(format!(
                    "a transition of {what} {i}, of {} evaluated",
                    achieved.len().min(targets.len())
                )));
            };
            let goal = target.as_deref().unwrap_or(own);
            let t = conditioned(t, own, goal, self.reward_offset, self.dcrl.lengthscale)
                .ok_or(EmitterError::Replay(ReplayError::Frames))?;
            augmented.push(t);
        }
        Ok(augmented)
    }

    /// Each of `parents` trained on `-mean Q1([s, goal], pi(s))` at its
    /// goal (normalised), Q1 (`q1`, flat) frozen, each on minibatches of
    /// its own seed: one task each on the CPU, one stack elsewhere.
    fn conditioned_pg(
        &self,
        q1: &[f32],
        buffer: &ReplayBuffer,
        parents: Vec<Vec<f32>>,
        seeds: &[u64],
        goals: &[Vec<f32>],
    ) -> candle_core::Result<Vec<Vec<f32>>> {
        let nets = &self.pg_nets;
        let critic = nets.frozen_critic(q1)?;
        if nets.stacked {
            let (pg, goals) = (self.pg, Some(goals));
            return stacked_pg_variation(nets, &critic, buffer, parents, seeds, pg, goals);
        }
        let (obs_dim, rows) = (self.layout.obs_dim(), self.pg.batch_size);
        // Each goal on every row of a minibatch.
        let goals = goals
            .iter()
            .map(|g| Tensor::from_vec(g.repeat(rows), (rows, g.len()), &nets.device))
            .collect::<candle_core::Result<Vec<Tensor>>>()?;
        train_offspring(
            nets,
            buffer,
            parents,
            seeds,
            self.pg,
            |k, _| goals[k].clone(),
            |goal, actor, net, rows| {
                // The buffer's rows are `[s, d^']`; the offspring sees `s`.
                let s = rows.narrow(1, 0, obs_dim)?.contiguous()?;
                actor.step(&policy_loss_at(net, &critic, &s, goal)?.backward()?)
            },
        )
    }
}

impl Emitter for DcrlMeEmitter {
    type State = DcrlMeState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> DcrlMeState {
        let actor = self.actor_layout.init(rng);
        DcrlMeState {
            td3: Td3State::new(&self.nets, &self.td3, actor, rng),
            buffer: ReplayBuffer::new(
                self.dcrl.replay_capacity,
                self.nets.obs_dim,
                self.nets.act_dim,
            ),
            targets: Vec::new(),
        }
    }

    /// Random policies, each its own target.
    fn initial(
        &self,
        s: &mut DcrlMeState,
        layout: &PolicyLayout,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        s.targets = vec![None; n];
        Ok((0..n).map(|_| layout.init(rng)).collect())
    }

    fn ask(
        &self,
        s: &mut DcrlMeState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let Composition {
            iso: n_iso,
            gradient: n_pg,
            greedy: n_ai,
        } = self.composition();
        let mut offspring = self.iso.offspring(archive, n_iso, rng);
        let mut targets = vec![None; offspring.len()];
        let (parents, seeds) = parent_elites_and_seeds(archive, n_pg, rng);
        let goals: Vec<Vec<f32>> = parents
            .iter()
            .map(|e| self.scale.normalise(&e.descriptor))
            .collect();
        let params = parents.iter().map(|e| e.params.clone()).collect();
        offspring.extend(self.conditioned_pg(
            &s.td3.critic.online[0].0,
            &s.buffer,
            params,
            &seeds,
            &goals,
        )?);
        targets.extend(goals.into_iter().map(Some));
        for e in archive.sample(rng, n_ai) {
            let goal = self.scale.normalise(&e.descriptor);
            offspring.push(fold_actor(&self.actor_layout.sizes, &s.td3.actor.0, &goal));
            targets.push(Some(goal));
        }
        s.targets = targets;
        Ok(offspring)
    }

    fn needs_transitions(&self) -> bool {
        true
    }

    fn tell(
        &self,
        s: &mut DcrlMeState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let ev = feedback.evaluation;
        // Everything is checked and run before anything is learned or forgotten.
        let targets = &s.targets;
        if targets.len() != ev.descriptors.len() {
            return Err(EmitterError::Untold {
                got: ev.descriptors.len(),
                want: targets.len(),
            });
        }
        let mut augmented = self.conditioned_transitions(ev, targets, "offspring")?;
        // A stream of its own, so the critic's minibatches do not depend on
        // how many numbers the actor's episodes draw.
        let mut train_rng = ChaCha8Rng::seed_from_u64(rng.random());
        if self.dcrl.actor_episodes > 0 {
            augmented.extend(self.actor_episodes(s, feedback.archive, feedback.envs, rng)?);
        }
        s.buffer.push(&augmented)?;
        s.targets.clear();
        let stats = s.td3.train(
            &self.nets,
            &self.td3,
            &s.buffer,
            self.dcrl.critic_steps,
            &mut train_rng,
        )?;
        tracing::debug!(
            critic_loss = stats.critic_loss,
            actor_loss = stats.actor_loss,
            buffer = s.buffer.len(),
            "conditioned td3 trained"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests;
