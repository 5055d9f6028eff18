//! Double DQN (van Hasselt et al. 2016), the gradient variation of the
//! paper's Atari experiment (DQN-ME, and CCQD on conv policies), as the
//! official CCQD code computes it (`make_dqn_loss_fn`):
//!
//! ```text
//! a'  = argmax_a Q_online(s', a)
//! y   = scale * r + (1 - done) * discount * Q_target(s', a')
//! L   = mean over the batch of ((Q_online(s, a) - y) * (1 - truncation))^2
//! ```
//!
//! a squared error (not Huber), time-limit steps masked out as the TD3
//! critics do ([`crate::td3::regression_loss`]). The Q-network is any
//! module from observations to one value per action (a conv policy's
//! [`crate::nn::conv::ConvNet`]); a minibatch's `actions` column holds the
//! action indices.

use candle_core::{DType, Module, Result, Tensor};

use crate::td3::{regression_loss, MiniBatch};

/// The discount and reward scale of the TD target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DqnTarget {
    pub discount: f32,
    pub reward_scale: f32,
}

/// The values of the taken actions: `q [batch, actions]` at `actions [batch, 1]`
/// (the indices, which the replay buffer stores exactly as f32).
fn taken(q: &Tensor, actions: &Tensor) -> Result<Tensor> {
    q.gather(&actions.to_dtype(DType::U32)?, 1)
}

impl DqnTarget {
    /// The double-DQN target per row `[batch, 1]`, with no gradient: the
    /// online network picks the next action, the target network values it.
    pub fn targets(
        &self,
        online: &impl Module,
        target: &impl Module,
        batch: &MiniBatch,
    ) -> Result<Tensor> {
        let next = online.forward(&batch.next_obs)?.detach();
        let pick = next.argmax_keepdim(1)?;
        let next_v = target.forward(&batch.next_obs)?.gather(&pick, 1)?;
        let future = (&batch.not_done * next_v)?.affine(self.discount as f64, 0.0)?;
        (batch.rewards.affine(self.reward_scale as f64, 0.0)? + future)?
            .detach()
            .contiguous()
    }

