//! CCQD on conv Q-networks (image tasks: the paper's Atari experiment), as
//! the official code's `CCDQNMEEmitter`: the conv policy cut after layer
//! `ccqd.split` into a representation (shared by many elites) and a
//! decision part, coevolved, with double DQN in place of TD3 and PeVFAs.
//! Each representation's losses involve only its own networks, so on the
//! CPU the representations train side by side, one per thread; elsewhere
//! they train as stacks (`stacked.rs`), the same math.
//!
//! # What a generation does
//!
//! * ask, in batch order:
//!   1. Iso-LineDD offspring of full stored policies, each associated with
//!      its first parent's representation;
//!   2. `ccqd.pg_offspring` DQN offspring: an archive decision part paired
//!      with a representation, which stays frozen and is its own target;
//!      `ccqd.pg_steps` updates at `dqn.mutation_lr`, fresh Adam, a target
//!      decision part of its own;
//!   3. the greedy policies `(rep_i, G_i)` (when `ccqd.greedy`).
//! * tell:
//!   1. written cells take their offspring's representation;
//!   2. transitions (frames packed) go to the replay buffer;
//!   3. survivor selection, if `ccqd.survivor_check`;
//!   4. `ccqd.train_steps` steps, each on one minibatch. Per
//!      representation `i`, its greedy decision part `G_i` and the
//!      representation itself learn from the double-DQN loss of
//!      `(rep_i, G_i)`. The representation also learns from the loss of
//!      `ccqd.pevfa_cells` archive decision parts (frozen) paired with
//!      representations, the losses summed (the official
//!      `decision_factor` 1). Targets `(rep_i', G_i')` are hard copies
//!      every `dqn.target_period` steps, counted over the run from 0. An
//!      archive part's target is itself on the target representation.
//!      Without `ccqd.greedy` nothing trains.
//!
//! # Deviations from QDax
//!
//! None to list: QDax 0.5 has neither CCQD nor a DQN emitter (none under
//! `qdax/core/emitters/`). The reference is the official code, below.
//!
//! # Deviations from the official code
//!
//! Against `src/emitters/ccdqn_emitter.py` of the official CCQD code. As
//! there: the losses and target copies above, a key per DQN offspring,
//! and no training without `ccqd.greedy` (its `using_greedy` gates the
//! whole training loop). The differences:
//!
//! * The archive term is the paper's. Read as written, the official code's
//!   adds nothing to the representations' gradients: it builds each
//!   sampled policy from the archived genotype whole, whose own stored
//!   representation replaces the trained one. Here the sampled decision
//!   parts act on the trained representation.
//! * The official CCDQN keeps no associations and has no survivor
//!   selection; every pairing there is uniformly random. Here cells keep
//!   associations, as CCQD's, for survivor selection (off in the `atari`
//!   preset) and fixed pairing; random pairing draws uniformly, as there.
//! * Batch order. The official `MultiEmitter` puts the DQN offspring and
//!   the greedy policies before the Iso-LineDD offspring.

use candle_core::{Device, Module, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{iso_offspring, record_associations, reps};
use crate::algos::ccqd::{CcqdConfig, Pairing};
use crate::algos::config::{Composition, Configs};
use crate::algos::dqn_me::DqnConfig;
use crate::learn::dqn::DqnSettings;
use crate::learn::replay::buffer::Batch;
use crate::learn::replay::frames::FrameReplay;
use crate::learn::td3::MiniBatch;
use crate::nn::conv::{Conv, ConvNet};
use crate::nn::{constants, Adam, Param, ParamSet, Shapes, Trainable};
use crate::policy::PolicyLayout;
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};

/// What one representation carries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConvRepUnit {
    pub rep: Param,
    pub rep_target: Param,
    pub rep_adam: Adam,
    pub greedy: Param,
    pub greedy_target: Param,
    pub greedy_adam: Adam,
}

