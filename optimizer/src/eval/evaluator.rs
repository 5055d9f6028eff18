//! Runs a population on the fleet's env servers: the batch is split across
//! the usable servers in proportion to their measured throughput, each
//! share runs on its own server (step by step over a session, or as one
//! server-side rollout), and the shares are merged back in population order.
//!
//! Fitness and descriptors follow the spec through
//! [`ccqd_schemas::episodes::Episodes`]. An env's result depends only on its
//! policy and reset seed, and the merge restores the order of a single
//! server (transitions step-major, envs ascending), so the evaluation is the
//! same however the batch was split. That is also what pipelining is: with
//! `lanes = 2` a server's share goes out as two half-shares on two
//! sessions, each stepped by its own thread, so that one half's actions are
//! inferred while the server steps the other (EnvPool's async mode, in
//! effect). When a server fails (no reply in time, a garbage or
//! inconsistent reply, an error, gone), its whole share is discarded,
//! nothing of it is counted, and its episodes are rerun from their reset on
//! the other servers.

use std::time::Instant;

use ccqd_schemas::episodes::Episodes;
use ccqd_schemas::messages::env::{AutoresetMode, OpenRequest, TaskSpec};
use ccqd_schemas::messages::rollout::RolloutRequest;
use ccqd_schemas::wire::net::{EnvClient, NetError};
use ccqd_schemas::{Array, CodecError, DType, ErrorCode, PROTOCOL_VERSION};

use crate::eval::fleet::{apportion, Fleet};
use crate::learn::replay::frames::PackedFrames;
use crate::learn::replay::transition::{Observation, Transition};
use crate::policy::stochastic::{Exploration, ExploringPopulation};
use crate::policy::{action_indices, PolicyError, PolicyLayout, Population};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Net(#[from] NetError),
    #[error("policy inference failed: {0}")]
    Policy(#[from] crate::policy::PolicyError),
    #[error("the server's reply is inconsistent: {0}")]
    Reply(String),
    #[error("{0}")]
    Fleet(String),
    #[error("the server runs no server-side rollouts")]
    RolloutsUnsupported,
    #[error("{0}")]
    Layout(String),
}

/// Transitions as columns (a step reply's arrays, or a rollout's), row `k` per transition.
struct Columns<'a> {
    /// Image tasks: each row's observation and next observation, packed
    /// (then `obs` and `next` are not read).
    frames: Option<(&'a [PackedFrames], &'a [PackedFrames])>,
    obs: &'a [f32],
    actions: &'a [f32],
    rewards: &'a [f64],
    next: &'a [f32],
    term: &'a [bool],
    trunc: &'a [bool],
    feats: &'a [f32],
}

impl Columns<'_> {
    fn row(&self, k: usize, (obs_dim, act_dim, desc_dim): (usize, usize, usize)) -> Transition {
        let (obs, next_obs) = match self.frames {
            Some((obs, next)) => (
                Observation::Frames(obs[k].clone()),
                Observation::Frames(next[k].clone()),
            ),
            None => (
                self.obs[k * obs_dim..(k + 1) * obs_dim].to_vec().into(),
                self.next[k * obs_dim..(k + 1) * obs_dim].to_vec().into(),
            ),
        };
        Transition {
            obs,
            action: self.actions[k * act_dim..(k + 1) * act_dim].to_vec(),
            reward: self.rewards[k],
            next_obs,
            terminated: self.term[k],
            truncated: self.trunc[k],
            state_desc: self.feats[k * desc_dim..(k + 1) * desc_dim].to_vec(),
        }
    }
}

/// Results of evaluating a population once.
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    pub fitness: Vec<f64>,
    pub descriptors: Vec<Vec<f32>>,
    pub env_steps: u64,
    pub transitions: Vec<Transition>,
    /// The env (population index) of each transition.
    pub transition_envs: Vec<usize>,
    /// Seconds in policy inference, and in step round trips (physics +
    /// transport), on the share that took longest.
    pub inference_s: f64,
    pub step_s: f64,
    /// The reset seeds and the actions sent, `[steps][n * act_dim]` (kept
    /// with `keep_actions`, for the benchmark's in-process replay).
    pub seeds: Vec<u64>,
    pub actions: Vec<Vec<f32>>,
}

