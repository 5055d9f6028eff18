//! The MAP-Elites loop, composed as QDax composes it: ask the emitter ->
//! evaluate -> add to the archive -> tell the emitter. ME and PGA-ME differ
//! only in the emitter. One generation is a pure function of the run state,
//! the seed and the generation number, so a resumed run continues exactly
//! as an uninterrupted one.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::eval::evaluator::{Envs, EvalError, Evaluate, Evaluation};
use crate::policy::stochastic::Exploration;
use crate::policy::PolicyLayout;
use crate::qd::archive::{Added, Archive, ArchiveError, Elite};
use crate::qd::emitter::{Emitter, EmitterError, Feedback};
use crate::qd::metrics::{archive_stats, Metrics};
use crate::qd::seeds::{fixed_reset_seeds, reset_seeds, seed_for};

/// Which reset states evaluations start from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResetMode {
    /// Fresh reset noise every generation: a policy's fitness is one draw
    /// of its return (the harder, more honest setting; the default).
    #[default]
    Fresh,
    /// One fixed reset state per batch position for the whole run, as QDax
    /// evaluates (one reset key): fitness is deterministic per policy and
    /// position, as in the paper's results.
    Fixed,
}

/// How offspring are evaluated.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    #[serde(default)]
    pub reset: ResetMode,
}

/// When a run is done: after `budget` env steps, or (when not 0) after
/// `max_generations` generations, whichever comes first.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stop {
    pub budget: u64,
    pub max_generations: u64,
}

impl Stop {
    pub fn reached(&self, env_steps: u64, generation: u64) -> bool {
        env_steps >= self.budget || (self.max_generations > 0 && generation >= self.max_generations)
    }
}

/// What the generation loop reads of a run's settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopConfig {
    /// The run's seed: every generation's stream derives from it.
    pub seed: u64,
    /// Random policies in the first generation.
    pub init_size: usize,
    pub reset: ResetMode,
    pub stop: Stop,
}

/// Everything the generation loop carries, and so everything a
/// checkpoint holds; `S` is the emitter's state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoopState<S> {
    pub generation: u64,
    pub env_steps: u64,
    pub wall_s: f64,
    pub layout: PolicyLayout,
    pub archive: Archive,
    pub rows: Vec<Metrics>,
    /// What the emitter learned (critics, replay buffer, ...).
    pub emitter: S,
    /// The config the state was last advanced with, as `config.toml`
    /// text, so that a resume can tell a `config.toml` edited since
    /// (absent in checkpoints written before it was recorded). Text, not
    /// a `RunConfig`: configs refuse unknown fields, and a checkpoint must
    /// still load after a version renames one.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "recorded_config"
    )]
    pub config: Option<String>,
    /// The format version of the checkpoint that holds this state (the
    /// run directory's; absent in checkpoints written before versions
    /// were recorded: 1).
    #[serde(default = "first_format")]
    pub format_version: u32,
}

fn first_format() -> u32 {
    1
}

/// [`LoopState::config`] as text; anything else reads as absent (a
/// development build of 2026-12-20 wrote it as a map), so that a
/// checkpoint loads whatever this field holds.
fn recorded_config<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Recorded {
        Text(String),
        Other(serde::de::IgnoredAny),
    }
    Ok(match Option::<Recorded>::deserialize(d)? {
        Some(Recorded::Text(t)) => Some(t),
        Some(Recorded::Other(_)) | None => None,
    })
}

/// Why a generation failed.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error(transparent)]
    Emitter(#[from] EmitterError),
    #[error("the archive refused the generation's offspring: {0}")]
    Archive(#[from] ArchiveError),
}

/// Time spent in the parts of one generation.
#[derive(Clone, Debug, Default)]
pub struct GenerationTiming {
    pub total_s: f64,
    pub inference_s: f64,
    pub step_s: f64,
    pub archive_s: f64,
    /// Emitter ask (PGA-ME: Iso-LineDD + PG variation) and tell (critic training).
    pub ask_s: f64,
    pub tell_s: f64,
}

/// The evaluator as an emitter's envs, counting the steps it spends.
struct Counted<'a> {
    evaluator: &'a mut dyn Evaluate,
    env_steps: u64,
}

impl Envs for Counted<'_> {
    fn explore(&mut self, e: &Exploration) -> Result<Evaluation, EvalError> {
        let ev = self.evaluator.explore(e)?;
        self.env_steps += ev.env_steps;
        Ok(ev)
    }

    fn rollouts(
        &mut self,
        layout: &PolicyLayout,
        params: &[&[f32]],
        reset_seeds: &[u64],
    ) -> Result<Evaluation, EvalError> {
        let ev = self
            .evaluator
            .evaluate_policies(layout, params, reset_seeds, true)?;
        self.env_steps += ev.env_steps;
        Ok(ev)
    }
}

