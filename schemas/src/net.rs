//! zenoh helpers shared by every Rust peer (feature `zenoh`): how a session
//! is configured, and a blocking client for one env server.
//!
//! Defaults suit one machine: peer mode, multicast scouting off, loopback
//! endpoints. Use a zenoh config file for anything else.

use std::path::Path;
use std::time::Duration;

use zenoh::query::Querier;
use zenoh::{Config, Session, Wait};

use crate::codec::{self, CodecError};
use crate::env::*;
use crate::keys::{self, EnvOp, PolicyOp};
use crate::policy::*;
use crate::rollout::{RolloutReply, RolloutRequest};
use crate::PROTOCOL_VERSION;

/// The endpoint an env server listens on when told nothing else.
pub const DEFAULT_ENV_ENDPOINT: &str = "tcp/127.0.0.1:7457";
/// Where `ccqd serve` listens unless told otherwise.
pub const DEFAULT_POLICY_ENDPOINT: &str = "tcp/127.0.0.1:7460";

/// Failures talking to a peer.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("invalid zenoh configuration {what}: {message}")]
    Config { what: String, message: String },
    #[error(transparent)]
    Codec(#[from] CodecError),
    #[error("no reply from {key} within {timeout:?} (is the server running and reachable?)")]
    NoReply { key: String, timeout: Duration },
    #[error("{key} answered with a zenoh error: {message}")]
    ReplyError { key: String, message: String },
}

impl NetError {
    fn zenoh(e: impl std::fmt::Display) -> Self {
        NetError::Zenoh(e.to_string())
    }
}

