//! `n` same-shaped MLPs trained as one: [`Stack`] holds each layer's
//! weights as one `[n, in, out]` tensor and its biases as `[n, 1, out]`, so
//! a pass is one batched product per layer for all `n` networks, each on
//! its own rows `[n, batch, in]`. On a GPU that is one kernel where there
//! were `n`. Members' values and gradients stay independent: no product or
//! sum mixes two of them, and Adam's step is element-wise. The divergence
//! check is each member's too: a member's non-finite gradient stops its
//! steps, [`Trainable::finite_members`] says which members diverged, and
//! reading the stack back is then an error naming them.
//!
//! The CPU trains such networks one task each instead: there that measured
//! faster on 2 cores and keeps each network's bits (stacked offspring were
//! built and taken out again, 1009fa5 and 957937c), so only paths off the
//! CPU use this (candle's batched products there are cuBLAS's).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use candle_core::backprop::GradStore;

use super::activation::Activation;
use super::adam::{set_from_rows, Adam, Trainable, DIVERGED};
use super::mlp::Mlp;
use super::ops::{batched_matmul, bias_act, dense_on_backend};
use super::params::{ParamSet, Shapes};

/// `n` networks of one flat layout (`member`'s tensors), as one.
#[derive(Clone, Debug)]
pub struct Stack {
    member: Shapes,
    n: usize,
    /// What the stack is of, for errors ("PG offspring").
    what: &'static str,
}

impl Stack {
    /// `n` networks whose tensors are `member`'s (a network's [`Shapes`]).
    pub fn new(member: Shapes, n: usize, what: &'static str) -> Self {
        Stack { member, n, what }
    }

    /// `n` MLPs of architecture `mlp`.
    pub fn of_mlp(mlp: &Mlp, n: usize, what: &'static str) -> Self {
        Self::new(mlp.shapes(), n, what)
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn what(&self) -> &'static str {
        self.what
    }

    /// The stack's tensors, in its flat order: each member tensor's name
    /// with the members first, `[n, ...]`; a vector (a bias) becomes
    /// `[n, 1, len]`, a row that broadcasts over each member's batch.
    pub fn shapes(&self) -> Shapes {
        self.member
            .iter()
            .map(|(name, s)| {
                let mut shape = vec![self.n];
                if s.len() == 1 {
                    shape.push(1);
                }
                shape.extend(s);
                (name.clone(), shape)
            })
            .collect()
    }

    /// The members' flat vectors (each in the member layout) as the
    /// stack's: each tensor's members back to back.
    pub fn join<M: AsRef<[f32]>>(&self, members: &[M]) -> Result<Vec<f32>> {
        let p = self.member_len();
        if members.len() != self.n {
            candle_core::bail!(
                "{}: {} networks for a stack of {}",
                self.what,
                members.len(),
                self.n
            );
        }
        if let Some((k, m)) = members
            .iter()
            .enumerate()
            .find(|(_, m)| m.as_ref().len() != p)
        {
            candle_core::bail!(
                "{} {k}: {} parameters, where the network has {p}",
                self.what,
                m.as_ref().len()
            );
        }
        let mut flat = Vec::with_capacity(p * self.n);
        for r in self.member_ranges() {
            for m in members {
                flat.extend_from_slice(&m.as_ref()[r.clone()]);
            }
        }
        Ok(flat)
    }

    /// [`Stack::join`]'s inverse.
    pub fn split(&self, flat: &[f32]) -> Result<Vec<Vec<f32>>> {
        let p = self.member_len();
        if flat.len() != p * self.n {
            candle_core::bail!(
                "{}: {} stacked parameters for {} networks of {p}",
                self.what,
                flat.len(),
                self.n
            );
        }
        let mut members = vec![Vec::with_capacity(p); self.n];
        let mut at = 0;
        for r in self.member_ranges() {
            for m in &mut members {
                m.extend_from_slice(&flat[at..at + r.len()]);
                at += r.len();
            }
        }
        Ok(members)
    }

