//! Run configuration: presets (`paper`, `cpu`, `atari`, `atari-cpu`), a
//! TOML file on top, then
//! `--set key=value` overrides, then explicit flags. Unknown fields and bad
//! values are errors that name the field and the allowed values.

use serde::{Deserialize, Serialize};

use ccqd_schemas::messages::env::TaskSpec;
use ccqd_schemas::nets::conv::{ConvLayer, ConvLayout, Nonlinearity};
use ccqd_schemas::nets::layout::{discrete_actions, PolicyLayout};
use ccqd_schemas::nets::mlp::MlpLayout;
use ccqd_schemas::wire::array::DType;

pub use crate::learn::td3::Td3Config;

pub use crate::algos::ccqd::{CcqdConfig, Pairing};
pub use crate::algos::config::Invalid;
use crate::algos::config::{ensure, Configs};
pub use crate::algos::dcrl_me::DcrlConfig;
pub use crate::algos::dqn_me::DqnConfig;
pub use crate::algos::me::MeConfig;
pub use crate::algos::omg_mega::OmgMegaConfig;
pub use crate::algos::pbt_me::PbtConfig;
pub use crate::algos::pga_me::PgaConfig;
pub use crate::algos::qd_pg::QdPgConfig;
pub use crate::algos::Algo;

pub use crate::qd::mapelites::{EvalConfig, ResetMode};
use crate::qd::mapelites::{LoopConfig, Stop};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArchiveKind {
    /// MAP-Elites on CVT cells (`cells` centroids).
    Cvt,
    /// MAP-Elites on a grid of `grid_bins` per dimension.
    Grid,
    /// Dominated Novelty Search: a population of `cells` solutions,
    /// measured on the CVT of `cells` centroids.
    Dns,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Hidden layer sizes of the tanh MLP (tasks with vector observations).
    pub hidden: Vec<usize>,
    /// The conv net of tasks with image observations. Absent in configs
    /// written before conv policies: their runs are MLP runs, which never
    /// read it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conv: Option<ConvPolicyConfig>,
}

/// The conv policy's layers; its input (`[C, H, W]`) and outputs (one per
/// discrete action) come from the task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvPolicyConfig {
    /// `{filters, kernel, stride}` per convolution ("valid", no padding).
    pub convs: Vec<ConvLayer>,
    /// Dense hidden layers after the convolutions.
    pub hidden: Vec<usize>,
    pub conv_activation: Nonlinearity,
    pub hidden_activation: Nonlinearity,
}