/// A run's evaluations on its fleet of env servers. `evaluate` runs one
/// episode per policy from its reset seed, the batch split across the
/// usable servers by their throughput, a failed share rerun on the others,
/// and returns fitness, descriptors and env steps (and the transitions
/// when `keep_transitions`) in population order, the same however the
/// batch was split. `explore` does the same for stochastic actors.
pub struct Evaluator {
    fleet: Fleet,
    pub spec: TaskSpec,
    episode_len: u32,
    seed: u64,
    pub keep_transitions: bool,
    pub keep_actions: bool,
    /// Run whole episodes on the servers (one request per share) instead of
    /// one request per step.
    pub server_rollouts: bool,
    /// Step-by-step shares in flight per server (at least 1; server-side
    /// rollouts use one).
    pub lanes: usize,
}

/// One server's share of a batch, evaluated.
struct Share {
    /// Population indices, ascending.
    indices: Vec<usize>,
    fitness: Vec<f64>,
    descriptors: Vec<f32>,
    env_steps: u64,
    /// (step, local env, transition), step-major.
    transitions: Vec<(u32, usize, Transition)>,
    /// `[steps][len * act_dim]` (with `keep_actions`).
    actions: Vec<Vec<f32>>,
    inference_s: f64,
    step_s: f64,
    wall_s: f64,
}

/// What one share needs, borrowed from the evaluator.
struct Job<'a> {
    spec: &'a TaskSpec,
    layout: &'a PolicyLayout,
    episode_len: u32,
    seed: u64,
    keep_transitions: bool,
    keep_actions: bool,
    server_rollouts: bool,
    /// Exploring evaluations: each env's noise seed, and the std floor.
    noise: Option<(&'a [u64], f32)>,
}

impl Job<'_> {
    /// (obs_dim, act_dim, desc_dim) of the task.
    fn dims(&self) -> (usize, usize, usize) {
        (
            self.spec.observation_space.dim(),
            self.spec.action_space.dim(),
            self.spec.descriptor.dim as usize,
        )
    }
}

impl Evaluator {
    /// `episode_len`: the run's, or `None` for the task's default.
    pub fn new(fleet: Fleet, episode_len: Option<u32>, seed: u64) -> Self {
        let spec = fleet.spec().clone();
        Evaluator {
            episode_len: episode_len.unwrap_or(spec.default_episode_len),
            spec,
            fleet,
            seed,
            keep_transitions: false,
            keep_actions: false,
            server_rollouts: false,
            lanes: 1,
        }
    }

    /// Steps per episode: the run's, or the task's default.
    pub fn episode_len(&self) -> u32 {
        self.episode_len
    }

    pub fn fleet(&self) -> &Fleet {
        &self.fleet
    }

    /// Evaluates `params` (one policy per env), env `i` reset with `seeds[i]`.
    pub fn evaluate(
        &mut self,
        layout: &PolicyLayout,
        params: &[&[f32]],
        seeds: &[u64],
    ) -> Result<Evaluation, EvalError> {
        self.run(layout, params, seeds, None)
    }

    /// Runs stochastic actors (see [`crate::policy::stochastic`]) for one episode per
    /// env, step by step (server-side rollouts run deterministic policies
    /// only), keeping the transitions.
    pub fn explore(&mut self, e: &Exploration) -> Result<Evaluation, EvalError> {
        assert_eq!(
            e.actors.len(),
            e.noise_seeds.len(),
            "one noise seed per actor"
        );
        let keep = std::mem::replace(&mut self.keep_transitions, true);
        let ev = self.run(
            &PolicyLayout::Mlp(e.layout.clone()),
            e.actors,
            e.reset_seeds,
            Some((e.noise_seeds, e.min_std)),
        );
        self.keep_transitions = keep;
        ev
    }