    /// Per member, whether it is `active`: a u8 `[n]` on `dev`.
    pub(crate) fn flags(&self, active: &[bool], dev: &candle_core::Device) -> Result<Tensor> {
        if active.len() != self.n {
            candle_core::bail!(
                "{}: {} step flags for a stack of {}",
                self.what,
                active.len(),
                self.n
            );
        }
        Tensor::from_vec(active.iter().map(|&a| a as u8).collect(), self.n, dev)
    }

    /// The values of one member.
    pub(crate) fn member_len(&self) -> usize {
        super::params::num_values(&self.member)
    }

    /// Each tensor's range in a member's flat vector.
    pub(crate) fn member_ranges(&self) -> Vec<std::ops::Range<usize>> {
        let mut start = 0;
        self.member
            .iter()
            .map(|(_, s)| {
                let r = start..start + s.iter().product::<usize>();
                start = r.end;
                r
            })
            .collect()
    }

    /// The stacked MLP `mlp` on the tensors `vb` holds (named as `mlp`'s,
    /// shaped as a stack of `self.len()`).
    pub fn build_mlp(&self, mlp: &Mlp, vb: &VarBuilder) -> Result<StackedMlpNet> {
        let layers = (0..mlp.sizes.len() - 1)
            .map(|l| self.dense(mlp, vb, l))
            .collect::<Result<Vec<_>>>()?;
        Ok(StackedMlpNet {
            layers,
            n: self.n,
            what: self.what,
        })
    }

    /// The stacked [`crate::nn::mlp::SharedSuffixNet`] of `mlp` with a
    /// shared suffix of `c` inputs (tensors named as
    /// [`Mlp::shapes_with_shared_suffix`]'s).
    pub fn build_shared_suffix(
        &self,
        mlp: &Mlp,
        vb: &VarBuilder,
        c: usize,
    ) -> Result<StackedSharedSuffixNet> {
        let (n, i, h) = (self.n, mlp.sizes[0], mlp.sizes[1]);
        if c > i {
            candle_core::bail!("a shared suffix of {c} of {i} inputs");
        }
        let first = StackedDense {
            w: vb.get((n, i - c, h), "0.weight.x")?,
            b: vb.get((n, 1, h), "0.bias")?,
            act: mlp.activation(0),
        };
        let rest = (1..mlp.sizes.len() - 1)
            .map(|l| self.dense(mlp, vb, l))
            .collect::<Result<Vec<_>>>()?;
        Ok(StackedSharedSuffixNet {
            first,
            w_shared: vb.get((n, c, h), "0.weight.shared")?,
            rest: StackedMlpNet {
                layers: rest,
                n,
                what: self.what,
            },
        })
    }

    fn dense(&self, mlp: &Mlp, vb: &VarBuilder, l: usize) -> Result<StackedDense> {
        let (i, o) = (mlp.sizes[l], mlp.sizes[l + 1]);
        Ok(StackedDense {
            w: vb.get((self.n, i, o), &format!("{l}.weight"))?,
            b: vb.get((self.n, 1, o), &format!("{l}.bias"))?,
            act: mlp.activation(l),
        })
    }

    /// The error for the members whose `finite` entry (as
    /// [`Trainable::finite_members`] gave) is 0.
    pub fn diverged(&self, finite: &[u8]) -> Option<candle_core::Error> {
        let bad: Vec<String> = finite
            .iter()
            .enumerate()
            .filter(|(_, &f)| f == 0)
            .map(|(k, _)| k.to_string())
            .collect();
        (!bad.is_empty()).then(|| {
            candle_core::Error::Msg(format!(
                "{} {} of a stack of {}: {}",
                self.what,
                bad.join(", "),
                self.n,
                super::adam::DIVERGED
            ))
        })
    }
}

/// A stack's networks live on the device for one training call: the
/// parameters with their moments (and each member's divergence check), and
/// soft-updated targets, which the device also keeps as member-major rows
/// (as [`Trainable`] keeps the parameters), so that a soft update is three
/// element-wise kernels and a copy or two per tensor.
pub struct TrainedStack {
    pub stack: Stack,
    /// Its variables are written by its steps only (Adam keeps them as rows).
    pub online: Trainable,
    /// Written by the soft updates only, from `target_rows`.
    target: ParamSet,
    /// The targets as `[members, values]` rows.
    target_rows: Tensor,
}

