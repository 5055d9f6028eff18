//! Run configuration: presets (`paper`, `cpu`), a TOML file on top, then
//! `--set key=value` overrides, then explicit flags. Unknown fields and bad
//! values are errors that name the field and the allowed values.

use serde::{Deserialize, Serialize};

use ccqd_schemas::array::DType;
use ccqd_schemas::conv::{ConvLayer, ConvLayout, Nonlinearity};
use ccqd_schemas::env::TaskSpec;
use ccqd_schemas::layout::{discrete_actions, PolicyLayout};
use ccqd_schemas::mlp::MlpLayout;

pub use crate::learn::td3::Td3Config;

pub use crate::algos::me::MeConfig;
pub use crate::algos::Algo;

/// How CCQD pairs an archive decision part with a representation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pairing {
    /// A uniformly random representation (the paper's).
    Random,
    /// The representation the cell is associated with (ablation).
    Fixed,
}

/// CCQD's counts and ablation switches (spec section 4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CcqdConfig {
    /// Representations (N_r).
    pub n_reps: usize,
    /// Policy layers in the representation: for an MLP of two hidden layers
    /// 1 ("1+2") or 2 ("2+1"); for a conv policy 1 to its convolutions plus
    /// dense layers (the paper's 2+3, 3+2, 4+1 are 2, 3, 4).
    pub split: usize,
    /// PG offspring per generation.
    pub pg_offspring: usize,
    /// Offer the N_r greedy policies (rep_i, G_i) each generation. On conv
    /// policies it also gates the representations' training, as the
    /// official code's `using_greedy`.
    pub greedy: bool,
    /// Training steps per generation.
    pub train_steps: usize,
    /// Adam steps per PG offspring (rate pga.pg_lr).
    pub pg_steps: usize,
    /// Archive decision parts sampled per training step (PeVFA and representation losses).
    pub pevfa_cells: usize,
    /// PeVFA encoder layers (its last size is chi's).
    pub encoder_hidden: Vec<usize>,
    /// PeVFA value-head hidden layers.
    pub pevfa_hidden: Vec<usize>,
    /// Actor (greedy + representation) update every this many steps (code: 1).
    pub actor_every: u32,
    pub pairing: Pairing,
    /// Replace unused representations by copies of the most used.
    pub survivor_check: bool,
    /// false: PG and the representation loss use the plain TD3 critic Q_i.
    pub pevfa: bool,
    /// One TD3 critic (representation 0's) for every representation.
    pub single_critic: bool,
    /// One PeVFA (representation 0's) for every representation.
    pub single_pevfa: bool,
    pub replay_capacity: usize,
    /// Ablation: a PeVFA takes its Adam step and target update only on
    /// training steps where a sampled cell is paired with it (the official
    /// code steps every PeVFA on every step, with zero gradient when unpaired).
    #[serde(default)]
    pub pevfa_steps_only_when_paired: bool,
    /// Ablation: one target-policy noise draw per training step, shared by
    /// every critic and every PeVFA term (the official code: one each).
    #[serde(default)]
    pub shared_target_noise: bool,
    /// Ablation: one sample of cells per training step for both the PeVFA
    /// loss and the representations' loss (the official code: one each).
    /// Without PeVFAs (`pevfa = false`) there is only the second: no effect.
    #[serde(default)]
    pub shared_cell_sample: bool,
    /// Ablation: every PG offspring draws its own minibatches (the official
    /// code: one minibatch per PG step, shared by all PG offspring).
    #[serde(default)]
    pub pg_own_minibatches: bool,
}

/// QD-PG's counts and novelty reward. Its PG steps and rate, critic steps
/// and replay capacity are PGA-ME's (`pga.*`), its TD3 settings `td3.*`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QdPgConfig {
    /// Quality PG offspring per generation (through the fitness critic),
    /// the quality greedy actor included when `greedy`.
    pub quality_offspring: usize,
    /// Diversity PG offspring per generation (through the novelty critic),
    /// the diversity greedy actor included when `greedy`. The rest of
    /// `me.batch_size` is Iso-LineDD.
    pub diversity_offspring: usize,
    /// Offer each critic's greedy actor as one of its offspring.
    pub greedy: bool,
    /// Novelty: the nearest state descriptors averaged over.
    pub novelty_k: usize,
    /// Novelty: the factor on the mean squared distance.
    pub novelty_scale: f32,
    /// A state descriptor enters the state archive farther than this from every one held.
    pub state_threshold: f32,
    /// State descriptors held (FIFO beyond).
    pub state_archive_size: usize,
}