impl PolicyConfig {
    /// The policy for `spec`'s task: the conv net for u8 `[C, H, W]` image
    /// observations (channels first), else the MLP over the flattened
    /// observation; or why neither can drive it.
    pub fn layout_for(&self, spec: &TaskSpec) -> Result<PolicyLayout, String> {
        let obs = &spec.observation_space;
        let layout = match obs.shape.as_slice() {
            &[c, h, w] if obs.dtype == DType::U8 => {
                let conv = self.conv.as_ref().ok_or_else(|| {
                    format!(
                        "task {} has image observations {:?} and this config no policy.conv",
                        spec.name, obs.shape
                    )
                })?;
                let outputs = discrete_actions(spec).ok_or_else(|| {
                    format!(
                        "task {} has image observations and {} {:?} actions: conv policies choose among discrete actions (i64 of shape [1], bounds [0, k - 1])",
                        spec.name,
                        spec.action_space.dtype.name(),
                        spec.action_space.shape
                    )
                })?;
                PolicyLayout::Conv(ConvLayout {
                    input: [c as usize, h as usize, w as usize],
                    convs: conv.convs.clone(),
                    hidden: conv.hidden.clone(),
                    outputs,
                    conv_activation: conv.conv_activation,
                    hidden_activation: conv.hidden_activation,
                })
            }
            _ => PolicyLayout::Mlp(MlpLayout::new(
                obs.dim(),
                &self.hidden,
                spec.action_space.dim(),
            )),
        };
        layout.fits(spec)?;
        Ok(layout)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArchiveConfig {
    pub kind: ArchiveKind,
    /// CVT: number of centroids. DNS: the population's size, and the
    /// centroids of the CVT that measures it.
    pub cells: usize,
    /// CVT: uniform samples k-means runs on.
    pub cvt_samples: usize,
    /// CVT: seed of the k-means (centroids are shared across runs).
    pub cvt_seed: u64,
    /// Grid: bins per descriptor dimension.
    pub grid_bins: usize,
    /// DNS: each solution competes by the mean distance to its `dns_k`
    /// nearest fitter ones (absent in configs written before DNS: 3).
    #[serde(default = "default_dns_k")]
    pub dns_k: usize,
}

fn default_dns_k() -> usize {
    3
}

/// Everything a run needs, resolved from a preset, a file, `--set`
/// overrides and flags ([`resolve`]), and written whole into the run
/// directory's `config.toml`. The top-level keys say what runs where and
/// for how long; the tables configure the policy, the archive, the
/// evaluation, MAP-Elites' variation, and each algorithm's section (each
/// defined beside its algorithm in `algos/`). A resume may change only
/// [`RESUMABLE_FIELDS`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub task: String,
    pub algo: Algo,
    /// What tables and figures call the run: a study variant's name
    /// (absent: the algorithm's). Only a name: [`RunConfig::same_run`] ignores it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    pub seed: u64,
    /// Stop once this many env steps were spent.
    pub budget: u64,
    /// Steps per episode; absent: the task's own `default_episode_len`
    /// (from the env server's spec), which a new run then records here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_len: Option<u32>,
    /// Write a checkpoint every this many generations (and at the end).
    pub checkpoint_every: u64,
    /// Also stop after this many generations (0: only the budget stops a run).
    #[serde(default)]
    pub max_generations: u64,
    /// Where the networks train: `cpu` (the default) or `cuda` (`--device`).
    #[serde(default)]
    pub device: crate::nn::DeviceKind,
    pub policy: PolicyConfig,
    pub archive: ArchiveConfig,
    /// Absent in configs written before it existed: fresh resets.
    #[serde(default)]
    pub eval: EvalConfig,
    pub me: MeConfig,
    pub td3: Td3Config,
    pub pga: PgaConfig,
    pub ccqd: CcqdConfig,
    /// Absent in configs written before QD-PG existed: the paper's values.
    #[serde(default)]
    pub qdpg: QdPgConfig,
    /// Absent in configs written before OMG-MEGA existed: the paper's values.
    #[serde(default)]
    pub omg: OmgMegaConfig,
    /// Absent in configs written before PBT-ME existed: the paper's values.
    #[serde(default)]
    pub pbt: PbtConfig,
    /// Absent in configs written before DQN-ME existed: the official values.
    #[serde(default)]
    pub dqn: DqnConfig,
    /// Absent in configs written before DCRL-ME existed: the paper preset's values.
    #[serde(default)]
    pub dcrl: DcrlConfig,
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown preset {0:?} (allowed: {names})", names = preset_names().collect::<Vec<_>>().join(", "))]
    Preset(String),
    #[error("config {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("--set {0:?}: expected key=value, e.g. me.batch_size=50")]
    Override(String),
    #[error(transparent)]
    Device(crate::nn::device::DeviceError),
    #[error("invalid config: {0}")]
    Invalid(#[from] Invalid),
}

/// The presets, each a stack of `optimizer/presets/*.toml` files merged in
/// order: `paper` is whole, the others list only what they change.
const PRESETS: [(&str, &[&str]); 4] = [
    ("paper", &[PAPER]),
    ("cpu", &[PAPER, CPU]),
    ("atari", &[PAPER, ATARI]),
    ("atari-cpu", &[PAPER, CPU, ATARI, ATARI_CPU]),
];
const PAPER: &str = include_str!("../../../presets/paper.toml");
const CPU: &str = include_str!("../../../presets/cpu.toml");
const ATARI: &str = include_str!("../../../presets/atari.toml");
const ATARI_CPU: &str = include_str!("../../../presets/atari-cpu.toml");

/// The names `--preset` takes.
pub fn preset_names() -> impl Iterator<Item = &'static str> {
    PRESETS.iter().map(|(name, _)| *name)
}

/// A preset as the TOML table it resolves to.
pub fn preset(name: &str) -> Result<toml::Table, ConfigError> {
    let (_, layers) = PRESETS
        .iter()
        .find(|(n, _)| *n == name)
        .ok_or_else(|| ConfigError::Preset(name.to_string()))?;
    let mut table = toml::Table::new();
    for layer in *layers {
        merge(
            &mut table,
            toml::from_str(layer).expect("the presets parse"),
        );
    }
    Ok(table)
}

/// Merges `over` into `base`, table by table.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Parses one `key.path=value` override; the value is TOML, or a bare string.
pub fn parse_override(s: &str) -> Result<toml::Table, ConfigError> {
    let (key, value) = s
        .split_once('=')
        .ok_or_else(|| ConfigError::Override(s.to_string()))?;
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut table = toml::Table::new();
    let parts: Vec<&str> = key.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(ConfigError::Override(s.to_string()));
    }
    let mut cur = &mut table;
    for p in &parts[..parts.len() - 1] {
        cur = cur
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .unwrap();
    }
    cur.insert(parts[parts.len() - 1].to_string(), value);
    Ok(table)
}

