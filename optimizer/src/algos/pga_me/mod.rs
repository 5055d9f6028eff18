//! PGA-ME's emitter (Nilsson & Cully 2021; spec section 3). One twin
//! critic and one greedy actor serve the whole archive; the rest of the
//! batch is MAP-Elites' Iso-LineDD.
//!
//! # What a generation does
//!
//! * ask, in batch order:
//!   1. `batch - pg - 1` Iso-LineDD offspring of uniform archive parents;
//!   2. `pg` policy-gradient offspring of uniform archive parents: each
//!      takes `pg_steps` Adam steps (fresh optimiser state) on
//!      `-mean Q1(s, pi(s))`, on minibatches of its own ([`pg_variation`]);
//!   3. the greedy actor (when `pga.greedy`).
//! * tell:
//!   1. push the generation's transitions into the replay buffer;
//!   2. `critic_steps` TD3 steps ([`Td3State::train`]), one minibatch
//!      each: the twin critic and its targets every step; on every
//!      `policy_delay`-th step (the first included) the greedy actor,
//!      through Q1 as it was before that step's critic update, and its
//!      target.
//!
//! # Deviations from QDax
//!
//! Against QDax 0.5's `PGAMEEmitter` (`qdax/core/emitters/pga_me_emitter.py`,
//! `qdax/core/emitters/qpg_emitter.py`, `qdax/core/map_elites.py`):
//!
//! * TD3 schedule. QDax 0.5 runs `critic_steps / policy_delay` iterations.
//!   Each draws `policy_delay + 1` minibatches, takes `policy_delay` critic
//!   steps with the target actor fixed, then one greedy-actor step on the
//!   last minibatch, through the updated critic. Here the schedule is QDax
//!   0.2.2's `_train_critics`, which the official CCQD code keeps.
//! * PG minibatches. QDax (0.5 and 0.2.2) gives every PG offspring the
//!   same minibatch at each step. Here each offspring draws its own, as in
//!   the official CCQD code (one key per offspring).
//! * The greedy actor starts as a random policy. QDax starts it, and its
//!   target, as the first initial policy.
//! * After the first generation, `tell` trains as after any other, as
//!   QDax 0.2.2's `MAPElites.init` does (it calls `state_update`). QDax
//!   0.5's `init` only fills the replay buffer.
//! * Batch order. QDax's `MultiEmitter` puts the PG offspring and the
//!   greedy actor before the Iso-LineDD offspring.
//! * `pga.greedy = false` (no greedy offspring) has no QDax counterpart.
//!
//! # Deviations from the official code
//!
//! The PGA-ME authors' own code was not compared. The reference is the
//! official CCQD code's PGA-ME, which the paper's results use
//! (`src/emitters/pga_me_emitter.py`): QDax 0.2.2's `QualityPGEmitter`
//! with `_train_critics` as QDax 0.2.2's and one key per PG offspring.
//! Against it, the known differences are two of those above: the greedy
//! actor's random start and the batch order.

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::algos::me::IsoLineEmitter;
use crate::algos::{registered, Algo, RunEmitter, Setup};
use crate::learn::replay::buffer::ReplayBuffer;
use crate::learn::td3::{pg_variation, PgSettings, Td3Config, Td3Nets, Td3State};
use crate::policy::{LayoutInit, MlpLayout};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::variation::parents_and_seeds;
mod config;

use crate::algos::config::{Composition, Configs};
pub use config::{validate_td3, PgaConfig};

/// What PGA-ME learns across generations (all of it is checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PgaMeState {
    pub td3: Td3State,
    pub buffer: ReplayBuffer,
}

/// PGA-ME's emitter, for MLP policies.
pub fn emitter(s: &Setup) -> Result<RunEmitter, EmitterError> {
    let layout = s.mlp(Algo::PgaMe)?;
    Ok(registered(PgaMeEmitter::new(s.config, layout, &s.device)))
}

/// What PGA-ME and the emitters built like it (QD-PG, OMG-MEGA) are made
/// of: the networks, TD3's and PG variation's settings, Iso-LineDD for the
/// rest of the batch, the batch size and the policies' layout.
pub struct Td3Base {
    pub nets: Td3Nets,
    pub td3: Td3Config,
    pub pga: PgaConfig,
    pub pg: PgSettings,
    pub iso: IsoLineEmitter,
    pub batch_size: usize,
    pub layout: MlpLayout,
}

impl Td3Base {
    pub fn new(config: &Configs<'_>, layout: &MlpLayout, device: &Device) -> Self {
        Td3Base {
            nets: Td3Nets::new(layout, &config.td3.critic_hidden).on(device.clone()),
            td3: config.td3.clone(),
            pga: config.pga.clone(),
            pg: config.pga.pg_settings(config.td3),
            iso: IsoLineEmitter::from_config(config.me),
            batch_size: config.me.batch_size,
            layout: layout.clone(),
        }
    }
}

