//! The env service without a transport: sessions, limits and expiry, and
//! one function from request bytes to reply bytes. Every failure becomes a
//! typed error reply; nothing a client sends can stop the service.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ccqd_schemas::messages::env::*;
use ccqd_schemas::messages::rollout::{RolloutReply, RolloutRequest};
use ccqd_schemas::wire::codec::{self, Reply};
use ccqd_schemas::wire::keys::EnvOp;
use ccqd_schemas::{ErrorCode, ErrorReply, PROTOCOL_VERSION};

use crate::session::Session;
use crate::task::Task;

/// Limits and identity of one server.
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    pub server_id: String,
    /// Cap on envs alive at once across all sessions.
    pub max_envs: u64,
    /// Cap on the memory those envs hold (`Task::bytes_per_env` each).
    pub max_env_bytes: u64,
    /// Sessions unused this long are closed.
    pub idle_timeout: Duration,
    /// Requests larger than this are refused (`too_large`).
    pub max_request_bytes: usize,
    /// Pooled `MjData`s are freed once the server has had no session and no
    /// request for this long, so that one burst of envs does not hold its
    /// memory for the life of the process.
    pub pool_idle: Duration,
    /// Threads stepping envs.
    pub threads: usize,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            server_id: "local".into(),
            max_envs: 16_384,
            max_env_bytes: default_max_env_bytes(),
            idle_timeout: Duration::from_secs(600),
            max_request_bytes: 64 << 20,
            pool_idle: Duration::from_secs(60),
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        }
    }
}

