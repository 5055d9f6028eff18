//! `ccqd report`: figures and a summary page per run, and a comparison of
//! several runs.
//!
//! Per run, in `RUN_DIR/report/`:
//!
//! ```text
//! archive.png/.svg   the archive (see figures::ArchiveMap for how each kind is drawn)
//! curves.png/.svg    QD-score, coverage and max fitness against env steps
//! profile.png/.svg   elites at or above each fitness threshold
//! report.md          config, final metrics and the figures (readable offline)
//! ```
//! For several runs, in the comparison folder: `comparison.png/.svg` (per
//! task and algorithm, the median over runs with the interquartile band)
//! and `comparison.md`. A run still going (no `archive.msgpack` yet) is
//! reported from its last checkpoint.

pub mod figures;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::qd::metrics::{qd_score_auc, Metrics};
use crate::runs::analysis::archive_profile;
use crate::runs::config::RunConfig;
use crate::runs::rundir::{archive_elites, ArchiveFile, RunDir, RunDirError};
use crate::runs::stats::quantile;
use figures::{save, ArchiveMap, ColorBy, Curves, FigureError, MapElite, Profile, Series};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    RunDir(#[from] RunDirError),
    #[error(transparent)]
    Figure(#[from] FigureError),
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{0} has no metrics yet (metrics.jsonl is empty)")]
    NoMetrics(String),
    #[error("{0} has neither archive.msgpack nor checkpoint.msgpack")]
    NoArchive(String),
}

fn io(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// What a report needs of one run: its history and its archive.
#[derive(Clone, Debug)]
pub struct RunRecord {
    pub history: RunHistory,
    pub archive: ArchiveFile,
    /// False when the archive comes from a checkpoint of an unfinished run.
    pub finished: bool,
}

impl RunRecord {
    pub fn load(dir: &Path) -> Result<Self, ReportError> {
        let (run, history) = RunHistory::open(dir)?;
        let config = &history.config;
        let final_path = dir.join("archive.msgpack");
        let (archive, finished) = if final_path.exists() {
            (RunDir::read_archive(&final_path)?, true)
        } else {
            let state = run
                .load_checkpoint()?
                .ok_or_else(|| ReportError::NoArchive(dir.display().to_string()))?;
            // The checkpoint's own last row matches its archive: recover
            // the offset from it (the QD-score sums the cells' elites).
            let cells = state.archive.cell_elites();
            let sum: f64 = cells.iter().flatten().map(|e| e.fitness).sum();
            let n = cells.iter().flatten().count().max(1) as f64;
            let qd_offset = state.rows.last().map_or(0.0, |r| (r.qd_score - sum) / n);
            let (low, high) = bounds_of(&state.archive.tessellation);
            let export = ArchiveFile {
                format_version: ArchiveFile::format_for(state.archive.competition),
                competition: state.archive.competition,
                task: config.task.clone(),
                layout: state.layout.clone(),
                tessellation: state.archive.tessellation.clone(),
                qd_offset,
                elites: archive_elites(
                    &state.archive,
                    crate::runs::run::associations(&state.emitter),
                ),
                descriptor_low: low,
                descriptor_high: high,
                descriptor_names: Vec::new(),
                task_spec_hash: None,
                episode_len: config.episode_len,
            };
            (export, false)
        };
        Ok(RunRecord {
            history,
            archive,
            finished,
        })
    }
}

/// What a comparison needs of one run: its config and metrics, no archive
/// (so a finished run's config.toml and metrics.jsonl, copied from the host
/// that ran it, are enough).
#[derive(Clone, Debug)]
pub struct RunHistory {
    pub dir: PathBuf,
    pub config: RunConfig,
    pub rows: Vec<Metrics>,
    /// What the figures call it: the run's label (a study variant's name), else the algorithm.
    pub name: String,
}

impl RunHistory {
    pub fn load(dir: &Path) -> Result<Self, ReportError> {
        Ok(Self::open(dir)?.1)
    }

    /// The run directory and its history.
    fn open(dir: &Path) -> Result<(RunDir, Self), ReportError> {
        let (run, config) = RunDir::open(dir)?;
        let rows = run.read_metrics()?;
        if rows.is_empty() {
            return Err(ReportError::NoMetrics(dir.display().to_string()));
        }
        let history = RunHistory {
            dir: dir.to_path_buf(),
            name: config
                .label
                .clone()
                .unwrap_or_else(|| config.algo.name().to_string()),
            config,
            rows,
        };
        Ok((run, history))
    }

    /// The history under another name (a study arm's).
    pub fn named(self, name: &str) -> Self {
        RunHistory {
            name: name.to_string(),
            ..self
        }
    }

    fn label(&self) -> String {
        format!("{} {}", self.config.task, self.name)
    }
}

/// Descriptor bounds when the archive does not record them: the grid's, or
/// the bounding box of the centroids.
fn bounds_of(t: &crate::qd::archive::Tessellation) -> (Vec<f64>, Vec<f64>) {
    match t {
        crate::qd::archive::Tessellation::Grid { low, high, .. } => (
            low.iter().map(|&v| v as f64).collect(),
            high.iter().map(|&v| v as f64).collect(),
        ),
        crate::qd::archive::Tessellation::Cvt { centroids } => {
            let d = t.dim();
            let mut lo = vec![f64::INFINITY; d];
            let mut hi = vec![f64::NEG_INFINITY; d];
            for c in centroids {
                for i in 0..d {
                    lo[i] = lo[i].min(c[i] as f64);
                    hi[i] = hi[i].max(c[i] as f64);
                }
            }
            (lo, hi)
        }
    }
}

fn metric_panels(
    series: impl Fn(fn(&Metrics) -> f64, &str) -> Vec<Series>,
) -> Vec<(String, Vec<Series>)> {
    vec![
        ("QD-score".to_string(), series(|m| m.qd_score, "QD-score")),
        ("coverage %".to_string(), series(|m| m.coverage, "coverage")),
        (
            "max fitness".to_string(),
            series(|m| m.max_fitness, "max fitness"),
        ),
    ]
}

/// Paths of a run's report.
#[derive(Clone, Debug)]
pub struct RunReport {
    pub page: PathBuf,
    pub figures: Vec<PathBuf>,
}

/// Writes the figures and `report.md` of one run into `out` (default `RUN_DIR/report`).
pub fn write_run_report(record: &RunRecord, out: &Path) -> Result<RunReport, ReportError> {
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let a = &record.archive;
    let mut figures = Vec::new();
    let (low, high) = if a.descriptor_low.is_empty() || a.descriptor_high.is_empty() {
        bounds_of(&a.tessellation)
    } else {
        (a.descriptor_low.clone(), a.descriptor_high.clone())
    };
    let map = ArchiveMap {
        title: format!("{} archive", record.history.label()),
        tessellation: &a.tessellation,
        low,
        high,
        elites: a
            .elites
            .iter()
            .map(|e| MapElite {
                cell: e.cell as usize,
                descriptor: e.descriptor.clone(),
                fitness: e.fitness,
                association: e.association,
            })
            .collect(),
        names: a.descriptor_names.clone(),
        color_by: ColorBy::Fitness,
    };
    figures.extend(save(&map, &out.join("archive"))?);
    let ccqd = a.elites.iter().any(|e| e.association.is_some());
    if ccqd {
        let by_rep = ArchiveMap {
            title: format!("{} archive", record.history.label()),
            color_by: ColorBy::Representation,
            ..map.clone_parts()
        };
        figures.extend(save(&by_rep, &out.join("representations"))?);
    }
    let rows = &record.history.rows;
    let curves = Curves {
        title: format!(
            "{} (seed {})",
            record.history.label(),
            record.history.config.seed
        ),
        panels: metric_panels(|f, name| {
            vec![Series {
                label: name.to_string(),
                x: rows.iter().map(|r| r.env_steps as f64).collect(),
                y: rows.iter().map(f).collect(),
                band: None,
            }]
        }),
    };
    figures.extend(save(&curves, &out.join("curves"))?);
    // Of a DNS population, the fittest per cell, as its QD-score counts.
    let fitness: Vec<f64> = a.cell_elites().iter().map(|e| e.fitness).collect();
    let profile = archive_profile(&fitness, 50);
    figures.extend(save(
        &Profile {
            title: format!("{}: archive profile", record.history.label()),
            points: profile.clone(),
        },
        &out.join("profile"),
    )?);
    let page = out.join("report.md");
    std::fs::write(&page, run_page(record, map.method(), &profile, ccqd))
        .map_err(|e| io(&page, e))?;
    Ok(RunReport { page, figures })
}

fn run_page(record: &RunRecord, map_method: &str, profile: &[(f64, usize)], ccqd: bool) -> String {
    let last = record.history.rows.last().expect("rows are non-empty");
    let c = &record.history.config;
    let mut s = format!(
        "# Run report: {} on {}, seed {}\n\nRun directory: `{}`{}.\n\n",
        record.history.name,
        c.task,
        c.seed,
        record.history.dir.display(),
        if record.finished {
            ""
        } else {
            " (unfinished: archive from the last checkpoint)"
        }
    );
    s.push_str("## Final metrics\n\n| generation | env steps | wall s | QD-score | coverage % | max fitness | mean fitness | archive size | QD-score AUC |\n|---|---|---|---|---|---|---|---|---|\n");
    writeln!(
        s,
        "| {} | {} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} | {} | {:.4e} |",
        last.generation,
        last.env_steps,
        last.wall_s,
        last.qd_score,
        last.coverage,
        last.max_fitness,
        last.mean_fitness,
        last.archive_size,
        qd_score_auc(&record.history.rows, record.history.config.budget)
    )
    .unwrap();
    writeln!(
        s,
        "\nQD-score = sum over filled cells of (fitness + {:.3}), the task's offset times the episode length.\n",
        record.archive.qd_offset
    )
    .unwrap();
    if let ccqd_schemas::archive::Competition::Dominated { k } = record.archive.competition {
        writeln!(
            s,
            "The archive is a Dominated Novelty Search population of {} solutions (k = {k}); each filled cell counts its fittest.\n",
            record.archive.elites.len()
        )
        .unwrap();
    }
    writeln!(s, "## Archive\n\n![archive](archive.png)\n\nDrawn as {map_method}; colour is fitness ([SVG](archive.svg)).\n").unwrap();
    if ccqd {
        s.push_str("## Representations\n\n![representations](representations.png)\n\nEach cell coloured by the representation its elite is associated with (the paper's Figure 4b); `ccqd reps RUN_DIR` counts them.\n\n");
    }
    s.push_str("## Learning curves\n\n![curves](curves.png)\n\n([SVG](curves.svg))\n\n");
    s.push_str(
        "## Archive profile\n\n![profile](profile.png)\n\n| fitness >= | elites |\n|---|---|\n",
    );
    let step = (profile.len() / 10).max(1);
    for (t, n) in profile.iter().step_by(step) {
        writeln!(s, "| {t:.2} | {n} |").unwrap();
    }
    writeln!(
        s,
        "\n## Config\n\n```toml\n{}```",
        toml::to_string(c).unwrap_or_default()
    )
    .unwrap();
    s
}

/// Per group of runs (task and algorithm), the median and interquartile
/// band of a metric on a common env-step grid (up to the shortest run of
/// the group; each run holds its last value between generations).
pub fn grouped_series(records: &[RunHistory], metric: fn(&Metrics) -> f64) -> Vec<Series> {
    let mut labels: Vec<String> = records.iter().map(|r| r.label()).collect();
    labels.dedup();
    let mut seen = std::collections::BTreeSet::new();
    labels.retain(|l| seen.insert(l.clone()));
    labels
        .into_iter()
        .map(|label| {
            let group: Vec<&RunHistory> = records.iter().filter(|r| r.label() == label).collect();
            let end = group
                .iter()
                .map(|r| r.rows.last().unwrap().env_steps)
                .min()
                .unwrap_or(0) as f64;
            let start = group.iter().map(|r| r.rows[0].env_steps).max().unwrap_or(0) as f64;
            let xs: Vec<f64> = (0..=100)
                .map(|i| start + (end - start) * i as f64 / 100.0)
                .collect();
            let at = |r: &RunHistory, x: f64| {
                let k = r.rows.partition_point(|m| (m.env_steps as f64) <= x);
                metric(&r.rows[k.saturating_sub(1)])
            };
            let (mut med, mut lo, mut hi) = (Vec::new(), Vec::new(), Vec::new());
            for &x in &xs {
                let v: Vec<f64> = group.iter().map(|r| at(r, x)).collect();
                med.push(quantile(&v, 0.5));
                lo.push(quantile(&v, 0.25));
                hi.push(quantile(&v, 0.75));
            }
            Series {
                label: format!("{label} (n={})", group.len()),
                x: xs,
                y: med,
                band: Some((lo, hi)),
            }
        })
        .collect()
}

/// Writes `comparison.png/.svg` and `comparison.md` for several runs.
pub fn write_comparison(records: &[RunHistory], out: &Path) -> Result<PathBuf, ReportError> {
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let curves = Curves {
        title: "median over runs, interquartile band".into(),
        panels: metric_panels(|f, _| grouped_series(records, f)),
    };
    save(&curves, &out.join("comparison"))?;
    let mut s = String::from("# Comparison\n\n![comparison](comparison.png)\n\nMedian over runs with the interquartile band, per task and algorithm ([SVG](comparison.svg)).\n\n| run | task | algorithm | seed | env steps | QD-score | coverage % | max fitness | QD-score AUC |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in records {
        let m = r.rows.last().unwrap();
        writeln!(
            s,
            "| `{}` | {} | {} | {} | {} | {:.1} | {:.2} | {:.2} | {:.4e} |",
            r.dir.display(),
            r.config.task,
            r.name,
            r.config.seed,
            m.env_steps,
            m.qd_score,
            m.coverage,
            m.max_fitness,
            qd_score_auc(&r.rows, r.config.budget)
        )
        .unwrap();
    }
    let page = out.join("comparison.md");
    std::fs::write(&page, s).map_err(|e| io(&page, e))?;
    Ok(page)
}
