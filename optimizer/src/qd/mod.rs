//! Quality-Diversity's own pieces, shared by every algorithm.
//!
//! * [`archive`]: one elite per cell of a CVT or grid tessellation; [`cvt`]:
//!   its seeded k-means centroids, cached;
//! * [`variation`]: Iso-LineDD; [`novelty`]: the archive of visited state
//!   descriptors (QD-PG's novelty reward);
//! * [`emitter`]: the ask/tell trait every algorithm implements;
//! * [`mapelites`]: the generation loop (ask, evaluate, insert, tell);
//! * [`metrics`]: QD-score, coverage, fitness, AUC.

pub mod archive;
pub mod cvt;
pub mod dns;
pub mod emitter;
pub mod mapelites;
pub mod metrics;
pub mod novelty;
pub mod seeds;
pub mod variation;
