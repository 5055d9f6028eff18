//! Policies: the protocol's networks ([`PolicyLayout`]), stored flat, one
//! `Vec<f32>` per policy, and a [`Population`] of them for batched
//! inference.
//!
//! * The MLP ([`ccqd_schemas::nets::mlp`]: `obs -> Dense -> tanh -> ... -> Dense(A)
//!   -> tanh`) acts through the protocol's reference forward pass, so env
//!   servers running rollouts act exactly as evaluation here does.
//! * The conv net ([`ccqd_schemas::nets::conv`]) acts by the argmax of its
//!   Q-values, computed by [`crate::nn::conv::ConvNet`] (one network per
//!   thread, as everywhere). Its action is one index, carried as an f32
//!   value (exact below 2^24) until it goes on the wire as i64.

pub mod stochastic;

use candle_core::{Device, Module, Tensor};
use rand::Rng;
use rayon::prelude::*;

pub use ccqd_schemas::nets::layout::PolicyLayout;
pub use ccqd_schemas::nets::mlp::MlpLayout;
use ccqd_schemas::nets::mlp::{forward, LayerOffsets};

use crate::nn::constants;
use crate::nn::conv::{Conv, ConvNet};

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

impl LayoutInit for PolicyLayout {
    /// A conv layout that does not fit together has no parameters (runs
    /// check layouts with [`PolicyLayout::fits`] before they start).
    fn init(&self, rng: &mut impl Rng) -> Vec<f32> {
        match self {
            PolicyLayout::Mlp(m) => m.init(rng),
            PolicyLayout::Conv(c) => Conv::new(c.clone()).map_or(Vec::new(), |c| c.init(rng)),
        }
    }
}

/// A conv policy's network on the CPU, its tensors copied from `params`.
fn conv_net(conv: &Conv, params: &[f32]) -> Result<ConvNet, PolicyError> {
    let vb = constants(&conv.shapes(), params, &Device::Cpu).map_err(network)?;
    conv.build(&vb).map_err(network)
}

fn network(e: candle_core::Error) -> PolicyError {
    PolicyError::Network(e.to_string())
}

/// Greedy actions (as f32 indices) of one conv net for `rows` frames.
fn conv_actions(net: &ConvNet, frames: &[f32], rows: usize) -> Result<Vec<f32>, PolicyError> {
    let x = Tensor::from_slice(frames, (rows, frames.len() / rows.max(1)), &Device::Cpu)
        .map_err(network)?;
    let q = net.forward(&x).map_err(network)?;
    let picks = q
        .argmax(1)
        .and_then(|a| a.to_vec1::<u32>())
        .map_err(network)?;
    Ok(picks.into_iter().map(|a| a as f32).collect())
}

/// `n` policies, ready to act: `[n, num_params]` stacked for the MLP, one
/// network per policy for the conv net.
///
/// MLP inference is a batched mat-vec per layer, parallel across policies
/// with rayon (one contiguous group of policies per thread). candle's
/// batched matmul was measured first: with one observation per policy it
/// runs `n` separate 1 x in x out GEMMs and reached ~0.7 GFLOP/s on 100
/// (256, 256) policies, 64% of an ME generation (`cargo bench -p
/// ccqd-tests --bench me_generation`); this loop streams each weight
/// matrix once per step.
pub struct Population {
    layout: PolicyLayout,
    n: usize,
    params: Stacked,
}

/// A population's parameters as inference reads them: the MLPs' stacked
/// flat, or one conv network per policy.
enum Stacked {
    Mlp {
        layout: MlpLayout,
        params: Vec<f32>,
        /// (weight offset, bias offset, fan_in, fan_out) per layer, within one policy.
        layers: Vec<LayerOffsets>,
    },
    Conv(Vec<ConvNet>),
}