/// The MAP-Elites loop of one run: its settings, its state and its
/// emitter. A generation asks the emitter for offspring (random policies
/// while the archive is empty), evaluates them, offers them to the
/// archive, and tells the emitter how they did. It never names an
/// algorithm: that is the emitter's.
pub struct MapElites<S> {
    pub config: LoopConfig,
    pub state: LoopState<S>,
    /// Added to every fitness in the QD-score (the task's reward offset
    /// times the episode length), so that the score is not negative.
    pub qd_offset: f64,
    emitter: Box<dyn Emitter<State = S>>,
}

impl<S> MapElites<S> {
    pub fn new(
        config: LoopConfig,
        state: LoopState<S>,
        qd_offset: f64,
        emitter: Box<dyn Emitter<State = S>>,
    ) -> Self {
        MapElites {
            config,
            state,
            qd_offset,
            emitter,
        }
    }

    /// Whether the run has spent its budget (or its generations).
    pub fn done(&self) -> bool {
        self.config
            .stop
            .reached(self.state.env_steps, self.state.generation)
    }

    /// Runs one generation; returns the metrics row, timing and the evaluation.
    pub fn step(
        &mut self,
        evaluator: &mut dyn Evaluate,
    ) -> Result<(Metrics, GenerationTiming, Evaluation), StepError> {
        let start = Instant::now();
        let g = self.state.generation;
        let mut rng = ChaCha8Rng::seed_from_u64(seed_for(self.config.seed, g));
        let layout = self.state.layout.clone();
        let offspring: Vec<Vec<f32>> = if self.state.archive.filled() == 0 {
            self.emitter.initial(
                &mut self.state.emitter,
                &layout,
                self.config.init_size,
                &mut rng,
            )?
        } else {
            self.emitter
                .ask(&mut self.state.emitter, &self.state.archive, &mut rng)?
        };
        let ask_s = start.elapsed().as_secs_f64();
        let seeds = match self.config.reset {
            ResetMode::Fresh => reset_seeds(&mut rng, offspring.len()),
            ResetMode::Fixed => fixed_reset_seeds(self.config.seed, offspring.len()),
        };
        let refs: Vec<&[f32]> = offspring.iter().map(|p| p.as_slice()).collect();
        let keep = self.emitter.needs_transitions();
        let ev = evaluator.evaluate_policies(&layout, &refs, &seeds, keep)?;
        let t_archive = Instant::now();
        let batch: Vec<Elite> = offspring
            .into_iter()
            .zip(ev.fitness.iter().zip(&ev.descriptors))
            .zip(&seeds)
            .map(|((params, (&fitness, d)), &seed)| Elite {
                params,
                fitness,
                descriptor: d.clone(),
                reset_seed: Some(seed),
            })
            .collect();
        let Added { statuses, slots } = self.state.archive.add(batch)?;
        let added = slots.iter().flatten().count();
        let archive_s = t_archive.elapsed().as_secs_f64();
        let t_tell = Instant::now();
        let mut envs = Counted {
            evaluator,
            env_steps: 0,
        };
        let feedback = Feedback {
            archive: &self.state.archive,
            evaluation: &ev,
            statuses: &statuses,
            slots: &slots,
            envs: &mut envs,
        };
        self.emitter
            .tell(&mut self.state.emitter, feedback, &mut rng)?;
        let tell_s = t_tell.elapsed().as_secs_f64();
        self.state.generation += 1;
        // The emitter's own episodes are spent from the budget too.
        self.state.env_steps += ev.env_steps + envs.env_steps;
        let stats = archive_stats(&self.state.archive, self.qd_offset);
        self.state.wall_s += start.elapsed().as_secs_f64();
        let row = Metrics::new(
            self.state.generation,
            self.state.env_steps,
            self.state.wall_s,
            stats,
        );
        self.state.rows.push(row.clone());
        tracing::debug!(generation = g, added, "generation done");
        let timing = GenerationTiming {
            total_s: start.elapsed().as_secs_f64(),
            inference_s: ev.inference_s,
            step_s: ev.step_s,
            archive_s,
            ask_s,
            tell_s,
        };
        Ok((row, timing, ev))
    }
}

