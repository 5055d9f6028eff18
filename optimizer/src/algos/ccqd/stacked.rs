//! CCQD's training step of `train.rs`, the same math, on stacked networks
//! (`nn::stacked`): each family of the `n` representations' networks is
//! one stack, so a step is a few batched products per layer instead of a
//! few per representation, PeVFA term and decision part. This is the path
//! off the CPU, where each op is a kernel launch; the CPU keeps one task
//! per representation (faster on its cores, and bit-stable).
//!
//! The stacks, `n` representations, twins twin-major (member `k * n + i`
//! is twin `k + 1`, `Q_1` or `Q_2`, of representation `i`):
//! * representations, greedy parts and their targets: `n` each;
//! * twin critics and their targets: `2n`;
//! * twin PeVFAs and their targets: `2n`;
//! * the archive's decision parts, frozen, one per filled cell
//!   ([`StackedCells`], built once per `tell`).
//!
//! A loss over several members is the sum of their own losses, and no
//! product or sum mixes two members, so each member's gradient is what
//! `train.rs` gives it, up to the order of float sums. A PeVFA term reads
//! its decision part, representation and PeVFA by gathering their members
//! (`index_select`, whose backward pass adds each term's gradient to its
//! member's). Every PeVFA steps on every step (zero gradient when no term
//! is paired with it), as in `train.rs`.
//!
//! The ablations whose networks step apart stack too: under
//! `single_critic` every representation reads critic 0 and only it
//! trains; under `single_pevfa` every term goes to PeVFA 0 and only it
//! trains; under `pevfa_steps_only_when_paired` a PeVFA without a term
//! takes no step. Those families keep a rate and step count per member
//! and step only the members that `train.rs` steps
//! ([`TrainedStack::step_members`]).
//!
//! The PG offspring of `pg_offspring` stack too, by job
//! ([`CcqdEmitter::stacked_pg_decisions`]), in every configuration.

use candle_core::{Device, Module, Result, Tensor};

use super::pevfa::{Pevfa, PolicySplit};
use super::train::Step;
use super::{CcqdEmitter, RepUnit};
use crate::learn::td3::smoothed_action;
use crate::learn::td3::stacked::{
    bellman, obs_actions, per_member, regression_losses, twice, twin_min,
};
use crate::nn::ops::{batched_matmul, cat};
use crate::nn::stacked::{
    Stack, StackedDense, StackedMlpNet, StackedSharedSuffixNet, TrainedStack,
};
use crate::nn::{constants, Adam, Trainable};
use crate::qd::archive::Archive;

/// A stack of twin PeVFAs as modules.
struct StackedPevfa {
    encoder: StackedMlpNet,
    head: StackedSharedSuffixNet,
}

impl StackedPevfa {
    fn build(pv: &Pevfa, stack: &Stack, vb: &candle_nn::VarBuilder) -> Result<Self> {
        Ok(StackedPevfa {
            encoder: stack.build_mlp(&pv.encoder, &vb.pp("encoder"))?,
            head: stack.build_shared_suffix(&pv.head, &vb.pp("head"), pv.chi_dim())?,
        })
    }

    /// Each member's `chi` `[k, 1, chi]` of its decision part's rows `[k, A, h + 1]`.
    fn chi(&self, rows: &Tensor) -> Result<Tensor> {
        self.encoder.forward(rows)?.mean_keepdim(1)
    }

    fn select(&self, ids: &Tensor) -> Result<Self> {
        Ok(StackedPevfa {
            encoder: self.encoder.select(ids)?,
            head: self.head.select(ids)?,
        })
    }
}

