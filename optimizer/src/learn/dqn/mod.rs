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
//! critics do ([`crate::learn::td3::regression_loss`]). The Q-network is any
//! module from observations to one value per action (a conv policy's
//! [`crate::nn::conv::ConvNet`]); a minibatch's `actions` column holds the
//! action indices.
//!
//! [`DqnLearner`] is a conv policy learning by it (the greedy network of
//! DQN-ME); [`dqn_variation`] is DQN as a variation operator: each
//! archived parent takes a few updates with a fresh optimiser and a target
//! network of its own.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::learn::replay::buffer::Batch;
use crate::learn::replay::frames::FrameReplay;
use crate::learn::td3::{regression_loss, MiniBatch};
use crate::nn::conv::Conv;
use crate::nn::{Adam, Param, ParamSet, Trainable};

/// The discount and reward scale of the TD target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DqnTarget {
    pub discount: f32,
    pub reward_scale: f32,
}

/// The values of the taken actions: `q [batch, actions]` at `actions [batch, 1]`
/// (the indices, which the replay buffer stores exactly as f32), or a
/// stack's, `[n, batch, ...]`.
pub(crate) fn taken(q: &Tensor, actions: &Tensor) -> Result<Tensor> {
    q.gather(&actions.to_dtype(DType::U32)?, D::Minus1)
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
        self.targets_of(
            &online.forward(&batch.next_obs)?,
            &target.forward(&batch.next_obs)?,
            batch,
        )
    }

    /// [`Self::targets`] from the two networks' Q-values of the next
    /// observations (for networks that share a computed representation, or
    /// a stack's, `[n, batch, actions]`).
    pub fn targets_of(
        &self,
        next_online: &Tensor,
        next_target: &Tensor,
        batch: &MiniBatch,
    ) -> Result<Tensor> {
        let pick = next_online.detach().argmax_keepdim(D::Minus1)?;
        let next_v = next_target.detach().gather(&pick, D::Minus1)?;
        // Broadcast: a stack's members may share one minibatch's rewards.
        let future = batch
            .not_done
            .broadcast_mul(&next_v)?
            .affine(self.discount as f64, 0.0)?;
        (batch.rewards.affine(self.reward_scale as f64, 0.0)?)
            .broadcast_add(&future)?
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
        self.loss_of(&online.forward(&batch.obs)?, batch, targets)
    }

    /// [`Self::loss`] from the online network's Q-values of the observations.
    pub fn loss_of(&self, q: &Tensor, batch: &MiniBatch, targets: &Tensor) -> Result<Tensor> {
        regression_loss(&taken(q, &batch.actions)?, batch, targets)
    }
}

/// DQN's settings for one training call.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DqnSettings {
    pub rule: DqnTarget,
    pub batch_size: usize,
    /// Updates between hard copies of the online network into the target.
    pub target_period: u64,
}

/// A conv Q-network learning by double DQN: its parameters, its target
/// copy, its Adam state and its update count (all checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DqnLearner {
    pub online: Param,
    pub target: Param,
    pub adam: Adam,
    /// The target becomes a copy of the online network after each update
    /// that starts with `updates` a multiple of the period. The greedy
    /// network counts from 0 (it copies after its 1st, 11th, ... update, as
    /// the official code's global step); a mutated offspring from 1 (after
    /// its 10th, 20th, ...).
    pub updates: u64,
}

impl DqnLearner {
    /// A learner from `theta`, its target a copy, fresh Adam at rate `lr`.
    pub fn new(theta: Vec<f32>, lr: f32, updates: u64) -> Self {
        DqnLearner {
            adam: Adam::new(theta.len(), lr),
            target: Param(theta.clone()),
            online: Param(theta),
            updates,
        }
    }

    /// `steps` updates, each on a minibatch of `buffer` drawn from `rng`;
    /// returns the last update's loss (0 with no steps or an empty buffer,
    /// which trains nothing).
    pub fn train(
        &mut self,
        conv: &Conv,
        dev: &Device,
        buffer: &FrameReplay,
        steps: usize,
        s: DqnSettings,
        rng: &mut ChaCha8Rng,
    ) -> Result<f32> {
        if buffer.is_empty() || steps == 0 {
            return Ok(0.0);
        }
        let shapes = conv.shapes();
        let mut online = Trainable::load(&shapes, &self.online.0, &self.adam, dev)?;
        let net = conv.build(&online.params.trainable())?;
        let mut target_params = ParamSet::from_flat(&shapes, &self.target.0, dev)?;
        let mut target = conv.build(&target_params.frozen())?;
        // The last step's loss, read once the steps are done.
        let (mut batch, mut loss) = (Batch::default(), None);
        for _ in 0..steps {
            buffer
                .sample_into(rng, s.batch_size, &mut batch)
                .map_err(candle_core::Error::msg)?;
            // The action column holds the indices.
            let mb = MiniBatch::of(&batch, buffer.obs_dim, 1, dev)?;
            let y = s.rule.targets(&net, &target, &mb)?;
            let l = s.rule.loss(&net, &mb, &y)?;
            online.step(&l.backward()?)?;
            loss = Some(l.detach());
            if self.updates.is_multiple_of(s.target_period) {
                // Copied on the device; read back once, after the steps.
                target_params = online.params.copy()?;
                target = conv.build(&target_params.frozen())?;
            }
            self.updates += 1;
        }
        online.store(&mut self.online.0, &mut self.adam)?;
        self.target.0 = target_params.to_flat()?;
        loss.map_or(Ok(0.0), |l| l.to_scalar::<f32>())
    }
}

/// How long and how fast a DQN offspring learns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mutation {
    pub steps: usize,
    pub lr: f32,
}

/// DQN as a variation operator: each of `parents` takes `m.steps` updates
/// (fresh Adam at `m.lr`, its own target network starting as its copy), on
/// minibatches from its own seed. Offspring are independent, so on the
/// CPU they are spread over threads whole: the same result on any core
/// count; elsewhere they train as one stack ([`stacked`]). With an empty
/// buffer the parents come back unchanged.
pub fn dqn_variation(
    conv: &Conv,
    dev: &Device,
    buffer: &FrameReplay,
    parents: Vec<Vec<f32>>,
    seeds: &[u64],
    m: Mutation,
    s: DqnSettings,
) -> Result<Vec<Vec<f32>>> {
    use rayon::prelude::*;
    if !dev.is_cpu() {
        return stacked::stacked_dqn_variation(conv, dev, buffer, parents, seeds, m, s);
    }
    if parents.len() != seeds.len() {
        candle_core::bail!(
            "DQN offspring: {} parents, {} seeds",
            parents.len(),
            seeds.len()
        );
    }
    parents
        .into_par_iter()
        .zip(seeds.par_iter())
        .map(|(theta, &seed)| {
            let mut learner = DqnLearner::new(theta, m.lr, 1);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            learner.train(conv, dev, buffer, m.steps, s, &mut rng)?;
            Ok(learner.online.0)
        })
        .collect()
}

pub(crate) mod stacked;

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
        let batch = MiniBatch::from_tensors(
            t(&obs, 3),
            t(&actions, 1),
            t(&rewards, 1),
            one_minus(&done),
            one_minus(&trunc),
            t(&next, 3),
        );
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
