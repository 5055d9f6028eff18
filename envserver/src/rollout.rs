//! Server-side rollouts: whole episodes of policies sent as parameters,
//! one request per batch (for slow links). Inference is the protocol's
//! reference MLP ([`ccqd_schemas::nets::mlp`]) and the accounting is
//! [`ccqd_schemas::episodes::Episodes`], the same as the optimizer's
//! step-by-step evaluation, so both give the same fitness and descriptors.

use std::sync::Arc;

use ccqd_schemas::episodes::Episodes;
use ccqd_schemas::messages::env::AutoresetMode;
use ccqd_schemas::messages::rollout::{RolloutReply, RolloutRequest, Transitions};
use ccqd_schemas::nets::mlp::{self, MlpLayout};
use ccqd_schemas::{Array, ErrorCode, ErrorReply};
use rayon::prelude::*;

use crate::session::Session;
use crate::task::Task;

fn invalid(code: ErrorCode, message: String) -> ErrorReply {
    ErrorReply::new(code, message)
}

/// The widest policy layer a rollout accepts.
const MAX_WIDTH: usize = 1 << 16;

/// A request checked against its task: the layout and the parameters `[n * P]`.
pub struct Checked {
    layout: MlpLayout,
    params: Vec<f32>,
}

/// Checks a request against `task` (before any env is reserved for it).
pub fn validate(task: &Task, req: &RolloutRequest) -> Result<Checked, ErrorReply> {
    let layout = MlpLayout {
        sizes: req.layout.iter().map(|&s| s as usize).collect(),
    };
    if !layout.is_valid()
        || layout.obs_dim() != task.obs_dim()
        || layout.act_dim() != task.act_dim()
    {
        return Err(invalid(
            ErrorCode::InvalidShape,
            format!(
                "layout {:?} does not fit task {} (it needs obs {} first and act {} last, no zero widths)",
                req.layout,
                task.spec.name,
                task.obs_dim(),
                task.act_dim()
            ),
        ));
    }
    // The parameter count is checked before anything is sized from the
    // layout: a crafted one could overflow it, or ask for vast scratch.
    let p = layout
        .layers()
        .try_fold(0usize, |acc, (i, o)| {
            i.checked_mul(o)?.checked_add(o)?.checked_add(acc)
        })
        .filter(|&p| p <= req.params.data.len() / 4 && layout.widest() <= MAX_WIDTH);
    let Some(p) = p else {
        return Err(invalid(
            ErrorCode::InvalidShape,
            format!(
                "layout {:?} has more parameters than the request carries, or a layer wider than {MAX_WIDTH}",
                req.layout
            ),
        ));
    };
    let n = req.seeds.len();
    if n == 0 {
        return Err(invalid(
            ErrorCode::InvalidValue,
            "a rollout needs at least one seed (one per policy)".into(),
        ));
    }
    req.params
        .expect_shape(&[n as u64, p as u64])
        .map_err(|e| {
            invalid(
                ErrorCode::InvalidShape,
                format!("params: {e} ({n} seeds, layout has {p} parameters)"),
            )
        })?;
    let params = req
        .params
        .to_f32()
        .map_err(|e| invalid(ErrorCode::InvalidShape, format!("params: {e}")))?;
    if let Some(i) = params.iter().position(|v| !v.is_finite()) {
        return Err(invalid(
            ErrorCode::InvalidValue,
            format!(
                "parameter {} of policy {} is {} (parameters must be finite)",
                i % p,
                i / p,
                params[i]
            ),
        ));
    }
    Ok(Checked { layout, params })
}

