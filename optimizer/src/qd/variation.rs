//! Iso-LineDD (Vassiliades & Mouret 2018):
//! `x' = x1 + iso_sigma * N(0, I) + line_sigma * n * (x2 - x1)`, with one
//! scalar `n ~ N(0, 1)` per offspring and no clipping.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::qd::archive::{Archive, Elite};

pub fn iso_line_dd(
    x1: &[f32],
    x2: &[f32],
    iso_sigma: f32,
    line_sigma: f32,
    rng: &mut impl Rng,
) -> Vec<f32> {
    let n: f32 = rng.sample(StandardNormal);
    x1.iter()
        .zip(x2)
        .map(|(&a, &b)| {
            let iso: f32 = rng.sample(StandardNormal);
            a + iso_sigma * iso + line_sigma * n * (b - a)
        })
        .collect()
}

/// `n` uniform archive parents and one seed each, drawn in that order:
/// what every gradient variation operator starts from.
pub fn parents_and_seeds(
    archive: &Archive,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<Vec<f32>>, Vec<u64>) {
    let (parents, seeds) = parent_elites_and_seeds(archive, n, rng);
    (
        parents.into_iter().map(|e| e.params.clone()).collect(),
        seeds,
    )
}

/// [`parents_and_seeds`] with the parents' whole elites (DCRL-ME reads
/// their descriptors too).
pub fn parent_elites_and_seeds<'a>(
    archive: &'a Archive,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<&'a Elite>, Vec<u64>) {
    let parents = archive.sample(rng, n);
    let seeds = (0..parents.len()).map(|_| rng.random()).collect();
    (parents, seeds)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn isotropic_part_has_the_documented_spread() {
        // x1 == x2: only the isotropic term acts; std must be iso_sigma.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let x = vec![1.0f32; 20000];
        let y = iso_line_dd(&x, &x, 0.005, 0.05, &mut rng);
        let mean = y.iter().map(|v| (v - 1.0) as f64).sum::<f64>() / y.len() as f64;
        let var = y
            .iter()
            .map(|v| ((v - 1.0) as f64 - mean).powi(2))
            .sum::<f64>()
            / y.len() as f64;
        assert!(mean.abs() < 2e-4, "{mean}");
        assert!((var.sqrt() - 0.005).abs() < 2e-4, "{}", var.sqrt());
    }

    #[test]
    fn line_part_moves_every_coordinate_by_the_same_scalar() {
        // With iso_sigma 0, x' - x1 = line_sigma * n * (x2 - x1) for one n.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (x1, x2) = (vec![0.0f32, 1.0, -2.0], vec![1.0f32, 3.0, 2.0]);
        let mut ns = Vec::new();
        for _ in 0..4000 {
            let y = iso_line_dd(&x1, &x2, 0.0, 0.05, &mut rng);
            let n = (y[0] - x1[0]) / (0.05 * (x2[0] - x1[0]));
            for j in 1..3 {
                assert!(((y[j] - x1[j]) - 0.05 * n * (x2[j] - x1[j])).abs() < 1e-5);
            }
            ns.push(n as f64);
        }
        let mean = ns.iter().sum::<f64>() / ns.len() as f64;
        let sd = (ns.iter().map(|n| (n - mean).powi(2)).sum::<f64>() / ns.len() as f64).sqrt();
        assert!(
            mean.abs() < 0.06 && (sd - 1.0).abs() < 0.05,
            "n ~ N(0,1): mean {mean} sd {sd}"
        );
    }
}
