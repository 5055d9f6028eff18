//! # ccqd-optimizer
//!
//! Quality-Diversity optimisation against any env server speaking the ccqd
//! protocol. One concept per module:
//!
//! * [`policy`]: the policies (the tanh MLP or the conv net), flat
//!   parameters, populations acting together.
//! * [`nn`]: networks on candle (MLP and conv modules, single-threaded
//!   products, Adam, flat parameters <-> tensors, the device).
//! * [`replay`]: the FIFO replay buffer; [`frames`]: image observations
//!   packed for replay, and their buffer; [`td3`]: twin critics, TD targets,
//!   policy gradients, PG variation; [`dqn`]: double DQN's target and loss.
//! * [`archive`]: one elite per cell; CVT or grid [`archive::Tessellation`].
//! * [`cvt`]: seeded k-means centroids, cached.
//! * [`variation`]: Iso-LineDD; [`emitter`]: ask/tell offspring proposals;
//!   [`pgame`]: PGA-ME's emitter; [`qdpg`]: QD-PG's, with [`novelty`]
//!   (the archive of visited state descriptors); [`omg`]: OMG-MEGA's
//!   (gradient arborescence); [`ccqd`]: CCQD's (representations, PeVFAs,
//!   survivor selection); [`pbt`]: PBT-ME's (a population of [`sac`]
//!   agents that collect their own experience through [`explore`]);
//!   [`dqnme`]: DQN-ME's (double-DQN offspring of conv Q-networks;
//!   CCQD on them is [`ccqd::conv`]).
//! * [`fleet`]: the env servers of a run: discovery, throughput, benching;
//!   [`evaluator`]: a population split across them, failed shares rerun.
//! * [`metrics`]: QD-score, coverage, fitness, AUC.
//! * [`mapelites`]: the MAP-Elites loop, composed from these (every algorithm).
//! * [`config`], [`rundir`], [`run`]: presets, run directories, checkpoints;
//!   [`export`]: archives as safetensors + CSV/JSON for other tools.
//! * [`report`]: figures and summary pages; [`analysis`]: archive profile,
//!   corrected metrics.
//! * [`serve`]: a run's archive served over zenoh (list, params, act).
//! * [`study`]: many runs (tasks x algorithms x seeds) and their table;
//!   [`stats`]: quantiles, the exact Wilcoxon rank-sum test.
//! * [`envproc`]: the embedded default, a local `ccqd-envserver` process.
//!
//! ```
//! use ccqd_optimizer::archive::{Archive, Elite, Tessellation, AddStatus};
//! let mut a = Archive::new(Tessellation::Grid { cells: vec![10], low: vec![0.0], high: vec![1.0] });
//! let s = a.add(vec![Elite { params: vec![], fitness: 1.0, descriptor: vec![0.33], reset_seed: None }]);
//! assert_eq!(s, vec![AddStatus::New]);
//! ```

pub mod analysis;
pub mod archive;
pub mod ccqd;
pub mod config;
pub mod cvt;
pub mod dqn;
pub mod dqnme;
pub mod emitter;
pub mod envproc;
pub mod evaluator;
pub mod explore;
pub mod export;
pub mod fleet;
pub mod frames;
pub mod mapelites;
pub mod metrics;
pub mod nn;
pub mod novelty;
pub mod omg;
pub mod pbt;
pub mod pgame;
pub mod policy;
pub mod qdpg;
pub mod replay;
pub mod report;
pub mod run;
pub mod rundir;
pub mod sac;
pub mod serve;
pub mod stats;
pub mod study;
pub mod td3;
pub mod variation;
