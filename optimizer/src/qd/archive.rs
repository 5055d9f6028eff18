//! The elite archive: the slots that hold a run's elites, how candidates
//! compete for them ([`Competition`]), and how a descriptor maps to a cell
//! ([`Tessellation`]: CVT centroids or a grid).
//!
//! [`Archive::add`] semantics, in full:
//! * a batch with a descriptor of the wrong length or a non-finite one is
//!   refused whole, before anything changes; a non-finite fitness is never
//!   added;
//! * [`Competition::Cells`] (MAP-Elites): one slot per cell. Each
//!   candidate goes to the cell its descriptor maps to; within one batch
//!   only the best candidate per cell competes (ties: the earliest in the
//!   batch wins); it replaces the occupant only if its fitness is strictly
//!   greater (an empty cell holds -inf);
//! * [`Competition::Dominated`] (Dominated Novelty Search): a population of
//!   one slot per cell. The population and the batch compete together
//!   ([`crate::qd::dns`]); survivors keep their slots, and the offspring
//!   that survive take the freed slots in ascending order, in batch order.
//!   Per-slot state (CCQD's associations, PBT-ME's agents) so stays with
//!   its elite. The tessellation only measures the population
//!   ([`Archive::cell_elites`]);
//! * statuses are computed against the archive as it was before the batch.

use serde::{Deserialize, Serialize};

use crate::qd::dns;

/// What `add` did with one candidate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum AddStatus {
    NotAdded,
    /// Replaced a worse elite (DNS: took the slot of a dominated one).
    Improved,
    /// Filled an empty slot.
    New,
}

/// What `add` did with a batch: per candidate its status, and the slot it
/// entered (`None` when not added).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Added {
    pub statuses: Vec<AddStatus>,
    pub slots: Vec<Option<usize>>,
}

/// Why a batch was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ArchiveError {
    #[error("candidate {index} of the batch has {got} descriptor values; the archive's descriptors have {want}")]
    DescriptorLength {
        index: usize,
        got: usize,
        want: usize,
    },
    #[error("candidate {index} of the batch has a non-finite descriptor {descriptor:?}")]
    NonFiniteDescriptor { index: usize, descriptor: Vec<f32> },
    #[error(transparent)]
    Dns(#[from] dns::DnsError),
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

pub use ccqd_schemas::archive::{Competition, Tessellation};

/// The slots of a run's elites: one per cell of the tessellation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Archive {
    pub tessellation: Tessellation,
    /// MAP-Elites: cell `i`'s elite in slot `i`. DNS: the population, in
    /// no order of cells. (Checkpoints name the field `cells`.)
    #[serde(rename = "cells")]
    pub slots: Vec<Option<Elite>>,
    /// Absent in checkpoints of MAP-Elites archives (and in those written
    /// before DNS): `Cells`.
    #[serde(default, skip_serializing_if = "Competition::is_cells")]
    pub competition: Competition,
}

impl Archive {
    /// A MAP-Elites archive: one elite per cell of `tessellation`.
    pub fn new(tessellation: Tessellation) -> Self {
        let n = tessellation.num_cells();
        Archive {
            tessellation,
            slots: vec![None; n],
            competition: Competition::Cells,
        }
    }

    /// A Dominated Novelty Search population of one slot per cell of
    /// `tessellation` (which measures it), ranked by the `k` nearest fitter.
    pub fn dominated(tessellation: Tessellation, k: usize) -> Result<Self, ArchiveError> {
        dns::check_k(k, tessellation.num_cells())?;
        Ok(Archive {
            competition: Competition::Dominated { k },
            ..Archive::new(tessellation)
        })
    }

    /// Slots: the tessellation's cells (MAP-Elites) or the population's size (DNS).
    pub fn num_slots(&self) -> usize {
        self.slots.len()
    }

    pub fn filled(&self) -> usize {
        self.slots.iter().filter(|c| c.is_some()).count()
    }

    /// The filled slots and their elites.
    pub fn elites(&self) -> impl Iterator<Item = (usize, &Elite)> {
        self.slots
            .iter()
            .enumerate()
            .filter_map(|(i, c)| c.as_ref().map(|e| (i, e)))
    }

