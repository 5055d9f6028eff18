//! # ccqd-optimizer
//!
//! Quality-Diversity optimisation against any env server speaking the ccqd
//! protocol. One concept per module:
//!
//! * [`policy`]: the tanh MLP, flat parameters, stacked populations (candle).
//! * [`archive`]: one elite per cell; CVT or grid [`archive::Tessellation`].
//! * [`cvt`]: seeded k-means centroids, cached.
//! * [`variation`]: Iso-LineDD; [`emitter`]: offspring from the archive.
//! * [`evaluator`]: a population against an env-server session over zenoh.
//! * [`metrics`]: QD-score, coverage, fitness, AUC.
//! * [`mapelites`]: MAP-Elites composed from these.
//! * [`config`], [`rundir`], [`run`]: presets, run directories, checkpoints.
//! * [`envproc`]: the embedded default, a local `ccqd-envserver` process.
//!
//! ```
//! use ccqd_optimizer::archive::{Archive, Elite, Tessellation, AddStatus};
//! let mut a = Archive::new(Tessellation::Grid { cells: vec![10], low: vec![0.0], high: vec![1.0] });
//! let s = a.add(vec![Elite { params: vec![], fitness: 1.0, descriptor: vec![0.33] }]);
//! assert_eq!(s, vec![AddStatus::New]);
//! ```

pub mod archive;
pub mod config;
pub mod cvt;
pub mod emitter;
pub mod envproc;
pub mod evaluator;
pub mod mapelites;
pub mod metrics;
pub mod policy;
pub mod run;
pub mod rundir;
pub mod variation;
