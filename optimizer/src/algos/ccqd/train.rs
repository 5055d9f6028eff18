//! CCQD's training step (spec section 4, step 3) on every representation's
//! networks, live on the device for the length of one `tell`.
//!
//! Per step, on one minibatch shared by every update, as the official code:
//! 1. actor gradients, from the critics as they were before the step: the
//!    greedy loss `-mean Q_i(s, G_i(rep_i(s)))` plus, for each archive
//!    decision part `d_j` of the representation sample paired with `i`,
//!    `-mean V_i(s, d_j(rep_i(s)))` (`V_i` the PeVFA `P_i` with `chi(d_j)`,
//!    or `Q_i` without PeVFAs);
//! 2. per representation: the twin PeVFA's TD update over its pairs of the
//!    PeVFA sample (a second, independent sample of cells; a PeVFA with no
//!    pair still takes its Adam step, with zero gradient, and its target
//!    update), the twin critic's TD update and the critic targets' soft
//!    update. Target-policy noise is drawn independently per critic and
//!    per PeVFA term;
//! 3. the actor steps (representation and greedy part) and their targets'
//!    soft updates.
//!
//! Representations are independent within a phase and run in parallel.
//! Phase 2 reads every representation's target (the PeVFA's target
//! policies), so those change only in phase 3.

use candle_core::backprop::GradStore;
use candle_core::{Device, Module, Result, Tensor};
use rayon::prelude::*;

use super::pevfa::{DecisionPart, Pevfa, PevfaNet, PolicySplit};
use super::{CcqdEmitter, RepUnit};
use crate::learn::td3::{
    bellman_target, q_value, regression_loss, smoothed_action, td_targets, LiveTwin, MiniBatch,
};
use crate::nn::{constants, MlpNet, ParamSet, Trainable};

/// What values a policy: a PeVFA (with the policy's `chi`) or a plain critic.
#[derive(Clone, Copy)]
pub enum Value<'a> {
    Pevfa(&'a PevfaNet),
    Critic(&'a MlpNet),
}

/// A value network owned (frozen), for PG offspring.
pub enum FrozenValue {
    Pevfa(PevfaNet),
    Critic(MlpNet),
}

impl FrozenValue {
    pub fn as_value(&self) -> Value<'_> {
        match self {
            FrozenValue::Pevfa(p) => Value::Pevfa(p),
            FrozenValue::Critic(q) => Value::Critic(q),
        }
    }
}

/// `-mean V(s, dec(h))` for a representation's output `h = rep(s)` and a
/// decision part `dec`; through a PeVFA the value also reads `chi(dec)`.
pub fn policy_value_loss(
    value: Value,
    h: &Tensor,
    dec: &DecisionPart,
    obs: &Tensor,
) -> Result<Tensor> {
    let actions = dec.net.forward(h)?;
    let v = match value {
        Value::Pevfa(p) => p.value(obs, &actions, &p.chi(&dec.chi_rows()?)?)?,
        Value::Critic(q) => q_value(q, obs, &actions)?,
    };
    v.mean_all()?.neg()
}

/// A twin PeVFA live on the device.
struct LivePevfa {
    online: [Trainable; 2],
    target: [ParamSet; 2],
    online_nets: [PevfaNet; 2],
    target_nets: [PevfaNet; 2],
    /// `P_1` as a frozen view (what the policy losses go through).
    first: PevfaNet,
}

impl LivePevfa {
    fn load(pv: &Pevfa, u: &RepUnit, dev: &Device) -> Result<Self> {
        let shapes = pv.shapes();
        let online = |k: usize| Trainable::load(&shapes, &u.pevfa[k].0, &u.pevfa_adam[k], dev);
        let target = |k: usize| ParamSet::from_flat(&shapes, &u.pevfa_target[k].0, dev);
        let (online, target) = ([online(0)?, online(1)?], [target(0)?, target(1)?]);
        Ok(LivePevfa {
            online_nets: [
                pv.build(&online[0].params.trainable())?,
                pv.build(&online[1].params.trainable())?,
            ],
            target_nets: [
                pv.build(&target[0].frozen())?,
                pv.build(&target[1].frozen())?,
            ],
            first: pv.build(&online[0].params.frozen())?,
            online,
            target,
        })
    }

    fn store(&self, u: &mut RepUnit) -> Result<()> {
        for k in 0..2 {
            self.online[k].store(&mut u.pevfa[k].0, &mut u.pevfa_adam[k])?;
            u.pevfa_target[k].0 = self.target[k].to_flat()?;
        }
        Ok(())
    }
}

