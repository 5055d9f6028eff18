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
pub use crate::runs::stats::{quantile, rank_sum_p};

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

/// The Markdown table: per task and arm, median [q1, q3] over seeds.
pub fn summary_table(spec: &StudySpec, results: &[RunResult]) -> String {
    let mut s = format!(
        "Preset `{}`, budget {} env steps per run, seeds {:?}. Median [first quartile, third quartile] over seeds (quartiles interpolated between runs); QD-score AUC up to the budget; wall s: median.\n\n",
        spec.preset, spec.budget, spec.seeds
    );
    let variants: Vec<&Arm> = spec.arms.iter().filter(|a| !a.is_plain()).collect();
    if !variants.is_empty() {
        s.push_str("Variants (an algorithm with overrides of its own):\n\n");
        for a in &variants {
            let on = match &a.tasks {
                Some(t) => format!(" (on {})", t.join(", ")),
                None => String::new(),
            };
            writeln!(
                s,
                "- `{}`: {} with `{}`{on}",
                a.name,
                a.algo.name(),
                a.sets.join("`, `")
            )
            .unwrap();
        }
        s.push('\n');
    }
    let vs_ccqd = spec.arm("ccqd").is_some();
    s.push_str(
        "| task | algorithm | runs | QD-score | QD-score AUC | coverage % | max fitness | wall s |",
    );
    s.push_str(if vs_ccqd {
        " p vs CCQD: AUC | p vs CCQD: QD-score |\n"
    } else {
        "\n"
    });
    s.push_str("|---|---|---|---|---|---|---|---|");
    s.push_str(if vs_ccqd { "---|---|\n" } else { "\n" });
    // Median [first quartile, third quartile], each value written by `show`.
    let cell = |v: &[f64], show: fn(f64) -> String| {
        format!(
            "{} [{}, {}]",
            show(quantile(v, 0.5)),
            show(quantile(v, 0.25)),
            show(quantile(v, 0.75))
        )
    };
    for task in &spec.tasks {
        for arm in &spec.arms {
            let rs = runs_of(results, task, &arm.name);
            if rs.is_empty() {
                continue;
            }
            let col = |f: fn(&RunResult) -> f64| values_of(results, task, &arm.name, f);
            write!(
                s,
                "| {task} | {} | {} | {} | {} | {} | {} | {:.0} |",
                arm.name,
                rs.len(),
                cell(&col(|r| r.last.qd_score), |v| format!("{v:.0}")),
                cell(&col(|r| r.qd_score_auc), |v| format!("{v:.3e}")),
                cell(&col(|r| r.last.coverage), |v| format!("{v:.1}")),
                cell(&col(|r| r.last.max_fitness), |v| format!("{v:.1}")),
                quantile(&col(|r| r.last.wall_s), 0.5),
            )
            .unwrap();
            if vs_ccqd {
                for (_, f) in &METRICS[..2] {
                    let p = (arm.name != "ccqd")
                        .then(|| {
                            rank_sum_p(
                                &values_of(results, task, &arm.name, *f),
                                &values_of(results, task, "ccqd", *f),
                            )
                        })
                        .flatten();
                    match p {
                        Some(p) => write!(s, " {p:.3} |").unwrap(),
                        None => s.push_str(" - |"),
                    }
                }
            }
            s.push('\n');
        }
    }
    if vs_ccqd {
        s.push_str("\np: two-sided exact Wilcoxon rank-sum tests against CCQD's runs on the same task, of QD-score AUC (as the paper's Table 1) and of final QD-score (its Table 4). The smallest possible p, every run of one side above every run of the other, is 2 / C(2n, n) with n seeds a side: 0.1 with 3, 0.0079 with 5.\n");
    }
    if spec.arms.iter().filter(|a| a.is_plain()).count() > 1 {
        let ranks = AverageRanks::of(spec, results);
        s.push_str(&ranks.table());
        if !variants.is_empty() {
            s.push_str(
                "\nThe ranks are over the algorithms' plain arms; the variants are left out.\n",
            );
        }
        // The paper's grids of tasks by algorithms (with one task, the
        // rows above say it all).
        if vs_ccqd && spec.tasks.len() > 1 {
            for (metric, table, shown) in PAPER_TABLES {
                s.push_str(&paper_layout(spec, results, &ranks, metric, table, shown));
            }
        }
    }
    if spec.arm("pga-me").is_some() && spec.arms.len() > 1 {
        s.push_str(&time_to_target(spec, results));
    }
    s.push_str(&run_time(spec, results));
    s
}

