//! PGA-ME's settings (`pga.*`), the TD3 settings' check (`td3.*`, which
//! every TD3 algorithm reads), and the PG variation they make.

use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, ensure_rates, Composition, Context, Invalid};
use crate::learn::td3::{PgSettings, Td3Config};

/// PGA-ME's counts and rates (the TD3 ones are in [`Td3Config`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PgaConfig {
    /// Policy-gradient offspring per generation (the rest of
    /// `me.batch_size`, less the greedy actor, is Iso-LineDD).
    pub pg_offspring: usize,
    /// Offer the greedy actor as one offspring each generation.
    pub greedy: bool,
    /// Adam steps per PG offspring.
    pub pg_steps: usize,
    pub pg_lr: f32,
    /// TD3 critic steps per generation.
    pub critic_steps: usize,
    /// Replay buffer capacity in transitions (FIFO).
    pub replay_capacity: usize,
}

impl PgaConfig {
    /// How PG variation trains each offspring: `pga.pg_steps` at
    /// `pga.pg_lr` on TD3's minibatch size. Every gradient variation
    /// operator (PGA-ME's, QD-PG's, OMG-MEGA's) trains its offspring so.
    pub fn pg_settings(&self, td3: &Td3Config) -> PgSettings {
        PgSettings {
            steps: self.pg_steps,
            lr: self.pg_lr,
            batch_size: td3.batch_size,
        }
    }

    /// (Iso-LineDD, PG, greedy) offspring in a batch of `batch`.
    pub fn composition(&self, batch: usize) -> Composition {
        Composition::of(batch, self.pg_offspring, self.greedy as usize)
    }

    pub fn validate(&self, run: &Context) -> Result<(), Invalid> {
        ensure_rates(&[("pga.pg_lr", self.pg_lr)])?;
        ensure(
            self.replay_capacity > 0,
            "pga.replay_capacity",
            || "0".into(),
            "at least 1 transition",
        )?;
        ensure(
            !run.active || self.composition(run.batch_size).fits(run.batch_size),
            "pga.pg_offspring",
            || {
                format!(
                    "{} (+ greedy {}, me.batch_size {})",
                    self.pg_offspring, self.greedy, run.batch_size
                )
            },
            "at most me.batch_size, counting the greedy actor",
        )
    }
}

/// The TD3 settings' ranges.
pub fn validate_td3(t: &Td3Config) -> Result<(), Invalid> {
    ensure(
        !t.critic_hidden.is_empty() && !t.critic_hidden.contains(&0),
        "td3.critic_hidden",
        || format!("{:?}", t.critic_hidden),
        "one or more positive layer sizes",
    )?;
    ensure_rates(&[
        ("td3.critic_lr", t.critic_lr),
        ("td3.greedy_lr", t.greedy_lr),
    ])?;
    ensure(
        t.batch_size > 0,
        "td3.batch_size",
        || "0".into(),
        "at least 1",
    )?;
    ensure(
        (0.0..=1.0).contains(&t.discount),
        "td3.discount",
        || t.discount.to_string(),
        "in [0, 1]",
    )?;
    ensure(
        t.tau > 0.0 && t.tau <= 1.0,
        "td3.tau",
        || t.tau.to_string(),
        "in (0, 1]",
    )?;
    ensure(
        t.policy_noise >= 0.0 && t.noise_clip >= 0.0 && t.reward_scale.is_finite(),
        "td3.policy_noise",
        || format!("{} / noise_clip {}", t.policy_noise, t.noise_clip),
        "both >= 0 (and reward_scale finite)",
    )?;
    ensure(
        t.policy_delay > 0,
        "td3.policy_delay",
        || "0".into(),
        "at least 1 critic step",
    )
}
