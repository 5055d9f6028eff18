//! DQN-ME's emitter: the paper's Atari baseline, PGA-ME with double DQN in
//! place of TD3 ([`crate::learn::dqn`]), as the official CCQD code's
//! `DQNMEEmitter`. Policies act greedily (the argmax of their Q-values) in
//! evaluation and collection alike: as in the official code, there is no
//! epsilon.
//!
//! # What a generation does
//!
//! * ask, in batch order:
//!   1. `batch - dqn - 1` Iso-LineDD offspring of uniform archive parents;
//!   2. `dqn` DQN offspring of uniform archive parents: each takes
//!      `mutation_steps` double-DQN updates of the parent as a Q-network
//!      (fresh Adam, a target network of its own, hard-copied every
//!      `target_period` updates, its own minibatches);
//!   3. the greedy network (when `dqn.greedy`).
//! * tell:
//!   1. push the generation's transitions (their frames packed);
//!   2. `greedy_steps` double-DQN updates of the greedy network, whether
//!      or not it is offered.
//!
//! # Deviations from QDax
//!
//! None to list: QDax 0.5 has no DQN-ME and no DQN emitter (none under
//! `qdax/core/emitters/`). The Iso-LineDD part is QDax's
//! `isoline_variation`, as in MAP-Elites ([`crate::algos::me`]).
//!
//! # Deviations from the official code
//!
//! Against `src/emitters/dqn_emitter.py` and `make_dqn_loss_fn`
//! (`src/neuroevolution/losses.py`) of the official CCQD code. As there:
//! the loss, a key per DQN offspring, the target copies (the greedy
//! network's after its 1st, 11th, ... update, an offspring's after its
//! 10th, 20th, ...) and the Pong counts (`DqnConfig`'s defaults). The
//! differences:
//!
//! * The greedy network starts random, as PGA-ME's greedy actor. The
//!   official code starts it as the first initial policy.
//! * The buffer keeps the valid steps of every offspring's episode. The
//!   official code's fixed 2000-step scans also keep steps after an
//!   episode ended, from the vector env's automatic resets.
//! * Without `dqn.greedy` the greedy network still trains here, unoffered.
//!   The official `using_greedy` gates its training too.
//! * Batch order. The official `MultiEmitter` puts the DQN offspring and
//!   the greedy network before the Iso-LineDD offspring.

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::algos::me::IsoLineEmitter;
use crate::algos::{registered, RunEmitter, Setup};
use crate::learn::dqn::{dqn_variation, DqnLearner, Mutation};
use crate::learn::replay::frames::FrameReplay;
use crate::nn::conv::Conv;
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::variation::parents_and_seeds;
mod config;

use crate::algos::config::{Composition, Configs};
pub use config::DqnConfig;

/// What DQN-ME learns across generations (all of it is checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DqnMeState {
    pub greedy: DqnLearner,
    pub buffer: FrameReplay,
}

/// DQN-ME's emitter: conv Q-networks on image tasks, and nothing else.
pub fn emitter(s: &Setup) -> Result<RunEmitter, EmitterError> {
    let conv = s.conv().ok_or_else(|| {
        EmitterError::Layout(format!(
            "dqn-me trains conv Q-networks on image tasks with discrete actions; this run's policy is {}",
            s.layout.describe()
        ))
    })??;
    Ok(registered(DqnMeEmitter::new(s.config, conv, &s.device)))
}

pub struct DqnMeEmitter {
    conv: Conv,
    device: Device,
    dqn: DqnConfig,
    iso: IsoLineEmitter,
    batch_size: usize,
}

impl DqnMeEmitter {
    pub fn new(config: &Configs<'_>, conv: Conv, device: &Device) -> Self {
        DqnMeEmitter {
            conv,
            device: device.clone(),
            dqn: config.dqn.clone(),
            iso: IsoLineEmitter::from_config(&config.me),
            batch_size: config.me.batch_size,
        }
    }

    /// Offspring counts: (Iso-LineDD, DQN, greedy).
    pub fn composition(&self) -> Composition {
        self.dqn.composition(self.batch_size)
    }
}

impl Emitter for DqnMeEmitter {
    type State = DqnMeState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> DqnMeState {
        DqnMeState {
            greedy: DqnLearner::new(self.conv.init(rng), self.dqn.greedy_lr, 0),
            buffer: FrameReplay::new(
                self.dqn.replay_capacity,
                self.conv.layout.obs_dim(),
                self.conv.layout.outputs,
            ),
        }
    }

    fn ask(
        &self,
        s: &mut DqnMeState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let Composition {
            iso: n_iso,
            gradient: n_dqn,
            greedy: n_greedy,
        } = self.composition();
        let mut offspring = self.iso.offspring(archive, n_iso, rng);
        let (parents, seeds) = parents_and_seeds(archive, n_dqn, rng);
        offspring.extend(dqn_variation(
            &self.conv,
            &self.device,
            &s.buffer,
            parents,
            &seeds,
            Mutation {
                steps: self.dqn.mutation_steps,
                lr: self.dqn.mutation_lr,
            },
            self.dqn.settings(),
        )?);
        if n_greedy == 1 {
            offspring.push(s.greedy.online.0.clone());
        }
        Ok(offspring)
    }

    fn needs_transitions(&self) -> bool {
        true
    }

    fn tell(
        &self,
        s: &mut DqnMeState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        s.buffer.push(&feedback.evaluation.transitions)?;
        // A stream of its own, so the minibatches do not depend on how many
        // numbers ask drew.
        let mut train_rng = ChaCha8Rng::seed_from_u64(rng.random());
        let loss = s.greedy.train(
            &self.conv,
            &self.device,
            &s.buffer,
            self.dqn.greedy_steps,
            self.dqn.settings(),
            &mut train_rng,
        )?;
        tracing::debug!(
            loss,
            buffer = s.buffer.len(),
            packed_mb = s.buffer.packed_bytes() as f64 / 1e6,
            "greedy network trained"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests;