/// Three quarters of the machine's memory (`MemTotal`), or 16 GiB where
/// it cannot be read.
pub fn default_max_env_bytes() -> u64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            m.lines()
                .find_map(|l| l.strip_prefix("MemTotal:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        })
        .map_or(16 << 30, |kb| kb * 1024 / 4 * 3)
}

struct Entry {
    session: Session,
    last_used: Instant,
}

pub struct Service {
    config: ServiceConfig,
    tasks: Vec<Arc<Task>>,
    sessions: Mutex<HashMap<u64, Arc<Mutex<Entry>>>>,
    live_envs: AtomicU64,
    live_bytes: AtomicU64,
    next_id: AtomicU64,
    pool: rayon::ThreadPool,
    /// When the service started; `last_request` counts milliseconds from it.
    started: Instant,
    /// When the last request arrived, in ms since `started` (pooled memory
    /// is freed after `pool_idle` without one). An atomic: every request
    /// stores it, on zenoh's receiving thread.
    last_request: AtomicU64,
}

fn err(code: ErrorCode, message: impl Into<String>) -> ErrorReply {
    ErrorReply::new(code, message)
}

impl Service {
    pub fn new(config: ServiceConfig, tasks: Vec<Arc<Task>>) -> Result<Self, crate::Error> {
        if config.threads == 0 {
            return Err(crate::Error::Config("threads must be at least 1".into()));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.threads)
            .thread_name(|i| format!("envstep-{i}"))
            .build()
            .map_err(|e| {
                crate::Error::Config(format!("cannot start {} threads: {e}", config.threads))
            })?;
        // Session ids start at a per-process random base so a restarted
        // server does not accept ids handed out by its predecessor; they
        // stay below 2^53, exact in JavaScript's numbers (and JSON's in most
        // parsers).
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos() as u64);
        let base = ((std::process::id() as u64 & 0xffff) << 36) | ((nanos & 0xf_ffff) << 16);
        Ok(Service {
            config,
            tasks,
            sessions: Mutex::new(HashMap::new()),
            live_envs: AtomicU64::new(0),
            live_bytes: AtomicU64::new(0),
            next_id: AtomicU64::new(base | 1),
            pool,
            started: Instant::now(),
            last_request: AtomicU64::new(0),
        })
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.config
    }

    pub fn tasks(&self) -> &[Arc<Task>] {
        &self.tasks
    }

    pub fn live_envs(&self) -> u64 {
        self.live_envs.load(Ordering::SeqCst)
    }

    pub fn num_sessions(&self) -> usize {
        self.sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .len()
    }

    /// Answers one request: always returns an encoded [`Reply`].
    pub fn handle(&self, op: EnvOp, bytes: &[u8]) -> Vec<u8> {
        let now = self.started.elapsed().as_millis() as u64;
        self.last_request.store(now, Ordering::Relaxed);
        let result = catch_unwind(AssertUnwindSafe(|| self.dispatch(op, bytes)));
        let encoded = match result {
            Ok(Ok(reply_bytes)) => return reply_bytes,
            Ok(Err(e)) => codec::encode(&Reply::<()>::Error(e)),
            Err(_) => codec::encode(&Reply::<()>::Error(err(
                ErrorCode::Internal,
                format!("internal error answering {}", op.as_str()),
            ))),
        };
        encoded.expect("error replies always encode")
    }

    fn dispatch(&self, op: EnvOp, bytes: &[u8]) -> Result<Vec<u8>, ErrorReply> {
        if bytes.len() > self.config.max_request_bytes {
            return Err(err(
                ErrorCode::TooLarge,
                format!(
                    "request of {} bytes exceeds this server's limit of {}",
                    bytes.len(),
                    self.config.max_request_bytes
                ),
            ));
        }
        fn reply<T: serde::Serialize>(r: Result<T, ErrorReply>) -> Result<Vec<u8>, ErrorReply> {
            let r = r?;
            codec::encode(&Reply::Ok(r)).map_err(|e| err(ErrorCode::Internal, e.to_string()))
        }
        fn req<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, ErrorReply> {
            codec::decode_request(bytes).map_err(|e| e.to_reply())
        }
        match op {
            EnvOp::Spec => reply(req::<SpecRequest>(bytes).map(|_| self.info())),
            EnvOp::Open => reply(self.open(req(bytes)?)),
            EnvOp::Reset => reply(self.reset(req(bytes)?)),
            EnvOp::Step => reply(self.step(req(bytes)?)),
            EnvOp::Close => reply(self.close(req(bytes)?)),
            EnvOp::Rollout => reply(self.rollout(req(bytes)?)),
        }
    }

    pub fn info(&self) -> ServerInfo {
        ServerInfo {
            server_id: self.config.server_id.clone(),
            protocol_version: PROTOCOL_VERSION,
            tasks: self.tasks.iter().map(|t| t.spec.clone()).collect(),
            max_envs: self.config.max_envs,
            live_envs: self.live_envs(),
            threads: self.config.threads as u32,
            max_request_bytes: Some(self.config.max_request_bytes as u64),
        }
    }

    fn task(&self, name: &str) -> Result<&Arc<Task>, ErrorReply> {
        self.tasks
            .iter()
            .find(|t| t.spec.name == name)
            .ok_or_else(|| {
                let known: Vec<&str> = self.tasks.iter().map(|t| t.spec.name.as_str()).collect();
                err(
                    ErrorCode::UnknownTask,
                    format!(
                        "no task {:?} on server {} (serves: {})",
                        name,
                        self.config.server_id,
                        known.join(", ")
                    ),
                )
            })
    }

    /// The episode length a request asks for, or the task's default.
    fn episode_len(task: &Task, asked: Option<u32>) -> Result<u32, ErrorReply> {
        let len = asked.unwrap_or(task.spec.default_episode_len);
        if len == 0 {
            return Err(err(
                ErrorCode::InvalidValue,
                "episode_len must be at least 1",
            ));
        }
        Ok(len)
    }

    /// Reserves `n` envs of `task` atomically against both caps (envs and
    /// bytes) before they are built.
    fn reserve(&self, task: &Task, n: u64) -> Result<(), ErrorReply> {
        let cap = self.config.max_envs;
        self.live_envs
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |live| (live + n <= cap).then_some(live + n))
            .map_err(|live| err(ErrorCode::TooManyEnvs, format!("{n} more envs would exceed this server's cap of {cap} live envs ({live} live now)")))?;
        let (bytes, cap) = (
            n.saturating_mul(task.bytes_per_env),
            self.config.max_env_bytes,
        );
        self.live_bytes
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |live| {
                (live.saturating_add(bytes) <= cap).then_some(live + bytes)
            })
            .map(|_| ())
            .map_err(|live| {
                self.live_envs.fetch_sub(n, Ordering::SeqCst);
                err(
                    ErrorCode::TooManyEnvs,
                    format!(
                        "{n} more {} envs ({} bytes each) would exceed this server's cap of {cap} bytes of envs ({live} held now)",
                        task.spec.name, task.bytes_per_env
                    ),
                )
            })
    }

    /// Frees pooled `MjData`s so that live and pooled envs together stay
    /// within the byte cap (pools otherwise keep each task's peak).
    fn trim_pools(&self) {
        let live = self.live_bytes.load(Ordering::SeqCst);
        let mut budget = self.config.max_env_bytes.saturating_sub(live);
        for task in &self.tasks {
            let kept = task.trim_pool((budget / task.bytes_per_env.max(1)) as usize);
            budget = budget.saturating_sub(kept as u64 * task.bytes_per_env);
        }
    }

    /// Gives back what [`Service::reserve`] took.
    fn release(&self, task: &Task, n: u64) {
        self.live_envs.fetch_sub(n, Ordering::SeqCst);
        self.live_bytes
            .fetch_sub(n * task.bytes_per_env, Ordering::SeqCst);
    }

    fn open(&self, req: OpenRequest) -> Result<OpenReply, ErrorReply> {
        self.expire_idle();
        let task = self.task(&req.task)?;
        if req.num_envs == 0 {
            return Err(err(ErrorCode::InvalidValue, "num_envs must be at least 1"));
        }
        let episode_len = Self::episode_len(task, req.episode_len)?;
        let n = req.num_envs as u64;
        self.reserve(task, n)?;
        let session = catch_unwind(AssertUnwindSafe(|| {
            Session::new(
                task.clone(),
                req.num_envs as usize,
                req.seed,
                episode_len,
                req.autoreset,
            )
        }))
        .map_err(|_| {
            self.release(task, n);
            err(
                ErrorCode::Internal,
                format!("could not build {n} envs of {}", task.spec.name),
            )
        })?;
        let id = self.next_id.fetch_add(1, Ordering::SeqCst);
        self.sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(
                id,
                Arc::new(Mutex::new(Entry {
                    session,
                    last_used: Instant::now(),
                })),
            );
        tracing::debug!(session = id, task = %req.task, envs = n, "opened session");
        Ok(OpenReply {
            session_id: id,
            spec: task.spec.clone(),
            num_envs: req.num_envs,
            episode_len,
            autoreset: req.autoreset,
        })
    }

    fn entry(&self, id: u64) -> Result<Arc<Mutex<Entry>>, ErrorReply> {
        self.sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&id)
            .cloned()
            .ok_or_else(|| err(ErrorCode::UnknownSession, format!("no session {id} on server {} (never opened, closed, or expired after {:?} idle)", self.config.server_id, self.config.idle_timeout)))
    }

    /// Runs `f` on a session; a session whose step panicked is dropped.
    fn with_session<T>(
        &self,
        id: u64,
        f: impl FnOnce(&mut Session) -> Result<T, ErrorReply>,
    ) -> Result<T, ErrorReply> {
        let entry = self.entry(id)?;
        let mut guard = match entry.lock() {
            Ok(g) => g,
            Err(_) => {
                self.remove(id);
                return Err(err(
                    ErrorCode::Internal,
                    format!("session {id} failed earlier and was closed"),
                ));
            }
        };
        guard.last_used = Instant::now();
        f(&mut guard.session)
    }

    fn reset(&self, req: ResetRequest) -> Result<ResetReply, ErrorReply> {
        self.with_session(req.session_id, |s| {
            s.reset(&self.pool, req.seeds.as_deref())
        })
    }

    fn step(&self, req: StepRequest) -> Result<StepReply, ErrorReply> {
        // Finite f64 actions beyond f32's range are clipped like any other
        // (the action space is far inside it), not rounded to infinity.
        let actions = req
            .actions
            .to_f32_saturating()
            .map_err(|e| err(ErrorCode::InvalidShape, format!("actions: {e}")))?;
        self.with_session(req.session_id, |s| {
            let (n, a) = (s.num_envs() as u64, s.task.act_dim() as u64);
            req.actions.expect_shape(&[n, a]).map_err(|e| {
                err(
                    ErrorCode::InvalidShape,
                    format!(
                        "actions: {e} (session has {n} envs, task {} has {a} actions)",
                        s.task.spec.name
                    ),
                )
            })?;
            if let Some(i) = actions.iter().position(|v| !v.is_finite()) {
                return Err(err(
                    ErrorCode::InvalidValue,
                    format!(
                        "action of env {} element {} is {} (actions must be finite)",
                        i as u64 / a,
                        i as u64 % a,
                        actions[i]
                    ),
                ));
            }
            s.step(&self.pool, &actions)
        })
    }

    /// Whole episodes, on this server's pool; the envs count against the cap while they run.
    fn rollout(&self, req: RolloutRequest) -> Result<RolloutReply, ErrorReply> {
        let task = self.task(&req.task)?;
        let episode_len = Self::episode_len(task, req.episode_len)?;
        let checked = crate::rollout::validate(task, &req)?;
        let n = req.seeds.len() as u64;
        self.reserve(task, n)?;
        let result = catch_unwind(AssertUnwindSafe(|| {
            crate::rollout::run(task, &self.pool, &req, checked, episode_len)
        }));
        self.release(task, n);
        self.trim_pools();
        result.unwrap_or_else(|_| {
            Err(err(
                ErrorCode::Internal,
                "internal error during the rollout",
            ))
        })
    }

    fn remove(&self, id: u64) -> Option<u32> {
        let entry = self
            .sessions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&id)?;
        let (n, task) = {
            let g = entry.lock().unwrap_or_else(|p| p.into_inner());
            (g.session.num_envs() as u64, g.session.task.clone())
        };
        self.release(&task, n);
        drop(entry); // its envs give their MjData back to the pool
        self.trim_pools();
        Some(n as u32)
    }

    fn close(&self, req: CloseRequest) -> Result<CloseReply, ErrorReply> {
        let n = self.remove(req.session_id).ok_or_else(|| {
            err(
                ErrorCode::UnknownSession,
                format!("no session {} to close", req.session_id),
            )
        })?;
        tracing::debug!(session = req.session_id, "closed session");
        Ok(CloseReply {
            session_id: req.session_id,
            num_envs: n,
        })
    }

    /// `MjData`s pooled across all tasks.
    pub fn pooled(&self) -> usize {
        self.tasks.iter().map(|t| t.pooled()).sum()
    }

    /// Frees every pooled `MjData` once no session is open, no env is live
    /// (a rollout holds its envs) and no request came for `pool_idle`, and
    /// hands the freed pages back to the OS; returns how many were freed.
    pub fn free_idle_pools(&self) -> usize {
        let last = Duration::from_millis(self.last_request.load(Ordering::Relaxed));
        let quiet = self.started.elapsed().saturating_sub(last) >= self.config.pool_idle;
        if !quiet || self.live_envs() > 0 || self.num_sessions() > 0 {
            return 0;
        }
        let freed: usize = self.tasks.iter().map(|t| t.pooled() - t.trim_pool(0)).sum();
        if freed > 0 {
            // MuJoCo allocates with the C allocator: without a trim, glibc
            // keeps the freed arenas mapped and the resident set stays.
            #[cfg(target_env = "gnu")]
            // SAFETY: malloc_trim only walks glibc's own heap; it takes no pointers.
            unsafe {
                libc::malloc_trim(0);
            }
            tracing::info!(
                freed,
                idle_s = self.config.pool_idle.as_secs_f64(),
                "freed pooled envs after an idle period"
            );
        }
        freed
    }

    /// Closes sessions idle longer than the timeout; returns how many.
    pub fn expire_idle(&self) -> usize {
        let timeout = self.config.idle_timeout;
        let stale: Vec<u64> = {
            let sessions = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
            sessions
                .iter()
                // A session busy stepping is in use, not idle: skip it when locked.
                .filter(|(_, e)| e.try_lock().is_ok_and(|g| g.last_used.elapsed() > timeout))
                .map(|(id, _)| *id)
                .collect()
        };
        for id in &stale {
            self.remove(*id);
            tracing::info!(session = id, "closed idle session");
        }
        stale.len()
    }
}

