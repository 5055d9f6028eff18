//! QD metrics of an archive: QD-score with the task's offset, coverage, max
//! and mean fitness; and the QD-score AUC over env steps.

use serde::{Deserialize, Serialize};

use crate::qd::archive::Archive;

/// One row of a run's metrics (one per generation): when, and the
/// archive's [`ArchiveStats`] then. Flat, as `metrics.csv` and
/// `metrics.jsonl` write it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub generation: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub qd_score: f64,
    pub coverage: f64,
    pub max_fitness: f64,
    pub mean_fitness: f64,
    pub archive_size: usize,
}

impl Metrics {
    /// The row of generation `generation`, after `env_steps` env steps and
    /// `wall_s` seconds, of an archive of `stats`.
    pub fn new(generation: u64, env_steps: u64, wall_s: f64, stats: ArchiveStats) -> Self {
        let ArchiveStats {
            qd_score,
            coverage,
            max_fitness,
            mean_fitness,
            archive_size,
        } = stats;
        Metrics {
            generation,
            env_steps,
            wall_s,
            qd_score,
            coverage,
            max_fitness,
            mean_fitness,
            archive_size,
        }
    }
}

/// An archive's QD metrics. QD-score and coverage are of its
/// [`Archive::cell_elites`]: a MAP-Elites archive's own cells; a Dominated
/// Novelty Search population as the MAP-Elites archive of its tessellation
/// (a CVT of as many cells as the population has slots) would keep it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArchiveStats {
    /// Sum over filled cells of (fitness + qd_offset), with `qd_offset =
    /// reward_offset * episode_len`; 0 when empty.
    pub qd_score: f64,
    /// Filled cells, in % of all cells.
    pub coverage: f64,
    /// Over all elites (DNS: the whole population); -inf when empty.
    pub max_fitness: f64,
    /// Over all elites; -inf when empty.
    pub mean_fitness: f64,
    /// Filled slots: cells (MAP-Elites), or the population's size (DNS).
    pub archive_size: usize,
}

/// The [`ArchiveStats`] of `archive`, its QD-score offset by `qd_offset` per elite.
pub fn archive_stats(archive: &Archive, qd_offset: f64) -> ArchiveStats {
    let cells = archive.cell_elites();
    let (mut qd, mut covered) = (0.0, 0usize);
    for e in cells.iter().flatten() {
        qd += e.fitness + qd_offset;
        covered += 1;
    }
    let (mut max, mut sum, mut n) = (f64::NEG_INFINITY, 0.0, 0usize);
    for (_, e) in archive.elites() {
        max = max.max(e.fitness);
        sum += e.fitness;
        n += 1;
    }
    let mean = if n == 0 {
        f64::NEG_INFINITY
    } else {
        sum / n as f64
    };
    ArchiveStats {
        qd_score: qd,
        coverage: 100.0 * covered as f64 / cells.len() as f64,
        max_fitness: max,
        mean_fitness: mean,
        archive_size: n,
    }
}

/// Area under QD-score against env steps, up to `budget` env steps
/// (trapezoids, starting from (0, 0)). The generation that crosses the
/// budget counts only up to it, its QD-score interpolated along the
/// segment: generations spend different numbers of steps (by algorithm and
/// by how soon episodes end), and integrating each run to its own last
/// step would credit the runs that overshoot most. A run that stopped short
/// of the budget (`max_generations`) is integrated to its last row.
pub fn qd_score_auc(rows: &[Metrics], budget: u64) -> f64 {
    let mut prev = (0u64, 0.0f64);
    let mut area = 0.0;
    for r in rows {
        if r.env_steps <= prev.0 {
            prev.1 = r.qd_score; // no steps spent: no area (or a corrupt row)
            continue;
        }
        if r.env_steps > budget {
            let part = (budget.saturating_sub(prev.0)) as f64;
            let at_budget = prev.1 + (r.qd_score - prev.1) * part / (r.env_steps - prev.0) as f64;
            area += part * (prev.1 + at_budget) / 2.0;
            break;
        }
        area += (r.env_steps - prev.0) as f64 * (r.qd_score + prev.1) / 2.0;
        prev = (r.env_steps, r.qd_score);
    }
    area
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qd::archive::{Elite, Tessellation};

    #[test]
    fn stats_of_a_hand_made_archive() {
        let mut a = Archive::new(Tessellation::Grid {
            cells: vec![4],
            low: vec![0.0],
            high: vec![1.0],
        });
        a.add(vec![
            Elite {
                params: vec![],
                fitness: -2.0,
                descriptor: vec![0.1],
                reset_seed: None,
            },
            Elite {
                params: vec![],
                fitness: 4.0,
                descriptor: vec![0.6],
                reset_seed: None,
            },
        ])
        .unwrap();
        assert_eq!(
            archive_stats(&a, 10.0),
            ArchiveStats {
                qd_score: 8.0 + 14.0,
                coverage: 50.0,
                max_fitness: 4.0,
                mean_fitness: 1.0,
                archive_size: 2
            }
        );
        let empty = Archive::new(Tessellation::Grid {
            cells: vec![2],
            low: vec![0.0],
            high: vec![1.0],
        });
        assert_eq!(archive_stats(&empty, 3.0).qd_score, 0.0);
    }

    /// A DNS population is measured on its tessellation: QD-score and
    /// coverage of the fittest per cell, fitness over the whole population.
    #[test]
    fn stats_of_a_population_are_those_of_its_fittest_per_cell() {
        let grid = Tessellation::Grid {
            cells: vec![4],
            low: vec![0.0],
            high: vec![1.0],
        };
        let mut a = Archive::dominated(grid, 2).unwrap();
        let e = |fitness: f64, d: f32| Elite {
            params: vec![],
            fitness,
            descriptor: vec![d],
            reset_seed: None,
        };
        // Two in cell 0 (fitness 1 and 3), one in cell 3 (fitness 2).
        a.add(vec![e(1.0, 0.1), e(3.0, 0.2), e(2.0, 0.9)]).unwrap();
        assert_eq!(
            archive_stats(&a, 10.0),
            ArchiveStats {
                qd_score: 13.0 + 12.0,
                coverage: 50.0,
                max_fitness: 3.0,
                mean_fitness: 2.0,
                archive_size: 3
            }
        );
    }

    #[test]
    fn auc_is_the_trapezoid_area() {
        let row = |s, q| Metrics {
            generation: 0,
            env_steps: s,
            wall_s: 0.0,
            qd_score: q,
            coverage: 0.0,
            max_fitness: 0.0,
            mean_fitness: 0.0,
            archive_size: 0,
        };
        // (0,0) -> (10, 2) -> (30, 4): 10 * 1 + 20 * 3 = 70.
        let rows = [row(10, 2.0), row(30, 4.0)];
        assert_eq!(qd_score_auc(&rows, 30), 70.0);
        // A run that stopped short of the budget: to its last row.
        assert_eq!(qd_score_auc(&rows, 100), 70.0);
        // Overshooting a budget of 20: the last segment up to 20 steps,
        // where the QD-score is 3: 10 * 1 + 10 * 2.5 = 35.
        assert_eq!(qd_score_auc(&rows, 20), 35.0);
        assert_eq!(qd_score_auc(&rows, 10), 10.0);
        // Rows that spend no steps add no area.
        assert_eq!(
            qd_score_auc(&[row(10, 2.0), row(10, 6.0), row(30, 4.0)], 30),
            10.0 + 20.0 * 5.0
        );
    }
}
