//! Post-hoc analyses of a final archive (the paper's appendix):
//!
//! * the archive profile: how many elites reach each fitness threshold;
//! * corrected metrics: every elite re-evaluated `n` times with fresh reset
//!   noise, its mean fitness and mean descriptor refilled into an empty
//!   archive of the same cells (an elite may move cell, or lose it to
//!   another), and the metrics of that archive. A lucky single evaluation
//!   no longer counts;
//! * rerun: elites run again from the reset seeds that scored them, which
//!   reproduces their episodes exactly on the same task.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::algos::ccqd::reps::usage;
use crate::eval::evaluator::{EvalError, Evaluator};
use crate::qd::archive::{Archive, Competition, Elite};
use crate::qd::metrics::{archive_stats, ArchiveStats};
use crate::qd::seeds::reset_seeds;
use crate::runs::rundir::{archive_elites, ArchiveFile};

/// `(threshold, elites with fitness >= threshold)` at `points` thresholds
/// evenly spaced from the lowest to the highest elite fitness.
pub fn archive_profile(fitness: &[f64], points: usize) -> Vec<(f64, usize)> {
    let finite: Vec<f64> = fitness.iter().copied().filter(|f| f.is_finite()).collect();
    if finite.is_empty() || points == 0 {
        return Vec::new();
    }
    let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let n = points.max(2);
    (0..n)
        .map(|i| {
            let t = if hi > lo {
                lo + (hi - lo) * i as f64 / (n - 1) as f64
            } else {
                lo
            };
            (t, finite.iter().filter(|&&f| f >= t).count())
        })
        .collect()
}

/// The corrected archive and its metrics.
#[derive(Clone, Debug)]
pub struct Corrected {
    pub archive: ArchiveFile,
    /// The refilled archive's metrics.
    pub stats: ArchiveStats,
    pub env_steps: u64,
}

/// Re-evaluates every elite of `original` `repeats` times (all elites in
/// one batch per repeat, reset seeds drawn from `seed`) and refills.
pub fn corrected_archive(
    original: &ArchiveFile,
    evaluator: &mut Evaluator,
    repeats: usize,
    seed: u64,
) -> Result<Corrected, EvalError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = original.elites.len();
    let dim = original.tessellation.dim();
    let mut fitness = vec![0.0f64; n];
    let mut descriptors = vec![vec![0.0f32; dim]; n];
    let params: Vec<&[f32]> = original
        .elites
        .iter()
        .map(|e| e.params.as_slice())
        .collect();
    let mut env_steps = 0;
    for _ in 0..repeats.max(1) {
        if n == 0 {
            break;
        }
        let seeds = reset_seeds(&mut rng, n);
        let ev = evaluator.evaluate(&original.layout, &params, &seeds)?;
        env_steps += ev.env_steps;
        for i in 0..n {
            fitness[i] += ev.fitness[i];
            descriptors[i]
                .iter_mut()
                .zip(&ev.descriptors[i])
                .for_each(|(d, x)| *d += x);
        }
    }
    let r = repeats.max(1);
    let means: Vec<Vec<f32>> = descriptors
        .iter()
        .map(|d| d.iter().map(|x| x / r as f32).collect())
        .collect();
    // A MAP-Elites archive of the tessellation, whichever the original's
    // competition: a DNS population is corrected as its metrics measure it.
    let mut archive = Archive::new(original.tessellation.clone());
    let added = archive
        .add(
            original
                .elites
                .iter()
                .zip(fitness.iter().zip(&means))
                .map(|(e, (&f, d))| Elite {
                    params: e.params.clone(),
                    fitness: f / r as f64,
                    descriptor: d.clone(),
                    reset_seed: None,
                })
                .collect(),
        )
        .map_err(|e| EvalError::Reply(format!("the re-evaluated elites: {e}")))?;
    let stats = archive_stats(&archive, original.qd_offset);
    // An elite keeps its CCQD association wherever it lands.
    let mut assoc = vec![None; archive.num_slots()];
    for (e, slot) in original.elites.iter().zip(&added.slots) {
        if let Some(slot) = *slot {
            assoc[slot] = e.association;
        }
    }
    let elites = archive_elites(&archive, Some(&assoc));
    Ok(Corrected {
        archive: ArchiveFile {
            elites,
            competition: Competition::Cells,
            format_version: ArchiveFile::format_for(Competition::Cells),
            ..original.clone()
        },
        stats,
        env_steps,
    })
}

