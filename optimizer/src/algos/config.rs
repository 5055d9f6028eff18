//! What every algorithm's config shares: the sections of a run's config
//! that algorithms read ([`Configs`]), the check of a setting
//! ([`Invalid`], [`ensure`]), and how a generation's batch divides
//! ([`Composition`]).

use crate::algos::ccqd::CcqdConfig;
use crate::algos::dcrl_me::DcrlConfig;
use crate::algos::dqn_me::DqnConfig;
use crate::algos::me::MeConfig;
use crate::algos::omg_mega::OmgMegaConfig;
use crate::algos::pbt_me::PbtConfig;
use crate::algos::pga_me::PgaConfig;
use crate::algos::qd_pg::QdPgConfig;
use crate::algos::Algo;
use crate::learn::td3::Td3Config;
use crate::nn::DeviceKind;

/// A setting outside what it allows: the field, its value, and what is allowed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field} = {value}: {allowed}")]
pub struct Invalid {
    pub field: &'static str,
    pub value: String,
    pub allowed: &'static str,
}

/// `Ok` when `ok`, else the setting `field` of `value` is [`Invalid`].
pub fn ensure(
    ok: bool,
    field: &'static str,
    value: impl FnOnce() -> String,
    allowed: &'static str,
) -> Result<(), Invalid> {
    if ok {
        Ok(())
    } else {
        Err(Invalid {
            field,
            value: value(),
            allowed,
        })
    }
}

/// `Ok` when each learning rate of `rates` is finite and positive.
pub fn ensure_rates(rates: &[(&'static str, f32)]) -> Result<(), Invalid> {
    for &(field, v) in rates {
        ensure(
            v > 0.0 && v.is_finite(),
            field,
            || v.to_string(),
            "a finite learning rate > 0",
        )?;
    }
    Ok(())
}

/// The sections of a run's config that the algorithms read, borrowed
/// from it (`RunConfig::algo_configs`).
#[derive(Clone, Copy, Debug)]
pub struct Configs<'a> {
    pub me: &'a MeConfig,
    pub td3: &'a Td3Config,
    pub pga: &'a PgaConfig,
    pub ccqd: &'a CcqdConfig,
    pub qdpg: &'a QdPgConfig,
    pub omg: &'a OmgMegaConfig,
    pub pbt: &'a PbtConfig,
    pub dqn: &'a DqnConfig,
    pub dcrl: &'a DcrlConfig,
    /// Where the networks train.
    pub device: DeviceKind,
}

/// What a section's check reads of the rest of the run.
#[derive(Clone, Copy, Debug)]
pub struct Context {
    /// Whether the run's algorithm is the one the section configures
    /// (counts against the batch are checked only then).
    pub active: bool,
    /// Offspring per generation (`me.batch_size`).
    pub batch_size: usize,
    /// Random policies of the first generation (`me.init_size`).
    pub init_size: usize,
    /// The most layers a policy of the run can have: its MLP's hidden
    /// layers, or its conv net's convolutions and dense layers.
    pub policy_layers: usize,
}

impl Configs<'_> {
    /// Checks every section; `algo`'s counts also against the batch.
    pub fn validate(&self, algo: Algo, policy_layers: usize) -> Result<(), Invalid> {
        let at = |a: Algo| Context {
            active: algo == a,
            batch_size: self.me.batch_size,
            init_size: self.me.init_size,
            policy_layers,
        };
        self.me.validate()?;
        crate::algos::pga_me::validate_td3(self.td3)?;
        self.pga.validate(&at(Algo::PgaMe))?;
        self.ccqd.validate(&at(Algo::Ccqd))?;
        self.qdpg.validate(&at(Algo::QdPg))?;
        self.omg.validate(&at(Algo::OmgMega))?;
        self.pbt.validate(&at(Algo::PbtMe))?;
        self.dqn.validate(&at(Algo::DqnMe))?;
        self.dcrl.validate(&at(Algo::DcrlMe))?;
        Ok(())
    }
}

/// How a generation's batch divides: gradient offspring, greedy policies,
/// and Iso-LineDD offspring for the rest, asked for in that order of
/// computation but offered as (Iso-LineDD, gradient, greedy).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Composition {
    pub iso: usize,
    pub gradient: usize,
    pub greedy: usize,
}

impl Composition {
    /// `gradient` and `greedy` offspring, Iso-LineDD for the rest of `batch`.
    pub fn of(batch: usize, gradient: usize, greedy: usize) -> Self {
        Composition {
            iso: batch.saturating_sub(gradient + greedy),
            gradient,
            greedy,
        }
    }

    /// Whether the gradient and greedy offspring fit in `batch` (`of`
    /// leaves no Iso-LineDD then, but does not say whether they overflowed).
    pub fn fits(&self, batch: usize) -> bool {
        self.gradient + self.greedy <= batch
    }
}