/// Every representation's networks, stacked, live on the device for the
/// length of one `tell`.
pub struct StackedUnits {
    n: usize,
    /// Whether the critics / the PeVFAs step apart (the ablations).
    critics_apart: bool,
    pevfas_apart: bool,
    rep: TrainedStack,
    greedy: TrainedStack,
    critic: TrainedStack,
    pevfa: Option<TrainedStack>,
    rep_net: StackedMlpNet,
    rep_target_net: StackedMlpNet,
    greedy_net: StackedMlpNet,
    greedy_target_net: StackedMlpNet,
    critic_net: StackedMlpNet,
    critic_target_net: StackedMlpNet,
    /// The `Q_1`s, frozen views (the critics as they were before a step
    /// are what the actors' losses go through).
    q1: StackedMlpNet,
    pevfa_net: Option<StackedPevfa>,
    pevfa_target_net: Option<StackedPevfa>,
    /// The online PeVFAs as frozen views, for the representations' loss.
    pevfa_frozen: Option<StackedPevfa>,
}

impl StackedUnits {
    pub fn load(e: &CcqdEmitter, split: &PolicySplit, units: &[RepUnit]) -> Result<Self> {
        let (n, dev) = (units.len(), &e.nets.device);
        let rep = TrainedStack::load(
            Stack::of_mlp(&split.rep, n, "CCQD representations"),
            &units.iter().map(|u| u.rep.0.as_slice()).collect::<Vec<_>>(),
            &units.iter().map(|u| &u.rep_adam).collect::<Vec<_>>(),
            &units
                .iter()
                .map(|u| u.rep_target.0.as_slice())
                .collect::<Vec<_>>(),
            dev,
        )?;
        let greedy = TrainedStack::load(
            Stack::of_mlp(&split.dec, n, "CCQD greedy parts"),
            &units
                .iter()
                .map(|u| u.greedy.0.as_slice())
                .collect::<Vec<_>>(),
            &units.iter().map(|u| &u.greedy_adam).collect::<Vec<_>>(),
            &units
                .iter()
                .map(|u| u.greedy_target.0.as_slice())
                .collect::<Vec<_>>(),
            dev,
        )?;
        // Twin-major: every twin 0, then every twin 1.
        let twins = |k: usize| units.iter().map(move |u| (u, k));
        let both = || twins(0).chain(twins(1));
        let (critics_apart, pevfas_apart) = e.families_apart();
        let load = |apart: bool| match apart {
            true => TrainedStack::load_members,
            false => TrainedStack::load,
        };
        let critic = load(critics_apart)(
            Stack::of_mlp(&e.nets.critic, 2 * n, "CCQD critics"),
            &both()
                .map(|(u, k)| u.q.online[k].0.as_slice())
                .collect::<Vec<_>>(),
            &both().map(|(u, k)| &u.q.adam[k]).collect::<Vec<_>>(),
            &both()
                .map(|(u, k)| u.q.target[k].0.as_slice())
                .collect::<Vec<_>>(),
            dev,
        )?;
        let pevfa = match e.pevfa_in_use() {
            Some(pv) => Some(load(pevfas_apart)(
                Stack::new(pv.shapes(), 2 * n, "CCQD PeVFAs"),
                &both()
                    .map(|(u, k)| u.pevfa[k].0.as_slice())
                    .collect::<Vec<_>>(),
                &both().map(|(u, k)| &u.pevfa_adam[k]).collect::<Vec<_>>(),
                &both()
                    .map(|(u, k)| u.pevfa_target[k].0.as_slice())
                    .collect::<Vec<_>>(),
                dev,
            )?),
            None => None,
        };
        let mlp = |f: &TrainedStack, mlp: &crate::nn::Mlp, trained: bool| {
            let vb = match trained {
                true => f.online.params.trainable(),
                false => f.online.params.frozen(),
            };
            f.stack.build_mlp(mlp, &vb)
        };
        let target =
            |f: &TrainedStack, m: &crate::nn::Mlp| f.stack.build_mlp(m, &f.target().frozen());
        let critic_frozen = mlp(&critic, &e.nets.critic, false)?;
        let pevfa_nets = match (&pevfa, e.pevfa_in_use()) {
            (Some(f), Some(pv)) => Some((
                StackedPevfa::build(pv, &f.stack, &f.online.params.trainable())?,
                StackedPevfa::build(pv, &f.stack, &f.target().frozen())?,
                StackedPevfa::build(pv, &f.stack, &f.online.params.frozen())?,
            )),
            _ => None,
        };
        let (pevfa_net, pevfa_target_net, pevfa_frozen) = match pevfa_nets {
            Some((a, b, c)) => (Some(a), Some(b), Some(c)),
            None => (None, None, None),
        };
        Ok(StackedUnits {
            n,
            critics_apart,
            pevfas_apart,
            rep_net: mlp(&rep, &split.rep, true)?,
            rep_target_net: target(&rep, &split.rep)?,
            greedy_net: mlp(&greedy, &split.dec, true)?,
            greedy_target_net: target(&greedy, &split.dec)?,
            critic_net: mlp(&critic, &e.nets.critic, true)?,
            critic_target_net: target(&critic, &e.nets.critic)?,
            q1: critic_frozen.narrow(0, n)?,
            pevfa_net,
            pevfa_target_net,
            pevfa_frozen,
            rep,
            greedy,
            critic,
            pevfa,
        })
    }

