//! Runs and what is made of them.
//!
//! * [`config`]: presets, files and overrides resolved into a [`config::RunConfig`];
//! * [`run`]: a run from start or checkpoint to its budget; [`rundir`]: its directory;
//! * [`export`]: an archive as safetensors + CSV/JSON for other tools (`ccqd export`);
//! * [`study`]: many runs (tasks x algorithms x seeds) and their table;
//!   [`stats`]: quantiles, the exact Wilcoxon rank-sum test;
//! * [`report`]: figures and summary pages; [`analysis`]: archive profile,
//!   corrected metrics;
//! * [`serve`]: a run's archive served over zenoh (list, params, act).

pub mod analysis;
pub mod config;
pub mod export;
pub mod report;
pub mod run;
pub mod rundir;
pub mod serve;
pub mod stats;
pub mod study;
