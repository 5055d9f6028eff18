//! PBT-ME's emitter, SAC version (Pierrot & Flajolet 2023, as QDax's
//! `PBTEmitter` with `PBTSAC`): a population of SAC agents, each with its
//! own replay buffer and hyperparameters, trained every generation and
//! evolved with MAP-Elites. The archive holds agents: its elites' policies
//! are the agents' deterministic policies `tanh(mean)`, and the rest of
//! each elite's agent ([`Genome`]: actor, critics, temperature,
//! hyperparameters) is kept here, per cell.
//!
//! # What a generation does
//!
//! * ask, in batch order:
//!   1. `ga_offspring` Iso-LineDD children of two uniform archived agents
//!      (policy, critics and temperature varied together, the first
//!      parent's hyperparameters kept; never trained);
//!   2. the `agents`.
//! * tell:
//!   1. every offspring that entered the archive leaves its agent in its
//!      cell;
//!   2. the population is renewed on the agents' fitness this generation:
//!      the bottom `replace_from_best` take a copy of a random
//!      top-`best_fraction` agent, replay buffer included; the next
//!      `replace_from_archive` up take the agent of a uniform archive
//!      elite and keep their own buffer; both resample their
//!      hyperparameters;
//!   3. each agent collects `train_episodes` stochastic episodes into its
//!      buffer;
//!   4. each takes `updates_per_step` SAC updates per step collected, from
//!      fresh optimiser states and target critics ([`crate::learn::sac`]).
//!
//! In the first generation the random agents are evaluated and the first
//! `agents` of them become the population (untrained, as QDax's init).
//! The training episodes count towards the run's budget.
//!
//! # Deviations from QDax
//!
//! Against QDax 0.5's `PBTEmitter` and `PBTSAC`
//! (`qdax/core/emitters/pbt_me_emitter.py`, `qdax/baselines/sac_pbt.py`,
//! `qdax/core/neuroevolution/sac_td3_utils.py`):
//!
//! * Experience, for exact resumes with envs on a server. QDax's agents
//!   each step `env_batch_size` envs (250 in the official code) that
//!   persist across generations, `num_training_iterations` steps a
//!   generation (20 there), with `grad_updates_per_step * env_batch_size`
//!   updates after each step (`do_iteration_fn`). Here each agent runs
//!   whole episodes from seeded resets every generation, and trains after
//!   collecting them.
//! * QDax's actor has ReLU hidden layers, ours the run's tanh ones
//!   ([`crate::learn::sac`]).
//! * The renewal's two small differences (which agents the archive
//!   replaces at the copies' bound, and the copies' hyperparameters) are
//!   listed at `PbtMeEmitter::renew`.
//!
//! # Deviations from the official code
//!
//! The reference is the official CCQD code, which runs QDax 0.2.2's
//! PBT-ME. Its `src/emitters/pbt_me_emitter.py` rewrites `state_update`
//! only to replace `jax.lax.all_gather` over devices with one device's
//! arrays. So the deviations from QDax above hold against it too. Its
//! counts: 80 agents, 240 children, 250 training envs per agent and
//! 5000 // 250 = 20 steps of each per generation
//! (`src/config/algo_config.py`, `src/main.py`). It adds the training env
//! steps to the run's step count (`src/main.py`), as here.

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::algos::{registered, Algo, RunEmitter, Setup};
use crate::eval::evaluator::Envs;
use crate::learn::replay::buffer::ReplayBuffer;
use crate::learn::replay::transition::Transition;
use crate::learn::sac::stacked::AgentTraining;
use crate::learn::sac::{self, Genome, Hyper, SacNets, SacSettings, MIN_STD};
use crate::policy::stochastic::Exploration;
use crate::policy::{MlpLayout, PolicyLayout};
use crate::qd::archive::Archive;
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::variation::iso_line_dd;
mod config;

use crate::algos::config::Configs;
pub use config::PbtConfig;

/// One member of the population.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Agent {
    pub genome: Genome,
    pub buffer: ReplayBuffer,
}

/// What PBT-ME carries between generations (all of it is checkpointed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PbtMeState {
    /// The population (empty until the first generation is told).
    pub agents: Vec<Agent>,
    /// Per archive cell, the agent of its elite.
    pub genomes: Vec<Option<Genome>>,
    /// This generation's offspring as agents, between ask and tell.
    pub pending: Vec<Genome>,
}

/// PBT-ME's emitter, for MLP policies.
pub fn emitter(s: &Setup) -> Result<RunEmitter, EmitterError> {
    let layout = s.mlp(Algo::PbtMe)?;
    Ok(registered(PbtMeEmitter::new(s.config, layout, &s.device)))
}

pub struct PbtMeEmitter {
    nets: SacNets,
    pbt: PbtConfig,
    sac: SacSettings,
    iso_sigma: f32,
    line_sigma: f32,
    /// Train the agents as one stack (`sac::stacked`): off the CPU, or in
    /// tests that compare the two paths.
    stacked: bool,
}

