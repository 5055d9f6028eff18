//! SAC on stacks (`nn::stacked`), for devices off the CPU: a population's
//! agents train as one network per kind (actors; twin critics,
//! twin-major; temperatures), the same math as [`super::train`] per agent.
//! Each agent keeps what makes it its own:
//! * its minibatches and noise, from its own seed's stream in `train`'s
//!   order, from its own buffer;
//! * its rates (Adam's, per member), discount and reward scale;
//! * its number of updates: an agent whose updates are done stops
//!   stepping while the others go on ([`Trainable::step_members`]).
//!
//! Every loss is the sum of the agents' own, so each agent's gradient is
//! its own.

use candle_core::{Module, Result, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{
    actor_objective, alpha_loss, draw_update, soft_targets, squashed_sample, Genome, PerAgent,
    SacNets, SacSettings,
};
use crate::learn::replay::buffer::{Batch, ReplayBuffer};
use crate::learn::td3::stacked::{obs_actions, regression_losses, twice, twin_min};
use crate::learn::td3::MiniBatch;
use crate::nn::stacked::{Stack, TrainedStack};
use crate::nn::{Adam, Param, Trainable};

/// One agent's part in [`train`]: what [`super::train`] takes for it.
pub struct AgentTraining<'a> {
    pub genome: &'a mut Genome,
    pub buffer: &'a ReplayBuffer,
    /// Its number of updates.
    pub steps: usize,
    /// The seed of its stream (`train`'s `rng`).
    pub seed: u64,
}