    /// Writes every member back to its unit, or nothing if any family
    /// diverged.
    pub fn store(&self, units: &mut [RepUnit]) -> Result<()> {
        let n = self.n;
        let rep_of = |m: usize| format!("representation {m}'s");
        let twin_of = |m: usize| format!("twin {} of representation {}", m / n + 1, m % n);
        let (rep, rep_adam, rep_target) = self.rep.read(rep_of)?;
        let (greedy, greedy_adam, greedy_target) = self.greedy.read(rep_of)?;
        let (q, q_adam, q_target) = self.critic.read(twin_of)?;
        let pevfa = self.pevfa.as_ref().map(|p| p.read(twin_of)).transpose()?;
        let (rep, greedy, q) = (rep.into_iter(), greedy.into_iter(), q);
        for ((((i, u), rep), (ra, rt)), (greedy, (ga, gt))) in units
            .iter_mut()
            .enumerate()
            .zip(rep)
            .zip(rep_adam.into_iter().zip(rep_target))
            .zip(
                greedy
                    .into_iter()
                    .zip(greedy_adam.into_iter().zip(greedy_target)),
            )
        {
            u.rep.0 = rep;
            u.rep_adam = ra;
            u.rep_target.0 = rt;
            u.greedy.0 = greedy;
            u.greedy_adam = ga;
            u.greedy_target.0 = gt;
            for k in 0..2 {
                u.q.online[k].0.clone_from(&q[k * n + i]);
                u.q.adam[k] = q_adam[k * n + i].clone();
                u.q.target[k].0.clone_from(&q_target[k * n + i]);
                if let Some((p, pa, pt)) = &pevfa {
                    u.pevfa[k].0.clone_from(&p[k * n + i]);
                    u.pevfa_adam[k] = pa[k * n + i].clone();
                    u.pevfa_target[k].0.clone_from(&pt[k * n + i]);
                }
            }
        }
        Ok(())
    }
}

/// The archive's decision parts at a `tell`, stacked and frozen: one
/// member per filled cell, with `chi`'s rows of each.
pub struct StackedCells {
    net: StackedMlpNet,
    /// `[cells, A, h + 1]`.
    rows: Tensor,
    /// Each cell's member (`None`: empty).
    member: Vec<Option<u32>>,
    dev: Device,
}