    /// The loss of the online network against `targets` (from [`Self::targets`]).
    pub fn loss(
        &self,
        online: &impl Module,
        batch: &MiniBatch,
        targets: &Tensor,
    ) -> Result<Tensor> {
        let q = taken(&online.forward(&batch.obs)?, &batch.actions)?;
        regression_loss(&q, batch, targets)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{Activation, Mlp, ParamSet};
    use candle_core::Device;

    /// `[3, 4, 2]` Q-network values by hand: `W1 [3, 4]`, `b1`, ReLU, `W2 [4, 2]`, `b2`.
    fn q_by_hand(theta: &[f32], s: &[f32]) -> [f32; 2] {
        let h: Vec<f32> = (0..4)
            .map(|j| {
                (theta[12 + j] + (0..3).map(|i| s[i] * theta[i * 4 + j]).sum::<f32>()).max(0.0)
            })
            .collect();
        let mut q = [0.0; 2];
        for (a, v) in q.iter_mut().enumerate() {
            *v = theta[16 + 8 + a] + (0..4).map(|k| h[k] * theta[16 + k * 2 + a]).sum::<f32>();
        }
        q
    }

    #[test]
    fn the_double_dqn_target_and_loss_equal_a_hand_computation_on_a_fixed_minibatch() {
        let mlp = Mlp::new(vec![3, 4, 2], Activation::Relu, Activation::Linear);
        assert_eq!(mlp.num_params(), 26);
        let online: Vec<f32> = (0..26).map(|k| ((k * 5 % 11) as f32 - 5.0) * 0.1).collect();
        let target: Vec<f32> = (0..26)
            .map(|k| ((k * 9 % 17) as f32 - 8.0) * 0.08)
            .collect();
        let dev = Device::Cpu;
        let on_vars = ParamSet::from_flat(&mlp.shapes(), &online, &dev).unwrap();
        let tg_vars = ParamSet::from_flat(&mlp.shapes(), &target, &dev).unwrap();
        let on = mlp.build(&on_vars.trainable()).unwrap();
        let tg = mlp.build(&tg_vars.trainable()).unwrap();
        // Four transitions: one terminal, one cut by the time limit.
        let obs = [
            0.5f32, -1.0, 0.2, 1.0, 0.3, -0.7, -0.4, 0.9, 0.1, 0.0, 0.6, -0.2,
        ];
        let next = [
            0.1f32, 0.8, -0.5, -0.3, 0.2, 0.4, 0.7, -0.6, 0.3, 0.5, 0.5, 0.5,
        ];
        let actions = [1.0f32, 0.0, 1.0, 0.0];
        let rewards = [1.0f32, -0.5, 0.25, 2.0];
        let done = [0.0f32, 1.0, 0.0, 0.0];
        let trunc = [0.0f32, 0.0, 1.0, 0.0];
        let t = |v: &[f32], w: usize| Tensor::from_slice(v, (v.len() / w, w), &dev).unwrap();
        let one_minus = |v: &[f32]| t(v, 1).affine(-1.0, 1.0).unwrap();
        let batch = MiniBatch {
            obs: t(&obs, 3),
            actions: t(&actions, 1),
            rewards: t(&rewards, 1),
            not_done: one_minus(&done),
            not_truncated: one_minus(&trunc),
            next_obs: t(&next, 3),
        };
        let rule = DqnTarget {
            discount: 0.99,
            reward_scale: 2.0,
        };
        let y = rule.targets(&on, &tg, &batch).unwrap();
        let loss = rule.loss(&on, &batch, &y).unwrap();
        let mut want_y = [0.0f32; 4];
        let mut want_loss = 0.0f32;
        let argmax = |q: [f32; 2]| usize::from(q[1] > q[0]);
        let picks: Vec<usize> = (0..4)
            .map(|n| argmax(q_by_hand(&online, &next[3 * n..3 * n + 3])))
            .collect();
        let target_picks: Vec<usize> = (0..4)
            .map(|n| argmax(q_by_hand(&target, &next[3 * n..3 * n + 3])))
            .collect();
        // The minibatch tells double from plain DQN: the online network's
        // picks vary, and differ from the target network's on row 0.
        assert_eq!(
            (picks.clone(), target_picks),
            (vec![1, 0, 0, 0], vec![0, 0, 0, 0])
        );
        for n in 0..4 {
            let (s, s2) = (&obs[3 * n..3 * n + 3], &next[3 * n..3 * n + 3]);
            let pick = picks[n];
            want_y[n] = 2.0 * rewards[n] + (1.0 - done[n]) * 0.99 * q_by_hand(&target, s2)[pick];
            let err = (q_by_hand(&online, s)[actions[n] as usize] - want_y[n]) * (1.0 - trunc[n]);
            want_loss += err * err / 4.0;
        }
        let got_y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (g, w) in got_y.iter().zip(&want_y) {
            assert!((g - w).abs() < 1e-6, "{got_y:?} vs {want_y:?}");
        }
        let got = loss.to_scalar::<f32>().unwrap();
        assert!((got - want_loss).abs() < 1e-6, "{got} vs {want_loss}");
        // Only the online network learns, and only through Q(s, a).
        let g = loss.backward().unwrap();
        assert!(on_vars
            .vars()
            .iter()
            .any(|v| g.get(v.as_tensor()).is_some()));
        assert!(tg_vars
            .vars()
            .iter()
            .all(|v| g.get(v.as_tensor()).is_none()));
        // The online network chose the next actions: with it swapped for the
        // target network (plain DQN), the targets change.
        let plain = rule.targets(&tg, &tg, &batch).unwrap();
        assert_ne!(
            plain.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            got_y
        );
    }
}