    fn run(
        &mut self,
        layout: &PolicyLayout,
        params: &[&[f32]],
        seeds: &[u64],
        noise: Option<(&[u64], f32)>,
    ) -> Result<Evaluation, EvalError> {
        let act_dim = self.spec.action_space.dim();
        layout.fits(&self.spec).map_err(EvalError::Layout)?;
        assert_eq!(params.len(), seeds.len(), "one reset seed per policy");
        let n = params.len();
        let mut pending: Vec<usize> = (0..n).collect();
        let mut done: Vec<Share> = Vec::new();
        let mut reruns = 0u32;
        // Each failure benches a server; bound the retries all the same.
        let max_failures = 3 * self.fleet.members().len().max(1) as u32 + 3;
        while !pending.is_empty() {
            let members = self
                .fleet
                .wait_usable()
                .map_err(|e| EvalError::Fleet(format!("{e:#}")))?;
            let sizes = apportion(pending.len(), &self.fleet.weights(&members));
            let mut plan: Vec<(usize, Vec<usize>)> = Vec::new();
            let mut rest = pending.as_slice();
            for (&m, &k) in members.iter().zip(&sizes) {
                if k > 0 {
                    let (mine, more) = rest.split_at(k);
                    plan.push((m, mine.to_vec()));
                    rest = more;
                }
            }
            let job = Job {
                spec: &self.spec,
                layout,
                episode_len: self.episode_len,
                seed: self.seed,
                keep_transitions: self.keep_transitions,
                keep_actions: self.keep_actions,
                server_rollouts: self.server_rollouts,
                noise,
            };
            let fleet = &self.fleet;
            // Per server: its lanes' (indices, session, result).
            type Lane = (Vec<usize>, Option<(u64, usize)>, Result<Share, EvalError>);
            let runs: Vec<(usize, Vec<Lane>)> = std::thread::scope(|scope| {
                let handles: Vec<_> = plan
                    .into_iter()
                    .map(|(m, indices)| {
                        let member = fleet.member(m);
                        let job = &job;
                        // Env servers roll out MLPs only.
                        let rollouts = job.server_rollouts
                            && member.rollouts
                            && job.noise.is_none()
                            && job.layout.mlp().is_some();
                        let lanes = if rollouts {
                            1
                        } else {
                            self.lanes.clamp(1, indices.len())
                        };
                        let lanes: Vec<_> = split_evenly(&indices, lanes)
                            .into_iter()
                            .enumerate()
                            .map(|(lane, mine)| {
                                let mut session = member.sessions.get(lane).copied().flatten();
                                let client = &member.client;
                                scope.spawn(move || {
                                    let r = run_share(
                                        job,
                                        rollouts,
                                        client,
                                        &mut session,
                                        mine.clone(),
                                        params,
                                        seeds,
                                    );
                                    (mine, session, r)
                                })
                            })
                            .collect();
                        (m, lanes)
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|(m, lanes)| {
                        let lanes = lanes
                            .into_iter()
                            .map(|h| h.join().expect("a share's thread does not panic"))
                            .collect();
                        (m, lanes)
                    })
                    .collect()
            });
            // An error of our own (the policies) ends the evaluation: every
            // session opened for it is closed first.
            let own = |r: &Result<Share, EvalError>| {
                matches!(r, Err(EvalError::Policy(_) | EvalError::Layout(_)))
            };
            if let Some(k) = runs
                .iter()
                .flat_map(|(_, l)| l)
                .position(|(_, _, r)| own(r))
            {
                for (m, lanes) in &runs {
                    let client = &self.fleet.member(*m).client;
                    for (sid, _) in lanes.iter().filter_map(|(_, s, _)| s.as_ref()) {
                        let _ = client.close(*sid);
                    }
                }
                self.close();
                let Some((_, _, Err(e))) = runs.into_iter().flat_map(|(_, l)| l).nth(k) else {
                    unreachable!("lane {k} holds the error found above")
                };
                return Err(e);
            }
            pending.clear();
            for (m, lanes) in runs {
                let id = self.fleet.member(m).id.clone();
                let indices: Vec<usize> = lanes.iter().flat_map(|(i, _, _)| i.clone()).collect();
                let sessions: Vec<_> = lanes.iter().map(|(_, s, _)| *s).collect();
                let mut shares = Vec::new();
                let mut failed = None;
                for (_, _, result) in lanes {
                    match result {
                        Ok(share) => shares.push(share),
                        Err(e) => failed = failed.or(Some(e)),
                    }
                }
                match failed {
                    None => {
                        // Lanes this share did not use (a smaller share) close their sessions.
                        let member = self.fleet.member(m);
                        for (sid, _) in member.sessions.iter().skip(sessions.len()).flatten() {
                            let _ = member.client.close(*sid);
                        }
                        self.fleet.set_sessions(m, sessions);
                        let steps = shares.iter().map(|s| s.env_steps).sum();
                        let wall = shares.iter().map(|s| s.wall_s).fold(0.0, f64::max);
                        self.fleet.report_ok(m, indices.len(), steps, wall);
                        done.extend(shares);
                    }
                    Some(EvalError::RolloutsUnsupported) => {
                        tracing::info!(server = %id, "env server runs no server-side rollouts; stepping its envs one request at a time");
                        self.fleet.no_rollouts(m);
                        pending.extend(indices);
                    }
                    // The whole share is discarded, its lanes that finished
                    // too; their sessions are closed (best effort: the
                    // server may be gone), the others forgotten.
                    Some(e) => {
                        let member = self.fleet.member(m);
                        for (sid, _) in sessions.iter().flatten() {
                            let _ = member.client.close(*sid);
                        }
                        self.fleet.set_sessions(m, Vec::new());
                        let pause = self.fleet.report_failure(m);
                        reruns += 1;
                        tracing::warn!(
                            server = %id,
                            "env server failed: {e}; rerunning its {} episodes on the servers left, and not using it for {pause:?}",
                            indices.len()
                        );
                        pending.extend(indices);
                        if reruns > max_failures {
                            return Err(EvalError::Fleet(format!(
                                "{reruns} shares failed in one evaluation; the last, on {id}: {e}"
                            )));
                        }
                    }
                }
            }
            pending.sort_unstable();
        }
        let mut ev = merge(done, n, self.spec.descriptor.dim as usize, act_dim);
        if self.keep_actions {
            ev.seeds = seeds.to_vec();
        }
        Ok(ev)
    }

    /// Closes the sessions (also done when the servers expire them).
    pub fn close(&mut self) {
        for m in 0..self.fleet.members().len() {
            let member = self.fleet.member(m);
            for (sid, _) in member.sessions.iter().flatten() {
                let _ = member.client.close(*sid);
            }
            self.fleet.set_sessions(m, Vec::new());
        }
    }
}

/// Env access for emitters whose agents act in the envs themselves
/// (PBT-ME, DCG-ME's actor): the loop hands its evaluator over, counting the steps.
pub trait Envs {
    /// Runs one stochastic episode per actor (see [`Evaluator::explore`]).
    fn explore(&mut self, e: &Exploration) -> Result<Evaluation, EvalError>;

