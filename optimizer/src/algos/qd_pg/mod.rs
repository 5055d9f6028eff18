//! QD-PG's emitter (Pierrot et al. 2022, as QDax's `QDPGEmitter`: a
//! quality PG, a diversity PG and a GA emitter side by side). Everything
//! but the novelty reward is PGA-ME's pieces: the same TD3 training, PG
//! variation and Iso-LineDD.
//!
//! # What a generation does
//!
//! * ask, in batch order (QDax's):
//!   1. `quality - 1` policy-gradient offspring of uniform archive parents
//!      through the fitness critic's Q1, then its greedy actor;
//!   2. `diversity - 1` through the novelty critic's Q1, then its greedy
//!      actor (without `qdpg.greedy`: `quality` and `diversity` PG
//!      offspring, no greedy actors);
//!   3. Iso-LineDD for the rest of the batch.
//! * tell:
//!   1. the generation's transitions enter the one replay buffer, their
//!      state descriptors the novelty archive (before any training, as
//!      QDax);
//!   2. `critic_steps` TD3 steps of the fitness critic and its greedy
//!      actor on the rewards ([`Td3State::train`]);
//!   3. as many of the novelty critic and its greedy actor on the novelty
//!      of each sampled transition's state descriptor, computed against
//!      the novelty archive when the minibatch is drawn
//!      ([`Td3State::train_relabelled`]).
//!
//! # Deviations from QDax
//!
//! Against QDax 0.5 (`qdax/core/emitters/qdpg_emitter.py`,
//! `dpg_emitter.py`, `qpg_emitter.py`, `qdax/core/containers/archive.py`):
//!
//! * The TD3 schedule and the PG minibatches are PGA-ME's, with the same
//!   deviations ([`crate::algos::pga_me`]): QDax 0.2.2's step order, and a
//!   minibatch stream per PG offspring.
//! * Both greedy actors start as random policies. QDax starts both as the
//!   first initial policy.
//! * After the first generation, `tell` trains as after any other (QDax
//!   0.2.2's `MAPElites.init`); QDax 0.5's `init` only fills the buffers
//!   and the novelty archive.
//! * While the novelty archive holds fewer than `k` points, the novelty
//!   averages over those held; QDax's empty rows make it huge or infinite.
//!   The archive's candidates also come in another order. Both are in
//!   [`crate::qd::novelty`].
//! * QDax keeps a replay buffer per emitter, each fed every transition;
//!   here one buffer serves both critics. They hold the same.
//! * `qdpg.greedy = false` has no QDax counterpart.
//!
//! # Deviations from the official code
//!
//! The QD-PG authors' own code was not compared. The reference is the
//! official CCQD code's QD-PG (`src/emitters/qdpg_emitter.py`). Its
//! `QDPGEmitter` is built as QDax's, on that code's `QualityPGEmitter`
//! (PGA-ME's, with one key per PG offspring) and a `DiversityPGEmitter`
//! over it. That one rewrites the rewards of each drawn minibatch with
//! their novelty (`_transform_transitions`) and fills the novelty archive
//! before training, as here. Its counts are
//! `round(100 * 0.34)` quality and `round(100 * 0.33)` diversity offspring
//! (`src/main.py`), as `qdpg.*` defaults. It uses QDax 0.2.2's novelty
//! archive, which scores as QDax 0.5's. Against it, the known differences
//! are the greedy actors' start and the novelty archive's two points,
//! above.

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::algos::{registered, Algo, RunEmitter, Setup};
use crate::learn::replay::buffer::{Batch, ReplayBuffer};
use crate::learn::td3::{pg_variation, Td3State};
use crate::policy::{LayoutInit, MlpLayout};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::novelty::NoveltyArchive;
use crate::qd::variation::parents_and_seeds;
mod config;

use crate::algos::config::Configs;
use crate::algos::pga_me::Td3Base;
pub use config::QdPgConfig;

