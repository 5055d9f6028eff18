//! A comparison study: every (task, arm, seed) run at one preset and one
//! env-step budget, then a table of medians and quartiles. An arm is an
//! algorithm, or (for ablations) an algorithm with overrides of its own.
//!
//! ```text
//! <out>/<task>/<arm>/s<seed>/    one run directory each (resumed if unfinished)
//! <out>/results.csv              one row per run
//! <out>/summary.md               the tables (final metrics with rank-sum p-values
//!                                against CCQD; average ranks over tasks; time
//!                                to PGA-ME's final QD-score; run time)
//! <out>/comparison.png/.svg/.md  median curves with interquartile bands
//! ```

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::qd::metrics::{qd_score_auc, Metrics};
use crate::runs::config::{self, Algo, RunConfig};
use crate::runs::run::{self, EnvSource};
use crate::runs::rundir::RunDir;

pub mod table;

pub use table::summary_table;

/// One arm of a study: an algorithm, with overrides of its own on top of
/// the study's (none for an algorithm's plain arm).
#[derive(Clone, Debug, PartialEq)]
pub struct Arm {
    /// Its name in the tables and in its run directories' paths: the
    /// algorithm's own name for a plain arm.
    pub name: String,
    pub algo: Algo,
    /// The overrides as written (`key=value`), and parsed.
    pub sets: Vec<String>,
    pub overrides: Vec<toml::Table>,
    /// The tasks it runs on (`None`: every task of the study).
    pub tasks: Option<Vec<String>>,
}

impl Arm {
    /// An algorithm as it is.
    pub fn plain(algo: Algo) -> Arm {
        Arm {
            name: algo.name().to_string(),
            algo,
            sets: Vec::new(),
            overrides: Vec::new(),
            tasks: None,
        }
    }

    /// `NAME=ALGO KEY=VALUE ...` (whitespace-separated; a value holds no
    /// spaces: `[64,64]`), e.g. `ccqd-paired=ccqd ccqd.pevfa_steps_only_when_paired=true`.
    pub fn parse(text: &str) -> Result<Arm, String> {
        let mut words = text.split_whitespace();
        let head = words.next().unwrap_or("");
        let usage = || {
            format!("--arm {text:?}: expected NAME=ALGO KEY=VALUE ..., e.g. 'ccqd-paired=ccqd ccqd.pevfa_steps_only_when_paired=true'")
        };
        let (name, algo) = head.split_once('=').ok_or_else(usage)?;
        let ok_name = !name.is_empty()
            && name
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
        if !ok_name {
            return Err(format!(
                "--arm {text:?}: the name {name:?} must be lower-case letters, digits, '-' or '_' (it names run directories)"
            ));
        }
        let algo = parse_algo(algo)?;
        if parse_algo(name).is_ok() {
            return Err(format!(
                "--arm {text:?}: {name:?} is an algorithm's own arm; name the variant otherwise"
            ));
        }
        let sets: Vec<String> = words.map(String::from).collect();
        if sets.is_empty() {
            return Err(format!(
                "--arm {text:?}: a variant needs at least one KEY=VALUE override (without one it is {}'s own arm: list it in --algos)",
                algo.name()
            ));
        }
        let mut overrides = Vec::with_capacity(sets.len());
        for set in &sets {
            let key = set.split_once('=').map_or("", |(k, _)| k.trim());
            if ["task", "algo", "seed", "budget", "label"].contains(&key) {
                return Err(format!(
                    "--arm {text:?}: {key} is the study's to set, not an arm's"
                ));
            }
            overrides
                .push(config::parse_override(set).map_err(|e| format!("--arm {text:?}: {e}"))?);
        }
        Ok(Arm {
            name: name.to_string(),
            algo,
            sets,
            overrides,
            tasks: None,
        })
    }

    fn runs_on(&self, task: &str) -> bool {
        self.tasks
            .as_ref()
            .is_none_or(|t| t.iter().any(|t| t == task))
    }

    /// Is this the algorithm's own arm (not a variant)?
    fn is_plain(&self) -> bool {
        self.name == self.algo.name()
    }
}

/// An algorithm by its name on the command line.
pub fn parse_algo(name: &str) -> Result<Algo, String> {
    toml::Value::String(name.to_string())
        .try_into::<Algo>()
        .map_err(|_| {
            let all: Vec<&str> = Algo::ALL.iter().map(|a| a.name()).collect();
            format!("unknown algorithm {name:?} (allowed: {})", all.join(", "))
        })
}