    /// Runs one episode per policy from its reset seed and keeps the
    /// transitions (see [`Evaluator::evaluate`]): episodes an emitter
    /// learns from, whose policies never enter the archive.
    fn rollouts(
        &mut self,
        _layout: &PolicyLayout,
        _params: &[&[f32]],
        _reset_seeds: &[u64],
    ) -> Result<Evaluation, EvalError> {
        Err(EvalError::Fleet(
            "this caller offers the emitter no envs to run its own policies in".into(),
        ))
    }
}

impl Envs for Evaluator {
    fn explore(&mut self, e: &Exploration) -> Result<Evaluation, EvalError> {
        Evaluator::explore(self, e)
    }

    fn rollouts(
        &mut self,
        layout: &PolicyLayout,
        params: &[&[f32]],
        reset_seeds: &[u64],
    ) -> Result<Evaluation, EvalError> {
        self.evaluate_policies(layout, params, reset_seeds, true)
    }
}

/// What the generation loop evaluates its offspring with: the
/// [`Evaluator`] on env servers, or in a test a stand-in in process.
pub trait Evaluate: Envs {
    /// One episode per policy from its reset seed (see
    /// [`Evaluator::evaluate`]); the transitions are kept when asked.
    fn evaluate_policies(
        &mut self,
        layout: &PolicyLayout,
        params: &[&[f32]],
        reset_seeds: &[u64],
        keep_transitions: bool,
    ) -> Result<Evaluation, EvalError>;
}

impl Evaluate for Evaluator {
    fn evaluate_policies(
        &mut self,
        layout: &PolicyLayout,
        params: &[&[f32]],
        reset_seeds: &[u64],
        keep_transitions: bool,
    ) -> Result<Evaluation, EvalError> {
        self.keep_transitions = keep_transitions;
        self.evaluate(layout, params, reset_seeds)
    }
}

/// No envs: for callers of `tell` whose emitters never explore.
pub struct NoEnvs;

impl Envs for NoEnvs {
    fn explore(&mut self, _: &Exploration) -> Result<Evaluation, EvalError> {
        Err(EvalError::Fleet(
            "this caller offers the emitter no envs to explore in".into(),
        ))
    }
}

impl Drop for Evaluator {
    fn drop(&mut self) {
        self.close();
    }
}

/// `indices` cut into `parts` contiguous runs of sizes differing by at most one.
fn split_evenly(indices: &[usize], parts: usize) -> Vec<Vec<usize>> {
    let mut rest = indices;
    apportion(indices.len(), &vec![1.0; parts])
        .into_iter()
        .map(|k| {
            let (mine, more) = rest.split_at(k);
            rest = more;
            mine.to_vec()
        })
        .collect()
}

/// Evaluates one share on one server; the error of a failed share carries
/// nothing of it (the caller reruns it elsewhere).
fn run_share(
    job: &Job,
    rollouts: bool,
    client: &EnvClient,
    session: &mut Option<(u64, usize)>,
    indices: Vec<usize>,
    params: &[&[f32]],
    seeds: &[u64],
) -> Result<Share, EvalError> {
    let start = Instant::now();
    let params: Vec<&[f32]> = indices.iter().map(|&i| params[i]).collect();
    let seeds: Vec<u64> = indices.iter().map(|&i| seeds[i]).collect();
    let mut share = if rollouts {
        rollout_share(job, client, &params, &seeds).map_err(|e| match e {
            EvalError::Net(NetError::Codec(CodecError::Remote(r)))
                if r.code == ErrorCode::Unsupported =>
            {
                EvalError::RolloutsUnsupported
            }
            other => other,
        })?
    } else {
        let acting = match job.noise {
            None => Acting::Greedy(Population::new(job.layout, &params)?),
            Some((noise, min_std)) => {
                let noise: Vec<u64> = indices.iter().map(|&i| noise[i]).collect();
                let Some(layout) = job.layout.mlp() else {
                    return Err(EvalError::Layout(format!(
                        "exploring actors are MLPs; {} is not",
                        job.layout.describe()
                    )));
                };
                Acting::Exploring(ExploringPopulation::new(layout, &params, &noise, min_std)?)
            }
        };
        step_share(job, client, session, acting, &seeds)?
    };
    share.indices = indices;
    share.wall_s = start.elapsed().as_secs_f64();
    Ok(share)
}

/// A reply with a non-finite descriptor value is a bad reply: stored, it
/// would put the episode into an arbitrary cell.
fn check_finite(spec: &TaskSpec, values: &[f32], what: &str) -> Result<(), EvalError> {
    let d = (spec.descriptor.dim as usize).max(1);
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(k) => Err(EvalError::Reply(format!(
            "{what} give descriptor {:?} of env {} as {}; descriptors must be finite",
            spec.descriptor.names.get(k % d).map_or("?", |s| s.as_str()),
            k / d,
            values[k]
        ))),
    }
}