/// [`super::train`] for every agent at once. Nothing is written back until
/// every network is read; a non-finite gradient is named by agent.
pub fn train(
    nets: &SacNets,
    settings: &SacSettings,
    agents: &mut [AgentTraining<'_>],
) -> Result<()> {
    // An agent with nothing to learn from takes no step, as in `train`.
    let steps: Vec<usize> = agents
        .iter()
        .map(|a| if a.buffer.is_empty() { 0 } else { a.steps })
        .collect();
    let rounds = steps.iter().copied().max().unwrap_or(0);
    if rounds == 0 {
        return Ok(());
    }
    let (dev, n, rows) = (&nets.td3.device, agents.len(), settings.batch_size);
    let per_agent = |f: fn(&Genome) -> f32| {
        Tensor::from_vec(agents.iter().map(|a| f(a.genome)).collect(), (n, 1, 1), dev)
    };
    let (discount, reward_scale) = (
        per_agent(|g| g.hyper.discount)?,
        per_agent(|g| g.hyper.reward_scale)?,
    );

    let actor_stack = Stack::of_mlp(&nets.actor, n, "PBT-ME actor");
    let actor_adams: Vec<Adam> = agents
        .iter()
        .map(|a| Adam::new(a.genome.actor.0.len(), a.genome.hyper.policy_lr))
        .collect();
    let actors: Vec<&[f32]> = agents.iter().map(|a| a.genome.actor.0.as_slice()).collect();
    let mut actor = Trainable::load_members(&actor_stack, &actors, &refs(&actor_adams), dev)?;
    let actor_net = actor_stack.build_mlp(&nets.actor, &actor.params.trainable())?;
    let actor_frozen = actor_stack.build_mlp(&nets.actor, &actor.params.frozen())?;

    // Member `k * n + i` is twin `k + 1` of agent `i`; targets start as the critics.
    let twins: Vec<&[f32]> = (0..2)
        .flat_map(|k| agents.iter().map(move |a| a.genome.critic[k].0.as_slice()))
        .collect();
    let critic_adams: Vec<Adam> = (0..2)
        .flat_map(|_| agents.iter())
        .map(|a| Adam::new(a.genome.critic[0].0.len(), a.genome.hyper.critic_lr))
        .collect();
    let mut critics = TrainedStack::load_members(
        Stack::of_mlp(&nets.td3.critic, 2 * n, "PBT-ME critics"),
        &twins,
        &refs(&critic_adams),
        &twins,
        dev,
    )?;
    let build = |vb: &candle_nn::VarBuilder| critics.stack.build_mlp(&nets.td3.critic, vb);
    let online = build(&critics.online.params.trainable())?;
    let frozen = build(&critics.online.params.frozen())?;
    let target = build(&critics.target().frozen())?;

    let alpha_stack = Stack::new(vec![("log_alpha".into(), vec![1])], n, "PBT-ME temperature");
    let alpha_adams: Vec<Adam> = agents
        .iter()
        .map(|a| Adam::new(1, a.genome.hyper.alpha_lr))
        .collect();
    let log_alphas: Vec<[f32; 1]> = agents.iter().map(|a| [a.genome.log_alpha]).collect();
    let log_alphas: Vec<&[f32]> = log_alphas.iter().map(|a| a.as_slice()).collect();
    let mut log_alpha =
        Trainable::load_members(&alpha_stack, &log_alphas, &refs(&alpha_adams), dev)?;

    let mut draws = Draws {
        rngs: agents
            .iter()
            .map(|a| ChaCha8Rng::seed_from_u64(a.seed))
            .collect(),
        batch: Batch::default(),
        all: Batch::default(),
    };
    for k in 0..rounds {
        let active: Vec<bool> = steps.iter().map(|&s| k < s).collect();
        let (mb, noise) = draws.next(nets, rows, agents, &active)?;
        // `[n, 1, 1]`; every gradient from the state before the update.
        let la = log_alpha.params.vars()[0].as_tensor().clone();
        let alpha = la.exp()?.detach();
        let (_, log_prob) = squashed_sample(&actor_frozen.forward(&mb.obs)?, &noise[0])?;
        let g_alpha = alpha_loss(&la, &log_prob, settings.target_entropy)?.backward()?;
        let next_dist = actor_frozen.forward(&mb.next_obs)?;
        let (next_a, next_log_prob) = squashed_sample(&next_dist, &noise[1])?;
        let next_sa = twice(&obs_actions(&mb.next_obs, &next_a)?)?;
        let y = soft_targets(
            PerAgent::Each(&discount),
            PerAgent::Each(&reward_scale),
            &alpha,
            &mb,
            &twin_min(&target.forward(&next_sa)?)?,
            &next_log_prob,
        )?;
        // Each twin's share of its agent's `0.5 mean over [batch, 2]`, as `critic_loss`.
        let q = online.forward(&twice(&obs_actions(&mb.obs, &mb.actions)?)?)?;
        let l_critic = (regression_losses(&q, &twice(&mb.not_truncated)?, &twice(&y)?)? * 0.25)?;
        let g_critic = l_critic.backward()?;
        let (action, log_prob) = squashed_sample(&actor_net.forward(&mb.obs)?, &noise[2])?;
        let q_pi = twin_min(&frozen.forward(&twice(&obs_actions(&mb.obs, &action)?)?)?)?;
        let g_actor = actor_objective(&log_prob, &alpha, &q_pi)?.backward()?;
        log_alpha.step_members(&g_alpha, &active)?;
        let both: Vec<bool> = active.iter().chain(&active).copied().collect();
        critics.step_members(&g_critic, settings.tau, &both)?;
        actor.step_members(&g_actor, &active)?;
    }
    // Everything read back before anything is written.
    log_alpha.check_members(&alpha_stack)?;
    actor.check_members(&actor_stack)?;
    let (q, _, _) = critics.read(|k| format!("twin {} of agent {}", k / n + 1, k % n))?;
    let (actors, _) = actor.store_members(&actor_stack)?;
    let (log_alphas, _) = log_alpha.store_members(&alpha_stack)?;
    for (i, (a, (actor, log_alpha))) in agents
        .iter_mut()
        .zip(actors.into_iter().zip(log_alphas))
        .enumerate()
    {
        a.genome.actor = Param(actor);
        a.genome.critic = [Param(q[i].clone()), Param(q[n + i].clone())];
        a.genome.log_alpha = log_alpha[0];
    }
    Ok(())
}

fn refs(adams: &[Adam]) -> Vec<&Adam> {
    adams.iter().collect()
}

/// The agents' streams, and room for one update's minibatches.
struct Draws {
    rngs: Vec<ChaCha8Rng>,
    batch: Batch,
    all: Batch,
}

impl Draws {
    /// Each agent's minibatch `[n, rows, ...]` and its temperature's,
    /// critics' and actor's noise `[n, rows, A]`, drawn from its own stream
    /// as `train` draws them ([`draw_update`]). An agent that takes no step
    /// draws nothing and gets zeros.
    fn next(
        &mut self,
        nets: &SacNets,
        rows: usize,
        agents: &[AgentTraining<'_>],
        active: &[bool],
    ) -> Result<(MiniBatch, [Tensor; 3])> {
        let (o, a, n) = (nets.td3.obs_dim, nets.act_dim(), agents.len());
        self.all.clear();
        let mut noise = [Vec::new(), Vec::new(), Vec::new()];
        for ((agent, rng), &on) in agents.iter().zip(&mut self.rngs).zip(active) {
            if on {
                let drawn = draw_update(nets, agent.buffer, rows, rng, &mut self.batch);
                self.all.append(&self.batch);
                for (v, d) in noise.iter_mut().zip(drawn) {
                    v.extend(d);
                }
            } else {
                self.all.append_zeros(rows, o, a, agent.buffer.desc_dim);
                for v in &mut noise {
                    v.resize(v.len() + rows * a, 0.0);
                }
            }
        }
        let mb = MiniBatch::of_members(&self.all, n, o, a, &nets.td3.device)?;
        let dev = &nets.td3.device;
        let [n0, n1, n2] = noise.map(|v| Tensor::from_vec(v, (n, rows, a), dev));
        Ok((mb, [n0?, n1?, n2?]))
    }
}