/// What to run.
#[derive(Clone, Debug)]
pub struct StudySpec {
    pub tasks: Vec<String>,
    /// Every algorithm's plain arm first, then any variants.
    pub arms: Vec<Arm>,
    pub seeds: Vec<u64>,
    pub preset: String,
    pub budget: u64,
    /// `--set` overrides applied to every run.
    pub overrides: Vec<toml::Table>,
    pub out: PathBuf,
    /// Runs at once.
    pub jobs: usize,
}

/// The final numbers of one run.
#[derive(Clone, Debug, PartialEq)]
pub struct RunResult {
    pub task: String,
    /// The arm's name.
    pub arm: String,
    pub algo: Algo,
    pub seed: u64,
    /// Its last generation's row.
    pub last: Metrics,
    pub qd_score_auc: f64,
    /// (env steps, wall seconds, QD-score) after each generation.
    pub curve: Vec<(u64, f64, f64)>,
}

impl StudySpec {
    /// The resolved config of one run: the study's overrides, then the arm's.
    pub fn config(
        &self,
        task: &str,
        arm: &Arm,
        seed: u64,
    ) -> Result<RunConfig, config::ConfigError> {
        let mut overrides = self.overrides.clone();
        overrides.extend(arm.overrides.iter().cloned());
        let mut t = toml::Table::new();
        t.insert("task".into(), toml::Value::String(task.into()));
        t.insert("algo".into(), toml::Value::String(arm.algo.name().into()));
        t.insert("seed".into(), toml::Value::Integer(seed as i64));
        t.insert("budget".into(), toml::Value::Integer(self.budget as i64));
        if !arm.is_plain() {
            t.insert("label".into(), toml::Value::String(arm.name.clone()));
        }
        overrides.push(t);
        config::resolve(&self.preset, None, &overrides)
    }

    pub fn run_dir(&self, task: &str, arm: &str, seed: u64) -> PathBuf {
        self.out.join(task).join(arm).join(format!("s{seed}"))
    }

    /// The arm named `name`, if the study has it.
    fn arm(&self, name: &str) -> Option<&Arm> {
        self.arms.iter().find(|a| a.name == name)
    }

    /// Checks the arms before anything runs: unique names, tasks of the
    /// study, and every run's config resolves (an override's typo or bad
    /// value is found now, not when that arm's first run starts). What
    /// needs the task's spec (`ccqd.split` against an MLP or a conv policy)
    /// is checked when each run connects, before its first generation.
    pub fn validate(&self) -> Result<(), String> {
        for (k, a) in self.arms.iter().enumerate() {
            if self.arms[..k].iter().any(|b| b.name == a.name) {
                return Err(format!("the arm {:?} is given twice", a.name));
            }
            for t in a.tasks.iter().flatten() {
                if !self.tasks.contains(t) {
                    return Err(format!(
                        "the arm {:?} is to run on {t:?}, which is not one of --tasks {:?}",
                        a.name, self.tasks
                    ));
                }
            }
            if let Some(&seed) = self.seeds.first() {
                for t in self.tasks.iter().filter(|t| a.runs_on(t)) {
                    self.config(t, a, seed)
                        .map_err(|e| format!("the arm {:?} on {t}: {e}", a.name))?;
                }
            }
        }
        Ok(())
    }
}

/// Runs (or resumes, or reuses when finished) one run of the study.
fn run_one(
    spec: &StudySpec,
    source: &EnvSource,
    task: &str,
    arm: &Arm,
    seed: u64,
) -> anyhow::Result<RunResult> {
    let config = spec.config(task, arm, seed)?;
    let path = spec.run_dir(task, &arm.name, seed);
    let (dir, resume, config) = if path.join("config.toml").exists() {
        let (dir, existing) = RunDir::open(&path)?;
        // A run records the task's episode length when the config leaves it
        // to the task; such a study config matches the recorded one.
        let unrecorded = RunConfig {
            episode_len: config.episode_len,
            ..existing.clone()
        };
        let changes = match config.episode_len {
            None => unrecorded.differences(&config),
            Some(_) => existing.differences(&config),
        };
        anyhow::ensure!(
            changes.is_empty(),
            "{} holds a run with another config ({}, that run -> this study); remove it or \
             choose another --out",
            path.display(),
            changes
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
                .join("; ")
        );
        (dir, true, existing)
    } else {
        (RunDir::create(&path, &config, false)?, false, config)
    };
    // A finished run is its config and metrics: reused without its
    // checkpoint or archive (so runs copied in from other hosts count).
    let finished = |rows: &[Metrics]| {
        rows.last()
            .is_some_and(|m| config.stop().reached(m.env_steps, m.generation))
    };
    let mut rows = dir.read_metrics()?;
    if !finished(&rows) {
        tracing::info!(task, arm = arm.name, seed, "study run");
        run::run(&dir, &config, source, resume, None)?;
        rows = dir.read_metrics()?;
        anyhow::ensure!(
            finished(&rows),
            "{}: the run ended before its budget",
            path.display()
        );
    }
    let last = rows.last().expect("a finished run has rows");
    Ok(RunResult {
        task: task.to_string(),
        arm: arm.name.clone(),
        algo: arm.algo,
        seed,
        last: last.clone(),
        qd_score_auc: qd_score_auc(&rows, config.budget),
        curve: rows
            .iter()
            .map(|m| (m.env_steps, m.wall_s, m.qd_score))
            .collect(),
    })
}

