//! TD3 pieces shared by the gradient-based algorithms, as candle graphs: the twin
//! critic with target networks, the TD target, the critic regression loss,
//! and the deterministic policy gradient loss `-mean Q1(s, pi(s))`.
//!
//! Networks: the policy is the run's tanh MLP; each critic is
//! `[s, a] -> Dense(256) -> ReLU -> Dense(256) -> ReLU -> Dense(1)`.
//! Shapes: `obs [batch, obs_dim]`, `actions [batch, act_dim]`, per-row
//! scalars `[batch, 1]`.

pub(crate) mod stacked;

use std::sync::OnceLock;

use candle_core::{Device, Module, Result, Tensor, TensorId};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::learn::replay::buffer::{Batch, ReplayBuffer};
use crate::nn::ops::cat_columns;
use crate::nn::stacked::Stack;
use crate::nn::{constants, Activation, Adam, Mlp, MlpNet, Param, ParamSet, Trainable};
use crate::policy::MlpLayout;

/// TD3 hyperparameters (paper Table 2 in the `paper` preset).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Td3Config {
    /// Hidden sizes of each critic.
    pub critic_hidden: Vec<usize>,
    pub critic_lr: f32,
    /// Learning rate of the greedy actor.
    pub greedy_lr: f32,
    /// Minibatch size of every critic, greedy and PG step.
    pub batch_size: usize,
    pub discount: f32,
    pub reward_scale: f32,
    /// Std of the target policy smoothing noise, and its clip.
    pub policy_noise: f32,
    pub noise_clip: f32,
    /// Polyak rate of the target networks.
    pub tau: f32,
    /// Greedy actor and target updates every this many critic steps.
    pub policy_delay: u32,
}

/// The actor and critic architectures of one run, and their device.
#[derive(Clone, Debug)]
pub struct Td3Nets {
    pub actor: Mlp,
    pub critic: Mlp,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub device: Device,
    /// Whether same-shaped networks train as one stack (the PG offspring,
    /// OMG-MEGA's objectives' critics, CCQD's networks): off the CPU, where
    /// each op is a kernel launch. The CPU trains them as networks side by
    /// side, one per thread.
    pub stacked: bool,
}

impl Td3Nets {
    /// The networks of `layout` with critics of `critic_hidden`, on the CPU.
    pub fn new(layout: &MlpLayout, critic_hidden: &[usize]) -> Self {
        let (obs_dim, act_dim) = (layout.obs_dim(), layout.act_dim());
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend_from_slice(critic_hidden);
        sizes.push(1);
        Td3Nets {
            actor: Mlp::new(layout.sizes.clone(), Activation::Tanh, Activation::Tanh),
            critic: Mlp::new(sizes, Activation::Relu, Activation::Linear),
            obs_dim,
            act_dim,
            device: Device::Cpu,
            stacked: false,
        }
    }

    /// On `device`, stacked off the CPU (whatever `stacked` was before).
    pub fn on(self, device: Device) -> Self {
        Td3Nets {
            stacked: !device.is_cpu(),
            device,
            ..self
        }
    }

    /// Stacked on any device, the CPU too: for tests and benches of the
    /// path off the CPU.
    pub fn stacking_on_any_device(self) -> Self {
        Td3Nets {
            stacked: true,
            ..self
        }
    }

    /// Rows of `width` values as a `[rows, width]` tensor on the device.
    pub fn rows(&self, values: &[f32], width: usize) -> Result<Tensor> {
        Tensor::from_slice(values, (values.len() / width.max(1), width), &self.device)
    }

    /// A frozen critic (no gradients) from its flat parameters.
    pub fn frozen_critic(&self, params: &[f32]) -> Result<MlpNet> {
        self.critic
            .build(&constants(&self.critic.shapes(), params, &self.device)?)
    }
}

/// A replay minibatch as tensors on the networks' device (a clone shares them).
#[derive(Clone)]
pub struct MiniBatch {
    pub obs: Tensor,
    pub actions: Tensor,
    /// `[batch, 1]` each.
    pub rewards: Tensor,
    /// `1 - done`: 0 where the episode terminated.
    pub not_done: Tensor,
    /// `1 - truncation`: 0 where the time limit cut the episode.
    pub not_truncated: Tensor,
    pub next_obs: Tensor,
    /// `[s, a]` once made: every critic and PeVFA term of a step reads the
    /// same one, not a copy each.
    obs_actions: OnceLock<ObsActions>,
}

