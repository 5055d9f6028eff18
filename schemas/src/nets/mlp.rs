//! The policy network every ccqd peer agrees on, so that parameters can
//! travel (server-side rollouts, the policy service) and act the same
//! everywhere: `obs -> Dense(h1) -> tanh -> ... -> Dense(act) -> tanh`.
//!
//! Parameters of one policy are one flat `f32` vector, layer by layer:
//! `W [in, out]` row-major, then `b [out]`. [`forward`] is the reference
//! arithmetic; the optimizer's evaluation, the policy service and the env
//! server's rollouts all call it, so the same parameters give the same
//! actions bit for bit on machines with the same CPU features (AVX2+FMA
//! fuses multiply-adds; without it the rounding differs slightly).

use serde::{Deserialize, Serialize};

/// Layer sizes of a policy MLP: `[obs_dim, h1, ..., act_dim]`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MlpLayout {
    pub sizes: Vec<usize>,
}

/// Where one dense layer lives in a flat parameter vector:
/// (weight offset, bias offset, fan_in, fan_out).
pub type LayerOffsets = (usize, usize, usize, usize);

impl MlpLayout {
    pub fn new(obs_dim: usize, hidden: &[usize], act_dim: usize) -> Self {
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(act_dim);
        MlpLayout { sizes }
    }

    /// Is this a usable layout (at least input and output, no zero width)?
    pub fn is_valid(&self) -> bool {
        self.sizes.len() >= 2 && self.sizes.iter().all(|&s| s > 0)
    }

    /// (fan_in, fan_out) per layer.
    pub fn layers(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.sizes.windows(2).map(|w| (w[0], w[1]))
    }

    /// Offsets of each layer within one policy's parameters.
    pub fn offsets(&self) -> Vec<LayerOffsets> {
        let mut out = Vec::new();
        let mut off = 0;
        for (i, o) in self.layers() {
            out.push((off, off + i * o, i, o));
            off += i * o + o;
        }
        out
    }

    /// Number of parameters of one policy.
    pub fn num_params(&self) -> usize {
        self.layers().map(|(i, o)| i * o + o).sum()
    }

    pub fn obs_dim(&self) -> usize {
        self.sizes[0]
    }

    pub fn act_dim(&self) -> usize {
        *self.sizes.last().unwrap()
    }

    /// The widest layer (scratch size of [`forward`]).
    pub fn widest(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(0)
    }

    /// Multiply-adds of one forward pass of one policy on one observation.
    pub fn flops_per_step(&self) -> usize {
        2 * self.layers().map(|(i, o)| i * o).sum::<usize>()
    }
}

/// `tanh`, to a few ulp: the rational approximation XLA and Eigen use on
/// CPU (a 13/6 polynomial ratio on [-7.9, 7.9]). `f32::tanh` is a libm call
/// that cost more than the matmul it follows; every ccqd peer uses this one.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = x2 * A13 + A11;
    p = x2 * p + A9;
    p = x2 * p + A7;
    p = x2 * p + A5;
    p = x2 * p + A3;
    p = x2 * p + A1;
    p *= x;
    let mut q = x2 * B6 + B4;
    q = x2 * q + B2;
    q = x2 * q + B0;
    p / q
}

/// One policy's forward pass: `x` holds the observation on entry and the
/// action on return (`y` is scratch). `layers` comes from
/// [`MlpLayout::offsets`] and `theta` must fit it. Uses AVX2+FMA when the
/// CPU has them (the same loop, with fused multiply-adds).
pub fn forward(layers: &[LayerOffsets], theta: &[f32], x: &mut Vec<f32>, y: &mut Vec<f32>) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features forward_avx2 is compiled for.
            return unsafe { forward_avx2(layers, theta, x, y) };
        }
    }
    forward_generic::<false>(layers, theta, x, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn forward_avx2(layers: &[LayerOffsets], theta: &[f32], x: &mut Vec<f32>, y: &mut Vec<f32>) {
    forward_generic::<true>(layers, theta, x, y)
}

#[inline(always)]
fn forward_generic<const FUSED: bool>(
    layers: &[LayerOffsets],
    theta: &[f32],
    x: &mut Vec<f32>,
    y: &mut Vec<f32>,
) {
    for &(w_off, b_off, i, o) in layers {
        y.clear();
        y.extend_from_slice(&theta[b_off..b_off + o]);
        let w = &theta[w_off..w_off + i * o];
        // y += x[k] * W[k, :] for each input k: contiguous rows, vectorised.
        for (xk, row) in x.iter().zip(w.chunks_exact(o)) {
            for (yj, wj) in y.iter_mut().zip(row) {
                // mul_add is one instruction with FMA, a slow libm call without.
                *yj = if FUSED {
                    xk.mul_add(*wj, *yj)
                } else {
                    *yj + xk * wj
                };
            }
        }
        y.iter_mut().for_each(|v| *v = tanh(*v));
        std::mem::swap(x, y);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_tanh_matches_libm() {
        for i in -20_000..=20_000 {
            let x = i as f32 * 1e-3;
            assert!((tanh(x) - x.tanh()).abs() <= 2e-6, "tanh({x})");
        }
        assert_eq!(tanh(0.0), 0.0);
        assert!(tanh(f32::INFINITY) <= 1.0 && tanh(-1e30) >= -1.0);
    }

    #[test]
    fn forward_matches_a_plain_evaluation() {
        let layout = MlpLayout::new(2, &[3], 1);
        assert_eq!(layout.num_params(), 2 * 3 + 3 + 3 + 1);
        let theta: Vec<f32> = (0..layout.num_params())
            .map(|k| 0.1 * k as f32 - 0.5)
            .collect();
        let obs = [0.7f32, -1.2];
        let (mut x, mut y) = (obs.to_vec(), Vec::new());
        forward(&layout.offsets(), &theta, &mut x, &mut y);
        let h: Vec<f32> = (0..3)
            .map(|j| (theta[6 + j] + obs[0] * theta[j] + obs[1] * theta[3 + j]).tanh())
            .collect();
        let want = (theta[12] + (0..3).map(|k| h[k] * theta[9 + k]).sum::<f32>()).tanh();
        assert!((x[0] - want).abs() < 1e-5, "{} vs {want}", x[0]);
    }
}
