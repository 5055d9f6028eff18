//! Learning from experience: what the gradient-based algorithms train.
//!
//! * [`replay`]: transitions, the FIFO replay buffer, image frames packed for replay;
//! * [`td3`]: twin critics, TD targets, policy gradients, PG variation;
//! * [`conditioned`]: TD3 conditioned on a target descriptor (DCRL-ME's);
//! * [`sac`]: soft actor-critic agents (PBT-ME's);
//! * [`dqn`]: double DQN's target and loss (DQN-ME's, CCQD's on conv policies).
//!
//! This layer sits on [`crate::nn`] and [`crate::policy`]; it knows nothing of
//! archives, env servers or runs.

pub mod conditioned;
pub mod dqn;
pub mod replay;
pub mod sac;
pub mod td3;
