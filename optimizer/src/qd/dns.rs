//! Dominated Novelty Search (Bahlous-Boldi et al. 2025): which solutions
//! of a population and a batch of offspring survive, by competition
//! fitness. The archive keeps the survivors ([`crate::qd::archive`]).
//!
//! A candidate's competition fitness is the mean Euclidean distance, in
//! descriptor space, to its `k` nearest *fitter* candidates: those of
//! greater or equal fitness (ties count as fitter, as in QDax 0.5's
//! `DominatedNoveltyRepertoire` and pyribs 0.10's `DNSArchive`). With
//! fewer than `k` fitter candidates the mean is over those there are; with
//! none it is `+inf`, so a unique fittest candidate always survives (two
//! that tie at the top count each other as fitter, and may both go, as in
//! QDax: a population's best fitness can fall). The
//! `size` candidates of highest competition fitness survive; of equal
//! scores the later candidate ranks first (QDax sorts stably ascending,
//! then reverses), so an offspring beats the population member it ties.

/// Why candidates cannot compete.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DnsError {
    #[error("a Dominated Novelty Search archive of {size} solutions cannot compare each with its k = {k} nearest fitter ones: k must be at least 1 and less than the population's size")]
    K { k: usize, size: usize },
}

/// `Ok` when a population of `size` can rank by its `k` nearest fitter solutions.
pub fn check_k(k: usize, size: usize) -> Result<(), DnsError> {
    if k == 0 || k >= size {
        return Err(DnsError::K { k, size });
    }
    Ok(())
}

/// The Euclidean distance between two descriptors, summed in f64.
fn distance(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = x as f64 - y as f64;
            d * d
        })
        .sum::<f64>()
        .sqrt()
}

/// Each candidate's competition fitness (module docs). `fitness` must be
/// finite and `descriptors` of one length; the archive checks both.
pub fn competition_fitness(fitness: &[f64], descriptors: &[&[f32]], k: usize) -> Vec<f64> {
    let n = fitness.len();
    let mut near = Vec::with_capacity(n);
    (0..n)
        .map(|i| {
            near.clear();
            near.extend(
                (0..n)
                    .filter(|&j| j != i && fitness[j] >= fitness[i])
                    .map(|j| distance(descriptors[i], descriptors[j])),
            );
            if near.is_empty() {
                return f64::INFINITY;
            }
            let m = k.min(near.len());
            near.select_nth_unstable_by(m - 1, f64::total_cmp);
            let mut nearest = near[..m].to_vec();
            // A fixed order of summation, whatever the selection left.
            nearest.sort_by(f64::total_cmp);
            nearest.iter().sum::<f64>() / m as f64
        })
        .collect()
}

/// The indices of the `size` survivors among the candidates, best first
/// (module docs); all of them when there are no more than `size`.
pub fn survivors(fitness: &[f64], descriptors: &[&[f32]], k: usize, size: usize) -> Vec<usize> {
    let score = competition_fitness(fitness, descriptors, k);
    let mut order: Vec<usize> = (0..fitness.len()).collect();
    order.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(b.cmp(&a)));
    order.truncate(size);
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refs(d: &[Vec<f32>]) -> Vec<&[f32]> {
        d.iter().map(|v| v.as_slice()).collect()
    }

    /// pyribs 0.10's own test vectors (`tests/archives/dns_archive_test.py`),
    /// worked by hand: k = 2, fitness [1, 2, 2, 0.5].
    #[test]
    fn competition_fitness_of_the_pyribs_examples_worked_by_hand() {
        let f = [1.0, 2.0, 2.0, 0.5];
        // 1-D at 0, 1, 3, 10. Candidate 0 (f 1): fitter 1 and 2, at 1 and 3
        // -> 2. Candidate 1 (f 2): fitter only 2 (a tie), at 2 -> 2.
        // Candidate 2: fitter only 1, at 2 -> 2. Candidate 3 (f 0.5): all
        // fitter, nearest two at 7 and 9 -> 8.
        let d = [vec![0.0], vec![1.0], vec![3.0], vec![10.0]];
        assert_eq!(
            competition_fitness(&f, &refs(&d), 2),
            vec![2.0, 2.0, 2.0, 8.0]
        );
        // 2-D at (0,0), (1,0), (0,2), (4,0). Candidate 0: fitter 1 and 2 at
        // 1 and 2 -> 1.5. Candidates 1 and 2 have each other only: sqrt(5).
        // Candidate 3: nearest fitter (1,0) at 3 and (0,0) at 4 -> 3.5.
        let d = [
            vec![0.0, 0.0],
            vec![1.0, 0.0],
            vec![0.0, 2.0],
            vec![4.0, 0.0],
        ];
        let s = competition_fitness(&f, &refs(&d), 2);
        assert_eq!(s[0], 1.5);
        assert_eq!(s[1], 5f64.sqrt());
        assert_eq!(s[2], 5f64.sqrt());
        assert_eq!(s[3], 3.5);
    }

    /// The unique fittest has no fitter neighbour: +inf, and it survives
    /// any competition; fewer than k fitter: the mean of those there are.
    #[test]
    fn the_fittest_always_survives_and_few_fitter_average_what_there_is() {
        let f = [5.0, 1.0, 2.0];
        let d = [vec![0.0], vec![0.1], vec![3.0]];
        let s = competition_fitness(&f, &refs(&d), 3);
        assert_eq!(s[0], f64::INFINITY);
        // Candidate 2 (f 2) has one fitter: candidate 0 at 3.
        assert_eq!(s[2], 3.0);
        // Candidate 1 (f 1): fitter 0 at 0.1 and 2 at 2.9 -> 1.5.
        assert!((s[1] - 1.5).abs() < 1e-12, "{}", s[1]);
        assert_eq!(survivors(&f, &refs(&d), 3, 1), vec![0]);
        assert_eq!(survivors(&f, &refs(&d), 3, 2), vec![0, 2]);
        assert_eq!(survivors(&f, &refs(&d), 3, 5), vec![0, 2, 1]);
    }

    /// A solution close to a fitter one is dominated: a worse copy beside
    /// an elite goes before a worse solution far from everything, even one
    /// worse still.
    #[test]
    fn a_worse_neighbour_of_an_elite_is_dropped_before_a_distant_one() {
        let f = [10.0, 9.0, 1.0];
        let d = [vec![0.0, 0.0], vec![0.01, 0.0], vec![5.0, 5.0]];
        assert_eq!(survivors(&f, &refs(&d), 1, 2), vec![0, 2]);
    }

    /// Equal scores: the later candidate (an offspring, after the
    /// population) ranks first, as QDax's reversed stable sort ranks it.
    #[test]
    fn of_equal_scores_the_later_candidate_ranks_first() {
        let f = [3.0, 1.0, 1.0];
        let d = [vec![0.0], vec![1.0], vec![-1.0]];
        assert_eq!(survivors(&f, &refs(&d), 1, 2), vec![0, 2]);
    }

    #[test]
    fn k_must_be_below_the_population_size() {
        assert!(check_k(3, 4).is_ok());
        for (k, size) in [(4, 4), (5, 4), (0, 4)] {
            let e = check_k(k, size).unwrap_err().to_string();
            assert!(
                e.contains(&format!("k = {k}")) && e.contains(&format!("{size} solutions")),
                "{e}"
            );
        }
    }
}
