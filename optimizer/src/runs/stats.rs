//! Small-sample statistics for comparing runs: quantiles and the Wilcoxon
//! rank-sum test, exact (the null distribution of the rank sum is counted
//! over every split of the pooled samples), which is right for the handful
//! of seeds a study has.

/// Quantile `q` (in [0, 1]) of `v`, interpolated linearly between order
/// statistics (numpy's default, Hyndman and Fan's type 7: with 3 values the
/// first quartile lies halfway between the smallest and the median). NaN
/// when `v` is empty or holds a NaN; infinities are order statistics like
/// any other.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() || v.iter().any(|x| x.is_nan()) {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let frac = pos - lo as f64;
    if lo == hi || s[lo] == s[hi] {
        s[lo]
    } else {
        s[lo] * (1.0 - frac) + s[hi] * frac
    }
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
/// `None` when a sample is empty or holds a NaN.
pub fn rank_sum_p(a: &[f64], b: &[f64]) -> Option<f64> {
    let (n1, n) = (a.len(), a.len() + b.len());
    if a.is_empty() || b.is_empty() || a.iter().chain(b).any(|x| x.is_nan()) {
        return None;
    }
    let pooled: Vec<f64> = a.iter().chain(b).copied().collect();
    // Mid-ranks are multiples of 1/2: doubled, they are integers, and the
    // number of n1-subsets with each doubled rank sum is a small table.
    let twice: Vec<usize> = ranks(&pooled).iter().map(|r| (2.0 * r) as usize).collect();
    let most: usize = twice.iter().sum();
    // ways[k][s]: subsets of k of the ranks seen so far summing to s.
    let mut ways = vec![vec![0.0f64; most + 1]; n1 + 1];
    ways[0][0] = 1.0;
    for &r in &twice {
        for k in (1..=n1).rev() {
            for s in (r..=most).rev() {
                ways[k][s] += ways[k - 1][s - r];
            }
        }
    }
    let observed: usize = twice[..n1].iter().sum();
    // Twice the mean rank sum, n1 (n + 1), is an integer too.
    let mean = n1 * (n + 1);
    let dev = observed.abs_diff(mean);
    let (mut extreme, mut total) = (0.0, 0.0);
    for (s, &w) in ways[n1].iter().enumerate() {
        total += w;
        if s.abs_diff(mean) >= dev {
            extreme += w;
        }
    }
    Some((extreme / total).min(1.0))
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
        assert!(rank_sum_p(&[f64::NAN, 1.0], &[1.0]).is_none());
        // Ties: [0, 0] vs [0, 1, 2] has mid-ranks 2, 2 | 2, 4, 5, a rank sum
        // of 4 against a mean of 6. Of the 10 pairs of the pooled ranks,
        // 2 + 2 (3 pairs) and 4 + 5 (1) lie 2 or more from 6; 2 + 4 and 2 + 5
        // (3 each) do not.
        assert!((rank_sum_p(&[0.0, 0.0], &[0.0, 1.0, 2.0]).unwrap() - 0.4).abs() < 1e-12);
        // Pools past what bit masks could enumerate: 13 vs 13 separated is
        // 2 / C(26, 13).
        let hi: Vec<f64> = (14..=26).map(f64::from).collect();
        let lo: Vec<f64> = (1..=13).map(f64::from).collect();
        let p = rank_sum_p(&hi, &lo).unwrap();
        assert!((p - 2.0 / 10_400_600.0).abs() < 1e-18, "{p}");
        // An unequal split, 3 vs 5 separated: 2 / C(8, 3).
        let p = rank_sum_p(&[7.0, 8.0, 9.0], &[1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        assert!((p - 2.0 / 56.0).abs() < 1e-12);
    }

    #[test]
    fn quantiles_of_infinite_and_nan_values() {
        let v = [f64::NEG_INFINITY, 1.0, 3.0];
        assert_eq!(quantile(&v, 0.5), 1.0);
        assert_eq!(quantile(&v, 0.0), f64::NEG_INFINITY);
        assert_eq!(quantile(&v, 0.25), f64::NEG_INFINITY);
        assert_eq!(quantile(&[f64::INFINITY; 2], 0.5), f64::INFINITY);
        assert!(quantile(&[1.0, f64::NAN], 0.5).is_nan());
    }
}
