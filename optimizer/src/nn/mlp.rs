//! Dense MLPs: [`Mlp`] is the architecture (sizes and activations, its
//! flat parameter layout and initialisation); [`MlpNet`] is the network as
//! a candle `Module`, its tensors taken from a `VarBuilder`;
//! [`SharedSuffixNet`] is one whose inputs end in values every row shares
//! (a PeVFA's head).
//!
//! The flat layout is the one [`crate::policy`] uses for policies (per layer
//! `W [in, out]` row-major, then `b [out]`), so a policy's parameter vector
//! trains as it is stored.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;

use super::activation::Activation;
use super::ops::{dense, matmul};
use super::params::Shapes;

/// Layer sizes and activations of an MLP.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    /// `[in, h1, ..., out]`.
    pub sizes: Vec<usize>,
    pub hidden: Activation,
    pub output: Activation,
}

impl Mlp {
    pub fn new(sizes: Vec<usize>, hidden: Activation, output: Activation) -> Self {
        assert!(sizes.len() >= 2, "an MLP has an input and an output size");
        Mlp {
            sizes,
            hidden,
            output,
        }
    }

    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    pub fn output_dim(&self) -> usize {
        *self.sizes.last().unwrap()
    }

    /// `(fan_in, fan_out)` per layer.
    fn layers(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.sizes.windows(2).map(|w| (w[0], w[1]))
    }

    pub fn num_params(&self) -> usize {
        self.layers().map(|(i, o)| i * o + o).sum()
    }

    /// Tensor names and shapes in flat order: `{l}.weight [in, out]`, `{l}.bias [out]`.
    pub fn shapes(&self) -> Shapes {
        self.layers()
            .enumerate()
            .flat_map(|(l, (i, o))| {
                [
                    (format!("{l}.weight"), vec![i, o]),
                    (format!("{l}.bias"), vec![o]),
                ]
            })
            .collect()
    }

    /// LeCun-uniform weights U(+-sqrt(3 / fan_in)), zero biases.
    pub fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        let mut p = Vec::with_capacity(self.num_params());
        for (i, o) in self.layers() {
            let lim = (3.0 / i as f32).sqrt();
            p.extend((0..i * o).map(|_| rng.random_range(-lim..lim)));
            p.extend(std::iter::repeat_n(0.0, o));
        }
        p
    }

    /// Multiply-adds x 2 of one forward pass per input row.
    pub fn flops_per_row(&self) -> usize {
        2 * self.layers().map(|(i, o)| i * o).sum::<usize>()
    }

    /// The network on the tensors `vb` holds (names as [`Mlp::shapes`]).
    pub fn build(&self, vb: &VarBuilder) -> Result<MlpNet> {
        let layers = (0..self.sizes.len() - 1)
            .map(|l| self.dense(vb, l))
            .collect::<Result<Vec<_>>>()?;
        Ok(MlpNet { layers })
    }

    /// Layer `l` (`{l}.weight`, `{l}.bias`).
    fn dense(&self, vb: &VarBuilder, l: usize) -> Result<Dense> {
        let (i, o) = (self.sizes[l], self.sizes[l + 1]);
        Ok(Dense {
            w: vb.get((i, o), &format!("{l}.weight"))?,
            b: vb.get(o, &format!("{l}.bias"))?,
            act: self.activation(l),
        })
    }

    /// Layer `l`'s activation.
    pub(crate) fn activation(&self, l: usize) -> Activation {
        match l + 2 == self.sizes.len() {
            true => self.output,
            false => self.hidden,
        }
    }

    /// [`Mlp::shapes`] with the first weight held as two tensors: its first
    /// `in - c` rows `0.weight.x` and its last `c` rows `0.weight.shared`
    /// (the flat layout is the same: the rows are contiguous). For inputs
    /// whose last `c` values are the same on every row ([`SharedSuffixNet`]).
    pub fn shapes_with_shared_suffix(&self, c: usize) -> Shapes {
        assert!(
            c <= self.sizes[0],
            "a suffix of {c} of {} inputs",
            self.sizes[0]
        );
        let mut shapes = self.shapes();
        let h = self.sizes[1];
        shapes.splice(
            0..1,
            [
                ("0.weight.x".to_string(), vec![self.sizes[0] - c, h]),
                ("0.weight.shared".to_string(), vec![c, h]),
            ],
        );
        shapes
    }

    /// The network on the tensors `vb` holds, named as
    /// [`Mlp::shapes_with_shared_suffix`] with suffix size `c`.
    pub fn build_with_shared_suffix(&self, vb: &VarBuilder, c: usize) -> Result<SharedSuffixNet> {
        if c > self.sizes[0] {
            candle_core::bail!("a shared suffix of {c} of {} inputs", self.sizes[0]);
        }
        let h = self.sizes[1];
        let first = Dense {
            w: vb.get((self.sizes[0] - c, h), "0.weight.x")?,
            b: vb.get(h, "0.bias")?,
            act: self.activation(0),
        };
        Ok(SharedSuffixNet {
            w_shared: vb.get((c, h), "0.weight.shared")?,
            first,
            rest: (1..self.sizes.len() - 1)
                .map(|l| self.dense(vb, l))
                .collect::<Result<_>>()?,
        })
    }
}

