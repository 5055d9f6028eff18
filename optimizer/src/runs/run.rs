//! A whole run: find or start an env server, build the archive, loop
//! generations until the budget is spent, write metrics and checkpoints,
//! and export the final archive.

use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

use ccqd_schemas::messages::env::TaskSpec;
use ccqd_schemas::wire::array::DType;
use ccqd_schemas::wire::net;

use crate::algos::{emitter_for, EmitterState, TaskFacts};
use crate::eval::envproc::{EnvProcError, EnvServerProcess};
use crate::eval::evaluator::Evaluator;
use crate::eval::fleet::{Fleet, FleetOptions};
use crate::qd::archive::{Archive, Tessellation};
use crate::qd::cvt::{cache_dir, cached_kmeans_unit, rescale, CvtSpec};
use crate::qd::emitter::EmitterError;
use crate::qd::mapelites::MapElites;
use crate::qd::metrics::{qd_score_auc, Metrics};
use crate::qd::seeds::seed_for;
use crate::runs::config::{ArchiveKind, RunConfig, RESUMABLE_FIELDS};
use crate::runs::rundir::{archive_elites, ArchiveFile, RunDir};
use crate::runs::rundir::{RunState, CHECKPOINT_FORMAT};
use crate::runs::serve::{run_id_for, PolicyLimits, PolicyServer, PolicyService, Snapshot};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Where the envs come from.
#[derive(Clone, Debug, Default)]
pub struct EnvSource {
    /// zenoh endpoints of remote env servers (or routers); empty (and no
    /// zenoh config): start one locally.
    pub endpoints: Vec<String>,
    /// A zenoh config file for the client session.
    pub zenoh_config: Option<std::path::PathBuf>,
    /// Which servers to use, timeouts, how long to wait for a server.
    pub fleet: FleetOptions,
    /// Run whole episodes on the servers (one request per share per
    /// generation) instead of one request per step: for slow links.
    pub server_rollouts: bool,
    /// Step two half-batches per server, so that actions for one are
    /// inferred while the server steps the other: for servers on other
    /// hosts. The results are those of lock-step.
    pub pipeline: bool,
}

/// Serving the archive while the run goes on (`ccqd run --serve`).
#[derive(Clone, Debug, Default)]
pub struct ServeOptions {
    /// zenoh endpoints the policy service listens on.
    pub listen: Vec<String>,
    pub zenoh_config: Option<std::path::PathBuf>,
    /// Default: the run directory's name.
    pub run_id: Option<String>,
}

/// What a finished run reports.
#[derive(Clone, Debug)]
pub struct Summary {
    pub last: Metrics,
    pub qd_score_auc: f64,
    pub generations: u64,
    /// Steps per episode, and whether the run set them (else the task's default).
    pub episode_len: u32,
    pub episode_len_set: bool,
    /// The task's per-step reward offset (the QD-score offset is it times
    /// `episode_len`).
    pub reward_offset: f64,
}

impl Summary {
    pub fn qd_offset(&self) -> f64 {
        self.reward_offset * self.episode_len as f64
    }
}

/// Finds the env servers serving `task` (starting one locally when
/// `source` names none) and waits until one is usable.
pub fn connect(source: &EnvSource, task: &str) -> anyhow::Result<Fleet> {
    let mut options = source.fleet.clone();
    let (children, endpoints) = if source.endpoints.is_empty() && source.zenoh_config.is_none() {
        let id = format!("ccqd-local-{}", std::process::id());
        let child = EnvServerProcess::start(&id, &["--tasks", task]).map_err(|e| match e {
            EnvProcError::Exited { .. } => no_local_task(task, e),
            e => e.into(),
        })?;
        let ep = vec![child.endpoint()];
        options.only = vec![id];
        (vec![child], ep)
    } else {
        (Vec::new(), source.endpoints.clone())
    };
    let session = net::NetConfig {
        mode: None,
        config_file: source.zenoh_config.clone(),
        listen: if source.zenoh_config.is_some() {
            Vec::new()
        } else {
            vec!["tcp/127.0.0.1:0".into()]
        },
        connect: endpoints.clone(),
    }
    .open()?;
    Fleet::open(session, task, options, children).map_err(|e| {
        e.context(format!(
            "looking for env servers serving {task} at {endpoints:?}"
        ))
    })
}