/// Runs the request's episodes on `pool`. The caller has validated the
/// request and reserved its `n` envs.
pub fn run(
    task: &Arc<Task>,
    pool: &rayon::ThreadPool,
    req: &RolloutRequest,
    checked: Checked,
    episode_len: u32,
) -> Result<RolloutReply, ErrorReply> {
    let Checked { layout, params } = checked;
    let n = req.seeds.len();
    let (obs_dim, act_dim, desc_dim) = (task.obs_dim(), task.act_dim(), task.desc_dim());
    let p = layout.num_params();
    let offsets = layout.offsets();
    let widest = layout.widest();
    let mut session = Session::new(task.clone(), n, 0, episode_len, AutoresetMode::Disabled);
    session.reset(pool, Some(&req.seeds))?;
    let mut episodes = Episodes::new(n, desc_dim, task.spec.descriptor.kind);
    let mut tr = TransitionColumns::default();
    let mut unstable = vec![false; n];
    let mut actions = vec![0.0f32; n * act_dim];
    let per = n.div_ceil(pool.current_num_threads()).max(1);
    for t in 0..episode_len {
        let obs = session.observations().to_vec();
        let done = episodes.done();
        pool.install(|| {
            actions
                .par_chunks_mut(per * act_dim)
                .enumerate()
                .for_each(|(c, out)| {
                    let (mut x, mut y) = (Vec::with_capacity(widest), Vec::with_capacity(widest));
                    for (r, a) in out.chunks_mut(act_dim).enumerate() {
                        let k = c * per + r;
                        if done[k] {
                            a.fill(0.0);
                            continue;
                        }
                        x.clear();
                        x.extend_from_slice(&obs[k * obs_dim..(k + 1) * obs_dim]);
                        mlp::forward(&offsets, &params[k * p..(k + 1) * p], &mut x, &mut y);
                        a.copy_from_slice(&x);
                    }
                })
        });
        session.advance(pool, &actions)?;
        let (next, feats, flags) = (session.observations(), session.features(), session.flags());
        for (i, f) in flags.iter().enumerate() {
            let valid = episodes.record(
                i,
                f.active,
                f.reward,
                &feats[i * desc_dim..(i + 1) * desc_dim],
                f.terminated,
                f.truncated,
            );
            unstable[i] |= valid && f.unstable;
            if valid && req.transitions {
                tr.push(
                    t,
                    i,
                    &obs[i * obs_dim..(i + 1) * obs_dim],
                    &actions[i * act_dim..(i + 1) * act_dim],
                    f.reward,
                    &next[i * obs_dim..(i + 1) * obs_dim],
                    f.terminated,
                    f.truncated,
                    &feats[i * desc_dim..(i + 1) * desc_dim],
                );
            }
        }
        if episodes.all_done() {
            break;
        }
    }
    let (fitness, descriptors, valid) = episodes.finish();
    let nn = n as u64;
    Ok(RolloutReply {
        fitness: Array::from_f64(vec![nn], &fitness),
        descriptors: Array::from_f32(vec![nn, desc_dim as u64], &descriptors),
        env_steps: Array::from_i32(
            vec![nn],
            &valid.iter().map(|&v| v as i32).collect::<Vec<_>>(),
        ),
        unstable: Array::from_bool(vec![nn], &unstable),
        transitions: req
            .transitions
            .then(|| tr.into_message(obs_dim, act_dim, desc_dim)),
    })
}

/// Transitions gathered column by column.
#[derive(Default)]
struct TransitionColumns {
    step: Vec<i32>,
    env: Vec<i32>,
    obs: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f64>,
    next: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    features: Vec<f32>,
}

impl TransitionColumns {
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        step: u32,
        env: usize,
        obs: &[f32],
        action: &[f32],
        reward: f64,
        next: &[f32],
        terminated: bool,
        truncated: bool,
        features: &[f32],
    ) {
        self.step.push(step as i32);
        self.env.push(env as i32);
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(action);
        self.rewards.push(reward);
        self.next.extend_from_slice(next);
        self.terminated.push(terminated);
        self.truncated.push(truncated);
        self.features.extend_from_slice(features);
    }

    fn into_message(self, obs_dim: usize, act_dim: usize, desc_dim: usize) -> Transitions {
        let t = self.step.len() as u64;
        Transitions {
            step: Array::from_i32(vec![t], &self.step),
            env: Array::from_i32(vec![t], &self.env),
            observations: Array::from_f32(vec![t, obs_dim as u64], &self.obs),
            actions: Array::from_f32(vec![t, act_dim as u64], &self.actions),
            rewards: Array::from_f64(vec![t], &self.rewards),
            next_observations: Array::from_f32(vec![t, obs_dim as u64], &self.next),
            terminated: Array::from_bool(vec![t], &self.terminated),
            truncated: Array::from_bool(vec![t], &self.truncated),
            features: Some(Array::from_f32(vec![t, desc_dim as u64], &self.features)),
        }
    }
}
