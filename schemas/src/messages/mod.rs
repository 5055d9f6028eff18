//! What peers say to each other: the env server's messages, server-side
//! rollouts, the policy service's messages, and the error reply.

pub mod env;
pub mod error;
pub mod policy;
pub mod rollout;