/// Runs every run of the study against `source`, `spec.jobs` at a time
/// (each run spreads over every core, so more than one at once helps only
/// where cores are to spare), and writes `results.csv` and `summary.md`
/// after each run (in task, arm, seed order) and the curves at the end.
pub fn run_study(spec: &StudySpec, source: &EnvSource) -> anyhow::Result<Vec<RunResult>> {
    spec.validate().map_err(anyhow::Error::msg)?;
    let jobs: Vec<(String, &Arm, u64)> = spec
        .tasks
        .iter()
        .flat_map(|t| {
            spec.arms
                .iter()
                .filter(move |a| a.runs_on(t))
                .flat_map(move |a| spec.seeds.iter().map(move |&s| (t.clone(), a, s)))
        })
        .collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done: std::sync::Mutex<Vec<(usize, RunResult)>> = std::sync::Mutex::new(Vec::new());
    let failed: std::sync::Mutex<Option<anyhow::Error>> = std::sync::Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..spec.jobs.clamp(1, jobs.len().max(1)) {
            scope.spawn(|| loop {
                if failed.lock().unwrap().is_some() {
                    return;
                }
                let k = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let Some((task, arm, seed)) = jobs.get(k) else {
                    return;
                };
                match run_one(spec, source, task, arm, *seed) {
                    Ok(r) => {
                        let mut d = done.lock().unwrap();
                        d.push((k, r));
                        d.sort_by_key(|(k, _)| *k);
                        let results: Vec<RunResult> = d.iter().map(|(_, r)| r.clone()).collect();
                        if let Err(e) = write_outputs(&spec.out, spec, &results) {
                            *failed.lock().unwrap() = Some(e);
                        }
                    }
                    Err(e) => {
                        *failed.lock().unwrap() = Some(e);
                    }
                }
            });
        }
    });
    if let Some(e) = failed.into_inner().unwrap() {
        return Err(e);
    }
    let results: Vec<RunResult> = done
        .into_inner()
        .unwrap()
        .into_iter()
        .map(|(_, r)| r)
        .collect();
    // QD-score (and coverage, max fitness) against env steps, per task and arm.
    let records = results
        .iter()
        .map(|r| {
            crate::runs::report::RunHistory::load(&spec.run_dir(&r.task, &r.arm, r.seed))
                .map(|h| h.named(&r.arm))
        })
        .collect::<Result<Vec<_>, _>>()?;
    crate::runs::report::write_comparison(&records, &spec.out)?;
    Ok(results)
}

fn write_outputs(out: &Path, spec: &StudySpec, results: &[RunResult]) -> anyhow::Result<()> {
    let mut csv = String::from(
        "task,arm,seed,env_steps,generations,wall_s,qd_score,qd_score_auc,coverage,max_fitness,algo\n",
    );
    for r in results {
        writeln!(
            csv,
            "{},{},{},{},{},{:.1},{},{},{},{},{}",
            r.task,
            r.arm,
            r.seed,
            r.last.env_steps,
            r.last.generation,
            r.last.wall_s,
            r.last.qd_score,
            r.qd_score_auc,
            r.last.coverage,
            r.last.max_fitness,
            r.algo.name()
        )?;
    }
    std::fs::write(out.join("results.csv"), csv)?;
    std::fs::write(out.join("summary.md"), summary_table(spec, results))?;
    Ok(())
}

#[cfg(test)]
mod tests;
