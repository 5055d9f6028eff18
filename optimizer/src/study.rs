//! A comparison study: every (task, algorithm, seed) run at one preset and
//! one env-step budget, then a table of medians and quartiles.
//!
//! ```text
//! <out>/<task>/<algo>/s<seed>/   one run directory each (resumed if unfinished)
//! <out>/results.csv              one row per run
//! <out>/summary.md               the tables (final metrics with rank-sum p-values
//!                                against CCQD; average ranks over tasks; time
//!                                to PGA-ME's final QD-score)
//! <out>/comparison.png/.svg/.md  median curves with interquartile bands
//! ```

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::config::{self, Algo, RunConfig};
use crate::metrics::qd_score_auc;
use crate::run::{self, EnvSource};
use crate::rundir::RunDir;
pub use crate::stats::{quantile, rank_sum_p};

/// What to run.
#[derive(Clone, Debug)]
pub struct StudySpec {
    pub tasks: Vec<String>,
    pub algos: Vec<Algo>,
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
    pub algo: Algo,
    pub seed: u64,
    pub env_steps: u64,
    pub generations: u64,
    pub wall_s: f64,
    pub qd_score: f64,
    pub qd_score_auc: f64,
    pub coverage: f64,
    pub max_fitness: f64,
    /// (env steps, wall seconds, QD-score) after each generation.
    pub curve: Vec<(u64, f64, f64)>,
}

pub fn algo_name(a: Algo) -> &'static str {
    match a {
        Algo::Me => "me",
        Algo::PgaMe => "pga-me",
        Algo::Ccqd => "ccqd",
        Algo::QdPg => "qd-pg",
        Algo::OmgMega => "omg-mega",
        Algo::PbtMe => "pbt-me",
    }
}

impl StudySpec {
    /// The resolved config of one run.
    pub fn config(
        &self,
        task: &str,
        algo: Algo,
        seed: u64,
    ) -> Result<RunConfig, config::ConfigError> {
        let mut overrides = self.overrides.clone();
        let mut t = toml::Table::new();
        t.insert("task".into(), toml::Value::String(task.into()));
        t.insert("algo".into(), toml::Value::String(algo_name(algo).into()));
        t.insert("seed".into(), toml::Value::Integer(seed as i64));
        t.insert("budget".into(), toml::Value::Integer(self.budget as i64));
        overrides.push(t);
        config::resolve(&self.preset, None, &overrides)
    }

    pub fn run_dir(&self, task: &str, algo: Algo, seed: u64) -> PathBuf {
        self.out
            .join(task)
            .join(algo_name(algo))
            .join(format!("s{seed}"))
    }
}

/// Runs (or resumes, or reuses when finished) one run of the study.
fn run_one(
    spec: &StudySpec,
    source: &EnvSource,
    task: &str,
    algo: Algo,
    seed: u64,
) -> anyhow::Result<RunResult> {
    let config = spec.config(task, algo, seed)?;
    let path = spec.run_dir(task, algo, seed);
    let (dir, resume, config) = if path.join("config.toml").exists() {
        let (dir, existing) = RunDir::open(&path)?;
        // A run records the task's episode length when the config leaves it
        // to the task; such a study config matches the recorded one.
        let unrecorded = RunConfig {
            episode_len: config.episode_len,
            ..existing.clone()
        };
        anyhow::ensure!(
            existing.same_run(&config)
                || (config.episode_len.is_none() && unrecorded.same_run(&config)),
            "{} holds a run with another config; remove it or choose another --out",
            path.display()
        );
        (dir, true, existing)
    } else {
        (RunDir::create(&path, &config, false)?, false, config)
    };
    let finished = dir.load_checkpoint()?.filter(|s| {
        s.env_steps >= config.budget
            || (config.max_generations > 0 && s.generation >= config.max_generations)
    });
    let state = match finished {
        Some(s) => s,
        None => {
            tracing::info!(task, algo = algo_name(algo), seed, "study run");
            run::run(&dir, &config, source, resume, None)?;
            dir.load_checkpoint()?
                .ok_or_else(|| anyhow::anyhow!("{}: no checkpoint after the run", path.display()))?
        }
    };
    let last = state
        .rows
        .last()
        .ok_or_else(|| anyhow::anyhow!("{}: no generation", path.display()))?;
    Ok(RunResult {
        task: task.to_string(),
        algo,
        seed,
        env_steps: last.env_steps,
        generations: last.generation,
        wall_s: last.wall_s,
        qd_score: last.qd_score,
        qd_score_auc: qd_score_auc(&state.rows),
        coverage: last.coverage,
        max_fitness: last.max_fitness,
        curve: state
            .rows
            .iter()
            .map(|m| (m.env_steps, m.wall_s, m.qd_score))
            .collect(),
    })
}