/// The error of a run whose task the local env server does not have.
fn no_local_task(task: &str, e: EnvProcError) -> anyhow::Error {
    match crate::eval::envproc::builtin_tasks() {
        Ok(tasks) if !tasks.iter().any(|t| t == task) => anyhow::anyhow!(
            "no env server serves task {task:?}: with no --env-server the run starts a local ccqd-envserver, whose built-in tasks are {}. For a task served elsewhere (your own simulator), point the run at its server: --env-server tcp/HOST:PORT (or --zenoh-config FILE)",
            tasks.join(", ")
        ),
        _ => anyhow::Error::new(e).context(format!("starting a local env server for {task}")),
    }
}

/// The evaluator of a run: the fleet, and step-by-step or server-side rollouts.
pub fn evaluator(source: &EnvSource, config: &RunConfig) -> anyhow::Result<Evaluator> {
    let fleet = connect(source, &config.task)?;
    // Before any session: a task no policy of this config can drive.
    let layout = config
        .policy
        .layout_for(fleet.spec())
        .map_err(anyhow::Error::msg)?;
    if source.server_rollouts && layout.conv().is_some() {
        tracing::warn!("env servers roll out MLP policies only: this run's conv policies step their envs one request at a time");
    }
    let mut evaluator = Evaluator::new(fleet, config.episode_len, config.seed);
    evaluator.server_rollouts = source.server_rollouts;
    if source.pipeline {
        evaluator.lanes = 2;
        tracing::info!("pipelined steps: two half-batches in flight per env server");
    }
    Ok(evaluator)
}

/// The archive's tessellation for `config` on a task with these descriptor bounds.
pub fn tessellation(config: &RunConfig, low: &[f64], high: &[f64]) -> Tessellation {
    let dim = low.len();
    match config.archive.kind {
        // A DNS population is measured on the CVT of as many cells.
        ArchiveKind::Cvt | ArchiveKind::Dns => {
            let spec = CvtSpec {
                k: config.archive.cells,
                dim,
                samples: config.archive.cvt_samples,
                seed: config.archive.cvt_seed,
            };
            Tessellation::Cvt {
                centroids: rescale(&cached_kmeans_unit(spec, &cache_dir()), low, high),
            }
        }
        ArchiveKind::Grid => Tessellation::Grid {
            cells: vec![config.archive.grid_bins; dim],
            low: low.iter().map(|&v| v as f32).collect(),
            high: high.iter().map(|&v| v as f32).collect(),
        },
    }
}

/// The first state of a run.
pub fn initial_state(config: &RunConfig, spec: &TaskSpec) -> Result<RunState, EmitterError> {
    let layout = config
        .policy
        .layout_for(spec)
        .map_err(EmitterError::Layout)?;
    let tessellation = tessellation(config, &spec.descriptor.low, &spec.descriptor.high);
    let archive = match config.archive.kind {
        ArchiveKind::Cvt | ArchiveKind::Grid => Archive::new(tessellation),
        ArchiveKind::Dns => Archive::dominated(tessellation, config.archive.dns_k)?,
    };
    // The emitter's initial state (critics, greedy actor) has a stream of
    // its own, apart from the generations' streams.
    let mut rng = ChaCha8Rng::seed_from_u64(seed_for(config.seed, u64::MAX));
    let emitter = emitter_for(
        config.algo,
        &config.algo_configs(),
        &layout,
        &TaskFacts::of(spec),
    )?
    .init_state(&mut rng);
    Ok(RunState {
        format_version: CHECKPOINT_FORMAT,
        generation: 0,
        env_steps: 0,
        wall_s: 0.0,
        layout,
        archive,
        rows: Vec::new(),
        emitter,
        config: Some(config.to_toml()),
    })
}

/// The generation loop of a run of `config` on `spec`'s task from
/// `state`, which records the config it is advanced with.
pub fn generation_loop(
    config: &RunConfig,
    spec: &TaskSpec,
    mut state: RunState,
    qd_offset: f64,
) -> Result<MapElites<EmitterState>, EmitterError> {
    let emitter = emitter_for(
        config.algo,
        &config.algo_configs(),
        &state.layout,
        &TaskFacts::of(spec),
    )?;
    state.config = Some(config.to_toml());
    Ok(MapElites::new(
        config.loop_config(),
        state,
        qd_offset,
        emitter,
    ))
}

