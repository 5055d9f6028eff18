//! TD3's pieces on stacked networks (`nn::stacked`), for the paths off the
//! CPU: member `k`'s rows are `[k, rows, ...]`, a twin pair's members
//! twin-major (`[2k, ...]`, twin 1 first), and each loss is the sum of the
//! members' own, so each member's gradient is its own.

use candle_core::{Result, Tensor};

use super::{MiniBatch, Td3Config};

/// `x [rows, d]` once per member: `[k, rows, d]`, its own copy each (a
/// product reads no stride-0 batch: candle's CPU kernel gets one wrong).
pub(crate) fn per_member(x: &Tensor, k: usize) -> Result<Tensor> {
    let (rows, d) = x.dims2()?;
    x.unsqueeze(0)?.broadcast_as((k, rows, d))?.contiguous()
}

/// `[s, a]` per member: `[k, rows, O + A]`.
pub(crate) fn obs_actions(obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
    Tensor::cat(&[obs, actions], 2)
}

/// `x` twice along the members: `[2k, ...]` (both twins' inputs).
pub(crate) fn twice(x: &Tensor) -> Result<Tensor> {
    Tensor::cat(&[x, x], 0)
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
    let rows = q.dim(1)? as f64;
    (q - y)?.broadcast_mul(not_truncated)?.sqr()?.sum_all()? / rows
}