/// One layer: `act(x W + b)`, `W [in, out]`, `b [out]`.
#[derive(Clone, Debug)]
pub struct Dense {
    pub w: Tensor,
    pub b: Tensor,
    pub act: Activation,
}

impl Module for Dense {
    /// `x [batch, in]` -> `[batch, out]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        dense(x, &self.w, &self.b, self.act)
    }
}

/// An MLP as a candle module.
#[derive(Clone, Debug)]
pub struct MlpNet {
    pub layers: Vec<Dense>,
}

impl Module for MlpNet {
    /// `x [batch, in]` -> `[batch, out]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.layers.iter().try_fold(x.clone(), |h, l| l.forward(&h))
    }
}

impl MlpNet {
    /// The last layer (a PeVFA reads a policy's through it).
    pub fn last(&self) -> &Dense {
        self.layers.last().expect("an MLP has a layer")
    }
}

/// An MLP on inputs whose every row is `[x_r, shared]`: `x [batch, in -
/// c]` varies by row, `shared [c]` is the same for all of them (a PeVFA's
/// policy embedding). `shared`'s product with the first layer is computed
/// once, as part of that layer's bias, instead of once per row; the first
/// weight is two tensors, so nothing cuts it, forward or backward.
#[derive(Clone, Debug)]
pub struct SharedSuffixNet {
    /// The first layer on `x` (its weight: the first `in - c` rows).
    first: Dense,
    /// The first weight's last `c` rows.
    w_shared: Tensor,
    rest: Vec<Dense>,
}

