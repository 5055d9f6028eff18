//! The elite archive: storage of one elite per cell, separate from how a
//! descriptor maps to a cell ([`Tessellation`]: CVT centroids or a grid).
//!
//! [`Archive::add`] semantics, in full:
//! * each candidate goes to the cell its descriptor maps to;
//! * within one batch only the best candidate per cell competes (ties: the
//!   earliest in the batch wins);
//! * it replaces the occupant only if its fitness is strictly greater (an
//!   empty cell holds -inf); non-finite fitness is never added;
//! * statuses are computed against the archive as it was before the batch.

use serde::{Deserialize, Serialize};

/// What `add` did with one candidate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum AddStatus {
    NotAdded,
    /// Replaced a worse elite.
    Improved,
    /// Filled an empty cell.
    New,
}

/// One evaluated policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Elite {
    pub params: Vec<f32>,
    pub fitness: f64,
    pub descriptor: Vec<f32>,
    /// The reset seed of the episode that scored `fitness`: the policy run
    /// from it on the same task replays that episode exactly. Absent for
    /// runs made before it was recorded, and for re-evaluated (averaged) elites.
    #[serde(default)]
    pub reset_seed: Option<u64>,
}

pub use ccqd_schemas::archive::Tessellation;

/// One elite per cell.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Archive {
    pub tessellation: Tessellation,
    pub cells: Vec<Option<Elite>>,
}

impl Archive {
    pub fn new(tessellation: Tessellation) -> Self {
        let n = tessellation.num_cells();
        Archive {
            tessellation,
            cells: vec![None; n],
        }
    }

    pub fn num_cells(&self) -> usize {
        self.cells.len()
    }

    pub fn filled(&self) -> usize {
        self.cells.iter().filter(|c| c.is_some()).count()
    }

    pub fn elites(&self) -> impl Iterator<Item = (usize, &Elite)> {
        self.cells
            .iter()
            .enumerate()
            .filter_map(|(i, c)| c.as_ref().map(|e| (i, e)))
    }

    /// Inserts a batch; returns one status per candidate (see module docs).
    pub fn add(&mut self, batch: Vec<Elite>) -> Vec<AddStatus> {
        let mut statuses = vec![AddStatus::NotAdded; batch.len()];
        // Best candidate per cell in this batch (earliest wins ties).
        let mut best: std::collections::BTreeMap<usize, usize> = Default::default();
        for (i, e) in batch.iter().enumerate() {
            if !e.fitness.is_finite() || e.descriptor.len() != self.tessellation.dim() {
                continue;
            }
            let cell = self.tessellation.cell_of(&e.descriptor);
            match best.get(&cell) {
                Some(&j) if batch[j].fitness >= e.fitness => {}
                _ => {
                    best.insert(cell, i);
                }
            }
        }
        let mut batch: Vec<Option<Elite>> = batch.into_iter().map(Some).collect();
        for (cell, i) in best {
            let fitness = batch[i].as_ref().unwrap().fitness;
            let status = match &self.cells[cell] {
                None => AddStatus::New,
                Some(old) if fitness > old.fitness => AddStatus::Improved,
                Some(_) => AddStatus::NotAdded,
            };
            if status != AddStatus::NotAdded {
                self.cells[cell] = batch[i].take();
            }
            statuses[i] = status;
        }
        statuses
    }

