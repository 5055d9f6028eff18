//! DCRL-ME's settings (`dcrl.*`). Its TD3 rates, noise, discount, Polyak
//! rate, policy delay and critic sizes are `td3.*`, as every TD3
//! algorithm's; Iso-LineDD's sigmas are `me.*`.

use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, ensure_rates, Composition, Context, Invalid};

/// DCRL-ME's counts and rates: QDax 0.5's `DCRLMEConfig` and the DCRL-ME
/// authors' (`dcg_me.yaml`), the split in proportion to the batch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DcrlConfig {
    /// Descriptor-conditioned PG offspring of archive parents per
    /// generation (QDax: 64 of 256, a quarter).
    pub pg_offspring: usize,
    /// Actor-injection offspring per generation: the conditioned actor at
    /// archive descriptors (QDax: 64 of 256). The rest of `me.batch_size`
    /// is Iso-LineDD.
    pub ai_offspring: usize,
    /// Of the reward shaping `exp(-|d^ - d^'|_2 / lengthscale)`, in
    /// descriptors normalised to `[-1, 1]`.
    pub lengthscale: f32,
    /// TD3 critic steps per generation (the actor steps every `td3.policy_delay`-th).
    pub critic_steps: usize,
    /// Adam steps per PG offspring.
    pub pg_steps: usize,
    pub pg_lr: f32,
    /// Minibatch size of every critic, actor and PG step.
    pub batch_size: usize,
    /// Replay buffer capacity in transitions (FIFO).
    pub replay_capacity: usize,
    /// Episodes of the conditioned actor per generation, at the descriptors
    /// of uniformly drawn elites, that only feed the buffer (DCG-ME's
    /// "active" transitions; DCRL-ME: 0). Their steps count against the budget.
    #[serde(default)]
    pub actor_episodes: usize,
}

impl Default for DcrlConfig {
    /// The paper preset's values.
    fn default() -> Self {
        DcrlConfig {
            pg_offspring: 25,
            ai_offspring: 25,
            lengthscale: 0.1,
            critic_steps: 3000,
            pg_steps: 150,
            pg_lr: 5e-3,
            batch_size: 100,
            replay_capacity: 1_000_000,
            actor_episodes: 0,
        }
    }
}

impl DcrlConfig {
    /// (Iso-LineDD, conditioned PG, actor injection) offspring in a batch of `batch`.
    pub fn composition(&self, batch: usize) -> Composition {
        Composition::of(batch, self.pg_offspring, self.ai_offspring)
    }

    pub fn validate(&self, run: &Context) -> Result<(), Invalid> {
        ensure_rates(&[("dcrl.pg_lr", self.pg_lr)])?;
        ensure(
            self.lengthscale > 0.0 && self.lengthscale.is_finite(),
            "dcrl.lengthscale",
            || self.lengthscale.to_string(),
            "finite and > 0",
        )?;
        ensure(
            self.batch_size > 0,
            "dcrl.batch_size",
            || "0".into(),
            "at least 1",
        )?;
        ensure(
            self.replay_capacity > 0,
            "dcrl.replay_capacity",
            || "0".into(),
            "at least 1 transition",
        )?;
        ensure(
            !run.active || self.composition(run.batch_size).fits(run.batch_size),
            "dcrl.pg_offspring",
            || {
                format!(
                    "{} (+ ai_offspring {}, me.batch_size {})",
                    self.pg_offspring, self.ai_offspring, run.batch_size
                )
            },
            "pg_offspring + ai_offspring at most me.batch_size",
        )
    }
}
