//! Stochastic behaviour for agents that collect their own experience
//! (PBT-ME's SAC agents): a squashed Gaussian over the policy layout.
//!
//! An agent's actor is the run's policy MLP with its last layer doubled:
//! `obs -> Dense -> tanh -> ... -> Dense(2A)`, the first `A` outputs the
//! Gaussian's mean `m`, the other `A` its pre-std `p`. It acts with
//! `a = tanh(m + (softplus(p) + min_std) * eps)`, `eps ~ N(0, I)`; the
//! archive stores its deterministic policy `tanh(m)`, which is exactly the
//! protocol's tanh MLP made of the actor's mean half ([`policy_of`]).
//!
//! Each env draws its noise from a stream of its own (seeded per env), and
//! only while its episode runs, so an exploring evaluation is the same
//! however the batch is split over servers or rerun after a failure.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use ccqd_schemas::nets::mlp::{forward, tanh, LayerOffsets};

use crate::policy::{stack, MlpLayout, PolicyError};

/// What an exploring evaluation runs: one actor per env, each env reset
/// from its reset seed and acting on noise from its noise seed.
#[derive(Clone, Copy, Debug)]
pub struct Exploration<'a> {
    /// The deterministic policies' layout (the actors double its last layer).
    pub layout: &'a MlpLayout,
    /// `[n]` actors, each `actor_layout(layout).num_params()` long.
    pub actors: &'a [&'a [f32]],
    pub reset_seeds: &'a [u64],
    pub noise_seeds: &'a [u64],
    /// The floor of the Gaussian's std.
    pub min_std: f32,
}

/// The actor's layout: `layout` with its last layer `2A` wide.
pub fn actor_layout(layout: &MlpLayout) -> MlpLayout {
    let mut sizes = layout.sizes.clone();
    *sizes.last_mut().expect("a layout has an output") *= 2;
    MlpLayout { sizes }
}

/// The deterministic policy `tanh(mean)` of an actor of `actor_layout(layout)`,
/// as `layout`'s parameters: every layer but the last as it is, of the last
/// the mean's columns and biases.
pub fn policy_of(layout: &MlpLayout, actor: &[f32]) -> Vec<f32> {
    let a = layout.act_dim();
    let hidden_params: usize = actor_layout(layout)
        .layers()
        .take(layout.sizes.len() - 2)
        .map(|(i, o)| i * o + o)
        .sum();
    let h = layout.sizes[layout.sizes.len() - 2];
    let (trunk, last) = actor.split_at(hidden_params);
    let mut p = Vec::with_capacity(layout.num_params());
    p.extend_from_slice(trunk);
    for row in last[..h * 2 * a].chunks_exact(2 * a) {
        p.extend_from_slice(&row[..a]);
    }
    p.extend_from_slice(&last[h * 2 * a..h * 2 * a + a]);
    p
}

/// `softplus(x) = ln(1 + e^x)`, without overflow.
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// `n` actors stacked for batched stochastic inference (`[n, num_params]`),
/// with each env's noise stream.
pub struct ExploringPopulation {
    layout: MlpLayout,
    n: usize,
    params: Vec<f32>,
    /// The hidden layers' offsets (tanh), and the last layer's.
    trunk: Vec<LayerOffsets>,
    last: LayerOffsets,
    noise: Vec<ChaCha8Rng>,
    min_std: f32,
}