impl StackedCells {
    pub fn new(archive: &Archive, split: &PolicySplit, dev: &Device) -> Result<Self> {
        let decs: Vec<&[f32]> = archive
            .elites()
            .map(|(_, e)| split.parts(&e.params).1)
            .collect();
        let mut member = vec![None; archive.num_slots()];
        for (k, (c, _)) in archive.elites().enumerate() {
            member[c] = Some(k as u32);
        }
        let stack = Stack::of_mlp(&split.dec, decs.len(), "archive decision part");
        let net = stack.build_mlp(
            &split.dec,
            &constants(&stack.shapes(), &stack.join(&decs)?, dev)?,
        )?;
        let rows = stacked_chi_rows(net.last()?)?.contiguous()?;
        Ok(StackedCells {
            net,
            rows,
            member,
            dev: dev.clone(),
        })
    }

    /// The members of `cells`, as a u32 tensor.
    fn ids(&self, cells: impl Iterator<Item = usize>) -> Result<Tensor> {
        let ids = cells
            .map(|c| match self.member.get(c).copied().flatten() {
                Some(m) => Ok(m),
                None => candle_core::bail!("sampled cell {c} is empty"),
            })
            .collect::<Result<Vec<u32>>>()?;
        let k = ids.len();
        Tensor::from_vec(ids, k, &self.dev)
    }
}

/// Each member's `chi_rows` (`pevfa::chi_rows`) of its last layer `[W^T,
/// b^T]`: `[n, A, h + 1]`.
fn stacked_chi_rows(last: &StackedDense) -> Result<Tensor> {
    cat(&[&last.w.transpose(1, 2)?, &last.b.transpose(1, 2)?], 2)
}

/// An error unless every representation of `reps` is one of the `n`: a
/// gather off the CPU does not check its ids.
fn in_range(mut reps: impl Iterator<Item = usize>, n: usize) -> Result<()> {
    match reps.find(|&r| r >= n) {
        Some(r) => candle_core::bail!("representation {r} of {n}"),
        None => Ok(()),
    }
}

/// `range` as a u32 tensor of member ids.
fn ids(range: impl Iterator<Item = usize>, dev: &Device) -> Result<Tensor> {
    let v: Vec<u32> = range.map(|i| i as u32).collect();
    let k = v.len();
    Tensor::from_vec(v, k, dev)
}

impl CcqdEmitter {
    /// Whether the critics and whether the PeVFAs step apart (some members
    /// of the family do not step when others do: the ablations).
    pub(super) fn families_apart(&self) -> (bool, bool) {
        (
            self.cfg.single_critic,
            self.cfg.single_pevfa || self.cfg.pevfa_steps_only_when_paired,
        )
    }

    /// The members `serving(i)` of the pairs' representations `reps` (the
    /// critic or PeVFA each one reads): `reps` itself where every
    /// representation reads its own.
    fn serving(
        &self,
        reps: &Tensor,
        pairs: &[(usize, usize)],
        serving: fn(&Self, usize) -> usize,
        dev: &Device,
    ) -> Result<Tensor> {
        match pairs.iter().all(|&(_, r)| serving(self, r) == r) {
            true => Ok(reps.clone()),
            false => ids(pairs.iter().map(|&(_, r)| serving(self, r)), dev),
        }
    }

    /// Whether this `tell` trains on stacks: off the CPU (or when a test
    /// asks), if each family that steps together has one step count and
    /// rate (it has, unless a state was edited by hand).
    pub(super) fn stacks(&self, units: &[RepUnit]) -> bool {
        // Every optimiser of a family at one step count and rate.
        let together = |of: &dyn Fn(&RepUnit) -> Vec<&Adam>| {
            let all: Vec<&Adam> = units.iter().flat_map(of).collect();
            all.windows(2)
                .all(|w| (w[0].step, w[0].lr) == (w[1].step, w[1].lr))
        };
        // Families that step apart (the ablations) keep each member's.
        let (critics_apart, pevfas_apart) = self.families_apart();
        self.nets.stacked
            && together(&|u| vec![&u.rep_adam])
            && together(&|u| vec![&u.greedy_adam])
            && (critics_apart || together(&|u| u.q.adam.iter().collect()))
            && (pevfas_apart || together(&|u| u.pevfa_adam.iter().collect()))
    }