fn bad(e: ccqd_schemas::ArrayError) -> EvalError {
    EvalError::Reply(e.to_string())
}

/// A session of `n` envs on `client`, reopened when the share's size changes.
fn session_for(
    job: &Job,
    client: &EnvClient,
    session: &mut Option<(u64, usize)>,
    n: usize,
) -> Result<u64, EvalError> {
    if let Some((id, size)) = *session {
        if size == n {
            return Ok(id);
        }
        let _ = client.close(id);
        *session = None;
    }
    let opened = client.open(&OpenRequest {
        protocol_version: PROTOCOL_VERSION,
        task: job.spec.name.clone(),
        num_envs: n as u32,
        seed: job.seed,
        episode_len: Some(job.episode_len),
        autoreset: AutoresetMode::Disabled,
    })?;
    *session = Some((opened.session_id, n));
    Ok(opened.session_id)
}

/// How a share's envs choose actions.
enum Acting {
    /// The policies themselves (what fitness is measured with).
    Greedy(Population),
    /// Stochastic actors collecting experience.
    Exploring(ExploringPopulation),
}

impl Acting {
    fn len(&self) -> usize {
        match self {
            Acting::Greedy(p) => p.len(),
            Acting::Exploring(p) => p.len(),
        }
    }

    fn act(&mut self, obs: &[f32], active: &[bool]) -> Result<Vec<f32>, PolicyError> {
        match self {
            Acting::Greedy(p) => p.act(obs, Some(active)),
            Acting::Exploring(p) => p.act(obs, active),
        }
    }
}

/// The actions of one step as the task takes them: f32 values, or for a
/// discrete task the policies' f32 action indices as i64.
fn action_array(spec: &TaskSpec, n: usize, act_dim: usize, actions: &[f32]) -> Array {
    let shape = vec![n as u64, act_dim as u64];
    match spec.action_space.dtype {
        DType::I64 => Array::from_i64(shape, &action_indices(actions)),
        _ => Array::from_f32(shape, actions),
    }
}

