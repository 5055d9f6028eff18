//! DQN as a variation operator on a stack (`nn::conv::stacked`), for
//! devices off the CPU: [`super::dqn_variation`]'s offspring as one
//! network, the same math, and CCQD's DQN offspring (decision parts on
//! frozen representations) likewise. Each offspring draws its minibatches
//! from its own seed, as alone; they share their rate, their step count
//! and so their target copies, which all fall on the same updates.

use candle_core::{Module, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::ops::Range;

use super::{taken, DqnSettings, Mutation};
use crate::learn::replay::buffer::Batch;
use crate::learn::replay::frames::FrameReplay;
use crate::learn::td3::stacked::regression_losses;
use crate::learn::td3::MiniBatch;
use crate::nn::conv::stacked::StackedConvNet;
use crate::nn::conv::Conv;
use crate::nn::stacked::Stack;
use crate::nn::{Adam, ParamSet, Trainable};

/// The networks a stack of DQN offspring trains: layers `layers` of
/// `conv`, on the frames or on the features of frozen networks before
/// them, one per offspring (CCQD's representations, each its own target).
pub(crate) struct StackedQ<'a> {
    pub conv: &'a Conv,
    pub layers: Range<usize>,
    /// `[n, batch, frames] -> [n, batch, features]` for layers
    /// `0..layers.start`, untrained; `None` when `layers` starts at 0.
    pub features: Option<&'a StackedConvNet>,
    pub what: &'static str,
}

/// [`super::dqn_variation`] for every parent at once: per update, one
/// pass of the stack over every offspring's own minibatch, the loss the
/// sum of theirs, and one Adam step. Nothing is read back until the end,
/// where a non-finite gradient is named by offspring.
pub(crate) fn stacked_dqn_variation(
    conv: &Conv,
    dev: &candle_core::Device,
    buffer: &FrameReplay,
    parents: Vec<Vec<f32>>,
    seeds: &[u64],
    m: Mutation,
    s: DqnSettings,
) -> Result<Vec<Vec<f32>>> {
    let q = StackedQ {
        conv,
        layers: 0..conv.num_layers(),
        features: None,
        what: "DQN offspring",
    };
    train_offspring(&q, dev, buffer, parents, seeds, m, s)
}

/// `parents` (each the parameters of `q.layers`) trained as
/// [`stacked_dqn_variation`] trains them, on `q.features` of each one's
/// minibatches.
pub(crate) fn train_offspring(
    q: &StackedQ<'_>,
    dev: &candle_core::Device,
    buffer: &FrameReplay,
    parents: Vec<Vec<f32>>,
    seeds: &[u64],
    m: Mutation,
    s: DqnSettings,
) -> Result<Vec<Vec<f32>>> {
    if parents.len() != seeds.len() {
        candle_core::bail!(
            "{}: {} parents, {} seeds",
            q.what,
            parents.len(),
            seeds.len()
        );
    }
    if buffer.is_empty() || m.steps == 0 || parents.is_empty() {
        return Ok(parents);
    }
    let n = parents.len();
    let shapes = q.conv.shapes()[2 * q.layers.start..2 * q.layers.end].to_vec();
    let stack = Stack::new(shapes, n, q.what);
    let build =
        |vb: &candle_nn::VarBuilder| q.conv.build_stacked_layers(&stack, vb, q.layers.clone());
    let members: Vec<&[f32]> = parents.iter().map(Vec::as_slice).collect();
    let adam = Adam::new(stack.member_len(), m.lr);
    let mut online = Trainable::load_stack(&stack, &members, &vec![&adam; n], dev)?;
    let net = build(&online.params.trainable())?;
    let mut target_params = ParamSet::from_flat(&stack.shapes(), &stack.join(&parents)?, dev)?;
    let mut target = build(&target_params.frozen())?;
    let mut rngs: Vec<ChaCha8Rng> = seeds
        .iter()
        .map(|&seed| ChaCha8Rng::seed_from_u64(seed))
        .collect();
    let (mut batch, mut all) = (Batch::default(), Batch::default());
    // A mutated offspring counts its updates from 1, as `DqnLearner`.
    for updates in 1..=m.steps as u64 {
        all.clear();
        for rng in &mut rngs {
            buffer
                .sample_into(rng, s.batch_size, &mut batch)
                .map_err(candle_core::Error::msg)?;
            all.append(&batch);
        }
        // The action column holds the indices.
        let mb = MiniBatch::of_members(&all, n, buffer.obs_dim, 1, dev)?;
        let (obs, next) = match q.features {
            Some(f) => (f.forward(&mb.obs)?, f.forward(&mb.next_obs)?),
            None => (mb.obs.clone(), mb.next_obs.clone()),
        };
        let y = s
            .rule
            .targets_of(&net.forward(&next)?, &target.forward(&next)?, &mb)?;
        let taken = taken(&net.forward(&obs)?, &mb.actions)?;
        let grads = regression_losses(&taken, &mb.not_truncated, &y)?.backward()?;
        online.step(&grads)?;
        if updates.is_multiple_of(s.target_period) {
            target_params = online.params.copy()?;
            target = build(&target_params.frozen())?;
        }
    }
    online.check_members(&stack)?;
    stack.split(&online.flat()?)
}
