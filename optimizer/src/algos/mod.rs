//! The algorithms, one folder each, every one an [`Emitter`] for the
//! generation loop of [`crate::qd::mapelites`].
//!
//! * [`me`]: MAP-Elites, Iso-LineDD and nothing learned;
//! * [`pga_me`]: PGA-ME, Iso-LineDD plus TD3 policy-gradient offspring;
//! * [`dcrl_me`]: DCRL-ME, Iso-LineDD plus descriptor-conditioned PG offspring and actors;
//! * [`qd_pg`]: QD-PG, quality and diversity (novelty) policy gradients;
//! * [`omg_mega`]: OMG-MEGA, gradient arborescence on fitness and descriptor critics;
//! * [`pbt_me`]: PBT-ME, a population of SAC agents that collect their own experience;
//! * [`dqn_me`]: DQN-ME, double-DQN offspring of conv Q-networks;
//! * [`ccqd`]: CCQD, coevolved representations and decision parts with PeVFAs.
//!
//! This module is the registry: the [`Algo`] a config names, the emitter
//! [`emitter_for`] builds for it, and the [`EmitterState`] a run's
//! checkpoint holds whichever algorithm it runs.

use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::policy::{MlpLayout, PolicyLayout};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};

pub mod ccqd;
pub mod config;
#[cfg(test)]
mod cuda_tests;
pub mod dcrl_me;
pub mod dqn_me;
pub mod me;
pub mod omg_mega;
pub mod pbt_me;
pub mod pga_me;
pub mod qd_pg;

/// Which QD algorithm a run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// MAP-Elites with Iso-LineDD variation.
    Me,
    /// PGA-ME: Iso-LineDD plus TD3 policy-gradient offspring and a greedy actor.
    PgaMe,
    /// CCQD: coevolved representations and decision parts with PeVFA critics.
    Ccqd,
    /// QD-PG: Iso-LineDD plus quality and diversity (novelty) policy-gradient offspring.
    QdPg,
    /// OMG-MEGA: Iso-LineDD plus gradient arborescence on critics of fitness and descriptors.
    OmgMega,
    /// PBT-ME (SAC): a population of SAC agents trained and evolved with MAP-Elites.
    PbtMe,
    /// DQN-ME: Iso-LineDD plus double-DQN offspring and a greedy Q-network
    /// (conv policies on image tasks: Atari).
    DqnMe,
    /// DCRL-ME: Iso-LineDD plus descriptor-conditioned PG offspring and
    /// the conditioned actor injected at archive descriptors.
    DcrlMe,
}

impl Algo {
    pub const ALL: &[Algo] = &[
        Algo::Me,
        Algo::PgaMe,
        Algo::Ccqd,
        Algo::QdPg,
        Algo::OmgMega,
        Algo::PbtMe,
        Algo::DqnMe,
        Algo::DcrlMe,
    ];

    /// The name `--algo` takes (as the config spells it).
    pub fn name(self) -> &'static str {
        match self {
            Algo::Me => "me",
            Algo::PgaMe => "pga-me",
            Algo::Ccqd => "ccqd",
            Algo::QdPg => "qd-pg",
            Algo::OmgMega => "omg-mega",
            Algo::PbtMe => "pbt-me",
            Algo::DqnMe => "dqn-me",
            Algo::DcrlMe => "dcrl-me",
        }
    }
}

/// One algorithm's emitter state, as the run state's [`EmitterState`] holds it.
pub trait Stored: Sized {
    /// What errors call it.
    const KIND: &'static str;
    fn store(self) -> EmitterState;
    /// The state, if `state` holds this algorithm's.
    fn find(state: &mut EmitterState) -> Option<&mut Self>;

    /// The state, or a typed error naming what the run holds.
    fn of(state: &mut EmitterState) -> Result<&mut Self, EmitterError> {
        let found = state.kind();
        Self::find(state).ok_or(EmitterError::StateMismatch {
            found,
            want: Self::KIND,
        })
    }
}