impl Default for QdPgConfig {
    /// The paper's and QDax's values (a third of 100 offspring each).
    fn default() -> Self {
        QdPgConfig {
            quality_offspring: 34,
            diversity_offspring: 33,
            greedy: true,
            novelty_k: 5,
            novelty_scale: 1.0,
            state_threshold: 0.1,
            state_archive_size: 10000,
        }
    }
}

/// OMG-MEGA's counts. Its arborescence steps and rate, critic steps and
/// replay capacity are PGA-ME's (`pga.*`), its TD3 settings `td3.*`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OmgMegaConfig {
    /// Gradient-arborescence offspring per generation, the greedy actor
    /// included when `greedy`; the rest of `me.batch_size` is Iso-LineDD.
    pub offspring: usize,
    /// Offer the greedy actor as one of them.
    pub greedy: bool,
}

impl Default for OmgMegaConfig {
    /// The paper's: half of 100 offspring, as PGA-ME.
    fn default() -> Self {
        OmgMegaConfig {
            offspring: 50,
            greedy: true,
        }
    }
}

/// PBT-ME's population and its renewal (QDax's `PBTEmitterConfig`). Its
/// minibatch size and target rate are TD3's (`td3.batch_size`, `td3.tau`),
/// its critics `td3.critic_hidden`, its actor the policy's layout, its
/// Iso-LineDD `me.iso_sigma` / `me.line_sigma`; `me.batch_size` is unused
/// (a generation offers `ga_offspring + agents`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PbtConfig {
    /// SAC agents, trained every generation and offered as offspring.
    pub agents: usize,
    /// Iso-LineDD offspring of whole archived agents per generation.
    pub ga_offspring: usize,
    /// Stochastic episodes each agent collects per generation, whole, from
    /// seeded resets.
    pub train_episodes: usize,
    /// SAC updates per env step an agent collected.
    pub updates_per_step: f32,
    /// Transitions each agent's own replay buffer holds (FIFO).
    pub replay_capacity: usize,
    /// The top fraction of agents that the worst copy.
    pub best_fraction: f32,
    /// The bottom fraction replaced by copies of top agents (weights and buffer).
    pub replace_from_best: f32,
    /// The next fraction up replaced by agents of archive elites (their own buffers kept).
    pub replace_from_archive: f32,
}

impl Default for PbtConfig {
    /// The paper's counts (320 offspring, 80 of them agents) and QDax's renewal.
    fn default() -> Self {
        PbtConfig {
            agents: 80,
            ga_offspring: 240,
            train_episodes: 5,
            updates_per_step: 1.0,
            replay_capacity: 100000,
            best_fraction: 0.1,
            replace_from_best: 0.2,
            replace_from_archive: 0.4,
        }
    }
}

/// DQN-ME's counts and DQN's settings (the official code's `DQNMEConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DqnConfig {
    /// DQN-mutated offspring per generation (the rest of `me.batch_size`,
    /// less the greedy network, is Iso-LineDD).
    pub dqn_offspring: usize,
    /// Offer the greedy Q-network as one offspring each generation.
    pub greedy: bool,
    /// Double-DQN updates of the greedy network per generation.
    pub greedy_steps: usize,
    pub greedy_lr: f32,
    /// Updates per mutated offspring (fresh Adam, its own target copy).
    pub mutation_steps: usize,
    pub mutation_lr: f32,
    pub batch_size: usize,
    pub discount: f32,
    pub reward_scale: f32,
    /// The target network is a hard copy of the online one every this many updates.
    pub target_period: u64,
    /// Replay buffer capacity in transitions (FIFO, frames packed).
    pub replay_capacity: usize,
}

impl Default for DqnConfig {
    /// The official code's Pong values.
    fn default() -> Self {
        DqnConfig {
            dqn_offspring: 9,
            greedy: true,
            greedy_steps: 300,
            greedy_lr: 3e-4,
            mutation_steps: 100,
            mutation_lr: 1e-3,
            batch_size: 32,
            discount: 0.99,
            reward_scale: 1.0,
            target_period: 10,
            replay_capacity: 200_000,
        }
    }
}