    /// One training step of every representation on the stacks (the
    /// phases of `train.rs`).
    pub(super) fn stacked_train_step(
        &self,
        u: &mut StackedUnits,
        cells: &StackedCells,
        step: &Step,
    ) -> Result<()> {
        let (n, b) = (u.n, step.batch);
        let paired = step.pevfa.pairs.iter().chain(&step.rep.pairs);
        in_range(paired.map(|&(_, r)| r), n)?;
        let obs = per_member(&b.obs, n)?;
        // Phase 1: actor gradients from the critics as they were before this step.
        let actor_grads = match step.actor_step {
            true => Some(self.actor_loss(u, cells, step, &obs)?.backward()?),
            false => None,
        };
        // Phase 2: PeVFAs and critics, on each representation's target features of s'.
        let next_obs = per_member(&b.next_obs, n)?;
        let next_h = u.rep_target_net.forward(&next_obs)?;
        if u.pevfa.is_some() {
            self.stacked_pevfa_update(u, cells, step, &next_h)?;
        }
        // A critic that does not train (`single_critic`) draws no noise:
        // zeros in its place, and it takes no step.
        let active: Vec<bool> = (0..n).map(|i| step.noise.trains(i)).collect();
        if !u.critics_apart && active.contains(&false) {
            candle_core::bail!("a critic drew no target noise, but every critic trains");
        }
        let next_a = smoothed_action(
            &self.td3,
            &u.greedy_target_net.forward(&next_h)?,
            &step.noise.critics(n)?,
        )?;
        let next_q = u
            .critic_target_net
            .forward(&twice(&obs_actions(&next_obs, &next_a)?)?)?;
        let y = twice(&bellman(&self.td3, b, &b.rewards, &twin_min(&next_q)?)?)?;
        let q = u
            .critic_net
            .forward(&per_member(&b.obs_actions()?, 2 * n)?)?;
        let grads = regression_losses(&q, &b.not_truncated, &y)?.backward()?;
        match u.critics_apart {
            true => {
                let both: Vec<bool> = active.iter().chain(&active).copied().collect();
                u.critic.step_members(&grads, self.td3.tau, &both)?
            }
            false => u.critic.step(&grads, self.td3.tau)?,
        }
        // Phase 3: the actors, then their targets.
        if let Some(g) = actor_grads {
            u.rep.step(&g, self.td3.tau)?;
            u.greedy.step(&g, self.td3.tau)?;
        }
        Ok(())
    }

    /// The actors' loss, summed over representations: each one's greedy
    /// loss `-mean Q1_i(s, G_i(rep_i(s)))` and, per pair `(cell, i)` of the
    /// representations' cell sample, `-mean V_i(s, d_cell(rep_i(s)))`.
    fn actor_loss(
        &self,
        u: &StackedUnits,
        cells: &StackedCells,
        step: &Step,
        obs: &Tensor,
    ) -> Result<Tensor> {
        let (rows, dev) = (step.batch.obs.dim(0)? as f64, &self.nets.device);
        let h = u.rep_net.forward(obs)?;
        // Under `single_critic` every representation reads critic 0's.
        let q1 = match u.critics_apart {
            true => {
                u.q1.select(&ids((0..u.n).map(|i| self.critic_of(i)), dev)?)?
            }
            false => u.q1.clone(),
        };
        let greedy = q1.forward(&obs_actions(obs, &u.greedy_net.forward(&h)?)?)?;
        let mut sum = greedy.sum_all()?;
        let pairs = &step.rep.pairs;
        if !pairs.is_empty() {
            let reps = ids(pairs.iter().map(|&(_, r)| r), dev)?;
            let cell_ids = cells.ids(pairs.iter().map(|&(c, _)| c))?;
            let actions = cells
                .net
                .select(&cell_ids)?
                .forward(&h.index_select(&reps, 0)?)?;
            let obs = per_member(&step.batch.obs, pairs.len())?;
            let values = match &u.pevfa_frozen {
                // P_1 of the paired representation (twin 0: members 0..n).
                Some(p) => {
                    let p = p.select(&self.serving(&reps, pairs, Self::pevfa_of, dev)?)?;
                    let chi = p.chi(&cells.rows.index_select(&cell_ids, 0)?)?;
                    p.head.forward(&obs_actions(&obs, &actions)?, &chi)?
                }
                None => {
                    u.q1.select(&self.serving(&reps, pairs, Self::critic_of, dev)?)?
                        .forward(&obs_actions(&obs, &actions)?)?
                }
            };
            sum = (sum + values.sum_all()?)?;
        }
        sum.affine(-1.0 / rows, 0.0)
    }

