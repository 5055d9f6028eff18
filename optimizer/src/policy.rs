//! Policies: the MLP `obs -> Dense(h1) -> tanh -> Dense(h2) -> tanh -> Dense(A) -> tanh`,
//! stored flat (one `Vec<f32>` per policy), and a [`Population`] of them
//! stacked into candle tensors for batched inference.
//!
//! Flat layout, layer by layer: `W [in, out]` row-major, then `b [out]`.

use candle_core::{DType, Device, Tensor};
use rand::Rng;

/// Layer sizes of a policy MLP: `[obs_dim, h1, ..., act_dim]`.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct MlpLayout {
    pub sizes: Vec<usize>,
}

impl MlpLayout {
    pub fn new(obs_dim: usize, hidden: &[usize], act_dim: usize) -> Self {
        let mut sizes = vec![obs_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(act_dim);
        MlpLayout { sizes }
    }

    /// (fan_in, fan_out) per layer.
    pub fn layers(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.sizes.windows(2).map(|w| (w[0], w[1]))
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

    /// LeCun-uniform weights, U(+-sqrt(3 / fan_in)), and zero biases.
    pub fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        let mut p = Vec::with_capacity(self.num_params());
        for (i, o) in self.layers() {
            let lim = (3.0 / i as f32).sqrt();
            p.extend((0..i * o).map(|_| rng.random_range(-lim..lim)));
            p.extend(std::iter::repeat_n(0.0, o));
        }
        p
    }

    /// Multiply-adds of one forward pass of one policy on one observation.
    pub fn flops_per_step(&self) -> usize {
        2 * self.layers().map(|(i, o)| i * o).sum::<usize>()
    }
}

/// `n` policies stacked per layer: `W [n, in, out]`, `b [n, 1, out]`.
pub struct Population {
    layout: MlpLayout,
    n: usize,
    weights: Vec<Tensor>,
    biases: Vec<Tensor>,
}

impl Population {
    /// Stacks `params` (each `layout.num_params()` long).
    pub fn new(layout: &MlpLayout, params: &[&[f32]]) -> candle_core::Result<Self> {
        let n = params.len();
        let dev = Device::Cpu;
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        let mut offset = 0;
        for (i, o) in layout.layers() {
            let mut w = Vec::with_capacity(n * i * o);
            let mut b = Vec::with_capacity(n * o);
            for p in params {
                assert_eq!(p.len(), layout.num_params(), "policy parameter count");
                w.extend_from_slice(&p[offset..offset + i * o]);
                b.extend_from_slice(&p[offset + i * o..offset + i * o + o]);
            }
            offset += i * o + o;
            weights.push(Tensor::from_vec(w, (n, i, o), &dev)?);
            biases.push(Tensor::from_vec(b, (n, 1, o), &dev)?);
        }
        Ok(Population {
            layout: layout.clone(),
            n,
            weights,
            biases,
        })
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Actions of policy `k` for observation row `k`: `obs [n, obs_dim]` -> `[n, act_dim]`.
    pub fn act(&self, obs: &[f32]) -> candle_core::Result<Vec<f32>> {
        let mut x = Tensor::from_slice(obs, (self.n, 1, self.layout.obs_dim()), &Device::Cpu)?;
        for (w, b) in self.weights.iter().zip(&self.biases) {
            x = x.matmul(w)?.broadcast_add(b)?.tanh()?;
        }
        x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
    }
}

/// The same forward pass for one policy, in plain Rust (the reference the
/// batched version is tested against).
pub fn act_one(layout: &MlpLayout, params: &[f32], obs: &[f32]) -> Vec<f32> {
    let mut x = obs.to_vec();
    let mut offset = 0;
    for (i, o) in layout.layers() {
        let w = &params[offset..offset + i * o];
        let b = &params[offset + i * o..offset + i * o + o];
        x = (0..o)
            .map(|j| (b[j] + (0..i).map(|k| x[k] * w[k * o + j]).sum::<f32>()).tanh())
            .collect();
        offset += i * o + o;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn batched_inference_matches_the_reference_per_policy() {
        let layout = MlpLayout::new(5, &[16, 8], 3);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let params: Vec<Vec<f32>> = (0..7)
            .map(|_| {
                let mut p = layout.init(&mut rng);
                p.iter_mut().for_each(|x| *x += rng.random_range(-0.1..0.1)); // non-zero biases too
                p
            })
            .collect();
        let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
        let pop = Population::new(&layout, &refs).unwrap();
        let obs: Vec<f32> = (0..7 * 5).map(|_| rng.random_range(-2.0..2.0)).collect();
        let got = pop.act(&obs).unwrap();
        for k in 0..7 {
            let want = act_one(&layout, &params[k], &obs[k * 5..(k + 1) * 5]);
            for (g, w) in got[k * 3..(k + 1) * 3].iter().zip(&want) {
                assert!((g - w).abs() < 1e-5, "policy {k}: {g} vs {w}");
            }
        }
    }

    #[test]
    fn lecun_init_bounds_and_zero_biases() {
        let layout = MlpLayout::new(11, &[256, 256], 3);
        assert_eq!(
            layout.num_params(),
            11 * 256 + 256 + 256 * 256 + 256 + 256 * 3 + 3
        );
        let p = layout.init(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let lim = (3.0f32 / 11.0).sqrt();
        assert!(p[..11 * 256].iter().all(|w| w.abs() <= lim));
        assert!(p[11 * 256..11 * 256 + 256].iter().all(|&b| b == 0.0));
        let max = p[..11 * 256].iter().fold(0.0f32, |m, w| m.max(w.abs()));
        assert!(max > 0.9 * lim, "uniform up to the bound");
    }
}