/// CCQD's state on conv policies (all of it checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CcqdConvState {
    pub units: Vec<ConvRepUnit>,
    pub buffer: FrameReplay,
    /// The representation each archive cell is associated with.
    pub assoc: Vec<Option<u32>>,
    /// Associations of the offspring last proposed, in order.
    pub pending: Vec<u32>,
    pub train_steps: u64,
}

/// The conv policy cut after layer `k`.
struct ConvSplit {
    conv: Conv,
    k: usize,
    rep_len: usize,
    rep_shapes: Shapes,
    dec_shapes: Shapes,
}

impl ConvSplit {
    fn new(conv: Conv, k: usize) -> Result<Self, String> {
        let layers = conv.num_layers();
        if k == 0 || k >= layers {
            return Err(format!(
                "ccqd.split = {k}: the conv policy has {layers} layers; the representation takes 1 to {} of them",
                layers - 1
            ));
        }
        let shapes = conv.shapes();
        Ok(ConvSplit {
            rep_len: conv.params_before(k),
            rep_shapes: shapes[..2 * k].to_vec(),
            dec_shapes: shapes[2 * k..].to_vec(),
            conv,
            k,
        })
    }

    fn rep(&self, vb: &candle_nn::VarBuilder) -> candle_core::Result<ConvNet> {
        self.conv.build_layers(vb, 0..self.k)
    }

    fn dec(&self, vb: &candle_nn::VarBuilder) -> candle_core::Result<ConvNet> {
        self.conv.build_layers(vb, self.k..self.conv.num_layers())
    }

    fn frozen_rep(&self, flat: &[f32], dev: &Device) -> candle_core::Result<ConvNet> {
        self.rep(&constants(&self.rep_shapes, flat, dev)?)
    }

    fn frozen_dec(&self, flat: &[f32], dev: &Device) -> candle_core::Result<ConvNet> {
        self.dec(&constants(&self.dec_shapes, flat, dev)?)
    }

    fn join(&self, rep: &[f32], dec: &[f32]) -> Vec<f32> {
        [rep, dec].concat()
    }
}

pub struct CcqdConvEmitter {
    cfg: CcqdConfig,
    dqn: DqnConfig,
    batch_size: usize,
    sigmas: (f32, f32),
    split: ConvSplit,
    device: Device,
    /// Train on stacked networks (`stacked.rs`): off the CPU, or in tests
    /// that compare the two paths.
    stacked: bool,
}

/// A representation's features of a minibatch: of its observations (with
/// gradient when the representation trains), of its next observations
/// (no gradient), and of the next observations by its target.
struct Features {
    obs: Tensor,
    next: Tensor,
    next_target: Tensor,
}

impl CcqdConvEmitter {
    /// Fails when `ccqd.split` does not fit the conv policy.
    pub fn new(config: &Configs<'_>, conv: Conv, device: &Device) -> Result<Self, EmitterError> {
        Ok(CcqdConvEmitter {
            cfg: config.ccqd.clone(),
            dqn: config.dqn.clone(),
            batch_size: config.me.batch_size,
            sigmas: (config.me.iso_sigma, config.me.line_sigma),
            split: ConvSplit::new(conv, config.ccqd.split).map_err(EmitterError::Layout)?,
            device: device.clone(),
            stacked: !device.is_cpu(),
        })
    }

    /// Offspring counts: (Iso-LineDD, DQN, greedy).
    pub fn composition(&self) -> Composition {
        self.cfg.composition(self.batch_size)
    }

    fn pair(&self, assoc: Option<u32>, rng: &mut impl Rng) -> usize {
        match (self.cfg.pairing, assoc) {
            (Pairing::Fixed, Some(a)) => a as usize,
            _ => rng.random_range(0..self.cfg.n_reps),
        }
    }

    fn settings(&self) -> DqnSettings {
        self.dqn.settings()
    }

    fn minibatch(
        &self,
        buffer: &FrameReplay,
        batch: &mut Batch,
        rng: &mut ChaCha8Rng,
    ) -> Result<MiniBatch, EmitterError> {
        buffer.sample_into(rng, self.dqn.batch_size, batch)?;
        Ok(MiniBatch::of(batch, buffer.obs_dim, 1, &self.device)?)
    }