pub use crate::qd::mapelites::{EvalConfig, ResetMode};
use crate::qd::mapelites::{LoopConfig, Stop};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArchiveKind {
    Cvt,
    Grid,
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
    /// CVT: number of centroids.
    pub cells: usize,
    /// CVT: uniform samples k-means runs on.
    pub cvt_samples: usize,
    /// CVT: seed of the k-means (centroids are shared across runs).
    pub cvt_seed: u64,
    /// Grid: bins per descriptor dimension.
    pub grid_bins: usize,
}

/// PGA-ME's counts and rates (the TD3 ones are in [`Td3Config`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PgaConfig {
    /// Policy-gradient offspring per generation (the rest of
    /// `me.batch_size`, less the greedy actor, is Iso-LineDD).
    pub pg_offspring: usize,
    /// Offer the greedy actor as one offspring each generation.
    pub greedy: bool,
    /// Adam steps per PG offspring.
    pub pg_steps: usize,
    pub pg_lr: f32,
    /// TD3 critic steps per generation.
    pub critic_steps: usize,
    /// Replay buffer capacity in transitions (FIFO).
    pub replay_capacity: usize,
}

/// Everything a run needs; written resolved into the run directory.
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
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown preset {0:?} (allowed: paper, cpu, atari, atari-cpu)")]
    Preset(String),
    #[error("config {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("--set {0:?}: expected key=value, e.g. me.batch_size=50")]
    Override(String),
    #[error(transparent)]
    Device(crate::nn::device::DeviceError),
    #[error("invalid config: {field} = {value}: {allowed}")]
    Invalid {
        field: &'static str,
        value: String,
        allowed: &'static str,
    },
}