/// Runs every run of the study against `source`, `spec.jobs` at a time
/// (each run spreads over every core, so more than one at once helps only
/// where cores are to spare), and writes `results.csv` and `summary.md`
/// after each run (in task, algorithm, seed order) and the curves at the end.
pub fn run_study(spec: &StudySpec, source: &EnvSource) -> anyhow::Result<Vec<RunResult>> {
    let jobs: Vec<(String, Algo, u64)> = spec
        .tasks
        .iter()
        .flat_map(|t| {
            spec.algos
                .iter()
                .flat_map(move |&a| spec.seeds.iter().map(move |&s| (t.clone(), a, s)))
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
                let Some((task, algo, seed)) = jobs.get(k) else {
                    return;
                };
                match run_one(spec, source, task, *algo, *seed) {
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
    // QD-score (and coverage, max fitness) against env steps, per task and algorithm.
    let records = results
        .iter()
        .map(|r| crate::report::RunRecord::load(&spec.run_dir(&r.task, r.algo, r.seed)))
        .collect::<Result<Vec<_>, _>>()?;
    crate::report::write_comparison(&records, &spec.out)?;
    Ok(results)
}

fn write_outputs(out: &Path, spec: &StudySpec, results: &[RunResult]) -> anyhow::Result<()> {
    let mut csv = String::from(
        "task,algo,seed,env_steps,generations,wall_s,qd_score,qd_score_auc,coverage,max_fitness\n",
    );
    for r in results {
        writeln!(
            csv,
            "{},{},{},{},{},{:.1},{},{},{},{}",
            r.task,
            algo_name(r.algo),
            r.seed,
            r.env_steps,
            r.generations,
            r.wall_s,
            r.qd_score,
            r.qd_score_auc,
            r.coverage,
            r.max_fitness
        )?;
    }
    std::fs::write(out.join("results.csv"), csv)?;
    std::fs::write(out.join("summary.md"), summary_table(spec, results))?;
    Ok(())
}

/// The Markdown table: per task and algorithm, median [q1, q3] over seeds.
pub fn summary_table(spec: &StudySpec, results: &[RunResult]) -> String {
    let mut s = format!(
        "Preset `{}`, budget {} env steps per run, seeds {:?}. Median [first quartile, third quartile] over seeds.\n\n",
        spec.preset, spec.budget, spec.seeds
    );
    let vs_ccqd = spec.algos.contains(&Algo::Ccqd);
    s.push_str(
        "| task | algorithm | runs | QD-score | QD-score AUC | coverage % | max fitness | wall s |",
    );
    s.push_str(if vs_ccqd { " p vs CCQD |\n" } else { "\n" });
    s.push_str("|---|---|---|---|---|---|---|---|");
    s.push_str(if vs_ccqd { "---|\n" } else { "\n" });
    let finals = |task: &str, algo: Algo| -> Vec<f64> {
        results
            .iter()
            .filter(|r| r.task == task && r.algo == algo)
            .map(|r| r.qd_score)
            .collect()
    };
    let cell = |v: &[f64], digits: usize| {
        format!(
            "{:.d$} [{:.d$}, {:.d$}]",
            quantile(v, 0.5),
            quantile(v, 0.25),
            quantile(v, 0.75),
            d = digits
        )
    };
    for task in &spec.tasks {
        for &algo in &spec.algos {
            let rs: Vec<&RunResult> = results
                .iter()
                .filter(|r| &r.task == task && r.algo == algo)
                .collect();
            if rs.is_empty() {
                continue;
            }
            let col = |f: fn(&RunResult) -> f64| rs.iter().map(|r| f(r)).collect::<Vec<f64>>();
            write!(
                s,
                "| {task} | {} | {} | {} | {:.3e} | {} | {} | {:.0} |",
                algo_name(algo),
                rs.len(),
                cell(&col(|r| r.qd_score), 0),
                quantile(&col(|r| r.qd_score_auc), 0.5),
                cell(&col(|r| r.coverage), 1),
                cell(&col(|r| r.max_fitness), 1),
                quantile(&col(|r| r.wall_s), 0.5),
            )
            .unwrap();
            if vs_ccqd {
                let p = (algo != Algo::Ccqd)
                    .then(|| rank_sum_p(&finals(task, algo), &finals(task, Algo::Ccqd)))
                    .flatten();
                match p {
                    Some(p) => write!(s, " {p:.3} |").unwrap(),
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
    }
    if vs_ccqd {
        s.push_str("\np: two-sided exact Wilcoxon rank-sum test of final QD-scores against CCQD's (with 3 seeds per side the smallest possible p is 0.1).\n");
    }
    if spec.algos.len() > 1 {
        s.push_str(&average_ranks(spec, results));
    }
    if spec.algos.contains(&Algo::PgaMe) && spec.algos.len() > 1 {
        s.push_str(&time_to_target(spec, results));
    }
    s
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

/// The paper's average rank: per task the algorithms ranked by their
/// median of each metric (1 = best), averaged over the tasks.
fn average_ranks(spec: &StudySpec, results: &[RunResult]) -> String {
    type Metric = (&'static str, fn(&RunResult) -> f64);
    let metrics: [Metric; 4] = [
        ("QD-score AUC", |r| r.qd_score_auc),
        ("QD-score", |r| r.qd_score),
        ("coverage", |r| r.coverage),
        ("max fitness", |r| r.max_fitness),
    ];
    // (sum of ranks, tasks ranked) per algorithm and metric.
    let mut sums = vec![[(0.0, 0usize); 4]; spec.algos.len()];
    for task in &spec.tasks {
        let present: Vec<usize> = (0..spec.algos.len())
            .filter(|&a| {
                results
                    .iter()
                    .any(|r| &r.task == task && r.algo == spec.algos[a])
            })
            .collect();
        if present.len() < 2 {
            continue;
        }
        for (m, (_, f)) in metrics.iter().enumerate() {
            let medians: Vec<f64> = present
                .iter()
                .map(|&a| {
                    let v: Vec<f64> = results
                        .iter()
                        .filter(|r| &r.task == task && r.algo == spec.algos[a])
                        .map(f)
                        .collect();
                    quantile(&v, 0.5)
                })
                .collect();
            for (&a, rank) in present.iter().zip(ranks_descending(&medians)) {
                sums[a][m].0 += rank;
                sums[a][m].1 += 1;
            }
        }
    }
    let mut s = String::from(
        "\nAverage rank over tasks of each algorithm's median (1 = best):\n\n| algorithm | tasks |",
    );
    for (name, _) in &metrics {
        write!(s, " {name} |").unwrap();
    }
    s.push_str("\n|---|---|---|---|---|---|\n");
    for (a, &algo) in spec.algos.iter().enumerate() {
        let tasks = sums[a][0].1;
        if tasks == 0 {
            continue;
        }
        write!(s, "| {} | {tasks} |", algo_name(algo)).unwrap();
        for (sum, n) in sums[a] {
            write!(s, " {:.2} |", sum / n as f64).unwrap();
        }
        s.push('\n');
    }
    s
}

/// For each task: env steps and wall seconds until each algorithm first
/// reaches PGA-ME's median final QD-score (medians over the runs that
/// reach it).
fn time_to_target(spec: &StudySpec, results: &[RunResult]) -> String {
    let mut s = String::from(
        "\nTime to reach PGA-ME's median final QD-score (medians over the runs that reach it):\n\n| task | target QD-score | algorithm | runs reaching it | env steps | wall s |\n|---|---|---|---|---|---|\n",
    );
    for task in &spec.tasks {
        let pga: Vec<f64> = results
            .iter()
            .filter(|r| &r.task == task && r.algo == Algo::PgaMe)
            .map(|r| r.qd_score)
            .collect();
        if pga.is_empty() {
            continue;
        }
        let target = quantile(&pga, 0.5);
        for &algo in &spec.algos {
            let runs: Vec<&RunResult> = results
                .iter()
                .filter(|r| &r.task == task && r.algo == algo)
                .collect();
            if runs.is_empty() {
                continue;
            }
            let hits: Vec<(u64, f64)> = runs
                .iter()
                .filter_map(|r| r.curve.iter().find(|c| c.2 >= target).map(|c| (c.0, c.1)))
                .collect();
            let steps: Vec<f64> = hits.iter().map(|h| h.0 as f64).collect();
            let wall: Vec<f64> = hits.iter().map(|h| h.1).collect();
            let (st, wl) = if hits.is_empty() {
                ("-".to_string(), "-".to_string())
            } else {
                (
                    format!("{:.0}", quantile(&steps, 0.5)),
                    format!("{:.0}", quantile(&wall, 0.5)),
                )
            };
            writeln!(
                s,
                "| {task} | {target:.0} | {} | {}/{} | {st} | {wl} |",
                algo_name(algo),
                hits.len(),
                runs.len()
            )
            .unwrap();
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_has_one_row_per_task_and_algorithm() {
        let spec = StudySpec {
            tasks: vec!["hopper_uni".into()],
            algos: vec![Algo::Me, Algo::PgaMe],
            seeds: vec![1, 2],
            preset: "cpu".into(),
            budget: 1000,
            overrides: vec![],
            out: PathBuf::new(),
            jobs: 1,
        };
        let r = |algo, seed, qd| RunResult {
            task: "hopper_uni".into(),
            algo,
            seed,
            env_steps: 1000,
            generations: 3,
            wall_s: 1.0,
            qd_score: qd,
            qd_score_auc: 1.0,
            coverage: 10.0,
            max_fitness: 5.0,
            curve: vec![(500, 0.5, qd / 2.0), (1000, 1.0, qd)],
        };
        let t = summary_table(
            &spec,
            &[
                r(Algo::Me, 1, 10.0),
                r(Algo::Me, 2, 20.0),
                r(Algo::PgaMe, 1, 30.0),
            ],
        );
        assert!(t.contains("| hopper_uni | me | 2 | 15 [12, 18] |"), "{t}");
        assert!(
            t.contains("| hopper_uni | pga-me | 1 | 30 [30, 30] |"),
            "{t}"
        );
        // One task: ME's medians are below PGA-ME's on QD-score (15 < 30),
        // tie on the rest.
        assert!(t.contains("| me | 1 | 1.50 | 2.00 | 1.50 | 1.50 |"), "{t}");
        assert!(
            t.contains("| pga-me | 1 | 1.50 | 1.00 | 1.50 | 1.50 |"),
            "{t}"
        );
        // Time to PGA-ME's final (30): ME never, PGA-ME at its last generation.
        assert!(t.contains("| hopper_uni | 30 | me | 0/2 | - | - |"), "{t}");
        assert!(
            t.contains("| hopper_uni | 30 | pga-me | 1/1 | 1000 | 1 |"),
            "{t}"
        );
        assert_eq!(
            ranks_descending(&[3.0, 1.0, 3.0, 2.0]),
            vec![1.5, 4.0, 1.5, 3.0]
        );
        assert_eq!(
            spec.config("walker2d_uni", Algo::PgaMe, 2).unwrap().task,
            "walker2d_uni"
        );
    }
}