    /// A decision part trained for `ccqd.pg_steps` updates on a frozen
    /// representation (its own target representation too).
    fn mutate(
        &self,
        split: &ConvSplit,
        rep: &[f32],
        dec: &[f32],
        buffer: &FrameReplay,
        seed: u64,
    ) -> Result<Vec<f32>, EmitterError> {
        let dev = &self.device;
        let s = self.settings();
        let rep_net = split.frozen_rep(rep, dev)?;
        let adam = Adam::new(dec.len(), self.dqn.mutation_lr);
        let mut online = Trainable::load(&split.dec_shapes, dec, &adam, dev)?;
        let net = split.dec(&online.params.trainable())?;
        let mut target = split.frozen_dec(dec, dev)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut batch = Batch::default();
        // Counted from 1: a copy after updates period, 2 period, ... (as DqnLearner's offspring).
        for update in 1..=self.cfg.pg_steps as u64 {
            let mb = self.minibatch(buffer, &mut batch, &mut rng)?;
            let (f, fnext) = (rep_net.forward(&mb.obs)?, rep_net.forward(&mb.next_obs)?);
            let y = s
                .rule
                .targets_of(&net.forward(&fnext)?, &target.forward(&fnext)?, &mb)?;
            let loss = s.rule.loss_of(&net.forward(&f)?, &mb, &y)?;
            online.step(&loss.backward()?)?;
            if update.is_multiple_of(s.target_period) {
                target = split.dec(&online.params.copy()?.frozen())?;
            }
        }
        Ok(online.flat()?)
    }
}

impl Emitter for CcqdConvEmitter {
    type State = CcqdConvState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> CcqdConvState {
        let split = &self.split;
        let lr = self.dqn.greedy_lr;
        let units = (0..self.cfg.n_reps)
            .map(|_| {
                let full = split.conv.init(rng);
                let (rep, greedy) = full.split_at(split.rep_len);
                ConvRepUnit {
                    rep: Param(rep.to_vec()),
                    rep_target: Param(rep.to_vec()),
                    rep_adam: Adam::new(rep.len(), lr),
                    greedy: Param(greedy.to_vec()),
                    greedy_target: Param(greedy.to_vec()),
                    greedy_adam: Adam::new(greedy.len(), lr),
                }
            })
            .collect();
        let layout = &split.conv.layout;
        CcqdConvState {
            units,
            buffer: FrameReplay::new(self.cfg.replay_capacity, layout.obs_dim(), layout.outputs),
            assoc: Vec::new(),
            pending: Vec::new(),
            train_steps: 0,
        }
    }

    /// As CCQD's: `n_reps` representations, each used by a block of the `n`
    /// random decision parts; greedy part `i` starts as the first of its block.
    fn initial(
        &self,
        s: &mut CcqdConvState,
        _layout: &PolicyLayout,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let split = &self.split;
        let per = n.div_ceil(self.cfg.n_reps).max(1);
        let mut out = Vec::with_capacity(n);
        s.pending.clear();
        for k in 0..n {
            let i = (k / per).min(self.cfg.n_reps - 1);
            let dec = split.conv.init(rng).split_off(split.rep_len);
            if k % per == 0 {
                s.units[i].greedy = Param(dec.clone());
                s.units[i].greedy_target = Param(dec.clone());
            }
            out.push(split.join(&s.units[i].rep.0, &dec));
            s.pending.push(i as u32);
        }
        Ok(out)
    }

