//! Adam (Kingma & Ba) with bias correction, as optax's `adam`: beta
//! 0.9 / 0.999, eps 1e-8 outside the square root, no weight decay.
//!
//! [`Adam`] is the checkpointed state (flat moments, as the parameters);
//! [`Trainable`] is a network's parameters and moments on the device for
//! the length of a training call. On the CPU a step is one fused in-place
//! pass per tensor; elsewhere it is candle's element-wise ops, with no
//! read back to the host: a non-finite gradient there is found on the
//! device, turns every later step of its network (of a stack: of its
//! member) into none, and is reported when the parameters are read back
//! ([`Trainable::flat`], [`Trainable::store`], [`Trainable::check_members`]).

use candle_core::backprop::GradStore;
use std::cell::RefCell;

use candle_core::{CpuStorage, InplaceOp1, InplaceOp2, Layout, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

use super::params::{in_place_operands, serde_bytes_f32, ParamSet, Shapes};
use super::stacked::Stack;

/// Moments of one parameter vector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    pub lr: f32,
    pub step: u32,
    #[serde(with = "serde_bytes_f32")]
    m: Vec<f32>,
    #[serde(with = "serde_bytes_f32")]
    v: Vec<f32>,
}

const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;
const EPS: f32 = 1e-8;

/// Why a step is refused: its gradient holds a NaN or an infinity (off
/// the CPU the check sums the gradients, so finite ones summing past
/// f32's range are refused too, and the error comes when the parameters
/// are read back, with them as they were before that step).
pub const DIVERGED: &str = "training diverged: a gradient is NaN or infinite, so the network's Adam step was refused; the run stops before its next checkpoint, so the last one is intact (a smaller learning rate or bounded rewards usually cure it)";

impl Adam {
    /// Fresh state for `n` parameters.
    pub fn new(n: usize, lr: f32) -> Self {
        Adam {
            lr,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }
}

impl Adam {
    /// The step count and rate that the states of a [`Stack`]'s members
    /// share, for a stack that steps its members together
    /// ([`Trainable::load_members`] keeps each one's instead).
    fn shared_rate(stack: &Stack, members: &[&Adam]) -> Result<(f32, u32)> {
        let Some(first) = members.first() else {
            candle_core::bail!("{}: no optimiser states to stack", stack.what());
        };
        if let Some((k, a)) = members
            .iter()
            .enumerate()
            .find(|(_, a)| a.step != first.step || a.lr != first.lr)
        {
            candle_core::bail!(
                "{} {k}: its optimiser is at step {} with rate {}, member 0's at step {} with rate {}; a stack steps its members together",
                stack.what(),
                a.step,
                a.lr,
                first.step,
                first.lr
            );
        }
        Ok((first.lr, first.step))
    }
}

#[cfg(test)]
impl Adam {
    /// The first moment: the running mean of the gradients.
    pub(crate) fn first_moment(&self) -> &[f32] {
        &self.m
    }
}

/// A network's parameters with their Adam moments, live on a device.
pub struct Trainable {
    /// Read them (build networks on them); only the steps write them, since
    /// off the CPU the steps keep their own copy as rows.
    pub params: ParamSet,
    state: State,
    rates: Rates,
}

/// Adam's rate and step count.
enum Rates {
    /// The network's (or a stack's, whose members step together).
    Shared { lr: f32, step: u32 },
    /// Each member's own, for a stack whose members have their own rates
    /// and step apart ([`Trainable::load_members`]).
    PerMember(MemberRates),
}

struct MemberRates {
    lr: Vec<f32>,
    step: Vec<u32>,
}

impl MemberRates {
    /// Counts the `active` members' step and gives, per member, whether it
    /// steps, `lr / c1` and `1 / c2` (its own bias corrections), `[3, n]`
    /// on `dev`.
    fn advance(&mut self, active: &[bool], dev: &candle_core::Device) -> Result<Tensor> {
        let n = self.lr.len();
        if active.len() != n {
            candle_core::bail!("Adam: {} step flags for a stack of {n}", active.len());
        }
        let mut coefs = vec![0f32; 3 * n];
        for (i, &on) in active.iter().enumerate() {
            if !on {
                // Masked out: these values are never read.
                coefs[2 * n + i] = 1.0;
                continue;
            }
            self.step[i] += 1;
            let u = AdamUpdate::at(self.lr[i], self.step[i]);
            coefs[i] = 1.0;
            coefs[n + i] = u.lr / u.c1;
            coefs[2 * n + i] = 1.0 / u.c2;
        }
        Tensor::from_vec(coefs, (3, n), dev)
    }
}

/// The optimiser's state where its steps run. On the CPU the moments stay
/// flat host vectors, so that a step is one fused pass per tensor over
/// parameters, gradient and both moments (as the previous hand-written
/// Adam); elsewhere parameters and moments are device rows.
enum State {
    Host {
        m: Vec<f32>,
        v: Vec<f32>,
        /// Each tensor's range in the flat vectors.
        ranges: Vec<std::ops::Range<usize>>,
    },
    /// The parameters and moments as `[members, values]` matrices, member
    /// `i`'s row its own flat vector (a network alone is one member; a
    /// [`Stack`]'s are its members): the update, its masks and each
    /// member's divergence check are a few element-wise kernels and one
    /// row sum over the whole network, where they were a few per tensor
    /// (each a launch on a GPU); gathering the gradients and writing the
    /// parameters back is a copy or two per tensor. `p` is the parameters
    /// as the last step wrote them: only a step writes the variables, so
    /// they need no gathering.
    Device {
        p: Tensor,
        m: Tensor,
        v: Tensor,
        /// Each tensor's range in a member's row.
        ranges: Vec<std::ops::Range<usize>>,
        /// A u8 `[members, 1]`: 1 until a step's gradient of the member is
        /// non-finite, then 0, and every step after leaves the member's
        /// parameters and moments as they are.
        finite: Tensor,
    },
}

impl Trainable {
    /// `flat` (cut by `shapes`) with the moments of `adam`.
    pub fn load(
        shapes: &Shapes,
        flat: &[f32],
        adam: &Adam,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        Self::load_with(shapes, flat, adam, dev, dev.is_cpu())
    }

    /// As [`Self::load`], stepped by candle's element-wise ops on any
    /// device (and so with the divergence check of the paths off the CPU):
    /// what the paths off the CPU take, for tests on the CPU.
    #[cfg(test)]
    pub(crate) fn load_elementwise(
        shapes: &Shapes,
        flat: &[f32],
        adam: &Adam,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        Self::load_with(shapes, flat, adam, dev, false)
    }

