//! A compiled task: a [`TaskDef`] resolved against its MuJoCo model, with
//! the functions that read observations, rewards, terminations and
//! descriptor features out of an `MjData`.

use std::sync::Arc;

use ccqd_schemas::env::{BoxSpace, DescriptorKind, DescriptorSpec, TaskSpec};
use ccqd_schemas::DType;
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use crate::taskdef::{
    DescriptorDef, Noise, ObsBlock, RewardTerm, StateScalar, TaskDef, Termination,
};
use crate::Error;

pub type Data = MjData<Arc<MjModel>>;

/// Observation blocks with sizes resolved.
#[derive(Clone, Debug)]
enum Obs {
    Qpos { skip: usize, clip: Option<f64> },
    Qvel { skip: usize, clip: Option<f64> },
    QfrcActuator { skip: usize },
    Cinert { skip: usize },
    Cvel { skip: usize },
    CfrcExt { skip: usize, clip: Option<f64> },
    Sensors { ranges: Vec<(usize, usize)> },
}

#[derive(Clone, Debug)]
enum Reward {
    ForwardVelocity {
        of: Scalar,
        weight: f64,
    },
    ComVelocity {
        weight: f64,
        axis: usize,
    },
    Healthy {
        value: f64,
    },
    CtrlCost {
        weight: f64,
    },
    ContactCost {
        weight: f64,
        clip: f64,
    },
    GoalDistance {
        body: usize,
        goal: [f64; 2],
        weight: f64,
    },
}

#[derive(Clone, Debug)]
enum End {
    QposRange {
        index: usize,
        low: f64,
        high: f64,
        closed: bool,
    },
    StateRange {
        skip: usize,
        low: f64,
        high: f64,
    },
    BodyHeight {
        body: usize,
        low: f64,
        high: f64,
    },
    GoalReached {
        body: usize,
        goal: [f64; 2],
        radius: f64,
    },
}

#[derive(Clone, Debug)]
enum Features {
    /// Geom ids of the feet, and of what counts as ground (empty: anything).
    FeetContact {
        feet: Vec<usize>,
        against: Vec<usize>,
    },
    BodyXy {
        body: usize,
        low: [f64; 2],
        high: [f64; 2],
    },
    /// One scalar per dimension, clipped to `[low, high]`.
    General {
        sources: Vec<Scalar>,
        low: Vec<f64>,
        high: Vec<f64>,
    },
}

/// A scalar of `MjData`, resolved.
#[derive(Clone, Copy, Debug)]
enum Scalar {
    Qpos(usize),
    Qvel(usize),
    BodyPos { body: usize, axis: usize },
    Sensor(usize),
}

impl Scalar {
    fn read(self, data: &Data) -> f64 {
        match self {
            Scalar::Qpos(i) => data.qpos()[i],
            Scalar::Qvel(i) => data.qvel()[i],
            Scalar::BodyPos { body, axis } => data.xpos()[body][axis],
            Scalar::Sensor(adr) => data.sensordata()[adr],
        }
    }
}

/// Has `data` used more than half its arena? MuJoCo stops the process when
/// the arena runs out (its stack lives there), so an env that came this
/// close ends its episode as unstable rather than risk the next step.
pub fn arena_crowded(data: &Data) -> bool {
    data.maxuse_arena() > data.narena() / 2
}

/// A task ready to simulate. Cheap to share (`Arc`) between sessions.
pub struct Task {
    pub model: Arc<MjModel>,
    pub spec: TaskSpec,
    pub frame_skip: u32,
    pub qpos_init: Vec<f64>,
    pub qvel_init: Vec<f64>,
    pub qpos_noise: Noise,
    pub qvel_noise: Noise,
    pub act_low: Vec<f64>,
    pub act_high: Vec<f64>,
    obs: Vec<Obs>,
    rewards: Vec<Reward>,
    ends: Vec<End>,
    features: Features,
    /// Memory one env's `MjData` holds (its buffer and its arena).
    pub bytes_per_env: u64,
    /// `MjData`s of closed sessions, reset and handed to new ones: envs
    /// come and go by the thousand, and freeing and reallocating their
    /// memory each time fragments the heap (resident memory climbs).
    pool: std::sync::Mutex<Vec<Data>>,
}