/// A minibatch's `[s, a]`, with the tensors it was made of.
#[derive(Clone)]
struct ObsActions {
    of: (TensorId, TensorId),
    rows: Tensor,
}

impl MiniBatch {
    /// A vector task's minibatch, its `[s, a]` made (its critics read it).
    pub fn new(nets: &Td3Nets, b: &Batch) -> Result<Self> {
        let mb = Self::of(b, nets.obs_dim, nets.act_dim, &nets.device)?;
        mb.obs_actions()?;
        Ok(mb)
    }

    /// `b` on `dev`: observations `[batch, obs_dim]`, actions `[batch, act_dim]`.
    pub fn of(b: &Batch, obs_dim: usize, act_dim: usize, dev: &Device) -> Result<Self> {
        let rows = |v: &[f32], w: usize| Tensor::from_slice(v, (v.len() / w.max(1), w), dev);
        let one_minus = |v: &[f32]| rows(v, 1)?.affine(-1.0, 1.0);
        Ok(Self::from_tensors(
            rows(&b.obs, obs_dim)?,
            rows(&b.actions, act_dim)?,
            rows(&b.rewards, 1)?,
            one_minus(&b.dones)?,
            one_minus(&b.truncations)?,
            rows(&b.next_obs, obs_dim)?,
        ))
    }

    /// `b`, the minibatches of `n` stacked networks one after another
    /// ([`Batch::append`]), as `[n, rows, ...]` tensors on `dev`.
    pub fn of_members(
        b: &Batch,
        n: usize,
        obs_dim: usize,
        act_dim: usize,
        dev: &Device,
    ) -> Result<Self> {
        if n == 0 || !b.size.is_multiple_of(n) {
            candle_core::bail!("{} rows for minibatches of {n} networks", b.size);
        }
        let mb = Self::of(b, obs_dim, act_dim, dev)?;
        let rows = b.size / n;
        let members = |t: &Tensor| -> Result<Tensor> {
            let width = t.dim(1)?;
            t.reshape((n, rows, width))
        };
        Ok(Self::from_tensors(
            members(&mb.obs)?,
            members(&mb.actions)?,
            members(&mb.rewards)?,
            members(&mb.not_done)?,
            members(&mb.not_truncated)?,
            members(&mb.next_obs)?,
        ))
    }

    /// A minibatch of these tensors (`not_done` and `not_truncated`: `1 -`
    /// the flags).
    pub fn from_tensors(
        obs: Tensor,
        actions: Tensor,
        rewards: Tensor,
        not_done: Tensor,
        not_truncated: Tensor,
        next_obs: Tensor,
    ) -> Self {
        MiniBatch {
            obs,
            actions,
            rewards,
            not_done,
            not_truncated,
            next_obs,
            obs_actions: OnceLock::new(),
        }
    }

    /// The same transitions with other rewards `[batch, 1]`.
    pub fn with_rewards(&self, rewards: Tensor) -> Self {
        MiniBatch {
            rewards,
            ..self.clone()
        }
    }

    /// `[s, a]` `[batch, obs_dim + act_dim]`, the input of a critic: made
    /// once, and made anew if `obs` or `actions` were replaced since.
    pub fn obs_actions(&self) -> Result<Tensor> {
        let of = (self.obs.id(), self.actions.id());
        match self.obs_actions.get() {
            Some(made) if made.of == of => return Ok(made.rows.clone()),
            Some(_) => return cat_columns(&self.obs, &self.actions),
            None => {}
        }
        // Two threads may both make it; they make the same values.
        let rows = cat_columns(&self.obs, &self.actions)?;
        Ok(self
            .obs_actions
            .get_or_init(|| ObsActions { of, rows })
            .rows
            .clone())
    }
}

/// `Q(s, a)` of one critic, `[batch, 1]`.
pub fn q_value(critic: &MlpNet, obs: &Tensor, actions: &Tensor) -> Result<Tensor> {
    critic.forward(&cat_columns(obs, actions)?)
}

