//! The gradient arborescence's offspring as one stack (`nn::stacked`), for
//! devices off the CPU: per step one pass of every offspring on its own
//! minibatch, one pass of each objective's critic over all their rows, and
//! one Adam step of the stack along each offspring's own combination. The
//! CPU trains one offspring per task (`train_offspring`), the same math.

use candle_core::backprop::GradStore;
use candle_core::{Module, Result, Tensor};

use super::{coefficients, OmgMegaEmitter};
use crate::learn::replay::buffer::ReplayBuffer;
use crate::learn::td3::{q_value, OwnMinibatches};
use crate::nn::stacked::{FiniteSoFar, Stack};
use crate::nn::{Adam, MlpNet, Trainable};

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
        let flat = stack.join(&parents)?;
        let adam = Adam::new(flat.len(), pg.lr);
        let mut actors = Trainable::load_elementwise(&stack.shapes(), &flat, &adam, dev)?;
        let net = stack.build_mlp(&nets.actor, &actors.params.trainable())?;
        let member_len = nets.actor.num_params() as f64;
        let mut finite = FiniteSoFar::default();
        for _ in 0..pg.steps {
            let rows = pg.batch_size;
            let x = draws.next(buffer, rows, nets)?;
            let actions = net.forward(&x)?.reshape((n * rows, nets.act_dim))?;
            let s = x.reshape((n * rows, nets.obs_dim))?;
            let mut weighted = Vec::with_capacity(q1s.len());
            for (q, c) in q1s.iter().zip(&c) {
                let grads =
                    (q_value(q, &s, &actions)?.sum_all()? * (-1.0 / rows as f64))?.backward()?;
                finite.note(&stack, actors.params.vars(), &grads)?;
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
        finite.check(&stack)?;
        stack.split(&actors.flat()?)
    }
}