/// Refuses to resume `state` under a config that changes more than
/// [`RESUMABLE_FIELDS`] since the state was made: the rest (networks,
/// counts, seeds) is baked into the checkpoint, and an edited
/// `config.toml` would otherwise be ignored in part or fail generations
/// later. A checkpoint from before configs were recorded is checked for
/// its policies' layout only.
fn check_resumable(
    dir: &RunDir,
    state: &RunState,
    config: &RunConfig,
    spec: &TaskSpec,
) -> anyhow::Result<()> {
    // The recorded config is read leniently: one written by a version
    // whose settings have since changed no longer parses, and then, as
    // for a checkpoint from before configs were recorded, the policies'
    // layout is what can still be checked.
    let recorded = match state.config.as_deref().map(toml::from_str::<RunConfig>) {
        Some(Ok(c)) => Some(c),
        Some(Err(e)) => {
            tracing::warn!(
                "the checkpoint's config no longer reads ({e}); checking the policies' layout only"
            );
            None
        }
        None => None,
    };
    let Some(recorded) = recorded else {
        let layout = config.policy.layout_for(spec).map_err(anyhow::Error::msg)?;
        anyhow::ensure!(
            layout == state.layout,
            "{}'s [policy] makes {} policies, the checkpoint's are {}: a resume continues the \
             run the checkpoint holds; undo the edit, or start a new run (`ccqd run ... \
             --overwrite`)",
            dir.path.join("config.toml").display(),
            layout.describe(),
            state.layout.describe()
        );
        return Ok(());
    };
    let changes = recorded.differences(config);
    let (allowed, refused): (Vec<_>, Vec<_>) = changes
        .iter()
        .partition(|c| RESUMABLE_FIELDS.contains(&c.field.as_str()));
    if !refused.is_empty() {
        let list: Vec<String> = refused.iter().map(|c| c.to_string()).collect();
        anyhow::bail!(
            "{} changes the run since its checkpoint (checkpoint -> now: {}): a resume continues \
             the run the checkpoint holds, so only {} and {} may change; undo the edit, or start \
             a new run (`ccqd run ... --overwrite` starts this directory over)",
            dir.path.join("config.toml").display(),
            list.join("; "),
            RESUMABLE_FIELDS[..RESUMABLE_FIELDS.len() - 1].join(", "),
            RESUMABLE_FIELDS[RESUMABLE_FIELDS.len() - 1]
        );
    }
    if allowed.iter().any(|c| c.field == "device") {
        tracing::warn!(
            "resuming on another device than the checkpoint's: the run goes on, but does not \
             match an uninterrupted run to the digit"
        );
    }
    Ok(())
}

