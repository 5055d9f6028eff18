//! Experience kept for training: the [`transition::Transition`] an
//! evaluation records, the FIFO [`buffer::ReplayBuffer`] of vector
//! observations, and [`frames`], image observations packed for replay.

pub mod buffer;
pub mod frames;
pub mod transition;
