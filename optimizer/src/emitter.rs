//! Emitters: `ask` proposes a generation's offspring from the archive,
//! `tell` learns from their evaluation. As in QDax, an emitter is logic
//! plus configuration and its learned state is plain data
//! ([`EmitterState`]) kept in the run state, so checkpoints hold it and a
//! resumed run continues exactly. `tell` never sees the archive: offspring
//! (the greedy actor included) enter it only through normal insertion.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::archive::{AddStatus, Archive};
use crate::ccqd::conv::{CcqdConvEmitter, CcqdConvState};
use crate::ccqd::{CcqdEmitter, CcqdState};
use crate::config::{Algo, RunConfig};
use crate::dqnme::{DqnMeEmitter, DqnMeState};
use crate::evaluator::{Envs, EvalError, Evaluation};
use crate::omg::{OmgMegaEmitter, OmgMegaState};
use crate::pbt::{PbtMeEmitter, PbtMeState};
use crate::pgame::{PgaMeEmitter, PgaMeState};
use crate::policy::{LayoutInit, PolicyLayout};
use crate::qdpg::{QdPgEmitter, QdPgState};
use crate::variation::iso_line_dd;

/// What an emitter carries between generations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum EmitterState {
    /// Iso-LineDD learns nothing.
    Stateless,
    PgaMe(Box<PgaMeState>),
    Ccqd(Box<CcqdState>),
    QdPg(Box<QdPgState>),
    OmgMega(Box<OmgMegaState>),
    PbtMe(Box<PbtMeState>),
    DqnMe(Box<DqnMeState>),
    CcqdConv(Box<CcqdConvState>),
}

impl EmitterState {
    fn mismatch(&self, want: &'static str) -> EmitterError {
        EmitterError::StateMismatch {
            found: self.kind(),
            want,
        }
    }

    /// PGA-ME's state, or a typed error naming what the run holds.
    pub fn as_pga_me(&mut self) -> Result<&mut PgaMeState, EmitterError> {
        match self {
            EmitterState::PgaMe(s) => Ok(s),
            other => Err(other.mismatch("pga-me")),
        }
    }

    /// CCQD's state, or a typed error naming what the run holds.
    pub fn as_ccqd(&mut self) -> Result<&mut CcqdState, EmitterError> {
        match self {
            EmitterState::Ccqd(s) => Ok(s),
            other => Err(other.mismatch("ccqd")),
        }
    }

    /// QD-PG's state, or a typed error naming what the run holds.
    pub fn as_qd_pg(&mut self) -> Result<&mut QdPgState, EmitterError> {
        match self {
            EmitterState::QdPg(s) => Ok(s),
            other => Err(other.mismatch("qd-pg")),
        }
    }

    /// OMG-MEGA's state, or a typed error naming what the run holds.
    pub fn as_omg_mega(&mut self) -> Result<&mut OmgMegaState, EmitterError> {
        match self {
            EmitterState::OmgMega(s) => Ok(s),
            other => Err(other.mismatch("omg-mega")),
        }
    }

    /// PBT-ME's state, or a typed error naming what the run holds.
    pub fn as_pbt_me(&mut self) -> Result<&mut PbtMeState, EmitterError> {
        match self {
            EmitterState::PbtMe(s) => Ok(s),
            other => Err(other.mismatch("pbt-me")),
        }
    }

    /// CCQD's state on conv policies, or a typed error naming what the run holds.
    pub fn as_ccqd_conv(&mut self) -> Result<&mut CcqdConvState, EmitterError> {
        match self {
            EmitterState::CcqdConv(s) => Ok(s),
            other => Err(other.mismatch("ccqd (conv policies)")),
        }
    }

    /// DQN-ME's state, or a typed error naming what the run holds.
    pub fn as_dqn_me(&mut self) -> Result<&mut DqnMeState, EmitterError> {
        match self {
            EmitterState::DqnMe(s) => Ok(s),
            other => Err(other.mismatch("dqn-me")),
        }
    }

