//! TD3's pieces on stacked networks (`nn::stacked`), for the paths off the
//! CPU: member `k`'s rows are `[k, rows, ...]`, a twin pair's members
//! twin-major (`[2k, ...]`, twin 1 first), and each loss is the sum of the
//! members' own, so each member's gradient is its own.

use candle_core::{Module, Result, Tensor};

use super::{smoothed_action, MiniBatch, Td3Config, Td3Nets, TwinCritic};
use crate::nn::ops::{cat, cat_columns, cat_last, masked_square_sum};
use crate::nn::stacked::{Stack, StackedMlpNet, TrainedStack};

/// `x [rows, d]` once per member: `[k, rows, d]`, its own copy each (a
/// product reads no stride-0 batch: candle's CPU kernel gets one wrong).
pub(crate) fn per_member(x: &Tensor, k: usize) -> Result<Tensor> {
    let (rows, d) = x.dims2()?;
    x.unsqueeze(0)?.broadcast_as((k, rows, d))?.contiguous()
}

/// `[s, a]` per member: `[k, rows, O + A]`.
pub(crate) fn obs_actions(obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
    cat_last(obs, actions)
}

/// `x` twice along the members: `[2k, ...]` (both twins' inputs).
pub(crate) fn twice(x: &Tensor) -> Result<Tensor> {
    cat(&[x, x], 0)
}

/// `min` of the twins of a twin-major `[2k, rows, 1]`: `[k, rows, 1]`.
pub(crate) fn twin_min(q: &Tensor) -> Result<Tensor> {
    let k = q.dim(0)? / 2;
    q.narrow(0, 0, k)?.minimum(&q.narrow(0, k, k)?)
}

/// `bellman_target` per member: `y = scale * r + (1 - done) * discount *
/// next_q` for `next_q [k, rows, 1]` and `rewards` `[rows, 1]` (every
/// member's) or `[k, rows, 1]` (each its own); no gradient.
pub(crate) fn bellman(
    config: &Td3Config,
    b: &MiniBatch,
    rewards: &Tensor,
    next_q: &Tensor,
) -> Result<Tensor> {
    let future = next_q
        .broadcast_mul(&b.not_done)?
        .affine(config.discount as f64, 0.0)?;
    Ok(future
        .broadcast_add(&rewards.affine(config.reward_scale as f64, 0.0)?)?
        .detach())
}

/// The sum over members of each one's `regression_loss`:
/// `sum_k mean((q_k - y_k)^2 * (1 - truncation))`, with `not_truncated`
/// `[rows, 1]` (every member's) or as `q` (each its own).
pub(crate) fn regression_losses(q: &Tensor, not_truncated: &Tensor, y: &Tensor) -> Result<Tensor> {
    masked_square_sum(q, y, not_truncated, 1.0 / q.dim(1)? as f64)
}

/// `m` twin critics as one twin-major stack of `2m` (twin 1 of every
/// critic, then twin 2), with their targets: what `LiveTwin` is for one
/// twin critic, one pass and one Adam step for all of them.
pub(crate) struct StackedTwins {
    critics: TrainedStack,
    online: StackedMlpNet,
    target: StackedMlpNet,
    /// Every critic's `Q_1`, frozen views that follow the critics' steps.
    q1s: StackedMlpNet,
    m: usize,
}

impl StackedTwins {
    /// The twin critics `twins` (one step count and rate, as TD3 steps
    /// them) on `nets.device`; `what` names them in errors.
    pub fn load(nets: &Td3Nets, twins: &[&TwinCritic], what: &'static str) -> Result<Self> {
        let m = twins.len();
        let both = || (0..2).flat_map(|k| twins.iter().map(move |c| (*c, k)));
        let critics = TrainedStack::load(
            Stack::of_mlp(&nets.critic, 2 * m, what),
            &both()
                .map(|(c, k)| c.online[k].0.as_slice())
                .collect::<Vec<_>>(),
            &both().map(|(c, k)| &c.adam[k]).collect::<Vec<_>>(),
            &both()
                .map(|(c, k)| c.target[k].0.as_slice())
                .collect::<Vec<_>>(),
            &nets.device,
        )?;
        let build = |vb: &candle_nn::VarBuilder| critics.stack.build_mlp(&nets.critic, vb);
        Ok(StackedTwins {
            online: build(&critics.online.params.trainable())?,
            target: build(&critics.target().frozen())?,
            q1s: build(&critics.online.params.frozen())?.narrow(0, m)?,
            critics,
            m,
        })
    }

    /// `Q1_i(s, a)` of every critic `i`, `[m, rows, 1]`, through the frozen
    /// `Q_1`s (a policy gradient's critics), for `obs [rows, O]` and
    /// `actions [rows, A]`.
    pub fn q1_values(&self, obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
        self.q1s
            .forward(&per_member(&cat_columns(obs, actions)?, self.m)?)
    }

    /// One TD3 step of every critic and its targets' soft update: critic
    /// `i` regresses to `rewards` (`[rows, 1]`, or `[m, rows, 1]` each its
    /// own) plus the discounted `min` of its targets at the smoothed target
    /// actions `next_actions [rows, A]` with its own `noises[i]` (`[m, rows,
    /// A]`).
    pub fn step(
        &mut self,
        config: &Td3Config,
        mb: &MiniBatch,
        rewards: &Tensor,
        next_actions: &Tensor,
        noises: &Tensor,
    ) -> Result<()> {
        let m = self.m;
        let next_a = smoothed_action(config, &per_member(next_actions, m)?, noises)?;
        let next_q = self.target.forward(&twice(&obs_actions(
            &per_member(&mb.next_obs, m)?,
            &next_a,
        )?)?)?;
        let y = twice(&bellman(config, mb, rewards, &twin_min(&next_q)?)?)?;
        let q = self
            .online
            .forward(&per_member(&mb.obs_actions()?, 2 * m)?)?;
        let loss = regression_losses(&q, &mb.not_truncated, &y)?;
        self.critics.step(&loss.backward()?, config.tau)
    }

    /// The critics read back, in the order loaded; an error naming (by
    /// `critic`) the twins whose gradients were not all finite.
    pub fn read(&self, critic: impl Fn(usize) -> String) -> Result<Vec<TwinCritic>> {
        let m = self.m;
        let (q, adam, target) = self
            .critics
            .read(|k| format!("twin {} of {}", k / m + 1, critic(k % m)))?;
        Ok((0..m)
            .map(|i| TwinCritic {
                online: [q[i].clone(), q[m + i].clone()].map(crate::nn::Param),
                target: [target[i].clone(), target[m + i].clone()].map(crate::nn::Param),
                adam: [adam[i].clone(), adam[m + i].clone()],
            })
            .collect())
    }
}
