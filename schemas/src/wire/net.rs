//! zenoh helpers shared by every Rust peer (feature `zenoh`): how a session
//! is configured, and a blocking client for one env server.
//!
//! Defaults suit one machine: peer mode, multicast scouting off, loopback
//! endpoints. Use a zenoh config file for anything else.

use std::path::Path;
use std::time::Duration;

use zenoh::query::Querier;
use zenoh::{Config, Session, Wait};

use crate::messages::env::*;
use crate::messages::policy::*;
use crate::messages::rollout::{RolloutReply, RolloutRequest};
use crate::wire::codec::{self, CodecError};
use crate::wire::keys::{self, EnvOp, PolicyOp};
use crate::PROTOCOL_VERSION;

/// The endpoint an env server listens on when told nothing else.
pub const DEFAULT_ENV_ENDPOINT: &str = "tcp/127.0.0.1:7457";
/// Where `ccqd serve` listens unless told otherwise.
pub const DEFAULT_POLICY_ENDPOINT: &str = "tcp/127.0.0.1:7460";
/// Where `ccqd router` listens unless told otherwise.
pub const DEFAULT_ROUTER_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Failures talking to a peer.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("cannot open a zenoh session ({tried}): {message}{hint}")]
    Open {
        tried: String,
        message: String,
        hint: String,
    },
    #[error("invalid zenoh configuration {what}: {message}")]
    Config { what: String, message: String },
    #[error(transparent)]
    Codec(#[from] CodecError),
    #[error("no reply from {key} within {timeout:?} (is the server running and reachable?)")]
    NoReply { key: String, timeout: Duration },
    #[error("{key} answered with a zenoh error: {message}")]
    ReplyError { key: String, message: String },
    #[error("request to {key} is {bytes} bytes, over the server's limit of {limit} (its --max-request-bytes): not sent; send fewer envs or parameters per request, or raise the server's limit")]
    TooLarge {
        key: String,
        bytes: usize,
        limit: u64,
    },
}

impl NetError {
    fn zenoh(e: impl std::fmt::Display) -> Self {
        NetError::Zenoh(e.to_string())
    }
}

