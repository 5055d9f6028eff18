//! MAP-Elites (Mouret & Clune 2015; spec section 2): Iso-LineDD between
//! two uniformly drawn archive parents, and nothing learned. The first
//! generation is `me.init_size` random policies.
//!
//! # What a generation does
//!
//! * ask: `me.batch_size` offspring. Each draws two parents `x1`, `x2`
//!   uniformly, with replacement, from the filled cells, and is
//!   `x1 + iso_sigma * N(0, I) + line_sigma * n * (x2 - x1)`, with one
//!   `n ~ N(0, 1)` per offspring and no clipping.
//! * tell: nothing; the emitter has no state.
//!
//! # Deviations from QDax
//!
//! None known. Checked against QDax 0.5's `MixingEmitter` with
//! `isoline_variation` (`qdax/core/emitters/standard_emitters.py`,
//! `qdax/core/emitters/mutation_operators.py`): parents uniform with
//! replacement over filled cells (`MapElitesRepertoire.select`), one line
//! noise per offspring, iso noise per parameter, no clipping (`minval`
//! and `maxval` unset). QDax draws all first parents, then all second
//! parents; here the pairs are drawn in turn. The distribution is the same.
//!
//! # Deviations from the official code
//!
//! None known. The official CCQD code runs QDax 0.2.2's `MixingEmitter`
//! with `isoline_variation`, `iso_sigma` 0.005 and `line_sigma` 0.05
//! (`src/main.py`, `src/config/algo_config.py`). That operator is the same
//! in QDax 0.2.2 and 0.5.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, Invalid};
use crate::algos::{registered, RunEmitter, Setup};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError};
use crate::qd::variation::iso_line_dd;

/// MAP-Elites' settings (`me.*`); every algorithm's batch is `batch_size`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeConfig {
    /// Offspring per generation.
    pub batch_size: usize,
    /// Random policies in the first generation.
    pub init_size: usize,
    pub iso_sigma: f32,
    pub line_sigma: f32,
}

impl MeConfig {
    pub fn validate(&self) -> Result<(), Invalid> {
        ensure(
            self.batch_size > 0 && self.init_size > 0,
            "me.batch_size",
            || format!("{} (init_size {})", self.batch_size, self.init_size),
            "both at least 1",
        )?;
        let (iso, line) = (self.iso_sigma, self.line_sigma);
        ensure(
            iso >= 0.0 && line >= 0.0 && iso.is_finite() && line.is_finite(),
            "me.iso_sigma",
            || format!("{iso} / line_sigma {line}"),
            "finite and >= 0",
        )
    }
}

/// MAP-Elites' emitter: Iso-LineDD varies flat parameters, any network's.
pub fn emitter(s: &Setup) -> Result<RunEmitter, EmitterError> {
    Ok(registered(IsoLineEmitter::from_config(s.config.me)))
}

/// Iso-LineDD between two uniformly drawn archive parents (MAP-Elites).
pub struct IsoLineEmitter {
    pub batch_size: usize,
    pub iso_sigma: f32,
    pub line_sigma: f32,
}

impl IsoLineEmitter {
    /// MAP-Elites' operator as the config sets it (`me.*`).
    pub fn from_config(me: &MeConfig) -> Self {
        IsoLineEmitter {
            batch_size: me.batch_size,
            iso_sigma: me.iso_sigma,
            line_sigma: me.line_sigma,
        }
    }

    /// `n` Iso-LineDD offspring of uniform parent pairs. Parents and one
    /// seed per offspring are drawn in order, then the offspring are built
    /// in parallel: the same result on any core count.
    pub fn offspring(
        &self,
        archive: &Archive,
        n: usize,
        mut rng: &mut ChaCha8Rng,
    ) -> Vec<Vec<f32>> {
        let jobs: Vec<(&[f32], &[f32], u64)> = (0..n)
            .map(|_| {
                let p = archive.sample(&mut rng, 2);
                (
                    p[0].params.as_slice(),
                    p[1].params.as_slice(),
                    rng.random::<u64>(),
                )
            })
            .collect();
        let (iso, line) = (self.iso_sigma, self.line_sigma);
        jobs.into_par_iter()
            .map(|(x1, x2, seed)| {
                iso_line_dd(x1, x2, iso, line, &mut ChaCha8Rng::seed_from_u64(seed))
            })
            .collect()
    }
}

impl Emitter for IsoLineEmitter {
    /// Iso-LineDD learns nothing.
    type State = ();

    fn init_state(&self, _rng: &mut ChaCha8Rng) {}

    fn ask(
        &self,
        _state: &mut (),
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        Ok(self.offspring(archive, self.batch_size, rng))
    }
}
