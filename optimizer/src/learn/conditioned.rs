//! Descriptor-conditioned TD3 (DCG-ME, Faldor et al. 2023; DCRL-ME,
//! Faldor et al. 2024): a critic `Q(s, a | d')` and an actor `pi(s | d')`
//! conditioned on a target descriptor `d'`, learned as plain TD3 on an
//! augmented MDP whose observation is `[s, d']` and whose reward is
//! shaped by how close the episode's descriptor came to the target.
//!
//! * [`DescriptorScale`]: descriptors normalised to `[-1, 1]` by the
//!   task's bounds, `d^ = 2 (d - low) / (high - low) - 1` (QDax's);
//! * [`conditioned`]: a transition of the augmented MDP, with reward
//!   `max(r + offset, 0) * exp(-|d^ - d^'|_2 / lengthscale)`: `d^` is
//!   the episode's achieved descriptor, `d^'` its target. The offset and
//!   the clip at 0 are QDax's reward wrappers, which keep the shaped
//!   reward from favouring a miss when rewards are negative;
//! * [`fold_actor`]: the actor at a fixed target as a plain policy of the
//!   task, the target folded into the first layer's bias (actor injection).
//!
//! A critic of `[s, d', a]` is QDax's `[s, a, d']` with its first layer's
//! input rows permuted: the same function class and initial distribution.

use candle_core::{Module, Result, Tensor};

use crate::learn::replay::transition::{Observation, Transition};
use crate::learn::td3::q_value;
use crate::nn::ops::cat_columns;
use crate::nn::MlpNet;

/// The task's descriptor bounds, to normalise descriptors to `[-1, 1]`.
#[derive(Clone, Debug, PartialEq)]
pub struct DescriptorScale {
    pub low: Vec<f64>,
    pub high: Vec<f64>,
}

impl DescriptorScale {
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// `2 (d - low) / (high - low) - 1` per dimension.
    pub fn normalise(&self, d: &[f32]) -> Vec<f32> {
        d.iter()
            .zip(self.low.iter().zip(&self.high))
            .map(|(&v, (&lo, &hi))| (2.0 * (v as f64 - lo) / (hi - lo) - 1.0) as f32)
            .collect()
    }
}

/// `exp(-|a - b|_2 / lengthscale)`: 1 on the target, `1/e` one length away.
pub fn similarity(a: &[f32], b: &[f32], lengthscale: f32) -> f32 {
    let d2: f32 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    (-d2.sqrt() / lengthscale).exp()
}

/// `t` in the augmented MDP of target `target` (normalised): observations
/// `[s, target]`, reward `max(r + reward_offset, 0) * similarity(achieved,
/// target)` with `achieved` the episode's normalised descriptor. `None`
/// for an image task's transition (packed frames).
pub fn conditioned(
    t: &Transition,
    achieved: &[f32],
    target: &[f32],
    reward_offset: f64,
    lengthscale: f32,
) -> Option<Transition> {
    let with_target = |o: &Observation| -> Option<Observation> {
        Some(o.values()?.iter().chain(target).copied().collect())
    };
    let shaped =
        (t.reward + reward_offset).max(0.0) * similarity(achieved, target, lengthscale) as f64;
    Some(Transition {
        obs: with_target(&t.obs)?,
        action: t.action.clone(),
        reward: shaped,
        next_obs: with_target(&t.next_obs)?,
        terminated: t.terminated,
        truncated: t.truncated,
        state_desc: Vec::new(),
    })
}

/// The policy gradient loss of a plain policy through a conditioned
/// critic at one target: `L = -mean Q1([s, goal], pi(s))`, `obs [batch,
/// obs_dim]`, `goal [batch, D]` (the target on every row). Differentiate
/// it with the critic frozen.
pub fn policy_loss_at(actor: &MlpNet, q1: &MlpNet, obs: &Tensor, goal: &Tensor) -> Result<Tensor> {
    q_value(q1, &cat_columns(obs, goal)?, &actor.forward(obs)?)?
        .mean_all()?
        .neg()
}

