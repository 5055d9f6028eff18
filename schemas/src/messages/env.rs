//! Env-server messages: discovery, task specs, sessions, batched reset/step.
//!
//! Shapes use `n` for the session's number of envs, `obs_dim`, `act_dim`
//! and `desc_dim` from the task's [`TaskSpec`].

use serde::{Deserialize, Serialize};

use crate::wire::array::{Array, DType};

/// A box space: every element in `[low, high]` (bounds may be infinite).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoxSpace {
    pub shape: Vec<u64>,
    /// Lower bound per element, row-major, `prod(shape)` long.
    pub low: Vec<f64>,
    /// Upper bound per element, row-major, `prod(shape)` long.
    pub high: Vec<f64>,
    /// Element type of arrays in this space on the wire.
    pub dtype: DType,
}

impl BoxSpace {
    /// Number of elements in one sample.
    pub fn dim(&self) -> usize {
        self.shape.iter().product::<u64>() as usize
    }
}

/// What the per-step descriptor features are, and how an episode's
/// descriptor is made of them (over the episode's valid steps, each step's
/// features read from the state before it, clipped to the bounds).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DescriptorKind {
    /// One 0/1 value per foot: is it touching the floor. The episode
    /// descriptor is the mean over valid steps (the same as [`Self::Mean`]).
    FeetContact,
    /// The xy position of a body. The episode descriptor is the value at
    /// the last valid step (the same as [`Self::Last`]).
    BodyXy,
    /// Named features of any kind; the episode descriptor is their mean.
    Mean,
    /// Named features; the episode descriptor is their value at the last valid step.
    Last,
    /// Named features; the episode descriptor is their maximum over the valid steps.
    Max,
    /// Named features; the episode descriptor is their minimum over the valid steps.
    Min,
}

/// How per-step features become an episode's descriptor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Aggregate {
    Mean,
    Last,
    Max,
    Min,
}

impl DescriptorKind {
    pub fn aggregate(self) -> Aggregate {
        match self {
            DescriptorKind::FeetContact | DescriptorKind::Mean => Aggregate::Mean,
            DescriptorKind::BodyXy | DescriptorKind::Last => Aggregate::Last,
            DescriptorKind::Max => Aggregate::Max,
            DescriptorKind::Min => Aggregate::Min,
        }
    }
}

/// The behaviour descriptor of a task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DescriptorSpec {
    pub kind: DescriptorKind,
    pub dim: u32,
    /// Bounds per dimension: servers clip every step's features to them.
    pub low: Vec<f64>,
    pub high: Vec<f64>,
    /// One name per dimension (the foot geoms, `x`/`y`, or the features' own names).
    pub names: Vec<String>,
}

impl DescriptorSpec {
    /// Why this spec is unusable (dimensions that disagree, bounds that are
    /// not finite or not increasing), or `None`.
    pub fn problem(&self) -> Option<String> {
        let d = self.dim as usize;
        if d == 0 {
            return Some("the descriptor has no dimensions".into());
        }
        if self.low.len() != d || self.high.len() != d || self.names.len() != d {
            return Some(format!(
                "descriptor dim {d} but {} low, {} high and {} names",
                self.low.len(),
                self.high.len(),
                self.names.len()
            ));
        }
        for i in 0..d {
            let (lo, hi) = (self.low[i], self.high[i]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Some(format!(
                    "descriptor {:?}: bounds [{lo}, {hi}] must be finite with low < high",
                    self.names[i]
                ));
            }
        }
        None
    }
}

/// Everything a client needs to know about a task, as plain data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    /// Task id, e.g. `hopper_uni`.
    pub name: String,
    /// One line for people.
    pub description: String,
    pub observation_space: BoxSpace,
    pub action_space: BoxSpace,
    pub descriptor: DescriptorSpec,
    /// Per-step reward offset: `fitness + reward_offset * episode_len >= 0`
    /// for any policy. The QD-score offset is `reward_offset * episode_len`.
    pub reward_offset: f64,
    /// Episode length used when a session does not set one.
    pub default_episode_len: u32,
    /// Seconds of simulated time per env step (`timestep * frame_skip`).
    pub dt: f64,
}

