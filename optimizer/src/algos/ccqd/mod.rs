//! CCQD (Xue et al., ICLR 2024; spec section 4): policies cut into a
//! representation (shared by many elites) and a decision part, coevolved.
//! Per representation `i` it learns a twin TD3 critic `Q_i`, a twin PeVFA
//! `P_i`, a greedy decision part `G_i`, and the representation itself. On
//! image tasks the policies are conv Q-networks and CCQD is [`conv`]'s
//! (the official CCDQN-ME: double DQN instead of TD3 and PeVFAs).
//!
//! # What a generation does
//!
//! * ask, in batch order:
//!   1. Iso-LineDD offspring of full stored policies, each associated with
//!      its first parent's representation;
//!   2. PG offspring: an archive decision part paired with a
//!      representation (uniformly random; the cell's own under fixed
//!      pairing), trained `pg_steps` Adam steps on `-P(s, pi(s), chi)` with
//!      the representation frozen, all on one shared minibatch per PG
//!      step; associated with that representation;
//!   3. the greedy policies `(rep_i, G_i)` (when `ccqd.greedy`), each
//!      associated with its `i`.
//! * tell:
//!   1. written cells take their offspring's representation;
//!   2. transitions go to the replay buffer;
//!   3. survivor selection of representations ([`reps`]);
//!   4. `train_steps` steps, each on one minibatch shared by every update
//!      (the step is in `train.rs`):
//!      1. actor gradients, from the critics before this step's updates:
//!         `G_i` and `rep_i` from the greedy loss through `Q_i`, `rep_i`
//!         also from the PeVFA loss of sampled decision parts paired with
//!         it;
//!      2. per representation, the twin PeVFA on its pairs of another
//!         sample of cells, then the twin critic; their targets follow;
//!      3. the representations and greedy parts step; their targets
//!         follow.
//!
//! On the CPU the per-representation work runs in parallel, one
//! representation per task (`train.rs`). Off the CPU each family of
//! networks (representations, greedy parts, critics, PeVFAs, the PG
//! offspring) trains as one stack (`stacked.rs`), the same math.
//!
//! # Deviations from QDax
//!
//! None to list: QDax 0.5 has no CCQD (no such emitter under
//! `qdax/core/emitters/`). The reference is the official code, below.
//!
//! # Deviations from the official code
//!
//! Against `src/emitters/ccqd_emitter.py` of the official CCQD code (with
//! `src/neuroevolution/losses.py`, `critics.py`, `actor.py` and the
//! defaults of `src/config/algo_config.py`). As there, by default:
//!
//! * the actors step on every training step (`ccqd.actor_every = 1`): the
//!   official code tests `steps % policy_delay`, but `_train` never
//!   advances `steps`;
//! * the PeVFA loss and the representations' loss each draw their own
//!   sample of cells, and every critic and every PeVFA term its own
//!   target-policy noise;
//! * every PeVFA takes its Adam step and target update on every step, one
//!   Adam update covering them all (zero gradient when unpaired);
//! * the PeVFAs' targets act through the target representations;
//! * all PG offspring share each step's minibatch;
//! * survivor selection copies every network and target, not the
//!   optimiser moments.
//!
//! The differences:
//!
//! * Batch order. The official code emits the PG offspring, then the
//!   greedy policies, then the Iso-LineDD offspring.
//! * The first generation. When `n` is not a multiple of N_r, each
//!   representation's block holds `ceil(n / N_r)` policies here; the
//!   official `get_init_representation_indices` repeats each index
//!   `round(n / N_r)` times, then fills or cuts to `n`.
//! * Ablations are config flags (`CcqdConfig`): the split point, the
//!   number of representations, fixed pairing, no survivor check, a single
//!   TD3 critic, a single PeVFA, no PeVFA; and, against the official
//!   code's details, PeVFAs that step only when paired, one target-noise
//!   draw for all, one cell sample for both losses, a minibatch stream per
//!   PG offspring. These four default to off: the official code's way.

pub mod conv;
pub mod pevfa;
pub mod reps;
mod stacked;
mod train;

