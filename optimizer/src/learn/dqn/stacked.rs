//! DQN as a variation operator on a stack (`nn::conv::stacked`), for
//! devices off the CPU: [`super::dqn_variation`]'s offspring as one
//! network, the same math. Each offspring draws its minibatches from its
//! own seed, as alone; they share their rate, their step count and so
//! their target copies, which all fall on the same updates.

use candle_core::{Module, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{taken, DqnSettings, Mutation};
use crate::learn::replay::buffer::Batch;
use crate::learn::replay::frames::FrameReplay;
use crate::learn::td3::stacked::regression_losses;
use crate::learn::td3::MiniBatch;
use crate::nn::conv::Conv;
use crate::nn::stacked::{FiniteSoFar, Stack};
use crate::nn::{Adam, ParamSet, Trainable};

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
    if parents.len() != seeds.len() {
        candle_core::bail!(
            "DQN offspring: {} parents, {} seeds",
            parents.len(),
            seeds.len()
        );
    }
    if buffer.is_empty() || m.steps == 0 || parents.is_empty() {
        return Ok(parents);
    }
    let n = parents.len();
    let stack = Stack::new(conv.shapes(), n, "DQN offspring");
    let flat = stack.join(&parents)?;
    let mut online =
        Trainable::load_elementwise(&stack.shapes(), &flat, &Adam::new(flat.len(), m.lr), dev)?;
    let net = conv.build_stacked(&stack, &online.params.trainable())?;
    let mut target_params = ParamSet::from_flat(&stack.shapes(), &flat, dev)?;
    let mut target = conv.build_stacked(&stack, &target_params.frozen())?;
    let mut rngs: Vec<ChaCha8Rng> = seeds
        .iter()
        .map(|&seed| ChaCha8Rng::seed_from_u64(seed))
        .collect();
    let (mut batch, mut all) = (Batch::default(), Batch::default());
    let mut finite = FiniteSoFar::default();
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
        let y = s.rule.targets(&net, &target, &mb)?;
        let q = taken(&net.forward(&mb.obs)?, &mb.actions)?;
        let grads = regression_losses(&q, &mb.not_truncated, &y)?.backward()?;
        finite.note(&stack, online.params.vars(), &grads)?;
        online.step(&grads)?;
        if updates.is_multiple_of(s.target_period) {
            target_params = online.params.copy()?;
            target = conv.build_stacked(&stack, &target_params.frozen())?;
        }
    }
    finite.check(&stack)?;
    stack.split(&online.flat()?)
}
