//! A compiled task: a [`TaskDef`] resolved against its MuJoCo model, with
//! the functions that read observations, rewards, terminations and
//! descriptor features out of an `MjData`.
//!
//! Each definition type of [`crate::taskdef`] compiles to the type of the
//! same name without `Def` (`ObsBlockDef` to `ObsBlock`, `TerminationDef`
//! to `Termination`, ...), one `Compiler` method per section of the
//! definition.

use std::sync::Arc;

use ccqd_schemas::messages::env::{BoxSpace, DescriptorKind, DescriptorSpec, TaskSpec};
use ccqd_schemas::DType;
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use crate::taskdef::{
    DescriptorDef, Noise, ObsBlockDef, RewardTermDef, StateScalarDef, TaskDef, TerminationDef,
};
use crate::Error;

pub type Data = MjData<Arc<MjModel>>;

/// Observation blocks with sizes resolved.
#[derive(Clone, Debug)]
enum ObsBlock {
    Qpos { skip: usize, clip: Option<f64> },
    Qvel { skip: usize, clip: Option<f64> },
    QfrcActuator { skip: usize },
    Cinert { skip: usize },
    Cvel { skip: usize },
    CfrcExt { skip: usize, clip: Option<f64> },
    Sensors { ranges: Vec<(usize, usize)> },
}