/// Resolves preset + file + overrides into a validated config.
pub fn resolve(
    preset_name: &str,
    file: Option<&std::path::Path>,
    overrides: &[toml::Table],
) -> Result<RunConfig, ConfigError> {
    let mut table = preset(preset_name)?;
    if let Some(path) = file {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Parse {
            origin: path.display().to_string(),
            message: e.to_string(),
        })?;
        let t: toml::Table = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            origin: path.display().to_string(),
            message: e.to_string(),
        })?;
        merge(&mut table, t);
    }
    for o in overrides {
        merge(&mut table, o.clone());
    }
    let config: RunConfig =
        toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse {
                origin: "resolved".into(),
                message: e.to_string(),
            })?;
    config.validate()?;
    Ok(config)
}

impl RunConfig {
    /// When the run is done: its budget of env steps, or its generations.
    pub fn stop(&self) -> Stop {
        Stop {
            budget: self.budget,
            max_generations: self.max_generations,
        }
    }

    /// What the generation loop reads of the run's settings.
    pub fn loop_config(&self) -> LoopConfig {
        LoopConfig {
            seed: self.seed,
            init_size: self.me.init_size,
            reset: self.eval.reset,
            stop: self.stop(),
        }
    }

    /// The sections of the config that the algorithms read.
    pub fn algo_configs(&self) -> Configs<'_> {
        Configs {
            me: &self.me,
            td3: &self.td3,
            pga: &self.pga,
            ccqd: &self.ccqd,
            qdpg: &self.qdpg,
            omg: &self.omg,
            pbt: &self.pbt,
            dqn: &self.dqn,
            dcrl: &self.dcrl,
            device: self.device,
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        ensure(
            self.budget > 0,
            "budget",
            || "0".into(),
            "a positive number of env steps",
        )?;
        ensure(
            self.episode_len != Some(0),
            "episode_len",
            || "0".into(),
            "at least 1",
        )?;
        ensure(
            !self.policy.hidden.is_empty() && !self.policy.hidden.contains(&0),
            "policy.hidden",
            || format!("{:?}", self.policy.hidden),
            "one or more positive layer sizes",
        )?;
        if let Some(c) = &self.policy.conv {
            ensure(
                !c.convs.is_empty()
                    && c
                        .convs
                        .iter()
                        .all(|l| l.filters > 0 && l.kernel > 0 && l.stride > 0)
                    && !c.hidden.contains(&0),
                "policy.conv",
                || format!("{:?} then {:?}", c.convs, c.hidden),
                "one or more convolutions of positive filters, kernel and stride, then positive dense sizes",
            )?;
        }
        let a = &self.archive;
        ensure(
            a.cells > 0 && a.cvt_samples >= a.cells,
            "archive.cells",
            || format!("{} (cvt_samples {})", a.cells, a.cvt_samples),
            "at least 1, and at most archive.cvt_samples",
        )?;
        ensure(
            a.grid_bins > 0,
            "archive.grid_bins",
            || "0".into(),
            "at least 1",
        )?;
        ensure(
            a.kind != ArchiveKind::Dns || (a.dns_k >= 1 && a.dns_k < a.cells),
            "archive.dns_k",
            || format!("{} (archive.cells {})", a.dns_k, a.cells),
            "at least 1 and less than archive.cells, the population's size",
        )?;
        self.device.check().map_err(ConfigError::Device)?;
        let conv_layers = self
            .policy
            .conv
            .as_ref()
            .map_or(0, |c| c.convs.len() + c.hidden.len());
        self.algo_configs()
            .validate(self.algo, self.policy.hidden.len().max(conv_layers))?;
        ensure(
            self.checkpoint_every > 0,
            "checkpoint_every",
            || "0".into(),
            "at least 1 generation",
        )?;
        Ok(())
    }
}