/// One representation's networks, live on the device.
pub struct LiveUnit {
    rep: Trainable,
    rep_target: ParamSet,
    greedy: Trainable,
    greedy_target: ParamSet,
    q: LiveTwin,
    pevfa: Option<LivePevfa>,
    rep_net: MlpNet,
    greedy_net: DecisionPart,
    rep_target_net: MlpNet,
    greedy_target_net: MlpNet,
}

impl LiveUnit {
    pub fn load(e: &CcqdEmitter, split: &PolicySplit, u: &RepUnit) -> Result<Self> {
        let dev = &e.nets.device;
        let (rs, ds) = (split.rep.shapes(), split.dec.shapes());
        let rep = Trainable::load(&rs, &u.rep.0, &u.rep_adam, dev)?;
        let rep_target = ParamSet::from_flat(&rs, &u.rep_target.0, dev)?;
        let greedy = Trainable::load(&ds, &u.greedy.0, &u.greedy_adam, dev)?;
        let greedy_target = ParamSet::from_flat(&ds, &u.greedy_target.0, dev)?;
        let pevfa = match e.pevfa_in_use() {
            Some(pv) => Some(LivePevfa::load(pv, u, dev)?),
            None => None,
        };
        Ok(LiveUnit {
            rep_net: split.rep.build(&rep.params.trainable())?,
            greedy_net: DecisionPart::live(split.dec.build(&greedy.params.trainable())?),
            rep_target_net: split.rep.build(&rep_target.frozen())?,
            greedy_target_net: split.dec.build(&greedy_target.frozen())?,
            q: LiveTwin::load(&e.nets, &u.q)?,
            rep,
            rep_target,
            greedy,
            greedy_target,
            pevfa,
        })
    }

    pub fn store(&self, u: &mut RepUnit) -> Result<()> {
        self.rep.store(&mut u.rep.0, &mut u.rep_adam)?;
        u.rep_target.0 = self.rep_target.to_flat()?;
        self.greedy.store(&mut u.greedy.0, &mut u.greedy_adam)?;
        u.greedy_target.0 = self.greedy_target.to_flat()?;
        self.q.store(&mut u.q)?;
        if let Some(p) = &self.pevfa {
            p.store(u)?;
        }
        Ok(())
    }
}

/// Archive decision parts sampled for one loss, each paired with a representation.
#[derive(Default)]
pub struct CellSample {
    /// (cell, representation).
    pub pairs: Vec<(usize, usize)>,
    /// Their decision parts, frozen, in the order of `pairs` (empty for
    /// the stacked step, which gathers them from its own stack).
    pub decs: Vec<DecisionPart>,
}

/// The inputs of one training step.
pub struct Step<'a> {
    pub batch: &'a MiniBatch,
    /// The target-policy smoothing noises of the critics and PeVFA terms.
    pub noise: &'a StepNoise,
    /// The PeVFA loss's cells (each term with its own noise).
    pub pevfa: &'a CellSample,
    /// The representations' loss's cells (empty unless the actors step).
    pub rep: &'a CellSample,
    /// Whether the actors (representations and greedy parts) step.
    pub actor_step: bool,
}

/// A step's target-policy noises `[batch, A]`, all in one `[rows, batch,
/// A]` tensor (one upload, not one per critic and term): every draw of the
/// step in draw order, then a row of zeros where some critic does not
/// train; with each critic's and PeVFA term's row.
pub struct StepNoise {
    pub(super) all: Tensor,
    /// Representation `i`'s twin critic's row (`None` where that critic
    /// does not train).
    pub(super) critic_rows: Vec<Option<usize>>,
    /// Each PeVFA term's row.
    pub(super) term_rows: Vec<usize>,
    /// The row of zeros that [`StepNoise::critics`] gives a critic that
    /// does not train.
    pub(super) zeros_row: Option<usize>,
}

impl StepNoise {
    /// Whether representation `i`'s critic trains this step.
    pub fn trains(&self, i: usize) -> bool {
        matches!(self.critic_rows.get(i), Some(Some(_)))
    }

    /// Representation `i`'s critic's noise (`None` where it does not train).
    pub fn critic(&self, i: usize) -> Result<Option<Tensor>> {
        match self.critic_rows.get(i) {
            Some(row) => row.map(|r| self.all.get(r)).transpose(),
            None => candle_core::bail!("no noise for representation {i}'s critic"),
        }
    }