pub struct PgaMeEmitter {
    base: Td3Base,
}

impl PgaMeEmitter {
    pub fn new(config: &Configs<'_>, layout: &MlpLayout, device: &Device) -> Self {
        PgaMeEmitter {
            base: Td3Base::new(config, layout, device),
        }
    }

    /// Offspring counts: Iso-LineDD, policy gradient, greedy.
    pub fn composition(&self) -> Composition {
        self.base.pga.composition(self.base.batch_size)
    }

    /// Trains its PG offspring as one stack on the CPU too, whose default
    /// is a task per offspring: for benches that count the ops of the path
    /// off the CPU.
    pub fn stacking_on_any_device(mut self) -> Self {
        self.base.nets = self.base.nets.stacking_on_any_device();
        self
    }
}

impl Emitter for PgaMeEmitter {
    type State = PgaMeState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> PgaMeState {
        let actor = self.base.layout.init(rng);
        PgaMeState {
            td3: Td3State::new(&self.base.nets, &self.base.td3, actor, rng),
            buffer: ReplayBuffer::new(
                self.base.pga.replay_capacity,
                self.base.layout.obs_dim(),
                self.base.layout.act_dim(),
            ),
        }
    }

    fn ask(
        &self,
        s: &mut PgaMeState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let Composition {
            iso: n_iso,
            gradient: n_pg,
            greedy: n_greedy,
        } = self.composition();
        let mut offspring = self.base.iso.offspring(archive, n_iso, rng);
        let (parents, seeds) = parents_and_seeds(archive, n_pg, rng);
        offspring.extend(pg_variation(
            &self.base.nets,
            &s.td3.critic.online[0].0,
            &s.buffer,
            parents,
            &seeds,
            self.base.pg,
        )?);
        if n_greedy == 1 {
            offspring.push(s.td3.actor.0.clone());
        }
        Ok(offspring)
    }

    fn needs_transitions(&self) -> bool {
        true
    }

    fn tell(
        &self,
        s: &mut PgaMeState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let evaluation = feedback.evaluation;
        s.buffer.push(&evaluation.transitions)?;
        // A stream of its own, seeded by one number of the generation's,
        // however many the critic's minibatches draw.
        let mut train_rng = ChaCha8Rng::seed_from_u64(rng.random());
        let stats = s.td3.train(
            &self.base.nets,
            &self.base.td3,
            &s.buffer,
            self.base.pga.critic_steps,
            &mut train_rng,
        )?;
        tracing::debug!(
            critic_loss = stats.critic_loss,
            actor_loss = stats.actor_loss,
            buffer = s.buffer.len(),
            "td3 trained"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qd::archive::{AddStatus, Elite};
    use crate::runs::config::RunConfig;
    use crate::testing::{evaluation, one_elite_archive, small_config, the_elite};

    fn config() -> RunConfig {
        let mut c = small_config("pga-me");
        c.pga.pg_offspring = 4;
        c
    }

    #[test]
    fn offspring_are_iso_then_pg_then_the_greedy_actor_which_enters_only_by_insertion() {
        let layout = MlpLayout::new(3, &[4], 2);
        let emitter = PgaMeEmitter::new(&config().algo_configs(), &layout, &Device::Cpu);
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
        let mut archive = one_elite_archive(&layout, 1, &mut rng);
        let parent = the_elite(&archive).to_vec();
        // Learn from one evaluation's transitions.
        let ev = evaluation(50, |k| vec![(k % 2) as f32]);
        let before = archive.clone();
        let feedback = crate::testing::transitions_only(&archive, &ev);
        emitter.tell(&mut state, feedback, &mut rng).unwrap();
        assert_eq!(archive, before, "tell only reads the archive");
        let off = emitter.ask(&mut state, &archive, &mut rng).unwrap();
        assert_eq!(off.len(), 10);
        let s = &state;
        assert_eq!(s.buffer.len(), 50);
        assert_eq!(off[9], s.td3.actor.0, "the greedy actor comes last");
        assert!(
            off[5..9].iter().all(|p| *p != parent),
            "PG moved every parent"
        );
        // Offered like any offspring: a worse greedy actor in an occupied cell is not added,
        // a better one is.
        let status = archive.add(vec![Elite {
            params: off[9].clone(),
            fitness: 5.0,
            descriptor: vec![0.1],
            reset_seed: None,
        }]);
        assert_eq!(status.unwrap().statuses, vec![AddStatus::NotAdded]);
        assert_eq!(archive, before);
        let status = archive.add(vec![Elite {
            params: off[9].clone(),
            fitness: 500.0,
            descriptor: vec![0.1],
            reset_seed: None,
        }]);
        assert_eq!(status.unwrap().statuses, vec![AddStatus::Improved]);
    }
}