fn lookup(
    model: &MjModel,
    kind: MjtObjBase,
    what: &str,
    name: &str,
    task: &str,
) -> Result<usize, Error> {
    model.name_to_id(kind, name).ok_or_else(|| Error::Compile {
        task: task.to_string(),
        message: format!("the model has no {what} named {name:?}"),
    })
}

impl Task {
    /// Resolves `def` against `model` (already compiled MJCF).
    pub fn compile(def: &TaskDef, model: MjModel) -> Result<Task, Error> {
        let t = def.name.as_str();
        let bad = |message: String| Error::Compile {
            task: t.to_string(),
            message,
        };
        if def.frame_skip == 0 {
            return Err(bad("frame_skip must be at least 1".into()));
        }
        if def.episode_len == 0 {
            return Err(bad("episode_len must be at least 1".into()));
        }
        let (nq, nv, nu, nbody) = (
            model.ffi().nq as usize,
            model.ffi().nv as usize,
            model.ffi().nu as usize,
            model.ffi().nbody as usize,
        );
        if nu == 0 {
            return Err(bad("the model has no actuators".into()));
        }
        let body = |name: &str| lookup(&model, MjtObjBase::mjOBJ_BODY, "body", name, t);
        let geom = |name: &str| lookup(&model, MjtObjBase::mjOBJ_GEOM, "geom", name, t);
        let skip_check = |what: &str, skip: usize, len: usize| {
            if skip > len {
                Err(bad(format!(
                    "observation {what} skips {skip} of only {len}"
                )))
            } else {
                Ok(len - skip)
            }
        };

        let mut obs = Vec::new();
        let mut obs_dim = 0usize;
        for block in &def.observation {
            let (o, n) = match block {
                ObsBlock::Qpos { skip, clip } => (
                    Obs::Qpos {
                        skip: *skip,
                        clip: *clip,
                    },
                    skip_check("qpos", *skip, nq)?,
                ),
                ObsBlock::Qvel { skip, clip } => (
                    Obs::Qvel {
                        skip: *skip,
                        clip: *clip,
                    },
                    skip_check("qvel", *skip, nv)?,
                ),
                ObsBlock::QfrcActuator { skip } => (
                    Obs::QfrcActuator { skip: *skip },
                    skip_check("qfrc_actuator", *skip, nv)?,
                ),
                ObsBlock::Cinert { skip } => (
                    Obs::Cinert { skip: *skip },
                    10 * skip_check("cinert", *skip, nbody)?,
                ),
                ObsBlock::Cvel { skip } => (
                    Obs::Cvel { skip: *skip },
                    6 * skip_check("cvel", *skip, nbody)?,
                ),
                ObsBlock::CfrcExt { skip, clip } => (
                    Obs::CfrcExt {
                        skip: *skip,
                        clip: *clip,
                    },
                    6 * skip_check("cfrc_ext", *skip, nbody)?,
                ),
                ObsBlock::Sensors { names } => {
                    let mut ranges = Vec::new();
                    let mut n = 0;
                    for name in names {
                        let id = lookup(&model, MjtObjBase::mjOBJ_SENSOR, "sensor", name, t)?;
                        let adr = model.sensor_adr()[id] as usize;
                        let dim = model.sensor_dim()[id] as usize;
                        ranges.push((adr, dim));
                        n += dim;
                    }
                    (Obs::Sensors { ranges }, n)
                }
            };
            obs.push(o);
            obs_dim += n;
        }
        if obs_dim == 0 {
            return Err(bad("the observation is empty".into()));
        }

        // A scalar of the state, resolved; `what` names its use in errors.
        let scalar = |what: &str, of: &StateScalar| -> Result<Scalar, Error> {
            let named = |kind, noun: &str, name: &str| {
                model
                    .name_to_id(kind, name)
                    .ok_or_else(|| bad(format!("{what}: the model has no {noun} named {name:?}")))
            };
            Ok(match of {
                StateScalar::Qpos { index } if *index < nq => Scalar::Qpos(*index),
                StateScalar::Qvel { index } if *index < nv => Scalar::Qvel(*index),
                StateScalar::Qpos { index } | StateScalar::Qvel { index } => {
                    return Err(bad(format!(
                        "{what}: index {index} is past the model's nq = {nq} / nv = {nv}"
                    )))
                }
                StateScalar::BodyPos { body: b, axis } if *axis <= 2 => Scalar::BodyPos {
                    body: named(MjtObjBase::mjOBJ_BODY, "body", b)?,
                    axis: *axis,
                },
                StateScalar::BodyPos { axis, .. } => {
                    return Err(bad(format!(
                        "{what}: body_pos axis {axis} is not 0, 1 or 2"
                    )))
                }
                StateScalar::Sensor { name, index } => {
                    let id = named(MjtObjBase::mjOBJ_SENSOR, "sensor", name)?;
                    let dim = model.sensor_dim()[id] as usize;
                    if *index >= dim {
                        return Err(bad(format!(
                            "{what}: sensor {name:?} has {dim} values, index {index} is past them"
                        )));
                    }
                    Scalar::Sensor(model.sensor_adr()[id] as usize + index)
                }
            })
        };

        let mut rewards = Vec::new();
        for term in &def.reward {
            rewards.push(match term {
                RewardTerm::ForwardVelocity { of, weight } => Reward::ForwardVelocity {
                    of: scalar("forward_velocity", of)?,
                    weight: *weight,
                },
                RewardTerm::ComVelocity { weight, axis } => {
                    if *axis > 2 {
                        return Err(bad(format!("com_velocity axis {axis} is not 0, 1 or 2")));
                    }
                    Reward::ComVelocity {
                        weight: *weight,
                        axis: *axis,
                    }
                }
                RewardTerm::Healthy { value } => Reward::Healthy { value: *value },
                RewardTerm::CtrlCost { weight } => Reward::CtrlCost { weight: *weight },
                RewardTerm::ContactCost { weight, clip } => Reward::ContactCost {
                    weight: *weight,
                    clip: *clip,
                },
                RewardTerm::GoalDistance {
                    body: b,
                    goal,
                    weight,
                } => Reward::GoalDistance {
                    body: body(b)?,
                    goal: *goal,
                    weight: *weight,
                },
            });
        }

        let mut ends = Vec::new();
        for end in &def.termination {
            ends.push(match end {
                Termination::QposRange {
                    index,
                    low,
                    high,
                    closed,
                } => {
                    if *index >= nq {
                        return Err(bad(format!("qpos_range index {index} is past nq = {nq}")));
                    }
                    End::QposRange {
                        index: *index,
                        low: *low,
                        high: *high,
                        closed: *closed,
                    }
                }
                Termination::StateRange { skip, low, high } => {
                    skip_check("state_range", *skip, nq + nv)?;
                    End::StateRange {
                        skip: *skip,
                        low: *low,
                        high: *high,
                    }
                }
                Termination::BodyHeight { body: b, low, high } => End::BodyHeight {
                    body: body(b)?,
                    low: *low,
                    high: *high,
                },
                Termination::GoalReached {
                    body: b,
                    goal,
                    radius,
                } => End::GoalReached {
                    body: body(b)?,
                    goal: *goal,
                    radius: *radius,
                },
            });
        }

        let (features, descriptor) = match &def.descriptor {
            DescriptorDef::Mean { .. }
            | DescriptorDef::Last { .. }
            | DescriptorDef::Max { .. }
            | DescriptorDef::Min { .. } => {
                let (kind, defs) = def.descriptor.general().expect("a general kind");
                if defs.is_empty() {
                    return Err(bad("the descriptor needs at least one feature".into()));
                }
                let spec = DescriptorSpec {
                    kind,
                    dim: defs.len() as u32,
                    low: defs.iter().map(|f| f.low).collect(),
                    high: defs.iter().map(|f| f.high).collect(),
                    names: defs.iter().map(|f| f.name.clone()).collect(),
                };
                if let Some(problem) = spec.problem() {
                    return Err(bad(problem));
                }
                (
                    Features::General {
                        sources: defs
                            .iter()
                            .map(|f| scalar(&format!("feature {:?}", f.name), &f.of))
                            .collect::<Result<_, _>>()?,
                        low: spec.low.clone(),
                        high: spec.high.clone(),
                    },
                    spec,
                )
            }
            DescriptorDef::FeetContact { geoms, against } => {
                if geoms.is_empty() {
                    return Err(bad("feet_contact needs at least one geom".into()));
                }
                let feet = geoms
                    .iter()
                    .map(|g| geom(g))
                    .collect::<Result<Vec<_>, _>>()?;
                let against_ids = against
                    .iter()
                    .map(|g| geom(g))
                    .collect::<Result<Vec<_>, _>>()?;
                let d = geoms.len();
                (
                    Features::FeetContact {
                        feet,
                        against: against_ids,
                    },
                    DescriptorSpec {
                        kind: DescriptorKind::FeetContact,
                        dim: d as u32,
                        low: vec![0.0; d],
                        high: vec![1.0; d],
                        names: geoms.clone(),
                    },
                )
            }
            DescriptorDef::BodyXy { body: b, low, high } => {
                if !(low[0] < high[0] && low[1] < high[1]) {
                    return Err(bad(format!(
                        "body_xy bounds low {low:?} must be below high {high:?}"
                    )));
                }
                (
                    Features::BodyXy {
                        body: body(b)?,
                        low: *low,
                        high: *high,
                    },
                    DescriptorSpec {
                        kind: DescriptorKind::BodyXy,
                        dim: 2,
                        low: low.to_vec(),
                        high: high.to_vec(),
                        names: vec!["x".into(), "y".into()],
                    },
                )
            }
        };

        let (qpos_init, qvel_init) = match &def.reset.keyframe {
            None => (model.qpos0().to_vec(), vec![0.0; nv]),
            Some(name) => {
                let k = lookup(&model, MjtObjBase::mjOBJ_KEY, "keyframe", name, t)?;
                (
                    model.key_qpos()[k * nq..(k + 1) * nq].to_vec(),
                    model.key_qvel()[k * nv..(k + 1) * nv].to_vec(),
                )
            }
        };
        for noise in [def.reset.qpos_noise, def.reset.qvel_noise] {
            if let Noise::Uniform { scale } | Noise::Normal { scale } = noise {
                if !(scale.is_finite() && scale >= 0.0) {
                    return Err(bad(format!(
                        "reset noise scale {scale} must be finite and >= 0"
                    )));
                }
            }
        }

        // Action space: the actuators' control ranges (unlimited actuators: [-1, 1]).
        let (mut act_low, mut act_high) = (Vec::with_capacity(nu), Vec::with_capacity(nu));
        for i in 0..nu {
            let r = model.actuator_ctrlrange()[i];
            if model.actuator_ctrllimited()[i] && r[0] < r[1] {
                act_low.push(r[0]);
                act_high.push(r[1]);
            } else {
                act_low.push(-1.0);
                act_high.push(1.0);
            }
        }
        if !def.reward_offset.is_finite() {
            return Err(bad("reward_offset must be finite".into()));
        }

        let dt = model.opt().timestep * def.frame_skip as f64;
        let spec = TaskSpec {
            name: def.name.clone(),
            description: def.description.clone(),
            observation_space: BoxSpace {
                shape: vec![obs_dim as u64],
                low: vec![f64::NEG_INFINITY; obs_dim],
                high: vec![f64::INFINITY; obs_dim],
                dtype: DType::F32,
            },
            action_space: BoxSpace {
                shape: vec![nu as u64],
                low: act_low.clone(),
                high: act_high.clone(),
                dtype: DType::F32,
            },
            descriptor,
            reward_offset: def.reward_offset,
            default_episode_len: def.episode_len,
            dt,
        };
        let mut model = model;
        if let Some(arena) = def.arena_bytes {
            let size = i64::try_from(arena)
                .ok()
                .filter(|&a| a >= 64 << 10)
                .ok_or_else(|| bad(format!("arena_bytes {arena}: from 64 KiB to 2^63 - 1")))?;
            // SAFETY: the arena size is a plain count that mj_makeData reads;
            // no MjData of this model exists yet.
            unsafe { model.ffi_mut().narena = size as _ };
        }
        let model = Arc::new(model);
        let first = MjData::new(model.clone());
        let bytes_per_env = (first.ffi().nbuffer + first.ffi().narena) as u64;
        Ok(Task {
            model,
            bytes_per_env,
            pool: std::sync::Mutex::new(vec![first]),
            spec,
            frame_skip: def.frame_skip,
            qpos_init,
            qvel_init,
            qpos_noise: def.reset.qpos_noise,
            qvel_noise: def.reset.qvel_noise,
            act_low,
            act_high,
            obs,
            rewards,
            ends,
            features,
        })
    }

