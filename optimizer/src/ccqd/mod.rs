//! CCQD (Xue et al., ICLR 2024; spec section 4): policies cut into a
//! representation (shared by many elites) and a decision part, coevolved.
//!
//! Per generation:
//! * tell: written cells take their offspring's representation; transitions
//!   go to the replay buffer; survivor selection of representations
//!   ([`reps`]); then `train_steps` steps, each on one minibatch shared by
//!   every update: per representation `i` a twin TD3 critic `Q_i`, a twin
//!   PeVFA `P_i`, a greedy decision part `G_i`, and the representation
//!   itself (from the greedy loss and the PeVFA loss of sampled decision
//!   parts paired with it). Actor gradients are taken before the step's
//!   critic updates. The per-representation work runs in parallel, one
//!   representation per task.
//! * ask: PG offspring (archive decision parts paired with a
//!   representation, trained on `-P(s, pi(s), chi)`), the greedy policies
//!   `(rep_i, G_i)`, and Iso-LineDD offspring of full stored policies.
//!
//! Ablations are config flags (`CcqdConfig`): the split point, the number
//! of representations, fixed pairing, no survivor check, a single TD3
//! critic, a single PeVFA, no PeVFA.

pub mod pevfa;
pub mod reps;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::archive::{AddStatus, Archive};
use crate::config::{CcqdConfig, Pairing, RunConfig};
use crate::emitter::{Emitter, EmitterError, EmitterState, Feedback};
use crate::nn::{soft_update, Activation, Adam, Mlp, Tape};
use crate::policy::MlpLayout;
use crate::replay::{Batch, ReplayBuffer};
use crate::td3::{
    critic_loss_and_grad, policy_loss_and_grad, td_targets, Nets, Param, Td3Config, TwinCritic,
    Workspace,
};
use crate::variation::iso_line_dd;
use pevfa::{Pevfa, PevfaTape, PolicySplit};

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

pub struct CcqdEmitter {
    cfg: CcqdConfig,
    td3: Td3Config,
    pg_lr: f32,
    batch_size: usize,
    iso_sigma: f32,
    line_sigma: f32,
    layout: MlpLayout,
    split: Result<PolicySplit, String>,
    nets: Nets,
    pevfa: Option<Pevfa>,
}

impl CcqdEmitter {
    pub fn new(config: &RunConfig, layout: &MlpLayout) -> Self {
        let split = PolicySplit::new(layout, config.ccqd.split);
        let mut nets = Nets::new(layout, &config.td3.critic_hidden);
        // code: the per-representation critics use leaky-ReLU 0.01
        nets.critic = Mlp::new(
            nets.critic.sizes.clone(),
            Activation::LeakyRelu(0.01),
            Activation::Linear,
        );
        let pevfa = split.as_ref().ok().map(|s| {
            Pevfa::new(
                s,
                layout.obs_dim(),
                &config.ccqd.encoder_hidden,
                &config.ccqd.pevfa_hidden,
            )
        });
        CcqdEmitter {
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
        }
    }

    fn split(&self) -> Result<&PolicySplit, EmitterError> {
        self.split
            .as_ref()
            .map_err(|e| EmitterError::Layout(e.clone()))
    }