impl TrainedStack {
    /// `members` (flat, each in the layout of `stack`'s member) with their
    /// optimiser states (one step count and rate: [`Trainable::load_stack`])
    /// and targets.
    pub fn load(
        stack: Stack,
        members: &[&[f32]],
        adams: &[&Adam],
        targets: &[&[f32]],
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let online = Trainable::load_stack(&stack, members, adams, dev)?;
        Self::with_targets(stack, online, targets, dev)
    }

    /// As [`Self::load`], each member with its own rate and step count, so
    /// that they may step apart ([`Self::step_members`]).
    pub fn load_members(
        stack: Stack,
        members: &[&[f32]],
        adams: &[&Adam],
        targets: &[&[f32]],
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let online = Trainable::load_members(&stack, members, adams, dev)?;
        Self::with_targets(stack, online, targets, dev)
    }

    fn with_targets(
        stack: Stack,
        online: Trainable,
        targets: &[&[f32]],
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let target = ParamSet::from_flat(&stack.shapes(), &stack.join(targets)?, dev)?;
        let rows: Vec<f32> = targets.iter().flat_map(|t| t.iter().copied()).collect();
        let target_rows = Tensor::from_vec(rows, (stack.len(), stack.member_len()), dev)?;
        Ok(TrainedStack {
            stack,
            online,
            target,
            target_rows,
        })
    }

    /// The targets, for networks that read them ([`ParamSet::frozen`]).
    pub fn target(&self) -> &ParamSet {
        &self.target
    }

    /// One Adam step on `grads`, then the targets' soft update.
    pub fn step(&mut self, grads: &GradStore, tau: f32) -> Result<()> {
        self.step_online(grads)?;
        self.soft_update(tau, None)
    }

    /// One Adam step on `grads`, the targets left as they are (for targets
    /// that are hard copies, [`Self::copy_targets`]).
    pub fn step_online(&mut self, grads: &GradStore) -> Result<()> {
        self.online.step(grads)
    }

    /// The targets become copies of the members, made on the device.
    pub fn copy_targets(&mut self) -> Result<()> {
        self.target = self.online.params.copy()?;
        self.target_rows = self.online.param_rows()?.copy()?;
        Ok(())
    }

    /// One Adam step of the members flagged in `active` (one flag each;
    /// for [`Self::load_members`]'s stacks), then their targets' soft
    /// update; the others stay as they are.
    pub fn step_members(&mut self, grads: &GradStore, tau: f32, active: &[bool]) -> Result<()> {
        let flags = self.stack.flags(active, self.online.params.device())?;
        self.online.step_members(grads, active)?;
        self.soft_update(tau, Some(&flags))
    }

    /// [`Self::step_members`] on zero gradients (the moments still move
    /// the members flagged in `active`).
    pub fn step_members_without_gradient(&mut self, tau: f32, active: &[bool]) -> Result<()> {
        let flags = self.stack.flags(active, self.online.params.device())?;
        self.online.step_members_without_gradient(active)?;
        self.soft_update(tau, Some(&flags))
    }

    /// One step on zero gradients (the moments still move the members),
    /// then the targets' soft update.
    pub fn step_without_gradient(&mut self, tau: f32) -> Result<()> {
        self.online.step_without_gradient()?;
        self.soft_update(tau, None)
    }

    /// `target = (1 - tau) * target + tau * online` on the rows, for the
    /// members flagged (a u8 `[n]`; `None`: all), written into the targets.
    fn soft_update(&mut self, tau: f32, flags: Option<&Tensor>) -> Result<()> {
        let t = &self.target_rows;
        let mixed = ((t * (1.0 - tau) as f64)? + (self.online.param_rows()? * tau as f64)?)?;
        let mixed = match flags {
            Some(on) => on
                .reshape((self.stack.len(), 1))?
                .broadcast_as(t.shape())?
                .where_cond(&mixed, t)?,
            None => mixed,
        };
        set_from_rows(self.target.vars(), &mixed, &self.stack.member_ranges())?;
        self.target_rows = mixed;
        Ok(())
    }