#[derive(Clone, Debug)]
enum RewardTerm {
    ForwardVelocity {
        of: StateScalar,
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
enum Termination {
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
enum Descriptor {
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
        sources: Vec<StateScalar>,
        low: Vec<f64>,
        high: Vec<f64>,
    },
}

/// A scalar of `MjData`, resolved.
#[derive(Clone, Copy, Debug)]
enum StateScalar {
    Qpos(usize),
    Qvel(usize),
    BodyPos { body: usize, axis: usize },
    Sensor(usize),
}

impl StateScalar {
    fn read(self, data: &Data) -> f64 {
        match self {
            StateScalar::Qpos(i) => data.qpos()[i],
            StateScalar::Qvel(i) => data.qvel()[i],
            StateScalar::BodyPos { body, axis } => data.xpos()[body][axis],
            StateScalar::Sensor(adr) => data.sensordata()[adr],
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
    obs: Vec<ObsBlock>,
    rewards: Vec<RewardTerm>,
    terminations: Vec<Termination>,
    descriptor: Descriptor,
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

/// What compiling one task definition reads: the definition, its model,
/// and the model's sizes. One method per section of the definition.
#[derive(Clone, Copy)]
struct Compiler<'a> {
    def: &'a TaskDef,
    model: &'a MjModel,
    nq: usize,
    nv: usize,
    nu: usize,
    nbody: usize,
}

impl Compiler<'_> {
    fn bad(&self, message: String) -> Error {
        Error::Compile {
            task: self.def.name.clone(),
            message,
        }
    }

    fn body(&self, name: &str) -> Result<usize, Error> {
        lookup(
            self.model,
            MjtObjBase::mjOBJ_BODY,
            "body",
            name,
            &self.def.name,
        )
    }

    fn geom(&self, name: &str) -> Result<usize, Error> {
        lookup(
            self.model,
            MjtObjBase::mjOBJ_GEOM,
            "geom",
            name,
            &self.def.name,
        )
    }

    /// What is left of `len` values after skipping `skip`.
    fn skip_check(&self, what: &str, skip: usize, len: usize) -> Result<usize, Error> {
        if skip > len {
            Err(self.bad(format!("observation {what} skips {skip} of only {len}")))
        } else {
            Ok(len - skip)
        }
    }

    /// `observation`: the blocks with their sizes resolved, and the total.
    fn observation(&self) -> Result<(Vec<ObsBlock>, usize), Error> {
        let Compiler {
            def,
            model,
            nq,
            nv,
            nbody,
            ..
        } = *self;
        let t = def.name.as_str();
        let mut obs = Vec::new();
        let mut obs_dim = 0usize;
        for block in &def.observation {
            let (o, n) = match block {
                ObsBlockDef::Qpos { skip, clip } => (
                    ObsBlock::Qpos {
                        skip: *skip,
                        clip: *clip,
                    },
                    self.skip_check("qpos", *skip, nq)?,
                ),
                ObsBlockDef::Qvel { skip, clip } => (
                    ObsBlock::Qvel {
                        skip: *skip,
                        clip: *clip,
                    },
                    self.skip_check("qvel", *skip, nv)?,
                ),
                ObsBlockDef::QfrcActuator { skip } => (
                    ObsBlock::QfrcActuator { skip: *skip },
                    self.skip_check("qfrc_actuator", *skip, nv)?,
                ),
                ObsBlockDef::Cinert { skip } => (
                    ObsBlock::Cinert { skip: *skip },
                    10 * self.skip_check("cinert", *skip, nbody)?,
                ),
                ObsBlockDef::Cvel { skip } => (
                    ObsBlock::Cvel { skip: *skip },
                    6 * self.skip_check("cvel", *skip, nbody)?,
                ),
                ObsBlockDef::CfrcExt { skip, clip } => (
                    ObsBlock::CfrcExt {
                        skip: *skip,
                        clip: *clip,
                    },
                    6 * self.skip_check("cfrc_ext", *skip, nbody)?,
                ),
                ObsBlockDef::Sensors { names } => {
                    let mut ranges = Vec::new();
                    let mut n = 0;
                    for name in names {
                        let id = lookup(model, MjtObjBase::mjOBJ_SENSOR, "sensor", name, t)?;
                        let adr = model.sensor_adr()[id] as usize;
                        let dim = model.sensor_dim()[id] as usize;
                        ranges.push((adr, dim));
                        n += dim;
                    }
                    (ObsBlock::Sensors { ranges }, n)
                }
            };
            obs.push(o);
            obs_dim += n;
        }
        if obs_dim == 0 {
            return Err(self.bad("the observation is empty".into()));
        }
        Ok((obs, obs_dim))
    }

    /// A scalar of the state, resolved; `what` names its use in errors.
    fn scalar(&self, what: &str, of: &StateScalarDef) -> Result<StateScalar, Error> {
        let Compiler { model, nq, nv, .. } = *self;
        let named = |kind, noun: &str, name: &str| {
            model
                .name_to_id(kind, name)
                .ok_or_else(|| self.bad(format!("{what}: the model has no {noun} named {name:?}")))
        };
        Ok(match of {
            StateScalarDef::Qpos { index } if *index < nq => StateScalar::Qpos(*index),
            StateScalarDef::Qvel { index } if *index < nv => StateScalar::Qvel(*index),
            StateScalarDef::Qpos { index } | StateScalarDef::Qvel { index } => {
                return Err(self.bad(format!(
                    "{what}: index {index} is past the model's nq = {nq} / nv = {nv}"
                )))
            }
            StateScalarDef::BodyPos { body: b, axis } if *axis <= 2 => StateScalar::BodyPos {
                body: named(MjtObjBase::mjOBJ_BODY, "body", b)?,
                axis: *axis,
            },
            StateScalarDef::BodyPos { axis, .. } => {
                return Err(self.bad(format!("{what}: body_pos axis {axis} is not 0, 1 or 2")))
            }
            StateScalarDef::Sensor { name, index } => {
                let id = named(MjtObjBase::mjOBJ_SENSOR, "sensor", name)?;
                let dim = model.sensor_dim()[id] as usize;
                if *index >= dim {
                    return Err(self.bad(format!(
                        "{what}: sensor {name:?} has {dim} values, index {index} is past them"
                    )));
                }
                StateScalar::Sensor(model.sensor_adr()[id] as usize + index)
            }
        })
    }

    /// `reward`: the terms.
    fn rewards(&self) -> Result<Vec<RewardTerm>, Error> {
        let Compiler { def, .. } = *self;
        let mut rewards = Vec::new();
        for term in &def.reward {
            rewards.push(match term {
                RewardTermDef::ForwardVelocity { of, weight } => RewardTerm::ForwardVelocity {
                    of: self.scalar("forward_velocity", of)?,
                    weight: *weight,
                },
                RewardTermDef::ComVelocity { weight, axis } => {
                    if *axis > 2 {
                        return Err(self.bad(format!("com_velocity axis {axis} is not 0, 1 or 2")));
                    }
                    RewardTerm::ComVelocity {
                        weight: *weight,
                        axis: *axis,
                    }
                }
                RewardTermDef::Healthy { value } => RewardTerm::Healthy { value: *value },
                RewardTermDef::CtrlCost { weight } => RewardTerm::CtrlCost { weight: *weight },
                RewardTermDef::ContactCost { weight, clip } => RewardTerm::ContactCost {
                    weight: *weight,
                    clip: *clip,
                },
                RewardTermDef::GoalDistance {
                    body: b,
                    goal,
                    weight,
                } => RewardTerm::GoalDistance {
                    body: self.body(b)?,
                    goal: *goal,
                    weight: *weight,
                },
            });
        }
        Ok(rewards)
    }

    /// `termination`: the conditions.
    fn terminations(&self) -> Result<Vec<Termination>, Error> {
        let Compiler { def, nq, nv, .. } = *self;
        let mut ends = Vec::new();
        for end in &def.termination {
            ends.push(match end {
                TerminationDef::QposRange {
                    index,
                    low,
                    high,
                    closed,
                } => {
                    if *index >= nq {
                        return Err(self.bad(format!("qpos_range index {index} is past nq = {nq}")));
                    }
                    Termination::QposRange {
                        index: *index,
                        low: *low,
                        high: *high,
                        closed: *closed,
                    }
                }
                TerminationDef::StateRange { skip, low, high } => {
                    self.skip_check("state_range", *skip, nq + nv)?;
                    Termination::StateRange {
                        skip: *skip,
                        low: *low,
                        high: *high,
                    }
                }
                TerminationDef::BodyHeight { body: b, low, high } => Termination::BodyHeight {
                    body: self.body(b)?,
                    low: *low,
                    high: *high,
                },
                TerminationDef::GoalReached {
                    body: b,
                    goal,
                    radius,
                } => Termination::GoalReached {
                    body: self.body(b)?,
                    goal: *goal,
                    radius: *radius,
                },
            });
        }
        Ok(ends)
    }

    /// `descriptor`: what computes it, and its spec.
    fn descriptor(&self) -> Result<(Descriptor, DescriptorSpec), Error> {
        let Compiler { def, .. } = *self;
        Ok(match &def.descriptor {
            DescriptorDef::Mean { .. }
            | DescriptorDef::Last { .. }
            | DescriptorDef::Max { .. }
            | DescriptorDef::Min { .. } => {
                let (kind, defs) = def.descriptor.general().expect("a general kind");
                if defs.is_empty() {
                    return Err(self.bad("the descriptor needs at least one feature".into()));
                }
                let spec = DescriptorSpec {
                    kind,
                    dim: defs.len() as u32,
                    low: defs.iter().map(|f| f.low).collect(),
                    high: defs.iter().map(|f| f.high).collect(),
                    names: defs.iter().map(|f| f.name.clone()).collect(),
                };
                if let Some(problem) = spec.problem() {
                    return Err(self.bad(problem));
                }
                (
                    Descriptor::General {
                        sources: defs
                            .iter()
                            .map(|f| self.scalar(&format!("feature {:?}", f.name), &f.of))
                            .collect::<Result<_, _>>()?,
                        low: spec.low.clone(),
                        high: spec.high.clone(),
                    },
                    spec,
                )
            }
            DescriptorDef::FeetContact { geoms, against } => {
                if geoms.is_empty() {
                    return Err(self.bad("feet_contact needs at least one geom".into()));
                }
                let feet = geoms
                    .iter()
                    .map(|g| self.geom(g))
                    .collect::<Result<Vec<_>, _>>()?;
                let against_ids = against
                    .iter()
                    .map(|g| self.geom(g))
                    .collect::<Result<Vec<_>, _>>()?;
                let d = geoms.len();
                (
                    Descriptor::FeetContact {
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
                    return Err(self.bad(format!(
                        "body_xy bounds low {low:?} must be below high {high:?}"
                    )));
                }
                (
                    Descriptor::BodyXy {
                        body: self.body(b)?,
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
        })
    }

    /// `reset`: the state resets start from (before noise).
    fn reset_state(&self) -> Result<(Vec<f64>, Vec<f64>), Error> {
        let Compiler {
            def, model, nq, nv, ..
        } = *self;
        let t = def.name.as_str();
        let (qpos_init, qvel_init) = match &def.reset.keyframe {
            None => (model.qpos0().to_vec(), vec![0.0; nv]),
            Some(name) => {
                let k = lookup(model, MjtObjBase::mjOBJ_KEY, "keyframe", name, t)?;
                (
                    model.key_qpos()[k * nq..(k + 1) * nq].to_vec(),
                    model.key_qvel()[k * nv..(k + 1) * nv].to_vec(),
                )
            }
        };
        for noise in [def.reset.qpos_noise, def.reset.qvel_noise] {
            if let Noise::Uniform { scale } | Noise::Normal { scale } = noise {
                if !(scale.is_finite() && scale >= 0.0) {
                    return Err(
                        self.bad(format!("reset noise scale {scale} must be finite and >= 0"))
                    );
                }
            }
        }
        Ok((qpos_init, qvel_init))
    }

    /// The action space: the actuators' control ranges.
    fn action_space(&self) -> (Vec<f64>, Vec<f64>) {
        let Compiler { model, nu, .. } = *self;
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
        (act_low, act_high)
    }
}

impl Task {
    /// Resolves `def` against `model` (already compiled MJCF), one
    /// section of the definition at a time.
    pub fn compile(def: &TaskDef, model: MjModel) -> Result<Task, Error> {
        let c = Compiler {
            def,
            model: &model,
            nq: model.ffi().nq as usize,
            nv: model.ffi().nv as usize,
            nu: model.ffi().nu as usize,
            nbody: model.ffi().nbody as usize,
        };
        if def.frame_skip == 0 {
            return Err(c.bad("frame_skip must be at least 1".into()));
        }
        if def.episode_len == 0 {
            return Err(c.bad("episode_len must be at least 1".into()));
        }
        if c.nu == 0 {
            return Err(c.bad("the model has no actuators".into()));
        }
        let (obs, obs_dim) = c.observation()?;
        let rewards = c.rewards()?;
        let terminations = c.terminations()?;
        let (descriptor, descriptor_spec) = c.descriptor()?;
        let (qpos_init, qvel_init) = c.reset_state()?;
        let (act_low, act_high) = c.action_space();
        if !def.reward_offset.is_finite() {
            return Err(c.bad("reward_offset must be finite".into()));
        }
        let arena = def
            .arena_bytes
            .map(|arena| {
                i64::try_from(arena)
                    .ok()
                    .filter(|&a| a >= 64 << 10)
                    .ok_or_else(|| c.bad(format!("arena_bytes {arena}: from 64 KiB to 2^63 - 1")))
            })
            .transpose()?;
        let nu = c.nu;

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
            descriptor: descriptor_spec,
            reward_offset: def.reward_offset,
            default_episode_len: def.episode_len,
            dt,
        };
        let mut model = model;
        if let Some(size) = arena {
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
            terminations,
            descriptor,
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
                ObsBlock::Qpos { skip, clip } => put(&data.qpos()[*skip..], *clip),
                ObsBlock::Qvel { skip, clip } => put(&data.qvel()[*skip..], *clip),
                ObsBlock::QfrcActuator { skip } => put(&data.qfrc_actuator()[*skip..], None),
                ObsBlock::Cinert { skip } => put(data.cinert()[*skip..].as_flattened(), None),
                ObsBlock::Cvel { skip } => put(data.cvel()[*skip..].as_flattened(), None),
                ObsBlock::CfrcExt { skip, clip } => {
                    put(data.cfrc_ext()[*skip..].as_flattened(), *clip)
                }
                ObsBlock::Sensors { ranges } => {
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
                RewardTerm::ForwardVelocity { of, .. } => out.push(of.read(data)),
                RewardTerm::ComVelocity { axis, .. } => out.push(data.subtree_com()[0][*axis]),
                _ => {}
            }
        }
    }

    /// RewardTerm of the step that moved `before` (from [`Task::positions`]) to `data`.
    /// `action` is already clipped to the action space.
    pub fn reward(&self, before: &[f64], data: &Data, action: &[f64]) -> f64 {
        let dt = self.spec.dt;
        let mut before = before.iter();
        let mut total = 0.0;
        for r in &self.rewards {
            total += match r {
                RewardTerm::ForwardVelocity { of, weight } => {
                    weight * (of.read(data) - before.next().unwrap()) / dt
                }
                RewardTerm::ComVelocity { weight, axis } => {
                    weight * (data.subtree_com()[0][*axis] - before.next().unwrap()) / dt
                }
                RewardTerm::Healthy { value } => *value,
                RewardTerm::CtrlCost { weight } => {
                    -weight * action.iter().map(|a| a * a).sum::<f64>()
                }
                RewardTerm::ContactCost { weight, clip } => {
                    -weight
                        * data
                            .cfrc_ext()
                            .as_flattened()
                            .iter()
                            .map(|f| f.clamp(-clip, *clip).powi(2))
                            .sum::<f64>()
                }
                RewardTerm::GoalDistance { body, goal, weight } => {
                    let p = data.xpos()[*body];
                    -weight * ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt()
                }
            };
        }
        total
    }

    /// Does `data` end the episode (unhealthy, or goal reached)?
    pub fn terminated(&self, data: &Data) -> bool {
        self.terminations.iter().any(|e| match e {
            Termination::QposRange {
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
            Termination::StateRange { skip, low, high } => {
                let (qp, qv) = (data.qpos(), data.qvel());
                qp.iter()
                    .chain(qv.iter())
                    .skip(*skip)
                    .any(|&v| !(*low < v && v < *high))
            }
            Termination::BodyHeight { body, low, high } => {
                let z = data.xpos()[*body][2];
                !(*low < z && z < *high)
            }
            Termination::GoalReached { body, goal, radius } => {
                let p = data.xpos()[*body];
                ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt() <= *radius
            }
        })
    }

    /// Writes the descriptor features of `data` into `out` (`[desc_dim]`).
    pub fn features(&self, data: &Data, out: &mut [f32]) {
        match &self.descriptor {
            Descriptor::FeetContact { feet, against } => {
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
            Descriptor::BodyXy { body, low, high } => {
                let p = data.xpos()[*body];
                out[0] = p[0].clamp(low[0], high[0]) as f32;
                out[1] = p[1].clamp(low[1], high[1]) as f32;
            }
            Descriptor::General { sources, low, high } => {
                for (k, s) in sources.iter().enumerate() {
                    // Read only from finite states: unstable steps end before.
                    out[k] = s.read(data).clamp(low[k], high[k]) as f32;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::builtin;

    /// hopper_uni's definition with `edit` applied to its TOML, compiled.
    fn hopper_with(edit: impl FnOnce(String) -> String) -> Result<Task, Error> {
        let text = edit(include_str!("../tasks/hopper_uni.toml").to_string());
        let def = TaskDef::from_toml(&text, "test")?;
        let xml = builtin::model_xml(&def.model).expect("the hopper model is built in");
        Task::compile(&def, builtin::load_model(xml, &def.model)?)
    }

    fn compile_error(edit: impl FnOnce(String) -> String) -> String {
        match hopper_with(edit) {
            Err(e @ Error::Compile { .. }) => e.to_string(),
            Err(other) => panic!("not a compile error: {other}"),
            Ok(_) => panic!("compiled"),
        }
    }

    /// Each section resolves to the sizes Gymnasium's Hopper-v5 has.
    #[test]
    fn hopper_compiles_to_gymnasiums_sizes() {
        let t = hopper_with(|s| s).unwrap();
        assert_eq!((t.obs_dim(), t.act_dim(), t.desc_dim()), (11, 3, 1));
        assert_eq!((t.rewards.len(), t.terminations.len()), (3, 3));
        assert!(
            matches!(t.descriptor, Descriptor::FeetContact { ref feet, .. } if feet.len() == 1)
        );
        assert_eq!(t.qpos_init.len(), t.model.ffi().nq as usize);
        assert_eq!(t.spec.dt, 0.008);
        assert_eq!(t.spec.descriptor.names, vec!["foot_geom".to_string()]);
    }

    /// Every section's errors name the task and what is wrong in it.
    #[test]
    fn each_section_names_what_is_wrong() {
        let cases: [(&str, Box<dyn FnOnce(String) -> String>); 7] = [
            (
                "observation qpos skips 9 of only 6",
                Box::new(|s| s.replacen("skip = 1", "skip = 9", 1)),
            ),
            (
                "qpos_range index 40 is past nq = 6",
                Box::new(|s| s.replacen("index = 1\n", "index = 40\n", 1)),
            ),
            (
                "the model has no geom named \"hand\"",
                Box::new(|s| s.replace("geoms = [\"foot_geom\"]", "geoms = [\"hand\"]")),
            ),
            (
                "forward_velocity: index 30 is past the model's nq = 6",
                Box::new(|s| {
                    s.replace(
                        "of = { source = \"qpos\", index = 0 }",
                        "of = { source = \"qpos\", index = 30 }",
                    )
                }),
            ),
            (
                "arena_bytes 1000: from 64 KiB",
                Box::new(|s| s.replace("arena_bytes = 1048576", "arena_bytes = 1000")),
            ),
            (
                "frame_skip must be at least 1",
                Box::new(|s| s.replace("frame_skip = 4", "frame_skip = 0")),
            ),
            (
                "reset noise scale -1 must be finite and >= 0",
                Box::new(|s| s.replacen("scale = 5e-3", "scale = -1.0", 1)),
            ),
        ];
        for (want, edit) in cases {
            let e = compile_error(edit);
            assert!(
                e.starts_with("task hopper_uni: ") && e.contains(want),
                "{e}"
            );
        }
    }

    /// Every built-in task compiles, and its spec agrees with the compiled task.
    #[test]
    fn every_built_in_task_compiles() {
        for name in builtin::names() {
            let t = builtin::task(name).unwrap();
            assert_eq!(t.spec.name, name);
            assert_eq!(t.spec.observation_space.dim(), t.obs_dim());
            assert_eq!(t.spec.action_space.dim(), t.act_dim());
            assert_eq!(t.act_low.len(), t.model.ffi().nu as usize);
        }
    }
}
