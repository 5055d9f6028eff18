//! Emitters propose offspring from the archive (the "ask" of ask/tell).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::archive::Archive;
use crate::variation::iso_line_dd;

pub trait Emitter {
    /// `n` offspring parameter vectors from `archive` (which is non-empty).
    fn ask(&mut self, archive: &Archive, n: usize, rng: &mut dyn rand::RngCore) -> Vec<Vec<f32>>;
}

/// Iso-LineDD between two uniformly drawn archive parents.
pub struct IsoLineEmitter {
    pub iso_sigma: f32,
    pub line_sigma: f32,
}

impl Emitter for IsoLineEmitter {
    fn ask(
        &mut self,
        archive: &Archive,
        n: usize,
        mut rng: &mut dyn rand::RngCore,
    ) -> Vec<Vec<f32>> {
        // Parents and one seed per offspring are drawn in order, then the
        // offspring are built in parallel: the same result on any core count.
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

/// The seed of generation `generation`'s random stream in a run seeded `seed`.
pub fn seed_for(seed: u64, generation: u64) -> u64 {
    let mut z = seed ^ generation.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Per-env reset seeds for one generation.
pub fn reset_seeds(rng: &mut impl Rng, n: usize) -> Vec<u64> {
    (0..n).map(|_| rng.random()).collect()
}