    /// PeVFA term `j`'s noise.
    pub fn term(&self, j: usize) -> Result<Tensor> {
        match self.term_rows.get(j) {
            Some(&r) => self.all.get(r),
            None => candle_core::bail!("no noise for PeVFA term {j}"),
        }
    }

    /// The `n` critics' noises, `[n, batch, A]`, zeros where one does not
    /// train.
    pub fn critics(&self, n: usize) -> Result<Tensor> {
        if self.critic_rows.len() != n {
            candle_core::bail!("noise for {} critics, {n} wanted", self.critic_rows.len());
        }
        let rows = self
            .critic_rows
            .iter()
            .map(|&r| match (r, self.zeros_row) {
                (Some(r), _) | (None, Some(r)) => Ok(r),
                (None, None) => candle_core::bail!("a critic without noise, and no zeros drawn"),
            })
            .collect::<Result<Vec<_>>>()?;
        self.gather(&rows)
    }

    /// Every PeVFA term's noise, `[terms, batch, A]`.
    pub fn terms(&self) -> Result<Tensor> {
        self.gather(&self.term_rows)
    }

    /// The rows `rows`, in that order: a view where they follow one another
    /// (every step but the ablations'), a gather otherwise.
    fn gather(&self, rows: &[usize]) -> Result<Tensor> {
        let first = rows.first().copied().unwrap_or(0);
        if rows.iter().enumerate().all(|(k, &r)| r == first + k) {
            return self.all.narrow(0, first, rows.len());
        }
        let ids: Vec<u32> = rows.iter().map(|&r| r as u32).collect();
        let ids = Tensor::from_vec(ids, rows.len(), self.all.device())?;
        self.all.index_select(&ids, 0)
    }
}

impl CcqdEmitter {
    /// The PeVFA, if PG and the representation loss go through one.
    pub(super) fn pevfa_in_use(&self) -> Option<&Pevfa> {
        self.cfg.pevfa.then_some(&self.pevfa)
    }

