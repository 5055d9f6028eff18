//! OMG-MEGA on stacks (`nn::stacked`), for devices off the CPU, the same
//! math as the CPU's one network per task:
//! * the gradient arborescence's offspring as one stack: per step one pass
//!   of every offspring on its own minibatch, one pass of each objective's
//!   critic over all their rows, and one Adam step of the stack along each
//!   offspring's own combination (the CPU: `train_offspring`);
//! * the objectives' twin critics as one stack (the CPU: `train`).

use candle_core::backprop::GradStore;
use candle_core::{Module, Result, Tensor};

use rand_chacha::ChaCha8Rng;

use super::{coefficients, descriptor_rewards, step_along, OmgMegaEmitter, OmgMegaState};
use crate::learn::replay::buffer::{Batch, ReplayBuffer};
use crate::learn::td3::stacked::StackedTwins;
use crate::learn::td3::{q_value, MiniBatch, OwnMinibatches};
use crate::nn::stacked::Stack;
use crate::nn::{Adam, MlpNet, ParamSet, Trainable};

impl OmgMegaEmitter {
    /// `arborescence`'s offspring: offspring `k` draws its coefficients
    /// `c_k` from its seed, then its minibatches, as on the CPU; each
    /// step it moves along `sum_i c_k,i g_k,i / rms(g_k,i)`, its own
    /// gradients `g_k,i` of `-mean Q1_i(s, pi_k(s))` and their RMS over
    /// its own parameters (a zero gradient weighs 0). The loss of each
    /// objective is the sum of the offspring's own, so each offspring's
    /// gradient is its own. A non-finite gradient is named by offspring.
    pub(super) fn stacked_arborescence(
        &self,
        q1s: &[MlpNet],
        buffer: &ReplayBuffer,
        parents: Vec<Vec<f32>>,
        seeds: &[u64],
    ) -> Result<Vec<Vec<f32>>> {
        if parents.len() != seeds.len() {
            candle_core::bail!(
                "OMG-MEGA offspring: {} parents, {} seeds",
                parents.len(),
                seeds.len()
            );
        }
        if buffer.is_empty() || parents.is_empty() {
            return Ok(parents);
        }
        let (nets, pg, n) = (&self.base.nets, self.base.pg, parents.len());
        let dev = &nets.device;
        let mut draws = OwnMinibatches::new(seeds);
        let c: Vec<Vec<f32>> = draws
            .rngs_mut()
            .iter_mut()
            .map(|r| coefficients(q1s.len(), r))
            .collect();
        // Objective i's coefficient of each offspring, `[n, 1, 1]`.
        let c = (0..q1s.len())
            .map(|i| Tensor::from_vec(c.iter().map(|c| c[i]).collect(), (n, 1, 1), dev))
            .collect::<Result<Vec<_>>>()?;
        let stack = Stack::of_mlp(&nets.actor, n, "OMG-MEGA offspring");
        let adam = Adam::new(nets.actor.num_params(), pg.lr);
        let members: Vec<&[f32]> = parents.iter().map(Vec::as_slice).collect();
        let mut actors = Trainable::load_stack(&stack, &members, &vec![&adam; n], dev)?;
        let net = stack.build_mlp(&nets.actor, &actors.params.trainable())?;
        let member_len = nets.actor.num_params() as f64;
        for _ in 0..pg.steps {
            let rows = pg.batch_size;
            let x = draws.next(buffer, rows, nets)?;
            let actions = net.forward(&x)?.reshape((n * rows, nets.act_dim))?;
            let s = x.reshape((n * rows, nets.obs_dim))?;
            let mut weighted = Vec::with_capacity(q1s.len());
            for (q, c) in q1s.iter().zip(&c) {
                let grads =
                    (q_value(q, &s, &actions)?.sum_all()? * (-1.0 / rows as f64))?.backward()?;
                // Each offspring's RMS over its own parameters, `[n, 1, 1]`.
                let mut squares: Option<Tensor> = None;
                for v in actors.params.vars() {
                    if let Some(g) = grads.get(v.as_tensor()) {
                        let sq = g.sqr()?.flatten_from(1)?.sum(1)?;
                        squares = Some(match squares {
                            None => sq,
                            Some(t) => (t + sq)?,
                        });
                    }
                }
                let Some(squares) = squares else { continue };
                let rms = (squares / member_len)?.sqrt()?.reshape((n, 1, 1))?;
                let w = (c / &rms)?;
                weighted.push((rms.gt(0.0)?.where_cond(&w, &w.zeros_like()?)?, grads));
            }
            let along: Vec<(Tensor, &GradStore)> =
                weighted.iter().map(|(w, g)| (w.clone(), g)).collect();
            actors.step_along(&along)?;
        }
        // A non-finite objective's gradient makes the combined one NaN: its
        // weight is then 0 (a NaN RMS fails `rms > 0`, an infinite one
        // gives c / inf = 0), and 0 * NaN and 0 * inf are NaN, which the
        // step's check sees.
        actors.check_members(&stack)?;
        stack.split(&actors.flat()?)
    }
}

