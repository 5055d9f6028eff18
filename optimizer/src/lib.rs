//! # ccqd-optimizer
//!
//! Quality-Diversity optimisation against any env server speaking the ccqd
//! protocol. The crate is layered; a module imports only from the layers
//! below its own (`tests/layers.rs` checks it):
//!
//! | layer | what it holds |
//! |---|---|
//! | [`runs`] | configs and presets, runs and their directories, checkpoints, studies, reports, exports, the policy service |
//! | [`algos`] | the algorithms, one folder each, and the registry that builds an algorithm's emitter |
//! | [`qd`] | the archive, CVT, variation, novelty, metrics, the emitter trait and the generation loop |
//! | [`eval`] | evaluation on env servers: the evaluator, the fleet, the embedded env server |
//! | [`learn`] | TD3, SAC, double DQN, the replay buffers |
//! | [`policy`] | the protocol's policies and their inference, deterministic and stochastic |
//! | [`nn`] | candle modules, custom ops, Adam, the device |
//!
//! The `ccqd` binary (`src/bin/ccqd/`) parses arguments, calls [`runs`] and prints.
//!
//! ```
//! use ccqd_optimizer::qd::archive::{Archive, Elite, Tessellation, AddStatus};
//! let mut a = Archive::new(Tessellation::Grid { cells: vec![10], low: vec![0.0], high: vec![1.0] });
//! let added = a.add(vec![Elite { params: vec![], fitness: 1.0, descriptor: vec![0.33], reset_seed: None }]).unwrap();
//! assert_eq!((added.statuses, added.slots), (vec![AddStatus::New], vec![Some(3)]));
//! ```

pub mod algos;
pub mod eval;
pub mod learn;
pub mod nn;
pub mod policy;
pub mod qd;
pub mod runs;

#[cfg(test)]
mod testing;
