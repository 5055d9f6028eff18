//! Declarative task definitions: what a task observes, rewards, ends on and
//! describes, as plain data (TOML). The built-in tasks are TOML files under
//! `envserver/tasks/`; `--model robot.xml --task robot.toml` serves your own.
//!
//! A [`TaskDef`] is only data; [`crate::task::Task::compile`] resolves its
//! names against a MuJoCo model and rejects anything inconsistent up front.

use serde::Deserialize;

/// One task, as written in TOML. See `envserver/tasks/README.md`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskDef {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Built-in model name (`hopper.xml`) or, for `--model`, ignored.
    pub model: String,
    /// Physics steps per env step.
    pub frame_skip: u32,
    /// Default episode length in env steps.
    pub episode_len: u32,
    /// Per-step reward offset so that `fitness + offset * episode_len >= 0`.
    pub reward_offset: f64,
    /// Bytes of MuJoCo arena per env (contacts, constraints, its stack),
    /// replacing the model's own size (`<size memory>` or MuJoCo's
    /// estimate); absent: the model's. An env that uses more than half of
    /// it ends its episode as unstable.
    #[serde(default)]
    pub arena_bytes: Option<u64>,
    #[serde(default)]
    pub reset: ResetDef,
    pub observation: Vec<ObsBlockDef>,
    pub reward: Vec<RewardTermDef>,
    #[serde(default)]
    pub termination: Vec<TerminationDef>,
    pub descriptor: DescriptorDef,
}

/// The start state: the model's `qpos0` (or a keyframe) plus noise.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetDef {
    /// Name of a keyframe whose qpos/qvel replace the defaults.
    #[serde(default)]
    pub keyframe: Option<String>,
    #[serde(default)]
    pub qpos_noise: Noise,
    #[serde(default)]
    pub qvel_noise: Noise,
}

/// Additive reset noise per coordinate.
#[derive(Clone, Copy, Debug, Default, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Noise {
    #[default]
    None,
    /// U(-scale, scale).
    Uniform { scale: f64 },
    /// scale * N(0, 1).
    Normal { scale: f64 },
}

/// A block of the observation vector; blocks are concatenated in order.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "source", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObsBlockDef {
    /// `qpos[skip..]`: skip excludes the first coordinates (e.g. the x position).
    Qpos {
        #[serde(default)]
        skip: usize,
        #[serde(default)]
        clip: Option<f64>,
    },
    /// `qvel[skip..]`, optionally clipped to `[-clip, clip]`.
    Qvel {
        #[serde(default)]
        skip: usize,
        #[serde(default)]
        clip: Option<f64>,
    },
    /// `qfrc_actuator[skip..]`.
    QfrcActuator {
        #[serde(default)]
        skip: usize,
    },
    /// `cinert` of bodies `skip..` (10 per body).
    Cinert {
        #[serde(default)]
        skip: usize,
    },
    /// `cvel` of bodies `skip..` (6 per body).
    Cvel {
        #[serde(default)]
        skip: usize,
    },
    /// `cfrc_ext` of bodies `skip..` (6 per body), optionally clipped.
    CfrcExt {
        #[serde(default)]
        skip: usize,
        #[serde(default)]
        clip: Option<f64>,
    },
    /// The named sensors' readings, in the order given.
    Sensors { names: Vec<String> },
}

/// One additive reward term, evaluated after the env step.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "term", rename_all = "snake_case", deny_unknown_fields)]
pub enum RewardTermDef {
    /// `weight * (s_after - s_before) / dt` of a scalar of the state: the
    /// root's `qpos` coordinate (Gymnasium's Hopper, Walker2d, HalfCheetah)
    /// or a body's position (its Ant).
    ForwardVelocity {
        of: StateScalarDef,
        #[serde(default = "one")]
        weight: f64,
    },
    /// Same, for the whole model's centre of mass.
    ComVelocity {
        #[serde(default = "one")]
        weight: f64,
        #[serde(default)]
        axis: usize,
    },
    /// `value` on every valid step (the terminating one too).
    Healthy { value: f64 },
    /// `-weight * sum(a^2)`, `a` clipped to the action space.
    CtrlCost { weight: f64 },
    /// `-weight * sum(clip(cfrc_ext, -clip, clip)^2)` over all bodies.
    ContactCost { weight: f64, clip: f64 },
    /// `-weight * |xy(body) - goal|`.
    GoalDistance {
        body: String,
        goal: [f64; 2],
        #[serde(default = "one")]
        weight: f64,
    },
}

