//! Small-sample statistics for comparing runs: quantiles and the Wilcoxon
//! rank-sum test, exact (every split of the pooled samples is enumerated),
//! which is right for the handful of seeds a study has.

/// Linear-interpolated quantile of `v` (`q` in [0, 1]); NaN when empty.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let pos = q * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

/// Mid-ranks (1-based) of `v`; ties share their average rank.
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        let mid = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            r[k] = mid;
        }
        i = j + 1;
    }
    r
}

/// Two-sided exact p-value of the Wilcoxon rank-sum test of `a` against `b`
/// (ties by mid-ranks): the share of all splits of the pooled ranks whose
/// rank sum of `a`'s size lies at least as far from its mean as observed.
/// `None` when a sample is empty or the pool is too large to enumerate (> 24).
pub fn rank_sum_p(a: &[f64], b: &[f64]) -> Option<f64> {
    let (n1, n) = (a.len(), a.len() + b.len());
    if a.is_empty() || b.is_empty() || n > 24 {
        return None;
    }
    let pooled: Vec<f64> = a.iter().chain(b).copied().collect();
    let r = ranks(&pooled);
    let observed: f64 = r[..n1].iter().sum();
    let mean = n1 as f64 * (n as f64 + 1.0) / 2.0;
    let dev = (observed - mean).abs() - 1e-9;
    let (mut extreme, mut total) = (0u64, 0u64);
    // Every subset of size n1 as a bit mask.
    for mask in 0u32..(1u32 << n) {
        if mask.count_ones() as usize != n1 {
            continue;
        }
        total += 1;
        let s: f64 = (0..n).filter(|i| mask >> i & 1 == 1).map(|i| r[i]).sum();
        if (s - mean).abs() >= dev {
            extreme += 1;
        }
    }
    Some(extreme as f64 / total as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate() {
        let v = [3.0, 1.0, 2.0, 4.0];
        assert_eq!(quantile(&v, 0.5), 2.5);
        assert_eq!(quantile(&v, 0.25), 1.75);
        assert_eq!(quantile(&v, 1.0), 4.0);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn rank_sum_matches_known_exact_values() {
        // Complete separation of 3 vs 3: the most extreme of C(6,3) = 20 splits, both tails.
        assert!((rank_sum_p(&[4.0, 5.0, 6.0], &[1.0, 2.0, 3.0]).unwrap() - 0.1).abs() < 1e-12);
        // 5 vs 5 separated: 2 / 252.
        let p = rank_sum_p(&[6.0, 7.0, 8.0, 9.0, 10.0], &[1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        assert!((p - 2.0 / 252.0).abs() < 1e-12);
        // Identical samples: nothing is more extreme than no difference.
        assert_eq!(rank_sum_p(&[1.0, 2.0], &[1.0, 2.0]).unwrap(), 1.0);
        assert_eq!(ranks(&[5.0, 1.0, 5.0]), vec![2.5, 1.0, 2.5]);
        assert!(rank_sum_p(&[], &[1.0]).is_none());
    }
}