    /// An `MjData` for a new env: a pooled one, or a fresh one. The env
    /// resets it before its first step.
    pub fn take_data(&self) -> Data {
        let pooled = self.pool.lock().unwrap_or_else(|p| p.into_inner()).pop();
        pooled.unwrap_or_else(|| MjData::new(self.model.clone()))
    }

    /// Takes back the `MjData` of an env that is gone (one that came near
    /// its arena's end is freed instead: see `Env::step`).
    pub fn recycle(&self, data: Data) {
        if !arena_crowded(&data) {
            self.pool
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(data);
        }
    }

    /// `MjData`s waiting in the pool.
    pub fn pooled(&self) -> usize {
        self.pool.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Frees pooled `MjData`s beyond `keep`; returns how many stay.
    pub fn trim_pool(&self, keep: usize) -> usize {
        let mut pool = self.pool.lock().unwrap_or_else(|p| p.into_inner());
        pool.truncate(keep);
        pool.len()
    }

    pub fn obs_dim(&self) -> usize {
        self.spec.observation_space.dim()
    }

    pub fn act_dim(&self) -> usize {
        self.act_low.len()
    }

    pub fn desc_dim(&self) -> usize {
        self.spec.descriptor.dim as usize
    }

    /// Writes the observation of `data` into `out` (`[obs_dim]`).
    pub fn observe(&self, data: &Data, out: &mut [f32]) {
        let mut w = out.iter_mut();
        let mut put = |vals: &[f64], clip: Option<f64>| {
            for &v in vals {
                let v = match clip {
                    Some(c) => v.clamp(-c, c),
                    None => v,
                };
                *w.next().expect("observation buffer sized by obs_dim") = v as f32;
            }
        };
        for block in &self.obs {
            match block {
                Obs::Qpos { skip, clip } => put(&data.qpos()[*skip..], *clip),
                Obs::Qvel { skip, clip } => put(&data.qvel()[*skip..], *clip),
                Obs::QfrcActuator { skip } => put(&data.qfrc_actuator()[*skip..], None),
                Obs::Cinert { skip } => put(data.cinert()[*skip..].as_flattened(), None),
                Obs::Cvel { skip } => put(data.cvel()[*skip..].as_flattened(), None),
                Obs::CfrcExt { skip, clip } => put(data.cfrc_ext()[*skip..].as_flattened(), *clip),
                Obs::Sensors { ranges } => {
                    for &(adr, dim) in ranges {
                        put(&data.sensordata()[adr..adr + dim], None);
                    }
                }
            }
        }
    }

    /// The positions the velocity reward terms difference, read before a step.
    pub fn positions(&self, data: &Data, out: &mut Vec<f64>) {
        out.clear();
        for r in &self.rewards {
            match r {
                Reward::ForwardVelocity { of, .. } => out.push(of.read(data)),
                Reward::ComVelocity { axis, .. } => out.push(data.subtree_com()[0][*axis]),
                _ => {}
            }
        }
    }

    /// Reward of the step that moved `before` (from [`Task::positions`]) to `data`.
    /// `action` is already clipped to the action space.
    pub fn reward(&self, before: &[f64], data: &Data, action: &[f64]) -> f64 {
        let dt = self.spec.dt;
        let mut before = before.iter();
        let mut total = 0.0;
        for r in &self.rewards {
            total += match r {
                Reward::ForwardVelocity { of, weight } => {
                    weight * (of.read(data) - before.next().unwrap()) / dt
                }
                Reward::ComVelocity { weight, axis } => {
                    weight * (data.subtree_com()[0][*axis] - before.next().unwrap()) / dt
                }
                Reward::Healthy { value } => *value,
                Reward::CtrlCost { weight } => -weight * action.iter().map(|a| a * a).sum::<f64>(),
                Reward::ContactCost { weight, clip } => {
                    -weight
                        * data
                            .cfrc_ext()
                            .as_flattened()
                            .iter()
                            .map(|f| f.clamp(-clip, *clip).powi(2))
                            .sum::<f64>()
                }
                Reward::GoalDistance { body, goal, weight } => {
                    let p = data.xpos()[*body];
                    -weight * ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt()
                }
            };
        }
        total
    }

    /// Does `data` end the episode (unhealthy, or goal reached)?
    pub fn terminated(&self, data: &Data) -> bool {
        self.ends.iter().any(|e| match e {
            End::QposRange {
                index,
                low,
                high,
                closed,
            } => {
                let z = data.qpos()[*index];
                let healthy = if *closed {
                    *low <= z && z <= *high
                } else {
                    *low < z && z < *high
                };
                !healthy
            }
            End::StateRange { skip, low, high } => {
                let (qp, qv) = (data.qpos(), data.qvel());
                qp.iter()
                    .chain(qv.iter())
                    .skip(*skip)
                    .any(|&v| !(*low < v && v < *high))
            }
            End::BodyHeight { body, low, high } => {
                let z = data.xpos()[*body][2];
                !(*low < z && z < *high)
            }
            End::GoalReached { body, goal, radius } => {
                let p = data.xpos()[*body];
                ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt() <= *radius
            }
        })
    }

    /// Writes the descriptor features of `data` into `out` (`[desc_dim]`).
    pub fn features(&self, data: &Data, out: &mut [f32]) {
        match &self.features {
            Features::FeetContact { feet, against } => {
                out.fill(0.0);
                for c in data.contact() {
                    let (g1, g2) = (c.geom[0] as usize, c.geom[1] as usize);
                    for (i, &foot) in feet.iter().enumerate() {
                        let other = if g1 == foot {
                            g2
                        } else if g2 == foot {
                            g1
                        } else {
                            continue;
                        };
                        if against.is_empty() || against.contains(&other) {
                            out[i] = 1.0;
                        }
                    }
                }
            }
            Features::BodyXy { body, low, high } => {
                let p = data.xpos()[*body];
                out[0] = p[0].clamp(low[0], high[0]) as f32;
                out[1] = p[1].clamp(low[1], high[1]) as f32;
            }
            Features::General { sources, low, high } => {
                for (k, s) in sources.iter().enumerate() {
                    // Read only from finite states: unstable steps end before.
                    out[k] = s.read(data).clamp(low[k], high[k]) as f32;
                }
            }
        }
    }
}