/// One elite run again from its recorded reset seed.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Rerun {
    pub cell: u32,
    pub reset_seed: u64,
    pub stored_fitness: f64,
    pub rerun_fitness: f64,
    pub stored_descriptor: Vec<f32>,
    pub rerun_descriptor: Vec<f32>,
    /// Fitness and descriptor equal to the stored ones, bit for bit.
    pub identical: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum RerunError {
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error("the elite in cell {0} has no recorded reset seed (its archive was written before seeds were recorded, or re-evaluated)")]
    NoSeed(u32),
    #[error("the archive has episodes of {archive} steps, the evaluator runs {evaluator}")]
    EpisodeLen { archive: u32, evaluator: u32 },
}

/// Runs `elites` of `archive` again (indices into `archive.elites`), all in one batch.
pub fn rerun(
    archive: &ArchiveFile,
    elites: &[usize],
    evaluator: &mut Evaluator,
) -> Result<Vec<Rerun>, RerunError> {
    if let Some(len) = archive
        .episode_len
        .filter(|&l| l != evaluator.episode_len())
    {
        return Err(RerunError::EpisodeLen {
            archive: len,
            evaluator: evaluator.episode_len(),
        });
    }
    let chosen: Vec<_> = elites.iter().map(|&i| &archive.elites[i]).collect();
    let seeds = chosen
        .iter()
        .map(|e| e.reset_seed.ok_or(RerunError::NoSeed(e.cell)))
        .collect::<Result<Vec<_>, _>>()?;
    let params: Vec<&[f32]> = chosen.iter().map(|e| e.params.as_slice()).collect();
    let ev = evaluator.evaluate(&archive.layout, &params, &seeds)?;
    Ok(chosen
        .iter()
        .zip(&seeds)
        .zip(ev.fitness.iter().zip(&ev.descriptors))
        .map(|((e, &seed), (&f, d))| Rerun {
            cell: e.cell,
            reset_seed: seed,
            stored_fitness: e.fitness,
            rerun_fitness: f,
            stored_descriptor: e.descriptor.clone(),
            rerun_descriptor: d.clone(),
            identical: f.to_bits() == e.fitness.to_bits()
                && d.iter()
                    .map(|x| x.to_bits())
                    .eq(e.descriptor.iter().map(|x| x.to_bits())),
        })
        .collect())
}

/// One CCQD representation's share of an archive.
#[derive(Clone, Debug, PartialEq)]
pub struct RepresentationUse {
    /// Elites associated with it.
    pub elites: usize,
    /// Their best and mean fitness (-inf and NaN when it has none).
    pub best_fitness: f64,
    pub mean_fitness: f64,
}

/// How the elites of a CCQD run's `archive` use each of its `n_reps`
/// representations (`ccqd reps`); associations out of range are left out.
pub fn representation_use(archive: &ArchiveFile, n_reps: usize) -> Vec<RepresentationUse> {
    let assoc: Vec<Option<u32>> = archive.elites.iter().map(|e| e.association).collect();
    usage(&assoc, n_reps)
        .into_iter()
        .enumerate()
        .map(|(i, elites)| {
            let fitness = || {
                archive
                    .elites
                    .iter()
                    .filter(move |e| e.association == Some(i as u32))
                    .map(|e| e.fitness)
            };
            RepresentationUse {
                elites,
                best_fitness: fitness().fold(f64::NEG_INFINITY, f64::max),
                mean_fitness: fitness().sum::<f64>() / elites as f64,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_counts_elites_at_or_above_each_threshold() {
        let p = archive_profile(&[1.0, 2.0, 3.0, 5.0, f64::NEG_INFINITY], 5);
        assert_eq!(p, vec![(1.0, 4), (2.0, 3), (3.0, 2), (4.0, 1), (5.0, 1)]);
        assert_eq!(
            archive_profile(&[2.0], 3),
            vec![(2.0, 1), (2.0, 1), (2.0, 1)]
        );
        assert!(archive_profile(&[], 3).is_empty());
    }
}
