//! Evaluating policies on env servers.
//!
//! * [`evaluator`]: a population split across a run's env servers, failed
//!   shares rerun, fitness, descriptors and transitions gathered;
//! * [`fleet`]: the env servers of a run: discovery, throughput, benching;
//! * [`envproc`]: the embedded default, a local `ccqd-envserver` process.

pub mod envproc;
pub mod evaluator;
pub mod fleet;