/// How to join the zenoh network.
#[derive(Clone, Debug, Default)]
pub struct NetConfig {
    /// zenoh's mode, over the file's: `peer` (listens, and connects to
    /// peers), `client` (connects to a router or peer only: what a host
    /// behind a router uses) or `router`.
    pub mode: Option<String>,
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
        if let Some(mode) = &self.mode {
            if !matches!(mode.as_str(), "peer" | "client" | "router") {
                return Err(NetError::Config {
                    what: format!("mode {mode:?}"),
                    message: "the zenoh mode is peer, client or router".into(),
                });
            }
            insert(&mut config, "mode", &format!("{mode:?}"))?;
        }
        if !self.listen.is_empty() {
            insert(&mut config, "listen/endpoints", &json_list(&self.listen))?;
        }
        if !self.connect.is_empty() {
            insert(&mut config, "connect/endpoints", &json_list(&self.connect))?;
        }
        Ok(config)
    }

    /// A service's config: with neither `listen` endpoints nor a config
    /// file, it listens on `default` (a loopback endpoint, so that nothing
    /// is reachable from another host until told where to listen).
    pub fn listening_by_default(mut self, default: &str) -> Self {
        if self.listen.is_empty() && self.config_file.is_none() {
            self.listen = vec![default.to_string()];
        }
        self
    }

    /// Opens a zenoh session with this config.
    pub fn open(&self) -> Result<Session, NetError> {
        zenoh::open(self.to_zenoh()?)
            .wait()
            .map_err(|e| self.open_error(e))
    }

    /// What went wrong opening a session, with what was tried and, for the
    /// failures newcomers meet, what to do.
    fn open_error(&self, e: impl std::fmt::Display) -> NetError {
        let message = e.to_string();
        let mut tried = Vec::new();
        if let Some(f) = &self.config_file {
            tried.push(format!("config {}", f.display()));
        }
        if !self.listen.is_empty() {
            tried.push(format!("listen on {}", self.listen.join(", ")));
        }
        if !self.connect.is_empty() {
            tried.push(format!("connect to {}", self.connect.join(", ")));
        }
        if let Some(m) = &self.mode {
            tried.push(format!("mode {m}"));
        }
        let lower = message.to_lowercase();
        let hint: &str = if lower.contains("address already in use")
            || lower.contains("address in use")
        {
            "; the port is in use: another process (another ccqd-envserver or ccqd serve?) listens on it; stop it or listen on another port (--listen)"
        } else if (lower.contains("unable to connect") || lower.contains("connection refused"))
            && self.connect.iter().any(|e| e.starts_with("tls/"))
        {
            "; no TLS session came up: check that the server runs and listens there (docs/deployment.md, Ports), that its certificate names the address connected to (subjectAltName) and that one CA signed both certificates (certs/ca.pem; scripts/make-certs.sh)"
        } else if lower.contains("unable to connect") || lower.contains("connection refused") {
            "; nothing accepted the connection: check that the router or server runs, listens on that address and port, and that a firewall lets the port through (docs/deployment.md, Ports)"
        } else if lower.contains("cannot assign requested address") {
            "; this host has no such address: listen on one of its own addresses (ip addr)"
        } else if lower.contains("certificate")
            || lower.contains("private key")
            || lower.contains("tls")
        {
            "; check the certificate, key and CA paths in the config (relative to the working directory) and that the CA signed the certificate (scripts/make-certs.sh)"
        } else {
            ""
        };
        NetError::Open {
            tried: if tried.is_empty() {
                "defaults".into()
            } else {
                tried.join("; ")
            },
            message,
            hint: hint.into(),
        }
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
        zenoh::open(config).wait().map_err(|e| self.open_error(e))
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

/// Sends one request (refused unsent when over `limit` bytes encoded) and
/// decodes the single reply.
fn request<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
    querier: &Querier<'_>,
    key: &str,
    timeout: Duration,
    limit: Option<u64>,
    req: &Req,
) -> Result<Rep, NetError> {
    let bytes = codec::encode(req)?;
    if let Some(limit) = limit.filter(|&l| bytes.len() as u64 > l) {
        return Err(NetError::TooLarge {
            key: key.to_string(),
            bytes: bytes.len(),
            limit,
        });
    }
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
        limit: Option<u64>,
        req: &Req,
    ) -> Result<Rep, NetError> {
        let (key, timeout, q) = self.get(op);
        request(q, key, timeout, limit, req)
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
    /// The server's `max_request_bytes` once an `info()` reply told it (0: not known).
    request_limit: std::sync::atomic::AtomicU64,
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
            request_limit: Default::default(),
        })
    }

    /// Refuse requests over `limit` encoded bytes before sending them (a
    /// server's `ServerInfo::max_request_bytes`; `None` checks nothing).
    /// [`EnvClient::info`] sets it from the server's own answer.
    pub fn limit_requests(&self, limit: Option<u64>) {
        let l = limit.unwrap_or(0);
        self.request_limit
            .store(l, std::sync::atomic::Ordering::Relaxed);
    }

    /// The limit requests are checked against, if known.
    pub fn request_limit(&self) -> Option<u64> {
        Some(
            self.request_limit
                .load(std::sync::atomic::Ordering::Relaxed),
        )
        .filter(|&l| l > 0)
    }

    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    fn call<Req: serde::Serialize, Rep: serde::de::DeserializeOwned>(
        &self,
        op: EnvOp,
        req: &Req,
    ) -> Result<Rep, NetError> {
        self.q.call(op, self.request_limit(), req)
    }

    /// Sends raw bytes to an operation and returns the raw reply (for tests of bad input).
    pub fn call_raw(&self, op: EnvOp, bytes: Vec<u8>) -> Result<Vec<u8>, NetError> {
        let (key, timeout, q) = self.q.get(op);
        let key = key.to_string();
        let replies = q.get().payload(bytes).wait().map_err(NetError::zenoh)?;
        one_reply(replies.recv(), &key, timeout)
    }

    /// The server's [`ServerInfo`]; from then on requests over its
    /// advertised size limit are refused here, unsent.
    pub fn info(&self) -> Result<ServerInfo, NetError> {
        let info: ServerInfo = self.call(
            EnvOp::Spec,
            &SpecRequest {
                protocol_version: PROTOCOL_VERSION,
            },
        )?;
        self.limit_requests(info.max_request_bytes);
        Ok(info)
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

    /// Whole episodes run by the server (see [`crate::messages::rollout`]).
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
        self.q.call(op, None, req)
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