    /// The twin PeVFAs' TD update over the PeVFA sample's terms, all terms
    /// as one stacked batch: term `j` (cell `c`, representation `r`)
    /// regresses `P_k,r(s, a, chi_k,r(d_c))` to `r + (1 - done) * discount
    /// * min_k P'_k,r(s', a'_j, chi'_k,r(d_c))`, `a'_j` the smoothed
    /// `d_c(rep'_r(s'))` with the term's own noise. Every PeVFA steps.
    fn stacked_pevfa_update(
        &self,
        u: &mut StackedUnits,
        cells: &StackedCells,
        step: &Step,
        next_h: &Tensor,
    ) -> Result<()> {
        let (Some(family), Some(online), Some(target)) =
            (u.pevfa.as_mut(), &u.pevfa_net, &u.pevfa_target_net)
        else {
            candle_core::bail!("a PeVFA update without live PeVFAs");
        };
        let (n, b, pairs) = (u.n, step.batch, &step.pevfa.pairs);
        let dev = &self.nets.device;
        // The PeVFAs `train.rs` steps (both twins of each).
        let active: Vec<bool> = (0..2 * n)
            .map(|m| self.trains_pevfa(m % n, pairs))
            .collect();
        if pairs.is_empty() {
            return match u.pevfas_apart {
                true => family.step_members_without_gradient(self.td3.tau, &active),
                false => family.step_without_gradient(self.td3.tau),
            };
        }
        let j = pairs.len();
        let reps = ids(pairs.iter().map(|&(_, r)| r), dev)?;
        // Both twins of each term's PeVFA, twin-major.
        let twins = ids(
            (0..2).flat_map(|k| pairs.iter().map(move |&(_, r)| k * n + self.pevfa_of(r))),
            dev,
        )?;
        let cell_ids = cells.ids(pairs.iter().map(|&(c, _)| c))?;
        let rows = cells.rows.index_select(&twice(&cell_ids)?, 0)?;
        let next_a = smoothed_action(
            &self.td3,
            &cells
                .net
                .select(&cell_ids)?
                .forward(&next_h.index_select(&reps, 0)?)?,
            &step.noise.terms()?,
        )?;
        let t = target.select(&twins)?;
        let next_sa = twice(&obs_actions(&per_member(&b.next_obs, j)?, &next_a)?)?;
        let next_q = t.head.forward(&next_sa, &t.chi(&rows)?)?;
        let y = twice(&bellman(&self.td3, b, &b.rewards, &twin_min(&next_q)?)?)?;
        // `[s, a] W_x` is the same for every term of one PeVFA: once per member.
        let sa_w = batched_matmul(&per_member(&b.obs_actions()?, 2 * n)?, &online.head.first.w)?;
        let on = online.select(&twins)?;
        let q = on
            .head
            .forward_from(&sa_w.index_select(&twins, 0)?, &on.chi(&rows)?)?;
        let grads = regression_losses(&q, &b.not_truncated, &y)?.backward()?;
        match u.pevfas_apart {
            true => family.step_members(&grads, self.td3.tau, &active),
            false => family.step(&grads, self.td3.tau),
        }
    }
}