/// Runs (or, with `resume`, continues) the run in `dir` to its budget.
pub fn run(
    dir: &RunDir,
    config: &RunConfig,
    source: &EnvSource,
    resume: bool,
    serve: Option<&ServeOptions>,
) -> anyhow::Result<Summary> {
    let mut evaluator = evaluator(source, config)?;
    let spec = evaluator.spec.clone();
    let episode_len = evaluator.episode_len();
    let space = &spec.action_space;
    if space.dtype == DType::F32 && space.low.iter().chain(&space.high).any(|v| v.abs() > 1.0) {
        tracing::warn!(
            task = %spec.name,
            "the policies act in [-1, 1] (tanh) and servers clip, never rescale: the part of the task's action space beyond [-1, 1] ({:?} .. {:?}) is never used; rescale actions in the simulator",
            space.low,
            space.high
        );
    }
    let qd_offset = spec.reward_offset * episode_len as f64;
    tracing::info!(
        episode_len,
        from = if config.episode_len.is_some() {
            "the run's config"
        } else {
            "the task's default"
        },
        qd_offset,
        "episode length"
    );
    // The directory records the length used, so that a resume keeps it
    // even if the server's default changes.
    let episode_len_set = config.episode_len.is_some();
    let config = &RunConfig {
        episode_len: Some(episode_len),
        ..config.clone()
    };
    let state = match (resume, dir.load_checkpoint()?) {
        (true, Some(state)) => {
            check_resumable(dir, &state, config, &spec)?;
            tracing::info!(
                generation = state.generation,
                env_steps = state.env_steps,
                "resuming"
            );
            state
        }
        (true, None) => {
            tracing::info!("no checkpoint yet; starting from the beginning");
            initial_state(config, &spec)?
        }
        (false, _) => initial_state(config, &spec)?,
    };
    // Only once a resume is known to go on: a refused one leaves the
    // directory as it was.
    if !episode_len_set {
        dir.write_config(config)?;
    }
    // The files start from the state's rows: empty for a new run, and on
    // resume without rows written after the last checkpoint.
    dir.write_metrics(&state.rows)?;
    let mut algo = generation_loop(config, &spec, state, qd_offset)?;
    let policy_server = match serve {
        Some(opts) => {
            let id = opts.run_id.clone().unwrap_or_else(|| run_id_for(&dir.path));
            let mut snapshot = Snapshot::empty(
                &id,
                &config.task,
                algo.state.layout.clone(),
                algo.state.archive.tessellation.num_cells(),
            );
            snapshot.update(&algo.state.archive, algo.state.generation);
            let net = net::NetConfig {
                mode: None,
                config_file: opts.zenoh_config.clone(),
                listen: opts.listen.clone(),
                connect: Vec::new(),
            };
            let server =
                PolicyServer::start(PolicyService::new(snapshot, PolicyLimits::default()), &net)?;
            tracing::info!(run_id = %id, listen = ?opts.listen, "serving the archive while running");
            Some(server)
        }
        None => None,
    };
    let progress = Progress::new(config.budget);
    while !algo.done() {
        let (row, timing, _) = algo.step(&mut evaluator)?;
        tracing::debug!(
            total_s = timing.total_s,
            ask_s = timing.ask_s,
            inference_s = timing.inference_s,
            step_s = timing.step_s,
            tell_s = timing.tell_s,
            "generation timing"
        );
        dir.append_metrics(&row)?;
        if let Some(s) = &policy_server {
            s.service()
                .update(&algo.state.archive, algo.state.generation);
        }
        if row.generation % config.checkpoint_every == 0 {
            dir.write_checkpoint(&algo.state)?;
        }
        progress.show(&row);
    }
    progress.finish();
    evaluator.fleet().log_summary();
    dir.write_checkpoint(&algo.state)?;
    dir.write_archive(&archive_file(&algo.state, &spec, episode_len))?;
    let last = algo
        .state
        .rows
        .last()
        .cloned()
        .ok_or_else(|| anyhow::anyhow!("the run did no generation"))?;
    Ok(Summary {
        qd_score_auc: qd_score_auc(&algo.state.rows, config.budget),
        generations: algo.state.generation,
        last,
        episode_len,
        episode_len_set,
        reward_offset: spec.reward_offset,
    })
}

/// CCQD's per-cell associations (MLP or conv policies), if the run is a CCQD run.
pub fn associations(state: &crate::algos::EmitterState) -> Option<&[Option<u32>]> {
    use crate::algos::EmitterState;
    match state {
        EmitterState::Ccqd(s) => Some(&s.assoc),
        EmitterState::CcqdConv(s) => Some(&s.assoc),
        _ => None,
    }
}

/// The exported archive of a run state, scored with episodes of `episode_len` steps.
pub fn archive_file(state: &RunState, spec: &TaskSpec, episode_len: u32) -> ArchiveFile {
    let competition = state.archive.competition;
    ArchiveFile {
        format_version: ArchiveFile::format_for(competition),
        competition,
        task: spec.name.clone(),
        descriptor_low: spec.descriptor.low.clone(),
        descriptor_high: spec.descriptor.high.clone(),
        descriptor_names: spec.descriptor.names.clone(),
        layout: state.layout.clone(),
        tessellation: state.archive.tessellation.clone(),
        qd_offset: spec.reward_offset * episode_len as f64,
        elites: archive_elites(&state.archive, associations(&state.emitter)),
        task_spec_hash: Some(spec.hash_hex()),
        episode_len: Some(episode_len),
    }
}

/// A progress bar on a terminal, plain log lines otherwise.
struct Progress {
    budget: u64,
    tty: bool,
    start: Instant,
}

impl Progress {
    fn new(budget: u64) -> Self {
        Progress {
            budget,
            tty: std::io::stderr().is_terminal(),
            start: Instant::now(),
        }
    }