/// What QD-PG learns across generations (all of it is checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QdPgState {
    /// The fitness critic and its greedy actor.
    pub quality: Td3State,
    /// The novelty critic and its greedy actor.
    pub diversity: Td3State,
    /// One buffer for both: QDax gives each emitter every transition, so
    /// its two buffers always hold the same.
    pub buffer: ReplayBuffer,
    pub novelty: NoveltyArchive,
}

/// QD-PG's emitter, for MLP policies.
pub fn emitter(s: &Setup) -> Result<RunEmitter, EmitterError> {
    let layout = s.mlp(Algo::QdPg)?;
    Ok(registered(QdPgEmitter::new(
        s.config,
        layout,
        s.desc_dim(),
        &s.device,
    )))
}

pub struct QdPgEmitter {
    base: Td3Base,
    qdpg: QdPgConfig,
    desc_dim: usize,
}

impl QdPgEmitter {
    pub fn new(config: &Configs<'_>, layout: &MlpLayout, desc_dim: usize, device: &Device) -> Self {
        QdPgEmitter {
            base: Td3Base::new(config, layout, device),
            qdpg: config.qdpg.clone(),
            desc_dim,
        }
    }

    /// Offspring counts: (quality PG, quality greedy, diversity PG,
    /// diversity greedy, Iso-LineDD).
    pub fn composition(&self) -> (usize, usize, usize, usize, usize) {
        let greedy = self.qdpg.greedy as usize;
        let (q, d) = (self.qdpg.quality_offspring, self.qdpg.diversity_offspring);
        let iso = self.base.batch_size.saturating_sub(q + d);
        (q - greedy, greedy, d - greedy, greedy, iso)
    }

    /// `n` PG offspring of uniform archive parents through `critic`'s Q1.
    fn pg_offspring(
        &self,
        critic: &Td3State,
        buffer: &ReplayBuffer,
        archive: &Archive,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let (parents, seeds) = parents_and_seeds(archive, n, rng);
        Ok(pg_variation(
            &self.base.nets,
            &critic.critic.online[0].0,
            buffer,
            parents,
            &seeds,
            self.base.pg,
        )?)
    }
}

/// Writes the novelty of each minibatch row's state descriptor over its reward.
pub fn novelty_rewards(novelty: &NoveltyArchive, batch: &mut Batch) {
    batch.rewards = novelty.novelties(&batch.state_descs);
}

impl Emitter for QdPgEmitter {
    type State = QdPgState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> QdPgState {
        let (q_actor, d_actor) = (self.base.layout.init(rng), self.base.layout.init(rng));
        let q = &self.qdpg;
        QdPgState {
            quality: Td3State::new(&self.base.nets, &self.base.td3, q_actor, rng),
            diversity: Td3State::new(&self.base.nets, &self.base.td3, d_actor, rng),
            buffer: ReplayBuffer::with_state_descs(
                self.base.pga.replay_capacity,
                self.base.layout.obs_dim(),
                self.base.layout.act_dim(),
                self.desc_dim,
            ),
            novelty: NoveltyArchive::new(
                self.desc_dim,
                q.state_archive_size,
                q.state_threshold,
                q.novelty_k,
                q.novelty_scale,
            ),
        }
    }

    fn ask(
        &self,
        s: &mut QdPgState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let (n_q, q_greedy, n_d, d_greedy, n_iso) = self.composition();
        let mut offspring = self.pg_offspring(&s.quality, &s.buffer, archive, n_q, rng)?;
        if q_greedy == 1 {
            offspring.push(s.quality.actor.0.clone());
        }
        offspring.extend(self.pg_offspring(&s.diversity, &s.buffer, archive, n_d, rng)?);
        if d_greedy == 1 {
            offspring.push(s.diversity.actor.0.clone());
        }
        offspring.extend(self.base.iso.offspring(archive, n_iso, rng));
        Ok(offspring)
    }

    fn needs_transitions(&self) -> bool {
        true
    }