/// How to join the zenoh network.
#[derive(Clone, Debug, Default)]
pub struct NetConfig {
    /// A zenoh JSON5 config file; the other fields are applied on top of it.
    pub config_file: Option<std::path::PathBuf>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7457`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
}

impl NetConfig {
    /// Builds the zenoh config: peer mode, no multicast scouting (unless the
    /// file says otherwise), then the listen/connect endpoints given here.
    pub fn to_zenoh(&self) -> Result<Config, NetError> {
        let mut config = match &self.config_file {
            Some(path) => load_file(path)?,
            None => {
                let mut c = Config::default();
                insert(&mut c, "mode", "\"peer\"")?;
                insert(&mut c, "scouting/multicast/enabled", "false")?;
                c
            }
        };
        if !self.listen.is_empty() {
            insert(&mut config, "listen/endpoints", &json_list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            insert(&mut config, "connect/endpoints", &json_list(&self.connect))?;
        }
        Ok(config)
    }

    /// Opens a zenoh session with this config.
    pub fn open(&self) -> Result<Session, NetError> {
        zenoh::open(self.to_zenoh()?)
            .wait()
            .map_err(NetError::zenoh)
    }

    /// Opens a session whose transport drops any incoming message larger
    /// than `max_message_bytes` while reassembling it (zenoh's
    /// `transport/link/rx/max_message_size`, which replaces a config file's
    /// value), so that an oversized request costs no more memory than that.
    pub fn open_bounded(&self, max_message_bytes: usize) -> Result<Session, NetError> {
        let mut config = self.to_zenoh()?;
        insert(
            &mut config,
            "transport/link/rx/max_message_size",
            &max_message_bytes.to_string(),
        )?;
        zenoh::open(config).wait().map_err(NetError::zenoh)
    }
}

fn load_file(path: &Path) -> Result<Config, NetError> {
    Config::from_file(path).map_err(|e| NetError::Config {
        what: path.display().to_string(),
        message: e.to_string(),
    })
}

fn insert(config: &mut Config, key: &str, value: &str) -> Result<(), NetError> {
    config
        .insert_json5(key, value)
        .map_err(|e| NetError::Config {
            what: format!("{key} = {value}"),
            message: e.to_string(),
        })
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// Sends one request and decodes the single reply.
fn request<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
    querier: &Querier<'_>,
    key: &str,
    timeout: Duration,
    req: &Req,
) -> Result<Rep, NetError> {
    let bytes = codec::encode(req)?;
    let replies = querier
        .get()
        .payload(bytes)
        .wait()
        .map_err(NetError::zenoh)?;
    let bytes = one_reply(replies.recv(), key, timeout)?;
    Ok(codec::decode_reply(&bytes)?)
}

/// The payload of a query's single reply. zenoh ends a query that timed
/// out with an error reply saying "Timeout"; that, and a query that ends
/// without any reply (no queryable, or its peer gone), are [`NetError::NoReply`].
fn one_reply(
    reply: Result<zenoh::query::Reply, impl std::fmt::Debug>,
    key: &str,
    timeout: Duration,
) -> Result<Vec<u8>, NetError> {
    let no_reply = || NetError::NoReply {
        key: key.to_string(),
        timeout,
    };
    match reply {
        Ok(reply) => match reply.result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(err) => {
                let message = String::from_utf8_lossy(&err.payload().to_bytes()).into_owned();
                if message == "Timeout" {
                    Err(no_reply())
                } else {
                    Err(NetError::ReplyError {
                        key: key.to_string(),
                        message,
                    })
                }
            }
        },
        Err(_) => Err(no_reply()),
    }
}

/// One querier per operation of a service (queriers skip the per-request
/// key resolution of `session.get`), each with its own reply timeout.
struct Queriers<Op> {
    queriers: Vec<(Op, String, Duration, Querier<'static>)>,
}

impl<Op: Copy + PartialEq> Queriers<Op> {
    fn new(
        session: &Session,
        ops: impl IntoIterator<Item = (Op, String, Duration)>,
    ) -> Result<Self, NetError> {
        let mut queriers = Vec::new();
        for (op, key, timeout) in ops {
            let q = session
                .declare_querier(key.clone())
                .timeout(timeout)
                .wait()
                .map_err(NetError::zenoh)?;
            queriers.push((op, key, timeout, q));
        }
        Ok(Queriers { queriers })
    }

    fn get(&self, op: Op) -> (&str, Duration, &Querier<'static>) {
        let (_, key, timeout, q) = self
            .queriers
            .iter()
            .find(|(o, _, _, _)| *o == op)
            .expect("a querier per op");
        (key, *timeout, q)
    }

    fn call<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
        &self,
        op: Op,
        req: &Req,
    ) -> Result<Rep, NetError> {
        let (key, timeout, q) = self.get(op);
        request(q, key, timeout, req)
    }
}

/// A service's answer to one request: operation and request bytes to reply bytes.
pub type Handler<Op> = std::sync::Arc<dyn Fn(Op, &[u8]) -> Vec<u8> + Send + Sync>;

/// Declares one queryable per `(op, key)` answering with `handle(op, request
/// bytes)`. Quick operations are answered in the callback, on zenoh's
/// receiving thread (no thread hand-off on the per-step path); operations
/// in `slow` (whole rollouts, seconds long) go to worker threads of their
/// own (one per core), so a long request never stalls the session's
/// receiving thread and its keep-alives, and requests from several clients
/// run concurrently. The services' handlers turn every failure into a typed
/// error reply.
pub fn declare_service<Op: Copy + PartialEq + Send + Sync + 'static>(
    session: &Session,
    ops: impl IntoIterator<Item = (Op, String)>,
    slow: &[Op],
    handle: Handler<Op>,
) -> Result<Vec<zenoh::query::Queryable<()>>, NetError> {
    fn answer<Op: Copy>(handle: &Handler<Op>, op: Op, key: &str, query: &zenoh::query::Query) {
        let payload = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let reply = handle(op, &payload);
        // On the service's own key, not the query's: a wildcard query
        // (discovery, `ccqd/env/*/spec`) then gets replies on distinct keys,
        // which no consolidation merges.
        if let Err(e) = query.reply(key, reply).wait() {
            tracing::warn!(key = %key, "could not send reply: {e}");
        }
    }
    let mut queryables = Vec::new();
    for (op, key) in ops {
        let handle = handle.clone();
        let builder = session.declare_queryable(key.clone());
        let q = if slow.contains(&op) {
            // One worker per core, so that requests from different clients
            // run side by side (each spreads its envs over the service's
            // pool too). The workers end when the queryable (and with it the
            // sender) is dropped.
            let (tx, rx) = std::sync::mpsc::channel::<zenoh::query::Query>();
            let rx = std::sync::Arc::new(std::sync::Mutex::new(rx));
            let workers = std::thread::available_parallelism().map_or(1, |n| n.get());
            for w in 0..workers {
                let (rx, handle, worker_key) = (rx.clone(), handle.clone(), key.clone());
                std::thread::Builder::new()
                    .name(format!(
                        "svc-{}-{w}",
                        key.rsplit('/').next().unwrap_or("op")
                    ))
                    .spawn(move || loop {
                        // The lock is held only while waiting for the next query.
                        let next = rx.lock().unwrap_or_else(|p| p.into_inner()).recv();
                        match next {
                            Ok(query) => answer(&handle, op, &worker_key, &query),
                            Err(_) => break,
                        }
                    })
                    .map_err(|e| {
                        NetError::Zenoh(format!("cannot spawn a worker for {key}: {e}"))
                    })?;
            }
            builder
                .callback(move |query| {
                    let _ = tx.send(query);
                })
                .wait()
        } else {
            builder
                .callback(move |query| answer(&handle, op, &key, &query))
                .wait()
        }
        .map_err(NetError::zenoh)?;
        queryables.push(q);
    }
    Ok(queryables)
}

/// A blocking client of one env server.
pub struct EnvClient {
    server_id: String,
    q: Queriers<EnvOp>,
}

impl EnvClient {
    /// Connects to server `server_id` over `session`; every reply must come within `timeout`.
    pub fn new(session: &Session, server_id: &str, timeout: Duration) -> Result<Self, NetError> {
        Self::with_timeouts(session, server_id, timeout, timeout)
    }

