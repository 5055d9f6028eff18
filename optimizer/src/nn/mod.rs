//! Neural-network training on CPU: dense MLPs with hand-written backward
//! passes, Adam, and the single-threaded GEMM they run on.
//!
//! Networks here are small (hidden 256) and many (twin critics, dozens of
//! PG offspring), so every product runs on one thread and the callers
//! spread whole networks across threads (see [`gemm`]).

pub mod activation;
pub mod adam;
pub mod gemm;
pub mod mlp;

pub use activation::Activation;
pub use adam::{soft_update, Adam};
pub use mlp::{Mlp, Tape};