/// The conditioned actor (`sizes = [obs_dim + D, h1, ..., act_dim]`, flat
/// as [`crate::nn::Mlp`] lays it out) at target `target` (normalised, `D`
/// values) as a policy of `[obs_dim, h1, ..., act_dim]`: the first layer's
/// rows for the target go into its bias, `b0' = b0 + target . W0[obs_dim..]`.
pub fn fold_actor(sizes: &[usize], params: &[f32], target: &[f32]) -> Vec<f32> {
    let (input, h) = (sizes[0], sizes[1]);
    let obs_dim = input - target.len();
    let (w0, rest) = params.split_at(input * h);
    let (b0, rest) = rest.split_at(h);
    let mut bias = b0.to_vec();
    for (j, &d) in target.iter().enumerate() {
        let row = &w0[(obs_dim + j) * h..(obs_dim + j + 1) * h];
        bias.iter_mut().zip(row).for_each(|(b, &w)| *b += d * w);
    }
    let mut folded = Vec::with_capacity(params.len() - target.len() * h);
    folded.extend_from_slice(&w0[..obs_dim * h]);
    folded.extend_from_slice(&bias);
    folded.extend_from_slice(rest);
    folded
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::policy::{act_one, LayoutInit, MlpLayout};

    #[test]
    fn descriptors_normalise_to_plus_minus_one_by_the_bounds() {
        let s = DescriptorScale {
            low: vec![0.0, -30.0],
            high: vec![1.0, 30.0],
        };
        assert_eq!(s.normalise(&[0.0, 30.0]), vec![-1.0, 1.0]);
        assert_eq!(s.normalise(&[0.75, -15.0]), vec![0.5, -0.5]);
    }

    /// The shaped reward, against the formula worked by hand: reward -0.5
    /// with offset 1 is 0.5; the target 0.3 away at lengthscale 0.1 keeps
    /// `e^-3` of it; a reward below -offset is clipped to 0.
    #[test]
    fn the_reward_is_the_offset_clipped_reward_times_the_similarity() {
        let t = Transition {
            obs: vec![1.0, 2.0].into(),
            action: vec![0.5],
            reward: -0.5,
            next_obs: vec![3.0, 4.0].into(),
            terminated: true,
            truncated: false,
            state_desc: vec![0.9],
        };
        let c = conditioned(&t, &[0.1, 0.2], &[0.1, -0.1], 1.0, 0.1).unwrap();
        assert_eq!(c.obs, vec![1.0, 2.0, 0.1, -0.1].into());
        assert_eq!(c.next_obs, vec![3.0, 4.0, 0.1, -0.1].into());
        assert!(
            (c.reward - 0.5 * (-3.0f64).exp()).abs() < 1e-6,
            "{}",
            c.reward
        );
        assert!(c.terminated && !c.truncated && c.state_desc.is_empty());
        let low = Transition { reward: -2.0, ..t };
        assert_eq!(
            conditioned(&low, &[0.0], &[0.0], 1.0, 0.1).unwrap().reward,
            0.0
        );
        assert_eq!(similarity(&[0.2], &[0.2], 0.1), 1.0);
    }

    /// A folded actor acts as the conditioned actor does on `[s, d']`.
    #[test]
    fn a_folded_actor_acts_as_the_conditioned_one_at_its_target() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let conditioned = MlpLayout::new(5, &[7, 6], 2);
        let plain = MlpLayout::new(3, &[7, 6], 2);
        let mut theta = conditioned.init(&mut rng);
        theta
            .iter_mut()
            .for_each(|v| *v += rng.random_range(-0.2..0.2));
        let target = [0.4, -0.7];
        let folded = fold_actor(&conditioned.sizes, &theta, &target);
        assert_eq!(folded.len(), plain.num_params());
        for _ in 0..5 {
            let s: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
            let with: Vec<f32> = s.iter().chain(&target).copied().collect();
            let (a, b) = (
                act_one(&plain, &folded, &s),
                act_one(&conditioned, &theta, &with),
            );
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        }
    }
}