/// Step by step: reset, then one step request per env step until every env is done.
fn step_share(
    job: &Job,
    client: &EnvClient,
    session: &mut Option<(u64, usize)>,
    mut population: Acting,
    seeds: &[u64],
) -> Result<Share, EvalError> {
    let (obs_dim, act_dim, desc_dim) = job.dims();
    let n = population.len();
    let sid = session_for(job, client, session, n)?;
    let reset = client.reset(sid, Some(seeds.to_vec()))?;
    let mut obs = reset.observations.to_f32_with_u8().map_err(bad)?;
    if obs.len() != n * obs_dim {
        return Err(EvalError::Reply(format!(
            "reset returned {} values for {n} x {obs_dim}",
            obs.len()
        )));
    }
    // Image tasks keep their observations packed, each packed once: a
    // step's next observation is the following step's observation.
    let pack_frames = job.keep_transitions && job.spec.observation_space.dtype == DType::U8;
    let pack = |values: &[f32]| -> Result<Vec<PackedFrames>, EvalError> {
        match pack_frames {
            true => values
                .chunks(obs_dim.max(1))
                .map(|o| PackedFrames::pack(o).map_err(|e| EvalError::Reply(e.to_string())))
                .collect(),
            false => Ok(Vec::new()),
        }
    };
    let mut packed = pack(&obs)?;
    let mut episodes = Episodes::new(n, desc_dim, job.spec.descriptor.kind);
    let (mut transitions, mut all_actions) = (Vec::new(), Vec::new());
    let (mut inference_s, mut step_s) = (0.0, 0.0);
    for t in 0..job.episode_len {
        let clock = Instant::now();
        let active: Vec<bool> = episodes.done().iter().map(|d| !d).collect();
        let actions = population.act(&obs, &active)?;
        inference_s += clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        let r = client.step(sid, action_array(job.spec, n, act_dim, &actions))?;
        step_s += clock.elapsed().as_secs_f64();
        let next = r.observations.to_f32_with_u8().map_err(bad)?;
        let rewards = r.rewards.to_f64().map_err(bad)?;
        let (term, trunc, act) = (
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
            || act.len() != n
        {
            return Err(EvalError::Reply(
                "step reply arrays do not match the session's shape".into(),
            ));
        }
        check_finite(job.spec, &feats, "its step reply's features")?;
        let packed_next = pack(&next)?;
        let columns = Columns {
            frames: pack_frames.then_some((packed.as_slice(), packed_next.as_slice())),
            obs: &obs,
            actions: &actions,
            rewards: &rewards,
            next: &next,
            term: &term,
            trunc: &trunc,
            feats: &feats,
        };
        for i in 0..n {
            let f = &feats[i * desc_dim..(i + 1) * desc_dim];
            if episodes.record(i, act[i], rewards[i], f, term[i], trunc[i]) && job.keep_transitions
            {
                transitions.push((t, i, columns.row(i, job.dims())));
            }
        }
        if job.keep_actions {
            all_actions.push(actions);
        }
        obs = next;
        packed = packed_next;
        if episodes.all_done() {
            break;
        }
    }
    let env_steps = episodes.env_steps();
    let (fitness, descriptors, _) = episodes.finish();
    Ok(Share {
        indices: Vec::new(),
        fitness,
        descriptors,
        env_steps,
        transitions,
        actions: all_actions,
        inference_s,
        step_s,
        wall_s: 0.0,
    })
}

/// One server-side rollout for the whole share.
fn rollout_share(
    job: &Job,
    client: &EnvClient,
    params: &[&[f32]],
    seeds: &[u64],
) -> Result<Share, EvalError> {
    let (obs_dim, act_dim, desc_dim) = job.dims();
    let n = params.len();
    let p = job.layout.num_params();
    let flat: Vec<f32> = params.iter().flat_map(|x| x.iter().copied()).collect();
    let clock = Instant::now();
    let r = client.rollout(&RolloutRequest {
        protocol_version: PROTOCOL_VERSION,
        task: job.spec.name.clone(),
        layout: job.layout.mlp_sizes(),
        params: Array::from_f32(vec![n as u64, p as u64], &flat),
        seeds: seeds.to_vec(),
        episode_len: Some(job.episode_len),
        transitions: job.keep_transitions,
    })?;
    let step_s = clock.elapsed().as_secs_f64();
    let fitness = r.fitness.to_f64().map_err(bad)?;
    let descriptors = r.descriptors.to_f32().map_err(bad)?;
    let valid = r.env_steps.to_i32().map_err(bad)?;
    if fitness.len() != n || descriptors.len() != n * desc_dim || valid.len() != n {
        return Err(EvalError::Reply(
            "rollout reply arrays do not match the request's shape".into(),
        ));
    }
    check_finite(job.spec, &descriptors, "its rollout reply's descriptors")?;
    if valid.iter().any(|&v| v < 0 || v as u32 > job.episode_len) {
        return Err(EvalError::Reply(
            "rollout reply has impossible step counts".into(),
        ));
    }
    let mut transitions = Vec::new();
    if job.keep_transitions {
        let t = r.transitions.ok_or_else(|| {
            EvalError::Reply("rollout reply lacks the transitions asked for".into())
        })?;
        let (step, env) = (t.step.to_i32().map_err(bad)?, t.env.to_i32().map_err(bad)?);
        let obs = t.observations.to_f32().map_err(bad)?;
        let actions = t.actions.to_f32().map_err(bad)?;
        let rewards = t.rewards.to_f64().map_err(bad)?;
        let next = t.next_observations.to_f32().map_err(bad)?;
        let (term, trunc) = (
            t.terminated.to_bool().map_err(bad)?,
            t.truncated.to_bool().map_err(bad)?,
        );
        let m = step.len();
        // A server from before state descriptors sends none: every
        // transition then has an empty one (only QD-PG and OMG-MEGA need them).
        let (feats, width) = match &t.features {
            Some(f) => (f.to_f32().map_err(bad)?, desc_dim),
            None => (Vec::new(), 0),
        };
        let total: i64 = valid.iter().map(|&v| v as i64).sum();
        if env.len() != m
            || m as i64 != total
            || obs.len() != m * obs_dim
            || actions.len() != m * act_dim
            || rewards.len() != m
            || next.len() != m * obs_dim
            || term.len() != m
            || trunc.len() != m
            || feats.len() != m * width
            || env.iter().any(|&e| e < 0 || e as usize >= n)
            || step.iter().any(|&s| s < 0)
        {
            return Err(EvalError::Reply(
                "rollout transitions do not match the request's shape".into(),
            ));
        }
        let columns = Columns {
            frames: None,
            obs: &obs,
            actions: &actions,
            rewards: &rewards,
            next: &next,
            term: &term,
            trunc: &trunc,
            feats: &feats,
        };
        check_finite(job.spec, &feats, "its rollout transitions' features")?;
        for k in 0..m {
            let dims = (obs_dim, act_dim, width);
            transitions.push((step[k] as u32, env[k] as usize, columns.row(k, dims)));
        }
    }
    Ok(Share {
        indices: Vec::new(),
        fitness,
        descriptors,
        env_steps: valid.iter().map(|&v| v as u64).sum(),
        transitions,
        actions: Vec::new(),
        inference_s: 0.0,
        step_s,
        wall_s: 0.0,
    })
}

/// Puts the shares back in population order: per-env results by index,
/// transitions step-major with envs ascending (a single server's order).
fn merge(shares: Vec<Share>, n: usize, desc_dim: usize, act_dim: usize) -> Evaluation {
    let mut ev = Evaluation {
        fitness: vec![0.0; n],
        descriptors: vec![vec![0.0; desc_dim]; n],
        ..Default::default()
    };
    let steps = shares.iter().map(|s| s.actions.len()).max().unwrap_or(0);
    ev.actions = vec![vec![0.0; n * act_dim]; steps];
    let mut transitions: Vec<(u32, usize, Transition)> = Vec::new();
    let single = shares.len() == 1;
    for s in shares {
        ev.env_steps += s.env_steps;
        if s.inference_s + s.step_s > ev.inference_s + ev.step_s {
            ev.inference_s = s.inference_s;
            ev.step_s = s.step_s;
        }
        for (local, &g) in s.indices.iter().enumerate() {
            ev.fitness[g] = s.fitness[local];
            ev.descriptors[g]
                .copy_from_slice(&s.descriptors[local * desc_dim..(local + 1) * desc_dim]);
        }
        for (t, a) in s.actions.iter().enumerate() {
            for (local, &g) in s.indices.iter().enumerate() {
                ev.actions[t][g * act_dim..(g + 1) * act_dim]
                    .copy_from_slice(&a[local * act_dim..(local + 1) * act_dim]);
            }
        }
        transitions.extend(
            s.transitions
                .into_iter()
                .map(|(t, local, tr)| (t, s.indices[local], tr)),
        );
    }
    if !single {
        transitions.sort_by_key(|(t, g, _)| (*t, *g));
    }
    (ev.transition_envs, ev.transitions) =
        transitions.into_iter().map(|(_, g, tr)| (g, tr)).unzip();
    ev
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A transition whose reward tells which (step, env) it was.
    fn tr(step: u32, env: usize) -> Transition {
        Transition {
            obs: vec![env as f32].into(),
            action: vec![0.0],
            reward: (step * 100) as f64 + env as f64,
            next_obs: vec![env as f32].into(),
            terminated: false,
            truncated: false,
            state_desc: vec![],
        }
    }

    /// A share of envs `indices` (population indices) that ran `steps`
    /// steps each; fitness and descriptor are the population index.
    fn share(indices: &[usize], steps: u32) -> Share {
        let n = indices.len();
        Share {
            indices: indices.to_vec(),
            fitness: indices.iter().map(|&g| g as f64).collect(),
            descriptors: indices.iter().map(|&g| g as f32 / 10.0).collect(),
            env_steps: steps as u64 * n as u64,
            transitions: (0..steps)
                .flat_map(|t| (0..n).map(move |l| (t, l, tr(t, indices[l]))))
                .collect(),
            actions: (0..steps)
                .map(|_| indices.iter().map(|&g| g as f32).collect())
                .collect(),
            inference_s: n as f64,
            step_s: 0.0,
            wall_s: 0.0,
        }
    }

    /// Shares merged back give what one server running the whole batch
    /// gives: per-env results by population index, transitions step-major
    /// with envs ascending.
    #[test]
    fn shares_merge_into_a_single_servers_order() {
        let whole = merge(vec![share(&[0, 1, 2, 3, 4], 3)], 5, 1, 1);
        let split = merge(vec![share(&[3, 4], 3), share(&[0, 1, 2], 3)], 5, 1, 1);
        assert_eq!(split.fitness, vec![0.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(split.fitness, whole.fitness);
        assert_eq!(split.descriptors, whole.descriptors);
        assert_eq!(split.transitions, whole.transitions);
        assert_eq!(split.transition_envs, whole.transition_envs);
        assert_eq!(split.transition_envs[..5], [0, 1, 2, 3, 4]);
        assert_eq!(split.actions, whole.actions);
        assert_eq!(split.env_steps, 15);
        // The slowest share's times are the evaluation's.
        assert_eq!(split.inference_s, 3.0);
    }

    #[test]
    fn a_batch_splits_into_contiguous_runs_differing_by_at_most_one() {
        let parts = split_evenly(&[5, 6, 7, 8, 9, 10, 11], 3);
        assert_eq!(parts.concat(), vec![5, 6, 7, 8, 9, 10, 11]);
        let sizes: Vec<usize> = parts.iter().map(|p| p.len()).collect();
        assert_eq!(sizes.iter().sum::<usize>(), 7);
        assert!(sizes.iter().max().unwrap() - sizes.iter().min().unwrap() <= 1);
    }

    /// A non-finite descriptor is a bad reply naming the env and the
    /// descriptor dimension.
    #[test]
    fn a_non_finite_descriptor_is_a_bad_reply() {
        let spec = ccqd_schemas::golden::task_spec();
        let d = spec.descriptor.dim as usize;
        let mut values = vec![0.5; 3 * d];
        assert!(check_finite(&spec, &values, "the rollout's episodes").is_ok());
        values[d] = f32::NAN;
        let e = check_finite(&spec, &values, "the rollout's episodes")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&spec.descriptor.names[0]) && e.contains("of env 1") && e.contains("NaN"),
            "{e}"
        );
    }

    /// A step reply's columns become transitions row by row.
    #[test]
    fn columns_become_transitions() {
        let cols = Columns {
            frames: None,
            obs: &[1.0, 2.0, 3.0, 4.0],
            actions: &[0.5, -0.5],
            rewards: &[1.5, 2.5],
            next: &[5.0, 6.0, 7.0, 8.0],
            term: &[false, true],
            trunc: &[true, false],
            feats: &[0.1, 0.2],
        };
        let t = cols.row(1, (2, 1, 1));
        assert_eq!(t.obs.values(), Some(&[3.0, 4.0][..]));
        assert_eq!(t.next_obs.values(), Some(&[7.0, 8.0][..]));
        assert_eq!((t.action, t.reward), (vec![-0.5], 2.5));
        assert_eq!((t.terminated, t.truncated), (true, false));
        assert_eq!(t.state_desc, vec![0.2]);
    }
}
