//! CCQD's settings (`ccqd.*`): its counts and ablation switches.

use serde::{Deserialize, Serialize};

use crate::algos::config::{ensure, Composition, Context, Invalid};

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

impl CcqdConfig {
    /// (Iso-LineDD, PG or DQN, greedy) offspring in a batch of `batch`:
    /// one greedy policy per representation when `greedy`.
    pub fn composition(&self, batch: usize) -> Composition {
        let greedy = if self.greedy { self.n_reps } else { 0 };
        Composition::of(batch, self.pg_offspring, greedy)
    }

    pub fn validate(&self, run: &Context) -> Result<(), Invalid> {
        ensure(
            self.n_reps > 0,
            "ccqd.n_reps",
            || "0".into(),
            "at least 1 representation",
        )?;
        // The run checks the split against its policy (MLP or conv) before
        // its first generation; here, against the larger of the two.
        ensure(
            self.split > 0 && self.split <= run.policy_layers,
            "ccqd.split",
            || self.split.to_string(),
            "1 to the number of hidden layers (MLP 1: \"1+2\", 2: \"2+1\"; conv: convolutions and dense layers)",
        )?;
        ensure(
            !self.encoder_hidden.is_empty()
                && !self.encoder_hidden.contains(&0)
                && !self.pevfa_hidden.contains(&0),
            "ccqd.encoder_hidden",
            || {
                format!(
                    "{:?} / pevfa_hidden {:?}",
                    self.encoder_hidden, self.pevfa_hidden
                )
            },
            "one or more positive sizes (pevfa_hidden: positive sizes)",
        )?;
        ensure(
            self.actor_every > 0 && self.replay_capacity > 0,
            "ccqd.actor_every",
            || {
                format!(
                    "{} / replay_capacity {}",
                    self.actor_every, self.replay_capacity
                )
            },
            "both at least 1",
        )?;
        let c = self.composition(run.batch_size);
        let greedy = c.greedy;
        ensure(
            !run.active || c.fits(run.batch_size),
            "ccqd.pg_offspring",
            || {
                format!(
                    "{} (+ {greedy} greedy, me.batch_size {})",
                    self.pg_offspring, run.batch_size
                )
            },
            "at most me.batch_size, counting the n_reps greedy policies",
        )
    }
}