use candle_core::Module;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::algos::{registered, Algo, RunEmitter, Setup};
use crate::learn::replay::buffer::{Batch, ReplayBuffer};
use crate::learn::td3::{MiniBatch, NoiseDraws, Td3Config, Td3Nets, TwinCritic};
use crate::nn::{constants, Activation, Adam, Mlp, Param, Trainable};
use crate::policy::{MlpLayout, PolicyLayout};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::variation::iso_line_dd;
mod config;

use crate::algos::config::{Composition, Configs};
pub use config::{CcqdConfig, Pairing};
use pevfa::{DecisionPart, Pevfa, PolicySplit};
use stacked::{StackedCells, StackedUnits};
use train::{policy_value_loss, CellSample, LiveUnit, Step, StepNoise};

/// Everything learned per representation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RepUnit {
    pub rep: Param,
    pub rep_target: Param,
    pub rep_adam: Adam,
    pub greedy: Param,
    pub greedy_target: Param,
    pub greedy_adam: Adam,
    pub q: TwinCritic,
    pub pevfa: [Param; 2],
    pub pevfa_target: [Param; 2],
    pub pevfa_adam: [Adam; 2],
}

impl RepUnit {
    /// `self` becomes a copy of `other`, keeping its own optimiser moments.
    fn copy_from(&mut self, other: &RepUnit) {
        let (ra, ga, qa, pa) = (
            self.rep_adam.clone(),
            self.greedy_adam.clone(),
            self.q.adam.clone(),
            self.pevfa_adam.clone(),
        );
        *self = other.clone();
        self.rep_adam = ra;
        self.greedy_adam = ga;
        self.q.adam = qa;
        self.pevfa_adam = pa;
    }
}

/// CCQD's state (all of it checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CcqdState {
    pub units: Vec<RepUnit>,
    pub buffer: ReplayBuffer,
    /// The representation each archive cell is associated with.
    pub assoc: Vec<Option<u32>>,
    /// Associations of the offspring last proposed, in order.
    pub pending: Vec<u32>,
    pub train_steps: u64,
}

/// CCQD's emitter: on conv policies (image tasks) [`conv`]'s, with double
/// DQN; on MLP policies TD3's with PeVFAs.
pub fn emitter(s: &Setup) -> Result<RunEmitter, EmitterError> {
    if let Some(conv) = s.conv() {
        return Ok(registered(conv::CcqdConvEmitter::new(
            s.config, conv?, &s.device,
        )?));
    }
    let layout = s.mlp(Algo::Ccqd)?;
    Ok(registered(CcqdEmitter::new(s.config, layout, &s.device)?))
}

pub struct CcqdEmitter {
    cfg: CcqdConfig,
    td3: Td3Config,
    pg_lr: f32,
    batch_size: usize,
    iso_sigma: f32,
    line_sigma: f32,
    layout: MlpLayout,
    split: PolicySplit,
    /// Its networks; they train on stacks where the config allows
    /// (`stacked.rs`) when `nets.stacked`: off the CPU, or in tests and
    /// benches of that path.
    nets: Td3Nets,
    pevfa: Pevfa,
}

impl CcqdEmitter {
    /// Fails when `ccqd.split` does not fit the policy.
    pub fn new(
        config: &Configs<'_>,
        layout: &MlpLayout,
        device: &candle_core::Device,
    ) -> Result<Self, EmitterError> {
        let split = PolicySplit::new(layout, config.ccqd.split).map_err(EmitterError::Layout)?;
        let mut nets = Td3Nets::new(layout, &config.td3.critic_hidden).on(device.clone());
        // code: the per-representation critics use leaky-ReLU 0.01
        nets.critic = Mlp::new(
            nets.critic.sizes.clone(),
            Activation::LeakyRelu(0.01),
            Activation::Linear,
        );
        let pevfa = Pevfa::new(
            &split,
            layout.obs_dim(),
            &config.ccqd.encoder_hidden,
            &config.ccqd.pevfa_hidden,
        );
        Ok(CcqdEmitter {
            cfg: config.ccqd.clone(),
            td3: config.td3.clone(),
            pg_lr: config.pga.pg_lr,
            batch_size: config.me.batch_size,
            iso_sigma: config.me.iso_sigma,
            line_sigma: config.me.line_sigma,
            layout: layout.clone(),
            split,
            nets,
            pevfa,
        })
    }