/// The target policy's smoothed action `clip(pi'(s') + clip(noise, -c, c), -1, 1)`
/// (`noise [batch, act_dim]`, already scaled by the policy noise std).
pub fn smoothed_action(
    config: &Td3Config,
    next_actions: &Tensor,
    noise: &Tensor,
) -> Result<Tensor> {
    let c = config.noise_clip;
    (next_actions + noise.clamp(-c, c)?)?.clamp(-1f32, 1f32)
}

/// `y = scale * r + (1 - done) * discount * next_q` per row (no gradient).
pub fn bellman_target(config: &Td3Config, batch: &MiniBatch, next_q: &Tensor) -> Result<Tensor> {
    let future = (&batch.not_done * next_q)?.affine(config.discount as f64, 0.0)?;
    Ok((batch.rewards.affine(config.reward_scale as f64, 0.0)? + future)?.detach())
}

/// The TD target per row `[batch, 1]`:
/// `y = scale * r + (1 - done) * discount * min(Q1', Q2')(s', a')` with `a'`
/// the [`smoothed_action`] of the target policy's `next_actions = pi'(s')`.
pub fn td_targets(
    config: &Td3Config,
    next_actions: &Tensor,
    twin: &LiveTwin,
    batch: &MiniBatch,
    noise: &Tensor,
) -> Result<Tensor> {
    let next_a = smoothed_action(config, next_actions, noise)?;
    bellman_target(config, batch, &twin.target_min(&batch.next_obs, &next_a)?)
}

/// One critic's loss `mean((Q(s, a) - y)^2 * (1 - truncation))`. Time-limit
/// steps carry no target, so they are masked out (the mean still divides
/// by the whole batch, as QDax does).
pub fn critic_loss(critic: &MlpNet, batch: &MiniBatch, targets: &Tensor) -> Result<Tensor> {
    regression_loss(&critic.forward(&batch.obs_actions()?)?, batch, targets)
}

/// [`critic_loss`] for values `q [batch, 1]` of any value network.
pub fn regression_loss(q: &Tensor, batch: &MiniBatch, targets: &Tensor) -> Result<Tensor> {
    ((q - targets)? * &batch.not_truncated)?.sqr()?.mean_all()
}

/// The deterministic policy gradient loss `L = -mean Q1(s, pi(s))`
/// (differentiate it with the critic frozen).
pub fn policy_loss(actor: &MlpNet, q1: &MlpNet, obs: &Tensor) -> Result<Tensor> {
    q_value(q1, obs, &actor.forward(obs)?)?.mean_all()?.neg()
}

/// `config.policy_noise * N(0, 1)` for `[batch, act_dim]`, drawn from `rng`.
pub fn target_noise(
    nets: &Td3Nets,
    config: &Td3Config,
    batch: usize,
    rng: &mut impl Rng,
) -> Result<Tensor> {
    let mut noise = NoiseDraws::new(batch, nets.act_dim);
    noise.draw(config, rng);
    nets.rows(&noise.values, nets.act_dim)
}

/// Target noises drawn one after another (each as [`target_noise`] draws
/// it) into one host buffer, put on the device at once
/// ([`NoiseDraws::upload`]): a step that draws `k` of them makes one tensor
/// and one host-to-device copy, where a tensor each would make `k` of both.
pub struct NoiseDraws {
    values: Vec<f32>,
    /// Rows so far (draws and rows of zeros).
    rows: usize,
    /// Each row's `(batch, act_dim)`.
    shape: (usize, usize),
}

impl NoiseDraws {
    /// No rows yet, of `[batch, act_dim]` each.
    pub fn new(batch: usize, act_dim: usize) -> Self {
        NoiseDraws {
            values: Vec::new(),
            rows: 0,
            shape: (batch, act_dim),
        }
    }

    /// Draws the next noise; returns its row.
    pub fn draw(&mut self, config: &Td3Config, rng: &mut impl Rng) -> usize {
        let values = (0..self.shape.0 * self.shape.1)
            .map(|_| config.policy_noise * rng.sample::<f32, _>(StandardNormal));
        self.values.extend(values);
        self.next_row()
    }

    /// A row of zeros (drawing nothing); returns its row.
    pub fn zeros(&mut self) -> usize {
        let len = self.values.len() + self.shape.0 * self.shape.1;
        self.values.resize(len, 0.0);
        self.next_row()
    }

    fn next_row(&mut self) -> usize {
        self.rows += 1;
        self.rows - 1
    }