/// The service without a transport or a process: request bytes in, reply
/// bytes out, as `Server` calls it.
#[cfg(test)]
mod tests {
    use super::*;
    use ccqd_schemas::Array;

    fn service(pool_idle: Duration) -> Service {
        let config = ServiceConfig {
            server_id: "unit".into(),
            max_envs: 64,
            max_request_bytes: 65536,
            pool_idle,
            threads: 1,
            ..ServiceConfig::default()
        };
        let task = crate::builtin::task("hopper_uni").expect("a built-in task");
        Service::new(config, vec![Arc::new(task)]).expect("a service")
    }

    fn call<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
        s: &Service,
        op: EnvOp,
        req: &Req,
    ) -> Result<Rep, ErrorReply> {
        let bytes = codec::encode(req).expect("requests encode");
        codec::decode_reply(&s.handle(op, &bytes)).map_err(|e| match e {
            codec::CodecError::Remote(r) => r,
            other => panic!("not a reply of the protocol: {other}"),
        })
    }

    fn open(s: &Service, n: u32) -> Result<OpenReply, ErrorReply> {
        call(
            s,
            EnvOp::Open,
            &OpenRequest {
                protocol_version: PROTOCOL_VERSION,
                task: "hopper_uni".into(),
                num_envs: n,
                seed: 1,
                episode_len: None,
                autoreset: AutoresetMode::Disabled,
            },
        )
    }

    fn step(s: &Service, id: u64, actions: Array) -> Result<StepReply, ErrorReply> {
        call(
            s,
            EnvOp::Step,
            &StepRequest {
                protocol_version: PROTOCOL_VERSION,
                session_id: id,
                actions,
            },
        )
    }

    fn close(s: &Service, id: u64) -> Result<CloseReply, ErrorReply> {
        call(
            s,
            EnvOp::Close,
            &CloseRequest {
                protocol_version: PROTOCOL_VERSION,
                session_id: id,
            },
        )
    }

    #[test]
    fn the_spec_advertises_the_limits() {
        let s = service(Duration::from_secs(60));
        let info: ServerInfo = call(
            &s,
            EnvOp::Spec,
            &SpecRequest {
                protocol_version: PROTOCOL_VERSION,
            },
        )
        .unwrap();
        assert_eq!(info.server_id, "unit");
        assert_eq!((info.max_envs, info.max_request_bytes), (64, Some(65536)));
    }

    #[test]
    fn bad_bytes_get_typed_errors_for_every_operation() {
        let s = service(Duration::from_secs(60));
        for op in EnvOp::ALL {
            for bytes in [
                vec![],
                vec![0xc1],
                b"hello".to_vec(),
                vec![0x81, 0xa1, b'x', 0x01],
            ] {
                let e = codec::decode_reply::<()>(&s.handle(op, &bytes)).unwrap_err();
                assert!(
                    matches!(e, codec::CodecError::Remote(ref r) if r.code == ErrorCode::Malformed),
                    "{}: {e}",
                    op.as_str()
                );
            }
            let big = codec::decode_reply::<()>(&s.handle(op, &vec![0u8; 70_000])).unwrap_err();
            assert!(
                matches!(big, codec::CodecError::Remote(ref r) if r.code == ErrorCode::TooLarge)
            );
        }
    }

    #[test]
    fn sessions_refuse_wrong_versions_ids_shapes_and_values_and_serve_on() {
        let s = service(Duration::from_secs(60));
        let o = open(&s, 2).unwrap();
        let version: Result<ResetReply, _> = call(
            &s,
            EnvOp::Reset,
            &ResetRequest {
                protocol_version: 99,
                session_id: o.session_id,
                seeds: None,
            },
        );
        assert_eq!(version.unwrap_err().code, ErrorCode::VersionMismatch);
        let reset: ResetReply = call(
            &s,
            EnvOp::Reset,
            &ResetRequest {
                protocol_version: PROTOCOL_VERSION,
                session_id: o.session_id,
                seeds: None,
            },
        )
        .unwrap();
        assert_eq!(reset.observations.shape, [2, 11]);
        let zeros = |n: u64, a: u64| Array::from_f32(vec![n, a], &vec![0.0; (n * a) as usize]);
        let unknown = step(&s, o.session_id + 1000, zeros(2, 3)).unwrap_err();
        assert_eq!(unknown.code, ErrorCode::UnknownSession);
        assert_eq!(
            step(&s, o.session_id, zeros(2, 4)).unwrap_err().code,
            ErrorCode::InvalidShape
        );
        let nan = Array::from_f32(vec![2, 3], &[0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(
            step(&s, o.session_id, nan).unwrap_err().code,
            ErrorCode::InvalidValue
        );
        assert_eq!(
            open(&s, 63).unwrap_err().code,
            ErrorCode::TooManyEnvs,
            "2 live + 63 > 64"
        );
        assert_eq!(open(&s, 0).unwrap_err().code, ErrorCode::InvalidValue);
        // The good session still steps, and nothing leaked from the refusals.
        step(&s, o.session_id, zeros(2, 3)).unwrap();
        assert_eq!(s.live_envs(), 2);
    }

    #[test]
    fn pooled_envs_are_freed_only_once_the_server_is_idle() {
        let s = service(Duration::ZERO);
        let o = open(&s, 8).unwrap();
        // A session is open: nothing is freed, whatever the idle time.
        assert_eq!(s.free_idle_pools(), 0);
        assert_eq!(close(&s, o.session_id).unwrap().num_envs, 8);
        let pooled = s.pooled();
        assert!(
            pooled >= 8,
            "closed envs' MjData wait in the pool ({pooled})"
        );
        assert_eq!(s.free_idle_pools(), pooled);
        assert_eq!(s.pooled(), 0);
        // The pool refills on demand.
        assert!(open(&s, 2).is_ok());
        let busy = service(Duration::from_secs(3600));
        let o = open(&busy, 4).unwrap();
        close(&busy, o.session_id).unwrap();
        assert_eq!(busy.free_idle_pools(), 0, "not idle for an hour yet");
        assert!(busy.pooled() >= 4);
    }
}
