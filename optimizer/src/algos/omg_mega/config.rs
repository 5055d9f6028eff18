//! OMG-MEGA's settings (`omg.*`).

use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, Composition, Context, Invalid};

/// OMG-MEGA's counts. Its arborescence steps and rate, critic steps and
/// replay capacity are PGA-ME's (`pga.*`), its TD3 settings `td3.*`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OmgMegaConfig {
    /// Gradient-arborescence offspring per generation, the greedy actor
    /// included when `greedy`; the rest of `me.batch_size` is Iso-LineDD.
    pub offspring: usize,
    /// Offer the greedy actor as one of them.
    pub greedy: bool,
}

impl Default for OmgMegaConfig {
    /// The paper's: half of 100 offspring, as PGA-ME.
    fn default() -> Self {
        OmgMegaConfig {
            offspring: 50,
            greedy: true,
        }
    }
}

impl OmgMegaConfig {
    /// (Iso-LineDD, arborescence, greedy) offspring in a batch of `batch`:
    /// the greedy actor is one of `offspring`.
    pub fn composition(&self, batch: usize) -> Composition {
        let greedy = self.greedy as usize;
        Composition::of(batch, self.offspring - greedy, greedy)
    }

    pub fn validate(&self, run: &Context) -> Result<(), Invalid> {
        ensure(
            !run.active
                || (self.offspring <= run.batch_size && (!self.greedy || self.offspring > 0)),
            "omg.offspring",
            || {
                format!(
                    "{} (greedy {}, me.batch_size {})",
                    self.offspring, self.greedy, run.batch_size
                )
            },
            "at most me.batch_size, and at least 1 (the greedy actor) when greedy",
        )
    }
}