impl CcqdEmitter {
    /// `pg_offspring`'s children with every job's decision part in one
    /// stack: per PG step one pass of the jobs' frozen representations
    /// (job `k`'s through its representation's), of the stacked decision
    /// parts and of the frozen values (job `k`'s through its
    /// representation's PeVFA `P_1`, with `chi` of its own live decision
    /// part, or its `Q_1`), and one Adam step of the stack. Each job's
    /// minibatches are `pg_offspring`'s: `obs[step]` is `[batch, O]`
    /// shared by every job or `[jobs, batch, O]`, one stream each.
    /// Returns each job's trained decision part.
    pub(super) fn stacked_pg_decisions(
        &self,
        split: &PolicySplit,
        units: &[RepUnit],
        parents: &[&[f32]],
        jobs: &[(usize, usize)],
        obs: &[Tensor],
    ) -> Result<Vec<Vec<f32>>> {
        let (j, dev) = (jobs.len(), &self.nets.device);
        in_range(jobs.iter().map(|&(_, r)| r), units.len())?;
        let frozen = |what, shapes: crate::nn::Shapes, members: Vec<&[f32]>| {
            let stack = Stack::new(shapes, j, what);
            let vb = constants(&stack.shapes(), &stack.join(&members)?, dev)?;
            Ok::<_, candle_core::Error>((stack, vb))
        };
        let (rep_stack, vb) = frozen(
            "CCQD representation",
            split.rep.shapes(),
            jobs.iter()
                .map(|&(_, r)| units[r].rep.0.as_slice())
                .collect(),
        )?;
        let rep = rep_stack.build_mlp(&split.rep, &vb)?;
        let value = match self.pevfa_in_use() {
            Some(pv) => {
                let members = jobs
                    .iter()
                    .map(|&(_, r)| units[self.pevfa_of(r)].pevfa[0].0.as_slice());
                let (stack, vb) = frozen("CCQD PeVFA", pv.shapes(), members.collect())?;
                FrozenValues::Pevfa(StackedPevfa::build(pv, &stack, &vb)?)
            }
            None => {
                let critic = &self.nets.critic;
                let members = jobs
                    .iter()
                    .map(|&(_, r)| units[self.critic_of(r)].q.online[0].0.as_slice());
                let (stack, vb) = frozen("CCQD critic", critic.shapes(), members.collect())?;
                FrozenValues::Critic(stack.build_mlp(critic, &vb)?)
            }
        };
        let stack = Stack::of_mlp(&split.dec, j, "CCQD PG offspring");
        let adam = Adam::new(split.dec.num_params(), self.pg_lr);
        let mut decs = Trainable::load_stack(&stack, parents, &vec![&adam; j], dev)?;
        let net = stack.build_mlp(&split.dec, &decs.params.trainable())?;
        for obs in obs {
            let (obs, rows) = match obs.rank() {
                2 => (per_member(obs, j)?, obs.dim(0)?),
                _ => (obs.clone(), obs.dim(1)?),
            };
            let actions = net.forward(&rep.forward(&obs)?)?;
            let sa = obs_actions(&obs, &actions)?;
            let v = match &value {
                FrozenValues::Pevfa(p) => p
                    .head
                    .forward(&sa, &p.chi(&stacked_chi_rows(net.last()?)?)?)?,
                FrozenValues::Critic(q) => q.forward(&sa)?,
            };
            let grads = v.sum_all()?.affine(-1.0 / rows as f64, 0.0)?.backward()?;
            decs.step(&grads)?;
        }
        decs.check_members(&stack)?;
        stack.split(&decs.flat()?)
    }
}

/// Each job's frozen value network, stacked.
enum FrozenValues {
    Pevfa(StackedPevfa),
    Critic(StackedMlpNet),
}
