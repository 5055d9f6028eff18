//! CCQD on conv policies with stacked networks (`nn::conv::stacked`), for
//! devices off the CPU, the same math as `conv.rs`'s one network per task:
//! * `tell`: the representations and the greedy decision parts are two
//!   stacks, with their targets; a step's archive decision parts are a
//!   third, in the order the step drew them, and every archive term of
//!   the step is one batch of that stack on its representation's features,
//!   gathered by index (whose backward pass adds each term's gradient to
//!   its representation);
//! * `ask`: the DQN offspring, decision parts on frozen representations,
//!   as one stack ([`train_offspring`]).

use candle_core::{Module, Result, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{CcqdConvEmitter, CcqdConvState, ConvRepUnit};
use crate::learn::dqn::stacked::{train_offspring, StackedQ};
use crate::learn::dqn::taken;
use crate::learn::replay::buffer::Batch;
use crate::learn::replay::frames::FrameReplay;
use crate::learn::td3::stacked::{per_member, regression_losses};
use crate::nn::conv::stacked::StackedConvNet;
use crate::nn::stacked::{Stack, TrainedStack};
use crate::nn::{constants, Adam};

/// One family of the units' networks (their representations, or their
/// greedy parts) as a stack, with its targets.
fn family(
    stack: Stack,
    units: &[ConvRepUnit],
    part: impl Fn(&ConvRepUnit) -> (&[f32], &Adam, &[f32]),
    dev: &candle_core::Device,
) -> Result<TrainedStack> {
    let parts: Vec<_> = units.iter().map(part).collect();
    let online: Vec<&[f32]> = parts.iter().map(|p| p.0).collect();
    let adams: Vec<&Adam> = parts.iter().map(|p| p.1).collect();
    let targets: Vec<&[f32]> = parts.iter().map(|p| p.2).collect();
    TrainedStack::load(stack, &online, &adams, &targets, dev)
}

impl CcqdConvEmitter {
    /// Whether the units' networks can train as stacks: each family's
    /// optimisers at one step count and rate (a stack steps its members
    /// together). They are, unless a state was edited by hand; otherwise
    /// the per-representation path trains them.
    pub(super) fn stacks(&self, s: &CcqdConvState) -> bool {
        let same = |of: fn(&ConvRepUnit) -> &Adam| {
            s.units
                .windows(2)
                .all(|w| of(&w[0]).step == of(&w[1]).step && of(&w[0]).lr == of(&w[1]).lr)
        };
        self.stacked && same(|u| &u.rep_adam) && same(|u| &u.greedy_adam)
    }

    /// `conv.rs`'s training steps on stacks: per step the representations
    /// on the (shared) minibatch, each greedy part on its own
    /// representation's features, and the archive terms drawn as there.
    pub(super) fn stacked_train(
        &self,
        s: &mut CcqdConvState,
        cells: &[(usize, &[f32])],
        rng: &mut ChaCha8Rng,
    ) -> std::result::Result<(), crate::qd::emitter::EmitterError> {
        let (split, dev, st) = (&self.split, &self.device, self.settings());
        let (k, layers, n) = (split.k, split.conv.num_layers(), s.units.len());
        let mut reps = family(
            Stack::new(split.rep_shapes.clone(), n, "CCQD conv representations"),
            &s.units,
            |u| (&u.rep.0, &u.rep_adam, &u.rep_target.0),
            dev,
        )?;
        let mut greedy = family(
            Stack::new(split.dec_shapes.clone(), n, "CCQD conv greedy parts"),
            &s.units,
            |u| (&u.greedy.0, &u.greedy_adam, &u.greedy_target.0),
            dev,
        )?;
        let rep_net = |stack: &Stack, vb: &candle_nn::VarBuilder| {
            split.conv.build_stacked_layers(stack, vb, 0..k)
        };
        let dec_net = |stack: &Stack, vb: &candle_nn::VarBuilder| {
            split.conv.build_stacked_layers(stack, vb, k..layers)
        };
        let rep = rep_net(&reps.stack, &reps.online.params.trainable())?;
        let greedy_net = dec_net(&greedy.stack, &greedy.online.params.trainable())?;
        let mut rep_target = rep_net(&reps.stack, &reps.target().frozen())?;
        let mut greedy_target = dec_net(&greedy.stack, &greedy.target().frozen())?;
        // The archive's decision parts, frozen, stacked once per `tell`:
        // each step gathers its terms' (not an upload and a build each).
        let archive = Stack::new(split.dec_shapes.clone(), cells.len(), "CCQD conv archive");
        let parts: Vec<&[f32]> = cells.iter().map(|&(_, part)| part).collect();
        let archive_net = dec_net(
            &archive,
            &constants(&archive.shapes(), &archive.join(&parts)?, dev)?,
        )?;
        let mut batch = Batch::default();
        for _ in 0..self.cfg.train_steps {
            let mb = self.minibatch(&s.buffer, &mut batch, rng)?;
            // Archive decision parts, each paired with a representation.
            let samples: Vec<(usize, usize)> = (0..self.cfg.pevfa_cells)
                .map(|_| {
                    let c = rng.random_range(0..cells.len());
                    (c, self.pair(s.assoc[cells[c].0], rng))
                })
                .collect();
            let (obs, next) = (per_member(&mb.obs, n)?, per_member(&mb.next_obs, n)?);
            let f_obs = rep.forward(&obs)?;
            let f_next = rep.forward(&next)?.detach();
            let f_next_target = rep_target.forward(&next)?;
            // The double-DQN loss of a stack of `m` decision parts on the
            // features `[obs, next, next by the target representation]`,
            // the members' own summed.
            let dqn_loss = |online: &StackedConvNet,
                            target: &StackedConvNet,
                            [fo, fnx, fnt]: [&Tensor; 3],
                            m: usize|
             -> Result<Tensor> {
                let y = st
                    .rule
                    .targets_of(&online.forward(fnx)?, &target.forward(fnt)?, &mb)?;
                let q = taken(&online.forward(fo)?, &per_member(&mb.actions, m)?)?;
                regression_losses(&q, &mb.not_truncated, &y)
            };
            let mut loss = dqn_loss(
                &greedy_net,
                &greedy_target,
                [&f_obs, &f_next, &f_next_target],
                n,
            )?;
            if !samples.is_empty() {
                let t = samples.len();
                let terms: Vec<u32> = samples.iter().map(|&(c, _)| c as u32).collect();
                let d = archive_net.select(&Tensor::from_vec(terms, t, dev)?)?;
                // Each term on its representation's features.
                let of: Vec<u32> = samples.iter().map(|&(_, r)| r as u32).collect();
                let of = Tensor::from_vec(of, t, dev)?;
                let f = [&f_obs, &f_next, &f_next_target].map(|f| f.index_select(&of, 0));
                let [fo, fnx, fnt] = f;
                loss = (loss + dqn_loss(&d, &d, [&fo?, &fnx?, &fnt?], t)?)?;
            }
            let grads = loss.backward()?;
            greedy.step_online(&grads)?;
            reps.step_online(&grads)?;
            if s.train_steps.is_multiple_of(st.target_period) {
                reps.copy_targets()?;
                greedy.copy_targets()?;
                rep_target = rep_net(&reps.stack, &reps.target().frozen())?;
                greedy_target = dec_net(&greedy.stack, &greedy.target().frozen())?;
            }
            s.train_steps += 1;
        }
        // Everything read back before anything is written.
        let unit = |i: usize| format!("representation {i}");
        let (r, r_adam, r_target) = reps.read(unit)?;
        let (g, g_adam, g_target) = greedy.read(unit)?;
        for (i, u) in s.units.iter_mut().enumerate() {
            u.rep.0.clone_from(&r[i]);
            u.rep_adam = r_adam[i].clone();
            u.rep_target.0.clone_from(&r_target[i]);
            u.greedy.0.clone_from(&g[i]);
            u.greedy_adam = g_adam[i].clone();
            u.greedy_target.0.clone_from(&g_target[i]);
        }
        Ok(())
    }

    /// `mutate` for every DQN job `(decision part, representation, seed)`
    /// at once: the jobs' representations as one frozen stack before the
    /// decision parts' stack.
    pub(super) fn stacked_mutations(
        &self,
        units: &[ConvRepUnit],
        jobs: &[(&[f32], usize, u64)],
        buffer: &FrameReplay,
    ) -> Result<Vec<Vec<f32>>> {
        let (split, dev) = (&self.split, &self.device);
        if let Some(&(_, r, _)) = jobs.iter().find(|&&(_, r, _)| r >= units.len()) {
            candle_core::bail!(
                "CCQD conv DQN offspring: representation {r} of {}",
                units.len()
            );
        }
        if jobs.is_empty() || self.cfg.pg_steps == 0 || buffer.is_empty() {
            return Ok(jobs.iter().map(|&(d, _, _)| d.to_vec()).collect());
        }
        // Every representation once, then each job's gathered.
        let reps = Stack::new(
            split.rep_shapes.clone(),
            units.len(),
            "CCQD conv representations",
        );
        let all: Vec<&[f32]> = units.iter().map(|u| u.rep.0.as_slice()).collect();
        let of: Vec<u32> = jobs.iter().map(|&(_, r, _)| r as u32).collect();
        let features = split
            .conv
            .build_stacked_layers(
                &reps,
                &constants(&reps.shapes(), &reps.join(&all)?, dev)?,
                0..split.k,
            )?
            .select(&Tensor::from_vec(of, jobs.len(), dev)?)?;
        let q = StackedQ {
            conv: &split.conv,
            layers: split.k..split.conv.num_layers(),
            features: Some(&features),
            what: "CCQD conv DQN offspring",
        };
        let parents = jobs.iter().map(|&(d, _, _)| d.to_vec()).collect();
        let seeds: Vec<u64> = jobs.iter().map(|&(_, _, seed)| seed).collect();
        let m = crate::learn::dqn::Mutation {
            steps: self.cfg.pg_steps,
            lr: self.dqn.mutation_lr,
        };
        train_offspring(&q, dev, buffer, parents, &seeds, m, self.settings())
    }
}