    fn show(&self, r: &Metrics) {
        let frac = (r.env_steps as f64 / self.budget as f64).min(1.0);
        let elapsed = self.start.elapsed().as_secs_f64();
        let eta = if frac > 0.0 {
            elapsed * (1.0 - frac) / frac
        } else {
            0.0
        };
        if self.tty {
            let width = 30;
            let filled = (frac * width as f64) as usize;
            eprint!(
                "\r[{}{}] gen {:5} steps {:>10}/{} QD {:>12.1} cov {:5.1}% max {:8.1} ETA {:>5.0}s ",
                "#".repeat(filled),
                "-".repeat(width - filled),
                r.generation,
                r.env_steps,
                self.budget,
                r.qd_score,
                r.coverage,
                r.max_fitness,
                eta
            );
        } else {
            tracing::info!(
                generation = r.generation,
                env_steps = r.env_steps,
                qd_score = format!("{:.1}", r.qd_score),
                coverage = format!("{:.1}", r.coverage),
                max_fitness = format!("{:.1}", r.max_fitness),
                eta_s = format!("{eta:.0}"),
                "generation"
            );
        }
    }

    fn finish(&self) {
        if self.tty {
            eprintln!();
        }
    }
}

/// Prints a short account of a finished run.
pub fn describe(dir: &Path, s: &Summary) -> String {
    let m = &s.last;
    let from = if s.episode_len_set {
        "set by the run"
    } else {
        "the task's default; set another with --set episode_len=N"
    };
    format!(
        "run finished: {} generations, {} env steps in {:.0} s\n  episodes of {} steps ({from}); QD-score offset {} = reward offset {} x {} steps\n  QD-score {:.1} (sum of fitness + offset over the filled cells, each its fittest elite), coverage {:.1}% of cells, {} elites, max fitness {:.1}, mean fitness {:.1}, QD-score AUC {:.3e}\n  results in {}: metrics.csv / metrics.jsonl (per generation), archive.msgpack (final elites with parameters), checkpoint.msgpack (resume with `ccqd resume {}`)",
        s.generations, m.env_steps, m.wall_s, s.episode_len, s.qd_offset(), s.reward_offset, s.episode_len, m.qd_score, m.coverage, m.archive_size, m.max_fitness, m.mean_fitness, s.qd_score_auc, dir.display(), dir.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use ccqd_schemas::messages::env::BoxSpace;

    #[test]
    fn the_policy_is_chosen_by_the_tasks_spaces_and_misfits_are_refused_by_name() {
        let config = crate::runs::config::resolve("cpu", None, &[]).unwrap();
        let hopper = ccqd_schemas::golden::task_spec();
        let mlp = config.policy.layout_for(&hopper).unwrap();
        assert_eq!(mlp.mlp().unwrap().sizes, vec![11, 64, 64, 3]);
        let pong = TaskSpec {
            name: "pong".into(),
            observation_space: BoxSpace {
                shape: vec![4, 84, 84],
                low: vec![0.0; 4 * 84 * 84],
                high: vec![255.0; 4 * 84 * 84],
                dtype: DType::U8,
            },
            action_space: BoxSpace {
                shape: vec![1],
                low: vec![0.0],
                high: vec![5.0],
                dtype: DType::I64,
            },
            ..hopper.clone()
        };
        let conv = config.policy.layout_for(&pong).unwrap();
        let c = conv.conv().unwrap();
        assert_eq!(
            (c.input, c.outputs, c.hidden.clone()),
            ([4, 84, 84], 6, vec![256])
        );
        let images = TaskSpec {
            observation_space: pong.observation_space.clone(),
            ..hopper.clone()
        };
        let e = config.policy.layout_for(&images).unwrap_err();
        assert!(
            e.contains("discrete actions") && e.contains("f32 [3]"),
            "{e}"
        );
        let discrete_vectors = TaskSpec {
            action_space: pong.action_space.clone(),
            ..hopper
        };
        let e = config.policy.layout_for(&discrete_vectors).unwrap_err();
        assert!(
            e.contains("a mlp policy cannot drive") && e.contains("1 i64"),
            "{e}"
        );
        let mut old = config.policy.clone();
        old.conv = None;
        assert!(old
            .layout_for(&pong)
            .unwrap_err()
            .contains("no policy.conv"));
    }
}