/// The emitter states of the registered algorithms: [`EmitterState`]'s
/// variants (checkpoints name them: a variant is never renamed) and how
/// each algorithm's state is found in it.
macro_rules! emitter_states {
    ($($(#[$doc:meta])* $variant:ident($state:ty) = $kind:literal,)*) => {
        /// What the run's emitter carries between generations, whichever
        /// algorithm it is: the part of a checkpoint the algorithm owns.
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        pub enum EmitterState {
            /// MAP-Elites learns nothing.
            Stateless,
            $($(#[$doc])* $variant(Box<$state>),)*
        }

        impl EmitterState {
            /// The algorithm whose state this is, as errors name it.
            pub fn kind(&self) -> &'static str {
                match self {
                    EmitterState::Stateless => <() as Stored>::KIND,
                    $(EmitterState::$variant(_) => $kind,)*
                }
            }
        }

        $(impl Stored for $state {
            const KIND: &'static str = $kind;

            fn store(self) -> EmitterState {
                EmitterState::$variant(Box::new(self))
            }

            fn find(state: &mut EmitterState) -> Option<&mut Self> {
                match state {
                    EmitterState::$variant(s) => Some(s),
                    _ => None,
                }
            }
        })*
    };
}

emitter_states! {
    PgaMe(pga_me::PgaMeState) = "pga-me",
    Ccqd(ccqd::CcqdState) = "ccqd",
    QdPg(qd_pg::QdPgState) = "qd-pg",
    OmgMega(omg_mega::OmgMegaState) = "omg-mega",
    PbtMe(pbt_me::PbtMeState) = "pbt-me",
    DqnMe(dqn_me::DqnMeState) = "dqn-me",
    /// CCQD on conv policies.
    CcqdConv(ccqd::conv::CcqdConvState) = "ccqd (conv policies)",
    DcrlMe(dcrl_me::DcrlMeState) = "dcrl-me",
}

impl Stored for () {
    const KIND: &'static str = "stateless (me)";

    fn store(self) -> EmitterState {
        EmitterState::Stateless
    }

    fn find(state: &mut EmitterState) -> Option<&mut ()> {
        // A zero-sized value: leaking its box allocates nothing.
        matches!(state, EmitterState::Stateless).then(|| Box::leak(Box::new(())))
    }
}

/// An algorithm's emitter over the run state's [`EmitterState`]: what the
/// generation loop of a run drives, whichever algorithm it is.
struct Registered<E>(E);

impl<E> Emitter for Registered<E>
where
    E: Emitter,
    E::State: Stored,
{
    type State = EmitterState;

    fn init_state(&self, rng: &mut ChaCha8Rng) -> EmitterState {
        self.0.init_state(rng).store()
    }

    fn initial(
        &self,
        state: &mut EmitterState,
        layout: &PolicyLayout,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        self.0.initial(E::State::of(state)?, layout, n, rng)
    }

    fn ask(
        &self,
        state: &mut EmitterState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        self.0.ask(E::State::of(state)?, archive, rng)
    }

    fn needs_transitions(&self) -> bool {
        self.0.needs_transitions()
    }

    fn tell(
        &self,
        state: &mut EmitterState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        self.0.tell(E::State::of(state)?, feedback, rng)
    }
}

/// A run's emitter, boxed for the generation loop.
pub type RunEmitter = Box<dyn Emitter<State = EmitterState>>;

/// `emitter`, driven over the run state's [`EmitterState`].
pub fn registered<E>(emitter: E) -> RunEmitter
where
    E: Emitter + 'static,
    E::State: Stored,
{
    Box::new(Registered(emitter))
}

/// What an emitter knows of its task: the descriptors' bounds and the
/// reward offset (the TaskSpec's).
#[derive(Clone, Debug, PartialEq)]
pub struct TaskFacts {
    pub desc_low: Vec<f64>,
    pub desc_high: Vec<f64>,
    /// A bound on how negative one step's reward gets (`TaskSpec.reward_offset`).
    pub reward_offset: f64,
}

impl TaskFacts {
    pub fn of(spec: &ccqd_schemas::messages::env::TaskSpec) -> Self {
        TaskFacts {
            desc_low: spec.descriptor.low.clone(),
            desc_high: spec.descriptor.high.clone(),
            reward_offset: spec.reward_offset,
        }
    }

    /// Descriptors in `[0, 1]^dim` and no reward offset (tests, benches).
    pub fn unit(dim: usize) -> Self {
        TaskFacts {
            desc_low: vec![0.0; dim],
            desc_high: vec![1.0; dim],
            reward_offset: 0.0,
        }
    }

    pub fn desc_dim(&self) -> usize {
        self.desc_low.len()
    }
}

/// What an algorithm's emitter is built from: the config's sections, the
/// run's policies and task, and the device its networks train on.
pub struct Setup<'a> {
    pub config: &'a config::Configs<'a>,
    pub layout: &'a PolicyLayout,
    pub task: &'a TaskFacts,
    pub device: candle_core::Device,
}

impl Setup<'_> {
    pub fn desc_dim(&self) -> usize {
        self.task.desc_dim()
    }

    /// The MLP policies `algo` trains, or an error saying it trains no other.
    pub fn mlp(&self, algo: Algo) -> Result<&MlpLayout, EmitterError> {
        self.layout.mlp().ok_or_else(|| {
            EmitterError::Layout(format!(
                "{} trains MLP policies with continuous actions; this run's policy is {} (on image tasks: --algo me, dqn-me or ccqd)",
                algo.name(),
                self.layout.describe()
            ))
        })
    }

    /// The conv Q-networks of an image task's policies, if they are conv nets.
    pub fn conv(&self) -> Option<Result<crate::nn::conv::Conv, EmitterError>> {
        self.layout
            .conv()
            .map(|c| crate::nn::conv::Conv::new(c.clone()).map_err(EmitterError::Layout))
    }
}

/// The emitter of `algo` for policies of `layout` on `task`, its networks
/// on the config's device. Each algorithm's module says which policies it trains.
pub fn emitter_for(
    algo: Algo,
    config: &config::Configs<'_>,
    layout: &PolicyLayout,
    task: &TaskFacts,
) -> Result<RunEmitter, EmitterError> {
    let setup = Setup {
        config,
        layout,
        task,
        device: config.device.open()?,
    };
    match algo {
        Algo::Me => me::emitter(&setup),
        Algo::PgaMe => pga_me::emitter(&setup),
        Algo::Ccqd => ccqd::emitter(&setup),
        Algo::QdPg => qd_pg::emitter(&setup),
        Algo::OmgMega => omg_mega::emitter(&setup),
        Algo::PbtMe => pbt_me::emitter(&setup),
        Algo::DqnMe => dqn_me::emitter(&setup),
        Algo::DcrlMe => dcrl_me::emitter(&setup),
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::policy::MlpLayout;
    use crate::qd::archive::Tessellation;

    /// A checkpoint of another algorithm's run is a typed error naming both.
    #[test]
    fn a_foreign_state_is_a_typed_error() {
        let layout = PolicyLayout::Mlp(MlpLayout::new(3, &[4], 2));
        let config = crate::testing::small_config("pga-me");
        let emitter = emitter_for(
            config.algo,
            &config.algo_configs(),
            &layout,
            &TaskFacts::unit(1),
        )
        .unwrap();
        let archive = Archive::new(Tessellation::Grid {
            cells: vec![2],
            low: vec![0.0],
            high: vec![1.0],
        });
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let e = emitter
            .ask(&mut EmitterState::Stateless, &archive, &mut rng)
            .unwrap_err();
        assert!(
            e.to_string().contains("stateless (me)") && e.to_string().contains("pga-me"),
            "{e}"
        );
        let mut state = emitter.init_state(&mut rng);
        assert_eq!(state.kind(), "pga-me");
        assert!(<() as Stored>::find(&mut state).is_none());
        assert!(<()>::find(&mut EmitterState::Stateless).is_some());
    }
}
