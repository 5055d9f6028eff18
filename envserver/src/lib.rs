//! # ccqd-envserver
//!
//! A MuJoCo-backed, Gymnasium-style environment server: batched reset and
//! step of many envs per request over zenoh, stepped in parallel with rayon.
//!
//! * [`taskdef`]: tasks as plain data (TOML): observation blocks, reward
//!   terms, terminations, descriptor.
//! * [`task`]: a task compiled against its MuJoCo model; reads observations,
//!   rewards and features out of `MjData`.
//! * [`builtin`]: the paper's tasks on Gymnasium v5 robots, embedded.
//! * [`env`]: one environment (data, random stream, episode state).
//! * [`session`]: a batch of envs stepped in parallel, deterministically.
//! * [`rollout`]: whole episodes of policies sent as parameters (slow links).
//! * [`service`]: sessions, limits and expiry, answering protocol requests
//!   (transport-free, so it is tested without a network).
//! * [`server`]: the zenoh front: queryables and the liveliness token.
//! * [`cli`]: the command line, shared by the binary and test launchers.
//!
//! ```
//! use std::sync::Arc;
//! use ccqd_envserver::{builtin, session::Session};
//! use ccqd_schemas::messages::env::AutoresetMode;
//! let task = Arc::new(builtin::task("hopper_uni").unwrap());
//! let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
//! let mut s = Session::new(task, 4, 0, 250, AutoresetMode::Disabled);
//! s.reset(&pool, None).unwrap();
//! let reply = s.step(&pool, &[0.0; 12]).unwrap();
//! assert_eq!(reply.observations.shape, vec![4, 11]);
//! ```

pub mod builtin;
pub mod cli;
pub mod env;
pub mod rollout;
pub mod server;
pub mod service;
pub mod session;
pub mod task;
pub mod taskdef;

/// Errors loading tasks and models, and starting the server.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("unknown task {name:?} (built-in tasks: {known})")]
    UnknownTask { name: String, known: String },
    #[error("task definition {origin}: {message}")]
    TaskDef { origin: String, message: String },
    #[error("model {origin}: {message}")]
    Model { origin: String, message: String },
    #[error("task {task}: {message}")]
    Compile { task: String, message: String },
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("invalid server setting: {0}")]
    Config(String),
    #[error(transparent)]
    Net(#[from] ccqd_schemas::wire::net::NetError),
}
