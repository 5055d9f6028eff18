//! Runs a population against an env-server session over zenoh: reset with
//! per-env seeds, step until every env is done, and turn the replies into
//! fitness and descriptors as the spec says.
//!
//! * fitness = sum of rewards over valid steps (up to and including the
//!   first termination);
//! * feet-contact tasks: descriptor = mean over valid steps of the per-step
//!   features (state before each step); xy tasks: the features of the last
//!   valid step, clipped to the bounds (the server clips);
//! * env steps = valid steps.

use std::time::Instant;

use ccqd_schemas::env::{AutoresetMode, DescriptorKind, OpenRequest, TaskSpec};
use ccqd_schemas::net::{EnvClient, NetError};
use ccqd_schemas::{Array, PROTOCOL_VERSION};

use crate::policy::{MlpLayout, Population};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error("policy inference failed: {0}")]
    Policy(#[from] crate::policy::PolicyError),
    #[error("the server's reply is inconsistent: {0}")]
    Reply(String),
    #[error("policy layout {policy:?} does not fit task {task} (obs {obs}, act {act})")]
    Layout {
        policy: Vec<usize>,
        task: String,
        obs: usize,
        act: usize,
    },
}

/// One step of one env, kept for later replay (PGA-ME, CCQD).
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: f64,
    pub next_obs: Vec<f32>,
    pub terminated: bool,
    pub truncated: bool,
}

/// Results of evaluating a population once.
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    pub fitness: Vec<f64>,
    pub descriptors: Vec<Vec<f32>>,
    pub env_steps: u64,
    pub transitions: Vec<Transition>,
    /// Seconds in policy inference, and in step round trips (physics + transport).
    pub inference_s: f64,
    pub step_s: f64,
    /// The reset seeds and the actions sent, `[steps][n * act_dim]` (kept
    /// with `keep_actions`, for the benchmark's in-process replay).
    pub seeds: Vec<u64>,
    pub actions: Vec<Vec<f32>>,
}

pub struct Evaluator {
    client: EnvClient,
    pub spec: TaskSpec,
    episode_len: u32,
    seed: u64,
    session: Option<(u64, usize)>,
    pub keep_transitions: bool,
    pub keep_actions: bool,
}

impl Evaluator {
    /// `spec` is the task as the server describes it.
    pub fn new(client: EnvClient, spec: TaskSpec, episode_len: u32, seed: u64) -> Self {
        Evaluator {
            client,
            spec,
            episode_len,
            seed,
            session: None,
            keep_transitions: false,
            keep_actions: false,
        }
    }

    pub fn client(&self) -> &EnvClient {
        &self.client
    }

    /// A session of `n` envs, reopened when the batch size changes.
    fn session(&mut self, n: usize) -> Result<u64, EvalError> {
        if let Some((id, size)) = self.session {
            if size == n {
                return Ok(id);
            }
            let _ = self.client.close(id);
        }
        let opened = self.client.open(&OpenRequest {
            protocol_version: PROTOCOL_VERSION,
            task: self.spec.name.clone(),
            num_envs: n as u32,
            seed: self.seed,
            episode_len: Some(self.episode_len),
            autoreset: AutoresetMode::Disabled,
        })?;
        self.session = Some((opened.session_id, n));
        Ok(opened.session_id)
    }