impl Population {
    /// The policies of `params` (each `layout.num_params()` long).
    pub fn new(layout: &PolicyLayout, params: &[&[f32]]) -> Result<Self, PolicyError> {
        let p = layout.num_params();
        let stacked = match layout {
            PolicyLayout::Mlp(m) => Stacked::Mlp {
                layout: m.clone(),
                params: stack(params, p)?,
                layers: m.offsets(),
            },
            PolicyLayout::Conv(c) => {
                let conv = Conv::new(c.clone()).map_err(PolicyError::Layout)?;
                for (k, x) in params.iter().enumerate() {
                    check_len(k, x, p)?;
                }
                Stacked::Conv(
                    params
                        .par_iter()
                        .map(|x| conv_net(&conv, x))
                        .collect::<Result<_, _>>()?,
                )
            }
        };
        Ok(Population {
            layout: layout.clone(),
            n: params.len(),
            params: stacked,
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
        let (d, a) = (self.layout.obs_dim(), self.layout.act_dim());
        if obs.len() != self.n * d {
            return Err(PolicyError::ObsShape {
                got: obs.len(),
                n: self.n,
                obs_dim: d,
            });
        }
        let mut out = vec![0.0f32; self.n * a];
        let skip = |k: usize| active.is_some_and(|m| !m[k]);
        match &self.params {
            Stacked::Mlp {
                layout,
                params,
                layers,
            } => {
                let p = layout.num_params();
                let threads = rayon::current_num_threads().max(1);
                let per = self.n.div_ceil(threads).max(1);
                out.par_chunks_mut(per * a)
                    .enumerate()
                    .for_each(|(c, out)| {
                        let widest = layout.widest();
                        let (mut x, mut y) =
                            (Vec::with_capacity(widest), Vec::with_capacity(widest));
                        for (r, out) in out.chunks_mut(a).enumerate() {
                            let k = c * per + r;
                            if skip(k) {
                                continue;
                            }
                            x.clear();
                            x.extend_from_slice(&obs[k * d..(k + 1) * d]);
                            forward(layers, &params[k * p..(k + 1) * p], &mut x, &mut y);
                            out.copy_from_slice(&x);
                        }
                    });
            }
            Stacked::Conv(nets) => {
                out.par_iter_mut()
                    .zip(nets.par_iter())
                    .enumerate()
                    .filter(|(k, _)| !skip(*k))
                    .try_for_each(|(k, (out, net))| {
                        *out = conv_actions(net, &obs[k * d..(k + 1) * d], 1)?[0];
                        Ok::<_, PolicyError>(())
                    })?;
            }
        }
        Ok(out)
    }
}

/// Actions of one policy for many observations, `obs [n, obs_dim]` ->
/// `[n, act_dim]`, with the same arithmetic as [`Population::act`] (so a
/// served policy acts as it did during evaluation: bit for bit for the
/// MLP; the conv net's products may round differently by batch size, and
/// the argmax of Q-values equal to a few ulp may differ). `params` must
/// fit `layout`.
pub fn act_shared(
    layout: &PolicyLayout,
    params: &[f32],
    obs: &[f32],
) -> Result<Vec<f32>, PolicyError> {
    let (d, a) = (layout.obs_dim(), layout.act_dim());
    check_len(0, params, layout.num_params())?;
    if !obs.len().is_multiple_of(d.max(1)) {
        return Err(PolicyError::ObsShape {
            got: obs.len(),
            n: obs.len() / d.max(1),
            obs_dim: d,
        });
    }
    let n = obs.len() / d.max(1);
    let mut out = vec![0.0f32; n * a];
    match layout {
        PolicyLayout::Mlp(m) => {
            let layers = m.offsets();
            let widest = m.widest();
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
        }
        PolicyLayout::Conv(c) => {
            let conv = Conv::new(c.clone()).map_err(PolicyError::Layout)?;
            let net = conv_net(&conv, params)?;
            const ROWS: usize = 16;
            out.par_chunks_mut(ROWS)
                .zip(obs.par_chunks(d * ROWS))
                .try_for_each(|(out, frames)| {
                    out.copy_from_slice(&conv_actions(&net, frames, out.len())?);
                    Ok::<_, PolicyError>(())
                })?;
        }
    }
    Ok(out)
}

/// A conv policy's actions as the wire carries them: f32 indices to i64.
pub fn action_indices(actions: &[f32]) -> Vec<i64> {
    actions.iter().map(|&a| a as i64).collect()
}

fn check_len(index: usize, x: &[f32], want: usize) -> Result<(), PolicyError> {
    match x.len() == want {
        true => Ok(()),
        false => Err(PolicyError::ParamCount {
            index,
            got: x.len(),
            want,
        }),
    }
}

/// `params` back to back (`[n, p]`), each checked to hold `p` values.
pub fn stack(params: &[&[f32]], p: usize) -> Result<Vec<f32>, PolicyError> {
    let mut flat = Vec::with_capacity(params.len() * p);
    for (k, x) in params.iter().enumerate() {
        check_len(k, x, p)?;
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
    #[error("the policy layout does not fit together: {0}")]
    Layout(String),
    #[error("the policy network failed: {0}")]
    Network(String),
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
        let pop = Population::new(&layout.clone().into(), &refs).unwrap();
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
        let pop = Population::new(&layout.clone().into(), &refs).unwrap();
        assert_eq!(
            act_shared(&layout.clone().into(), &p, &obs).unwrap(),
            pop.act(&obs, None).unwrap()
        );
    }

    #[test]
    fn wrong_shapes_are_errors() {
        let layout = PolicyLayout::Mlp(MlpLayout::new(2, &[3], 1));
        assert!(Population::new(&layout, &[&[0.0; 5]]).is_err());
        let p = vec![0.0; layout.num_params()];
        let pop = Population::new(&layout, &[&p]).unwrap();
        assert!(pop.act(&[0.0; 3], None).is_err());
        assert!(act_shared(&layout, &p[1..], &[0.0; 2]).is_err());
        assert!(act_shared(&layout, &p, &[0.0; 3]).is_err());
        let conv = PolicyLayout::Conv(small_conv());
        assert!(Population::new(&conv, &[&p]).is_err());
        let mut bad = small_conv();
        bad.input = [1, 2, 2];
        let bad = PolicyLayout::Conv(bad);
        assert!(matches!(
            Population::new(&bad, &[]),
            Err(PolicyError::Layout(_))
        ));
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

    fn small_conv() -> ccqd_schemas::nets::conv::ConvLayout {
        use ccqd_schemas::nets::conv::Nonlinearity::{LeakyRelu, Relu};
        crate::nn::conv::small_test_layout(Relu, LeakyRelu)
    }

    #[test]
    fn conv_policies_act_by_the_argmax_of_the_reference_q_values() {
        use ccqd_schemas::nets::conv::{argmax, forward};
        let c = small_conv();
        let layout = PolicyLayout::Conv(c.clone());
        let places = c.places().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let params: Vec<Vec<f32>> = (0..6)
            .map(|_| {
                let mut p = layout.init(&mut rng);
                p.iter_mut().for_each(|x| *x += rng.random_range(-0.2..0.2));
                p
            })
            .collect();
        let refs: Vec<&[f32]> = params.iter().map(|p| p.as_slice()).collect();
        let d = c.obs_dim();
        let obs: Vec<f32> = (0..6 * d)
            .map(|_| rng.random_range(0..=255u8) as f32)
            .collect();
        let pop = Population::new(&layout, &refs).unwrap();
        let got = pop.act(&obs, None).unwrap();
        let mask = [true, true, false, true, true, false];
        let masked = pop.act(&obs, Some(&mask)).unwrap();
        let mut distinct = std::collections::BTreeSet::new();
        for k in 0..6 {
            let q = forward(&c, &places, &params[k], &obs[k * d..(k + 1) * d]).unwrap();
            assert_eq!(got[k], argmax(&q) as f32, "policy {k}: {q:?}");
            assert_eq!(masked[k], if mask[k] { got[k] } else { 0.0 });
            distinct.insert(got[k] as u32);
            // One policy on many rows acts as the population does.
            let all = act_shared(&layout, &params[k], &obs).unwrap();
            assert_eq!(all[k], got[k]);
        }
        assert!(distinct.len() > 1, "the test tells policies apart");
    }
}
