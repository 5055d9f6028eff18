//! [`Episodes`]: how per-step results become fitness and descriptors
//! (the algorithm spec, section 2). The optimizer's step-by-step evaluation
//! and the server's rollouts both use it, so the two agree exactly:
//!
//! * an env's valid steps run up to and including its first termination or
//!   truncation; fitness is the sum of their rewards;
//! * descriptors aggregate the per-step features (state before each step)
//!   over the valid steps as the task's [`DescriptorKind`] says: their mean
//!   (`feet_contact`, `mean`), the last valid step's (`body_xy`, `last`),
//!   their maximum (`max`) or minimum (`min`);
//! * env steps are the valid steps.

use crate::messages::env::{Aggregate, DescriptorKind};

/// Fitness and descriptors of `n` episodes, accumulated step by step.
#[derive(Clone, Debug)]
pub struct Episodes {
    aggregate: Aggregate,
    desc_dim: usize,
    fitness: Vec<f64>,
    descriptors: Vec<f32>,
    valid: Vec<u32>,
    done: Vec<bool>,
    remaining: usize,
}

impl Episodes {
    pub fn new(n: usize, desc_dim: usize, kind: DescriptorKind) -> Self {
        Episodes {
            aggregate: kind.aggregate(),
            desc_dim,
            fitness: vec![0.0; n],
            descriptors: vec![0.0; n * desc_dim],
            valid: vec![0; n],
            done: vec![false; n],
            remaining: n,
        }
    }

    /// Which envs have finished their episode.
    pub fn done(&self) -> &[bool] {
        &self.done
    }

    pub fn all_done(&self) -> bool {
        self.remaining == 0
    }

    /// Records env `i`'s reply to one step; returns whether the step was
    /// valid (the env was simulated and had not finished before).
    pub fn record(
        &mut self,
        i: usize,
        active: bool,
        reward: f64,
        features: &[f32],
        terminated: bool,
        truncated: bool,
    ) -> bool {
        if !active || self.done[i] {
            return false;
        }
        self.fitness[i] += reward;
        self.valid[i] += 1;
        let first = self.valid[i] == 1;
        let d = &mut self.descriptors[i * self.desc_dim..(i + 1) * self.desc_dim];
        let fold: fn(f32, f32) -> f32 = match self.aggregate {
            Aggregate::Last => |_, x| x,
            _ if first => |_, x| x,
            Aggregate::Mean => |d, x| d + x,
            Aggregate::Max => f32::max,
            Aggregate::Min => f32::min,
        };
        d.iter_mut()
            .zip(features)
            .for_each(|(d, &x)| *d = fold(*d, x));
        if terminated || truncated {
            self.done[i] = true;
            self.remaining -= 1;
        }
        true
    }

    /// Total valid steps so far.
    pub fn env_steps(&self) -> u64 {
        self.valid.iter().map(|&v| v as u64).sum()
    }

    /// (fitness, descriptors `[n * desc_dim]`, valid steps) per env.
    pub fn finish(mut self) -> (Vec<f64>, Vec<f32>, Vec<u32>) {
        if self.aggregate == Aggregate::Mean && self.desc_dim > 0 {
            for (d, &v) in self.descriptors.chunks_mut(self.desc_dim).zip(&self.valid) {
                d.iter_mut().for_each(|x| *x /= v.max(1) as f32);
            }
        }
        (self.fitness, self.descriptors, self.valid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn valid_steps_end_at_the_first_termination() {
        let mut e = Episodes::new(2, 1, DescriptorKind::FeetContact);
        assert!(e.record(0, true, 1.0, &[1.0], false, false));
        assert!(e.record(1, true, 2.0, &[0.0], true, false));
        assert!(e.record(0, true, 1.0, &[0.0], false, true));
        assert!(
            !e.record(1, true, 5.0, &[1.0], false, false),
            "finished envs do not count"
        );
        assert!(!e.record(0, false, 5.0, &[1.0], false, false));
        assert!(e.all_done());
        assert_eq!(e.env_steps(), 3);
        let (f, d, v) = e.finish();
        assert_eq!((f, d, v), (vec![2.0, 2.0], vec![0.5, 0.0], vec![2, 1]));
    }

    #[test]
    fn xy_descriptors_keep_the_last_valid_step() {
        let mut e = Episodes::new(1, 2, DescriptorKind::BodyXy);
        e.record(0, true, 0.0, &[1.0, 2.0], false, false);
        e.record(0, true, 0.0, &[3.0, 4.0], true, false);
        e.record(0, true, 0.0, &[9.0, 9.0], false, false);
        assert_eq!(e.finish().1, vec![3.0, 4.0]);
    }

    #[test]
    fn general_kinds_aggregate_the_valid_steps() {
        let steps: [[f32; 2]; 3] = [[0.5, -1.0], [2.0, -3.0], [1.0, 4.0]];
        let run = |kind| {
            let mut e = Episodes::new(1, 2, kind);
            for (t, f) in steps.iter().enumerate() {
                e.record(0, true, 0.0, f, t == 1, false);
            }
            e.finish().1
        };
        // The third step comes after the termination and does not count.
        assert_eq!(run(DescriptorKind::Mean), vec![1.25, -2.0]);
        assert_eq!(run(DescriptorKind::Last), vec![2.0, -3.0]);
        assert_eq!(run(DescriptorKind::Max), vec![2.0, -1.0]);
        assert_eq!(run(DescriptorKind::Min), vec![0.5, -3.0]);
    }
}