    /// As [`EnvClient::new`], with a separate (longer) limit for whole rollouts.
    pub fn with_timeouts(
        session: &Session,
        server_id: &str,
        timeout: Duration,
        rollout_timeout: Duration,
    ) -> Result<Self, NetError> {
        let ops = EnvOp::ALL.map(|op| {
            let t = if op == EnvOp::Rollout {
                rollout_timeout
            } else {
                timeout
            };
            (op, keys::env_op(server_id, op), t)
        });
        Ok(EnvClient {
            server_id: server_id.to_string(),
            q: Queriers::new(session, ops)?,
        })
    }

    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    fn call<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
        &self,
        op: EnvOp,
        req: &Req,
    ) -> Result<Rep, NetError> {
        self.q.call(op, req)
    }

    /// Sends raw bytes to an operation and returns the raw reply (for tests of bad input).
    pub fn call_raw(&self, op: EnvOp, bytes: Vec<u8>) -> Result<Vec<u8>, NetError> {
        let (key, timeout, q) = self.q.get(op);
        let key = key.to_string();
        let replies = q.get().payload(bytes).wait().map_err(NetError::zenoh)?;
        one_reply(replies.recv(), &key, timeout)
    }

    pub fn info(&self) -> Result<ServerInfo, NetError> {
        self.call(
            EnvOp::Spec,
            &SpecRequest {
                protocol_version: PROTOCOL_VERSION,
            },
        )
    }

    pub fn open(&self, req: &OpenRequest) -> Result<OpenReply, NetError> {
        self.call(EnvOp::Open, req)
    }

    pub fn reset(&self, session_id: u64, seeds: Option<Vec<u64>>) -> Result<ResetReply, NetError> {
        self.call(
            EnvOp::Reset,
            &ResetRequest {
                protocol_version: PROTOCOL_VERSION,
                session_id,
                seeds,
            },
        )
    }

    /// `actions`: `[n, act_dim]`.
    pub fn step(&self, session_id: u64, actions: crate::Array) -> Result<StepReply, NetError> {
        self.call(
            EnvOp::Step,
            &StepRequest {
                protocol_version: PROTOCOL_VERSION,
                session_id,
                actions,
            },
        )
    }

    /// Whole episodes run by the server (see [`crate::rollout`]).
    pub fn rollout(&self, req: &RolloutRequest) -> Result<RolloutReply, NetError> {
        self.call(EnvOp::Rollout, req)
    }

    pub fn close(&self, session_id: u64) -> Result<CloseReply, NetError> {
        self.call(
            EnvOp::Close,
            &CloseRequest {
                protocol_version: PROTOCOL_VERSION,
                session_id,
            },
        )
    }
}

/// A blocking client of one run's policy service (`ccqd serve`, `ccqd run --serve`).
pub struct PolicyClient {
    run_id: String,
    q: Queriers<PolicyOp>,
}

impl PolicyClient {
    pub fn new(session: &Session, run_id: &str, timeout: Duration) -> Result<Self, NetError> {
        let ops = PolicyOp::ALL.map(|op| (op, keys::policy_op(run_id, op), timeout));
        Ok(PolicyClient {
            run_id: run_id.to_string(),
            q: Queriers::new(session, ops)?,
        })
    }

    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    fn call<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
        &self,
        op: PolicyOp,
        req: &Req,
    ) -> Result<Rep, NetError> {
        self.q.call(op, req)
    }

    /// Every elite (cell, descriptor, fitness) and the policy layout.
    pub fn list(&self) -> Result<ListReply, NetError> {
        self.call(
            PolicyOp::List,
            &ListRequest {
                protocol_version: PROTOCOL_VERSION,
            },
        )
    }

    pub fn params(&self, elite: EliteSelector) -> Result<ParamsReply, NetError> {
        self.call(
            PolicyOp::Params,
            &ParamsRequest {
                protocol_version: PROTOCOL_VERSION,
                elite,
            },
        )
    }

    /// Actions of the chosen elite for `observations [n, obs_dim]`, computed by the service.
    pub fn act(
        &self,
        elite: EliteSelector,
        observations: crate::Array,
    ) -> Result<ActReply, NetError> {
        self.call(
            PolicyOp::Act,
            &ActRequest {
                protocol_version: PROTOCOL_VERSION,
                elite,
                observations,
            },
        )
    }
}

/// Asks every reachable env server for its [`ServerInfo`] (waits `timeout`).
pub fn discover(session: &Session, timeout: Duration) -> Result<Vec<ServerInfo>, NetError> {
    let bytes = codec::encode(&SpecRequest {
        protocol_version: PROTOCOL_VERSION,
    })?;
    let replies = session
        .get(keys::env_spec_all())
        .consolidation(zenoh::query::ConsolidationMode::None)
        .payload(bytes)
        .timeout(timeout)
        .wait()
        .map_err(NetError::zenoh)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            if let Ok(info) = codec::decode_reply::<ServerInfo>(&sample.payload().to_bytes()) {
                out.push(info);
            }
        }
    }
    out.sort_by(|a, b| a.server_id.cmp(&b.server_id));
    Ok(out)
}