    /// Trains on stacked networks wherever the config allows, on the CPU
    /// too (whose default is a task per representation): for benches that
    /// count the ops of the path off the CPU.
    pub fn stacking_on_any_device(self) -> Self {
        CcqdEmitter {
            nets: self.nets.stacking_on_any_device(),
            ..self
        }
    }

    /// Offspring counts: (Iso-LineDD, PG, greedy).
    pub fn composition(&self) -> Composition {
        self.cfg.composition(self.batch_size)
    }

    /// Does representation `i`'s own twin critic train (ablation: only the first)?
    fn trains_critic(&self, i: usize) -> bool {
        !self.cfg.single_critic || i == 0
    }

    /// Which unit's critic serves representation `i` (ablation: a single one).
    fn critic_of(&self, i: usize) -> usize {
        if self.cfg.single_critic {
            0
        } else {
            i
        }
    }

    fn pevfa_of(&self, i: usize) -> usize {
        if self.cfg.single_pevfa {
            0
        } else {
            i
        }
    }

    /// Whether PeVFA `i` steps on a step whose PeVFA terms are `pairs`
    /// (cell, representation): every one, or under `single_pevfa` only the
    /// first, and under `pevfa_steps_only_when_paired` only one with a term.
    fn trains_pevfa(&self, i: usize, pairs: &[(usize, usize)]) -> bool {
        (!self.cfg.single_pevfa || i == 0)
            && (!self.cfg.pevfa_steps_only_when_paired
                || pairs.iter().any(|&(_, r)| self.pevfa_of(r) == i))
    }

    fn pair(&self, assoc: Option<u32>, rng: &mut impl Rng) -> usize {
        match (self.cfg.pairing, assoc) {
            (Pairing::Fixed, Some(a)) => a as usize,
            _ => rng.random_range(0..self.cfg.n_reps),
        }
    }
}

impl Emitter for CcqdEmitter {
    type State = CcqdState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> CcqdState {
        let split = &self.split;
        let units = (0..self.cfg.n_reps)
            .map(|_| {
                let rep = split.rep.init(rng);
                let greedy = split.dec.init(rng);
                let (a, b) = (self.pevfa.init(rng), self.pevfa.init(rng));
                let (pev, pev_t) = ([Param(a.clone()), Param(b.clone())], [Param(a), Param(b)]);
                let np = pev[0].0.len();
                RepUnit {
                    rep_adam: Adam::new(rep.len(), self.td3.greedy_lr),
                    rep_target: Param(rep.clone()),
                    rep: Param(rep),
                    greedy_adam: Adam::new(greedy.len(), self.td3.greedy_lr),
                    greedy_target: Param(greedy.clone()),
                    greedy: Param(greedy),
                    q: TwinCritic::new(&self.nets, self.td3.critic_lr, rng),
                    pevfa_adam: [
                        Adam::new(np, self.td3.critic_lr),
                        Adam::new(np, self.td3.critic_lr),
                    ],
                    pevfa: pev,
                    pevfa_target: pev_t,
                }
            })
            .collect();
        CcqdState {
            units,
            buffer: ReplayBuffer::new(
                self.cfg.replay_capacity,
                self.layout.obs_dim(),
                self.layout.act_dim(),
            ),
            assoc: Vec::new(),
            pending: Vec::new(),
            train_steps: 0,
        }
    }

