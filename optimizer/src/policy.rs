//! Policies: the protocol's MLP ([`ccqd_schemas::mlp`]: `obs -> Dense -> tanh
//! -> ... -> Dense(A) -> tanh`, stored flat, one `Vec<f32>` per policy), and a
//! [`Population`] of them stacked for batched inference. The arithmetic is
//! the protocol's reference forward pass, so env servers running rollouts
//! act exactly as evaluation here does.

use rand::Rng;
use rayon::prelude::*;

pub use ccqd_schemas::mlp::MlpLayout;
use ccqd_schemas::mlp::{forward, LayerOffsets};

/// LeCun-uniform initialisation of a policy of a layout.
pub trait LayoutInit {
    /// LeCun-uniform weights, U(+-sqrt(3 / fan_in)), and zero biases.
    fn init(&self, rng: &mut impl Rng) -> Vec<f32>;
}

impl LayoutInit for MlpLayout {
    fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        let mut p = Vec::with_capacity(self.num_params());
        for (i, o) in self.layers() {
            let lim = (3.0 / i as f32).sqrt();
            p.extend((0..i * o).map(|_| rng.random_range(-lim..lim)));
            p.extend(std::iter::repeat_n(0.0, o));
        }
        p
    }
}

/// `n` policies, their parameters stacked back to back (`[n, num_params]`).
///
/// Inference is a batched mat-vec per layer, parallel across policies with
/// rayon (one contiguous group of policies per thread). candle's batched
/// matmul was measured first: with one observation per policy it runs
/// `n` separate 1 x in x out GEMMs and reached ~0.7 GFLOP/s on 100 (256, 256)
/// policies, 64% of an ME generation (`cargo bench -p ccqd-tests --bench
/// me_generation`); this loop streams each weight matrix once per step.
pub struct Population {
    layout: MlpLayout,
    n: usize,
    params: Vec<f32>,
    /// (weight offset, bias offset, fan_in, fan_out) per layer, within one policy.
    layers: Vec<LayerOffsets>,
}

impl Population {
    /// Stacks `params` (each `layout.num_params()` long).
    pub fn new(layout: &MlpLayout, params: &[&[f32]]) -> Result<Self, PolicyError> {
        Ok(Population {
            layout: layout.clone(),
            n: params.len(),
            params: stack(params, layout.num_params())?,
            layers: layout.offsets(),
        })
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Actions of policy `k` for observation row `k`: `obs [n, obs_dim]` ->
    /// `[n, act_dim]`. Rows whose `active` entry is false are left at 0 and
    /// cost nothing (finished episodes).
    pub fn act(&self, obs: &[f32], active: Option<&[bool]>) -> Result<Vec<f32>, PolicyError> {
        let (d, a, p) = (
            self.layout.obs_dim(),
            self.layout.act_dim(),
            self.layout.num_params(),
        );
        if obs.len() != self.n * d {
            return Err(PolicyError::ObsShape {
                got: obs.len(),
                n: self.n,
                obs_dim: d,
            });
        }
        let mut out = vec![0.0f32; self.n * a];
        let threads = rayon::current_num_threads().max(1);
        let per = self.n.div_ceil(threads).max(1);
        out.par_chunks_mut(per * a)
            .enumerate()
            .for_each(|(c, out)| {
                let widest = self.layout.widest();
                let (mut x, mut y) = (Vec::with_capacity(widest), Vec::with_capacity(widest));
                for (r, out) in out.chunks_mut(a).enumerate() {
                    let k = c * per + r;
                    if active.is_some_and(|m| !m[k]) {
                        continue;
                    }
                    let theta = &self.params[k * p..(k + 1) * p];
                    x.clear();
                    x.extend_from_slice(&obs[k * d..(k + 1) * d]);
                    forward(&self.layers, theta, &mut x, &mut y);
                    out.copy_from_slice(&x);
                }
            });
        Ok(out)
    }
}

/// Actions of one policy for many observations, `obs [n, obs_dim]` ->
/// `[n, act_dim]`, row by row with the same arithmetic as
/// [`Population::act`] (so a served policy acts bit for bit as it did
/// during evaluation). `params` must fit `layout`.
pub fn act_shared(layout: &MlpLayout, params: &[f32], obs: &[f32]) -> Vec<f32> {
    assert_eq!(params.len(), layout.num_params(), "parameter count");
    let (d, a) = (layout.obs_dim(), layout.act_dim());
    let n = obs.len() / d;
    let layers = layout.offsets();
    let mut out = vec![0.0f32; n * a];
    let widest = layout.widest();
    out.par_chunks_mut(a * 64)
        .zip(obs.par_chunks(d * 64))
        .for_each(|(out, obs)| {
            let (mut x, mut y) = (Vec::with_capacity(widest), Vec::with_capacity(widest));
            for (out, row) in out.chunks_mut(a).zip(obs.chunks(d)) {
                x.clear();
                x.extend_from_slice(row);
                forward(&layers, params, &mut x, &mut y);
                out.copy_from_slice(&x);
            }
        });
    out
}

/// `params` back to back (`[n, p]`), each checked to hold `p` values.
pub fn stack(params: &[&[f32]], p: usize) -> Result<Vec<f32>, PolicyError> {
    let mut flat = Vec::with_capacity(params.len() * p);
    for (k, x) in params.iter().enumerate() {
        if x.len() != p {
            return Err(PolicyError::ParamCount {
                index: k,
                got: x.len(),
                want: p,
            });
        }
        flat.extend_from_slice(x);
    }
    Ok(flat)
}

/// Shape errors of policy parameters and observations.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("policy {index} has {got} parameters, the layout needs {want}")]
    ParamCount {
        index: usize,
        got: usize,
        want: usize,
    },
    #[error("observations have {got} values, {n} policies x {obs_dim} expected")]
    ObsShape {
        got: usize,
        n: usize,
        obs_dim: usize,
    },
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
        let got = pop.act(&obs, None).unwrap();
        let mask = [true, false, true, true, false, true, true];
        let masked = pop.act(&obs, Some(&mask)).unwrap();
        for k in 0..7 {
            if mask[k] {
                assert_eq!(masked[k * 3..(k + 1) * 3], got[k * 3..(k + 1) * 3]);
            } else {
                assert_eq!(
                    masked[k * 3..(k + 1) * 3],
                    [0.0; 3],
                    "inactive rows are skipped"
                );
            }
            let want = act_one(&layout, &params[k], &obs[k * 5..(k + 1) * 5]);
            for (g, w) in got[k * 3..(k + 1) * 3].iter().zip(&want) {
                assert!((g - w).abs() < 1e-5, "policy {k}: {g} vs {w}");
            }
        }
    }

    #[test]
    fn one_policy_on_many_rows_matches_the_population_bit_for_bit() {
        let layout = MlpLayout::new(4, &[8], 2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let p = layout.init(&mut rng);
        let obs: Vec<f32> = (0..130 * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
        let refs: Vec<&[f32]> = (0..130).map(|_| p.as_slice()).collect();
        let pop = Population::new(&layout, &refs).unwrap();
        assert_eq!(act_shared(&layout, &p, &obs), pop.act(&obs, None).unwrap());
    }

    #[test]
    fn wrong_shapes_are_errors() {
        let layout = MlpLayout::new(2, &[3], 1);
        assert!(Population::new(&layout, &[&[0.0; 5]]).is_err());
        let pop = Population::new(&layout, &[&vec![0.0; layout.num_params()]]).unwrap();
        assert!(pop.act(&[0.0; 3], None).is_err());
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
