//! A batch of envs of one task, stepped in parallel on a rayon pool.
//! Each env owns its data and random stream, so results are bit-identical
//! whatever the number of threads.

use std::sync::Arc;

use ccqd_schemas::messages::env::{AutoresetMode, ResetReply, StepReply};
use ccqd_schemas::{Array, ErrorCode, ErrorReply};
use rayon::prelude::*;

use crate::env::{env_seed, Env, Phase, StepFlags};
use crate::task::Task;

pub struct Session {
    pub task: Arc<Task>,
    pub envs: Vec<Env>,
    pub episode_len: u32,
    pub autoreset: AutoresetMode,
    obs: Vec<f32>,
    feat: Vec<f32>,
    flags: Vec<StepFlags>,
}

impl Session {
    pub fn new(
        task: Arc<Task>,
        num_envs: usize,
        seed: u64,
        episode_len: u32,
        autoreset: AutoresetMode,
    ) -> Self {
        let envs = (0..num_envs)
            .map(|i| Env::new(task.clone(), env_seed(seed, i as u64), episode_len))
            .collect();
        let (obs_dim, desc_dim) = (task.obs_dim(), task.desc_dim());
        Session {
            task,
            envs,
            episode_len,
            autoreset,
            obs: vec![0.0; num_envs * obs_dim],
            feat: vec![0.0; num_envs * desc_dim],
            flags: vec![StepFlags::default(); num_envs],
        }
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Resets every env (in parallel); `seeds` must have one seed per env.
    pub fn reset(
        &mut self,
        pool: &rayon::ThreadPool,
        seeds: Option<&[u64]>,
    ) -> Result<ResetReply, ErrorReply> {
        let n = self.envs.len();
        if let Some(s) = seeds {
            if s.len() != n {
                return Err(ErrorReply::new(
                    ErrorCode::InvalidValue,
                    format!("reset got {} seeds for {n} envs", s.len()),
                ));
            }
        }
        let (obs_dim, desc_dim) = (self.task.obs_dim(), self.task.desc_dim());
        let (obs, feat) = (&mut self.obs, &mut self.feat);
        pool.install(|| {
            self.envs
                .par_iter_mut()
                .zip(obs.par_chunks_mut(obs_dim))
                .zip(feat.par_chunks_mut(desc_dim))
                .enumerate()
                .for_each(|(i, ((env, o), f))| {
                    env.reset(seeds.map(|s| s[i]));
                    o.copy_from_slice(env.obs());
                    f.copy_from_slice(env.features());
                })
        });
        Ok(ResetReply {
            observations: Array::from_f32(vec![n as u64, obs_dim as u64], &self.obs),
            features: Array::from_f32(vec![n as u64, desc_dim as u64], &self.feat),
        })
    }

    /// Steps every env once with `actions` (`[n, act_dim]`, already validated finite).
    pub fn step(
        &mut self,
        pool: &rayon::ThreadPool,
        actions: &[f32],
    ) -> Result<StepReply, ErrorReply> {
        self.advance(pool, actions)?;
        Ok(self.reply())
    }

    /// Steps every env once, leaving the results in [`Session::observations`],
    /// [`Session::features`] and [`Session::flags`] (rollouts read them in place).
    pub fn advance(&mut self, pool: &rayon::ThreadPool, actions: &[f32]) -> Result<(), ErrorReply> {
        let n = self.envs.len();
        let (obs_dim, act_dim, desc_dim) = (
            self.task.obs_dim(),
            self.task.act_dim(),
            self.task.desc_dim(),
        );
        if actions.len() != n * act_dim {
            return Err(ErrorReply::new(
                ErrorCode::InvalidShape,
                format!("actions need {} values ({n} x {act_dim})", n * act_dim),
            ));
        }
        if let Some(i) = self.envs.iter().position(|e| e.phase == Phase::Fresh) {
            return Err(ErrorReply::new(
                ErrorCode::BadState,
                format!("env {i} was never reset: send reset before step"),
            ));
        }
        let autoreset = self.autoreset == AutoresetMode::NextStep;
        // One contiguous chunk of envs per thread: finer work stealing moves
        // envs between cores every step and measured slower (benches/throughput.rs).
        let per = n.div_ceil(pool.current_num_threads()).max(1);
        let (obs, feat, flags) = (&mut self.obs, &mut self.feat, &mut self.flags);
        pool.install(|| {
            self.envs
                .par_chunks_mut(per)
                .zip(actions.par_chunks(per * act_dim))
                .zip(obs.par_chunks_mut(per * obs_dim))
                .zip(feat.par_chunks_mut(per * desc_dim))
                .zip(flags.par_chunks_mut(per))
                .for_each(|((((envs, a), o), f), fl)| {
                    for (i, env) in envs.iter_mut().enumerate() {
                        fl[i] = env.step(
                            &a[i * act_dim..(i + 1) * act_dim],
                            autoreset,
                            &mut o[i * obs_dim..(i + 1) * obs_dim],
                            &mut f[i * desc_dim..(i + 1) * desc_dim],
                        );
                    }
                })
        });
        Ok(())
    }

    /// `[n, obs_dim]`: the observations after the last reset or step.
    pub fn observations(&self) -> &[f32] {
        &self.obs
    }

    /// `[n, desc_dim]`: the features of the last step (state before it).
    pub fn features(&self) -> &[f32] {
        &self.feat
    }

    /// Per env: the last step's reward and flags.
    pub fn flags(&self) -> &[StepFlags] {
        &self.flags
    }

    /// The last step as a protocol reply.
    fn reply(&self) -> StepReply {
        let n = self.envs.len();
        let (obs_dim, desc_dim) = (self.task.obs_dim(), self.task.desc_dim());
        let shape = vec![n as u64];
        let col = |f: fn(&StepFlags) -> bool| {
            Array::from_bool(shape.clone(), &self.flags.iter().map(f).collect::<Vec<_>>())
        };
        StepReply {
            observations: Array::from_f32(vec![n as u64, obs_dim as u64], &self.obs),
            rewards: Array::from_f64(
                shape.clone(),
                &self.flags.iter().map(|f| f.reward).collect::<Vec<_>>(),
            ),
            terminated: col(|f| f.terminated),
            truncated: col(|f| f.truncated),
            features: Array::from_f32(vec![n as u64, desc_dim as u64], &self.feat),
            active: col(|f| f.active),
            unstable: col(|f| f.unstable),
        }
    }
}