    /// As [`Self::load`], with the CPU's fused step (`host`) or candle's
    /// element-wise ops (`!host`, which off the CPU is the only choice).
    fn load_with(
        shapes: &Shapes,
        flat: &[f32],
        adam: &Adam,
        dev: &candle_core::Device,
        host: bool,
    ) -> Result<Self> {
        let params = ParamSet::from_flat(shapes, flat, dev)?;
        if adam.m.len() != flat.len() || adam.v.len() != flat.len() {
            candle_core::bail!(
                "Adam state of {} / {} moments for {} parameters",
                adam.m.len(),
                adam.v.len(),
                flat.len()
            );
        }
        let ranges = ranges_of(shapes);
        let state = match host {
            true => State::Host {
                m: adam.m.clone(),
                v: adam.v.clone(),
                ranges,
            },
            false => State::on_device(flat, &adam.m, &adam.v, 1, ranges, dev)?,
        };
        Ok(Trainable {
            params,
            state,
            rates: Rates::Shared {
                lr: adam.lr,
                step: adam.step,
            },
        })
    }

    /// The members `members` of `stack` (flat, each in the member's layout)
    /// as one network in the stack's layout, stepped together by candle's
    /// element-wise ops at the one step count and rate their optimiser
    /// states `adams` share (an error otherwise); each member's divergence
    /// is its own ([`Self::check_members`]).
    pub fn load_stack(
        stack: &Stack,
        members: &[&[f32]],
        adams: &[&Adam],
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let (lr, step) = Adam::shared_rate(stack, adams)?;
        Self::load_stack_with(stack, members, adams, Rates::Shared { lr, step }, dev)
    }

    /// The members `members` of `stack` (flat, each in the member's layout)
    /// as one network in the stack's layout, each with its own optimiser
    /// state `adams` (rate, step count, moments), stepped by candle's
    /// element-wise ops: a stack whose members have their own rates and
    /// step apart ([`Self::step_members`]).
    pub fn load_members(
        stack: &Stack,
        members: &[&[f32]],
        adams: &[&Adam],
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let rates = Rates::PerMember(MemberRates {
            lr: adams.iter().map(|a| a.lr).collect(),
            step: adams.iter().map(|a| a.step).collect(),
        });
        Self::load_stack_with(stack, members, adams, rates, dev)
    }

    /// The variables in the stack's layout, the device's rows in the
    /// members' own.
    fn load_stack_with(
        stack: &Stack,
        members: &[&[f32]],
        adams: &[&Adam],
        rates: Rates,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let params = ParamSet::from_flat(&stack.shapes(), &stack.join(members)?, dev)?;
        let (n, len) = (stack.len(), stack.member_len());
        if adams.len() != n {
            candle_core::bail!(
                "{}: {} optimiser states for a stack of {n}",
                stack.what(),
                adams.len()
            );
        }
        if let Some((k, a)) = adams
            .iter()
            .enumerate()
            .find(|(_, a)| a.m.len() != len || a.v.len() != len)
        {
            candle_core::bail!(
                "{} {k}: Adam state of {} / {} moments for {len} parameters",
                stack.what(),
                a.m.len(),
                a.v.len()
            );
        }
        // Member-major: each member's own vector, one after the other.
        let rows =
            |of: fn(&Adam) -> &[f32]| adams.iter().map(|a| of(a)).collect::<Vec<_>>().concat();
        let state = State::on_device(
            &members.concat(),
            &rows(|a| &a.m),
            &rows(|a| &a.v),
            n,
            stack.member_ranges(),
            dev,
        )?;
        Ok(Trainable {
            params,
            state,
            rates,
        })
    }

    /// The members of `stack` (as these parameters were loaded: with
    /// [`Self::load_members`], or in the stack's layout with one rate),
    /// read back: each one's parameters and optimiser state; an error, and
    /// nothing read, if a step diverged.
    pub fn store_members(&self, stack: &Stack) -> Result<(Vec<Vec<f32>>, Vec<Adam>)> {
        if let Rates::PerMember(r) = &self.rates {
            if r.lr.len() != stack.len() {
                candle_core::bail!(
                    "{}: {} members' rates read as a stack of {}",
                    stack.what(),
                    r.lr.len(),
                    stack.len()
                );
            }
        }
        let flat = self.flat()?;
        let (m, v) = match &self.state {
            State::Host { m, v, .. } => (stack.split(m)?, stack.split(v)?),
            State::Device { m, v, .. } if m.dim(0)? == stack.len() => (m.to_vec2()?, v.to_vec2()?),
            State::Device { m, .. } => candle_core::bail!(
                "{}: {} members' moments read as a stack of {}",
                stack.what(),
                m.dim(0)?,
                stack.len()
            ),
        };
        let rate = |i: usize| match &self.rates {
            Rates::Shared { lr, step } => (*lr, *step),
            Rates::PerMember(r) => (r.lr[i], r.step[i]),
        };
        let adams = m
            .into_iter()
            .zip(v)
            .enumerate()
            .map(|(i, (m, v))| {
                let (lr, step) = rate(i);
                Adam { lr, step, m, v }
            })
            .collect();
        Ok((stack.split(&flat)?, adams))
    }

    /// The trained parameters, flat; an error if a step diverged (on the
    /// CPU the step itself refused, elsewhere this is where it shows).
    pub fn flat(&self) -> Result<Vec<f32>> {
        if self.finite_members()?.is_some_and(|f| f.contains(&0)) {
            candle_core::bail!("{DIVERGED}");
        }
        self.params.to_flat()
    }

    /// Per member (a network alone is one), whether every gradient it has
    /// stepped on was finite (1) or not (0), read back; `None` on the CPU,
    /// whose step refuses a non-finite gradient at once.
    pub fn finite_members(&self) -> Result<Option<Vec<u8>>> {
        match &self.state {
            State::Host { .. } => Ok(None),
            State::Device { finite, .. } => Ok(Some(finite.flatten_all()?.to_vec1::<u8>()?)),
        }
    }

