//! One module per group of `ccqd` commands; each command is its arguments
//! and an `execute` that calls the library and prints.

pub mod archive;
pub mod runs;
pub mod serve;
pub mod study;
