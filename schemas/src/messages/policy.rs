//! Policy-service messages: a run's archive served over zenoh, so clients
//! can list its elites, fetch an elite's parameters, or have the server
//! compute actions for their observations.
//!
//! Policies are the tanh MLP `obs -> Dense(h1) -> tanh -> ... -> Dense(A) -> tanh`
//! with flat parameters, layer by layer `W [in, out]` row-major then `b [out]`,
//! or the conv net of [`crate::nets::conv`] (frames in, the argmax of its
//! Q-values out); `network` says which.

use serde::{Deserialize, Serialize};

use crate::nets::layout::PolicyLayout;
use crate::wire::array::Array;

/// Which elite a request means.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EliteSelector {
    /// The elite of this cell (`unknown_elite` if the cell is empty or out of range).
    Cell(u32),
    /// The elite whose descriptor is nearest (Euclidean) to this one.
    Nearest(Vec<f32>),
    /// The elite of highest fitness.
    Best,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ListRequest {
    pub protocol_version: u32,
}

/// One elite without its parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EliteInfo {
    pub cell: u32,
    pub descriptor: Vec<f32>,
    pub fitness: f64,
    /// The reset seed of the episode that scored `fitness`: resetting the
    /// task's env with it and acting with this elite replays that episode.
    /// Absent for archives that did not record it.
    #[serde(default)]
    pub reset_seed: Option<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ListReply {
    pub run_id: String,
    pub task: String,
    /// An MLP's layer sizes `[obs_dim, h1, ..., act_dim]`; empty for other networks.
    pub layout: Vec<u32>,
    /// The policy network, whichever it is (absent from servers that
    /// predate conv policies: their policies are the MLP of `layout`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub network: Option<PolicyLayout>,
    /// Cells of the archive (filled or not).
    pub num_cells: u32,
    /// Generations done when this archive was current.
    pub generation: u64,
    pub elites: Vec<EliteInfo>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsRequest {
    pub protocol_version: u32,
    pub elite: EliteSelector,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamsReply {
    pub elite: EliteInfo,
    /// As [`ListReply::layout`].
    pub layout: Vec<u32>,
    /// As [`ListReply::network`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub network: Option<PolicyLayout>,
    /// `[num_params]` f32, in the layout's order.
    pub params: Array,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActRequest {
    pub protocol_version: u32,
    pub elite: EliteSelector,
    /// `[n, obs_dim]`, f32 or f64, finite; for a conv policy `obs_dim` is
    /// `C * H * W` frame values in `[0, 255]`, u8, f32 or f64.
    pub observations: Array,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActReply {
    /// The elite that acted.
    pub elite: EliteInfo,
    /// `[n, act_dim]` f32 for an MLP; `[n, 1]` i64 action indices for a conv policy.
    pub actions: Array,
}