    /// Offspring counts: (Iso-LineDD, PG, greedy).
    pub fn composition(&self) -> (usize, usize, usize) {
        let greedy = if self.cfg.greedy { self.cfg.n_reps } else { 0 };
        let pg = self.cfg.pg_offspring;
        (self.batch_size.saturating_sub(pg + greedy), pg, greedy)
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

    fn pair(&self, assoc: Option<u32>, rng: &mut impl Rng) -> usize {
        match (self.cfg.pairing, assoc) {
            (Pairing::Fixed, Some(a)) => a as usize,
            _ => rng.random_range(0..self.cfg.n_reps),
        }
    }
}

/// `-mean V(s, pi_{rep, dec}(s))` through the PeVFA (with `chi(dec)`) or a
/// plain critic: gradients for the representation and/or the decision part.
#[allow(clippy::too_many_arguments)]
fn policy_value_grads(
    split: &PolicySplit,
    nets: &Nets,
    value: Value<'_>,
    rep: &[f32],
    dec: &[f32],
    obs: &[f32],
    ws: &mut PolicyWs,
    want_rep: bool,
) -> (Vec<f32>, Vec<f32>) {
    let batch = obs.len() / nets.obs_dim;
    split.rep.forward(rep, obs, batch, &mut ws.rep);
    let h = ws.rep.output().to_vec();
    split.dec.forward(dec, &h, batch, &mut ws.dec);
    let actions = ws.dec.output().to_vec();
    let d_q = vec![-1.0 / batch as f32; batch];
    let (d_actions, d_rows) = match value {
        Value::Pevfa(pv, params) => {
            pv.chi(params, split, dec, &mut ws.pevfa);
            pv.value(params, obs, &actions, &mut ws.pevfa);
            let (da, dr) = pv.backward(params, &mut ws.pevfa, &d_q, None);
            (da, Some(dr))
        }
        Value::Critic(q) => {
            crate::td3::q_values(nets, q, obs, &actions, &mut ws.td3);
            let da = crate::td3::d_actions(nets, q, &d_q, &mut ws.td3);
            (da, None)
        }
    };
    let mut g_dec = vec![0.0; dec.len()];
    let mut d_h = Vec::new();
    split.dec.backward(
        dec,
        &mut ws.dec,
        &d_actions,
        Some(&mut g_dec),
        want_rep.then_some(&mut d_h),
    );
    if let Some(dr) = d_rows {
        split.add_rows_grad(&dr, &mut g_dec);
    }
    let mut g_rep = Vec::new();
    if want_rep {
        g_rep = vec![0.0; rep.len()];
        split
            .rep
            .backward(rep, &mut ws.rep, &d_h, Some(&mut g_rep), None);
    }
    (g_rep, g_dec)
}

/// What values a policy: a PeVFA (network, params) or a plain critic's params.
#[derive(Clone, Copy)]
enum Value<'a> {
    Pevfa(&'a Pevfa, &'a [f32]),
    Critic(&'a [f32]),
}

#[derive(Default)]
struct PolicyWs {
    rep: Tape,
    dec: Tape,
    pevfa: PevfaTape,
    td3: Workspace,
}

impl CcqdEmitter {
    fn value_of<'a>(&'a self, units: &'a [RepUnit], i: usize) -> Value<'a> {
        match (&self.pevfa, self.cfg.pevfa) {
            (Some(pv), true) => Value::Pevfa(pv, &units[self.pevfa_of(i)].pevfa[0].0),
            _ => Value::Critic(&units[self.critic_of(i)].q.online[0].0),
        }
    }