/// What the study cost: each arm's wall seconds summed over its runs
/// (every sitting of a resumed run counted), and the whole study's, so
/// that a study's length can be read off its summary when sizing another.
fn run_time(spec: &StudySpec, results: &[RunResult]) -> String {
    let mut s = String::from(
        "\nRun time: wall s summed over each algorithm's runs, all tasks (run one at a time, as with the default `--jobs 1`, the study takes the total):\n\n| algorithm | runs | wall s |\n|---|---|---|\n",
    );
    for arm in &spec.arms {
        let wall: Vec<f64> = results
            .iter()
            .filter(|r| r.arm == arm.name)
            .map(|r| r.last.wall_s)
            .collect();
        if !wall.is_empty() {
            let total: f64 = wall.iter().sum();
            writeln!(s, "| {} | {} | {total:.0} |", arm.name, wall.len()).unwrap();
        }
    }
    let total: f64 = results.iter().map(|r| r.last.wall_s).sum();
    writeln!(s, "| all | {} | {total:.0} |", results.len()).unwrap();
    s
}

/// The runs of one arm on one task.
fn runs_of<'a>(results: &'a [RunResult], task: &str, arm: &str) -> Vec<&'a RunResult> {
    results
        .iter()
        .filter(|r| r.task == task && r.arm == arm)
        .collect()
}

/// One metric of each of one arm's runs on one task.
fn values_of(results: &[RunResult], task: &str, arm: &str, f: fn(&RunResult) -> f64) -> Vec<f64> {
    runs_of(results, task, arm).into_iter().map(f).collect()
}

/// The final QD-scores of one arm on one task.
fn finals(results: &[RunResult], task: &str, arm: &str) -> Vec<f64> {
    values_of(results, task, arm, |r| r.last.qd_score)
}

/// Ranks of `values` (1 = largest), ties sharing the mean of their ranks.
/// A NaN ranks last.
fn ranks_descending(values: &[f64]) -> Vec<f64> {
    let values: Vec<f64> = values
        .iter()
        .map(|&v| if v.is_nan() { f64::NEG_INFINITY } else { v })
        .collect();
    values
        .iter()
        .map(|&v| {
            let above = values.iter().filter(|&&w| w > v).count() as f64;
            let tied = values.iter().filter(|&&w| w == v).count() as f64;
            above + (tied + 1.0) / 2.0
        })
        .collect()
}

