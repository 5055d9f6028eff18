//! QD-PG's archive of visited state descriptors and the novelty reward it
//! gives (Pierrot et al. 2022; QDax's `containers/archive.py`):
//!
//! * insert: a state descriptor enters when its nearest neighbour, among
//!   the archive as it was before the batch and among the batch's earlier
//!   entrants, is farther than `threshold` (strictly); once `max_size`
//!   points are held, a new one overwrites the oldest (FIFO);
//! * novelty of `q`: `scale * mean of the squared distances to its k
//!   nearest archive points`.
//!
//! One deviation, on purpose: QDax pads the empty rows of a part-filled
//! archive with the largest f32, so while fewer than `k` points are held
//! every novelty is about 1e38 or infinite. On binary per-step features
//! (feet contact) the archive never holds more than `2^d` points, so with
//! QDax's `k = 5` the diversity critic's rewards would overflow forever.
//! Here the mean runs over the `min(k, len)` points held.
//!
//! The candidates of a batch are a generation's valid steps in the
//! evaluator's order (step-major, envs ascending); QDax offers its steps
//! env-major and includes the padding steps after an episode's end. With
//! continuous state descriptors that order can change which of two close
//! candidates of one batch enters.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::nn::params::serde_bytes_f32;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoveltyArchive {
    pub dim: usize,
    pub max_size: usize,
    pub threshold: f32,
    pub k: usize,
    pub scale: f32,
    /// Slot the next point overwrites once the archive is full.
    next: usize,
    /// `[len, dim]` row-major.
    #[serde(with = "serde_bytes_f32")]
    points: Vec<f32>,
}

fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

impl NoveltyArchive {
    pub fn new(dim: usize, max_size: usize, threshold: f32, k: usize, scale: f32) -> Self {
        assert!(
            dim > 0 && max_size > 0 && k > 0,
            "a novelty archive needs dim, size and k"
        );
        NoveltyArchive {
            dim,
            max_size,
            threshold,
            k,
            scale,
            next: 0,
            points: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.points.len() / self.dim
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn points(&self) -> impl Iterator<Item = &[f32]> {
        self.points.chunks(self.dim)
    }

    /// Whether some row of `rows` lies within the threshold of `x`.
    fn near(&self, rows: &[f32], x: &[f32]) -> bool {
        let t2 = self.threshold * self.threshold;
        rows.chunks(self.dim).any(|p| squared_distance(p, x) <= t2)
    }

    /// Offers a batch of state descriptors (`[n, dim]` row-major) in order;
    /// returns how many entered.
    pub fn insert(&mut self, descs: &[f32]) -> usize {
        assert_eq!(
            descs.len() % self.dim,
            0,
            "state descriptors of the archive's width"
        );
        // Candidates far from the archive as it was before the batch (the
        // expensive test, in parallel), then the sequential test against the
        // batch's earlier entrants.
        let before = &self.points;
        let far: Vec<bool> = descs
            .par_chunks(self.dim)
            .map(|x| !self.near(before, x))
            .collect();
        let mut entrants: Vec<f32> = Vec::new();
        for (x, far) in descs.chunks(self.dim).zip(far) {
            if far && !self.near(&entrants, x) {
                entrants.extend_from_slice(x);
            }
        }
        let d = self.dim;
        for x in entrants.chunks(d) {
            if self.len() < self.max_size {
                self.points.extend_from_slice(x);
            } else {
                self.points[self.next * d..(self.next + 1) * d].copy_from_slice(x);
                self.next = (self.next + 1) % self.max_size;
            }
        }
        entrants.len() / d
    }

    /// The novelty of one state descriptor (0 while the archive is empty).
    pub fn novelty(&self, q: &[f32]) -> f32 {
        let k = self.k.min(self.len());
        if k == 0 {
            return 0.0;
        }
        // The k smallest squared distances, kept sorted (k is small).
        let mut best: Vec<f32> = Vec::with_capacity(k + 1);
        for p in self.points() {
            let d = squared_distance(p, q);
            if best.len() == k && d >= best[k - 1] {
                continue;
            }
            let at = best.partition_point(|&b| b <= d);
            best.insert(at, d);
            best.truncate(k);
        }
        self.scale * best.iter().sum::<f32>() / k as f32
    }

    /// The novelty of each of `[n, dim]` state descriptors, in parallel.
    pub fn novelties(&self, descs: &[f32]) -> Vec<f32> {
        descs
            .par_chunks(self.dim)
            .map(|q| self.novelty(q))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entrants_must_be_farther_than_the_threshold_from_the_archive_and_each_other() {
        let mut a = NoveltyArchive::new(2, 10, 0.5, 2, 1.0);
        assert_eq!(a.insert(&[0.0, 0.0, 0.3, 0.0, 1.0, 0.0, 1.2, 0.0]), 2);
        let held: Vec<&[f32]> = a.points().collect();
        assert_eq!(held, vec![&[0.0, 0.0][..], &[1.0, 0.0][..]]);
        // Exactly at the threshold is not farther.
        assert_eq!(a.insert(&[1.5, 0.0]), 0);
        assert_eq!(a.insert(&[1.5001, 0.0]), 1);
    }

    #[test]
    fn a_full_archive_overwrites_its_oldest_points() {
        let mut a = NoveltyArchive::new(1, 3, 0.1, 1, 1.0);
        a.insert(&[0.0, 1.0, 2.0, 3.0, 4.0]);
        let held: Vec<f32> = a.points().map(|p| p[0]).collect();
        assert_eq!(held, vec![3.0, 4.0, 2.0]);
        a.insert(&[5.0]);
        let held: Vec<f32> = a.points().map(|p| p[0]).collect();
        assert_eq!(held, vec![3.0, 4.0, 5.0]);
    }

    #[test]
    fn novelty_is_the_scaled_mean_squared_distance_to_the_k_nearest() {
        // A hand-made archive of five points on a line.
        let mut a = NoveltyArchive::new(1, 100, 0.1, 3, 2.0);
        a.insert(&[0.0, 1.0, 2.0, 4.0, 8.0]);
        // From 1.5: distances 0.5, 0.5, 1.5, 2.5, 6.5; the 3 nearest give
        // (0.25 + 0.25 + 2.25) / 3, times 2.
        assert!((a.novelty(&[1.5]) - 2.0 * 2.75 / 3.0).abs() < 1e-6);
        // From an archive point its own 0 counts, as in QDax: 0, 2 and 3 away.
        assert!((a.novelty(&[4.0]) - 2.0 * (0.0 + 4.0 + 9.0) / 3.0).abs() < 1e-6);
        assert_eq!(
            a.novelties(&[1.5, 4.0]),
            vec![a.novelty(&[1.5]), a.novelty(&[4.0])]
        );
        // Fewer points than k: the mean over those held, never an overflow.
        let mut b = NoveltyArchive::new(1, 100, 0.1, 5, 1.0);
        assert_eq!(b.novelty(&[1.0]), 0.0);
        b.insert(&[0.0, 1.0]);
        assert_eq!(b.novelty(&[1.0]), 0.5);
        assert_eq!(b.novelty(&[0.0]), 0.5);
    }

    #[test]
    fn round_trips_through_msgpack() {
        let mut a = NoveltyArchive::new(2, 2, 0.1, 5, 1.0);
        a.insert(&[0.0, 0.0, 1.0, 1.0, 2.0, 2.0]);
        let bytes = rmp_serde::to_vec_named(&a).unwrap();
        assert_eq!(rmp_serde::from_slice::<NoveltyArchive>(&bytes).unwrap(), a);
    }
}
