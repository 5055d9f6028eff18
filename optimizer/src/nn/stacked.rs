//! `n` same-shaped MLPs trained as one: [`Stack`] holds each layer's
//! weights as one `[n, in, out]` tensor and its biases as `[n, 1, out]`, so
//! a pass is one batched product per layer for all `n` networks, each on
//! its own rows `[n, batch, in]`. On a GPU that is one kernel where there
//! were `n`. Members' values and gradients stay independent: no product or
//! sum mixes two of them, and Adam's step is element-wise. Only the
//! divergence check is the stack's: one member's non-finite gradient stops
//! the whole stack, and [`Stack::finite_members`] says which it was.
//!
//! The CPU trains such networks one task each instead: there that measured
//! faster on 2 cores and keeps each network's bits (stacked offspring were
//! built and taken out again, 1009fa5 and 957937c), so only paths off the
//! CPU use this (candle's batched products there are cuBLAS's).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::activation::Activation;
use super::mlp::Mlp;
use super::params::Shapes;

/// `n` networks of architecture `mlp`, and their flat layout as one.
#[derive(Clone, Debug)]
pub struct Stack {
    mlp: Mlp,
    n: usize,
    /// What the stack is of, for errors ("PG offspring").
    what: &'static str,
}

impl Stack {
    pub fn new(mlp: Mlp, n: usize, what: &'static str) -> Self {
        Stack { mlp, n, what }
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The stack's tensors, in its flat order: per layer `{l}.weight
    /// [n, in, out]`, then `{l}.bias [n, 1, out]`.
    pub fn shapes(&self) -> Shapes {
        self.mlp
            .shapes()
            .into_iter()
            .map(|(name, s)| {
                let mut shape = vec![self.n];
                if s.len() == 1 {
                    shape.push(1);
                }
                shape.extend(s);
                (name, shape)
            })
            .collect()
    }

    /// The members' flat vectors (each [`Mlp::shapes`]'s layout) as the
    /// stack's: each tensor's members back to back.
    pub fn join(&self, members: &[Vec<f32>]) -> Result<Vec<f32>> {
        let p = self.mlp.num_params();
        if members.len() != self.n {
            candle_core::bail!(
                "{}: {} networks for a stack of {}",
                self.what,
                members.len(),
                self.n
            );
        }
        if let Some((k, m)) = members.iter().enumerate().find(|(_, m)| m.len() != p) {
            candle_core::bail!(
                "{} {k}: {} parameters, where the network has {p}",
                self.what,
                m.len()
            );
        }
        let mut flat = Vec::with_capacity(p * self.n);
        for r in self.ranges() {
            for m in members {
                flat.extend_from_slice(&m[r.clone()]);
            }
        }
        Ok(flat)
    }

    /// [`Stack::join`]'s inverse.
    pub fn split(&self, flat: &[f32]) -> Result<Vec<Vec<f32>>> {
        let p = self.mlp.num_params();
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
        for r in self.ranges() {
            for m in &mut members {
                m.extend_from_slice(&flat[at..at + r.len()]);
                at += r.len();
            }
        }
        Ok(members)
    }

    /// Each tensor's range in a member's flat vector.
    fn ranges(&self) -> Vec<std::ops::Range<usize>> {
        let mut start = 0;
        self.mlp
            .shapes()
            .iter()
            .map(|(_, s)| {
                let r = start..start + s.iter().product::<usize>();
                start = r.end;
                r
            })
            .collect()
    }

    /// The stacked network on the tensors `vb` holds (names and shapes as
    /// [`Stack::shapes`]).
    pub fn build(&self, vb: &VarBuilder) -> Result<StackedMlpNet> {
        let shapes = self.shapes();
        let layers = shapes
            .chunks(2)
            .enumerate()
            .map(|(l, wb)| {
                Ok((
                    vb.get(wb[0].1.as_slice(), &wb[0].0)?,
                    vb.get(wb[1].1.as_slice(), &wb[1].0)?,
                    self.mlp.activation(l),
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(StackedMlpNet {
            layers,
            n: self.n,
            what: self.what,
        })
    }

    /// Per member, whether every gradient `grads` holds for the stack's
    /// tensors `vars` is finite: a u8 `[n]` on their device (1: finite),
    /// with no read back.
    pub fn finite_members(
        &self,
        vars: &[candle_core::Var],
        grads: &candle_core::backprop::GradStore,
    ) -> Result<Option<Tensor>> {
        let mut sums: Option<Tensor> = None;
        for v in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let s = g.flatten_from(1)?.sum(1)?;
                sums = Some(match sums {
                    None => s,
                    Some(t) => (t + s)?,
                });
            }
        }
        // NaN compares false, and infinity is above f32::MAX.
        sums.map(|s| s.abs()?.le(f32::MAX as f64)).transpose()
    }

    /// The error for the members whose `finite` entry (as
    /// [`Stack::finite_members`] gave, read back) is 0.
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

/// The `n` networks as one module: `x [n, batch, in]` -> `[n, batch, out]`,
/// member `k`'s rows through member `k`'s weights.
pub struct StackedMlpNet {
    /// `(w [n, in, out], b [n, 1, out], activation)` per layer.
    layers: Vec<(Tensor, Tensor, Activation)>,
    n: usize,
    what: &'static str,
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
        let mut x = x.clone();
        for (w, b, act) in &self.layers {
            x = act.apply_tensor(&x.matmul(w)?.broadcast_add(b)?)?;
        }
        Ok(x)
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
        let s = Stack::new(mlp(), 3, "PG offspring");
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
        let s = Stack::new(mlp(), n, "PG offspring");
        let m = members(n);
        let stacked = s
            .build(&constants(&s.shapes(), &s.join(&m).unwrap(), &dev).unwrap())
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

    #[test]
    fn a_non_finite_gradient_is_found_per_member() {
        let (dev, n) = (Device::Cpu, 3);
        let s = Stack::new(mlp(), n, "PG offspring");
        let params =
            crate::nn::ParamSet::from_flat(&s.shapes(), &s.join(&members(n)).unwrap(), &dev)
                .unwrap();
        let net = s.build(&params.trainable()).unwrap();
        let mut x = vec![0.5f32; n * 2 * 3];
        x[2 * 3] = f32::NAN; // member 1's first row
        let xs = Tensor::from_slice(&x, (n, 2, 3), &dev).unwrap();
        let grads = net
            .forward(&xs)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let finite = s.finite_members(params.vars(), &grads).unwrap().unwrap();
        let finite = finite.to_vec1::<u8>().unwrap();
        assert_eq!(finite, vec![1, 0, 1]);
        let e = s.diverged(&finite).unwrap().to_string();
        assert!(
            e.contains("PG offspring 1 of a stack of 3") && e.contains("diverged"),
            "{e}"
        );
        assert!(s.diverged(&[1, 1, 1]).is_none());
    }
}