/// The generation loop in process: a toy evaluator (fitness and
/// descriptors closed-form in the parameters and the reset seed) and an
/// emitter that records what `tell` is told.
#[cfg(test)]
mod loop_tests {
    use rand::Rng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::policy::stochastic::Exploration;
    use crate::policy::MlpLayout;
    use crate::qd::archive::{AddStatus, Tessellation};
    use crate::qd::variation::iso_line_dd;

    const STEPS: u64 = 7;

    /// Fitness `-|p - 0.3|^2` plus a trace of the reset seed, descriptor
    /// the first two parameters; each episode `STEPS` steps.
    struct Toy {
        transitions_asked: Vec<bool>,
    }

    impl Envs for Toy {
        fn explore(&mut self, _: &Exploration) -> Result<Evaluation, EvalError> {
            Err(EvalError::Fleet("the toy explores nothing".into()))
        }
    }

    impl Evaluate for Toy {
        fn evaluate_policies(
            &mut self,
            _layout: &PolicyLayout,
            params: &[&[f32]],
            reset_seeds: &[u64],
            keep_transitions: bool,
        ) -> Result<Evaluation, EvalError> {
            self.transitions_asked.push(keep_transitions);
            Ok(Evaluation {
                fitness: params
                    .iter()
                    .zip(reset_seeds)
                    .map(|(p, s)| {
                        let d: f64 = p.iter().map(|&v| (v as f64 - 0.3).powi(2)).sum();
                        -d + (s % 1000) as f64 * 1e-9
                    })
                    .collect(),
                descriptors: params
                    .iter()
                    .map(|p| p[..2].iter().map(|v| v.clamp(0.0, 1.0)).collect())
                    .collect(),
                env_steps: STEPS * params.len() as u64,
                ..Evaluation::default()
            })
        }
    }

    /// Iso-LineDD offspring; its state counts what each `tell` was told:
    /// (offspring, inserted).
    struct Recording {
        batch: usize,
    }

    impl Emitter for Recording {
        type State = Vec<(usize, usize)>;

        fn init_state(&self, _rng: &mut ChaCha8Rng) -> Self::State {
            Vec::new()
        }

        fn ask(
            &self,
            _state: &mut Self::State,
            archive: &Archive,
            rng: &mut ChaCha8Rng,
        ) -> Result<Vec<Vec<f32>>, EmitterError> {
            Ok((0..self.batch)
                .map(|_| {
                    let p = archive.sample(rng, 2);
                    iso_line_dd(&p[0].params, &p[1].params, 0.05, 0.1, rng)
                })
                .collect())
        }

        fn needs_transitions(&self) -> bool {
            true
        }

        fn tell(
            &self,
            state: &mut Self::State,
            feedback: Feedback<'_>,
            rng: &mut ChaCha8Rng,
        ) -> Result<(), EmitterError> {
            assert_eq!(feedback.statuses.len(), feedback.slots.len());
            let _: u64 = rng.random();
            let added = feedback
                .statuses
                .iter()
                .filter(|s| **s != AddStatus::NotAdded)
                .count();
            state.push((feedback.statuses.len(), added));
            Ok(())
        }
    }

    fn config(reset: ResetMode) -> LoopConfig {
        LoopConfig {
            seed: 11,
            init_size: 6,
            reset,
            stop: Stop {
                budget: 1_000_000,
                max_generations: 3,
            },
        }
    }

    fn new_loop(reset: ResetMode) -> MapElites<Vec<(usize, usize)>> {
        let layout = PolicyLayout::Mlp(MlpLayout::new(2, &[2], 1));
        let state = LoopState {
            generation: 0,
            env_steps: 0,
            wall_s: 0.0,
            layout,
            archive: Archive::new(Tessellation::Grid {
                cells: vec![4, 4],
                low: vec![0.0, 0.0],
                high: vec![1.0, 1.0],
            }),
            rows: Vec::new(),
            emitter: Vec::new(),
            config: None,
            format_version: 1,
        };
        MapElites::new(config(reset), state, 5.0, Box::new(Recording { batch: 4 }))
    }