fn one() -> f64 {
    1.0
}

/// A condition whose violation ends the episode (`terminated`). Non-finite
/// physics always ends it too, flagged `unstable`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TerminationDef {
    /// Healthy while `low < qpos[index] < high` (with `closed`, `<=`).
    QposRange {
        index: usize,
        low: f64,
        high: f64,
        #[serde(default)]
        closed: bool,
    },
    /// Healthy while every element of `[qpos, qvel][skip..]` is in `(low, high)`.
    StateRange { skip: usize, low: f64, high: f64 },
    /// Healthy while `low < z(body) < high`.
    BodyHeight { body: String, low: f64, high: f64 },
    /// Ends (successfully) when `|xy(body) - goal| <= radius`.
    GoalReached {
        body: String,
        goal: [f64; 2],
        radius: f64,
    },
}

/// The behaviour descriptor and its per-step features.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DescriptorDef {
    /// 1 per geom that touches one of `against` (any geom when empty).
    FeetContact {
        geoms: Vec<String>,
        #[serde(default)]
        against: Vec<String>,
    },
    /// The xy position of `body`, bounded by `low`/`high`.
    BodyXy {
        body: String,
        low: [f64; 2],
        high: [f64; 2],
    },
    /// Named features; the episode descriptor is their mean over the valid steps.
    Mean { features: Vec<FeatureDef> },
    /// Named features; the episode descriptor is their value at the last valid step.
    Last { features: Vec<FeatureDef> },
    /// Named features; the episode descriptor is their maximum over the valid steps.
    Max { features: Vec<FeatureDef> },
    /// Named features; the episode descriptor is their minimum over the valid steps.
    Min { features: Vec<FeatureDef> },
}

/// One named descriptor dimension: a scalar read from the state, clipped to `[low, high]`.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureDef {
    pub name: String,
    pub low: f64,
    pub high: f64,
    /// Where the value comes from.
    pub of: StateScalarDef,
}

/// A scalar of the simulation state, as the env step leaves it (positions
/// such as a body's are those MuJoCo computed in the last physics step, as
/// Gymnasium reads them).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "source", rename_all = "snake_case", deny_unknown_fields)]
pub enum StateScalarDef {
    /// `qpos[index]`.
    Qpos { index: usize },
    /// `qvel[index]`.
    Qvel { index: usize },
    /// Coordinate `axis` (0 = x, 1 = y, 2 = z) of a body's position.
    BodyPos { body: String, axis: usize },
    /// Element `index` (default 0) of a sensor's reading.
    Sensor {
        name: String,
        #[serde(default)]
        index: usize,
    },
}

impl DescriptorDef {
    /// The general kinds: (kind, features).
    pub fn general(&self) -> Option<(ccqd_schemas::messages::env::DescriptorKind, &[FeatureDef])> {
        use ccqd_schemas::messages::env::DescriptorKind as K;
        match self {
            DescriptorDef::Mean { features } => Some((K::Mean, features)),
            DescriptorDef::Last { features } => Some((K::Last, features)),
            DescriptorDef::Max { features } => Some((K::Max, features)),
            DescriptorDef::Min { features } => Some((K::Min, features)),
            DescriptorDef::FeetContact { .. } | DescriptorDef::BodyXy { .. } => None,
        }
    }
}

impl TaskDef {
    /// Parses TOML, naming the file in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, crate::Error> {
        toml::from_str(text).map_err(|e| crate::Error::TaskDef {
            origin: origin.to_string(),
            message: e.to_string(),
        })
    }
}
