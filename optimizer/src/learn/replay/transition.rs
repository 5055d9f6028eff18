//! What an evaluation records of each env step for the learners to replay.

use crate::learn::replay::frames::PackedFrames;

/// An observation kept for replay.
#[derive(Clone, Debug, PartialEq)]
pub enum Observation {
    /// A vector task's values.
    Values(Vec<f32>),
    /// An image task's frames, compressed (shared with the step that
    /// follows, whose observation it is).
    Frames(PackedFrames),
}

impl Observation {
    /// A vector task's values; `None` for frames.
    pub fn values(&self) -> Option<&[f32]> {
        match self {
            Observation::Values(v) => Some(v),
            Observation::Frames(_) => None,
        }
    }

    pub fn frames(&self) -> Option<&PackedFrames> {
        match self {
            Observation::Frames(f) => Some(f),
            Observation::Values(_) => None,
        }
    }

    /// Values in the observation.
    pub fn len(&self) -> usize {
        match self {
            Observation::Values(v) => v.len(),
            Observation::Frames(f) => f.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl FromIterator<f32> for Observation {
    fn from_iter<I: IntoIterator<Item = f32>>(values: I) -> Self {
        Observation::Values(values.into_iter().collect())
    }
}

impl From<Vec<f32>> for Observation {
    fn from(v: Vec<f32>) -> Self {
        Observation::Values(v)
    }
}

/// One step of one env, kept for later replay (the gradient-based algorithms).
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    pub obs: Observation,
    /// The action's values (a discrete task's: its index).
    pub action: Vec<f32>,
    pub reward: f64,
    pub next_obs: Observation,
    pub terminated: bool,
    pub truncated: bool,
    /// The descriptor features of `obs`'s state (`[desc_dim]`): QD-PG's
    /// state descriptor.
    pub state_desc: Vec<f32>,
}
