//! A run's random streams: one per generation, and the reset seeds of its
//! evaluations. Each stream is a pure function of the run's seed, so a
//! resumed run draws exactly what an uninterrupted one would.

use rand::Rng;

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

/// The same `n` reset seeds every generation of a run seeded `seed`
/// (`eval.reset = "fixed"`): batch position `i` always starts from one state.
pub fn fixed_reset_seeds(seed: u64, n: usize) -> Vec<u64> {
    // A stream of its own, apart from the generations' and the emitter's.
    (0..n as u64)
        .map(|i| seed_for(seed_for(seed, u64::MAX - 1), i))
        .collect()
}