    fn tell(
        &self,
        s: &mut QdPgState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let transitions = &feedback.evaluation.transitions;
        // The buffer checks every transition's widths before anything is
        // stored; the novelty archive takes the same descriptors after it.
        s.buffer.push(transitions)?;
        let descs: Vec<f32> = transitions
            .iter()
            .flat_map(|t| t.state_desc.iter().copied())
            .collect();
        let entered = s.novelty.insert(&descs);
        // Streams of their own, each seeded by one number of the
        // generation's, however many the critics' minibatches draw.
        let mut quality_rng = ChaCha8Rng::seed_from_u64(rng.random());
        let mut diversity_rng = ChaCha8Rng::seed_from_u64(rng.random());
        let steps = self.base.pga.critic_steps;
        let quality = s.quality.train(
            &self.base.nets,
            &self.base.td3,
            &s.buffer,
            steps,
            &mut quality_rng,
        )?;
        let novelty = &s.novelty;
        let diversity = s.diversity.train_relabelled(
            &self.base.nets,
            &self.base.td3,
            &s.buffer,
            steps,
            &mut diversity_rng,
            |b| novelty_rewards(novelty, b),
        )?;
        tracing::debug!(
            quality_critic_loss = quality.critic_loss,
            diversity_critic_loss = diversity.critic_loss,
            states = s.novelty.len(),
            entered,
            buffer = s.buffer.len(),
            "qd-pg trained"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runs::config::RunConfig;
    use crate::testing::{evaluation, one_elite_archive, small_config, the_elite};

    fn config() -> RunConfig {
        let mut c = small_config("qd-pg");
        c.me.batch_size = 12;
        c.qdpg.quality_offspring = 4;
        c.qdpg.diversity_offspring = 3;
        c
    }

    /// Feet contact of one foot: 0 and 1 in turn.
    fn contact(k: usize) -> Vec<f32> {
        vec![(k % 2) as f32]
    }

    #[test]
    fn offspring_are_quality_pg_then_diversity_pg_each_with_its_greedy_actor_then_iso() {
        let layout = MlpLayout::new(3, &[4], 2);
        let emitter = QdPgEmitter::new(&config().algo_configs(), &layout, 1, &Device::Cpu);
        assert_eq!(emitter.composition(), (3, 1, 2, 1, 5));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut state = emitter.init_state(&mut rng);
        let archive = one_elite_archive(&layout, 1, &mut rng);
        let ev = evaluation(40, contact);
        let feedback = crate::testing::transitions_only(&archive, &ev);
        emitter.tell(&mut state, feedback, &mut rng).unwrap();
        let off = emitter.ask(&mut state, &archive, &mut rng).unwrap();
        assert_eq!(off.len(), 12);
        let s = &state;
        assert_eq!(
            off[3], s.quality.actor.0,
            "the quality greedy actor closes its part"
        );
        assert_eq!(
            off[6], s.diversity.actor.0,
            "the diversity greedy actor closes its part"
        );
        let parent = the_elite(&archive);
        assert!(
            off[..3].iter().chain(&off[4..6]).all(|p| p != parent),
            "PG moved every parent"
        );
        // The two feet-contact states entered the novelty archive; both
        // critics trained on the one buffer.
        assert_eq!(s.novelty.len(), 2);
        assert_eq!(s.buffer.len(), 40);
        assert_eq!((s.quality.steps, s.diversity.steps), (4, 4));
        // Without greedy actors all of each part is PG.
        let mut c = config();
        c.qdpg.greedy = false;
        assert_eq!(
            QdPgEmitter::new(&c.algo_configs(), &layout, 1, &Device::Cpu).composition(),
            (4, 0, 3, 0, 5)
        );
    }

    #[test]
    fn the_novelty_critic_learns_novelty_not_fitness() {
        let layout = MlpLayout::new(3, &[4], 2);
        let emitter = QdPgEmitter::new(&config().algo_configs(), &layout, 1, &Device::Cpu);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut state = emitter.init_state(&mut rng);
        let s = &mut state;
        s.buffer.push(&evaluation(40, contact).transitions).unwrap();
        s.novelty.insert(&[0.0, 1.0, 3.0]);
        let mut batch = Batch::default();
        s.buffer.sample_into(&mut rng, 32, &mut batch);
        assert!(batch.rewards.iter().all(|&r| r == 1.0));
        novelty_rewards(&s.novelty, &mut batch);
        // k = 5 over the 3 points held: from 0, (0 + 1 + 9) / 3; from 1, (1 + 0 + 4) / 3.
        for (r, d) in batch.rewards.iter().zip(&batch.state_descs) {
            let want = if *d == 0.0 { 10.0 / 3.0 } else { 5.0 / 3.0 };
            assert!((r - want).abs() < 1e-6, "{r} for state {d}");
        }
        // The same training with and without relabelling ends elsewhere.
        let (mut a, mut b) = (s.diversity.clone(), s.diversity.clone());
        let novelty = s.novelty.clone();
        let train = |t: &mut Td3State, relabel: bool| {
            let mut r = ChaCha8Rng::seed_from_u64(9);
            t.train_relabelled(
                &emitter.base.nets,
                &emitter.base.td3,
                &s.buffer,
                3,
                &mut r,
                |b| {
                    if relabel {
                        novelty_rewards(&novelty, b)
                    }
                },
            )
            .unwrap();
        };
        train(&mut a, true);
        train(&mut b, false);
        assert_ne!(a.critic.online, b.critic.online);
        let mut plain = s.diversity.clone();
        plain
            .train(
                &emitter.base.nets,
                &emitter.base.td3,
                &s.buffer,
                3,
                &mut ChaCha8Rng::seed_from_u64(9),
            )
            .unwrap();
        assert_eq!(plain, b, "no relabelling is plain TD3");
    }

    /// A resumed run continues exactly: the novelty archive (its points,
    /// their order and the FIFO slot) and both critics survive a checkpoint.
    #[test]
    fn a_checkpointed_state_continues_as_the_uninterrupted_one() {
        let layout = MlpLayout::new(3, &[4], 2);
        let mut c = config();
        c.qdpg.state_archive_size = 30;
        c.qdpg.state_threshold = 0.01;
        let emitter = QdPgEmitter::new(&c.algo_configs(), &layout, 2, &Device::Cpu);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let archive = one_elite_archive(&layout, 1, &mut rng);
        // Continuous 2-D state descriptors: the archive fills and wraps.
        let ev = |g: usize| {
            let mut ev = evaluation(40, contact);
            for (k, t) in ev.transitions.iter_mut().enumerate() {
                let x = (k * 7 + g * 13) as f32 * 0.37;
                t.state_desc = vec![x.sin(), x.cos()];
            }
            ev
        };
        let tell = |s: &mut QdPgState, g: usize, seed: u64| {
            let ev = ev(g);
            let feedback = crate::testing::transitions_only(&archive, &ev);
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            emitter.tell(s, feedback, &mut r).unwrap();
        };
        let mut whole = emitter.init_state(&mut rng);
        tell(&mut whole, 0, 10);
        let bytes = rmp_serde::to_vec_named(&whole).unwrap();
        let mut resumed: QdPgState = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(resumed, whole);
        tell(&mut whole, 1, 11);
        tell(&mut resumed, 1, 11);
        assert_eq!(resumed, whole);
        let s = &whole;
        assert_eq!(s.novelty.len(), 30, "the archive filled and wrapped");
    }

    #[test]
    fn transitions_without_state_descriptors_are_refused_before_anything_is_learned() {
        let layout = MlpLayout::new(3, &[4], 2);
        let emitter = QdPgEmitter::new(&config().algo_configs(), &layout, 1, &Device::Cpu);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut state = emitter.init_state(&mut rng);
        let before = state.clone();
        let archive = one_elite_archive(&layout, 1, &mut rng);
        let mut ev = evaluation(10, contact);
        ev.transitions[7].state_desc.clear();
        let feedback = crate::testing::transitions_only(&archive, &ev);
        let e = emitter.tell(&mut state, feedback, &mut rng).unwrap_err();
        assert!(e.to_string().contains("state-descriptor"), "{e}");
        assert_eq!(state, before);
    }
}