    /// `n` filled cells, uniformly with replacement; empty when the archive is.
    pub fn sample<'a>(&'a self, rng: &mut impl rand::Rng, n: usize) -> Vec<&'a Elite> {
        self.sample_cells(rng, n)
            .into_iter()
            .filter_map(|c| self.cells[c].as_ref())
            .collect()
    }

    /// The indices of `n` filled cells, drawn as [`Archive::sample`] draws them.
    pub fn sample_cells(&self, rng: &mut impl rand::Rng, n: usize) -> Vec<usize> {
        let filled: Vec<usize> = self.elites().map(|(c, _)| c).collect();
        if filled.is_empty() {
            return Vec::new();
        }
        (0..n)
            .map(|_| filled[rng.random_range(0..filled.len())])
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn e(f: f64, d: f32) -> Elite {
        Elite {
            params: vec![f as f32],
            fitness: f,
            descriptor: vec![d],
            reset_seed: None,
        }
    }

    fn grid() -> Archive {
        Archive::new(Tessellation::Grid {
            cells: vec![4],
            low: vec![0.0],
            high: vec![1.0],
        })
    }

    #[test]
    fn empty_cells_take_anything_finite() {
        let mut a = grid();
        assert_eq!(
            a.add(vec![
                e(-1e9, 0.1),
                e(f64::NAN, 0.4),
                e(f64::NEG_INFINITY, 0.9)
            ]),
            vec![AddStatus::New, AddStatus::NotAdded, AddStatus::NotAdded]
        );
        assert_eq!(a.filled(), 1);
    }

    #[test]
    fn only_strict_improvements_replace() {
        let mut a = grid();
        a.add(vec![e(1.0, 0.1)]);
        assert_eq!(a.add(vec![e(1.0, 0.2)]), vec![AddStatus::NotAdded]);
        assert_eq!(a.cells[0].as_ref().unwrap().params, vec![1.0]);
        assert_eq!(a.add(vec![e(1.5, 0.2)]), vec![AddStatus::Improved]);
        assert_eq!(a.cells[0].as_ref().unwrap().descriptor, vec![0.2]);
    }

    #[test]
    fn within_a_batch_the_best_per_cell_competes_and_ties_go_to_the_first() {
        let mut a = grid();
        let s = a.add(vec![e(2.0, 0.1), e(3.0, 0.2), e(3.0, 0.15), e(0.5, 0.6)]);
        assert_eq!(
            s,
            vec![
                AddStatus::NotAdded,
                AddStatus::New,
                AddStatus::NotAdded,
                AddStatus::New
            ]
        );
        assert_eq!(a.cells[0].as_ref().unwrap().descriptor, vec![0.2]);
        // Statuses are against the archive before the batch: a cell filled
        // in this batch reports New, never Improved.
        let mut b = grid();
        assert_eq!(
            b.add(vec![e(1.0, 0.9), e(2.0, 0.95)]),
            vec![AddStatus::NotAdded, AddStatus::New]
        );
    }

    #[test]
    fn grid_cells_are_row_major_and_clipped() {
        let t = Tessellation::Grid {
            cells: vec![2, 3],
            low: vec![0.0, 0.0],
            high: vec![1.0, 1.0],
        };
        assert_eq!(t.cell_of(&[0.0, 0.0]), 0);
        assert_eq!(t.cell_of(&[0.0, 0.99]), 2);
        assert_eq!(t.cell_of(&[0.7, 0.5]), 4);
        assert_eq!(t.cell_of(&[5.0, -3.0]), 3);
        assert_eq!(t.cell_of(&[1.0, 1.0]), 5);
    }

    #[test]
    fn cvt_picks_the_nearest_centroid() {
        let t = Tessellation::Cvt {
            centroids: vec![vec![0.0, 0.0], vec![1.0, 0.0], vec![0.0, 1.0]],
        };
        assert_eq!(t.cell_of(&[0.9, 0.2]), 1);
        assert_eq!(t.cell_of(&[0.2, 0.6]), 2);
        assert_eq!(t.cell_of(&[0.1, 0.1]), 0);
    }

    #[test]
    fn elites_of_checkpoints_written_before_reset_seeds_were_recorded_still_load() {
        #[derive(Serialize)]
        struct OldElite {
            params: Vec<f32>,
            fitness: f64,
            descriptor: Vec<f32>,
        }
        let old = OldElite {
            params: vec![1.0],
            fitness: 2.0,
            descriptor: vec![0.5],
        };
        for bytes in [
            rmp_serde::to_vec_named(&old).unwrap(),
            rmp_serde::to_vec(&old).unwrap(),
        ] {
            let e: Elite = rmp_serde::from_slice(&bytes).unwrap();
            assert_eq!((e.fitness, e.reset_seed), (2.0, None));
        }
    }

    #[test]
    fn sampling_is_uniform_over_filled_cells() {
        use rand::SeedableRng;
        let mut a = grid();
        a.add(vec![e(1.0, 0.1), e(1.0, 0.9)]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let picks = a.sample(&mut rng, 4000);
        let first = picks.iter().filter(|p| p.descriptor == vec![0.1]).count();
        assert!((1800..2200).contains(&first), "{first}");
        assert!(grid().sample(&mut rng, 3).is_empty());
    }
}