impl TaskSpec {
    /// SHA-256 (lowercase hex) of this spec encoded as the protocol encodes
    /// it (a map with named fields in declaration order). Archives record
    /// it, so that replaying an elite can check the task is the same.
    pub fn hash_hex(&self) -> String {
        use sha2::{Digest, Sha256};
        let bytes = rmp_serde::to_vec_named(self).expect("task specs encode");
        Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }
}

/// Discovery query, `ccqd/env/<server_id>/spec`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SpecRequest {
    pub protocol_version: u32,
}

/// Discovery reply: who the server is and what it serves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ServerInfo {
    pub server_id: String,
    pub protocol_version: u32,
    pub tasks: Vec<TaskSpec>,
    /// Cap on envs alive at once across all sessions.
    pub max_envs: u64,
    /// Envs alive now.
    pub live_envs: u64,
    /// Worker threads stepping envs.
    pub threads: u32,
    /// Largest request (encoded bytes) the server answers; clients refuse
    /// larger ones before sending. Absent from servers written before it.
    #[serde(default)]
    pub max_request_bytes: Option<u64>,
}

/// What happens to an env after it terminates or truncates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AutoresetMode {
    /// A finished env stays finished: it is not simulated again, its flags
    /// stay set and its reward is 0 until the next reset.
    #[default]
    Disabled,
    /// Gymnasium's next-step autoreset: the step after an env finishes
    /// resets it (the action is ignored, reward 0, flags false) and returns
    /// the fresh observation.
    NextStep,
}

/// Open a session, `ccqd/env/<server_id>/open`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenRequest {
    pub protocol_version: u32,
    pub task: String,
    pub num_envs: u32,
    /// Session seed: env `i`'s stream is derived from (seed, i) unless reset gives per-env seeds.
    pub seed: u64,
    /// Steps after which an env is truncated; the task's default when absent.
    #[serde(default)]
    pub episode_len: Option<u32>,
    /// `disabled` when absent or nil.
    #[serde(default, deserialize_with = "nil_is_default")]
    pub autoreset: AutoresetMode,
}

/// An optional field: absent and nil both mean the default.
fn nil_is_default<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Default + Deserialize<'de>,
{
    Option::<T>::deserialize(d).map(Option::unwrap_or_default)
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenReply {
    pub session_id: u64,
    pub spec: TaskSpec,
    pub num_envs: u32,
    pub episode_len: u32,
    pub autoreset: AutoresetMode,
}

/// Reset every env of a session, `ccqd/env/<server_id>/reset`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResetRequest {
    pub protocol_version: u32,
    pub session_id: u64,
    /// `n` seeds, one per env; when absent each env continues its own stream.
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResetReply {
    /// `[n, obs_dim]`, f32.
    pub observations: Array,
    /// `[n, desc_dim]`, f32: descriptor features of the reset state.
    pub features: Array,
}

/// Step every env of a session once, `ccqd/env/<server_id>/step`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRequest {
    pub protocol_version: u32,
    pub session_id: u64,
    /// `[n, act_dim]`, f32 or f64, finite. Rows of finished envs are ignored
    /// but must still be finite. Values are clipped to the action space.
    pub actions: Array,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepReply {
    /// `[n, obs_dim]`, f32: observation after the step (the reset
    /// observation for envs autoreset in this step).
    pub observations: Array,
    /// `[n]`, f64.
    pub rewards: Array,
    /// `[n]`, bool: the MDP ended (unhealthy, goal reached, unstable physics).
    pub terminated: Array,
    /// `[n]`, bool: the episode hit its length limit.
    pub truncated: Array,
    /// `[n, desc_dim]`, f32: descriptor features of the state before this step.
    pub features: Array,
    /// `[n]`, bool: the env was simulated in this step (false for envs that
    /// had already finished, and for envs autoreset in this step).
    pub active: Array,
    /// `[n]`, bool: the physics became unstable (MuJoCo warning or
    /// non-finite state) and the env was ended; `terminated` is set too.
    pub unstable: Array,
}

/// Close a session, `ccqd/env/<server_id>/close`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CloseRequest {
    pub protocol_version: u32,
    pub session_id: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CloseReply {
    pub session_id: u64,
    /// Envs freed.
    pub num_envs: u32,
}