/// `floor(n * fraction)`, as QDax's `int(...)`, robust to `f32` fractions
/// just below a whole product (0.7 is 0.69999999 as `f32`).
fn count(n: usize, fraction: f32) -> usize {
    (n as f64 * fraction as f64 + 1e-6).floor() as usize
}

impl PbtMeEmitter {
    pub fn new(config: &Configs<'_>, layout: &MlpLayout, device: &Device) -> Self {
        PbtMeEmitter {
            nets: SacNets::new(layout, &config.td3.critic_hidden, device),
            pbt: config.pbt.clone(),
            sac: SacSettings {
                batch_size: config.td3.batch_size,
                tau: config.td3.tau,
                target_entropy: -0.5 * layout.act_dim() as f32,
            },
            iso_sigma: config.me.iso_sigma,
            line_sigma: config.me.line_sigma,
            stacked: !device.is_cpu(),
        }
    }

    /// Offspring counts: (Iso-LineDD children of archived agents, agents).
    pub fn composition(&self) -> (usize, usize) {
        (self.pbt.ga_offspring, self.pbt.agents)
    }

    fn new_agent(&self, genome: Genome) -> Agent {
        let (obs, act) = (self.nets.td3.obs_dim, self.nets.td3.act_dim);
        Agent {
            genome,
            buffer: ReplayBuffer::new(self.pbt.replay_capacity, obs, act),
        }
    }

    /// The population renewed on this generation's `fitness` (one per
    /// agent), as QDax's `PBTEmitter.state_update` on one device: ranks by
    /// value, so that agents tied with a boundary value are replaced with
    /// it. Two differences: QDax's archive replacement starts at the
    /// copies' bound (`>=`), so the agents at that bound end with an
    /// archived agent on a top agent's buffer (here they stay copies); and
    /// QDax's copies of one top agent share their resampled
    /// hyperparameters (drawn from the copied agent's key), here each draws
    /// its own. (QDax's top agents come from an exchange over devices; with
    /// `agents x 0.1 >= 1` it covers the whole population, as here.)
    fn renew(
        &self,
        s: &mut PbtMeState,
        fitness: &[f64],
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let n = s.agents.len();
        // A failed episode ranks last.
        let f: Vec<f64> = fitness
            .iter()
            .map(|&v| if v.is_finite() { v } else { f64::NEG_INFINITY })
            .collect();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| f[b].total_cmp(&f[a]));
        let sorted: Vec<f64> = order.iter().map(|&i| f[i]).collect();
        let (n_best, from_best, from_archive) = (
            count(n, self.pbt.best_fraction),
            count(n, self.pbt.replace_from_best),
            count(n, self.pbt.replace_from_archive),
        );
        // QDax with no copies would compare with the best value and replace everyone.
        let lower = match from_best {
            0 => f64::NEG_INFINITY,
            k => sorted[n - k],
        };
        if from_best > 0 && n_best > 0 {
            let picks: Vec<usize> = (0..n).map(|_| order[rng.random_range(0..n_best)]).collect();
            // Copies of the agents as they were (buffers are large: only
            // the copied ones are cloned), taken before any is replaced.
            let copies: Vec<(usize, Agent)> = (0..n)
                .filter(|&i| f[i] <= lower)
                .map(|i| (i, s.agents[picks[i]].clone()))
                .collect();
            for (i, mut copy) in copies {
                copy.genome.hyper = Hyper::sample(rng);
                s.agents[i] = copy;
            }
        }
        if from_archive > 0 {
            let upper = sorted[n.saturating_sub(from_best + from_archive)];
            let cells = archive.sample_slots(rng, n);
            for (i, &cell) in cells.iter().enumerate() {
                if f[i] > lower && f[i] <= upper {
                    let mut g = s.genomes[cell]
                        .clone()
                        .ok_or(EmitterError::MissingAgent { cell })?;
                    g.hyper = Hyper::sample(rng);
                    s.agents[i].genome = g;
                }
            }
        }
        Ok(())
    }

    /// Each agent collects its episodes, then trains on its buffer: on the
    /// CPU one task each, elsewhere all as one stack (the same math).
    fn train(
        &self,
        s: &mut PbtMeState,
        envs: &mut dyn Envs,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let episodes = self.pbt.train_episodes;
        let n = s.agents.len() * episodes;
        let reset_seeds: Vec<u64> = (0..n).map(|_| rng.random()).collect();
        let noise_seeds: Vec<u64> = (0..n).map(|_| rng.random()).collect();
        let actors: Vec<&[f32]> = (0..n)
            .map(|k| s.agents[k / episodes].genome.actor.0.as_slice())
            .collect();
        let ev = envs.explore(&Exploration {
            layout: &self.nets.layout,
            actors: &actors,
            reset_seeds: &reset_seeds,
            noise_seeds: &noise_seeds,
            min_std: MIN_STD,
        })?;
        let mut own: Vec<Vec<Transition>> = vec![Vec::new(); s.agents.len()];
        for (t, &env) in ev.transitions.into_iter().zip(&ev.transition_envs) {
            own[env / episodes].push(t);
        }
        let seeds: Vec<u64> = s.agents.iter().map(|_| rng.random()).collect();
        let per_step = self.pbt.updates_per_step as f64;
        let updates: Vec<usize> = own
            .iter()
            .map(|mine| (per_step * mine.len() as f64).round() as usize)
            .collect();
        s.agents
            .par_iter_mut()
            .zip(own.par_iter())
            .try_for_each(|(agent, mine)| agent.buffer.push(mine))?;
        if self.stacked {
            let mut agents: Vec<AgentTraining<'_>> = s
                .agents
                .iter_mut()
                .zip(updates.iter().zip(&seeds))
                .map(|(a, (&steps, &seed))| AgentTraining {
                    genome: &mut a.genome,
                    buffer: &a.buffer,
                    steps,
                    seed,
                })
                .collect();
            sac::stacked::train(&self.nets, &self.sac, &mut agents)?;
        } else {
            s.agents
                .par_iter_mut()
                .zip(updates.par_iter().zip(seeds.par_iter()))
                .try_for_each(|(agent, (&updates, &seed))| {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    sac::train(
                        &self.nets,
                        &self.sac,
                        &mut agent.genome,
                        &agent.buffer,
                        updates,
                        &mut rng,
                    )
                    .map(|_| ())
                })?;
        }
        let returns = ev.fitness.iter().sum::<f64>() / ev.fitness.len().max(1) as f64;
        tracing::debug!(
            env_steps = ev.env_steps,
            mean_return = returns,
            mean_alpha = s
                .agents
                .iter()
                .map(|a| (a.genome.log_alpha as f64).exp())
                .sum::<f64>()
                / s.agents.len().max(1) as f64,
            "pbt-me agents trained"
        );
        Ok(())
    }
}