    /// The members' parameters, moments and targets, read back; an error
    /// naming (by `member`) the members whose gradients were not all finite.
    #[allow(clippy::type_complexity)]
    pub fn read(
        &self,
        member: impl Fn(usize) -> String,
    ) -> Result<(Vec<Vec<f32>>, Vec<Adam>, Vec<Vec<f32>>)> {
        if let Some(f) = self.online.finite_members()? {
            let bad: Vec<String> = (0..f.len()).filter(|&m| f[m] == 0).map(member).collect();
            if !bad.is_empty() {
                candle_core::bail!("{}: {}: {}", self.stack.what(), bad.join(", "), DIVERGED);
            }
        }
        let (online, adams) = self.online.store_members(&self.stack)?;
        Ok((online, adams, self.target_rows.to_vec2()?))
    }
}

/// One stacked layer: `act(x W + b)` per member, `x [n, batch, in]`, `W
/// [n, in, out]`, `b [n, 1, out]`.
#[derive(Clone, Debug)]
pub struct StackedDense {
    pub w: Tensor,
    pub b: Tensor,
    pub act: Activation,
}

impl StackedDense {
    /// The layer of the members `ids` (a u32 `[k]`, repeats allowed), in
    /// that order: gradients flow back to each one's own slice.
    fn select(&self, ids: &Tensor) -> Result<Self> {
        Ok(StackedDense {
            w: self.w.index_select(ids, 0)?,
            b: self.b.index_select(ids, 0)?,
            act: self.act,
        })
    }

    fn detach(&self) -> Self {
        StackedDense {
            w: self.w.detach(),
            b: self.b.detach(),
            act: self.act,
        }
    }
}

impl Module for StackedDense {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        dense_on_backend(x, &self.w, &self.b, self.act)
    }
}

/// The `n` networks as one module: `x [n, batch, in]` -> `[n, batch, out]`,
/// member `k`'s rows through member `k`'s weights.
#[derive(Clone, Debug)]
pub struct StackedMlpNet {
    layers: Vec<StackedDense>,
    n: usize,
    what: &'static str,
}

impl StackedMlpNet {
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The members `ids` (a u32 `[k]` on the stack's device, repeats
    /// allowed) as a stack of `k`: one gather per tensor, and each
    /// member's gradient is the sum of its copies'.
    pub fn select(&self, ids: &Tensor) -> Result<Self> {
        Ok(StackedMlpNet {
            layers: self
                .layers
                .iter()
                .map(|l| l.select(ids))
                .collect::<Result<_>>()?,
            n: ids.dim(0)?,
            what: self.what,
        })
    }

    /// The members `start..start + len` as a stack of `len`: views of the
    /// same storage, so they follow in-place updates of the whole.
    pub fn narrow(&self, start: usize, len: usize) -> Result<Self> {
        let view = |t: &Tensor| t.narrow(0, start, len);
        Ok(StackedMlpNet {
            layers: self
                .layers
                .iter()
                .map(|l| {
                    Ok(StackedDense {
                        w: view(&l.w)?,
                        b: view(&l.b)?,
                        act: l.act,
                    })
                })
                .collect::<Result<_>>()?,
            n: len,
            what: self.what,
        })
    }

    /// The same weights as constants: a pass differentiates none of them.
    pub fn detach(&self) -> Self {
        StackedMlpNet {
            layers: self.layers.iter().map(StackedDense::detach).collect(),
            ..self.clone()
        }
    }

    /// The last layer (a PeVFA reads a policy's through it).
    pub fn last(&self) -> Result<&StackedDense> {
        match self.layers.last() {
            Some(l) => Ok(l),
            None => candle_core::bail!("{}: a stack of MLPs without layers", self.what),
        }
    }
}

impl Module for StackedMlpNet {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.rank() != 3 || x.dim(0)? != self.n {
            candle_core::bail!(
                "{}: input of shape {:?} for a stack of {} (want [{}, batch, in])",
                self.what,
                x.shape(),
                self.n,
                self.n
            );
        }
        self.layers.iter().try_fold(x.clone(), |h, l| l.forward(&h))
    }
}