    /// One training step on `batch` (spec section 4, step 3); `pairs` are
    /// (cell, representation) of the sampled decision parts, `by_cell` the
    /// archive's policies by cell.
    fn train_step(
        &self,
        s: &mut CcqdState,
        by_cell: &[Option<&[f32]>],
        batch: &Batch,
        pairs: &[(usize, usize)],
        noise: &[f32],
        actor_step: bool,
    ) -> Result<(), EmitterError> {
        let split = self.split()?;
        let n = self.cfg.n_reps;
        let elites: Vec<&[f32]> = pairs
            .iter()
            .map(|&(cell, _)| by_cell[cell].expect("sampled cells are filled"))
            .collect();
        // Phase 1: actor gradients from the critics as they were before this step.
        let units = &s.units;
        let actor_grads: Vec<Option<(Vec<f32>, Vec<f32>)>> = (0..n)
            .into_par_iter()
            .map_init(PolicyWs::default, |ws, i| {
                if !actor_step {
                    return None;
                }
                let u = &units[i];
                let theta = split.join(&u.rep.0, &u.greedy.0);
                let mut g = vec![0.0; theta.len()];
                policy_loss_and_grad(
                    &self.nets,
                    &theta,
                    &units[self.critic_of(i)].q.online[0].0,
                    &batch.obs,
                    &mut ws.td3,
                    &mut g,
                );
                let (g_rep, g_greedy) = g.split_at(split.rep_len());
                let mut g_rep = g_rep.to_vec();
                for (j, &(_, r)) in pairs.iter().enumerate() {
                    if r != i {
                        continue;
                    }
                    let (_, dec) = split.parts(elites[j]);
                    let (gr, _) = policy_value_grads(
                        split,
                        &self.nets,
                        self.value_of(units, i),
                        &u.rep.0,
                        dec,
                        &batch.obs,
                        ws,
                        true,
                    );
                    g_rep.iter_mut().zip(&gr).for_each(|(a, b)| *a += b);
                }
                Some((g_rep, g_greedy.to_vec()))
            })
            .collect();
        let rep_targets: Vec<Vec<f32>> = s.units.iter().map(|u| u.rep_target.0.clone()).collect();
        // Phase 2: every representation's updates, in parallel.
        s.units
            .par_iter_mut()
            .zip(actor_grads)
            .enumerate()
            .for_each_init(
                || (Workspace::default(), PevfaTape::default(), Tape::default()),
                |(ws, pt, tape), (i, (u, grads))| {
                    if let (Some(pv), true) = (&self.pevfa, self.cfg.pevfa) {
                        if !self.cfg.single_pevfa || i == 0 {
                            let group: Vec<usize> = (0..pairs.len())
                                .filter(|&j| self.pevfa_of(pairs[j].1) == i)
                                .collect();
                            self.pevfa_update(
                                pv,
                                split,
                                u,
                                &group,
                                pairs,
                                &elites,
                                &rep_targets,
                                batch,
                                noise,
                                pt,
                                tape,
                            );
                        }
                    }
                    if !self.cfg.single_critic || i == 0 {
                        let target_actor = split.join(&u.rep_target.0, &u.greedy_target.0);
                        let y = td_targets(
                            &self.nets,
                            &self.td3,
                            &target_actor,
                            [&u.q.target[0].0, &u.q.target[1].0],
                            batch,
                            noise,
                            ws,
                        );
                        let mut g = vec![0.0; self.nets.critic.num_params()];
                        for k in 0..2 {
                            critic_loss_and_grad(
                                &self.nets,
                                &u.q.online[k].0,
                                batch,
                                &y,
                                ws,
                                &mut g,
                            );
                            u.q.adam[k].update(&mut u.q.online[k].0, &g);
                            soft_update(&mut u.q.target[k].0, &u.q.online[k].0, self.td3.tau);
                        }
                    }
                    if let Some((g_rep, g_greedy)) = grads {
                        u.rep_adam.update(&mut u.rep.0, &g_rep);
                        u.greedy_adam.update(&mut u.greedy.0, &g_greedy);
                        soft_update(&mut u.rep_target.0, &u.rep.0, self.td3.tau);
                        soft_update(&mut u.greedy_target.0, &u.greedy.0, self.td3.tau);
                    }
                },
            );
        s.train_steps += 1;
        Ok(())
    }