impl Emitter for PbtMeEmitter {
    type State = PbtMeState;

    fn init_state(&self, _rng: &mut ChaCha8Rng) -> PbtMeState {
        PbtMeState {
            agents: Vec::new(),
            genomes: Vec::new(),
            pending: Vec::new(),
        }
    }

    /// `n` random agents; the first `agents` of them become the population
    /// when told (again, if no policy of an earlier first batch entered).
    fn initial(
        &self,
        s: &mut PbtMeState,
        _layout: &PolicyLayout,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        s.agents.clear();
        s.pending = (0..n).map(|_| self.nets.random_genome(rng)).collect();
        Ok(s.pending.iter().map(|g| self.nets.policy(g)).collect())
    }

    fn ask(
        &self,
        s: &mut PbtMeState,
        archive: &Archive,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<Vec<f32>>, EmitterError> {
        let (n_ga, _) = self.composition();
        let mut parents = Vec::with_capacity(n_ga);
        for _ in 0..n_ga {
            let cells = archive.sample_slots(rng, 2);
            let genome = |k: usize| {
                let cell = cells[k];
                match s.genomes.get(cell) {
                    Some(Some(g)) => Ok(g),
                    _ => Err(EmitterError::MissingAgent { cell }),
                }
            };
            parents.push((genome(0)?, genome(1)?, rng.random::<u64>()));
        }
        let (iso, line) = (self.iso_sigma, self.line_sigma);
        let mut pending: Vec<Genome> = parents
            .into_par_iter()
            .map(|(x1, x2, seed)| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                x1.with_flat(&iso_line_dd(&x1.flat(), &x2.flat(), iso, line, &mut rng))
            })
            .collect();
        pending.extend(s.agents.iter().map(|a| a.genome.clone()));
        s.pending = pending;
        Ok(s.pending.iter().map(|g| self.nets.policy(g)).collect())
    }

    fn tell(
        &self,
        s: &mut PbtMeState,
        feedback: Feedback<'_>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(), EmitterError> {
        let pending = std::mem::take(&mut s.pending);
        let fitness = &feedback.evaluation.fitness;
        if pending.len() != feedback.statuses.len() || pending.len() != fitness.len() {
            return Err(EmitterError::Untold {
                got: feedback.statuses.len(),
                want: pending.len(),
            });
        }
        s.genomes.resize(feedback.archive.num_slots(), None);
        for (genome, slot) in pending.iter().zip(feedback.slots) {
            if let Some(slot) = *slot {
                s.genomes[slot] = Some(genome.clone());
            }
        }
        if s.agents.is_empty() {
            s.agents = pending
                .into_iter()
                .take(self.pbt.agents)
                .map(|g| self.new_agent(g))
                .collect();
            return Ok(());
        }
        let agents_fitness = &fitness[fitness.len() - s.agents.len()..];
        self.renew(s, agents_fitness, feedback.archive, rng)?;
        self.train(s, feedback.envs, rng)
    }
}

#[cfg(test)]
mod tests;