/// Stacked [`crate::nn::mlp::SharedSuffixNet`]s: member `k`'s rows are
/// `[x_r, shared_k]`, `shared [n, 1, c]` the same on each of its rows, so
/// its product with the first layer is part of that layer's bias.
#[derive(Clone, Debug)]
pub struct StackedSharedSuffixNet {
    /// The first layer on `x` (its weight: the first `in - c` rows).
    pub first: StackedDense,
    /// The first weight's last `c` rows, `[n, c, h]`.
    pub w_shared: Tensor,
    /// The layers after the first.
    pub rest: StackedMlpNet,
}

impl StackedSharedSuffixNet {
    /// `[n, batch, out]` of the rows `[x_r, shared]`.
    pub fn forward(&self, x: &Tensor, shared: &Tensor) -> Result<Tensor> {
        self.forward_from(&batched_matmul(x, &self.first.w)?, shared)
    }

    /// [`Self::forward`] from the first layer's product `x W_x` (`[n,
    /// batch, h]`), which callers whose members share `x` and weights
    /// compute once.
    pub fn forward_from(&self, x_w: &Tensor, shared: &Tensor) -> Result<Tensor> {
        let bias = (batched_matmul(shared, &self.w_shared)? + &self.first.b)?;
        let h = bias_act(x_w, &bias, self.first.act)?;
        self.rest.forward(&h)
    }

    /// The members `ids`, as [`StackedMlpNet::select`].
    pub fn select(&self, ids: &Tensor) -> Result<Self> {
        Ok(StackedSharedSuffixNet {
            first: self.first.select(ids)?,
            w_shared: self.w_shared.index_select(ids, 0)?,
            rest: self.rest.select(ids)?,
        })
    }