    /// `n_reps` random representations, each used by a block of the `n`
    /// random decision parts (association `[0, 0, .., 1, ..]`); greedy part
    /// `i` starts as the decision part of the first policy using `i`.
    fn initial(
        &self,
        s: &mut CcqdState,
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
            let dec = split.dec.init(rng);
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
        s: &mut CcqdState,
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
            gradient: n_pg,
            greedy: n_greedy,
        } = self.composition();
        let (mut offspring, mut assoc) = iso_offspring(
            &filled,
            &s.assoc,
            n_iso,
            self.cfg.n_reps,
            (self.iso_sigma, self.line_sigma),
            rng,
        );
        // PG on decision parts, each paired with a (frozen) representation.
        let mut own_seeds = Vec::new();
        let pg_jobs: Vec<(usize, usize)> = (0..n_pg)
            .map(|_| {
                let a = rng.random_range(0..filled.len());
                let job = (a, self.pair(s.assoc[filled[a].0], rng));
                if self.cfg.pg_own_minibatches {
                    own_seeds.push(rng.random::<u64>());
                }
                job
            })
            .collect();
        let draws = match self.cfg.pg_own_minibatches {
            true => PgDraws::Own(own_seeds),
            false => PgDraws::Shared(rng.random()),
        };
        let trained = self.pg_offspring(split, s, &filled, &pg_jobs, &draws)?;
        offspring.extend(trained);
        assoc.extend(pg_jobs.iter().map(|&(_, r)| r as u32));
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
        s: &mut CcqdState,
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
                s.units[i].copy_from(&source);
            }
        }
        if s.buffer.is_empty() || archive.filled() == 0 || self.cfg.train_steps == 0 {
            return Ok(());
        }
        let split = &self.split;
        let stacks = self.stacks(&s.units);
        let dev = &self.nets.device;
        let cells = ArchiveCells::new(archive, &s.assoc, split, dev, stacks)?;
        let mut batch = Batch::default();
        let mut live = match stacks {
            true => Live::Stacked {
                units: Box::new(StackedUnits::load(self, split, &s.units)?),
                cells: StackedCells::new(archive, split, dev)?,
            },
            false => Live::Each(
                s.units
                    .iter()
                    .map(|u| LiveUnit::load(self, split, u))
                    .collect::<candle_core::Result<_>>()?,
            ),
        };
        for step in 0..self.cfg.train_steps {
            let draws = self.draw_step(&cells, &s.buffer, step, &mut batch, &mut rng)?;
            let step = draws.step();
            match &mut live {
                Live::Each(units) => self.train_step(units, &step)?,
                Live::Stacked { units, cells } => self.stacked_train_step(units, cells, &step)?,
            }
            s.train_steps += 1;
        }
        match &live {
            Live::Each(units) => {
                for (u, l) in s.units.iter_mut().zip(units) {
                    l.store(u)?;
                }
            }
            Live::Stacked { units, .. } => units.store(&mut s.units)?,
        }
        Ok(())
    }
}

/// Iso-LineDD offspring of full stored policies (`filled`: cell and
/// policy), each associated with its first parent's representation (a
/// random one where that cell has none), with their associations.
pub(crate) fn iso_offspring(
    filled: &[(usize, &[f32])],
    assoc: &[Option<u32>],
    n: usize,
    n_reps: usize,
    (iso_sigma, line_sigma): (f32, f32),
    rng: &mut ChaCha8Rng,
) -> (Vec<Vec<f32>>, Vec<u32>) {
    let jobs: Vec<(usize, usize, u64)> = (0..n)
        .map(|_| {
            let a = rng.random_range(0..filled.len());
            let b = rng.random_range(0..filled.len());
            (a, b, rng.random::<u64>())
        })
        .collect();
    let parents: Vec<u32> = jobs
        .iter()
        .map(|&(a, _, _)| assoc[filled[a].0].unwrap_or_else(|| rng.random_range(0..n_reps) as u32))
        .collect();
    let offspring = jobs
        .par_iter()
        .map(|&(a, b, seed)| {
            iso_line_dd(
                filled[a].1,
                filled[b].1,
                iso_sigma,
                line_sigma,
                &mut ChaCha8Rng::seed_from_u64(seed),
            )
        })
        .collect();
    (offspring, parents)
}

/// Slots the last offspring entered take their representations.
pub(crate) fn record_associations(
    assoc: &mut Vec<Option<u32>>,
    pending: &[u32],
    feedback: &Feedback<'_>,
) {
    assoc.resize(feedback.archive.num_slots(), None);
    for (k, slot) in feedback.slots.iter().enumerate() {
        if let Some(slot) = *slot {
            assoc[slot] = pending.get(k).copied();
        }
    }
}