impl SharedSuffixNet {
    /// `[batch, out]` of the rows `[x_r, shared]`.
    pub fn forward(&self, x: &Tensor, shared: &Tensor) -> Result<Tensor> {
        let f = &self.first;
        let bias = (&f.b + matmul(&shared.unsqueeze(0)?, &self.w_shared)?.squeeze(0)?)?;
        let h = dense(x, &f.w, &bias, f.act)?;
        self.rest.iter().try_fold(h, |h, l| l.forward(&h))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::params::{constants, ParamSet};
    use candle_core::{Device, Var};
    use rand::SeedableRng;

    fn tensor(v: Vec<f32>, rows: usize) -> Tensor {
        let cols = v.len() / rows;
        Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// Weighted sum of the outputs: a scalar loss with a known gradient.
    fn loss(y: &Tensor, w: &[f32]) -> Tensor {
        let w = tensor(w.to_vec(), y.dim(0).unwrap());
        (y * w).unwrap().sum_all().unwrap()
    }

    /// The policy MLP (tanh everywhere) and a critic-like one (leaky ReLU,
    /// linear output): autograd's parameter and input gradients against
    /// central finite differences of the same loss in f64.
    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for mlp in [
            Mlp::new(vec![4, 6, 5, 2], Activation::Tanh, Activation::Tanh),
            Mlp::new(
                vec![3, 7, 1],
                Activation::LeakyRelu(0.01),
                Activation::Linear,
            ),
        ] {
            let batch = 3;
            let mut p = mlp.init(&mut rng);
            p.iter_mut().for_each(|v| *v += rng.random_range(-0.2..0.2));
            let x: Vec<f32> = (0..batch * mlp.input_dim())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let w: Vec<f32> = (0..batch * mlp.output_dim())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let value = |p: &[f32], x: &[f32]| -> f64 {
                let net = mlp
                    .build(&constants(&mlp.shapes(), p, &Device::Cpu).unwrap())
                    .unwrap();
                let y = net.forward(&tensor(x.to_vec(), batch)).unwrap();
                loss(&y, &w).to_scalar::<f32>().unwrap() as f64
            };
            let params = ParamSet::from_flat(&mlp.shapes(), &p, &Device::Cpu).unwrap();
            let net = mlp.build(&params.trainable()).unwrap();
            let xv = Var::from_tensor(&tensor(x.clone(), batch)).unwrap();
            let grads = loss(&net.forward(&xv).unwrap(), &w).backward().unwrap();
            let g: Vec<f32> = params
                .vars()
                .iter()
                .flat_map(|v| values(grads.get(v).unwrap()))
                .collect();
            let dx = values(grads.get(&xv).unwrap());
            let h = 2e-3f32; // small enough not to cross a ReLU kink
            let fd = |f: &dyn Fn(f32) -> f64| (f(h) - f(-h)) / (2.0 * h as f64);
            for k in 0..p.len() {
                let d = fd(&|e| {
                    let mut q = p.clone();
                    q[k] += e;
                    value(&q, &x)
                });
                assert!(
                    (g[k] as f64 - d).abs() < 2e-3 * (1.0 + d.abs()),
                    "{:?} param {k}: {} vs {d}",
                    mlp.sizes,
                    g[k]
                );
            }
            for k in 0..x.len() {
                let d = fd(&|e| {
                    let mut y = x.clone();
                    y[k] += e;
                    value(&p, &y)
                });
                assert!(
                    (dx[k] as f64 - d).abs() < 2e-3 * (1.0 + d.abs()),
                    "input {k}"
                );
            }
        }
    }

    /// A row-constant input suffix gives what the concatenated input gives:
    /// outputs, parameter gradients (in the same flat order), the per-row
    /// input gradient, and the suffix's gradient summed over rows.
    #[test]
    fn a_shared_input_suffix_matches_the_concatenated_input() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mlp = Mlp::new(
            vec![7, 9, 4, 1],
            Activation::LeakyRelu(0.01),
            Activation::Linear,
        );
        let (batch, c) = (6, 3);
        let p = mlp.init(&mut rng);
        let x: Vec<f32> = (0..batch * (7 - c))
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let shared: Vec<f32> = (0..c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let dev = Device::Cpu;
        let xv = Var::from_tensor(&tensor(x.clone(), batch)).unwrap();
        let sv = Var::from_slice(&shared, c, &dev).unwrap();
        let run = |suffix: bool| {
            let (params, y) = if suffix {
                let shapes = mlp.shapes_with_shared_suffix(c);
                let params = ParamSet::from_flat(&shapes, &p, &dev).unwrap();
                let net = mlp
                    .build_with_shared_suffix(&params.trainable(), c)
                    .unwrap();
                let y = net.forward(&xv, &sv).unwrap();
                (params, y)
            } else {
                let params = ParamSet::from_flat(&mlp.shapes(), &p, &dev).unwrap();
                let net = mlp.build(&params.trainable()).unwrap();
                let rows = sv.unsqueeze(0).unwrap().broadcast_as((batch, c)).unwrap();
                let y = net
                    .forward(&Tensor::cat(&[xv.as_tensor(), &rows], 1).unwrap())
                    .unwrap();
                (params, y)
            };
            let w: Vec<f32> = (0..batch).map(|r| r as f32 * 0.3 - 0.7).collect();
            let grads = loss(&y, &w).backward().unwrap();
            let mut all = values(&y);
            for v in params.vars().iter().chain([&xv, &sv]) {
                all.extend(values(grads.get(v).unwrap()));
            }
            all
        };
        let (a, b) = (run(true), run(false));
        assert_eq!(a.len(), b.len());
        for (u, v) in a.iter().zip(&b) {
            assert!((u - v).abs() < 1e-5 * (1.0 + v.abs()), "{u} vs {v}");
        }
    }

    #[test]
    fn forward_matches_the_policy_reference() {
        use crate::policy::LayoutInit;
        let layout = crate::policy::MlpLayout::new(5, &[8, 6], 2);
        let mlp = Mlp::new(layout.sizes.clone(), Activation::Tanh, Activation::Tanh);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let p = layout.init(&mut rng);
        let obs: Vec<f32> = (0..5).map(|i| i as f32 * 0.3 - 0.6).collect();
        let net = mlp
            .build(&constants(&mlp.shapes(), &p, &Device::Cpu).unwrap())
            .unwrap();
        let got = values(&net.forward(&tensor(obs.clone(), 1)).unwrap());
        let want = crate::policy::act_one(&layout, &p, &obs);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5);
        }
    }
}