impl ExploringPopulation {
    /// Actors of `actor_layout(layout)`, env `k` drawing noise from `noise_seeds[k]`.
    pub fn new(
        layout: &MlpLayout,
        actors: &[&[f32]],
        noise_seeds: &[u64],
        min_std: f32,
    ) -> Result<Self, PolicyError> {
        let full = actor_layout(layout);
        let flat = stack(actors, full.num_params())?;
        assert_eq!(actors.len(), noise_seeds.len(), "one noise seed per actor");
        let mut offsets = full.offsets();
        let last = offsets.pop().expect("a layout has a layer");
        Ok(ExploringPopulation {
            layout: full,
            n: actors.len(),
            params: flat,
            trunk: offsets,
            last,
            noise: noise_seeds
                .iter()
                .map(|&s| ChaCha8Rng::seed_from_u64(s))
                .collect(),
            min_std,
        })
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Sampled actions `[n, A]` for observations `obs [n, obs_dim]`; rows
    /// whose `active` entry is false stay 0 and draw no noise.
    pub fn act(&mut self, obs: &[f32], active: &[bool]) -> Result<Vec<f32>, PolicyError> {
        let (d, p) = (self.layout.obs_dim(), self.layout.num_params());
        let a = self.layout.act_dim() / 2;
        if obs.len() != self.n * d {
            return Err(PolicyError::ObsShape {
                got: obs.len(),
                n: self.n,
                obs_dim: d,
            });
        }
        // Noise first, env by env, so that it does not depend on threads.
        let mut eps = vec![0.0f32; self.n * a];
        for (k, rng) in self.noise.iter_mut().enumerate() {
            if active[k] {
                for e in &mut eps[k * a..(k + 1) * a] {
                    *e = StandardNormal.sample(rng);
                }
            }
        }
        let mut out = vec![0.0f32; self.n * a];
        let (trunk, (w_off, b_off, h, o)) = (&self.trunk, self.last);
        out.par_chunks_mut(a)
            .enumerate()
            .filter(|(k, _)| active[*k])
            .for_each_init(
                || (Vec::new(), Vec::new()),
                |(x, y), (k, out)| {
                    let theta = &self.params[k * p..(k + 1) * p];
                    x.clear();
                    x.extend_from_slice(&obs[k * d..(k + 1) * d]);
                    forward(trunk, theta, x, y);
                    let (w, b) = (&theta[w_off..w_off + h * o], &theta[b_off..b_off + o]);
                    let mut z = b.to_vec();
                    for (xi, row) in x.iter().zip(w.chunks_exact(o)) {
                        for (zj, wj) in z.iter_mut().zip(row) {
                            *zj += xi * wj;
                        }
                    }
                    for j in 0..a {
                        let std = softplus(z[a + j]) + self.min_std;
                        out[j] = tanh(z[j] + std * eps[k * a + j]);
                    }
                },
            );
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{act_one, LayoutInit};

    fn setup() -> (MlpLayout, Vec<f32>) {
        let layout = MlpLayout::new(4, &[6, 5], 2);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let actor = actor_layout(&layout).init(&mut rng);
        (layout, actor)
    }

    #[test]
    fn the_stored_policy_is_the_actors_mean_through_tanh() {
        let (layout, actor) = setup();
        let policy = policy_of(&layout, &actor);
        assert_eq!(policy.len(), layout.num_params());
        let obs = [0.3, -0.2, 0.9, 0.1];
        // The actor's raw outputs, by the plain reference forward pass.
        let full = actor_layout(&layout);
        let n_last = full.layers().last().map(|(i, o)| i * o + o).unwrap();
        let trunk_len = actor.len() - n_last;
        let trunk = MlpLayout::new(4, &[6], 5);
        let h = act_one(&trunk, &actor[..trunk_len], &obs);
        let last = &actor[trunk_len..];
        let z: Vec<f32> = (0..4)
            .map(|j| last[5 * 4 + j] + (0..5).map(|i| h[i] * last[i * 4 + j]).sum::<f32>())
            .collect();
        let greedy = act_one(&layout, &policy, &obs);
        for j in 0..2 {
            assert!(
                (greedy[j] - z[j].tanh()).abs() < 1e-5,
                "{greedy:?} vs {z:?}"
            );
        }
        // With no noise (std floor only, pre-std very negative) the behaviour is the policy.
        let mut quiet = actor.clone();
        for i in 0..5 {
            quiet[trunk_len + i * 4 + 2] = 0.0;
            quiet[trunk_len + i * 4 + 3] = 0.0;
        }
        quiet[trunk_len + 5 * 4 + 2] = -80.0;
        quiet[trunk_len + 5 * 4 + 3] = -80.0;
        let mut pop = ExploringPopulation::new(&layout, &[&quiet], &[1], 0.0).unwrap();
        let a = pop.act(&obs, &[true]).unwrap();
        let want = act_one(&layout, &policy_of(&layout, &quiet), &obs);
        for j in 0..2 {
            assert!((a[j] - want[j]).abs() < 1e-5, "{a:?} vs {want:?}");
        }
    }

    #[test]
    fn noise_is_per_env_and_only_while_active() {
        let (layout, actor) = setup();
        let obs: Vec<f32> = (0..12).map(|i| i as f32 / 12.0).collect();
        let refs = [actor.as_slice(); 3];
        let mut all = ExploringPopulation::new(&layout, &refs, &[7, 8, 9], 1e-3).unwrap();
        let mut alone = ExploringPopulation::new(&layout, &refs[..1], &[8], 1e-3).unwrap();
        let first = all.act(&obs, &[true, true, true]).unwrap();
        assert_ne!(first[0..2], first[2..4], "different streams");
        assert_eq!(alone.act(&obs[4..8], &[true]).unwrap(), first[2..4]);
        // An env that sits out a step does not advance its stream.
        let second = all.act(&obs, &[false, true, true]).unwrap();
        assert_eq!(second[0..2], [0.0, 0.0]);
        assert_eq!(alone.act(&obs[4..8], &[true]).unwrap(), second[2..4]);
        assert!(second.iter().all(|a| a.abs() <= 1.0));
    }

    #[test]
    fn wrong_shapes_are_errors() {
        let (layout, actor) = setup();
        assert!(ExploringPopulation::new(&layout, &[&actor[1..]], &[0], 1e-3).is_err());
        let mut pop = ExploringPopulation::new(&layout, &[&actor], &[0], 1e-3).unwrap();
        assert!(pop.act(&[0.0; 3], &[true]).is_err());
    }

    #[test]
    fn softplus_is_stable() {
        assert!((softplus(0.0) - 2f32.ln()).abs() < 1e-7);
        assert_eq!(softplus(100.0), 100.0);
        assert!(softplus(-100.0) >= 0.0 && softplus(-100.0) < 1e-40);
    }
}