impl OmgMegaEmitter {
    /// `train`'s `steps` TD3 steps with every objective's twin critic in
    /// one stack (twin-major: member `k * m + i` is twin `k + 1`, `Q_1` or
    /// `Q_2`, of objective `i`): per step one pass of all of them, on objective `i`'s rewards
    /// and target noise, and one Adam step of the stack. The greedy actor
    /// steps as in `train`, through the `Q_1`s as they were before the
    /// critics' step. The same draws in the same order as `train`.
    pub(super) fn stacked_train(
        &self,
        s: &mut OmgMegaState,
        steps: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<()> {
        if s.buffer.is_empty() {
            return Ok(());
        }
        let (nets, config, d) = (&self.base.nets, &self.base.td3, self.desc_dim);
        let (dev, m) = (&nets.device, s.critics.len());
        if m != 1 + d {
            candle_core::bail!(
                "OMG-MEGA: {m} critics in the state for 1 + {d} objectives (fitness and each descriptor dimension)"
            );
        }
        let mut critics = StackedTwins::load(
            nets,
            &s.critics.iter().collect::<Vec<_>>(),
            "OMG-MEGA critics",
        )?;
        let shapes = nets.actor.shapes();
        let mut actor = Trainable::load(&shapes, &s.actor.0, &s.actor_adam, dev)?;
        let actor_target = ParamSet::from_flat(&shapes, &s.actor_target.0, dev)?;
        let target_actor_net = nets.actor.build(&actor_target.frozen())?;
        let actor_net = nets.actor.build(&actor.params.trainable())?;
        let mut batch = Batch::default();
        for _ in 0..steps {
            let (noises, coeffs) = self.draw_step(s, m, &mut batch, rng)?;
            let mb = MiniBatch::new(nets, &batch)?;
            // The actor's gradients go through the critics before they move:
            // objective i's is that of `-mean Q1_i(s, pi(s))`.
            let actor_grads = match &coeffs {
                Some(_) => {
                    let q = critics.q1_values(&mb.obs, &actor_net.forward(&mb.obs)?)?;
                    let grads = (0..m)
                        .map(|i| q.get(i)?.mean_all()?.neg()?.backward())
                        .collect::<Result<Vec<_>>>()?;
                    Some(grads)
                }
                None => None,
            };
            // Objective 0's rewards, then each descriptor dimension's.
            let rows = batch.rewards.len();
            let mut rewards = batch.rewards.clone();
            for j in 0..d {
                rewards.extend(descriptor_rewards(&batch, d, j));
            }
            let rewards = Tensor::from_vec(rewards, (m, rows, 1), dev)?;
            let next_actions = target_actor_net.forward(&mb.next_obs)?;
            critics.step(config, &mb, &rewards, &next_actions, &noises)?;
            if let (Some(grads), Some(c)) = (actor_grads, coeffs) {
                step_along(&mut actor, &grads, &c)?;
                actor_target.soft_update(&actor.params, config.tau)?;
            }
        }
        // Everything read back before anything is written.
        let twins = critics.read(|i| format!("objective {i}"))?;
        let (mut actor_flat, mut actor_adam) = (Vec::new(), s.actor_adam.clone());
        actor.store(&mut actor_flat, &mut actor_adam)?;
        let actor_target_flat = actor_target.to_flat()?;
        s.critics = twins;
        (s.actor.0, s.actor_adam, s.actor_target.0) = (actor_flat, actor_adam, actor_target_flat);
        Ok(())
    }
}