    pub fn detach(&self) -> Self {
        StackedSharedSuffixNet {
            first: self.first.detach(),
            w_shared: self.w_shared.detach(),
            rest: self.rest.detach(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{constants, MlpNet};
    use candle_core::Device;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn mlp() -> Mlp {
        Mlp::new(vec![3, 5, 2], Activation::Tanh, Activation::Tanh)
    }

    fn members(n: usize) -> Vec<Vec<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        (0..n).map(|_| mlp().init(&mut rng)).collect()
    }

    #[test]
    fn join_and_split_are_inverses_and_bad_members_are_named() {
        let s = Stack::of_mlp(&mlp(), 3, "PG offspring");
        let m = members(3);
        let flat = s.join(&m).unwrap();
        assert_eq!(flat.len(), 3 * mlp().num_params());
        assert_eq!(s.split(&flat).unwrap(), m);
        // The first weight's rows of member 1 follow member 0's.
        assert_eq!(&flat[15..30], &m[1][..15]);
        let mut bad = m.clone();
        bad[2].pop();
        let e = s.join(&bad).unwrap_err().to_string();
        assert!(
            e.contains("PG offspring 2: 31 parameters") && e.contains("32"),
            "{e}"
        );
        assert!(s.join(&m[..2]).is_err());
        assert!(s.split(&flat[1..]).is_err());
    }

    /// Each member's rows through the stack are its rows through itself.
    #[test]
    fn a_stacked_pass_is_each_members_own_pass() {
        let (dev, n) = (Device::Cpu, 3);
        let s = Stack::of_mlp(&mlp(), n, "PG offspring");
        let m = members(n);
        let stacked = s
            .build_mlp(
                &mlp(),
                &constants(&s.shapes(), &s.join(&m).unwrap(), &dev).unwrap(),
            )
            .unwrap();
        let x: Vec<f32> = (0..n * 4 * 3).map(|i| (i as f32 * 0.3).sin()).collect();
        let xs = Tensor::from_slice(&x, (n, 4, 3), &dev).unwrap();
        let y = stacked.forward(&xs).unwrap();
        for (k, p) in m.iter().enumerate() {
            let own: MlpNet = mlp()
                .build(&constants(&mlp().shapes(), p, &dev).unwrap())
                .unwrap();
            let want = own.forward(&xs.get(k).unwrap()).unwrap();
            let got = y.get(k).unwrap();
            let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap();
            assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
        }
        let e = stacked
            .forward(&Tensor::zeros((2, 4, 3), candle_core::DType::F32, &dev).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("stack of 3"), "{e}");
    }

    /// A member's non-finite gradient stops that member's steps only, and
    /// reading the stack back names it.
    #[test]
    fn a_non_finite_gradient_is_found_per_member() {
        let (dev, n) = (Device::Cpu, 3);
        let s = Stack::of_mlp(&mlp(), n, "PG offspring");
        let m = members(n);
        let adam = Adam::new(mlp().num_params(), 1e-2);
        let mut t = Trainable::load_stack(
            &s,
            &m.iter().map(Vec::as_slice).collect::<Vec<_>>(),
            &[&adam; 3],
            &dev,
        )
        .unwrap();
        let net = s.build_mlp(&mlp(), &t.params.trainable()).unwrap();
        let step = |t: &mut Trainable, bad: bool| {
            let mut x = vec![0.5f32; n * 2 * 3];
            if bad {
                x[2 * 3] = f32::NAN; // member 1's first row
            }
            let xs = Tensor::from_slice(&x, (n, 2, 3), &dev).unwrap();
            let grads = net
                .forward(&xs)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            t.step(&grads).unwrap();
        };
        step(&mut t, false);
        let before = s.split(&t.params.to_flat().unwrap()).unwrap();
        step(&mut t, true);
        step(&mut t, false);
        assert_eq!(t.finite_members().unwrap(), Some(vec![1, 0, 1]));
        let after = s.split(&t.params.to_flat().unwrap()).unwrap();
        assert_eq!(after[1], before[1], "the diverged member stopped");
        assert!(
            after[0] != before[0] && after[2] != before[2],
            "the others went on"
        );
        let e = t.check_members(&s).unwrap_err().to_string();
        assert!(
            e.contains("PG offspring 1 of a stack of 3") && e.contains("diverged"),
            "{e}"
        );
        assert!(t.flat().is_err());
        assert!(s.diverged(&[1, 1, 1]).is_none());
    }

    /// A stack of members with their own rates steps only the members
    /// flagged, and only their targets move towards them.
    #[test]
    fn a_member_left_out_of_a_step_keeps_its_network_and_target() {
        let (dev, n, tau) = (Device::Cpu, 2, 0.25);
        let m = members(n);
        let targets: Vec<Vec<f32>> = m
            .iter()
            .map(|p| p.iter().map(|x| x * 0.5).collect())
            .collect();
        let adams = [Adam::new(m[0].len(), 1e-2), Adam::new(m[0].len(), 1e-3)];
        let mut s = TrainedStack::load_members(
            Stack::of_mlp(&mlp(), n, "test member"),
            &[&m[0], &m[1]],
            &[&adams[0], &adams[1]],
            &[&targets[0], &targets[1]],
            &dev,
        )
        .unwrap();
        let net = s
            .stack
            .build_mlp(&mlp(), &s.online.params.trainable())
            .unwrap();
        let x = Tensor::ones((n, 2, 3), candle_core::DType::F32, &dev).unwrap();
        let grads = net
            .forward(&x)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        s.step_members(&grads, tau, &[true, false]).unwrap();
        let (online, adams, target) = s.read(|k| format!("member {k}")).unwrap();
        assert_ne!(online[0], m[0]);
        assert_eq!(
            (online[1].clone(), adams[1].step),
            (m[1].clone(), 0),
            "member 1 left out"
        );
        assert_eq!(target[1], targets[1], "and its target too");
        for ((t, o), t0) in target[0].iter().zip(&online[0]).zip(&targets[0]) {
            assert!((t - ((1.0 - tau) * t0 + tau * o)).abs() < 1e-6);
        }
        assert_eq!(adams[0].step, 1);
        // The target networks read the variables, which hold the rows.
        let vars = |s: &TrainedStack| s.stack.split(&s.target().to_flat().unwrap()).unwrap();
        assert_eq!(vars(&s), target);
        s.copy_targets().unwrap();
        let (online, _, target) = s.read(|k| format!("member {k}")).unwrap();
        assert_eq!((&target, &vars(&s)), (&online, &online));
    }
}