/// The preset as a TOML table.
pub fn preset(name: &str) -> Result<toml::Table, ConfigError> {
    let text = match name {
        // The paper's counts (Table 2, section 2 of the algorithm spec).
        "paper" => {
            r#"
            task = "hopper_uni"
            algo = "me"
            seed = 0
            budget = 150000000
            checkpoint_every = 50
            max_generations = 0
            [policy]
            hidden = [256, 256]
            # The paper's Atari network, ReLU after each layer as van Hasselt
            # et al. 2016 (the official code's convs are linear and its dense
            # layer leaky: conv_activation = "linear", hidden_activation =
            # "leaky_relu").
            [policy.conv]
            convs = [
                { filters = 32, kernel = 8, stride = 4 },
                { filters = 64, kernel = 4, stride = 2 },
                { filters = 64, kernel = 3, stride = 1 },
            ]
            hidden = [512]
            conv_activation = "relu"
            hidden_activation = "relu"
            [archive]
            kind = "cvt"
            cells = 1024
            cvt_samples = 50000
            cvt_seed = 0
            grid_bins = 32
            [eval]
            reset = "fresh"
            [me]
            batch_size = 100
            init_size = 100
            iso_sigma = 0.005
            line_sigma = 0.05
            [td3]
            critic_hidden = [256, 256]
            critic_lr = 3e-4
            greedy_lr = 3e-4
            batch_size = 256
            discount = 0.99
            reward_scale = 1.0
            policy_noise = 0.2
            noise_clip = 0.5
            tau = 0.005
            policy_delay = 2
            [pga]
            pg_offspring = 49
            greedy = true
            pg_steps = 100
            pg_lr = 1e-3
            critic_steps = 300
            replay_capacity = 1000000
            [ccqd]
            n_reps = 20
            split = 1
            pg_offspring = 30
            greedy = true
            train_steps = 300
            pg_steps = 100
            pevfa_cells = 100
            encoder_hidden = [64, 64, 64]
            pevfa_hidden = [256, 256]
            actor_every = 1
            pairing = "random"
            survivor_check = true
            pevfa = true
            single_critic = false
            single_pevfa = false
            replay_capacity = 1000000
            pevfa_steps_only_when_paired = false
            shared_target_noise = false
            shared_cell_sample = false
            pg_own_minibatches = false
            [qdpg]
            quality_offspring = 34
            diversity_offspring = 33
            greedy = true
            novelty_k = 5
            novelty_scale = 1.0
            state_threshold = 0.1
            state_archive_size = 10000
            [omg]
            offspring = 50
            greedy = true
            [pbt]
            agents = 80
            ga_offspring = 240
            train_episodes = 5
            updates_per_step = 1.0
            replay_capacity = 100000
            best_fraction = 0.1
            replace_from_best = 0.2
            replace_from_archive = 0.4
            [dqn]
            dqn_offspring = 9
            greedy = true
            greedy_steps = 300
            greedy_lr = 3e-4
            mutation_steps = 100
            mutation_lr = 1e-3
            batch_size = 32
            discount = 0.99
            reward_scale = 1.0
            target_period = 10
            replay_capacity = 200000
            "#
        }
        // The paper's Atari experiment (the official code's Pong): 20
        // offspring per generation (10 Iso-LineDD, 9 DQN, the greedy
        // network), 100 CVT cells, episodes of 2000 steps. Only the
        // differences from `paper` are listed.
        "atari" => {
            let mut t = preset("paper")?;
            merge(&mut t, atari_diff());
            return Ok(t);
        }
        // `atari` on 2 cores: `cpu`'s conv net and fewer steps per episode
        // and per generation, the same offspring counts.
        "atari-cpu" => {
            let mut t = preset("cpu")?;
            merge(&mut t, atari_diff());
            let diff: toml::Table = toml::from_str(
                r#"
                budget = 400000
                episode_len = 500
                checkpoint_every = 5
                [dqn]
                greedy_steps = 150
                mutation_steps = 50
                replay_capacity = 100000
                [ccqd]
                train_steps = 150
                pg_steps = 50
                pevfa_cells = 10
                replay_capacity = 100000
                "#,
            )
            .expect("the atari-cpu preset parses");
            merge(&mut t, diff);
            return Ok(t);
        }
        // Sized for 2 CPU cores: the paper's algorithms and rates with smaller
        // policies, archive and critics and fewer steps per generation
        // (`scripts/generation-times.sh` measures them). Every algorithm's
        // training steps are cut by the same factor (300 -> 150 critic steps,
        // 100 -> 50 PG steps and PeVFA cells), so the ratios between them are
        // the paper's. Only the differences from `paper` are listed.
        "cpu" => {
            let mut t = preset("paper")?;
            let diff: toml::Table = toml::from_str(
                r#"
                budget = 1000000
                checkpoint_every = 10
                [policy]
                hidden = [64, 64]
                # Half the paper's filters and dense units (a quarter of its dense weights):
                # about half its time per DQN update (`cargo bench -p
                # ccqd-optimizer --bench dqn_step`).
                [policy.conv]
                convs = [
                    { filters = 16, kernel = 8, stride = 4 },
                    { filters = 32, kernel = 4, stride = 2 },
                    { filters = 32, kernel = 3, stride = 1 },
                ]
                hidden = [256]
                [archive]
                cells = 256
                cvt_samples = 20000
                grid_bins = 16
                [td3]
                critic_hidden = [128, 128]
                [pga]
                pg_steps = 50
                critic_steps = 150
                [ccqd]
                train_steps = 150
                pg_steps = 50
                pevfa_cells = 50
                encoder_hidden = [32, 32, 32]
                pevfa_hidden = [128, 128]
                [pbt]
                agents = 10
                ga_offspring = 30
                train_episodes = 2
                "#,
            )
            .expect("the cpu preset parses");
            merge(&mut t, diff);
            return Ok(t);
        }
        other => return Err(ConfigError::Preset(other.to_string())),
    };
    Ok(toml::from_str(text).expect("presets parse"))
}

