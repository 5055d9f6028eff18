//! The policy networks messages carry: the MLP, the conv net, and which of
//! the two a policy is, each with its reference forward pass.

pub mod conv;
pub mod layout;
pub mod mlp;