    /// Every row so far, `[rows, batch, act_dim]` on `dev`.
    pub fn upload(self, dev: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.values, (self.rows, self.shape.0, self.shape.1), dev)
    }
}

/// Twin critics, their targets and optimiser states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TwinCritic {
    pub online: [Param; 2],
    pub target: [Param; 2],
    pub adam: [Adam; 2],
}

impl TwinCritic {
    pub fn new(nets: &Td3Nets, lr: f32, rng: &mut impl Rng) -> Self {
        let q1 = nets.critic.init(rng);
        let q2 = nets.critic.init(rng);
        let n = q1.len();
        TwinCritic {
            target: [Param(q1.clone()), Param(q2.clone())],
            online: [Param(q1), Param(q2)],
            adam: [Adam::new(n, lr), Adam::new(n, lr)],
        }
    }
}

/// A twin critic live on the device for one training call, with its
/// networks built once (in-place updates keep every view current).
pub struct LiveTwin {
    pub online: [Trainable; 2],
    pub target: [ParamSet; 2],
    online_nets: [MlpNet; 2],
    /// The target critics: frozen views that follow [`LiveTwin::soft_update`].
    pub target_nets: [MlpNet; 2],
    /// Q1 as a frozen view: the critic a policy gradient goes through.
    pub q1: MlpNet,
}

impl LiveTwin {
    pub fn load(nets: &Td3Nets, c: &TwinCritic) -> Result<Self> {
        let shapes = nets.critic.shapes();
        let online = |k: usize| Trainable::load(&shapes, &c.online[k].0, &c.adam[k], &nets.device);
        let target = |k: usize| ParamSet::from_flat(&shapes, &c.target[k].0, &nets.device);
        let (online, target) = ([online(0)?, online(1)?], [target(0)?, target(1)?]);
        let build = |vb| nets.critic.build(&vb);
        Ok(LiveTwin {
            online_nets: [
                build(online[0].params.trainable())?,
                build(online[1].params.trainable())?,
            ],
            target_nets: [build(target[0].frozen())?, build(target[1].frozen())?],
            q1: build(online[0].params.frozen())?,
            online,
            target,
        })
    }

    pub fn store(&self, c: &mut TwinCritic) -> Result<()> {
        for k in 0..2 {
            self.online[k].store(&mut c.online[k].0, &mut c.adam[k])?;
            c.target[k].0 = self.target[k].to_flat()?;
        }
        Ok(())
    }

    /// `min(Q1', Q2')(s', a')` of the target critics, `[batch, 1]`.
    pub fn target_min(&self, next_obs: &Tensor, next_actions: &Tensor) -> Result<Tensor> {
        let [t1, t2] = &self.target_nets;
        q_value(t1, next_obs, next_actions)?.minimum(&q_value(t2, next_obs, next_actions)?)
    }

    /// One Adam step of both critics on the regression to `targets`, side
    /// by side (one thread each); returns the two losses, on the device
    /// (reading them is a wait for the device: [`sum_of_losses`] does it
    /// once, after the last step).
    pub fn regress(&mut self, batch: &MiniBatch, targets: &Tensor) -> Result<[Tensor; 2]> {
        let step = |c: &mut Trainable, net: &MlpNet| -> Result<Tensor> {
            let loss = critic_loss(net, batch, targets)?;
            c.step(&loss.backward()?)?;
            Ok(loss.detach())
        };
        let [c1, c2] = &mut self.online;
        let [n1, n2] = &self.online_nets;
        let (l1, l2) = rayon::join(|| step(c1, n1), || step(c2, n2));
        Ok([l1?, l2?])
    }

    pub fn soft_update(&self, tau: f32) -> Result<()> {
        for k in 0..2 {
            self.target[k].soft_update(&self.online[k].params, tau)?;
        }
        Ok(())
    }
}

/// The state TD3 training carries from generation to generation: the twin
/// critic and the greedy actor, with targets and optimiser states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Td3State {
    pub critic: TwinCritic,
    pub actor: Param,
    pub actor_target: Param,
    pub actor_adam: Adam,
    /// Critic steps taken so far (drives the policy delay).
    pub steps: u64,
}

/// Loss values of a training call, for logs and tests.
#[derive(Clone, Debug, Default)]
pub struct TrainStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
}