    /// Evaluates `params` (one policy per env), env `i` reset with `seeds[i]`.
    pub fn evaluate(
        &mut self,
        layout: &MlpLayout,
        params: &[&[f32]],
        seeds: &[u64],
    ) -> Result<Evaluation, EvalError> {
        let (obs_dim, act_dim, desc_dim) = (
            self.spec.observation_space.dim(),
            self.spec.action_space.dim(),
            self.spec.descriptor.dim as usize,
        );
        if layout.obs_dim() != obs_dim || layout.act_dim() != act_dim {
            return Err(EvalError::Layout {
                policy: layout.sizes.clone(),
                task: self.spec.name.clone(),
                obs: obs_dim,
                act: act_dim,
            });
        }
        let n = params.len();
        let sid = self.session(n)?;
        let population = Population::new(layout, params)?;
        let reset = self.client.reset(sid, Some(seeds.to_vec()))?;
        let mut obs = reset
            .observations
            .to_f32()
            .map_err(|e| EvalError::Reply(e.to_string()))?;
        if obs.len() != n * obs_dim {
            return Err(EvalError::Reply(format!(
                "reset returned {} values for {n} x {obs_dim}",
                obs.len()
            )));
        }
        let mut ev = Evaluation {
            fitness: vec![0.0; n],
            descriptors: vec![vec![0.0; desc_dim]; n],
            ..Default::default()
        };
        if self.keep_actions {
            ev.seeds = seeds.to_vec();
        }
        let mut valid = vec![0u32; n];
        let mut done = vec![false; n];
        let mean_features = self.spec.descriptor.kind == DescriptorKind::FeetContact;
        for _ in 0..self.episode_len {
            let t = Instant::now();
            let actions = population.act(&obs, Some(&active_mask(&done)))?;
            ev.inference_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let r = self.client.step(
                sid,
                Array::from_f32(vec![n as u64, act_dim as u64], &actions),
            )?;
            ev.step_s += t.elapsed().as_secs_f64();
            let bad = |e: ccqd_schemas::ArrayError| EvalError::Reply(e.to_string());
            let next = r.observations.to_f32().map_err(bad)?;
            let rewards = r.rewards.to_f64().map_err(bad)?;
            let (term, trunc, active) = (
                r.terminated.to_bool().map_err(bad)?,
                r.truncated.to_bool().map_err(bad)?,
                r.active.to_bool().map_err(bad)?,
            );
            let feats = r.features.to_f32().map_err(bad)?;
            if next.len() != n * obs_dim
                || rewards.len() != n
                || feats.len() != n * desc_dim
                || term.len() != n
                || trunc.len() != n
                || active.len() != n
            {
                return Err(EvalError::Reply(
                    "step reply arrays do not match the session's shape".into(),
                ));
            }
            for i in 0..n {
                if !active[i] || done[i] {
                    continue;
                }
                ev.fitness[i] += rewards[i];
                valid[i] += 1;
                ev.env_steps += 1;
                let f = &feats[i * desc_dim..(i + 1) * desc_dim];
                if mean_features {
                    ev.descriptors[i]
                        .iter_mut()
                        .zip(f)
                        .for_each(|(d, &x)| *d += x);
                } else {
                    ev.descriptors[i].copy_from_slice(f);
                }
                if self.keep_transitions {
                    ev.transitions.push(Transition {
                        obs: obs[i * obs_dim..(i + 1) * obs_dim].to_vec(),
                        action: actions[i * act_dim..(i + 1) * act_dim].to_vec(),
                        reward: rewards[i],
                        next_obs: next[i * obs_dim..(i + 1) * obs_dim].to_vec(),
                        terminated: term[i],
                        truncated: trunc[i],
                    });
                }
                if term[i] || trunc[i] {
                    done[i] = true;
                }
            }
            if self.keep_actions {
                ev.actions.push(actions);
            }
            obs = next;
            if done.iter().all(|&d| d) {
                break;
            }
        }
        if mean_features {
            for (d, &v) in ev.descriptors.iter_mut().zip(&valid) {
                d.iter_mut().for_each(|x| *x /= v.max(1) as f32);
            }
        }
        Ok(ev)
    }

    /// Closes the session (also done when the server expires it).
    pub fn close(&mut self) {
        if let Some((id, _)) = self.session.take() {
            let _ = self.client.close(id);
        }
    }
}

/// Envs still running get actions; finished ones are skipped.
fn active_mask(done: &[bool]) -> Vec<bool> {
    done.iter().map(|d| !d).collect()
}

impl Drop for Evaluator {
    fn drop(&mut self) {
        self.close();
    }
}