/// One setting in which two configs differ: its dotted name
/// (`ccqd.train_steps`) and each side's value, as `config.toml` writes it.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigChange {
    pub field: String,
    pub this: String,
    pub other: String,
}

impl std::fmt::Display for ConfigChange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {} -> {}", self.field, self.this, self.other)
    }
}

/// The settings a resume may change: how far the run goes, how often it
/// checkpoints, and where it trains (a resume on another device continues
/// the run, though not to the digit). Everything else is what the
/// checkpointed state was made with.
pub const RESUMABLE_FIELDS: [&str; 4] = ["budget", "max_generations", "checkpoint_every", "device"];

impl RunConfig {
    /// Whether `other` configures the same run: equal in everything but
    /// the label and the sections of other algorithms, which this run never
    /// reads (a run made before an algorithm existed recorded that
    /// algorithm's defaults, not the preset's values).
    pub fn same_run(&self, other: &RunConfig) -> bool {
        self.differences(other).is_empty()
    }

    /// The config as `config.toml` holds it.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("configs serialise")
    }

    /// The settings this run reads in which `other` differs from it, by name.
    pub fn differences(&self, other: &RunConfig) -> Vec<ConfigChange> {
        let as_json = |c: &RunConfig| serde_json::to_value(c).expect("configs serialise");
        let mut changes = Vec::new();
        json_differences(
            "",
            &as_json(self),
            &as_json(&self.as_read_by_this_run(other)),
            &mut changes,
        );
        changes
    }

    /// `other` with what this run never reads (the label, other algorithms'
    /// sections, an absent conv section, DNS's k unless it is a DNS run)
    /// taken from this run.
    fn as_read_by_this_run(&self, other: &RunConfig) -> RunConfig {
        let mut other = other.clone();
        other.label = self.label.clone();
        if self.policy.conv.is_none() || other.policy.conv.is_none() {
            // A config from before conv policies: an MLP run.
            other.policy.conv = self.policy.conv.clone();
        }
        if self.algo != Algo::Ccqd {
            other.ccqd = self.ccqd.clone();
        }
        if self.algo != Algo::QdPg {
            other.qdpg = self.qdpg.clone();
        }
        if self.algo != Algo::OmgMega {
            other.omg = self.omg.clone();
        }
        if self.algo != Algo::PbtMe {
            other.pbt = self.pbt.clone();
        }
        if self.algo != Algo::DcrlMe {
            other.dcrl = self.dcrl.clone();
        }
        if self.archive.kind != ArchiveKind::Dns {
            other.archive.dns_k = self.archive.dns_k;
        }
        // CCQD on conv policies reads DQN's settings too.
        if self.algo != Algo::DqnMe && self.algo != Algo::Ccqd {
            other.dqn = self.dqn.clone();
        }
        other
    }
}

