//! The study's tables, from its runs' results: final metrics with
//! rank-sum p-values against CCQD, average ranks over tasks (the paper's
//! layouts), the env steps each arm takes to reach PGA-ME's final
//! QD-score, and run time.

use std::fmt::Write as _;

use crate::runs::stats::{quantile, rank_sum_p};
use crate::runs::study::{Arm, RunResult, StudySpec};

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
pub(super) fn ranks_descending(values: &[f64]) -> Vec<f64> {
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
pub(super) fn side_of(a: &[f64], b: &[f64]) -> i32 {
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
