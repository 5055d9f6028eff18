//! PBT-ME's settings (`pbt.*`).

use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, Context, Invalid};

/// PBT-ME's population and its renewal (QDax's `PBTEmitterConfig`). Its
/// minibatch size and target rate are TD3's (`td3.batch_size`, `td3.tau`),
/// its critics `td3.critic_hidden`, its actor the policy's layout, its
/// Iso-LineDD `me.iso_sigma` / `me.line_sigma`; `me.batch_size` is unused
/// (a generation offers `ga_offspring + agents`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PbtConfig {
    /// SAC agents, trained every generation and offered as offspring.
    pub agents: usize,
    /// Iso-LineDD offspring of whole archived agents per generation.
    pub ga_offspring: usize,
    /// Stochastic episodes each agent collects per generation, whole, from
    /// seeded resets.
    pub train_episodes: usize,
    /// SAC updates per env step an agent collected.
    pub updates_per_step: f32,
    /// Transitions each agent's own replay buffer holds (FIFO).
    pub replay_capacity: usize,
    /// The top fraction of agents that the worst copy.
    pub best_fraction: f32,
    /// The bottom fraction replaced by copies of top agents (weights and buffer).
    pub replace_from_best: f32,
    /// The next fraction up replaced by agents of archive elites (their own buffers kept).
    pub replace_from_archive: f32,
}

impl Default for PbtConfig {
    /// The paper's counts (320 offspring, 80 of them agents) and QDax's renewal.
    fn default() -> Self {
        PbtConfig {
            agents: 80,
            ga_offspring: 240,
            train_episodes: 5,
            updates_per_step: 1.0,
            replay_capacity: 100000,
            best_fraction: 0.1,
            replace_from_best: 0.2,
            replace_from_archive: 0.4,
        }
    }
}

impl PbtConfig {
    pub fn validate(&self, run: &Context) -> Result<(), Invalid> {
        ensure(
            self.agents > 0 && self.replay_capacity > 0,
            "pbt.agents",
            || format!("{} / replay_capacity {}", self.agents, self.replay_capacity),
            "both at least 1",
        )?;
        ensure(
            !run.active || self.agents <= run.init_size,
            "pbt.agents",
            || format!("{} (me.init_size {})", self.agents, run.init_size),
            "at most me.init_size: the first generation's first agents become the population",
        )?;
        ensure(
            (0.0..=1000.0).contains(&self.updates_per_step) && self.train_episodes > 0,
            "pbt.updates_per_step",
            || {
                format!(
                    "{} / train_episodes {}",
                    self.updates_per_step, self.train_episodes
                )
            },
            "updates per step in [0, 1000], and at least 1 training episode",
        )?;
        let fractions = [
            self.best_fraction,
            self.replace_from_best,
            self.replace_from_archive,
        ];
        ensure(
            fractions.iter().all(|f| (0.0..=1.0).contains(f))
                && self.replace_from_best + self.replace_from_archive <= 1.0
                && !(self.replace_from_best > 0.0
                    && (self.agents as f32 * self.best_fraction) < 1.0),
            "pbt.best_fraction",
            || {
                format!(
                    "{} / replace_from_best {} / replace_from_archive {} (agents {})",
                    self.best_fraction,
                    self.replace_from_best,
                    self.replace_from_archive,
                    self.agents
                )
            },
            "each in [0, 1], the two replaced fractions together at most 1, and at least one top agent (agents x best_fraction >= 1) to copy from",
        )
    }
}
