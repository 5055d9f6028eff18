//! QD-PG's settings (`qdpg.*`).

use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, Context, Invalid};

/// QD-PG's counts and novelty reward. Its PG steps and rate, critic steps
/// and replay capacity are PGA-ME's (`pga.*`), its TD3 settings `td3.*`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QdPgConfig {
    /// Quality PG offspring per generation (through the fitness critic),
    /// the quality greedy actor included when `greedy`.
    pub quality_offspring: usize,
    /// Diversity PG offspring per generation (through the novelty critic),
    /// the diversity greedy actor included when `greedy`. The rest of
    /// `me.batch_size` is Iso-LineDD.
    pub diversity_offspring: usize,
    /// Offer each critic's greedy actor as one of its offspring.
    pub greedy: bool,
    /// Novelty: the nearest state descriptors averaged over.
    pub novelty_k: usize,
    /// Novelty: the factor on the mean squared distance.
    pub novelty_scale: f32,
    /// A state descriptor enters the state archive farther than this from every one held.
    pub state_threshold: f32,
    /// State descriptors held (FIFO beyond).
    pub state_archive_size: usize,
}

impl Default for QdPgConfig {
    /// The paper's and QDax's values (a third of 100 offspring each).
    fn default() -> Self {
        QdPgConfig {
            quality_offspring: 34,
            diversity_offspring: 33,
            greedy: true,
            novelty_k: 5,
            novelty_scale: 1.0,
            state_threshold: 0.1,
            state_archive_size: 10000,
        }
    }
}

impl QdPgConfig {
    pub fn validate(&self, run: &Context) -> Result<(), Invalid> {
        ensure(
            self.novelty_k > 0 && self.state_archive_size > 0,
            "qdpg.novelty_k",
            || {
                format!(
                    "{} / state_archive_size {}",
                    self.novelty_k, self.state_archive_size
                )
            },
            "both at least 1",
        )?;
        ensure(
            self.novelty_scale >= 0.0
                && self.novelty_scale.is_finite()
                && self.state_threshold >= 0.0
                && self.state_threshold.is_finite(),
            "qdpg.state_threshold",
            || {
                format!(
                    "{} / novelty_scale {}",
                    self.state_threshold, self.novelty_scale
                )
            },
            "both finite and >= 0",
        )?;
        let (q, d) = (self.quality_offspring, self.diversity_offspring);
        ensure(
            !run.active || (q + d <= run.batch_size && (!self.greedy || (q > 0 && d > 0))),
            "qdpg.quality_offspring",
            || {
                format!(
                    "{q} + diversity_offspring {d} (greedy {}, me.batch_size {})",
                    self.greedy, run.batch_size
                )
            },
            "together at most me.batch_size, and each at least 1 (its greedy actor) when greedy",
        )
    }
}