    #[test]
    fn three_generations_ask_evaluate_insert_and_tell_then_stop() {
        let mut toy = Toy {
            transitions_asked: Vec::new(),
        };
        let mut me = new_loop(ResetMode::Fresh);
        let mut evaluated = Vec::new();
        while !me.done() {
            let (row, _, ev) = me.step(&mut toy).unwrap();
            assert_eq!(row.generation, me.state.generation);
            evaluated.push(ev.fitness.len());
        }
        // The first generation is init_size random policies, then batches.
        assert_eq!(evaluated, vec![6, 4, 4]);
        assert_eq!(me.state.generation, 3);
        assert_eq!(me.state.env_steps, STEPS * 14);
        assert_eq!(me.state.rows.len(), 3);
        assert_eq!(toy.transitions_asked, vec![true; 3]);
        // tell saw every offspring, and what it inserted is in the archive.
        let told: Vec<usize> = me.state.emitter.iter().map(|t| t.0).collect();
        assert_eq!(told, evaluated);
        let inserted_first = me.state.emitter[0].1;
        assert!(inserted_first >= 1 && me.state.archive.filled() >= inserted_first);
        let last = me.state.rows.last().unwrap();
        assert_eq!(last.archive_size, me.state.archive.filled());
        // The QD-score counts the offset for every filled cell.
        let sum: f64 = me
            .state
            .archive
            .elites()
            .map(|(_, e)| e.fitness + 5.0)
            .sum();
        assert!(
            (last.qd_score - sum).abs() < 1e-9,
            "{} vs {sum}",
            last.qd_score
        );
    }

    /// A generation is a pure function of the state, the seed and its
    /// number: a loop rebuilt from generation 2's state (as a resume
    /// rebuilds it from a checkpoint) makes generation 3 as the
    /// uninterrupted loop does.
    #[test]
    fn a_rebuilt_loop_continues_exactly() {
        let toy = || Toy {
            transitions_asked: Vec::new(),
        };
        let mut whole = new_loop(ResetMode::Fresh);
        let mut t = toy();
        for _ in 0..3 {
            whole.step(&mut t).unwrap();
        }
        let mut first = new_loop(ResetMode::Fresh);
        let mut t = toy();
        first.step(&mut t).unwrap();
        first.step(&mut t).unwrap();
        let mut resumed = MapElites::new(
            config(ResetMode::Fresh),
            first.state.clone(),
            5.0,
            Box::new(Recording { batch: 4 }),
        );
        resumed.step(&mut toy()).unwrap();
        assert_eq!(resumed.state.archive, whole.state.archive);
        assert_eq!(resumed.state.emitter, whole.state.emitter);
        assert_eq!(resumed.state.env_steps, whole.state.env_steps);
    }

    /// `eval.reset = "fixed"`: every generation's batch position starts
    /// from the same reset seed; fresh resets differ per generation.
    #[test]
    fn fixed_resets_repeat_and_fresh_ones_do_not() {
        struct Seeds(Vec<Vec<u64>>);
        impl Envs for Seeds {
            fn explore(&mut self, _: &Exploration) -> Result<Evaluation, EvalError> {
                unreachable!()
            }
        }
        impl Evaluate for Seeds {
            fn evaluate_policies(
                &mut self,
                l: &PolicyLayout,
                p: &[&[f32]],
                seeds: &[u64],
                k: bool,
            ) -> Result<Evaluation, EvalError> {
                self.0.push(seeds.to_vec());
                Toy {
                    transitions_asked: Vec::new(),
                }
                .evaluate_policies(l, p, seeds, k)
            }
        }
        for (mode, same) in [(ResetMode::Fixed, true), (ResetMode::Fresh, false)] {
            let mut seen = Seeds(Vec::new());
            let mut me = new_loop(mode);
            for _ in 0..3 {
                me.step(&mut seen).unwrap();
            }
            assert_eq!(seen.0[1] == seen.0[2], same, "{mode:?}");
            if same {
                assert_eq!(seen.0[1], fixed_reset_seeds(11, 4));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use serde::{Deserialize, Serialize};
    use std::collections::BTreeMap;

    #[derive(Debug, Deserialize)]
    struct Reader {
        #[serde(default, deserialize_with = "super::recorded_config")]
        config: Option<String>,
    }

    #[derive(Serialize)]
    struct Writer<T> {
        config: T,
    }

    #[derive(Serialize)]
    struct Empty {}

    fn read<T: Serialize>(v: &T) -> Option<String> {
        let bytes = rmp_serde::to_vec_named(v).unwrap();
        rmp_serde::from_slice::<Reader>(&bytes).unwrap().config
    }

    /// A checkpoint loads whatever its recorded config holds: text is
    /// kept; a map (an earlier build's), nothing or an absent key read as absent.
    #[test]
    fn a_recorded_config_reads_as_text_or_as_absent() {
        let text = "task = \"hopper_uni\"\n".to_string();
        assert_eq!(read(&Writer { config: &text }), Some(text.clone()));
        let map: BTreeMap<&str, u32> = [("seed", 1)].into();
        assert_eq!(read(&Writer { config: map }), None);
        assert_eq!(read(&Writer::<Option<String>> { config: None }), None);
        assert_eq!(read(&Empty {}), None);
    }
}