    /// The fittest elite of each cell of the tessellation: the archive's
    /// own slots under MAP-Elites; DNS's population as a MAP-Elites archive
    /// of its tessellation would keep it (ties: the earlier slot), which is
    /// what its QD-score and coverage measure.
    pub fn cell_elites(&self) -> Vec<Option<&Elite>> {
        match self.competition {
            Competition::Cells => self.slots.iter().map(Option::as_ref).collect(),
            Competition::Dominated { .. } => {
                let mut cells: Vec<Option<&Elite>> = vec![None; self.tessellation.num_cells()];
                for (_, e) in self.elites() {
                    let c = &mut cells[self.tessellation.cell_of(&e.descriptor)];
                    if c.is_none_or(|o| e.fitness > o.fitness) {
                        *c = Some(e);
                    }
                }
                cells
            }
        }
    }

    /// The cell each filled slot's elite is measured in: its own slot
    /// (MAP-Elites), or its descriptor's cell (DNS, where several may share one).
    pub fn cell_of_slot(&self, slot: usize, e: &Elite) -> usize {
        match self.competition {
            Competition::Cells => slot,
            Competition::Dominated { .. } => self.tessellation.cell_of(&e.descriptor),
        }
    }

    /// Offers a batch (module docs): per candidate its status and slot.
    pub fn add(&mut self, batch: Vec<Elite>) -> Result<Added, ArchiveError> {
        let want = self.tessellation.dim();
        for (index, e) in batch.iter().enumerate() {
            if e.descriptor.len() != want {
                return Err(ArchiveError::DescriptorLength {
                    index,
                    got: e.descriptor.len(),
                    want,
                });
            }
            if !e.descriptor.iter().all(|v| v.is_finite()) {
                return Err(ArchiveError::NonFiniteDescriptor {
                    index,
                    descriptor: e.descriptor.clone(),
                });
            }
        }
        Ok(match self.competition {
            Competition::Cells => self.add_to_cells(batch),
            Competition::Dominated { k } => {
                dns::check_k(k, self.num_slots())?;
                self.add_to_population(batch, k)
            }
        })
    }