    pub fn kind(&self) -> &'static str {
        match self {
            EmitterState::Stateless => "stateless (me)",
            EmitterState::PgaMe(_) => "pga-me",
            EmitterState::Ccqd(_) => "ccqd",
            EmitterState::QdPg(_) => "qd-pg",
            EmitterState::OmgMega(_) => "omg-mega",
            EmitterState::PbtMe(_) => "pbt-me",
            EmitterState::DqnMe(_) => "dqn-me",
            EmitterState::CcqdConv(_) => "ccqd (conv policies)",
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EmitterError {
    #[error("the run state holds {found} emitter state, but the config's algorithm needs {want}")]
    StateMismatch {
        found: &'static str,
        want: &'static str,
    },
    #[error("transitions do not fit the replay buffer: {0}")]
    Replay(#[from] crate::replay::ReplayError),
    #[error("transitions do not fit the frame replay buffer: {0}")]
    Frames(#[from] crate::frames::FrameError),
    #[error("{0}")]
    Layout(String),
    #[error(transparent)]
    Device(#[from] crate::nn::device::DeviceError),
    #[error("network computation failed: {0}")]
    Nn(#[from] candle_core::Error),
    #[error("the emitter's own episodes failed: {0}")]
    Envs(#[from] EvalError),
    #[error("tell got {got} offspring's results, but ask proposed {want}")]
    Untold { got: usize, want: usize },
    #[error(
        "archive cell {cell} holds an elite but no PBT-ME agent: the run state is inconsistent"
    )]
    MissingAgent { cell: usize },
}

/// What `tell` learns from: the archive after insertion (read only), and
/// per offspring its evaluation, insertion status and cell; and the envs,
/// for emitters whose agents collect experience of their own (PBT-ME).
pub struct Feedback<'a> {
    pub archive: &'a Archive,
    pub evaluation: &'a Evaluation,
    pub statuses: &'a [AddStatus],
    pub cells: &'a [usize],
    pub envs: &'a mut dyn Envs,
}

pub trait Emitter: Send + Sync {
    /// The state of a new run.
    fn init_state(&self, rng: &mut ChaCha8Rng) -> EmitterState;

    /// The first generation (the archive is empty): `n` random policies by default.
    fn initial(
        &self,
        _state: &mut EmitterState,
        layout: &PolicyLayout,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        Ok((0..n).map(|_| layout.init(rng)).collect())
    }

    /// One generation's offspring from a non-empty archive.
    fn ask(
        &self,
        state: &mut EmitterState,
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
        _state: &mut EmitterState,
        _feedback: Feedback<'_>,
        _rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        Ok(())
    }
}

/// The emitter of the config's algorithm for policies of `layout` and
/// descriptors of `desc_dim`, its networks on the config's device.
pub fn for_config(
    config: &RunConfig,
    layout: &PolicyLayout,
    desc_dim: usize,
) -> Result<Box<dyn Emitter>, EmitterError> {
    let iso = IsoLineEmitter::from_config(&config.me);
    if config.algo == Algo::Me {
        // Iso-LineDD varies flat parameters: any network.
        return Ok(Box::new(iso));
    }
    if let (Algo::DqnMe | Algo::Ccqd, Some(conv)) = (config.algo, layout.conv()) {
        // Conv Q-networks, trained by double DQN.
        let conv = crate::nn::conv::Conv::new(conv.clone()).map_err(EmitterError::Layout)?;
        let device = config.device.open()?;
        return Ok(match config.algo {
            Algo::DqnMe => Box::new(DqnMeEmitter::new(config, conv, &device)),
            _ => Box::new(CcqdConvEmitter::new(config, conv, &device)?),
        });
    }
    if config.algo == Algo::DqnMe {
        return Err(EmitterError::Layout(format!(
            "dqn-me trains conv Q-networks on image tasks with discrete actions; this run's policy is {}",
            layout.describe()
        )));
    }
    let Some(layout) = layout.mlp() else {
        return Err(EmitterError::Layout(format!(
            "{} trains MLP policies with continuous actions; this run's policy is {} (on image tasks: --algo me, dqn-me or ccqd)",
            config.algo.name(),
            layout.describe()
        )));
    };
    let device = config.device.open()?;
    Ok(match config.algo {
        Algo::Me | Algo::DqnMe => unreachable!("returned above"),
        Algo::PgaMe => Box::new(PgaMeEmitter::new(config, layout, &device)),
        Algo::Ccqd => Box::new(CcqdEmitter::new(config, layout, &device)?),
        Algo::QdPg => Box::new(QdPgEmitter::new(config, layout, desc_dim, &device)),
        Algo::OmgMega => Box::new(OmgMegaEmitter::new(config, layout, desc_dim, &device)),
        Algo::PbtMe => Box::new(PbtMeEmitter::new(config, layout, &device)),
    })
}

/// Iso-LineDD between two uniformly drawn archive parents (MAP-Elites).
pub struct IsoLineEmitter {
    pub batch_size: usize,
    pub iso_sigma: f32,
    pub line_sigma: f32,
}

impl IsoLineEmitter {
    /// MAP-Elites' operator as the config sets it (`me.*`).
    pub fn from_config(me: &crate::config::MeConfig) -> Self {
        IsoLineEmitter {
            batch_size: me.batch_size,
            iso_sigma: me.iso_sigma,
            line_sigma: me.line_sigma,
        }
    }

    /// `n` Iso-LineDD offspring of uniform parent pairs. Parents and one
    /// seed per offspring are drawn in order, then the offspring are built
    /// in parallel: the same result on any core count.
    pub fn offspring(
        &self,
        archive: &Archive,
        n: usize,
        mut rng: &mut ChaCha8Rng,
    ) -> Vec<Vec<f32>> {
        let jobs: Vec<(&[f32], &[f32], u64)> = (0..n)
            .map(|_| {
                let p = archive.sample(&mut rng, 2);
                (
                    p[0].params.as_slice(),
                    p[1].params.as_slice(),
                    rng.random::<u64>(),
                )
            })
            .collect();
        let (iso, line) = (self.iso_sigma, self.line_sigma);
        jobs.into_par_iter()
            .map(|(x1, x2, seed)| {
                iso_line_dd(x1, x2, iso, line, &mut ChaCha8Rng::seed_from_u64(seed))
            })
            .collect()
    }
}

impl Emitter for IsoLineEmitter {
    fn init_state(&self, _rng: &mut ChaCha8Rng) -> EmitterState {
        EmitterState::Stateless
    }

    fn ask(
        &self,
        state: &mut EmitterState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        if !matches!(state, EmitterState::Stateless) {
            return Err(EmitterError::StateMismatch {
                found: state.kind(),
                want: EmitterState::Stateless.kind(),
            });
        }
        Ok(self.offspring(archive, self.batch_size, rng))
    }
}

/// `n` uniform archive parents and one seed each, drawn in that order:
/// what every gradient variation operator starts from.
pub fn parents_and_seeds(
    archive: &Archive,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<Vec<f32>>, Vec<u64>) {
    let parents: Vec<Vec<f32>> = archive
        .sample(rng, n)
        .into_iter()
        .map(|e| e.params.clone())
        .collect();
    let seeds = (0..parents.len()).map(|_| rng.random()).collect();
    (parents, seeds)
}

#[cfg(test)]
pub(crate) mod test_support;

/// The seed of generation `generation`'s random stream in a run seeded `seed`.
pub fn seed_for(seed: u64, generation: u64) -> u64 {
    let mut z = seed ^ generation.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Per-env reset seeds for one generation.
pub fn reset_seeds(rng: &mut impl Rng, n: usize) -> Vec<u64> {
    (0..n).map(|_| rng.random()).collect()
}

/// The same `n` reset seeds every generation of a run seeded `seed`
/// (`eval.reset = "fixed"`): batch position `i` always starts from one state.
pub fn fixed_reset_seeds(seed: u64, n: usize) -> Vec<u64> {
    // A stream of its own, apart from the generations' and the emitter's.
    (0..n as u64)
        .map(|i| seed_for(seed_for(seed, u64::MAX - 1), i))
        .collect()
}
