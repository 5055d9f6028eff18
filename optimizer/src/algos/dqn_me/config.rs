//! DQN-ME's settings (`dqn.*`), which CCQD on conv policies reads too.

use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, ensure_rates, Composition, Context, Invalid};
use crate::learn::dqn::{DqnSettings, DqnTarget};

/// DQN-ME's counts and DQN's settings (the official code's `DQNMEConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DqnConfig {
    /// DQN-mutated offspring per generation (the rest of `me.batch_size`,
    /// less the greedy network, is Iso-LineDD).
    pub dqn_offspring: usize,
    /// Offer the greedy Q-network as one offspring each generation.
    pub greedy: bool,
    /// Double-DQN updates of the greedy network per generation.
    pub greedy_steps: usize,
    pub greedy_lr: f32,
    /// Updates per mutated offspring (fresh Adam, its own target copy).
    pub mutation_steps: usize,
    pub mutation_lr: f32,
    pub batch_size: usize,
    pub discount: f32,
    pub reward_scale: f32,
    /// The target network is a hard copy of the online one every this many updates.
    pub target_period: u64,
    /// Replay buffer capacity in transitions (FIFO, frames packed).
    pub replay_capacity: usize,
}

impl Default for DqnConfig {
    /// The official code's Pong values.
    fn default() -> Self {
        DqnConfig {
            dqn_offspring: 9,
            greedy: true,
            greedy_steps: 300,
            greedy_lr: 3e-4,
            mutation_steps: 100,
            mutation_lr: 1e-3,
            batch_size: 32,
            discount: 0.99,
            reward_scale: 1.0,
            target_period: 10,
            replay_capacity: 200_000,
        }
    }
}

impl DqnConfig {
    /// How a Q-network learns: the double-DQN target, minibatch and target period.
    pub fn settings(&self) -> DqnSettings {
        DqnSettings {
            rule: DqnTarget {
                discount: self.discount,
                reward_scale: self.reward_scale,
            },
            batch_size: self.batch_size,
            target_period: self.target_period,
        }
    }

    /// (Iso-LineDD, DQN, greedy) offspring in a batch of `batch`.
    pub fn composition(&self, batch: usize) -> Composition {
        Composition::of(batch, self.dqn_offspring, self.greedy as usize)
    }

    pub fn validate(&self, run: &Context) -> Result<(), Invalid> {
        ensure_rates(&[
            ("dqn.greedy_lr", self.greedy_lr),
            ("dqn.mutation_lr", self.mutation_lr),
        ])?;
        ensure(
            self.batch_size > 0 && self.replay_capacity > 0 && self.target_period > 0,
            "dqn.batch_size",
            || {
                format!(
                    "{} (replay_capacity {}, target_period {})",
                    self.batch_size, self.replay_capacity, self.target_period
                )
            },
            "all at least 1",
        )?;
        ensure(
            !run.active || self.composition(run.batch_size).fits(run.batch_size),
            "dqn.dqn_offspring",
            || {
                format!(
                    "{} (+ {} greedy; me.batch_size {})",
                    self.dqn_offspring, self.greedy as usize, run.batch_size
                )
            },
            "at most me.batch_size with the greedy network",
        )?;
        ensure(
            (0.0..=1.0).contains(&self.discount) && self.reward_scale.is_finite(),
            "dqn.discount",
            || format!("{} (reward_scale {})", self.discount, self.reward_scale),
            "a discount in [0, 1] and a finite reward scale",
        )
    }
}
