//! Server-side rollouts, for slow links: the optimizer sends whole policies
//! (parameters in the [`crate::nets::mlp`] layout) and the env server runs every
//! episode itself, one round trip per batch instead of one per step.

use serde::{Deserialize, Serialize};

use crate::wire::array::Array;

/// Run whole episodes, `ccqd/env/<server_id>/rollout`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RolloutRequest {
    pub protocol_version: u32,
    pub task: String,
    /// Policy layer sizes `[obs_dim, h1, ..., act_dim]` (see [`crate::nets::mlp`]).
    pub layout: Vec<u32>,
    /// `[n, num_params]` f32: policy `k` drives env `k`.
    pub params: Array,
    /// `n` reset seeds, one per env.
    pub seeds: Vec<u64>,
    /// Episode length; the task's default when absent.
    pub episode_len: Option<u32>,
    /// Return every valid step as a transition (for replay buffers).
    pub transitions: bool,
}

/// Every valid step of a rollout, in step-major order (all envs' step 0 in
/// env order, then step 1, ...): the order a step-by-step evaluation sees.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transitions {
    /// `[T]` i32: the step index within the episode.
    pub step: Array,
    /// `[T]` i32: the env (policy) index.
    pub env: Array,
    /// `[T, obs_dim]` f32.
    pub observations: Array,
    /// `[T, act_dim]` f32: the actions as the policy produced them (before clipping).
    pub actions: Array,
    /// `[T]` f64.
    pub rewards: Array,
    /// `[T, obs_dim]` f32.
    pub next_observations: Array,
    /// `[T]` bool.
    pub terminated: Array,
    /// `[T]` bool.
    pub truncated: Array,
    /// `[T, desc_dim]` f32: the descriptor features of the state before the
    /// step, as a step reply has them (QD-PG's and OMG-MEGA's state
    /// descriptors). Servers from before it existed send none.
    #[serde(default)]
    pub features: Option<Array>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RolloutReply {
    /// `[n]` f64: sum of rewards over valid steps.
    pub fitness: Array,
    /// `[n, desc_dim]` f32.
    pub descriptors: Array,
    /// `[n]` i32: valid steps per env.
    pub env_steps: Array,
    /// `[n]` bool: the env's physics became unstable and ended its episode.
    pub unstable: Array,
    /// Present when the request asked for transitions.
    pub transitions: Option<Transitions>,
}