/// The filled cells of the archive at a `tell`, with their decision parts
/// (built once per `tell`, not once per sample) and representations, for
/// sampling decision parts.
struct ArchiveCells<'a> {
    filled: Vec<usize>,
    parts: CellParts,
    assoc: &'a [Option<u32>],
}

/// The archive's decision parts, as the per-unit step reads them.
enum CellParts {
    /// Each filled cell's own, by cell (`train.rs`).
    Each(Vec<Option<DecisionPart>>),
    /// None: the stacked step gathers them from its own stack
    /// ([`Live::Stacked`]).
    Stacked,
}

/// The units live on the device for one `tell`.
enum Live {
    Each(Vec<LiveUnit>),
    /// The stacks, with the archive's decision parts as one more.
    Stacked {
        units: Box<StackedUnits>,
        cells: StackedCells,
    },
}

impl<'a> ArchiveCells<'a> {
    fn new(
        archive: &Archive,
        assoc: &'a [Option<u32>],
        split: &PolicySplit,
        dev: &candle_core::Device,
        stacked: bool,
    ) -> candle_core::Result<Self> {
        let parts = match stacked {
            true => CellParts::Stacked,
            false => {
                let shapes = split.dec.shapes();
                let mut decisions = vec![None; archive.num_slots()];
                for (c, e) in archive.elites() {
                    let net =
                        split
                            .dec
                            .build(&constants(&shapes, split.parts(&e.params).1, dev)?)?;
                    decisions[c] = Some(DecisionPart::frozen(net)?);
                }
                CellParts::Each(decisions)
            }
        };
        Ok(ArchiveCells {
            filled: archive.elites().map(|(c, _)| c).collect(),
            parts,
            assoc,
        })
    }
}

/// Everything one training step draws at random.
struct StepDraws {
    batch: MiniBatch,
    noise: StepNoise,
    pevfa: CellSample,
    /// The representations' loss's own cells; `None` when it reuses the
    /// PeVFA's (ablation `shared_cell_sample`).
    rep: Option<CellSample>,
    actor_step: bool,
}

impl StepDraws {
    fn step(&self) -> Step<'_> {
        Step {
            batch: &self.batch,
            noise: &self.noise,
            pevfa: &self.pevfa,
            rep: self.rep.as_ref().unwrap_or(&self.pevfa),
            actor_step: self.actor_step,
        }
    }
}

