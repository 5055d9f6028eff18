//! One environment: an `MjData`, its random stream and its episode state.

use std::sync::Arc;

use mujoco_rs::wrappers::mj_data::MjtWarning;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::task::{Data, Task};
use crate::taskdef::Noise;

/// Where an env is in its episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Never reset: stepping is an error.
    Fresh,
    Running,
    /// Finished; flags as reported on the finishing step.
    Done {
        terminated: bool,
        truncated: bool,
    },
}

/// What one env reports for one step (the observation and features go
/// straight into the batch buffers).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepFlags {
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub active: bool,
    pub unstable: bool,
}

/// The warnings that end an episode as unstable: MuJoCo's diverging
/// physics (after which it resets the data), and a full arena (contacts or
/// constraints dropped: the step's physics is not the model's).
const INSTABILITY: [MjtWarning; 5] = [
    MjtWarning::mjWARN_BADQPOS,
    MjtWarning::mjWARN_BADQVEL,
    MjtWarning::mjWARN_BADQACC,
    MjtWarning::mjWARN_CONTACTFULL,
    MjtWarning::mjWARN_CNSTRFULL,
];

pub struct Env {
    task: Arc<Task>,
    /// Taken from the task's pool, and given back when the env is dropped.
    data: std::mem::ManuallyDrop<Data>,
    rng: ChaCha8Rng,
    pub phase: Phase,
    pub steps: u32,
    episode_len: u32,
    /// Observation and features of the current state, `[obs_dim]`, `[desc_dim]`.
    obs: Vec<f32>,
    feat: Vec<f32>,
    scratch_pos: Vec<f64>,
    scratch_act: Vec<f64>,
}

/// The default stream of env `index` in a session seeded `seed`.
pub fn env_seed(seed: u64, index: u64) -> u64 {
    // SplitMix64 of (seed, index): distinct, well-mixed streams per env.
    let mut z = seed
        ^ index
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Env {
    pub fn new(task: Arc<Task>, seed: u64, episode_len: u32) -> Self {
        let data = std::mem::ManuallyDrop::new(task.take_data());
        let (obs_dim, desc_dim) = (task.obs_dim(), task.desc_dim());
        Env {
            task,
            data,
            rng: ChaCha8Rng::seed_from_u64(seed),
            phase: Phase::Fresh,
            steps: 0,
            episode_len,
            obs: vec![0.0; obs_dim],
            feat: vec![0.0; desc_dim],
            scratch_pos: Vec::new(),
            scratch_act: Vec::new(),
        }
    }

    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    pub fn features(&self) -> &[f32] {
        &self.feat
    }

    pub fn data(&self) -> &Data {
        &self.data
    }

    fn noise(rng: &mut ChaCha8Rng, noise: Noise) -> f64 {
        match noise {
            Noise::None => 0.0,
            Noise::Uniform { scale } => rng.random_range(-scale..=scale),
            Noise::Normal { scale } => scale * rng.sample::<f64, _>(StandardNormal),
        }
    }

    /// Starts a new episode; with `seed`, the env's stream restarts from it.
    pub fn reset(&mut self, seed: Option<u64>) {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let task = &*self.task;
        self.data.reset();
        for (q, &q0) in self.data.qpos_mut().iter_mut().zip(&task.qpos_init) {
            *q = q0 + Self::noise(&mut self.rng, task.qpos_noise);
        }
        for (v, &v0) in self.data.qvel_mut().iter_mut().zip(&task.qvel_init) {
            *v = v0 + Self::noise(&mut self.rng, task.qvel_noise);
        }
        // As Gymnasium's reset (`mj_resetData`, then `mj_forward`): contact
        // forces stay zero in the first observation.
        self.data.forward();
        task.observe(&self.data, &mut self.obs);
        task.features(&self.data, &mut self.feat);
        self.phase = Phase::Running;
        self.steps = 0;
    }

    fn instability_count(&self) -> i64 {
        let w = self.data.warning();
        INSTABILITY
            .iter()
            .map(|&k| w[k as usize].number as i64)
            .sum()
    }

    fn state_finite(&self) -> bool {
        self.data
            .qpos()
            .iter()
            .chain(self.data.qvel())
            .all(|v| v.is_finite())
    }

    /// One env step with `action` (`[act_dim]`, finite). Writes the features
    /// of the state before the step into `feat_out` and the new observation
    /// into `obs_out`. A finished env is not simulated.
    pub fn step(
        &mut self,
        action: &[f32],
        next_step_autoreset: bool,
        obs_out: &mut [f32],
        feat_out: &mut [f32],
    ) -> StepFlags {
        match self.phase {
            Phase::Running => {}
            Phase::Done { .. } if next_step_autoreset => {
                self.reset(None);
                obs_out.copy_from_slice(&self.obs);
                feat_out.copy_from_slice(&self.feat);
                return StepFlags::default();
            }
            Phase::Done {
                terminated,
                truncated,
            } => {
                obs_out.copy_from_slice(&self.obs);
                feat_out.copy_from_slice(&self.feat);
                return StepFlags {
                    terminated,
                    truncated,
                    ..StepFlags::default()
                };
            }
            Phase::Fresh => unreachable!("sessions reject steps before the first reset"),
        }
        let task = &*self.task;
        feat_out.copy_from_slice(&self.feat);
        self.scratch_act.clear();
        self.scratch_act.extend(
            action
                .iter()
                .zip(task.act_low.iter().zip(&task.act_high))
                .map(|(&a, (&lo, &hi))| (a as f64).clamp(lo, hi)),
        );
        task.positions(&self.data, &mut self.scratch_pos);
        let warnings_before = self.instability_count();

        self.data.ctrl_mut().copy_from_slice(&self.scratch_act);
        for _ in 0..task.frame_skip {
            self.data.step();
        }
        // Contact forces (cfrc_ext), as Gymnasium does after its steps.
        // Nothing else is recomputed: positions (xpos, cinert, the centre of
        // mass) stay those of the last physics step's start, as Gymnasium
        // observes and rewards them; qpos and qvel are the new state's.
        self.data.rne_post_constraint();
        self.steps += 1;

        if self.instability_count() != warnings_before
            || !self.state_finite()
            || crate::task::arena_crowded(&self.data)
        {
            // MuJoCo already reset the data; the episode is over and its last
            // observation stays the one before the blow-up.
            obs_out.copy_from_slice(&self.obs);
            self.phase = Phase::Done {
                terminated: true,
                truncated: false,
            };
            return StepFlags {
                reward: 0.0,
                terminated: true,
                truncated: false,
                active: true,
                unstable: true,
            };
        }
        let reward = task.reward(&self.scratch_pos, &self.data, &self.scratch_act);
        let terminated = task.terminated(&self.data);
        let truncated = !terminated && self.steps >= self.episode_len;
        task.observe(&self.data, &mut self.obs);
        task.features(&self.data, &mut self.feat);
        obs_out.copy_from_slice(&self.obs);
        if terminated || truncated {
            self.phase = Phase::Done {
                terminated,
                truncated,
            };
        }
        StepFlags {
            reward,
            terminated,
            truncated,
            active: true,
            unstable: false,
        }
    }
}

impl Drop for Env {
    fn drop(&mut self) {
        // SAFETY: `data` is not used again after this.
        let data = unsafe { std::mem::ManuallyDrop::take(&mut self.data) };
        self.task.recycle(data);
    }
}
