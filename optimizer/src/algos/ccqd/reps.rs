//! The representation archive's bookkeeping: which representation each
//! archive cell is associated with, and survivor selection.

use rand::Rng;

/// `n_i`: archive cells associated with each of `n_reps` representations.
pub fn usage(assoc: &[Option<u32>], n_reps: usize) -> Vec<usize> {
    let mut n = vec![0; n_reps];
    for a in assoc.iter().flatten() {
        if let Some(c) = n.get_mut(*a as usize) {
            *c += 1;
        }
    }
    n
}

/// Survivor selection (spec section 4, step 2): every representation with
/// no associated cell is replaced by a copy of the most used one `k`
/// (argmax, lowest index on ties); each cell that pointed at `k` is then
/// re-pointed uniformly at random to one of `{k} ∪ replaced`.
///
/// Returns `(k, replaced)`; `replaced` is empty when every representation is used.
pub fn survivor_selection(
    assoc: &mut [Option<u32>],
    n_reps: usize,
    rng: &mut impl Rng,
) -> (usize, Vec<usize>) {
    let n = usage(assoc, n_reps);
    let k = n
        .iter()
        .enumerate()
        .fold(
            (0, 0),
            |best, (i, &c)| if c > best.1 { (i, c) } else { best },
        )
        .0;
    let replaced: Vec<usize> = (0..n_reps).filter(|&i| n[i] == 0).collect();
    if replaced.is_empty() || n[k] == 0 {
        return (k, Vec::new());
    }
    let mut pool = vec![k];
    pool.extend(&replaced);
    for a in assoc.iter_mut().flatten() {
        if *a as usize == k {
            *a = pool[rng.random_range(0..pool.len())] as u32;
        }
    }
    (k, replaced)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn unused_representations_become_copies_of_the_most_used_and_share_its_cells() {
        // 4 reps: rep 1 has 6 cells, rep 3 has 2, reps 0 and 2 none; two empty cells.
        let mut assoc: Vec<Option<u32>> = [1, 1, 3, 1, 1, 3, 1, 1]
            .iter()
            .map(|&a| Some(a))
            .chain([None, None])
            .collect();
        let before = assoc.clone();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let (k, replaced) = survivor_selection(&mut assoc, 4, &mut rng);
        assert_eq!((k, replaced.clone()), (1, vec![0, 2]));
        for (b, a) in before.iter().zip(&assoc) {
            match b {
                None => assert_eq!(a, &None, "empty cells stay empty"),
                Some(3) => assert_eq!(a, &Some(3), "cells of other reps keep theirs"),
                Some(1) => assert!(matches!(a, Some(0..=2)), "k's cells go to k or a copy"),
                _ => unreachable!(),
            }
        }
        assert_eq!(usage(&assoc, 4).iter().sum::<usize>(), 8);
        // Over many draws, every member of {k} ∪ replaced gets cells.
        let mut seen = [false; 4];
        for seed in 0..20 {
            let mut a = before.clone();
            survivor_selection(&mut a, 4, &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
            for x in a.iter().flatten() {
                seen[*x as usize] = true;
            }
        }
        assert_eq!(seen, [true; 4]);
    }

    #[test]
    fn nothing_changes_when_every_representation_is_used_and_ties_pick_the_lowest() {
        let mut assoc = vec![Some(0), Some(1), Some(1), Some(0)];
        let (k, replaced) = survivor_selection(
            &mut assoc,
            2,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        );
        assert_eq!((k, replaced), (0, vec![]));
        assert_eq!(assoc, vec![Some(0), Some(1), Some(1), Some(0)]);
    }
}
