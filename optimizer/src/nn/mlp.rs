//! A dense MLP on a batch, with hand-written backpropagation.
//!
//! Parameters are one flat slice in the layout `policy.rs` uses for policies
//! (per layer `W [in, out]` row-major, then `b [out]`), so a policy's
//! parameter vector trains in place. Forward keeps every layer's output in a
//! [`Tape`]; backward turns `dL/d output` into parameter gradients and,
//! when asked, `dL/d input` (what flows from a critic into an actor).

use std::borrow::Cow;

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
    /// `acts[0]` = input `[batch, in]` (without the shared suffix, if any);
    /// `acts[l + 1]` = output of layer `l`.
    pub acts: Vec<Vec<f32>>,
    /// The row-constant input of [`Mlp::forward_with_shared`] (empty otherwise).
    shared: Vec<f32>,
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
        self.forward_with_shared(params, x, &[], batch, tape)
    }

    /// Forward pass where every input row is `[x_r, shared]`: `x [batch,
    /// in - shared.len()]` varies by row, `shared` is the same for all of
    /// them (a PeVFA's policy embedding). `shared`'s product with the first
    /// layer is computed once, as part of that layer's bias, instead of
    /// once per row.
    pub fn forward_with_shared(
        &self,
        params: &[f32],
        x: &[f32],
        shared: &[f32],
        batch: usize,
        tape: &mut Tape,
    ) {
        assert_eq!(params.len(), self.num_params(), "parameter count");
        assert!(shared.len() <= self.input_dim(), "shared input width");
        let x_cols = self.input_dim() - shared.len();
        assert_eq!(x.len(), batch * x_cols, "input shape");
        let n_layers = self.sizes.len() - 1;
        tape.batch = batch;
        tape.shared.clear();
        tape.shared.extend_from_slice(shared);
        tape.acts.resize_with(n_layers + 1, Vec::new);
        tape.acts[0].clear();
        tape.acts[0].extend_from_slice(x);
        for (l, (off, i, o)) in self.layers().enumerate() {
            let (w, b) = (
                &params[off..off + i * o],
                &params[off + i * o..off + i * o + o],
            );
            // Rows `[i - shared, i)` of the first layer's W meet `shared`.
            let i_rows = if l == 0 { x_cols } else { i };
            let (w_rows, w_shared) = w.split_at(i_rows * o);
            let bias: Cow<[f32]> = if l == 0 && !shared.is_empty() {
                let mut bias = b.to_vec();
                matmul(
                    &mut bias,
                    Mat::new(shared, 1, shared.len()),
                    Mat::new(w_shared, shared.len(), o),
                    true,
                );
                Cow::Owned(bias)
            } else {
                Cow::Borrowed(b)
            };
            let (done, rest) = tape.acts.split_at_mut(l + 1);
            let y = &mut rest[0];
            y.clear();
            for _ in 0..batch {
                y.extend_from_slice(&bias);
            }
            matmul(
                y,
                Mat::new(&done[l], batch, i_rows),
                Mat::new(w_rows, i_rows, o),
                true,
            );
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
        grads: Option<&mut [f32]>,
        d_in: Option<&mut Vec<f32>>,
    ) {
        self.backward_with_shared(params, tape, d_out, grads, d_in, None)
    }

    /// [`Mlp::backward`] after [`Mlp::forward_with_shared`]: `d_in` is then
    /// `[batch, in - shared.len()]`, and `d_shared`, if given, is set to
    /// dL/d shared summed over the rows.
    pub fn backward_with_shared(
        &self,
        params: &[f32],
        tape: &mut Tape,
        d_out: &[f32],
        mut grads: Option<&mut [f32]>,
        d_in: Option<&mut Vec<f32>>,
        mut d_shared: Option<&mut Vec<f32>>,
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
            acts,
            delta,
            prev,
            shared,
            ..
        } = tape;
        delta.clear();
        delta.extend_from_slice(d_out);
        self.output.backprop(delta, &acts[n_layers]);
        let want_input = d_in.is_some();
        let layers: Vec<_> = self.layers().collect();
        let c = shared.len();
        for (l, &(off, i, o)) in layers.iter().enumerate().rev() {
            let i_rows = if l == 0 { i - c } else { i };
            if l == 0 && c > 0 {
                // The shared part's gradients need only the column sums of delta.
                let mut sums = vec![0.0f32; o];
                for row in delta.chunks_exact(o) {
                    sums.iter_mut().zip(row).for_each(|(s, d)| *s += d);
                }
                let w_shared = &params[off + i_rows * o..off + i * o];
                if let Some(g) = grads.as_deref_mut() {
                    let gw = &mut g[off + i_rows * o..off + i * o];
                    for (k, &v) in shared.iter().enumerate() {
                        gw[k * o..(k + 1) * o]
                            .iter_mut()
                            .zip(&sums)
                            .for_each(|(g, s)| *g = v * s);
                    }
                }
                if let Some(ds) = d_shared.as_deref_mut() {
                    ds.clear();
                    ds.resize(c, 0.0);
                    matmul(
                        ds,
                        Mat::new(&sums, 1, o),
                        Mat::new(w_shared, c, o).t(),
                        false,
                    );
                }
            }
            if let Some(g) = grads.as_deref_mut() {
                let (gw, gb) = g[off..off + i * o + o].split_at_mut(i * o);
                matmul(
                    &mut gw[..i_rows * o],
                    Mat::new(&acts[l], batch, i_rows).t(),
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
            prev.resize(batch * i_rows, 0.0);
            let w = &params[off..off + i_rows * o];
            matmul(
                prev,
                Mat::new(delta, batch, o),
                Mat::new(w, i_rows, o).t(),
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

    /// A row-constant input suffix gives what the concatenated input gives:
    /// outputs, parameter gradients, the per-row input gradient, and the
    /// suffix's gradient summed over rows (up to float rounding: the sums run
    /// in another order).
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
        let full: Vec<f32> = x
            .chunks_exact(7 - c)
            .flat_map(|r| r.iter().chain(&shared).copied())
            .collect();
        let d_out: Vec<f32> = (0..batch).map(|_| rng.random_range(-1.0..1.0)).collect();
        let close = |a: &[f32], b: &[f32]| {
            assert_eq!(a.len(), b.len());
            for (u, v) in a.iter().zip(b) {
                assert!((u - v).abs() < 1e-5 * (1.0 + v.abs()), "{u} vs {v}");
            }
        };

        let mut t_full = Tape::default();
        mlp.forward(&p, &full, batch, &mut t_full);
        let (mut g_full, mut d_full) = (vec![0.0; p.len()], Vec::new());
        mlp.backward(
            &p,
            &mut t_full,
            &d_out,
            Some(&mut g_full),
            Some(&mut d_full),
        );

        let mut t = Tape::default();
        mlp.forward_with_shared(&p, &x, &shared, batch, &mut t);
        close(t.output(), t_full.output());
        let (mut g, mut d_x, mut d_s) = (vec![0.0; p.len()], Vec::new(), Vec::new());
        mlp.backward_with_shared(
            &p,
            &mut t,
            &d_out,
            Some(&mut g),
            Some(&mut d_x),
            Some(&mut d_s),
        );
        close(&g, &g_full);
        let want_x: Vec<f32> = d_full
            .chunks_exact(7)
            .flat_map(|r| r[..7 - c].to_vec())
            .collect();
        close(&d_x, &want_x);
        let want_s: Vec<f32> = (0..c)
            .map(|k| d_full.chunks_exact(7).map(|r| r[7 - c + k]).sum())
            .collect();
        close(&d_s, &want_s);
        // The plain pass on the same tape forgets the suffix.
        mlp.forward(&p, &full, batch, &mut t);
        close(t.output(), t_full.output());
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