impl CcqdEmitter {
    /// `pevfa_cells` cells, uniform over the filled ones with replacement,
    /// each paired with a representation, with their decision parts (for
    /// the per-unit step).
    fn sample_cells(
        &self,
        cells: &ArchiveCells,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<CellSample> {
        let pairs: Vec<(usize, usize)> = (0..self.cfg.pevfa_cells)
            .map(|_| {
                let cell = cells.filled[rng.random_range(0..cells.filled.len())];
                (cell, self.pair(cells.assoc[cell], rng))
            })
            .collect();
        // The stacked step gathers the cells' decision parts itself.
        let decs = match &cells.parts {
            CellParts::Each(decisions) => pairs
                .iter()
                .map(|&(cell, _)| match &decisions[cell] {
                    Some(dec) => Ok(dec.clone()),
                    None => candle_core::bail!("sampled cell {cell} is empty"),
                })
                .collect::<candle_core::Result<Vec<_>>>()?,
            CellParts::Stacked => Vec::new(),
        };
        Ok(CellSample { pairs, decs })
    }

    /// The draws of training step `step`, in one fixed order so that
    /// threads change nothing: the minibatch, each critic's target noise,
    /// the PeVFA loss's cells and each term's noise, then (on actor steps)
    /// the representations' loss's cells. The ablations `shared_target_noise`
    /// and `shared_cell_sample` draw one noise for all and one cell sample
    /// for both losses instead.
    fn draw_step(
        &self,
        cells: &ArchiveCells,
        buffer: &ReplayBuffer,
        step: usize,
        batch: &mut Batch,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<StepDraws> {
        buffer.sample_into(rng, self.td3.batch_size, batch);
        let mut draws = NoiseDraws::new(self.td3.batch_size, self.nets.act_dim);
        let shared = self
            .cfg
            .shared_target_noise
            .then(|| draws.draw(&self.td3, rng));
        // Each noise's row in `draws`.
        let mut noise = |rng: &mut ChaCha8Rng| match shared {
            Some(row) => row,
            None => draws.draw(&self.td3, rng),
        };
        let critic_rows: Vec<Option<usize>> = (0..self.cfg.n_reps)
            .map(|i| self.trains_critic(i).then(|| noise(rng)))
            .collect();
        let (pevfa, term_rows) = match self.pevfa_in_use() {
            Some(_) => {
                let sample = self.sample_cells(cells, rng)?;
                let rows = (0..sample.pairs.len()).map(|_| noise(rng)).collect();
                (sample, rows)
            }
            None => (CellSample::default(), Vec::new()),
        };
        let zeros_row = critic_rows.contains(&None).then(|| draws.zeros());
        let noise = StepNoise {
            all: draws.upload(&self.nets.device)?,
            critic_rows,
            term_rows,
            zeros_row,
        };
        let actor_step = (step as u64 + 1).is_multiple_of(self.cfg.actor_every.max(1) as u64);
        let shares_cells = self.cfg.shared_cell_sample && self.pevfa_in_use().is_some();
        let rep = match (actor_step, shares_cells) {
            (_, true) => None,
            (true, false) => Some(self.sample_cells(cells, rng)?),
            (false, false) => Some(CellSample::default()),
        };
        Ok(StepDraws {
            batch: MiniBatch::new(&self.nets, batch)?,
            noise,
            pevfa,
            rep,
            actor_step,
        })
    }
}

/// Where the PG offspring's minibatches come from.
enum PgDraws {
    /// One stream (this seed) shared by every job: the official code.
    Shared(u64),
    /// A stream per job (ablation `pg_own_minibatches`).
    Own(Vec<u64>),
}

impl CcqdEmitter {
    /// PG offspring: for each job (archive index, representation), the
    /// archive policy's decision part trained for `pg_steps` Adam steps on
    /// `-V(s, dec(rep(s)))` with the representation and the value frozen;
    /// returned joined to the representation. As in the official code, all
    /// jobs see the same minibatch at each step (unless `draws` gives each
    /// its own stream). Jobs run in parallel, those of one representation
    /// on one stream together; off the CPU, all of them as one stack
    /// (`stacked.rs`).
    fn pg_offspring(
        &self,
        split: &PolicySplit,
        s: &CcqdState,
        filled: &[(usize, &[f32])],
        jobs: &[(usize, usize)],
        draws: &PgDraws,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let dev = &self.nets.device;
        let steps = match s.buffer.is_empty() || jobs.is_empty() {
            true => 0,
            false => self.cfg.pg_steps,
        };
        // The observations of `steps` minibatches drawn from `seed`.
        let minibatches = |seed: u64| -> candle_core::Result<Vec<candle_core::Tensor>> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut batch = Batch::default();
            (0..steps)
                .map(|_| {
                    s.buffer
                        .sample_into(&mut rng, self.td3.batch_size, &mut batch);
                    self.nets.rows(&batch.obs, self.nets.obs_dim)
                })
                .collect()
        };
        if self.nets.stacked && steps > 0 {
            let obs = match draws {
                PgDraws::Shared(seed) => minibatches(*seed)?,
                // Each step's minibatches, one per job: `[jobs, batch, O]`.
                PgDraws::Own(seeds) => {
                    let own = seeds
                        .iter()
                        .map(|&seed| minibatches(seed))
                        .collect::<candle_core::Result<Vec<_>>>()?;
                    (0..steps)
                        .map(|t| {
                            candle_core::Tensor::stack(
                                &own.iter().map(|o| &o[t]).collect::<Vec<_>>(),
                                0,
                            )
                        })
                        .collect::<candle_core::Result<_>>()?
                }
            };
            let parents: Vec<&[f32]> = jobs
                .iter()
                .map(|&(a, _)| split.parts(filled[a].1).1)
                .collect();
            let decs = self.stacked_pg_decisions(split, &s.units, &parents, jobs, &obs)?;
            return Ok(jobs
                .iter()
                .zip(decs)
                .map(|(&(_, r), dec)| split.join(&s.units[r].rep.0, &dec))
                .collect());
        }
        let (rep_shapes, dec_shapes) = (split.rep.shapes(), split.dec.shapes());
        let needed = |i: usize| jobs.iter().any(|&(_, r)| r == i);
        let mut reps = Vec::with_capacity(s.units.len());
        let mut values = Vec::with_capacity(s.units.len());
        for (i, u) in s.units.iter().enumerate() {
            let used = needed(i) && !s.buffer.is_empty();
            reps.push(match used {
                true => Some(split.rep.build(&constants(&rep_shapes, &u.rep.0, dev)?)?),
                false => None,
            });
            values.push(match used {
                true => Some(self.frozen_value(&s.units, i)?),
                false => None,
            });
        }
        let shared = match draws {
            PgDraws::Shared(seed) => minibatches(*seed)?,
            PgDraws::Own(_) => Vec::new(),
        };
        // Jobs whose representation and minibatches are the same share
        // `rep(obs)`: each group computes it once per step (the
        // representation is frozen), and each job's own ops are as before.
        let groups = pg_job_groups(jobs, matches!(draws, PgDraws::Shared(_)));
        let trained = groups
            .par_iter()
            .map(|group| -> candle_core::Result<Vec<(usize, Vec<f32>)>> {
                let r = jobs[group[0]].1;
                let parent_dec = |k: usize| split.parts(filled[jobs[k].0].1).1;
                let (Some(rep), Some(value)) = (&reps[r], &values[r]) else {
                    let kept = |&k: &usize| (k, split.join(&s.units[r].rep.0, parent_dec(k)));
                    return Ok(group.iter().map(kept).collect());
                };
                let own;
                let batches = match draws {
                    PgDraws::Shared(_) => &shared,
                    // Each job is a group of its own here (`pg_job_groups`).
                    PgDraws::Own(seeds) => {
                        own = minibatches(seeds[group[0]])?;
                        &own
                    }
                };
                let mut decs = group
                    .iter()
                    .map(|&k| -> candle_core::Result<_> {
                        let dec = parent_dec(k);
                        let dec = Trainable::load(
                            &dec_shapes,
                            dec,
                            &Adam::new(dec.len(), self.pg_lr),
                            dev,
                        )?;
                        let net = DecisionPart::live(split.dec.build(&dec.params.trainable())?);
                        Ok((dec, net))
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                for obs in batches {
                    let h = rep.forward(obs)?;
                    for (dec, net) in &mut decs {
                        let loss = policy_value_loss(value.as_value(), &h, net, obs)?;
                        dec.step(&loss.backward()?)?;
                    }
                }
                group
                    .iter()
                    .zip(&decs)
                    .map(|(&k, (dec, _))| Ok((k, split.join(&s.units[r].rep.0, &dec.flat()?))))
                    .collect()
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut children = vec![Vec::new(); jobs.len()];
        for (k, child) in trained.into_iter().flatten() {
            children[k] = child;
        }
        Ok(children)
    }
}

/// The PG jobs (archive index, representation) as groups that can share
/// `rep(obs)`: with `shared_minibatches`, every job of one representation,
/// in order of first appearance; otherwise each job alone.
fn pg_job_groups(jobs: &[(usize, usize)], shared_minibatches: bool) -> Vec<Vec<usize>> {
    if !shared_minibatches {
        return (0..jobs.len()).map(|k| vec![k]).collect();
    }
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for (k, &(_, r)) in jobs.iter().enumerate() {
        match groups.iter_mut().find(|g| jobs[g[0]].1 == r) {
            Some(g) => g.push(k),
            None => groups.push(vec![k]),
        }
    }
    groups
}

#[cfg(test)]
mod tests;