    /// TD update of unit `u`'s twin PeVFA over the decision parts `group`
    /// (indices into `pairs`), each with its paired target representation.
    #[allow(clippy::too_many_arguments)]
    fn pevfa_update(
        &self,
        pv: &Pevfa,
        split: &PolicySplit,
        u: &mut RepUnit,
        group: &[usize],
        pairs: &[(usize, usize)],
        elites: &[&[f32]],
        rep_targets: &[Vec<f32>],
        batch: &Batch,
        noise: &[f32],
        pt: &mut PevfaTape,
        tape: &mut Tape,
    ) {
        if group.is_empty() {
            return;
        }
        let b = batch.size;
        let mut grads = [vec![0.0; pv.num_params()], vec![0.0; pv.num_params()]];
        let mut g = vec![0.0; pv.num_params()];
        for &j in group {
            let (_, dec) = split.parts(elites[j]);
            let target_policy = split.join(&rep_targets[pairs[j].1], dec);
            split.full.forward(&target_policy, &batch.next_obs, b, tape);
            let next_a: Vec<f32> = tape
                .output()
                .iter()
                .zip(noise)
                .map(|(a, e)| {
                    (a + e.clamp(-self.td3.noise_clip, self.td3.noise_clip)).clamp(-1.0, 1.0)
                })
                .collect();
            let next_q: Vec<Vec<f32>> = u
                .pevfa_target
                .iter()
                .map(|t| {
                    pv.chi(&t.0, split, dec, pt);
                    pv.value(&t.0, &batch.next_obs, &next_a, pt)
                })
                .collect();
            for (online, grad) in u.pevfa.iter().zip(grads.iter_mut()) {
                pv.chi(&online.0, split, dec, pt);
                let q = pv.value(&online.0, &batch.obs, &batch.actions, pt);
                let d_q: Vec<f32> = (0..b)
                    .map(|r| {
                        let y = self.td3.reward_scale * batch.rewards[r]
                            + (1.0 - batch.dones[r])
                                * self.td3.discount
                                * next_q[0][r].min(next_q[1][r]);
                        2.0 * (q[r] - y) * (1.0 - batch.truncations[r]) / b as f32
                    })
                    .collect();
                pv.backward(&online.0, pt, &d_q, Some(&mut g));
                grad.iter_mut().zip(&g).for_each(|(a, x)| *a += x);
            }
        }
        let RepUnit {
            pevfa,
            pevfa_target,
            pevfa_adam,
            ..
        } = u;
        for ((p, t), (adam, grad)) in pevfa
            .iter_mut()
            .zip(pevfa_target.iter_mut())
            .zip(pevfa_adam.iter_mut().zip(&grads))
        {
            adam.update(&mut p.0, grad);
            soft_update(&mut t.0, &p.0, self.td3.tau);
        }
    }
}

impl Emitter for CcqdEmitter {
    fn init_state(&self, rng: &mut ChaCha8Rng) -> EmitterState {
        let Ok(split) = self.split() else {
            // Reported by the first `initial`/`ask` as a typed error.
            return EmitterState::Ccqd(Box::new(CcqdState {
                units: Vec::new(),
                buffer: ReplayBuffer::new(1, 1, 1),
                assoc: Vec::new(),
                pending: Vec::new(),
                train_steps: 0,
            }));
        };
        let units = (0..self.cfg.n_reps)
            .map(|_| {
                let rep = split.rep.init(rng);
                let greedy = split.dec.init(rng);
                let (pev, pev_t): ([Param; 2], [Param; 2]) = match &self.pevfa {
                    Some(pv) => {
                        let (a, b) = (pv.init(rng), pv.init(rng));
                        ([Param(a.clone()), Param(b.clone())], [Param(a), Param(b)])
                    }
                    None => (
                        [Param(vec![]), Param(vec![])],
                        [Param(vec![]), Param(vec![])],
                    ),
                };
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
        EmitterState::Ccqd(Box::new(CcqdState {
            units,
            buffer: ReplayBuffer::new(
                self.cfg.replay_capacity,
                self.layout.obs_dim(),
                self.layout.act_dim(),
            ),
            assoc: Vec::new(),
            pending: Vec::new(),
            train_steps: 0,
        }))
    }

    /// `n_reps` random representations, each used by a block of the `n`
    /// random decision parts (association `[0, 0, .., 1, ..]`); greedy part
    /// `i` starts as the decision part of the first policy using `i`.
    fn initial(
        &self,
        state: &mut EmitterState,
        _layout: &MlpLayout,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let split = self.split()?;
        let s = state.as_ccqd()?;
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
        state: &mut EmitterState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let split = self.split()?;
        let s = state.as_ccqd()?;
        let filled: Vec<(usize, &[f32])> = archive
            .elites()
            .map(|(c, e)| (c, e.params.as_slice()))
            .collect();
        if filled.is_empty() {
            return Err(EmitterError::Layout("ask on an empty archive".into()));
        }
        s.assoc.resize(archive.num_cells(), None);
        let (n_iso, n_pg, n_greedy) = self.composition();
        let mut offspring = Vec::with_capacity(n_iso + n_pg + n_greedy);
        let mut assoc = Vec::with_capacity(offspring.capacity());
        // Iso-LineDD on full stored policies; association = parent 1's.
        let jobs: Vec<(usize, usize, u64)> = (0..n_iso)
            .map(|_| {
                let a = rng.random_range(0..filled.len());
                let b = rng.random_range(0..filled.len());
                (a, b, rng.random::<u64>())
            })
            .collect();
        for &(a, _, _) in &jobs {
            let cell = filled[a].0;
            assoc
                .push(s.assoc[cell].unwrap_or_else(|| rng.random_range(0..self.cfg.n_reps) as u32));
        }
        offspring.extend(
            jobs.par_iter()
                .map(|&(a, b, seed)| {
                    iso_line_dd(
                        filled[a].1,
                        filled[b].1,
                        self.iso_sigma,
                        self.line_sigma,
                        &mut ChaCha8Rng::seed_from_u64(seed),
                    )
                })
                .collect::<Vec<_>>(),
        );
        // PG on decision parts, each paired with a (frozen) representation.
        let pg_jobs: Vec<(usize, usize, u64)> = (0..n_pg)
            .map(|_| {
                let a = rng.random_range(0..filled.len());
                let r = self.pair(s.assoc[filled[a].0], rng);
                (a, r, rng.random::<u64>())
            })
            .collect();
        let units = &s.units;
        let buffer = &s.buffer;
        let trained: Vec<Vec<f32>> = pg_jobs
            .par_iter()
            .map_init(
                || (PolicyWs::default(), Batch::default()),
                |(ws, batch), &(a, r, seed)| {
                    let (_, dec) = split.parts(filled[a].1);
                    let mut dec = dec.to_vec();
                    let rep = &units[r].rep.0;
                    if !buffer.is_empty() {
                        let mut rng = ChaCha8Rng::seed_from_u64(seed);
                        let mut adam = Adam::new(dec.len(), self.pg_lr);
                        for _ in 0..self.cfg.pg_steps {
                            buffer.sample_into(&mut rng, self.td3.batch_size, batch);
                            let (_, g) = policy_value_grads(
                                split,
                                &self.nets,
                                self.value_of(units, r),
                                rep,
                                &dec,
                                &batch.obs,
                                ws,
                                false,
                            );
                            adam.update(&mut dec, &g);
                        }
                    }
                    split.join(rep, &dec)
                },
            )
            .collect();
        offspring.extend(trained);
        assoc.extend(pg_jobs.iter().map(|&(_, r, _)| r as u32));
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
        state: &mut EmitterState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let s = state.as_ccqd()?;
        let archive = feedback.archive;
        s.assoc.resize(archive.num_cells(), None);
        for (k, (&status, &cell)) in feedback.statuses.iter().zip(feedback.cells).enumerate() {
            if status != AddStatus::NotAdded {
                s.assoc[cell] = s.pending.get(k).copied();
            }
        }
        s.buffer.push(&feedback.evaluation.transitions)?;
        let mut rng = ChaCha8Rng::seed_from_u64(rng.random());
        if self.cfg.survivor_check {
            let (k, replaced) = reps::survivor_selection(&mut s.assoc, self.cfg.n_reps, &mut rng);
            let source = s.units[k].clone();
            for i in replaced {
                s.units[i].copy_from(&source);
            }
        }
        if s.buffer.is_empty() || archive.filled() == 0 {
            return Ok(());
        }
        let filled: Vec<usize> = archive.elites().map(|(c, _)| c).collect();
        // Each filled cell's policy, looked up by cell, once for all steps.
        let mut by_cell: Vec<Option<&[f32]>> = vec![None; archive.num_cells()];
        for (c, e) in archive.elites() {
            by_cell[c] = Some(e.params.as_slice());
        }
        let mut batch = Batch::default();
        for step in 0..self.cfg.train_steps {
            s.buffer
                .sample_into(&mut rng, self.td3.batch_size, &mut batch);
            let noise: Vec<f32> = (0..self.td3.batch_size * self.layout.act_dim())
                .map(|_| self.td3.policy_noise * rng.sample::<f32, _>(StandardNormal))
                .collect();
            let pairs: Vec<(usize, usize)> = (0..self.cfg.pevfa_cells)
                .map(|_| {
                    let cell = filled[rng.random_range(0..filled.len())];
                    (cell, self.pair(s.assoc[cell], &mut rng))
                })
                .collect();
            let actor_step = (step as u64 + 1).is_multiple_of(self.cfg.actor_every.max(1) as u64);
            self.train_step(s, &by_cell, &batch, &pairs, &noise, actor_step)?;
        }
        Ok(())
    }
}

/// Cells per representation (`n_i`) of a CCQD run state, for `ccqd reps`.
pub fn representation_usage(state: &EmitterState) -> Option<Vec<usize>> {
    match state {
        EmitterState::Ccqd(s) => Some(reps::usage(&s.assoc, s.units.len())),
        _ => None,
    }
}

#[cfg(test)]
mod tests;