/// Appends the leaves in which `a` and `b` differ, named by their dotted
/// path under `prefix`; arrays and scalars compare whole.
fn json_differences(
    prefix: &str,
    a: &serde_json::Value,
    b: &serde_json::Value,
    out: &mut Vec<ConfigChange>,
) {
    use serde_json::Value;
    let name = |k: &str| match prefix {
        "" => k.to_string(),
        p => format!("{p}.{k}"),
    };
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for (k, va) in x {
                json_differences(&name(k), va, y.get(k).unwrap_or(&Value::Null), out);
            }
            for (k, vb) in y.iter().filter(|(k, _)| !x.contains_key(*k)) {
                json_differences(&name(k), &Value::Null, vb, out);
            }
        }
        (a, b) if a != b => out.push(ConfigChange {
            field: prefix.to_string(),
            this: shown(a),
            other: shown(b),
        }),
        _ => {}
    }
}

/// A config value as `config.toml` writes it: arrays with spaces, and the
/// f32 settings (which JSON widens to f64: 0.005 -> 0.004999999888241291)
/// at their own precision.
fn shown(v: &serde_json::Value) -> String {
    use serde_json::Value;
    match v {
        Value::Array(items) => {
            let items: Vec<String> = items.iter().map(shown).collect();
            format!("[{}]", items.join(", "))
        }
        Value::Number(n) => match n.as_f64() {
            Some(f) if !n.is_i64() && !n.is_u64() && f64::from(f as f32) == f => {
                format!("{}", f as f32)
            }
            _ => n.to_string(),
        },
        Value::Null => "(absent)".into(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_resolve_and_overrides_apply() {
        let c = resolve("paper", None, &[]).unwrap();
        assert_eq!(
            (c.archive.cells, c.policy.hidden.clone(), c.me.batch_size),
            (1024, vec![256, 256], 100)
        );
        let c = resolve(
            "cpu",
            None,
            &[
                parse_override("me.batch_size=50").unwrap(),
                parse_override("task=ant_uni").unwrap(),
            ],
        )
        .unwrap();
        assert_eq!((c.me.batch_size, c.task.as_str()), (50, "ant_uni"));
    }

    #[test]
    fn the_cpu_preset_scales_ccqd_and_pga_me_alike() {
        // The paper's ratios between CCQD's and PGA-ME's training (#22):
        // the same critic steps and PG steps per generation, and the PeVFA's
        // cells per step cut by the same factor as the steps.
        let (paper, cpu) = (
            resolve("paper", None, &[]).unwrap(),
            resolve("cpu", None, &[]).unwrap(),
        );
        for c in [&paper, &cpu] {
            assert_eq!(c.ccqd.train_steps, c.pga.critic_steps);
            assert_eq!(c.ccqd.pg_steps, c.pga.pg_steps);
        }
        let factor = cpu.pga.critic_steps as f64 / paper.pga.critic_steps as f64;
        assert_eq!(cpu.pga.pg_steps as f64, paper.pga.pg_steps as f64 * factor);
        assert_eq!(
            cpu.ccqd.pevfa_cells as f64,
            paper.ccqd.pevfa_cells as f64 * factor
        );
    }

    #[test]
    fn the_atari_presets_have_the_official_pong_counts_and_dqn_me_checks_its_offspring() {
        let (atari, cpu) = (
            resolve("atari", None, &[]).unwrap(),
            resolve("atari-cpu", None, &[]).unwrap(),
        );
        for c in [&atari, &cpu] {
            assert_eq!(c.task, "pong");
            assert_eq!((c.me.batch_size, c.archive.cells), (20, 100));
            // 10 Iso-LineDD, 9 DQN, the greedy network.
            assert_eq!(c.me.batch_size - c.dqn.dqn_offspring - 1, 10);
            let conv = c.policy.conv.as_ref().unwrap();
            assert_eq!(conv.convs.len(), 3);
        }
        assert_eq!(atari.dqn, DqnConfig::default());
        assert_eq!(atari.episode_len, Some(2000));
        assert_eq!(atari.policy.conv.as_ref().unwrap().hidden, vec![512]);
        // atari-cpu halves the mutation and greedy updates alike.
        assert_eq!(
            cpu.dqn.greedy_steps * atari.dqn.mutation_steps,
            atari.dqn.greedy_steps * cpu.dqn.mutation_steps
        );
        let e = resolve(
            "atari-cpu",
            None,
            &[
                parse_override("algo=dqn-me").unwrap(),
                parse_override("dqn.dqn_offspring=20").unwrap(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("dqn.dqn_offspring") && e.contains("me.batch_size"),
            "{e}"
        );
        // CCQD's official Pong counts: 10 Iso-LineDD, 5 DQN, 5 greedy.
        for preset in ["atari", "atari-cpu"] {
            let c = resolve(preset, None, &[parse_override("algo=ccqd").unwrap()]).unwrap();
            assert_eq!(
                (c.ccqd.n_reps, c.ccqd.pg_offspring, c.ccqd.split),
                (5, 5, 3)
            );
            assert!(!c.ccqd.survivor_check);
        }
        let e = resolve(
            "atari",
            None,
            &[parse_override("policy.conv.convs=[]").unwrap()],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("policy.conv"), "{e}");
    }

    #[test]
    fn algorithm_names_are_the_configs() {
        for a in Algo::ALL {
            assert_eq!(toml::Value::try_from(a).unwrap().as_str(), Some(a.name()));
        }
    }

    #[test]
    fn the_episode_length_is_the_tasks_unless_the_run_sets_one() {
        let c = resolve("cpu", None, &[]).unwrap();
        assert_eq!(c.episode_len, None, "presets leave it to the task");
        let text = toml::to_string(&c).unwrap();
        assert!(!text.contains("episode_len"), "{text}");
        let c = resolve("cpu", None, &[parse_override("episode_len=200").unwrap()]).unwrap();
        assert_eq!(c.episode_len, Some(200));
        // Config files of runs made before keep their length.
        let back: RunConfig = toml::from_str(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back.episode_len, Some(200));
        let e = resolve("cpu", None, &[parse_override("episode_len=0").unwrap()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("episode_len"), "{e}");
    }

    #[test]
    fn errors_name_the_field_and_the_allowed_values() {
        let e = resolve("cpu", None, &[parse_override("algo=cma").unwrap()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("algo") && e.contains("me") && e.contains("pga-me"),
            "{e}"
        );
        let e = resolve(
            "cpu",
            None,
            &[
                parse_override("algo=pga-me").unwrap(),
                parse_override("pga.pg_offspring=100").unwrap(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("pga.pg_offspring") && e.contains("me.batch_size"),
            "{e}"
        );
        let e = resolve(
            "cpu",
            None,
            &[
                parse_override("algo=qd-pg").unwrap(),
                parse_override("qdpg.quality_offspring=90").unwrap(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("qdpg.quality_offspring") && e.contains("me.batch_size"),
            "{e}"
        );
        // A DNS population must compare each solution with fewer than all the others.
        for (k, cells) in [("128", "128"), ("0", "128")] {
            let e = resolve(
                "cpu",
                None,
                &[
                    parse_override("archive.kind=dns").unwrap(),
                    parse_override(&format!("archive.dns_k={k}")).unwrap(),
                    parse_override(&format!("archive.cells={cells}")).unwrap(),
                ],
            )
            .unwrap_err()
            .to_string();
            assert!(
                e.contains("archive.dns_k") && e.contains(&format!("archive.cells {cells}")),
                "{e}"
            );
        }
        // Configs written before QD-PG existed resolve to its paper values.
        let mut old = toml::Table::try_from(resolve("cpu", None, &[]).unwrap()).unwrap();
        old.remove("qdpg");
        old.remove("omg");
        old.remove("pbt");
        old.remove("dqn");
        old.remove("dcrl");
        // ... and from before conv policies, without `policy.conv`.
        let policy = old
            .get_mut("policy")
            .and_then(|c| c.as_table_mut())
            .unwrap();
        assert!(policy.remove("conv").is_some());
        // ... and from before DNS, without `archive.dns_k`.
        let archive = old
            .get_mut("archive")
            .and_then(|c| c.as_table_mut())
            .unwrap();
        assert!(archive.remove("dns_k").is_some());
        // ... and from before CCQD's switches for the official code's details, to them.
        let ccqd = old.get_mut("ccqd").and_then(|c| c.as_table_mut()).unwrap();
        for k in [
            "pevfa_steps_only_when_paired",
            "shared_target_noise",
            "shared_cell_sample",
            "pg_own_minibatches",
        ] {
            assert!(ccqd.remove(k).is_some(), "{k}");
        }
        let back: RunConfig = toml::Value::Table(old).try_into().unwrap();
        assert_eq!(back.ccqd, resolve("cpu", None, &[]).unwrap().ccqd);
        assert_eq!(back.qdpg, QdPgConfig::default());
        assert_eq!(back.omg, OmgMegaConfig::default());
        assert_eq!(back.pbt, PbtConfig::default());
        assert_eq!(back.dqn, DqnConfig::default());
        assert_eq!(back.dcrl, DcrlConfig::default());
        assert_eq!(back.policy.conv, None);
        assert_eq!(back.archive.dns_k, 3);
        // Such a run is the same run as the preset's now, unless it is PBT-ME's.
        let now = resolve("cpu", None, &[]).unwrap();
        assert_ne!(back.pbt, now.pbt);
        assert!(back.same_run(&now));
        let pbt = |c: &RunConfig| RunConfig {
            algo: Algo::PbtMe,
            ..c.clone()
        };
        assert!(!pbt(&back).same_run(&pbt(&now)));
        assert!(!back.same_run(&RunConfig {
            seed: 9,
            ..now.clone()
        }));
        // What differs is named by its dotted path, both values shown.
        let mut other = now.clone();
        other.seed = 9;
        other.ccqd.train_steps += 1;
        other.pga.pg_steps += 1;
        other.label = Some("renamed".into());
        let names = |a: &RunConfig, b: &RunConfig| -> Vec<String> {
            a.differences(b).into_iter().map(|c| c.field).collect()
        };
        assert_eq!(
            names(&now, &other),
            ["pga.pg_steps", "seed"],
            "ME's run reads no ccqd"
        );
        let ccqd = |c: &RunConfig| RunConfig {
            algo: Algo::Ccqd,
            ..c.clone()
        };
        assert_eq!(
            names(&ccqd(&now), &ccqd(&other)),
            ["ccqd.train_steps", "pga.pg_steps", "seed"]
        );
        let change = &now.differences(&other)[1];
        assert_eq!(change.to_string(), format!("seed {} -> 9", now.seed));
        assert!(now.differences(&now).is_empty());
        assert_eq!(
            resolve("paper", None, &[]).unwrap().pbt,
            PbtConfig::default()
        );
        let e = resolve(
            "cpu",
            None,
            &[
                parse_override("algo=pbt-me").unwrap(),
                parse_override("pbt.agents=4").unwrap(),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("pbt.best_fraction") && e.contains("top agent"),
            "{e}"
        );
        assert_eq!(
            resolve("paper", None, &[]).unwrap().qdpg,
            QdPgConfig::default()
        );
        let e = resolve("cpu", None, &[parse_override("td3.tau=0").unwrap()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("td3.tau"), "{e}");
        let e = resolve("cpu", None, &[parse_override("me.batch_sise=5").unwrap()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("batch_sise") && e.contains("batch_size"), "{e}");
        let e = resolve("cpu", None, &[parse_override("archive.kind=hex").unwrap()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("hex") && e.contains("cvt") && e.contains("grid"),
            "{e}"
        );
        let e = resolve("cpu", None, &[parse_override("policy.hidden=[0]").unwrap()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("policy.hidden"), "{e}");
        assert!(resolve("gpu", None, &[])
            .unwrap_err()
            .to_string()
            .contains("paper, cpu"));
    }
}
