//! CVT centroids: k-means (k-means++ seeding, at most 300 iterations, stop
//! when the summed squared centre shift is <= 1e-4, an empty cluster
//! re-seeded with a random sample) over uniform samples of `[0, 1]^d`,
//! rescaled to the descriptor bounds. Seeded; cached on disk per
//! (k, d, samples, seed) since they are identical for every run.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Parameters of a CVT; the cache key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CvtSpec {
    pub k: usize,
    pub dim: usize,
    pub samples: usize,
    pub seed: u64,
}

fn nearest(centres: &[f32], dim: usize, x: &[f32]) -> (usize, f32) {
    let mut best = (0, f32::INFINITY);
    for (k, c) in centres.chunks_exact(dim).enumerate() {
        let d: f32 = c.iter().zip(x).map(|(a, b)| (a - b) * (a - b)).sum();
        if d < best.1 {
            best = (k, d);
        }
    }
    best
}

/// Centroids in `[0, 1]^d`, `k` of them.
pub fn kmeans_unit(spec: CvtSpec) -> Vec<Vec<f32>> {
    let CvtSpec {
        k,
        dim,
        samples,
        seed,
    } = spec;
    assert!(
        k >= 1 && dim >= 1 && samples >= k,
        "need samples >= k >= 1 and dim >= 1"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f32> = (0..samples * dim).map(|_| rng.random::<f32>()).collect();
    let point = |i: usize| &x[i * dim..(i + 1) * dim];
    // k-means++ seeding.
    let mut centres = Vec::with_capacity(k * dim);
    centres.extend_from_slice(point(rng.random_range(0..samples)));
    let mut d2: Vec<f32> = (0..samples)
        .into_par_iter()
        .map(|i| nearest(&centres, dim, point(i)).1)
        .collect();
    while centres.len() < k * dim {
        let total: f64 = d2.iter().map(|&v| v as f64).sum();
        let mut target = rng.random::<f64>() * total;
        let mut pick = samples - 1;
        for (i, &v) in d2.iter().enumerate() {
            target -= v as f64;
            if target <= 0.0 {
                pick = i;
                break;
            }
        }
        let c = point(pick).to_vec();
        d2.par_iter_mut().enumerate().for_each(|(i, v)| {
            let d: f32 = c.iter().zip(point(i)).map(|(a, b)| (a - b) * (a - b)).sum();
            *v = v.min(d);
        });
        centres.extend_from_slice(&c);
    }
    // Lloyd iterations.
    for _ in 0..300 {
        let assign: Vec<usize> = (0..samples)
            .into_par_iter()
            .map(|i| nearest(&centres, dim, point(i)).0)
            .collect();
        let mut sums = vec![0.0f64; k * dim];
        let mut counts = vec![0usize; k];
        for (i, &a) in assign.iter().enumerate() {
            counts[a] += 1;
            for j in 0..dim {
                sums[a * dim + j] += x[i * dim + j] as f64;
            }
        }
        let mut shift = 0.0f64;
        for c in 0..k {
            let new: Vec<f32> = if counts[c] == 0 {
                point(rng.random_range(0..samples)).to_vec()
            } else {
                (0..dim)
                    .map(|j| (sums[c * dim + j] / counts[c] as f64) as f32)
                    .collect()
            };
            for j in 0..dim {
                shift += ((new[j] - centres[c * dim + j]) as f64).powi(2);
                centres[c * dim + j] = new[j];
            }
        }
        if shift <= 1e-4 {
            break;
        }
    }
    centres.chunks_exact(dim).map(|c| c.to_vec()).collect()
}

/// The cache directory: `$CCQD_CACHE`, else `$XDG_CACHE_HOME/ccqd`, else `~/.cache/ccqd`.
pub fn cache_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("CCQD_CACHE") {
        return PathBuf::from(p);
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir);
    base.join("ccqd")
}

/// Unit-cube centroids, from the cache in `dir` when present (written
/// atomically when computed).
pub fn cached_kmeans_unit(spec: CvtSpec, dir: &Path) -> Vec<Vec<f32>> {
    let path = dir.join(format!(
        "cvt-k{}-d{}-n{}-s{}.json",
        spec.k, spec.dim, spec.samples, spec.seed
    ));
    if let Ok(text) = std::fs::read_to_string(&path) {
        if let Ok(c) = serde_json::from_str::<Vec<Vec<f32>>>(&text) {
            if c.len() == spec.k && c.iter().all(|v| v.len() == spec.dim) {
                return c;
            }
        }
    }
    let c = kmeans_unit(spec);
    if std::fs::create_dir_all(dir).is_ok() {
        let tmp = path.with_extension(format!("tmp{}", std::process::id()));
        if std::fs::write(&tmp, serde_json::to_string(&c).unwrap()).is_ok() {
            let _ = std::fs::rename(&tmp, &path);
        }
    }
    c
}

/// Rescales unit-cube centroids to `[low, high]`.
pub fn rescale(unit: &[Vec<f32>], low: &[f64], high: &[f64]) -> Vec<Vec<f32>> {
    unit.iter()
        .map(|c| {
            c.iter()
                .enumerate()
                .map(|(j, &u)| (low[j] + u as f64 * (high[j] - low[j])) as f32)
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kmeans_is_deterministic_per_seed_and_covers_the_cube() {
        let spec = CvtSpec {
            k: 16,
            dim: 2,
            samples: 4000,
            seed: 3,
        };
        let a = kmeans_unit(spec);
        assert_eq!(a, kmeans_unit(spec));
        assert_ne!(a, kmeans_unit(CvtSpec { seed: 4, ..spec }));
        assert_eq!(a.len(), 16);
        // Centroids spread over the square: each quadrant holds about a quarter.
        for (qx, qy) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            let n = a
                .iter()
                .filter(|c| ((c[0] > 0.5) as i32, (c[1] > 0.5) as i32) == (qx, qy))
                .count();
            assert!((2..=6).contains(&n), "quadrant {qx},{qy}: {n}");
        }
    }

    #[test]
    fn one_dimension_gives_evenly_spaced_centroids() {
        let mut c: Vec<f32> = kmeans_unit(CvtSpec {
            k: 4,
            dim: 1,
            samples: 20000,
            seed: 0,
        })
        .into_iter()
        .map(|v| v[0])
        .collect();
        c.sort_by(|a, b| a.partial_cmp(b).unwrap());
        for (got, want) in c.iter().zip([0.125, 0.375, 0.625, 0.875]) {
            // Lloyd stops once the summed squared shift is <= 1e-4, a little short of the fixed point.
            assert!((got - want).abs() < 0.05, "{c:?}");
        }
    }

    #[test]
    fn the_cache_returns_what_was_computed() {
        let dir = std::env::temp_dir().join(format!("ccqd-cvt-test-{}", std::process::id()));
        let spec = CvtSpec {
            k: 8,
            dim: 3,
            samples: 1000,
            seed: 1,
        };
        let a = cached_kmeans_unit(spec, &dir);
        let b = cached_kmeans_unit(spec, &dir);
        assert_eq!(a, b);
        assert_eq!(
            rescale(&[vec![0.0, 0.5, 1.0]], &[-1.0, -1.0, 0.0], &[1.0, 1.0, 2.0]),
            vec![vec![-1.0, 0.0, 2.0]]
        );
        let _ = std::fs::remove_dir_all(dir);
    }
}
