//! A dense MLP on a batch, with hand-written backpropagation.
//!
//! Parameters are one flat slice in the layout `policy.rs` uses for policies
//! (per layer `W [in, out]` row-major, then `b [out]`), so a policy's
//! parameter vector trains in place. Forward keeps every layer's output in a
//! [`Tape`]; backward turns `dL/d output` into parameter gradients and,
//! when asked, `dL/d input` (what flows from a critic into an actor).

use rand::Rng;

use super::activation::Activation;
use super::gemm::{matmul, Mat};

/// Layer sizes and activations of an MLP.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    /// `[in, h1, ..., out]`.
    pub sizes: Vec<usize>,
    pub hidden: Activation,
    pub output: Activation,
}

/// Layer outputs of one forward pass, reused between passes.
#[derive(Clone, Debug, Default)]
pub struct Tape {
    pub batch: usize,
    /// `acts[0]` = input `[batch, in]`; `acts[l + 1]` = output of layer `l`.
    pub acts: Vec<Vec<f32>>,
    delta: Vec<f32>,
    prev: Vec<f32>,
}

impl Tape {
    /// The network's output, `[batch, out]`.
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], |a| a.as_slice())
    }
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

    /// `(weight offset, fan_in, fan_out)` per layer; the bias follows the weights.
    fn layers(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let mut off = 0;
        self.sizes.windows(2).map(move |w| {
            let here = off;
            off += w[0] * w[1] + w[1];
            (here, w[0], w[1])
        })
    }

    pub fn num_params(&self) -> usize {
        self.layers().map(|(_, i, o)| i * o + o).sum()
    }

    /// LeCun-uniform weights U(+-sqrt(3 / fan_in)), zero biases.
    pub fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        let mut p = Vec::with_capacity(self.num_params());
        for (_, i, o) in self.layers() {
            let lim = (3.0 / i as f32).sqrt();
            p.extend((0..i * o).map(|_| rng.random_range(-lim..lim)));
            p.extend(std::iter::repeat_n(0.0, o));
        }
        p
    }

    /// Multiply-adds x 2 of one forward pass per input row.
    pub fn flops_per_row(&self) -> usize {
        2 * self.layers().map(|(_, i, o)| i * o).sum::<usize>()
    }

    /// Forward pass of `x [batch, in]`; the output is `tape.output()`.
    pub fn forward(&self, params: &[f32], x: &[f32], batch: usize, tape: &mut Tape) {
        assert_eq!(params.len(), self.num_params(), "parameter count");
        assert_eq!(x.len(), batch * self.input_dim(), "input shape");
        let n_layers = self.sizes.len() - 1;
        tape.batch = batch;
        tape.acts.resize_with(n_layers + 1, Vec::new);
        tape.acts[0].clear();
        tape.acts[0].extend_from_slice(x);
        for (l, (off, i, o)) in self.layers().enumerate() {
            let (w, b) = (
                &params[off..off + i * o],
                &params[off + i * o..off + i * o + o],
            );
            let (done, rest) = tape.acts.split_at_mut(l + 1);
            let y = &mut rest[0];
            y.clear();
            for _ in 0..batch {
                y.extend_from_slice(b);
            }
            matmul(y, Mat::new(&done[l], batch, i), Mat::new(w, i, o), true);
            let act = if l + 1 == n_layers {
                self.output
            } else {
                self.hidden
            };
            act.apply(y);
        }
    }

    /// Backward pass after `forward` on `tape`.
    ///
    /// * `d_out [batch, out]`: dL/d output (the activation's derivative is applied here);
    /// * `grads`: if given (`num_params` long), overwritten with dL/d params;
    /// * `d_in`: if given, set to dL/d input `[batch, in]`.
    ///
    /// Work that no requested gradient needs is skipped: a frozen critic
    /// (`grads = None`) costs one product per layer instead of two.
    pub fn backward(
        &self,
        params: &[f32],
        tape: &mut Tape,
        d_out: &[f32],
        mut grads: Option<&mut [f32]>,
        d_in: Option<&mut Vec<f32>>,
    ) {
        let batch = tape.batch;
        let n_layers = self.sizes.len() - 1;
        assert_eq!(
            d_out.len(),
            batch * self.output_dim(),
            "output gradient shape"
        );
        if let Some(g) = grads.as_deref() {
            assert_eq!(g.len(), self.num_params(), "gradient length");
        }
        let Tape {
            acts, delta, prev, ..
        } = tape;
        delta.clear();
        delta.extend_from_slice(d_out);
        self.output.backprop(delta, &acts[n_layers]);
        let want_input = d_in.is_some();
        let layers: Vec<_> = self.layers().collect();
        for (l, &(off, i, o)) in layers.iter().enumerate().rev() {
            if let Some(g) = grads.as_deref_mut() {
                let (gw, gb) = g[off..off + i * o + o].split_at_mut(i * o);
                matmul(
                    gw,
                    Mat::new(&acts[l], batch, i).t(),
                    Mat::new(delta, batch, o),
                    false,
                );
                gb.fill(0.0);
                for row in delta.chunks_exact(o) {
                    gb.iter_mut().zip(row).for_each(|(b, d)| *b += d);
                }
            }
            if l == 0 && !want_input {
                break;
            }
            prev.resize(batch * i, 0.0);
            let w = &params[off..off + i * o];
            matmul(
                prev,
                Mat::new(delta, batch, o),
                Mat::new(w, i, o).t(),
                false,
            );
            if l > 0 {
                self.hidden.backprop(prev, &acts[l]);
            }
            std::mem::swap(delta, prev);
        }
        if let Some(d_in) = d_in {
            d_in.clear();
            d_in.extend_from_slice(delta);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn loss(mlp: &Mlp, p: &[f32], x: &[f32], batch: usize, w: &[f32]) -> f64 {
        let mut tape = Tape::default();
        mlp.forward(p, x, batch, &mut tape);
        tape.output()
            .iter()
            .zip(w)
            .map(|(y, w)| (*y as f64) * (*w as f64))
            .sum()
    }

    /// The policy MLP (tanh everywhere) and a critic-like one (ReLU, linear
    /// output): analytic gradients against central finite differences in f64-ish
    /// precision (the loss is a fixed weighted sum of outputs).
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
            let mut tape = Tape::default();
            mlp.forward(&p, &x, batch, &mut tape);
            let mut g = vec![0.0; p.len()];
            let mut dx = Vec::new();
            mlp.backward(&p, &mut tape, &w, Some(&mut g), Some(&mut dx));
            let h = 2e-3f32; // small enough not to cross a ReLU kink
            for k in 0..p.len() {
                let (mut hi, mut lo) = (p.clone(), p.clone());
                hi[k] += h;
                lo[k] -= h;
                let fd = (loss(&mlp, &hi, &x, batch, &w) - loss(&mlp, &lo, &x, batch, &w))
                    / (2.0 * h as f64);
                assert!(
                    (g[k] as f64 - fd).abs() < 2e-3 * (1.0 + fd.abs()),
                    "{:?} param {k}: {} vs {fd}",
                    mlp.sizes,
                    g[k]
                );
            }
            for k in 0..x.len() {
                let (mut hi, mut lo) = (x.clone(), x.clone());
                hi[k] += h;
                lo[k] -= h;
                let fd = (loss(&mlp, &p, &hi, batch, &w) - loss(&mlp, &p, &lo, batch, &w))
                    / (2.0 * h as f64);
                assert!((dx[k] as f64 - fd).abs() < 2e-3 * (1.0 + fd.abs()));
            }
            // Skipping parameter gradients leaves the input gradient unchanged.
            let mut dx2 = Vec::new();
            mlp.forward(&p, &x, batch, &mut tape);
            mlp.backward(&p, &mut tape, &w, None, Some(&mut dx2));
            assert_eq!(dx, dx2);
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
        let mut tape = Tape::default();
        mlp.forward(&p, &obs, 1, &mut tape);
        let want = crate::policy::act_one(&layout, &p, &obs);
        for (g, w) in tape.output().iter().zip(&want) {
            assert!((g - w).abs() < 1e-5);
        }
    }
}