    /// An error naming the members of `stack` (these parameters, loaded as
    /// it) whose gradients were not all finite ([`Stack::diverged`]).
    pub fn check_members(&self, stack: &Stack) -> Result<()> {
        match self.finite_members()?.and_then(|f| stack.diverged(&f)) {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// The parameters as the device's `[members, values]` rows (member `i`'s
    /// row its own flat vector), as the last step left them: what a stack's
    /// targets are soft-updated towards. An error on the CPU's path.
    pub(crate) fn param_rows(&self) -> Result<&Tensor> {
        match &self.state {
            State::Device { p, .. } => Ok(p),
            State::Host { .. } => {
                candle_core::bail!("Adam: the CPU's path keeps no rows of the parameters")
            }
        }
    }

    /// Writes the parameters and moments back (nothing, if a step diverged).
    /// A stack with a rate per member is read per member
    /// ([`Self::store_members`]).
    pub fn store(&self, flat: &mut Vec<f32>, adam: &mut Adam) -> Result<()> {
        let Rates::Shared { step, .. } = self.rates else {
            candle_core::bail!("Adam: a stack with a rate per member is stored per member");
        };
        if let State::Device { m, .. } = &self.state {
            if m.dim(0)? != 1 {
                candle_core::bail!("Adam: a stack's members are stored per member");
            }
        }
        *flat = self.flat()?;
        match &self.state {
            State::Host { m, v, .. } => {
                adam.m.clone_from(m);
                adam.v.clone_from(v);
            }
            State::Device { m, v, .. } => {
                adam.m = m.flatten_all()?.to_vec1()?;
                adam.v = v.flatten_all()?.to_vec1()?;
            }
        }
        adam.step = step;
        Ok(())
    }

    /// One Adam step on the gradients `grads` holds for these parameters
    /// (a parameter without one has gradient 0, as in optax).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.apply(|p| Ok(grads.get(p.as_tensor()).cloned()), None)
    }

    /// One Adam step of the members that are `active` (one flag each) of a
    /// stack loaded with [`Self::load_members`], each at its own rate and
    /// step count; the others keep their parameters, moments and count, and
    /// their gradients count for nothing (not even the divergence check).
    pub fn step_members(&mut self, grads: &GradStore, active: &[bool]) -> Result<()> {
        self.apply(|p| Ok(grads.get(p.as_tensor()).cloned()), Some(active))
    }

    /// The root mean square of `grads` over every parameter (a parameter
    /// without a gradient counts as zeros), read back to the host: a wait
    /// for the device off the CPU ([`Self::step_normalised`] keeps it there).
    pub fn grad_rms(&self, grads: &GradStore) -> Result<f32> {
        let (mut sum, mut n) = (0f64, 0usize);
        for p in self.params.vars() {
            n += p.as_tensor().elem_count();
            if let Some(g) = grads.get(p.as_tensor()) {
                sum += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok((sum / n.max(1) as f64).sqrt() as f32)
    }

    /// One Adam step on the weighted sum `sum_i w_i g_i` of several
    /// gradients of these parameters (OMG-MEGA's combined direction).
    pub fn step_weighted(&mut self, grads: &[(f32, &GradStore)]) -> Result<()> {
        self.apply(
            |p| {
                let mut sum: Option<Tensor> = None;
                for (w, g) in grads {
                    if let Some(g) = g.get(p.as_tensor()) {
                        let term = g.affine(*w as f64, 0.0)?;
                        sum = Some(match sum {
                            None => term,
                            Some(s) => (s + term)?,
                        });
                    }
                }
                Ok(sum)
            },
            None,
        )
    }

    /// One Adam step along `sum_i c_i g_i / rms(g_i)` for the `(c_i, g_i)`
    /// of `grads` (OMG-MEGA's arborescence); a zero gradient stays zero (on
    /// the CPU it is skipped, elsewhere its infinite weight is masked). On
    /// the CPU the RMS are read back (the sum in f64); elsewhere they stay
    /// on the device.
    pub fn step_normalised(&mut self, grads: &[(f32, &GradStore)]) -> Result<()> {
        if matches!(self.state, State::Host { .. }) {
            let mut weighted = Vec::with_capacity(grads.len());
            for &(c, g) in grads {
                let rms = self.grad_rms(g)?;
                let w = if rms > 0.0 { c / rms } else { 0.0 };
                weighted.push((w, g));
            }
            return self.step_weighted(&weighted);
        }
        let n: usize = self
            .params
            .vars()
            .iter()
            .map(|p| p.as_tensor().elem_count())
            .sum();
        let mut weights = Vec::with_capacity(grads.len());
        for &(c, g) in grads {
            let mut squares: Option<Tensor> = None;
            for p in self.params.vars() {
                if let Some(g) = g.get(p.as_tensor()) {
                    let s = g.sqr()?.sum_all()?;
                    squares = Some(match squares {
                        None => s,
                        Some(t) => (t + s)?,
                    });
                }
            }
            if let Some(sq) = squares {
                let rms = (sq / n.max(1) as f64)?.sqrt()?;
                let w = (rms.recip()? * c as f64)?;
                weights.push((rms.gt(0.0)?.where_cond(&w, &w.zeros_like()?)?, g));
            }
        }
        self.step_along(&weights)
    }

    /// One Adam step along `sum_i w_i g_i` for the `(w_i, g_i)` of
    /// `grads`, each weight a tensor on the device that broadcasts against
    /// every parameter (a scalar, or `[n, 1, 1]`: one per member of a stack).
    pub(crate) fn step_along(&mut self, grads: &[(Tensor, &GradStore)]) -> Result<()> {
        self.apply(
            |p| {
                let mut sum: Option<Tensor> = None;
                for (w, g) in grads {
                    if let Some(g) = g.get(p.as_tensor()) {
                        let term = g.broadcast_mul(w)?;
                        sum = Some(match sum {
                            None => term,
                            Some(s) => (s + term)?,
                        });
                    }
                }
                Ok(sum)
            },
            None,
        )
    }

    /// [`Self::step_without_gradient`] for the members flagged in `active`
    /// only (as [`Self::step_members`]).
    pub fn step_members_without_gradient(&mut self, active: &[bool]) -> Result<()> {
        self.apply(|_| Ok(None), Some(active))
    }

    /// One Adam step with every gradient 0: what optax does to a network
    /// that took no part in the step's loss (its moments still move it).
    pub fn step_without_gradient(&mut self) -> Result<()> {
        self.apply(|_| Ok(None), None)
    }

    /// The step on `grad_of` each parameter; `active`: only those members
    /// of a stack with a rate per member (`None`: all).
    fn apply(
        &mut self,
        grad_of: impl Fn(&Var) -> Result<Option<Tensor>>,
        active: Option<&[bool]>,
    ) -> Result<()> {
        let mut grads = self
            .params
            .vars()
            .iter()
            .map(&grad_of)
            .collect::<Result<Vec<_>>>()?;
        if let State::Host { .. } = &self.state {
            grads = grads
                .into_iter()
                .map(|g| g.map(|g| g.contiguous()).transpose())
                .collect::<Result<Vec<_>>>()?;
            // A NaN or infinite gradient would make every parameter NaN
            // and, through the archive, every offspring after it: refuse
            // the step before anything moves (its count included), so the
            // run stops with its state intact.
            if !host_all_finite(&grads)? {
                candle_core::bail!("{DIVERGED}");
            }
        }
        // The bias corrections: the network's, or per member (whether it
        // steps, `lr / c1`, `1 / c2`, `[3, n]`).
        let correction = match (&mut self.rates, active) {
            (Rates::Shared { lr, step }, None) => {
                *step += 1;
                Correction::Shared(AdamUpdate::at(*lr, *step))
            }
            (Rates::Shared { .. }, Some(_)) => candle_core::bail!(
                "Adam: a network with one rate steps as a whole (load a stack's members with their own rates to step some of them)"
            ),
            (Rates::PerMember(r), active) => {
                let all = vec![true; r.lr.len()];
                let dev = self.params.device();
                Correction::PerMember(r.advance(active.unwrap_or(&all), dev)?)
            }
        };
        match (&mut self.state, correction) {
            (State::Host { .. }, Correction::PerMember(_)) => {
                candle_core::bail!("Adam: rates per member are stepped on the device's path")
            }
            (State::Host { m, v, ranges }, Correction::Shared(u)) => {
                for ((p, g), r) in self.params.vars().iter().zip(grads).zip(ranges.iter()) {
                    let op = FusedStep {
                        m: RefCell::new(&mut m[r.clone()]),
                        v: RefCell::new(&mut v[r.clone()]),
                        u: &u,
                    };
                    // No gradient is a zero one, stepped without a tensor of zeros.
                    match g {
                        Some(g) => p.as_tensor().inplace_op2(&g, &op)?,
                        None => p.as_tensor().inplace_op1(&op)?,
                    }
                }
            }
            (
                State::Device {
                    p,
                    m,
                    v,
                    ranges,
                    finite,
                },
                correction,
            ) => {
                let vars = self.params.vars();
                let n = p.dim(0)?;
                // Each tensor's gradient as its members' `[n, len]` columns.
                let columns = vars
                    .iter()
                    .zip(grads)
                    .zip(ranges.iter())
                    .map(|((var, g), r)| match g {
                        Some(g) => g.reshape((n, r.len())),
                        None => Tensor::zeros((n, r.len()), var.dtype(), var.device()),
                    })
                    .collect::<Result<Vec<_>>>()?;
                // Detached: a variable's gradient records the ops that made
                // it (from the forward pass's activations), and nothing a
                // step keeps (the moments, the flags) may hold that graph
                // alive into the next.
                let g = super::ops::cat(&columns, 1)?.detach();
                // Per member `[n, 1]`: whether it steps (u8), and its rates.
                let per_member = match &correction {
                    Correction::Shared(_) => None,
                    Correction::PerMember(c) => {
                        let row = |i: usize| c.get(i)?.reshape((n, 1));
                        Some((row(0)?.ne(0.0)?, row(1)?, row(2)?))
                    }
                };
                // A member that does not step has no gradient.
                let g = match &per_member {
                    Some((on, ..)) => on
                        .broadcast_as(g.shape())?
                        .where_cond(&g, &g.zeros_like()?)?,
                    None => g,
                };
                // Each member's check stays on the device (a read back would
                // wait for every queued op, each step): `0 * sum` is 0 for a
                // finite sum and NaN for an infinite or NaN one, and only
                // NaN differs from itself (no scalar is uploaded to compare).
                let zero_if_finite = g.sum_keepdim(1)?.affine(0.0, 0.0)?;
                let finite_now = zero_if_finite.eq(&zero_if_finite)?;
                *finite = (&*finite * finite_now)?;
                let (p_new, m_new, v_new, keep) = match (&correction, &per_member) {
                    (Correction::Shared(u), _) => {
                        let (p_new, m_new, v_new) = step_with_tensor_ops(p, m, v, &g, u)?;
                        (p_new, m_new, v_new, finite.clone())
                    }
                    (Correction::PerMember(_), Some((on, lr_c1, inv_c2))) => {
                        let (p_new, m_new, v_new) =
                            step_with_member_rates(p, m, v, &g, lr_c1, inv_c2)?;
                        (p_new, m_new, v_new, (on * &*finite)?)
                    }
                    (Correction::PerMember(_), None) => unreachable!("made above"),
                };
                let keep = keep.broadcast_as(p.shape())?;
                *m = keep.where_cond(&m_new, m)?;
                *v = keep.where_cond(&v_new, v)?;
                *p = keep.where_cond(&p_new, p)?;
                set_from_rows(vars, p, ranges)?;
            }
        }
        Ok(())
    }
}

impl State {
    /// The device's rows of `n` members: `flat`, `m` and `v` member-major
    /// (member `i`'s values, then member `i + 1`'s), `ranges` each tensor's
    /// in a member's row; every member finite so far.
    fn on_device(
        flat: &[f32],
        m: &[f32],
        v: &[f32],
        n: usize,
        ranges: Vec<std::ops::Range<usize>>,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let len = ranges.last().map_or(0, |r| r.end);
        if flat.len() != n * len || m.len() != flat.len() || v.len() != flat.len() {
            candle_core::bail!(
                "Adam state of {} / {} moments for {} parameters ({n} members of {len})",
                m.len(),
                v.len(),
                flat.len()
            );
        }
        let rows = |x: &[f32]| Tensor::from_slice(x, (n, len), dev);
        Ok(State::Device {
            p: rows(flat)?,
            m: rows(m)?,
            v: rows(v)?,
            ranges,
            finite: Tensor::ones((n, 1), candle_core::DType::U8, dev)?,
        })
    }
}

/// Writes `rows` (`[members, values]`, member-major) into `vars` (each
/// `[members, ...]`, or a network alone's tensors), `ranges` each one's
/// columns: one 2-D copy per tensor, straight from the rows' strided
/// columns (a narrowed view reshaped would copy them once more first).
pub(crate) fn set_from_rows(
    vars: &[Var],
    rows: &Tensor,
    ranges: &[std::ops::Range<usize>],
) -> Result<()> {
    let rows = rows.contiguous()?;
    let (n, width) = rows.dims2()?;
    let storage_of = |t: &Tensor| &*t.storage_and_layout().0 as *const candle_core::Storage;
    // Every write checked before the first, so that an error writes nothing.
    if vars.len() != ranges.len() {
        candle_core::bail!(
            "{} tensors set from {} column ranges",
            vars.len(),
            ranges.len()
        );
    }
    for (var, r) in vars.iter().zip(ranges) {
        if r.start > r.end || r.end > width || var.elem_count() != n * r.len() {
            candle_core::bail!(
                "columns {r:?} of rows [{n}, {width}] into a tensor {:?}",
                var.shape()
            );
        }
        // One storage written and read at once would deadlock on its lock.
        if storage_of(var.as_tensor()) == storage_of(&rows) {
            candle_core::bail!("a variable set from rows that are its own storage");
        }
    }
    for (var, r) in vars.iter().zip(ranges) {
        let op = CopyColumns { columns: r.clone() };
        var.as_tensor().inplace_op2(&rows, &op)?;
        super::count::in_place();
    }
    Ok(())
}

/// Writes the columns `columns` of contiguous rows `[n, width]` into a
/// contiguous tensor of `n * columns.len()` values, row after row: one
/// `copy2d` kernel, on the CPU or CUDA.
struct CopyColumns {
    columns: std::ops::Range<usize>,
}

impl CopyColumns {
    fn fwd<S: candle_core::backend::BackendStorage>(
        &self,
        dst: &mut S,
        dst_l: &Layout,
        src: &S,
        src_l: &Layout,
    ) -> Result<()> {
        let (n, width) = src_l.shape().dims2()?;
        let len = self.columns.len();
        if !src_l.is_contiguous()
            || !dst_l.is_contiguous()
            || self.columns.start > self.columns.end
            || self.columns.end > width
            || dst_l.shape().elem_count() != n * len
        {
            candle_core::bail!(
                "columns {:?} of rows {:?} into a tensor {:?}",
                self.columns,
                src_l.shape(),
                dst_l.shape()
            );
        }
        let from = src_l.start_offset() + self.columns.start;
        src.copy2d(dst, n, len, width, len, from, dst_l.start_offset())
    }
}

impl InplaceOp2 for CopyColumns {
    fn name(&self) -> &'static str {
        "ccqd-copy-columns"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        self.fwd(s1, l1, s2, l2)
    }

    fn cuda_fwd(
        &self,
        s1: &mut candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> Result<()> {
        self.fwd(s1, l1, s2, l2)
    }
}

/// Each tensor's range in a network's flat vector.
fn ranges_of(shapes: &Shapes) -> Vec<std::ops::Range<usize>> {
    let mut start = 0;
    shapes
        .iter()
        .map(|(_, s)| {
            let r = start..start + s.iter().product::<usize>();
            start = r.end;
            r
        })
        .collect()
}

/// Whether every gradient (host tensors) is finite, each read where it
/// lies, with no candle op.
fn host_all_finite(grads: &[Option<Tensor>]) -> Result<bool> {
    for g in grads.iter().flatten() {
        let finite = match host_finite(g) {
            Some(f) => f,
            None => g.sum_all()?.to_scalar::<f32>()?.is_finite(),
        };
        if !finite {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Whether a contiguous f32 CPU tensor's values are all finite; `None`
/// for any other tensor.
fn host_finite(t: &Tensor) -> Option<bool> {
    let (storage, layout) = t.storage_and_layout();
    match (&*storage, layout.contiguous_offsets()) {
        (candle_core::Storage::Cpu(CpuStorage::F32(v)), Some((a, b))) => {
            Some(v[a..b].iter().all(|x| x.is_finite()))
        }
        _ => None,
    }
}

/// The step from candle's element-wise ops (off the CPU), on flat tensors:
/// the new `(p, m, v)`, as [`FusedStep`] computes them per value.
fn step_with_tensor_ops(
    p: &Tensor,
    m: &Tensor,
    v: &Tensor,
    g: &Tensor,
    u: &AdamUpdate,
) -> Result<(Tensor, Tensor, Tensor)> {
    let m_new = ((m * BETA1 as f64)? + (g * (1.0 - BETA1) as f64)?)?;
    let v_new = ((v * BETA2 as f64)? + (g.sqr()? * (1.0 - BETA2) as f64)?)?;
    let denom = ((&v_new / u.c2 as f64)?.sqrt()? + EPS as f64)?;
    let p_new = (p - ((&m_new / u.c1 as f64)? / denom)?.affine(u.lr as f64, 0.0)?)?;
    Ok((p_new, m_new, v_new))
}

/// [`step_with_tensor_ops`] with a rate and bias corrections per member
/// (`[members, values]` rows): `lr_c1 = lr / c1`, `inv_c2 = 1 / c2`,
/// `[members, 1]`.
fn step_with_member_rates(
    p: &Tensor,
    m: &Tensor,
    v: &Tensor,
    g: &Tensor,
    lr_c1: &Tensor,
    inv_c2: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let m_new = ((m * BETA1 as f64)? + (g * (1.0 - BETA1) as f64)?)?;
    let v_new = ((v * BETA2 as f64)? + (g.sqr()? * (1.0 - BETA2) as f64)?)?;
    let denom = (v_new.broadcast_mul(inv_c2)?.sqrt()? + EPS as f64)?;
    let p_new = (p - (m_new.broadcast_mul(lr_c1)? / denom)?)?;
    Ok((p_new, m_new, v_new))
}

/// The step's rate and bias corrections.
struct AdamUpdate {
    lr: f32,
    c1: f32,
    c2: f32,
}

impl AdamUpdate {
    /// At rate `lr`, for the `step`-th step (from 1).
    fn at(lr: f32, step: u32) -> Self {
        AdamUpdate {
            lr,
            c1: 1.0 - BETA1.powi(step as i32),
            c2: 1.0 - BETA2.powi(step as i32),
        }
    }
}

/// The bias corrections of a step: the network's, or each member's (`[3,
/// members]`: whether it steps, `lr / c1`, `1 / c2`).
enum Correction {
    Shared(AdamUpdate),
    PerMember(Tensor),
}

/// One tensor's step in one pass, in place: the moments (host slices) fold
/// in the gradient, then `p -= lr * (m / c1) / (sqrt(v / c2) + eps)`.
struct FusedStep<'a> {
    m: RefCell<&'a mut [f32]>,
    v: RefCell<&'a mut [f32]>,
    u: &'a AdamUpdate,
}

impl FusedStep<'_> {
    /// The step of `p` on gradient `g` (`None`: zeros).
    fn run(&self, p: &mut [f32], g: Option<&[f32]>) -> Result<()> {
        super::count::in_place();
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        if p.len() != m.len() || p.len() != v.len() || g.is_some_and(|g| g.len() != p.len()) {
            candle_core::bail!(
                "Adam: {} parameters, {} / {} moments, {:?} gradients",
                p.len(),
                m.len(),
                v.len(),
                g.map(|g| g.len())
            );
        }
        let AdamUpdate { lr, c1, c2 } = *self.u;
        let step = |(((p, g), m), v): (((&mut f32, f32), &mut f32), &mut f32)| {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *p -= lr * (*m / c1) / ((*v / c2).sqrt() + EPS);
        };
        let (m, v) = (m.iter_mut(), v.iter_mut());
        match g {
            Some(g) => p
                .iter_mut()
                .zip(g.iter().copied())
                .zip(m)
                .zip(v)
                .for_each(step),
            None => p
                .iter_mut()
                .zip(std::iter::repeat(0.0))
                .zip(m)
                .zip(v)
                .for_each(step),
        }
        Ok(())
    }
}

impl InplaceOp2 for FusedStep<'_> {
    fn name(&self) -> &'static str {
        "ccqd-adam-step"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (p, g) = in_place_operands(s1, l1, s2, l2, "Adam step")?;
        self.run(p, Some(g))
    }
}

/// The step on a zero gradient.
impl InplaceOp1 for FusedStep<'_> {
    fn name(&self) -> &'static str {
        "ccqd-adam-step-no-gradient"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> Result<()> {
        match (s, l.contiguous_offsets()) {
            (CpuStorage::F32(p), Some((a, b))) => self.run(&mut p[a..b], None),
            _ => candle_core::bail!("Adam step: a contiguous f32 tensor is required"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn shapes(n: usize) -> Shapes {
        vec![("p".into(), vec![n])]
    }

    /// Gradients of `sum(w * p)` are `w`.
    fn grads_of(t: &Trainable, w: &[f32]) -> GradStore {
        let p = t.params.vars()[0].as_tensor();
        let w = Tensor::from_slice(w, w.len(), &Device::Cpu).unwrap();
        (p * w).unwrap().sum_all().unwrap().backward().unwrap()
    }

    #[test]
    fn first_step_moves_each_parameter_by_lr_against_its_gradient_sign() {
        // With bias correction, step 1 is lr * g / (|g| + eps).
        let mut t =
            Trainable::load(&shapes(3), &[1.0; 3], &Adam::new(3, 0.1), &Device::Cpu).unwrap();
        let g = grads_of(&t, &[2.0, -0.5, 0.0]);
        t.step(&g).unwrap();
        let p = t.params.to_flat().unwrap();
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] - 1.1).abs() < 1e-6 && p[2] == 1.0);
    }

    #[test]
    fn a_nan_or_infinite_gradient_is_refused_and_nothing_moves() {
        for bad in [f32::NAN, f32::INFINITY] {
            let mut t =
                Trainable::load(&shapes(3), &[1.0; 3], &Adam::new(3, 0.1), &Device::Cpu).unwrap();
            let good = grads_of(&t, &[2.0, -0.5, 0.0]);
            t.step(&good).unwrap();
            let (mut before, mut adam_before) = (Vec::new(), Adam::new(3, 0.1));
            t.store(&mut before, &mut adam_before).unwrap();
            let g = grads_of(&t, &[1.0, bad, 1.0]);
            let err = t.step(&g).unwrap_err().to_string();
            assert!(err.contains("training diverged"), "{err}");
            let (mut after, mut adam_after) = (Vec::new(), Adam::new(3, 0.1));
            t.store(&mut after, &mut adam_after).unwrap();
            assert_eq!(after, before, "no parameter moves");
            assert_eq!(adam_after, adam_before, "nor the moments or the step count");
            // The weighted step (OMG-MEGA's) refuses it too.
            let err = t.step_weighted(&[(0.5, &good), (0.5, &g)]).unwrap_err();
            assert!(err.to_string().contains("training diverged"));
        }
    }

    /// Off the CPU a non-finite gradient is found on the device, with no
    /// read back: the step and every one after it leave the parameters and
    /// moments as they were, and reading them back is the error.
    #[test]
    fn off_the_cpu_a_nan_gradient_stops_the_steps_and_reading_back_fails() {
        let load = || {
            Trainable::load_elementwise(&shapes(3), &[1.0; 3], &Adam::new(3, 0.1), &Device::Cpu)
                .unwrap()
        };
        let mut t = load();
        let good = grads_of(&t, &[2.0, -0.5, 0.0]);
        t.step(&good).unwrap();
        let before = t.flat().unwrap();
        let bad = grads_of(&t, &[1.0, f32::NAN, 1.0]);
        t.step(&bad).unwrap(); // no read back, so no error yet
        let good = grads_of(&t, &[2.0, -0.5, 0.0]);
        t.step(&good).unwrap();
        t.step_without_gradient().unwrap();
        assert_eq!(
            t.params.to_flat().unwrap(),
            before,
            "nothing moved after the NaN"
        );
        let err = t.flat().unwrap_err().to_string();
        assert!(err.contains("training diverged"), "{err}");
        let (mut flat, mut adam) = (vec![7.0], Adam::new(1, 0.1));
        assert!(t.store(&mut flat, &mut adam).is_err());
        assert_eq!(
            (flat, adam),
            (vec![7.0], Adam::new(1, 0.1)),
            "store writes nothing"
        );
        // An infinite gradient, and finite ones summing past f32's range.
        for g in [[f32::INFINITY, 0.0, 0.0], [3e38, 3e38, 0.0]] {
            let mut t = load();
            let bad = grads_of(&t, &g);
            t.step(&bad).unwrap();
            assert_eq!(t.params.to_flat().unwrap(), vec![1.0; 3]);
            assert!(t.flat().is_err());
        }
    }

    /// The normalised step (OMG-MEGA's) reads its RMS back on the CPU and
    /// keeps them on the device elsewhere: the two agree, and a zero
    /// gradient adds nothing.
    #[test]
    fn normalised_steps_agree_on_both_paths() {
        let flat = [0.5, -1.0, 2.0];
        let mut host =
            Trainable::load(&shapes(3), &flat, &Adam::new(3, 0.1), &Device::Cpu).unwrap();
        let mut dev =
            Trainable::load_elementwise(&shapes(3), &flat, &Adam::new(3, 0.1), &Device::Cpu)
                .unwrap();
        for _ in 0..3 {
            let step = |t: &mut Trainable| {
                let (g1, g2, g0) = (
                    grads_of(t, &[3.0, -4.0, 0.0]),
                    grads_of(t, &[0.1, 0.2, 0.3]),
                    grads_of(t, &[0.0; 3]),
                );
                t.step_normalised(&[(0.6, &g1), (-0.8, &g2), (0.5, &g0)])
                    .unwrap();
            };
            step(&mut host);
            step(&mut dev);
        }
        let (a, b) = (host.flat().unwrap(), dev.flat().unwrap());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
        assert_ne!(a, flat.to_vec());
    }

    /// A step without gradients (a PeVFA left unpaired) is a step on
    /// zero gradients, moments and all, without a tensor of zeros.
    #[test]
    fn a_step_without_gradient_is_a_step_on_zeros() {
        let load =
            || Trainable::load(&shapes(3), &[1.0; 3], &Adam::new(3, 0.1), &Device::Cpu).unwrap();
        let (mut a, mut b) = (load(), load());
        for t in [&mut a, &mut b] {
            let g = grads_of(t, &[2.0, -0.5, 0.0]);
            t.step(&g).unwrap();
        }
        a.step_without_gradient().unwrap();
        let zeros = grads_of(&b, &[0.0; 3]);
        b.step(&zeros).unwrap();
        let stored = |t: &Trainable| {
            let (mut p, mut adam) = (Vec::new(), Adam::new(3, 0.1));
            t.store(&mut p, &mut adam).unwrap();
            (p, adam)
        };
        let (sa, sb) = (stored(&a), stored(&b));
        assert_eq!(sa, sb);
        assert_ne!(sa.0, vec![1.0; 3], "the moments still move the parameters");
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut t =
            Trainable::load(&shapes(2), &[3.0, -2.0], &Adam::new(2, 0.05), &Device::Cpu).unwrap();
        for _ in 0..2000 {
            let p = t.params.vars()[0].as_tensor();
            let loss = (p - 0.5).unwrap().sqr().unwrap().sum_all().unwrap();
            t.step(&loss.backward().unwrap()).unwrap();
        }
        let p = t.params.to_flat().unwrap();
        assert!(p.iter().all(|x| (x - 0.5).abs() < 1e-2), "{p:?}");
    }

    /// Off the CPU nothing a step keeps (the parameter rows, the moments,
    /// the finiteness flags) holds
    /// the step's graph: a gradient through a tracked input records the
    /// ops that made it, and keeping those would keep every step's
    /// activations alive until the network is dropped.
    #[test]
    fn a_device_step_keeps_no_graph() {
        let mut t =
            Trainable::load_elementwise(&shapes(3), &[1.0; 3], &Adam::new(3, 0.1), &Device::Cpu)
                .unwrap();
        let x = Var::new(&[0.5f32, -1.0, 2.0], &Device::Cpu).unwrap();
        for _ in 0..2 {
            let p = t.params.vars()[0].as_tensor();
            let loss = (p * x.as_tensor())
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            assert!(
                grads.get(p).unwrap().track_op(),
                "the gradient records its ops"
            );
            t.step(&grads).unwrap();
        }
        let State::Device {
            p, m, v, finite, ..
        } = &t.state
        else {
            unreachable!("load_elementwise keeps the moments on the device")
        };
        assert!(!p.track_op() && !m.track_op() && !v.track_op() && !finite.track_op());
    }

    /// Off the CPU a network's tensors step as one `[1, values]` row: with two
    /// tensors of other shapes, one of them without a gradient, it gives
    /// each tensor what the fused per-tensor step gives it.
    #[test]
    fn the_flat_step_of_several_tensors_is_each_tensors_own() {
        let shapes: Shapes = vec![("w".into(), vec![2, 3]), ("b".into(), vec![3])];
        let flat: Vec<f32> = (0..9).map(|i| (i as f32 * 0.7).cos()).collect();
        let mut fused = Trainable::load(&shapes, &flat, &Adam::new(9, 1e-2), &Device::Cpu).unwrap();
        let mut plain =
            Trainable::load_elementwise(&shapes, &flat, &Adam::new(9, 1e-2), &Device::Cpu).unwrap();
        for k in 0..3 {
            for t in [&mut fused, &mut plain] {
                // `sum(w * x)`: a gradient for `w` only, the next step one for both.
                let [w, b] = t.params.vars() else {
                    unreachable!()
                };
                let x =
                    Tensor::new(&[[1.0f32, -2.0, 0.5], [0.3, 0.0, -1.0]], &Device::Cpu).unwrap();
                let mut loss = (w.as_tensor() * x).unwrap().sum_all().unwrap();
                if k > 0 {
                    loss = (loss + b.as_tensor().sqr().unwrap().sum_all().unwrap()).unwrap();
                }
                t.step(&loss.backward().unwrap()).unwrap();
            }
        }
        let store = |t: &Trainable| {
            let (mut p, mut adam) = (Vec::new(), Adam::new(9, 1e-2));
            t.store(&mut p, &mut adam).unwrap();
            (p, adam)
        };
        let ((pa, aa), (pb, ab)) = (store(&fused), store(&plain));
        for (x, y) in pa
            .iter()
            .zip(&pb)
            .chain(aa.m.iter().zip(&ab.m))
            .chain(aa.v.iter().zip(&ab.v))
        {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
        assert_ne!(pa, flat);
        assert_ne!(pa[6..], flat[6..], "the bias moved once it had a gradient");
    }

    /// A stack loaded with each member's own rate and step count steps
    /// each member as it steps alone, and a member left out of a step
    /// keeps its parameters, moments and count (PBT-ME's agents: each at
    /// its rates, for its number of updates).
    #[test]
    fn stack_members_step_at_their_own_rates_and_apart() {
        let member: Shapes = vec![("w".into(), vec![2, 3]), ("b".into(), vec![3])];
        let stack = Stack::new(member.clone(), 2, "test member");
        let flat =
            |k: usize| -> Vec<f32> { (0..9).map(|i| ((i + 5 * k) as f32 * 0.7).cos()).collect() };
        // Member 1 arrives with a step already taken, at another rate.
        let mut adams = [Adam::new(9, 1e-2), Adam::new(9, 3e-3)];
        adams[1].step = 4;
        adams[1].m = vec![0.01; 9];
        adams[1].v = vec![0.002; 9];
        let x = |k: usize| -> Vec<f32> { (0..6).map(|i| ((i * (k + 2)) as f32).sin()).collect() };
        let mut alone: Vec<Trainable> = (0..2)
            .map(|k| Trainable::load(&member, &flat(k), &adams[k], &Device::Cpu).unwrap())
            .collect();
        let members = [flat(0), flat(1)];
        let members: Vec<&[f32]> = members.iter().map(Vec::as_slice).collect();
        let mut stacked =
            Trainable::load_members(&stack, &members, &[&adams[0], &adams[1]], &Device::Cpu)
                .unwrap();
        // `sum(w * x_k) + sum(b^2)` for member k.
        let loss = |w: &Tensor, b: &Tensor, x: &[f32], shape: &[usize]| {
            let x = Tensor::from_slice(x, shape, &Device::Cpu).unwrap();
            ((w * x).unwrap().sum_all().unwrap() + b.sqr().unwrap().sum_all().unwrap()).unwrap()
        };
        for active in [[true, true], [true, false], [false, true], [true, true]] {
            for (k, t) in alone.iter_mut().enumerate() {
                if active[k] {
                    let [w, b] = t.params.vars() else {
                        unreachable!()
                    };
                    t.step(
                        &loss(w.as_tensor(), b.as_tensor(), &x(k), &[2, 3])
                            .backward()
                            .unwrap(),
                    )
                    .unwrap();
                }
            }
            let [w, b] = stacked.params.vars() else {
                unreachable!()
            };
            let both: Vec<f32> = x(0).into_iter().chain(x(1)).collect();
            let grads = loss(w.as_tensor(), b.as_tensor(), &both, &[2, 2, 3])
                .backward()
                .unwrap();
            stacked.step_members(&grads, &active).unwrap();
        }
        let (params, states) = stacked.store_members(&stack).unwrap();
        for k in 0..2 {
            let (mut p, mut a) = (Vec::new(), Adam::new(0, 0.0));
            alone[k].store(&mut p, &mut a).unwrap();
            assert_eq!(
                (states[k].lr, states[k].step),
                (adams[k].lr, a.step),
                "member {k}"
            );
            for (x, y) in params[k]
                .iter()
                .zip(&p)
                .chain(states[k].m.iter().zip(&a.m))
                .chain(states[k].v.iter().zip(&a.v))
            {
                assert!((x - y).abs() < 1e-6, "member {k}: {x} vs {y}");
            }
            assert_ne!(params[k], flat(k), "member {k} moved");
        }
        assert_eq!((states[0].step, states[1].step), (3, 4 + 3));
        // A network of one rate steps whole, and a stack of rates per member
        // is read per member.
        let mut one =
            Trainable::load_elementwise(&member, &flat(0), &adams[0], &Device::Cpu).unwrap();
        let g = {
            let [w, b] = one.params.vars() else {
                unreachable!()
            };
            loss(w.as_tensor(), b.as_tensor(), &x(0), &[2, 3])
                .backward()
                .unwrap()
        };
        let e = one.step_members(&g, &[true]).unwrap_err().to_string();
        assert!(e.contains("one rate steps as a whole"), "{e}");
        let (mut p, mut a) = (Vec::new(), Adam::new(0, 0.0));
        let e = stacked.store(&mut p, &mut a).unwrap_err().to_string();
        assert!(e.contains("stored per member"), "{e}");
        let e = stacked.step_members(&g, &[true]).unwrap_err().to_string();
        assert!(e.contains("1 step flags for a stack of 2"), "{e}");
        let three = Stack::new(vec![("w".into(), vec![6])], 3, "test member");
        let e = stacked.store_members(&three).unwrap_err().to_string();
        assert!(e.contains("2 members' rates read as a stack of 3"), "{e}");
    }

    /// The fused CPU step and the tensor-op step give the same parameters
    /// and moments; the state (moments and step count) survives a store,
    /// a MessagePack round trip and a reload.
    #[test]
    fn fused_and_tensor_op_steps_agree_and_the_state_round_trips() {
        let n = 5;
        let flat: Vec<f32> = (0..n).map(|i| i as f32 * 0.3 - 0.5).collect();
        let w: Vec<f32> = (0..n).map(|i| (i as f32).sin()).collect();
        let mut fused =
            Trainable::load(&shapes(n), &flat, &Adam::new(n, 1e-2), &Device::Cpu).unwrap();
        // The tensor-op path, as off the CPU.
        let mut plain =
            Trainable::load_elementwise(&shapes(n), &flat, &Adam::new(n, 1e-2), &Device::Cpu)
                .unwrap();
        for _ in 1..=3u32 {
            let g = grads_of(&fused, &w);
            fused.step(&g).unwrap();
            let g = grads_of(&plain, &w);
            plain.step(&g).unwrap();
        }
        plain.step_without_gradient().unwrap();
        fused.step_without_gradient().unwrap();
        let (a, b) = (fused.flat().unwrap(), plain.flat().unwrap());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
        let (mut pb, mut sb) = (Vec::new(), Adam::new(n, 1e-2));
        plain.store(&mut pb, &mut sb).unwrap();
        assert_eq!((pb, sb.step), (b, 4));
        let (mut back, mut state) = (Vec::new(), Adam::new(n, 1e-2));
        fused.store(&mut back, &mut state).unwrap();
        assert_eq!(back, a);
        assert_eq!(state.step, 4);
        let bytes = rmp_serde::to_vec_named(&state).unwrap();
        let state2: Adam = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(state2, state);
        let mut again = Trainable::load(&shapes(n), &back, &state2, &Device::Cpu).unwrap();
        let g = grads_of(&again, &w);
        again.step(&g).unwrap();
        let g = grads_of(&fused, &w);
        fused.step(&g).unwrap();
        assert_eq!(
            again.params.to_flat().unwrap(),
            fused.params.to_flat().unwrap()
        );
    }

    /// Rows `[3, 11]` written into a `[3, 2]` and a `[3, 1, 3]` tensor
    /// and a `[3, 6]` one: each gets its own columns of every member's row,
    /// in order; a tensor of the wrong size, columns past the rows and a
    /// variable set from its own storage are errors, and write nothing.
    #[test]
    fn rows_are_written_into_each_tensors_columns() {
        let dev = Device::Cpu;
        let rows: Vec<f32> = (0..33).map(|i| i as f32).collect();
        let rows = Tensor::from_vec(rows, (3, 11), &dev).unwrap();
        let vars = [
            Var::zeros((3, 2), candle_core::DType::F32, &dev).unwrap(),
            Var::zeros((3, 1, 3), candle_core::DType::F32, &dev).unwrap(),
            Var::zeros((3, 6), candle_core::DType::F32, &dev).unwrap(),
        ];
        set_from_rows(&vars, &rows, &[0..2, 2..5, 5..11]).unwrap();
        for (var, r) in vars.iter().zip([0..2, 2..5, 5..11]) {
            let want = rows.narrow(1, r.start, r.len()).unwrap();
            let got = var.as_tensor().reshape(want.shape()).unwrap();
            assert_eq!(
                got.to_vec2::<f32>().unwrap(),
                want.to_vec2::<f32>().unwrap()
            );
        }
        let zeros = || Var::zeros((3, 2), candle_core::DType::F32, &dev).unwrap();
        // The first tensor's write is good, the second's is not: neither is made.
        let (good, bad) = (zeros(), zeros());
        assert!(set_from_rows(&[good.clone(), bad], &rows, &[0..2, 0..3]).is_err());
        let sum = good.as_tensor().sum_all().unwrap();
        assert_eq!(sum.to_scalar::<f32>().unwrap(), 0.0);
        #[allow(clippy::reversed_empty_ranges)]
        let reversed = 5..3;
        let empty = Var::zeros(0, candle_core::DType::F32, &dev).unwrap();
        assert!(set_from_rows(std::slice::from_ref(&empty), &rows, &[reversed]).is_err());
        for (var, r) in [(zeros(), 0..3), (zeros(), 10..12)] {
            assert!(set_from_rows(std::slice::from_ref(&var), &rows, &[r]).is_err());
            assert_eq!(
                var.as_tensor()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap(),
                0.0
            );
        }
        let own = Var::from_tensor(&rows).unwrap();
        let every_column = 0..11;
        let err = set_from_rows(
            std::slice::from_ref(&own),
            own.as_tensor(),
            std::slice::from_ref(&every_column),
        )
        .unwrap_err();
        assert!(err.to_string().contains("its own storage"), "{err}");
    }
}