    fn ask(
        &self,
        s: &mut CcqdConvState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let split = &self.split;
        let filled: Vec<(usize, &[f32])> = archive
            .elites()
            .map(|(c, e)| (c, e.params.as_slice()))
            .collect();
        if filled.is_empty() {
            return Err(EmitterError::Layout("ask on an empty archive".into()));
        }
        s.assoc.resize(archive.num_slots(), None);
        let Composition {
            iso: n_iso,
            gradient: n_dqn,
            greedy: n_greedy,
        } = self.composition();
        let (mut offspring, mut assoc) =
            iso_offspring(&filled, &s.assoc, n_iso, self.cfg.n_reps, self.sigmas, rng);
        // DQN on decision parts, each paired with a (frozen) representation.
        let jobs: Vec<(usize, usize, u64)> = (0..n_dqn)
            .map(|_| {
                let a = rng.random_range(0..filled.len());
                let r = self.pair(s.assoc[filled[a].0], rng);
                (a, r, rng.random::<u64>())
            })
            .collect();
        let dec_of = |a: usize| filled[a].1.split_at(split.rep_len).1;
        let trained = match self.stacked && !s.buffer.is_empty() {
            true => {
                let stacked: Vec<(&[f32], usize, u64)> = jobs
                    .iter()
                    .map(|&(a, r, seed)| (dec_of(a), r, seed))
                    .collect();
                let decs = self.stacked_mutations(&s.units, &stacked, &s.buffer)?;
                jobs.iter()
                    .zip(decs)
                    .map(|(&(_, r, _), dec)| split.join(&s.units[r].rep.0, &dec))
                    .collect()
            }
            false => jobs
                .par_iter()
                .map(|&(a, r, seed)| {
                    let rep = &s.units[r].rep.0;
                    let dec = match s.buffer.is_empty() {
                        true => dec_of(a).to_vec(),
                        false => self.mutate(split, rep, dec_of(a), &s.buffer, seed)?,
                    };
                    Ok(split.join(rep, &dec))
                })
                .collect::<Result<Vec<_>, EmitterError>>()?,
        };
        offspring.extend(trained);
        assoc.extend(jobs.iter().map(|&(_, r, _)| r as u32));
        if n_greedy > 0 {
            for (i, u) in s.units.iter().enumerate() {
                offspring.push(split.join(&u.rep.0, &u.greedy.0));
                assoc.push(i as u32);
            }
        }
        s.pending = assoc;
        Ok(offspring)
    }

    fn needs_transitions(&self) -> bool {
        true
    }

    fn tell(
        &self,
        s: &mut CcqdConvState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let archive = feedback.archive;
        record_associations(&mut s.assoc, &s.pending, &feedback);
        s.buffer.push(&feedback.evaluation.transitions)?;
        let mut rng = ChaCha8Rng::seed_from_u64(rng.random());
        if self.cfg.survivor_check {
            let (k, replaced) = reps::survivor_selection(&mut s.assoc, self.cfg.n_reps, &mut rng);
            let source = s.units[k].clone();
            for i in replaced {
                // A copy of the most used, keeping its own optimiser moments.
                let (ra, ga) = (s.units[i].rep_adam.clone(), s.units[i].greedy_adam.clone());
                s.units[i] = ConvRepUnit {
                    rep_adam: ra,
                    greedy_adam: ga,
                    ..source.clone()
                };
            }
        }
        if !self.cfg.greedy || s.buffer.is_empty() || archive.filled() == 0 {
            return Ok(());
        }
        let split = &self.split;
        let dev = &self.device;
        let cells: Vec<(usize, &[f32])> = archive
            .elites()
            .map(|(c, e)| (c, &e.params[split.rep_len..]))
            .collect();
        if self.stacks(s) {
            return self.stacked_train(s, &cells, &mut rng);
        }
        let mut live = s
            .units
            .iter()
            .map(|u| LiveRep::load(split, u, dev))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut batch = Batch::default();
        let st = self.settings();
        for _ in 0..self.cfg.train_steps {
            let mb = self.minibatch(&s.buffer, &mut batch, &mut rng)?;
            // Archive decision parts, each paired with a representation.
            let samples: Vec<(usize, usize)> = (0..self.cfg.pevfa_cells)
                .map(|_| {
                    let c = rng.random_range(0..cells.len());
                    (c, self.pair(s.assoc[cells[c].0], &mut rng))
                })
                .collect();
            live.par_iter_mut().enumerate().try_for_each(
                |(i, unit)| -> Result<(), EmitterError> {
                    let f = unit.features(&mb)?;
                    let greedy = &unit.greedy_net;
                    let y = st.rule.targets_of(
                        &greedy.forward(&f.next)?,
                        &unit.greedy_target.0.forward(&f.next_target)?,
                        &mb,
                    )?;
                    let mut loss = st.rule.loss_of(&greedy.forward(&f.obs)?, &mb, &y)?;
                    for &(c, _) in samples.iter().filter(|&&(_, r)| r == i) {
                        let d = split.frozen_dec(cells[c].1, dev)?;
                        let y = st.rule.targets_of(
                            &d.forward(&f.next)?,
                            &d.forward(&f.next_target)?,
                            &mb,
                        )?;
                        let l = st.rule.loss_of(&d.forward(&f.obs)?, &mb, &y)?;
                        loss = (loss + l)?;
                    }
                    let grads = loss.backward()?;
                    unit.greedy.step(&grads)?;
                    unit.rep.step(&grads)?;
                    Ok(())
                },
            )?;
            if s.train_steps.is_multiple_of(st.target_period) {
                for unit in &mut live {
                    unit.copy_targets(split)?;
                }
            }
            s.train_steps += 1;
        }
        for (u, l) in s.units.iter_mut().zip(&live) {
            l.store(u)?;
        }
        Ok(())
    }
}

