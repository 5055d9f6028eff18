//! The emitter: what an algorithm is to the generation loop. `ask`
//! proposes a generation's offspring from the archive, `tell` learns from
//! their evaluation. As in QDax, an emitter is logic plus configuration and
//! its learned state is plain data ([`Emitter::State`]) kept in the run
//! state, so checkpoints hold it and a resumed run continues exactly.
//! `tell` never sees the archive mutably: offspring (the greedy actor
//! included) enter it only through normal insertion.

use rand_chacha::ChaCha8Rng;

use crate::eval::evaluator::{Envs, EvalError, Evaluation};
use crate::policy::{LayoutInit, PolicyLayout};
use crate::qd::archive::{AddStatus, Archive};

#[derive(Debug, thiserror::Error)]
pub enum EmitterError {
    #[error("the run state holds {found} emitter state, but the config's algorithm needs {want}")]
    StateMismatch {
        found: &'static str,
        want: &'static str,
    },
    #[error("transitions do not fit the replay buffer: {0}")]
    Replay(#[from] crate::learn::replay::buffer::ReplayError),
    #[error("transitions do not fit the frame replay buffer: {0}")]
    Frames(#[from] crate::learn::replay::frames::FrameError),
    #[error("{0}")]
    Layout(String),
    #[error(transparent)]
    Device(#[from] crate::nn::device::DeviceError),
    #[error("the archive: {0}")]
    Archive(#[from] crate::qd::archive::ArchiveError),
    #[error("network computation failed: {0}")]
    Nn(#[from] candle_core::Error),
    #[error("the emitter's own episodes failed: {0}")]
    Envs(#[from] EvalError),
    #[error("the evaluation's transitions do not fit its offspring: {0}")]
    Transitions(String),
    #[error("tell got {got} offspring's results, but ask proposed {want}")]
    Untold { got: usize, want: usize },
    #[error(
        "archive slot {cell} holds an elite but no PBT-ME agent: the run state is inconsistent"
    )]
    MissingAgent { cell: usize },
}

/// What `tell` learns from: the archive after insertion (read only), and
/// per offspring its evaluation, insertion status and the slot it entered
/// (`None` when not added); and the envs,
/// for emitters whose agents collect experience of their own (PBT-ME).
pub struct Feedback<'a> {
    pub archive: &'a Archive,
    pub evaluation: &'a Evaluation,
    pub statuses: &'a [AddStatus],
    pub slots: &'a [Option<usize>],
    pub envs: &'a mut dyn Envs,
}

/// An algorithm as the generation loop ([`crate::qd::mapelites::MapElites`])
/// drives it: `init_state` once per run, then per generation `initial` (the
/// archive is empty) or `ask`, the evaluation and insertion, then `tell`.
pub trait Emitter: Send + Sync {
    /// What the emitter learns and carries between generations (critics,
    /// replay buffers, ...): all of it is checkpointed.
    type State;

    /// The state of a new run.
    fn init_state(&self, rng: &mut ChaCha8Rng) -> Self::State;

    /// The first generation (the archive is empty): `n` random policies by default.
    fn initial(
        &self,
        _state: &mut Self::State,
        layout: &PolicyLayout,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        Ok((0..n).map(|_| layout.init(rng)).collect())
    }

    /// One generation's offspring from a non-empty archive.
    fn ask(
        &self,
        state: &mut Self::State,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError>;

    /// Whether `tell` needs the evaluation's transitions.
    fn needs_transitions(&self) -> bool {
        false
    }

    /// Learns from the evaluated offspring (after they were offered to the archive).
    fn tell(
        &self,
        _state: &mut Self::State,
        _feedback: Feedback<'_>,
        _rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        Ok(())
    }
}