/// A compared metric: its name in the tables and its value in a run.
type Metric = (&'static str, fn(&RunResult) -> f64);

/// The metrics the paper ranks, in its order.
const METRICS: [Metric; 4] = [
    ("QD-score AUC", |r| r.qd_score_auc),
    ("QD-score", |r| r.last.qd_score),
    ("coverage", |r| r.last.coverage),
    ("max fitness", |r| r.last.max_fitness),
];

/// One of the paper's tables of one metric: (the metric's index in
/// [`METRICS`], the table's name, how its values are written).
type PaperTable = (usize, &'static str, fn(f64) -> String);

const PAPER_TABLES: [PaperTable; 3] = [
    (0, "Table 1", |v| format!("{v:.3e}")),
    (1, "Table 4", |v| format!("{v:.0}")),
    (3, "Table 9", |v| format!("{v:.1}")),
];

/// The paper's average ranks: per task the algorithms (their plain arms)
/// ranked by their median of each metric (1 = best), averaged over the tasks.
struct AverageRanks<'a> {
    plain: Vec<&'a Arm>,
    /// Per plain arm and metric (as [`METRICS`]); `None` with no task ranked.
    ranks: Vec<[Option<f64>; 4]>,
    /// Tasks ranked: those where every algorithm has all its seeds.
    tasks: usize,
    /// The other tasks (a summary is written after every run).
    partial: Vec<&'a str>,
}

impl<'a> AverageRanks<'a> {
    fn of(spec: &'a StudySpec, results: &[RunResult]) -> Self {
        let plain: Vec<&Arm> = spec.arms.iter().filter(|a| a.is_plain()).collect();
        // A rank over a part of the runs, or over a part of the algorithms,
        // is not comparable with the other tasks'.
        let (complete, partial): (Vec<&String>, Vec<&String>) =
            spec.tasks.iter().partition(|task| {
                plain
                    .iter()
                    .all(|a| runs_of(results, task, &a.name).len() == spec.seeds.len())
            });
        let mut sums = vec![[0.0; 4]; plain.len()];
        for task in &complete {
            for (m, (_, f)) in METRICS.iter().enumerate() {
                let medians: Vec<f64> = plain
                    .iter()
                    .map(|a| median_of(results, task, &a.name, *f))
                    .collect();
                for (a, rank) in ranks_descending(&medians).into_iter().enumerate() {
                    sums[a][m] += rank;
                }
            }
        }
        let n = complete.len();
        AverageRanks {
            ranks: sums
                .iter()
                .map(|s| s.map(|sum| (n > 0).then(|| sum / n as f64)))
                .collect(),
            plain,
            tasks: n,
            partial: partial.into_iter().map(|t| t.as_str()).collect(),
        }
    }

    /// " (not ranked until ...: TASKS)" when some tasks are not ranked yet.
    fn unranked(&self) -> String {
        match self.partial.is_empty() {
            true => String::new(),
            false => format!(
                " (not ranked until every algorithm has all its runs there: {})",
                self.partial.join(", ")
            ),
        }
    }

    fn table(&self) -> String {
        if self.tasks == 0 {
            return format!(
                "\nAverage rank over tasks of each algorithm's median: no task yet{}.\n",
                self.unranked()
            );
        }
        let mut s = format!(
            "\nAverage rank over tasks of each algorithm's median (1 = best){}:\n\n| algorithm | tasks |",
            self.unranked()
        );
        for (name, _) in &METRICS {
            write!(s, " {name} |").unwrap();
        }
        s.push_str("\n|---|---|---|---|---|---|\n");
        for (arm, ranks) in self.plain.iter().zip(&self.ranks) {
            write!(s, "| {} | {} |", arm.name, self.tasks).unwrap();
            for r in ranks.iter().flatten() {
                write!(s, " {r:.2} |").unwrap();
            }
            s.push('\n');
        }
        s
    }
}

/// The median of one metric over one arm's runs on one task.
fn median_of(results: &[RunResult], task: &str, arm: &str, f: fn(&RunResult) -> f64) -> f64 {
    quantile(&values_of(results, task, arm, f), 0.5)
}

/// Which side of `b` the runs `a` lie on, by the Mann-Whitney count of
/// pairs (1: above, -1: below, 0: neither): the direction the rank-sum
/// test's p is about, which the medians alone can miss.
fn side_of(a: &[f64], b: &[f64]) -> i32 {
    let u: i64 = a
        .iter()
        .flat_map(|x| b.iter().map(move |y| (x > y) as i64 - (x < y) as i64))
        .sum();
    u.signum() as i32
}

/// One metric in the layout of the paper's `table` (1: QD-score AUC, 4:
/// final QD-score, 9: max fitness): a row per task and a column per algorithm, each cell the median over seeds with
/// the rank-sum verdict against CCQD at the 0.05 level (`+` above, `-`
/// below, `≈` neither), then each algorithm's count of verdicts and its
/// average rank.
fn paper_layout(
    spec: &StudySpec,
    results: &[RunResult],
    ranks: &AverageRanks,
    metric: usize,
    table: &str,
    shown: fn(f64) -> String,
) -> String {
    let (name, f) = METRICS[metric];
    let mut s = format!(
        "\n{name} in the layout of the paper's {table}: medians over seeds; +, - and ≈: above, below or level with CCQD (two-sided rank-sum test, p < 0.05); average ranks{}:\n\n| task |",
        match ranks.partial.is_empty() {
            true => " over every task".to_string(),
            false => ranks.unranked(),
        }
    );
    for arm in &ranks.plain {
        write!(s, " {} |", arm.name).unwrap();
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(ranks.plain.len()));
    s.push('\n');
    let mut counts = vec![[0usize; 3]; ranks.plain.len()];
    for task in &spec.tasks {
        let ccqd = values_of(results, task, "ccqd", f);
        if ccqd.is_empty() {
            continue;
        }
        write!(s, "| {task} |").unwrap();
        for (a, arm) in ranks.plain.iter().enumerate() {
            let mine = values_of(results, task, &arm.name, f);
            if mine.is_empty() {
                s.push_str(" |");
                continue;
            }
            let verdict = match rank_sum_p(&mine, &ccqd) {
                _ if arm.name == "ccqd" => None,
                Some(p) if p < 0.05 && side_of(&mine, &ccqd) > 0 => Some(0),
                Some(p) if p < 0.05 => Some(1),
                Some(_) => Some(2),
                None => None,
            };
            if let Some(v) = verdict {
                counts[a][v] += 1;
            }
            let mark = verdict.map_or("", |v| [" +", " -", " ≈"][v]);
            write!(s, " {}{mark} |", shown(quantile(&mine, 0.5))).unwrap();
        }
        s.push('\n');
    }
    s.push_str("| +/-/≈ |");
    for (arm, c) in ranks.plain.iter().zip(&counts) {
        match arm.name.as_str() {
            "ccqd" => s.push_str(" / |"),
            _ => write!(s, " {}/{}/{} |", c[0], c[1], c[2]).unwrap(),
        }
    }
    s.push_str("\n| average rank |");
    for r in &ranks.ranks {
        match r[metric] {
            Some(r) => write!(s, " {r:.2} |").unwrap(),
            None => s.push_str(" - |"),
        }
    }
    s.push('\n');
    s
}

/// For each task: the env steps and wall seconds by which half of each
/// arm's runs have reached PGA-ME's median final QD-score (the median over
/// all its runs, a run that never reaches it counting as never, so that
/// the runs that miss cannot be left out to flatter an arm), and those env
/// steps as a fraction of PGA-ME's own.
fn time_to_target(spec: &StudySpec, results: &[RunResult]) -> String {
    let mut s = String::from(
        "\nTime to reach PGA-ME's median final QD-score: the env steps and wall s by which half of the runs have reached it (-: fewer than half ever do); steps / PGA-ME's: those env steps over PGA-ME's own:\n\n| task | target QD-score | algorithm | runs reaching it | env steps | steps / PGA-ME's | wall s |\n|---|---|---|---|---|---|---|\n",
    );
    for task in &spec.tasks {
        let pga = finals(results, task, "pga-me");
        if pga.is_empty() {
            continue;
        }
        let target = quantile(&pga, 0.5);
        // Per run: (env steps, wall s) at its first generation on target, or infinite.
        let times = |arm: &str| -> Vec<(f64, f64)> {
            runs_of(results, task, arm)
                .iter()
                .map(|r| {
                    r.curve
                        .iter()
                        .find(|c| c.2 >= target)
                        .map_or((f64::INFINITY, f64::INFINITY), |c| (c.0 as f64, c.1))
                })
                .collect()
        };
        // The value by which half of the runs are there: the median of an
        // odd count, the lower middle one of an even count.
        let half = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len().div_ceil(2) - 1]
        };
        let medians = |t: &[(f64, f64)]| {
            let (steps, wall): (Vec<f64>, Vec<f64>) = t.iter().copied().unzip();
            (half(steps), half(wall))
        };
        let (pga_steps, _) = medians(&times("pga-me"));
        for arm in &spec.arms {
            let t = times(&arm.name);
            if t.is_empty() {
                continue;
            }
            let reached = t.iter().filter(|t| t.0.is_finite()).count();
            let (steps, wall) = medians(&t);
            let shown = |v: f64, text: String| if v.is_finite() { text } else { "-".into() };
            writeln!(
                s,
                "| {task} | {target:.0} | {} | {reached}/{} | {} | {} | {} |",
                arm.name,
                t.len(),
                shown(steps, format!("{steps:.0}")),
                shown(steps / pga_steps, format!("{:.2}", steps / pga_steps)),
                shown(wall, format!("{wall:.0}")),
            )
            .unwrap();
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn study_of(arms: Vec<Arm>) -> StudySpec {
        StudySpec {
            tasks: vec!["hopper_uni".into()],
            arms,
            seeds: vec![1, 2],
            preset: "cpu".into(),
            budget: 1000,
            overrides: vec![],
            out: PathBuf::new(),
            jobs: 1,
        }
    }

    fn result(arm: &str, algo: Algo, seed: u64, qd: f64) -> RunResult {
        RunResult {
            task: "hopper_uni".into(),
            arm: arm.into(),
            algo,
            seed,
            last: Metrics {
                generation: 3,
                env_steps: 1000,
                wall_s: 1.0,
                qd_score: qd,
                coverage: 10.0,
                max_fitness: 5.0,
                mean_fitness: 2.0,
                archive_size: 7,
            },
            qd_score_auc: 1.0,
            curve: vec![(500, 0.5, qd / 2.0), (1000, 1.0, qd)],
        }
    }

    #[test]
    fn table_has_one_row_per_task_and_algorithm() {
        let spec = study_of(vec![Arm::plain(Algo::Me), Arm::plain(Algo::PgaMe)]);
        let r = |algo: Algo, seed, qd| result(algo.name(), algo, seed, qd);
        let mut runs = vec![
            r(Algo::Me, 1, 10.0),
            r(Algo::Me, 2, 20.0),
            r(Algo::PgaMe, 1, 30.0),
        ];
        let t = summary_table(&spec, &runs);
        assert!(t.contains("| hopper_uni | me | 2 | 15 [12, 18] |"), "{t}");
        assert!(
            t.contains("| hopper_uni | pga-me | 1 | 30 [30, 30] |"),
            "{t}"
        );
        // PGA-ME has one of its two runs: the task is not ranked yet.
        assert!(
            t.contains("(not ranked until every algorithm has all its runs there: hopper_uni)"),
            "{t}"
        );
        assert!(!t.contains("| me | 1 |"), "{t}");
        assert!(t.contains("median: no task yet (not ranked"), "{t}");
        runs.push(r(Algo::PgaMe, 2, 30.0));
        let t = summary_table(&spec, &runs);
        assert!(!t.contains("not ranked"), "{t}");
        // One task: ME's medians are below PGA-ME's on QD-score (15 < 30),
        // tie on the rest.
        assert!(t.contains("| me | 1 | 1.50 | 2.00 | 1.50 | 1.50 |"), "{t}");
        assert!(
            t.contains("| pga-me | 1 | 1.50 | 1.00 | 1.50 | 1.50 |"),
            "{t}"
        );
        // Time to PGA-ME's final (30): ME never, PGA-ME at its last generation.
        assert!(
            t.contains("| hopper_uni | 30 | me | 0/2 | - | - | - |"),
            "{t}"
        );
        assert!(
            t.contains("| hopper_uni | 30 | pga-me | 2/2 | 1000 | 1.00 | 1 |"),
            "{t}"
        );
        assert!(!t.contains("Variants"), "{t}");
        // Run time: one second per run (`result`), summed per arm and in all.
        assert!(
            t.ends_with("| me | 2 | 2 |\n| pga-me | 2 | 2 |\n| all | 4 | 4 |\n"),
            "{t}"
        );
        assert_eq!(
            ranks_descending(&[3.0, 1.0, 3.0, 2.0]),
            vec![1.5, 4.0, 1.5, 3.0]
        );
        assert_eq!(
            spec.config("walker2d_uni", &Arm::plain(Algo::PgaMe), 2)
                .unwrap()
                .task,
            "walker2d_uni"
        );
    }

    #[test]
    fn a_variant_arm_runs_with_its_overrides_is_compared_and_left_out_of_the_ranks() {
        let variant =
            Arm::parse("ccqd-paired=ccqd ccqd.pevfa_steps_only_when_paired=true ccqd.n_reps=4")
                .unwrap();
        assert_eq!(
            (variant.name.as_str(), variant.algo),
            ("ccqd-paired", Algo::Ccqd)
        );
        let spec = study_of(vec![
            Arm::plain(Algo::PgaMe),
            Arm::plain(Algo::Ccqd),
            variant.clone(),
        ]);
        spec.validate().unwrap();
        let c = spec.config("hopper_uni", &variant, 1).unwrap();
        assert!(c.ccqd.pevfa_steps_only_when_paired);
        assert_eq!((c.ccqd.n_reps, c.algo), (4, Algo::Ccqd));
        let plain = spec
            .config("hopper_uni", &Arm::plain(Algo::Ccqd), 1)
            .unwrap();
        assert!(!plain.ccqd.pevfa_steps_only_when_paired);
        // The variant's runs carry its name (for `ccqd report`); the plain ones none.
        assert_eq!(c.label.as_deref(), Some("ccqd-paired"));
        assert_eq!(plain.label, None);
        assert!(RunConfig {
            label: None,
            ..c.clone()
        }
        .same_run(&c));
        assert_eq!(
            spec.run_dir("hopper_uni", "ccqd-paired", 2),
            PathBuf::from("hopper_uni/ccqd-paired/s2")
        );
        let t = summary_table(
            &spec,
            &[
                result("pga-me", Algo::PgaMe, 1, 40.0),
                result("pga-me", Algo::PgaMe, 2, 40.0),
                result("ccqd", Algo::Ccqd, 1, 80.0),
                result("ccqd", Algo::Ccqd, 2, 80.0),
                result("ccqd-paired", Algo::Ccqd, 1, 100.0),
                result("ccqd-paired", Algo::Ccqd, 2, 100.0),
            ],
        );
        assert!(
            t.contains(
                "- `ccqd-paired`: ccqd with `ccqd.pevfa_steps_only_when_paired=true`, `ccqd.n_reps=4`"
            ),
            "{t}"
        );
        assert!(
            t.contains("| hopper_uni | ccqd-paired | 2 | 100 [100, 100] |"),
            "{t}"
        );
        // Ranks among PGA-ME and CCQD only, though the variant scores highest.
        assert!(t.contains("| ccqd | 1 | 1.50 | 1.00 |"), "{t}");
        assert!(!t.contains("| ccqd-paired | 1 |"), "{t}");
        // AUC ties everywhere (p = 1); CCQD's QD-scores are above PGA-ME's
        // in both runs: 2 / C(4, 2).
        assert!(t.contains("| 1.000 | 0.333 |\n"), "{t}");
        // PGA-ME's 40 is reached at 500 steps by both CCQD arms: half of PGA-ME's 1000.
        assert!(
            t.contains("| hopper_uni | 40 | ccqd | 2/2 | 500 | 0.50 | 0 |"),
            "{t}"
        );
        assert!(
            t.contains("| hopper_uni | 40 | ccqd-paired | 2/2 | 500 | 0.50 | 0 |"),
            "{t}"
        );
        // Bad arms.
        for (bad, why) in [
            ("ccqd", "NAME=ALGO"),
            ("copy=ccqd", "at least one KEY=VALUE"),
            ("ccqd=ccqd ccqd.n_reps=4", "an algorithm's own arm"),
            ("Paired=ccqd", "lower-case"),
            ("x=ccqdd", "unknown algorithm"),
            ("x=ccqd seed=3", "the study's to set"),
            ("x=ccqd ccqd.n_reps", "key=value"),
        ] {
            let e = Arm::parse(bad).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
        }
        // A typo in an override is refused before any run.
        let typo = study_of(vec![Arm::parse("x=ccqd ccqd.nreps=4").unwrap()]);
        let e = typo.validate().unwrap_err();
        assert!(
            e.contains("the arm \"x\" on hopper_uni") && e.contains("nreps"),
            "{e}"
        );
        let twice = study_of(vec![variant.clone(), variant.clone()]);
        assert!(twice.validate().unwrap_err().contains("twice"));
        let elsewhere = study_of(vec![Arm {
            tasks: Some(vec!["ant_uni".into()]),
            ..variant
        }]);
        assert!(elsewhere.validate().unwrap_err().contains("ant_uni"));
    }

    /// Time to target counts the runs that never get there: the steps are
    /// those by which half of all the runs have reached it.
    #[test]
    fn time_to_target_counts_the_runs_that_miss() {
        let spec = StudySpec {
            seeds: vec![1, 2, 3],
            ..study_of(vec![
                Arm::plain(Algo::Me),
                Arm::plain(Algo::PgaMe),
                Arm::plain(Algo::Ccqd),
            ])
        };
        let mut runs = Vec::new();
        for (algo, finals) in [
            (Algo::PgaMe, [10.0, 20.0, 30.0]),
            (Algo::Ccqd, [40.0, 40.0, 15.0]),
            (Algo::Me, [10.0, 10.0, 25.0]),
        ] {
            for (seed, qd) in (1..).zip(finals) {
                runs.push(result(algo.name(), algo, seed, qd));
            }
        }
        let t = summary_table(&spec, &runs);
        // Target 20. PGA-ME: 1000, 1000, never. CCQD: 500, 500, never.
        assert!(
            t.contains("| hopper_uni | 20 | pga-me | 2/3 | 1000 | 1.00 | 1 |"),
            "{t}"
        );
        assert!(
            t.contains("| hopper_uni | 20 | ccqd | 2/3 | 500 | 0.50 | 0 |"),
            "{t}"
        );
        // ME: one run of three gets there (at 1000), so half never do.
        assert!(
            t.contains("| hopper_uni | 20 | me | 1/3 | - | - | - |"),
            "{t}"
        );
    }

    /// The paper's layout of a metric: medians per task and algorithm,
    /// marked against CCQD, the count of marks and the average rank.
    #[test]
    fn a_metric_in_the_papers_layout_marks_each_algorithm_against_ccqd() {
        let spec = StudySpec {
            seeds: (1..=5).collect(),
            tasks: vec!["hopper_uni".into(), "walker2d_uni".into()],
            ..study_of(vec![
                Arm::plain(Algo::Me),
                Arm::plain(Algo::PgaMe),
                Arm::plain(Algo::Ccqd),
            ])
        };
        let mut runs = Vec::new();
        for (task, me_first) in [("hopper_uni", 6.0), ("walker2d_uni", 11.0)] {
            for (algo, first) in [(Algo::Me, me_first), (Algo::PgaMe, 1.0), (Algo::Ccqd, 6.0)] {
                for seed in 1..=5 {
                    let qd = 10.0 * (first + seed as f64 - 1.0);
                    runs.push(RunResult {
                        task: task.into(),
                        ..result(algo.name(), algo, seed, qd)
                    });
                }
            }
        }
        let t = summary_table(&spec, &runs);
        let table = &t[t
            .find("QD-score in the layout of the paper's Table 4")
            .expect(&t)..];
        assert!(table.contains("| task | me | pga-me | ccqd |"), "{t}");
        // PGA-ME's five runs all below CCQD's (p = 2/252): "-". ME's equal
        // CCQD's on hopper (level) and are all above them on walker2d.
        assert!(table.contains("| hopper_uni | 80 ≈ | 30 - | 80 |"), "{t}");
        assert!(
            table.contains("| walker2d_uni | 130 + | 30 - | 80 |"),
            "{t}"
        );
        assert!(table.contains("| +/-/≈ | 1/0/1 | 0/2/0 | / |"), "{t}");
        // Ranks: hopper 1.5 / 3 / 1.5, walker2d 1 / 3 / 2.
        assert!(
            table.contains("| average rank | 1.25 | 3.00 | 1.75 |"),
            "{t}"
        );
        // Every run has the same AUC: level everywhere.
        assert!(
            t.contains("| hopper_uni | 1.000e0 ≈ | 1.000e0 ≈ | 1.000e0 |"),
            "{t}"
        );
        // With one task the grids would repeat the rows: left out.
        let one = StudySpec {
            tasks: vec!["hopper_uni".into()],
            ..spec
        };
        assert!(!summary_table(&one, &runs).contains("layout of the paper"));
        // The side comes from the pairs, not the medians: equal medians,
        // yet most pairs favour the first sample.
        assert_eq!(side_of(&[1.0, 5.0, 9.0], &[0.0, 5.0, 6.0]), 1);
        assert_eq!(side_of(&[0.0, 5.0, 6.0], &[1.0, 5.0, 9.0]), -1);
        assert_eq!(side_of(&[1.0, 2.0], &[2.0, 1.0]), 0);
    }
}