/// A representation's networks live on the device for a `tell`.
struct LiveRep {
    rep: Trainable,
    greedy: Trainable,
    rep_net: ConvNet,
    greedy_net: ConvNet,
    /// Each target network, and the copy of the parameters it runs on.
    rep_target: (ConvNet, ParamSet),
    greedy_target: (ConvNet, ParamSet),
}

impl LiveRep {
    fn load(split: &ConvSplit, u: &ConvRepUnit, dev: &Device) -> candle_core::Result<Self> {
        let rep = Trainable::load(&split.rep_shapes, &u.rep.0, &u.rep_adam, dev)?;
        let greedy = Trainable::load(&split.dec_shapes, &u.greedy.0, &u.greedy_adam, dev)?;
        let rep_target = ParamSet::from_flat(&split.rep_shapes, &u.rep_target.0, dev)?;
        let greedy_target = ParamSet::from_flat(&split.dec_shapes, &u.greedy_target.0, dev)?;
        Ok(LiveRep {
            rep_net: split.rep(&rep.params.trainable())?,
            greedy_net: split.dec(&greedy.params.trainable())?,
            rep_target: (split.rep(&rep_target.frozen())?, rep_target),
            greedy_target: (split.dec(&greedy_target.frozen())?, greedy_target),
            rep,
            greedy,
        })
    }

    fn features(&self, mb: &MiniBatch) -> candle_core::Result<Features> {
        Ok(Features {
            obs: self.rep_net.forward(&mb.obs)?,
            next: self.rep_net.forward(&mb.next_obs)?.detach(),
            next_target: self.rep_target.0.forward(&mb.next_obs)?,
        })
    }

    /// Targets become copies of the online networks, made on the device.
    fn copy_targets(&mut self, split: &ConvSplit) -> candle_core::Result<()> {
        let (rep, greedy) = (self.rep.params.copy()?, self.greedy.params.copy()?);
        self.rep_target = (split.rep(&rep.frozen())?, rep);
        self.greedy_target = (split.dec(&greedy.frozen())?, greedy);
        Ok(())
    }

    fn store(&self, u: &mut ConvRepUnit) -> candle_core::Result<()> {
        self.rep.store(&mut u.rep.0, &mut u.rep_adam)?;
        self.greedy.store(&mut u.greedy.0, &mut u.greedy_adam)?;
        u.rep_target.0 = self.rep_target.1.to_flat()?;
        u.greedy_target.0 = self.greedy_target.1.to_flat()?;
        Ok(())
    }
}

mod stacked;

#[cfg(test)]
mod tests;