/// What the Atari presets change: the official code's Pong counts.
fn atari_diff() -> toml::Table {
    toml::from_str(
        r#"
        task = "pong"
        episode_len = 2000
        [archive]
        cells = 100
        [me]
        batch_size = 20
        init_size = 20
        # CCDQN-ME: 5 representations (the 3 convolutions), 5 DQN offspring
        # and 5 greedy policies, 20 archive decision parts per step, no
        # survivor selection.
        [ccqd]
        n_reps = 5
        split = 3
        pg_offspring = 5
        pevfa_cells = 20
        survivor_check = false
        replay_capacity = 200000
        "#,
    )
    .expect("the atari presets parse")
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

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, value: String, allowed| {
            Err(ConfigError::Invalid {
                field,
                value,
                allowed,
            })
        };
        if self.budget == 0 {
            return bad("budget", "0".into(), "a positive number of env steps");
        }
        if self.episode_len == Some(0) {
            return bad("episode_len", "0".into(), "at least 1");
        }
        if self.policy.hidden.is_empty() || self.policy.hidden.contains(&0) {
            return bad(
                "policy.hidden",
                format!("{:?}", self.policy.hidden),
                "one or more positive layer sizes",
            );
        }
        if let Some(c) = &self.policy.conv {
            if c.convs.is_empty()
                || c.convs
                    .iter()
                    .any(|l| l.filters == 0 || l.kernel == 0 || l.stride == 0)
                || c.hidden.contains(&0)
            {
                return bad(
                    "policy.conv",
                    format!("{:?} then {:?}", c.convs, c.hidden),
                    "one or more convolutions of positive filters, kernel and stride, then positive dense sizes",
                );
            }
        }
        if self.archive.cells == 0 || self.archive.cvt_samples < self.archive.cells {
            return bad(
                "archive.cells",
                format!(
                    "{} (cvt_samples {})",
                    self.archive.cells, self.archive.cvt_samples
                ),
                "at least 1, and at most archive.cvt_samples",
            );
        }
        if self.archive.grid_bins == 0 {
            return bad("archive.grid_bins", "0".into(), "at least 1");
        }
        if self.me.batch_size == 0 || self.me.init_size == 0 {
            return bad(
                "me.batch_size",
                format!("{} (init_size {})", self.me.batch_size, self.me.init_size),
                "both at least 1",
            );
        }
        if !(self.me.iso_sigma >= 0.0
            && self.me.line_sigma >= 0.0
            && self.me.iso_sigma.is_finite()
            && self.me.line_sigma.is_finite())
        {
            return bad(
                "me.iso_sigma",
                format!("{} / line_sigma {}", self.me.iso_sigma, self.me.line_sigma),
                "finite and >= 0",
            );
        }
        if let Err(e) = self.device.check() {
            return Err(ConfigError::Device(e));
        }
        self.validate_pga()?;
        self.validate_ccqd()?;
        self.validate_qdpg()?;
        self.validate_omg()?;
        self.validate_pbt()?;
        self.validate_dqn()?;
        if self.checkpoint_every == 0 {
            return bad("checkpoint_every", "0".into(), "at least 1 generation");
        }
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
    /// sections, an absent conv section) taken from this run.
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
        // CCQD on conv policies reads DQN's settings too.
        if self.algo != Algo::DqnMe && self.algo != Algo::Ccqd {
            other.dqn = self.dqn.clone();
        }
        other
    }

    fn validate_ccqd(&self) -> Result<(), ConfigError> {
        let c = &self.ccqd;
        let bad = |field, value: String, allowed| {
            Err(ConfigError::Invalid {
                field,
                value,
                allowed,
            })
        };
        if c.n_reps == 0 {
            return bad("ccqd.n_reps", "0".into(), "at least 1 representation");
        }
        // The run checks the split against its policy (MLP or conv) before
        // its first generation; here, against the larger of the two.
        let conv_layers = self
            .policy
            .conv
            .as_ref()
            .map_or(0, |c| c.convs.len() + c.hidden.len());
        if c.split == 0 || c.split > self.policy.hidden.len().max(conv_layers) {
            return bad(
                "ccqd.split",
                c.split.to_string(),
                "1 to the number of hidden layers (MLP 1: \"1+2\", 2: \"2+1\"; conv: convolutions and dense layers)",
            );
        }
        if c.encoder_hidden.is_empty()
            || c.encoder_hidden.contains(&0)
            || c.pevfa_hidden.contains(&0)
        {
            return bad(
                "ccqd.encoder_hidden",
                format!("{:?} / pevfa_hidden {:?}", c.encoder_hidden, c.pevfa_hidden),
                "one or more positive sizes (pevfa_hidden: positive sizes)",
            );
        }
        if c.actor_every == 0 || c.replay_capacity == 0 {
            return bad(
                "ccqd.actor_every",
                format!("{} / replay_capacity {}", c.actor_every, c.replay_capacity),
                "both at least 1",
            );
        }
        let greedy = if c.greedy { c.n_reps } else { 0 };
        if self.algo == Algo::Ccqd && c.pg_offspring + greedy > self.me.batch_size {
            return bad(
                "ccqd.pg_offspring",
                format!(
                    "{} (+ {greedy} greedy, me.batch_size {})",
                    c.pg_offspring, self.me.batch_size
                ),
                "at most me.batch_size, counting the n_reps greedy policies",
            );
        }
        Ok(())
    }

    fn validate_omg(&self) -> Result<(), ConfigError> {
        let o = &self.omg;
        if self.algo == Algo::OmgMega
            && (o.offspring > self.me.batch_size || (o.greedy && o.offspring == 0))
        {
            return Err(ConfigError::Invalid {
                field: "omg.offspring",
                value: format!(
                    "{} (greedy {}, me.batch_size {})",
                    o.offspring, o.greedy, self.me.batch_size
                ),
                allowed: "at most me.batch_size, and at least 1 (the greedy actor) when greedy",
            });
        }
        Ok(())
    }

    fn validate_dqn(&self) -> Result<(), ConfigError> {
        let d = &self.dqn;
        let bad = |field, value: String, allowed| {
            Err(ConfigError::Invalid {
                field,
                value,
                allowed,
            })
        };
        for (field, v) in [
            ("dqn.greedy_lr", d.greedy_lr),
            ("dqn.mutation_lr", d.mutation_lr),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(field, v.to_string(), "a finite learning rate > 0");
            }
        }
        if d.batch_size == 0 || d.replay_capacity == 0 || d.target_period == 0 {
            return bad(
                "dqn.batch_size",
                format!(
                    "{} (replay_capacity {}, target_period {})",
                    d.batch_size, d.replay_capacity, d.target_period
                ),
                "all at least 1",
            );
        }
        if self.algo == Algo::DqnMe && d.dqn_offspring + d.greedy as usize > self.me.batch_size {
            return bad(
                "dqn.dqn_offspring",
                format!(
                    "{} (+ {} greedy; me.batch_size {})",
                    d.dqn_offspring, d.greedy as usize, self.me.batch_size
                ),
                "at most me.batch_size with the greedy network",
            );
        }
        if !(0.0..=1.0).contains(&d.discount) || !d.reward_scale.is_finite() {
            return bad(
                "dqn.discount",
                format!("{} (reward_scale {})", d.discount, d.reward_scale),
                "a discount in [0, 1] and a finite reward scale",
            );
        }
        Ok(())
    }

    fn validate_pbt(&self) -> Result<(), ConfigError> {
        let p = &self.pbt;
        let bad = |field, value: String, allowed| {
            Err(ConfigError::Invalid {
                field,
                value,
                allowed,
            })
        };
        if p.agents == 0 || p.replay_capacity == 0 {
            return bad(
                "pbt.agents",
                format!("{} / replay_capacity {}", p.agents, p.replay_capacity),
                "both at least 1",
            );
        }
        if self.algo == Algo::PbtMe && p.agents > self.me.init_size {
            return bad(
                "pbt.agents",
                format!("{} (me.init_size {})", p.agents, self.me.init_size),
                "at most me.init_size: the first generation's first agents become the population",
            );
        }
        if !(0.0..=1000.0).contains(&p.updates_per_step) || p.train_episodes == 0 {
            return bad(
                "pbt.updates_per_step",
                format!(
                    "{} / train_episodes {}",
                    p.updates_per_step, p.train_episodes
                ),
                "updates per step in [0, 1000], and at least 1 training episode",
            );
        }
        let fractions = [p.best_fraction, p.replace_from_best, p.replace_from_archive];
        if fractions.iter().any(|f| !(0.0..=1.0).contains(f))
            || p.replace_from_best + p.replace_from_archive > 1.0
            || (p.replace_from_best > 0.0 && (p.agents as f32 * p.best_fraction) < 1.0)
        {
            return bad(
                "pbt.best_fraction",
                format!(
                    "{} / replace_from_best {} / replace_from_archive {} (agents {})",
                    p.best_fraction, p.replace_from_best, p.replace_from_archive, p.agents
                ),
                "each in [0, 1], the two replaced fractions together at most 1, and at least one top agent (agents x best_fraction >= 1) to copy from",
            );
        }
        Ok(())
    }

    fn validate_qdpg(&self) -> Result<(), ConfigError> {
        let q = &self.qdpg;
        let bad = |field, value: String, allowed| {
            Err(ConfigError::Invalid {
                field,
                value,
                allowed,
            })
        };
        if q.novelty_k == 0 || q.state_archive_size == 0 {
            return bad(
                "qdpg.novelty_k",
                format!(
                    "{} / state_archive_size {}",
                    q.novelty_k, q.state_archive_size
                ),
                "both at least 1",
            );
        }
        if !(q.novelty_scale >= 0.0
            && q.novelty_scale.is_finite()
            && q.state_threshold >= 0.0
            && q.state_threshold.is_finite())
        {
            return bad(
                "qdpg.state_threshold",
                format!("{} / novelty_scale {}", q.state_threshold, q.novelty_scale),
                "both finite and >= 0",
            );
        }
        let pg = q.quality_offspring + q.diversity_offspring;
        if self.algo == Algo::QdPg
            && (pg > self.me.batch_size
                || (q.greedy && (q.quality_offspring == 0 || q.diversity_offspring == 0)))
        {
            return bad(
                "qdpg.quality_offspring",
                format!(
                    "{} + diversity_offspring {} (greedy {}, me.batch_size {})",
                    q.quality_offspring, q.diversity_offspring, q.greedy, self.me.batch_size
                ),
                "together at most me.batch_size, and each at least 1 (its greedy actor) when greedy",
            );
        }
        Ok(())
    }

    fn validate_pga(&self) -> Result<(), ConfigError> {
        let bad = |field, value: String, allowed| {
            Err(ConfigError::Invalid {
                field,
                value,
                allowed,
            })
        };
        let t = &self.td3;
        if t.critic_hidden.is_empty() || t.critic_hidden.contains(&0) {
            return bad(
                "td3.critic_hidden",
                format!("{:?}", t.critic_hidden),
                "one or more positive layer sizes",
            );
        }
        for (field, v) in [
            ("td3.critic_lr", t.critic_lr),
            ("td3.greedy_lr", t.greedy_lr),
            ("pga.pg_lr", self.pga.pg_lr),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(field, v.to_string(), "a finite learning rate > 0");
            }
        }
        if t.batch_size == 0 {
            return bad("td3.batch_size", "0".into(), "at least 1");
        }
        if !(0.0..=1.0).contains(&t.discount) {
            return bad("td3.discount", t.discount.to_string(), "in [0, 1]");
        }
        if !(t.tau > 0.0 && t.tau <= 1.0) {
            return bad("td3.tau", t.tau.to_string(), "in (0, 1]");
        }
        if !(t.policy_noise >= 0.0 && t.noise_clip >= 0.0 && t.reward_scale.is_finite()) {
            return bad(
                "td3.policy_noise",
                format!("{} / noise_clip {}", t.policy_noise, t.noise_clip),
                "both >= 0 (and reward_scale finite)",
            );
        }
        if t.policy_delay == 0 {
            return bad("td3.policy_delay", "0".into(), "at least 1 critic step");
        }
        if self.pga.replay_capacity == 0 {
            return bad("pga.replay_capacity", "0".into(), "at least 1 transition");
        }
        if self.algo == Algo::PgaMe
            && self.pga.pg_offspring + self.pga.greedy as usize > self.me.batch_size
        {
            return bad(
                "pga.pg_offspring",
                format!(
                    "{} (+ greedy {}, me.batch_size {})",
                    self.pga.pg_offspring, self.pga.greedy, self.me.batch_size
                ),
                "at most me.batch_size, counting the greedy actor",
            );
        }
        Ok(())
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
        // Configs written before QD-PG existed resolve to its paper values.
        let mut old = toml::Table::try_from(resolve("cpu", None, &[]).unwrap()).unwrap();
        old.remove("qdpg");
        old.remove("omg");
        old.remove("pbt");
        old.remove("dqn");
        // ... and from before conv policies, without `policy.conv`.
        let policy = old
            .get_mut("policy")
            .and_then(|c| c.as_table_mut())
            .unwrap();
        assert!(policy.remove("conv").is_some());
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
        assert_eq!(back.policy.conv, None);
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