impl Td3State {
    /// Fresh critics; the greedy actor starts from `actor`.
    pub fn new(nets: &Td3Nets, config: &Td3Config, actor: Vec<f32>, rng: &mut impl Rng) -> Self {
        let n = actor.len();
        Td3State {
            critic: TwinCritic::new(nets, config.critic_lr, rng),
            actor_target: Param(actor.clone()),
            actor: Param(actor),
            actor_adam: Adam::new(n, config.greedy_lr),
            steps: 0,
        }
    }

    /// `steps` TD3 steps on minibatches from `buffer`, in the order of
    /// QDax's PGA-ME: both critics (in parallel, one per thread) and a soft
    /// update of their targets every step; every `policy_delay`-th step the
    /// greedy actor, against Q1 as it was before the step's critic update,
    /// and a soft update of its target. `rng` draws minibatches and target
    /// noise in a fixed order, so the result does not depend on the thread
    /// count.
    pub fn train(
        &mut self,
        nets: &Td3Nets,
        config: &Td3Config,
        buffer: &ReplayBuffer,
        steps: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<TrainStats> {
        self.train_relabelled(nets, config, buffer, steps, rng, |_| ())
    }

    /// [`Td3State::train`] on rewards `relabel` writes into each minibatch
    /// after it is drawn (QD-PG's diversity critic learns novelty this way:
    /// computed when sampled, never stored).
    pub fn train_relabelled(
        &mut self,
        nets: &Td3Nets,
        config: &Td3Config,
        buffer: &ReplayBuffer,
        steps: usize,
        rng: &mut ChaCha8Rng,
        relabel: impl Fn(&mut Batch),
    ) -> Result<TrainStats> {
        let mut stats = TrainStats::default();
        if buffer.is_empty() {
            return Ok(stats);
        }
        let dev = &nets.device;
        let shapes = nets.actor.shapes();
        let mut twin = LiveTwin::load(nets, &self.critic)?;
        let mut actor = Trainable::load(&shapes, &self.actor.0, &self.actor_adam, dev)?;
        let actor_target = ParamSet::from_flat(&shapes, &self.actor_target.0, dev)?;
        // Built once: in-place updates keep every view current.
        let target_actor_net = nets.actor.build(&actor_target.frozen())?;
        let actor_net = nets.actor.build(&actor.params.trainable())?;
        let mut batch = Batch::default();
        // The last step's losses, read once the steps are done.
        let (mut critic_loss, mut actor_loss) = (None, None);
        for _ in 0..steps {
            buffer.sample_into(rng, config.batch_size, &mut batch);
            relabel(&mut batch);
            let noise = target_noise(nets, config, config.batch_size, rng)?;
            let mb = MiniBatch::new(nets, &batch)?;
            let next_actions = target_actor_net.forward(&mb.next_obs)?;
            let y = td_targets(config, &next_actions, &twin, &mb, &noise)?;
            // As QDax: the counter is tested, then advanced (the actor steps
            // on the run's first TD3 step, and every `policy_delay`-th after).
            let actor_step = self.steps.is_multiple_of(config.policy_delay.max(1) as u64);
            self.steps += 1;
            // The actor's gradient goes through Q1 before the critics move.
            let actor_grads = match actor_step {
                true => {
                    let loss = policy_loss(&actor_net, &twin.q1, &mb.obs)?;
                    let grads = loss.backward()?;
                    actor_loss = Some(loss.detach());
                    Some(grads)
                }
                false => None,
            };
            critic_loss = Some(twin.regress(&mb, &y)?);
            twin.soft_update(config.tau)?;
            if let Some(grads) = actor_grads {
                actor.step(&grads)?;
                actor_target.soft_update(&actor.params, config.tau)?;
            }
        }
        twin.store(&mut self.critic)?;
        actor.store(&mut self.actor.0, &mut self.actor_adam)?;
        self.actor_target.0 = actor_target.to_flat()?;
        if let Some(l) = critic_loss {
            stats.critic_loss = sum_of_losses(&l)?;
        }
        if let Some(l) = actor_loss {
            stats.actor_loss = l.to_scalar::<f32>()?;
        }
        Ok(stats)
    }
}

/// The sum of a twin's two losses ([`LiveTwin::regress`]), read back.
fn sum_of_losses([l1, l2]: &[Tensor; 2]) -> Result<f32> {
    Ok(l1.to_scalar::<f32>()? + l2.to_scalar::<f32>()?)
}

/// How PG variation trains each offspring.
#[derive(Clone, Copy, Debug)]
pub struct PgSettings {
    /// Adam steps per offspring (fresh optimiser state each).
    pub steps: usize,
    pub lr: f32,
    /// Minibatch size of every step.
    pub batch_size: usize,
}

/// Trains each of `parents` for `pg.steps` Adam steps (fresh state, rate `pg.lr`)
/// on `-mean Q1(s, pi(s))` with Q1 (`q1`, flat) frozen, each on its own
/// minibatches drawn with its own seed. On the CPU each offspring is its
/// own task; stacked ([`Td3Nets::stacked`]) they train as one [`Stack`].
pub fn pg_variation(
    nets: &Td3Nets,
    q1: &[f32],
    buffer: &ReplayBuffer,
    parents: Vec<Vec<f32>>,
    seeds: &[u64],
    pg: PgSettings,
) -> Result<Vec<Vec<f32>>> {
    let critic = nets.frozen_critic(q1)?;
    if nets.stacked {
        return stacked_pg_variation(nets, &critic, buffer, parents, seeds, pg, None);
    }
    train_offspring(
        nets,
        buffer,
        parents,
        seeds,
        pg,
        |_, _| (),
        |_, actor, net, obs| actor.step(&policy_loss(net, &critic, obs)?.backward()?),
    )
}

/// [`pg_variation`]'s offspring as one [`Stack`]: per step, each one's
/// minibatch drawn with its own seed as on the CPU, one pass of the stack
/// over all of them, the frozen critic over all their rows at once, and
/// one Adam step of the stacked tensors. The loss is the sum of the
/// offspring's own, so each one's gradient is its own. Nothing is read
/// back until the end, where a non-finite gradient is named by offspring.
///
/// With `goals` (DCRL-ME's conditioned PG), offspring `k` trains on
/// `-mean Q1([s, goals[k]], pi_k(s))`: the buffer's rows are `[s, goal]`
/// wide (`nets.obs_dim`), the actors see their first
/// `nets.actor.input_dim()` columns, and the critic reads offspring `k`'s
/// goal in their place.
pub(crate) fn stacked_pg_variation(
    nets: &Td3Nets,
    critic: &MlpNet,
    buffer: &ReplayBuffer,
    parents: Vec<Vec<f32>>,
    seeds: &[u64],
    pg: PgSettings,
    goals: Option<&[Vec<f32>]>,
) -> Result<Vec<Vec<f32>>> {
    if parents.len() != seeds.len() {
        candle_core::bail!(
            "PG offspring: {} parents, {} seeds",
            parents.len(),
            seeds.len()
        );
    }
    if buffer.is_empty() || parents.is_empty() {
        return Ok(parents);
    }
    let n = parents.len();
    let actor_obs = nets.actor.input_dim();
    let goal_dim = nets.obs_dim.saturating_sub(actor_obs);
    // Each offspring's goal on each of its rows, `[n * rows, D]`, made once.
    let goal_rows = match goals {
        None if goal_dim == 0 => None,
        Some(g) if g.len() == n && g.iter().all(|g| g.len() == goal_dim) => {
            let rows: Vec<f32> = g.iter().flat_map(|g| g.repeat(pg.batch_size)).collect();
            Some(Tensor::from_vec(
                rows,
                (n * pg.batch_size, goal_dim),
                &nets.device,
            )?)
        }
        _ => candle_core::bail!(
            "PG offspring: {} goals of {:?} values for {n} offspring whose critic reads {goal_dim}",
            goals.map_or(0, |g| g.len()),
            goals.map(|g| g.iter().map(Vec::len).collect::<Vec<_>>()),
        ),
    };
    let stack = Stack::of_mlp(&nets.actor, n, "PG offspring");
    let adam = Adam::new(nets.actor.num_params(), pg.lr);
    let members: Vec<&[f32]> = parents.iter().map(Vec::as_slice).collect();
    let mut actors = Trainable::load_stack(&stack, &members, &vec![&adam; n], &nets.device)?;
    let net = stack.build_mlp(&nets.actor, &actors.params.trainable())?;
    let mut draws = OwnMinibatches::new(seeds);
    for _ in 0..pg.steps {
        let rows = pg.batch_size;
        let mut x = draws.next(buffer, rows, nets)?;
        if goal_rows.is_some() {
            x = x.narrow(2, 0, actor_obs)?.contiguous()?;
        }
        let actions = net.forward(&x)?;
        let member_rows = |t: &Tensor, width: usize| t.reshape((n * rows, width));
        let s = member_rows(&x, actor_obs)?;
        let critic_obs = match &goal_rows {
            Some(g) => cat_columns(&s, g)?,
            None => s,
        };
        let q = q_value(critic, &critic_obs, &member_rows(&actions, nets.act_dim)?)?;
        let grads = (q.sum_all()? * (-1.0 / rows as f64))?.backward()?;
        actors.step(&grads)?;
    }
    actors.check_members(&stack)?;
    stack.split(&actors.flat()?)
}

/// Stacked offspring's minibatches, each offspring's from its own seed's
/// stream, as each draws alone on the CPU.
pub(crate) struct OwnMinibatches {
    rngs: Vec<ChaCha8Rng>,
    batch: Batch,
    obs: Vec<f32>,
}

impl OwnMinibatches {
    pub(crate) fn new(seeds: &[u64]) -> Self {
        OwnMinibatches {
            rngs: seeds
                .iter()
                .map(|&s| ChaCha8Rng::seed_from_u64(s))
                .collect(),
            batch: Batch::default(),
            obs: Vec::new(),
        }
    }