    fn add_to_cells(&mut self, batch: Vec<Elite>) -> Added {
        let mut added = Added {
            statuses: vec![AddStatus::NotAdded; batch.len()],
            slots: vec![None; batch.len()],
        };
        // Best candidate per cell in this batch (earliest wins ties).
        let mut best: std::collections::BTreeMap<usize, usize> = Default::default();
        for (i, e) in batch.iter().enumerate() {
            if !e.fitness.is_finite() {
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
            let status = match &self.slots[cell] {
                None => AddStatus::New,
                Some(old) if fitness > old.fitness => AddStatus::Improved,
                Some(_) => AddStatus::NotAdded,
            };
            if status != AddStatus::NotAdded {
                self.slots[cell] = batch[i].take();
                added.slots[i] = Some(cell);
            }
            added.statuses[i] = status;
        }
        added
    }

    fn add_to_population(&mut self, batch: Vec<Elite>, k: usize) -> Added {
        let mut added = Added {
            statuses: vec![AddStatus::NotAdded; batch.len()],
            slots: vec![None; batch.len()],
        };
        // The candidates: the population in slot order, then the batch's finite.
        let members: Vec<usize> = self.elites().map(|(s, _)| s).collect();
        let offspring: Vec<usize> = (0..batch.len())
            .filter(|&i| batch[i].fitness.is_finite())
            .collect();
        let candidate = |c: usize| match c.checked_sub(members.len()) {
            None => self.slots[members[c]].as_ref().unwrap(),
            Some(o) => &batch[offspring[o]],
        };
        let n = members.len() + offspring.len();
        let fitness: Vec<f64> = (0..n).map(|c| candidate(c).fitness).collect();
        let descriptors: Vec<&[f32]> = (0..n).map(|c| candidate(c).descriptor.as_slice()).collect();
        let mut kept = vec![false; n];
        for c in dns::survivors(&fitness, &descriptors, k, self.num_slots()) {
            kept[c] = true;
        }
        // Freed slots: the empty ones and those of members that lost, ascending.
        let mut freed: Vec<usize> = (0..self.num_slots())
            .filter(|&s| self.slots[s].is_none())
            .chain(
                members
                    .iter()
                    .enumerate()
                    .filter(|&(c, _)| !kept[c])
                    .map(|(_, &s)| s),
            )
            .collect();
        freed.sort_unstable();
        let mut batch: Vec<Option<Elite>> = batch.into_iter().map(Some).collect();
        let entering = offspring
            .iter()
            .enumerate()
            .filter(|&(o, _)| kept[members.len() + o])
            .map(|(_, &i)| i);
        for (i, slot) in entering.zip(freed) {
            added.statuses[i] = match self.slots[slot] {
                None => AddStatus::New,
                Some(_) => AddStatus::Improved,
            };
            added.slots[i] = Some(slot);
            self.slots[slot] = batch[i].take();
        }
        added
    }

    /// `n` filled slots' elites, uniformly with replacement; empty when the archive is.
    pub fn sample<'a>(&'a self, rng: &mut impl rand::Rng, n: usize) -> Vec<&'a Elite> {
        self.sample_slots(rng, n)
            .into_iter()
            .filter_map(|c| self.slots[c].as_ref())
            .collect()
    }

    /// The indices of `n` filled slots, drawn as [`Archive::sample`] draws them.
    pub fn sample_slots(&self, rng: &mut impl rand::Rng, n: usize) -> Vec<usize> {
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
            ])
            .unwrap()
            .statuses,
            vec![AddStatus::New, AddStatus::NotAdded, AddStatus::NotAdded]
        );
        assert_eq!(a.filled(), 1);
    }

    #[test]
    fn only_strict_improvements_replace() {
        let mut a = grid();
        a.add(vec![e(1.0, 0.1)]).unwrap();
        let same = a.add(vec![e(1.0, 0.2)]).unwrap();
        assert_eq!(
            (same.statuses, same.slots),
            (vec![AddStatus::NotAdded], vec![None])
        );
        assert_eq!(a.slots[0].as_ref().unwrap().params, vec![1.0]);
        let better = a.add(vec![e(1.5, 0.2)]).unwrap();
        assert_eq!(
            (better.statuses, better.slots),
            (vec![AddStatus::Improved], vec![Some(0)])
        );
        assert_eq!(a.slots[0].as_ref().unwrap().descriptor, vec![0.2]);
    }

    #[test]
    fn within_a_batch_the_best_per_cell_competes_and_ties_go_to_the_first() {
        let mut a = grid();
        let s = a
            .add(vec![e(2.0, 0.1), e(3.0, 0.2), e(3.0, 0.15), e(0.5, 0.6)])
            .unwrap()
            .statuses;
        assert_eq!(
            s,
            vec![
                AddStatus::NotAdded,
                AddStatus::New,
                AddStatus::NotAdded,
                AddStatus::New
            ]
        );
        assert_eq!(a.slots[0].as_ref().unwrap().descriptor, vec![0.2]);
        // Statuses are against the archive before the batch: a cell filled
        // in this batch reports New, never Improved.
        let mut b = grid();
        assert_eq!(
            b.add(vec![e(1.0, 0.9), e(2.0, 0.95)]).unwrap().statuses,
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
        a.add(vec![e(1.0, 0.1), e(1.0, 0.9)]).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let picks = a.sample(&mut rng, 4000);
        let first = picks.iter().filter(|p| p.descriptor == vec![0.1]).count();
        assert!((1800..2200).contains(&first), "{first}");
        assert!(grid().sample(&mut rng, 3).is_empty());
    }
    /// A batch with a descriptor of the wrong length or a non-finite one is
    /// refused whole, naming the candidate, and changes nothing.
    #[test]
    fn bad_descriptors_refuse_the_batch_before_anything_changes() {
        for mut a in [grid(), dns(2)] {
            let before = a.clone();
            let mut short = e(1.0, 0.5);
            short.descriptor.clear();
            let err = a.add(vec![e(3.0, 0.1), short]).unwrap_err().to_string();
            assert!(
                err.contains("candidate 1") && err.contains("0 descriptor values"),
                "{err}"
            );
            for bad in [f32::NAN, f32::INFINITY] {
                let err = a
                    .add(vec![e(3.0, 0.1), e(1.0, bad)])
                    .unwrap_err()
                    .to_string();
                assert!(
                    err.contains("candidate 1") && err.contains("non-finite"),
                    "{err}"
                );
            }
            assert_eq!(a, before);
        }
    }

    /// A DNS population of 4 slots (k = 2) on the grid, worked by hand.
    fn dns(k: usize) -> Archive {
        Archive::dominated(grid().tessellation, k).unwrap()
    }

    #[test]
    fn a_population_fills_its_slots_then_keeps_the_least_dominated() {
        let mut a = dns(1);
        // Four fill the four slots, whatever their cells (two share cell 0).
        let first = a
            .add(vec![e(5.0, 0.05), e(4.0, 0.1), e(1.0, 0.6), e(2.0, 0.9)])
            .unwrap();
        assert_eq!(first.statuses, vec![AddStatus::New; 4]);
        assert_eq!(first.slots, vec![Some(0), Some(1), Some(2), Some(3)]);
        // k = 1, distance to the nearest fitter or equal:
        //   slot 0 (f 5, at 0.05): none fitter -> +inf
        //   slot 1 (f 4, at 0.10): 0.05 from slot 0
        //   slot 2 (f 1, at 0.60): 0.2 from the offspring at 0.4 (f 3)
        //   slot 3 (f 2, at 0.90): 0.5 from the offspring at 0.4
        //   offspring (f 3, at 0.40): 0.3 from slot 1
        //   offspring (f 0, at 0.12): 0.02 from slot 1
        // The four best: slot 0, slot 3, the offspring at 0.4, slot 2. Slot 1
        // is dominated (close to a fitter one) and goes; the offspring at 0.4
        // takes its slot; the one at 0.12 is not added.
        let second = a.add(vec![e(3.0, 0.4), e(0.0, 0.12)]).unwrap();
        assert_eq!(
            second.statuses,
            vec![AddStatus::Improved, AddStatus::NotAdded]
        );
        assert_eq!(second.slots, vec![Some(1), None]);
        let held: Vec<f64> = a
            .slots
            .iter()
            .map(|s| s.as_ref().unwrap().fitness)
            .collect();
        assert_eq!(held, vec![5.0, 3.0, 1.0, 2.0]);
        // Measured on the grid: cells 0, 1, 2, 3 hold 5, 3 (at 0.4), 1 (at 0.6), 2.
        let cells: Vec<Option<f64>> = a
            .cell_elites()
            .iter()
            .map(|c| c.map(|e| e.fitness))
            .collect();
        assert_eq!(cells, vec![Some(5.0), Some(3.0), Some(1.0), Some(2.0)]);
        assert_eq!(a.cell_of_slot(1, a.slots[1].as_ref().unwrap()), 1);
    }

    /// A population whose solutions crowd one cell: all are kept (it has
    /// room), the cell view keeps the fittest, and a non-finite fitness
    /// never enters.
    #[test]
    fn a_crowded_population_is_measured_by_its_fittest_per_cell() {
        let mut a = dns(2);
        let added = a
            .add(vec![
                e(1.0, 0.01),
                e(3.0, 0.02),
                e(2.0, 0.03),
                e(f64::NAN, 0.5),
            ])
            .unwrap();
        assert_eq!(added.slots, vec![Some(0), Some(1), Some(2), None]);
        let cells: Vec<Option<f64>> = a
            .cell_elites()
            .iter()
            .map(|c| c.map(|e| e.fitness))
            .collect();
        assert_eq!(cells, vec![Some(3.0), None, None, None]);
        assert_eq!(a.filled(), 3);
    }

    #[test]
    fn a_population_needs_k_below_its_size() {
        let err = Archive::dominated(grid().tessellation, 4)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("4 solutions") && err.contains("k = 4"),
            "{err}"
        );
        // A checkpoint edited to an impossible k is refused at the next add.
        let mut a = dns(1);
        a.competition = Competition::Dominated { k: 9 };
        assert!(a
            .add(vec![e(1.0, 0.1)])
            .unwrap_err()
            .to_string()
            .contains("k = 9"));
    }

    /// MAP-Elites archives checkpoint as before DNS (no `competition`
    /// key); populations keep theirs.
    #[test]
    fn only_populations_record_their_competition() {
        let bytes = rmp_serde::to_vec_named(&grid()).unwrap();
        #[derive(Serialize)]
        struct Before {
            tessellation: Tessellation,
            cells: Vec<Option<Elite>>,
        }
        let before = Before {
            tessellation: grid().tessellation,
            cells: vec![None; 4],
        };
        assert_eq!(bytes, rmp_serde::to_vec_named(&before).unwrap());
        let p = dns(2);
        let back: Archive = rmp_serde::from_slice(&rmp_serde::to_vec_named(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }
}
