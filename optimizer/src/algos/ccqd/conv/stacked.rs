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
use crate::nn::stacked::{FiniteSoFar, Stack};
use crate::nn::{constants, Adam, ParamSet, Trainable};

/// One family of the units' networks (their representations, or their
/// greedy parts) as a stack on the device, with its target copies.
struct Family {
    stack: Stack,
    online: Trainable,
    target: ParamSet,
    finite: FiniteSoFar,
}

impl Family {
    fn load(
        stack: Stack,
        units: &[ConvRepUnit],
        part: impl Fn(&ConvRepUnit) -> (&[f32], &Adam, &[f32]),
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let parts: Vec<_> = units.iter().map(part).collect();
        let online: Vec<&[f32]> = parts.iter().map(|p| p.0).collect();
        let adams: Vec<&Adam> = parts.iter().map(|p| p.1).collect();
        let targets: Vec<&[f32]> = parts.iter().map(|p| p.2).collect();
        let adam = Adam::join(&stack, &adams)?;
        let shapes = stack.shapes();
        Ok(Family {
            online: Trainable::load_elementwise(&shapes, &stack.join(&online)?, &adam, dev)?,
            target: ParamSet::from_flat(&shapes, &stack.join(&targets)?, dev)?,
            stack,
            finite: FiniteSoFar::default(),
        })
    }

    /// The members' parameters, optimiser states and targets, read back;
    /// an error naming the representations whose gradients were not all
    /// finite.
    #[allow(clippy::type_complexity)]
    fn read(&self) -> Result<(Vec<Vec<f32>>, Vec<Adam>, Vec<Vec<f32>>)> {
        self.finite.check(&self.stack)?;
        let (online, adams) = self.online.store_members(&self.stack)?;
        Ok((online, adams, self.stack.split(&self.target.to_flat()?)?))
    }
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
        let mut reps = Family::load(
            Stack::new(split.rep_shapes.clone(), n, "CCQD conv representation"),
            &s.units,
            |u| (&u.rep.0, &u.rep_adam, &u.rep_target.0),
            dev,
        )?;
        let mut greedy = Family::load(
            Stack::new(split.dec_shapes.clone(), n, "CCQD conv greedy part"),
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
        let mut rep_target = rep_net(&reps.stack, &reps.target.frozen())?;
        let mut greedy_target = dec_net(&greedy.stack, &greedy.target.frozen())?;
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
            let y = st.rule.targets_of(
                &greedy_net.forward(&f_next)?,
                &greedy_target.forward(&f_next_target)?,
                &mb,
            )?;
            let q = taken(&greedy_net.forward(&f_obs)?, &per_member(&mb.actions, n)?)?;
            let mut loss = regression_losses(&q, &mb.not_truncated, &y)?;
            if !samples.is_empty() {
                let t = samples.len();
                let terms = Stack::new(split.dec_shapes.clone(), t, "CCQD conv archive term");
                let parts: Vec<&[f32]> = samples.iter().map(|&(c, _)| cells[c].1).collect();
                let d = dec_net(
                    &terms,
                    &constants(&terms.shapes(), &terms.join(&parts)?, dev)?,
                )?;
                let of: Vec<u32> = samples.iter().map(|&(_, r)| r as u32).collect();
                let of = Tensor::from_vec(of, t, dev)?;
                let (fo, fnx, fnt) = (
                    f_obs.index_select(&of, 0)?,
                    f_next.index_select(&of, 0)?,
                    f_next_target.index_select(&of, 0)?,
                );
                let y = st
                    .rule
                    .targets_of(&d.forward(&fnx)?, &d.forward(&fnt)?, &mb)?;
                let q = taken(&d.forward(&fo)?, &per_member(&mb.actions, t)?)?;
                loss = (loss + regression_losses(&q, &mb.not_truncated, &y)?)?;
            }
            let grads = loss.backward()?;
            for f in [&mut greedy, &mut reps] {
                f.finite.note(&f.stack, f.online.params.vars(), &grads)?;
                f.online.step(&grads)?;
            }
            if s.train_steps.is_multiple_of(st.target_period) {
                for f in [&mut reps, &mut greedy] {
                    f.target = f.online.params.copy()?;
                }
                rep_target = rep_net(&reps.stack, &reps.target.frozen())?;
                greedy_target = dec_net(&greedy.stack, &greedy.target.frozen())?;
            }
            s.train_steps += 1;
        }
        // Everything read back before anything is written.
        let (r, r_adam, r_target) = reps.read()?;
        let (g, g_adam, g_target) = greedy.read()?;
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
        let n = jobs.len();
        let reps = Stack::new(split.rep_shapes.clone(), n, "CCQD conv representation");
        let frozen: Vec<&[f32]> = jobs
            .iter()
            .map(|&(_, r, _)| units[r].rep.0.as_slice())
            .collect();
        let features = split.conv.build_stacked_layers(
            &reps,
            &constants(&reps.shapes(), &reps.join(&frozen)?, dev)?,
            0..split.k,
        )?;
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