    /// The streams, for draws that come before the minibatches (OMG-MEGA's
    /// coefficients).
    pub(crate) fn rngs_mut(&mut self) -> &mut [ChaCha8Rng] {
        &mut self.rngs
    }

    /// The next step's observations, `[offspring, rows, nets.obs_dim]`.
    pub(crate) fn next(
        &mut self,
        buffer: &ReplayBuffer,
        rows: usize,
        nets: &Td3Nets,
    ) -> Result<Tensor> {
        self.obs.clear();
        for rng in &mut self.rngs {
            // `sample_into` draws exactly `rows` rows.
            buffer.sample_into(rng, rows, &mut self.batch);
            self.obs.extend_from_slice(&self.batch.obs);
        }
        let n = self.rngs.len();
        Tensor::from_slice(&self.obs, (n, rows, nets.obs_dim), &nets.device)
    }
}

/// The loop of every gradient variation operator: each of `parents` takes
/// `pg.steps` Adam steps (fresh state, rate `pg.lr`), each `step(own,
/// actor, net, obs)` on a minibatch of its own; `own` is what `init(k,
/// rng)` makes for offspring `k` first (OMG-MEGA: coefficients drawn from
/// the offspring's seed, like its minibatches; DCRL-ME: its parent's
/// descriptor). Offspring are independent, so they are spread over
/// threads whole: the same result on any core count.
pub fn train_offspring<S>(
    nets: &Td3Nets,
    buffer: &ReplayBuffer,
    parents: Vec<Vec<f32>>,
    seeds: &[u64],
    pg: PgSettings,
    init: impl Fn(usize, &mut ChaCha8Rng) -> S + Sync,
    step: impl Fn(&S, &mut Trainable, &MlpNet, &Tensor) -> Result<()> + Sync,
) -> Result<Vec<Vec<f32>>> {
    use rayon::prelude::*;
    assert_eq!(parents.len(), seeds.len(), "one seed per parent");
    if buffer.is_empty() {
        return Ok(parents);
    }
    let shapes = nets.actor.shapes();
    parents
        .into_par_iter()
        .zip(seeds.par_iter())
        .enumerate()
        .map_init(Batch::default, |batch, (k, (theta, &seed))| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let own = init(k, &mut rng);
            let adam = Adam::new(theta.len(), pg.lr);
            let mut actor = Trainable::load(&shapes, &theta, &adam, &nets.device)?;
            let net = nets.actor.build(&actor.params.trainable())?;
            for _ in 0..pg.steps {
                buffer.sample_into(&mut rng, pg.batch_size, batch);
                let obs = nets.rows(&batch.obs, nets.obs_dim)?;
                step(&own, &mut actor, &net, &obs)?;
            }
            actor.flat()
        })
        .collect()
}

#[cfg(test)]
mod tests;