    /// Representation `i`'s value network among the live units.
    fn live_value<'a>(&self, units: &'a [LiveUnit], i: usize) -> Result<Value<'a>> {
        match self.pevfa_in_use() {
            Some(_) => match &units[self.pevfa_of(i)].pevfa {
                Some(p) => Ok(Value::Pevfa(&p.first)),
                None => candle_core::bail!("representation {i}'s PeVFA was not loaded"),
            },
            None => Ok(Value::Critic(&units[self.critic_of(i)].q.q1)),
        }
    }

    /// Representation `i`'s value network, frozen, from the checkpointed state.
    pub(super) fn frozen_value(&self, units: &[RepUnit], i: usize) -> Result<FrozenValue> {
        let dev = &self.nets.device;
        Ok(match self.pevfa_in_use() {
            Some(pv) => {
                let params = &units[self.pevfa_of(i)].pevfa[0].0;
                FrozenValue::Pevfa(pv.build(&constants(&pv.shapes(), params, dev)?)?)
            }
            None => FrozenValue::Critic(
                self.nets
                    .frozen_critic(&units[self.critic_of(i)].q.online[0].0)?,
            ),
        })
    }

    /// One training step of every representation (the module docs' phases).
    pub(super) fn train_step(&self, units: &mut [LiveUnit], step: &Step) -> Result<()> {
        let obs = &step.batch.obs;
        // Phase 1: actor gradients from the critics as they were before this step.
        let shared: &[LiveUnit] = units;
        let grads: Vec<Option<GradStore>> = (0..shared.len())
            .into_par_iter()
            .map(|i| -> Result<Option<GradStore>> {
                if !step.actor_step {
                    return Ok(None);
                }
                let u = &shared[i];
                let h = u.rep_net.forward(obs)?;
                let greedy_q = Value::Critic(&shared[self.critic_of(i)].q.q1);
                let mut loss = policy_value_loss(greedy_q, &h, &u.greedy_net, obs)?;
                let value = self.live_value(shared, i)?;
                for (&(_, r), dec) in step.rep.pairs.iter().zip(&step.rep.decs) {
                    if r == i {
                        loss = (loss + policy_value_loss(value, &h, dec, obs)?)?;
                    }
                }
                Ok(Some(loss.backward()?))
            })
            .collect::<Result<_>>()?;
        // Phase 2: PeVFAs and critics; every representation's target stays
        // as it was, so each one's features of s' are computed once, for its
        // critic's target and every PeVFA term paired with it.
        let next_h = self.next_features(units, step)?;
        units
            .par_iter_mut()
            .enumerate()
            .try_for_each(|(i, u)| -> Result<()> {
                let pairs = &step.pevfa.pairs;
                if self.pevfa_in_use().is_some() && self.trains_pevfa(i, pairs) {
                    let group: Vec<usize> = (0..pairs.len())
                        .filter(|&j| self.pevfa_of(pairs[j].1) == i)
                        .collect();
                    self.pevfa_update(u, &group, step, &next_h)?;
                }
                if let Some(noise) = step.noise.critic(i)? {
                    let Some(h) = &next_h[i] else {
                        candle_core::bail!("representation {i}'s features of s' were not computed");
                    };
                    let next = u.greedy_target_net.forward(h)?;
                    let y = td_targets(&self.td3, &next, &u.q, step.batch, &noise)?;
                    u.q.regress(step.batch, &y)?;
                    u.q.soft_update(self.td3.tau)?;
                }
                Ok(())
            })?;
        // Phase 3: the actors, then their targets.
        units
            .par_iter_mut()
            .zip(grads)
            .try_for_each(|(u, g)| -> Result<()> {
                if let Some(g) = g {
                    u.rep.step(&g)?;
                    u.greedy.step(&g)?;
                    u.rep_target.soft_update(&u.rep.params, self.td3.tau)?;
                    u.greedy_target
                        .soft_update(&u.greedy.params, self.td3.tau)?;
                }
                Ok(())
            })
    }

    /// `rep'_i(s')` of each representation `i` whose critic trains this
    /// step or that a PeVFA term is paired with (`None` for the others).
    fn next_features(&self, units: &[LiveUnit], step: &Step) -> Result<Vec<Option<Tensor>>> {
        let paired = |i: usize| step.pevfa.pairs.iter().any(|&(_, r)| r == i);
        units
            .par_iter()
            .enumerate()
            .map(|(i, u)| match step.noise.trains(i) || paired(i) {
                true => u.rep_target_net.forward(&step.batch.next_obs).map(Some),
                false => Ok(None),
            })
            .collect()
    }

    /// TD update of `u`'s twin PeVFA over the decision parts `group`
    /// (indices into `step.pevfa`), each acting through its paired target
    /// representation (its features of s' in `next_h`) with its own noise:
    /// `P_k(s, a, chi_k(d_j))` regresses to
    /// `r + (1 - done) * discount * min_k P'_k(s', a'_j, chi'_k(d_j))`.
    /// With `group` empty the PeVFA still steps (zero gradient), as in the
    /// official code, where one Adam update covers every PeVFA (the caller
    /// skips it under the ablation `pevfa_steps_only_when_paired`:
    /// `trains_pevfa`).
    fn pevfa_update(
        &self,
        u: &mut LiveUnit,
        group: &[usize],
        step: &Step,
        next_h: &[Option<Tensor>],
    ) -> Result<()> {
        let Some(pv) = u.pevfa.as_mut() else {
            candle_core::bail!("a PeVFA update on a representation without a live PeVFA");
        };
        let b = step.batch;
        let mut losses: [Option<Tensor>; 2] = [None, None];
        for &j in group {
            let dec = &step.pevfa.decs[j];
            let r = step.pevfa.pairs[j].1;
            let Some(h) = &next_h[r] else {
                candle_core::bail!("representation {r}'s features of s' were not computed");
            };
            let next_a = smoothed_action(&self.td3, &dec.net.forward(h)?, &step.noise.term(j)?)?;
            let rows = dec.chi_rows()?;
            let [t1, t2] = &pv.target_nets;
            let next_q = t1
                .value(&b.next_obs, &next_a, &t1.chi(&rows)?)?
                .minimum(&t2.value(&b.next_obs, &next_a, &t2.chi(&rows)?)?)?;
            let y = bellman_target(&self.td3, b, &next_q)?;
            for (net, loss) in pv.online_nets.iter().zip(losses.iter_mut()) {
                let q = net.value_of_obs_actions(&b.obs_actions()?, &net.chi(&rows)?)?;
                let l = regression_loss(&q, b, &y)?;
                *loss = Some(match loss.take() {
                    Some(sum) => (sum + l)?,
                    None => l,
                });
            }
        }
        for ((online, target), loss) in pv.online.iter_mut().zip(&pv.target).zip(losses) {
            match loss {
                Some(loss) => online.step(&loss.backward()?)?,
                None => online.step_without_gradient()?,
            }
            target.soft_update(&online.params, self.td3.tau)?;
        }
        Ok(())
    }
}
