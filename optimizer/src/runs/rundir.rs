//! A run directory:
//!
//! ```text
//! config.toml        the resolved config
//! metrics.csv        one row per generation (header first)
//! metrics.jsonl      the same rows as JSON lines
//! checkpoint.msgpack RunState (generation, env steps, archive, rows, emitter
//!                    state: critics, greedy actor, Adam moments, replay buffer), atomically replaced
//! archive.msgpack    the final archive (see ArchiveFile), written at the end
//! report/            `ccqd report`: figures and report.md
//! corrected_archive.msgpack  `ccqd corrected`: the re-evaluated archive
//! export/            `ccqd export`: the archive as safetensors, CSV and JSON
//! ```
//! Files are written to a temporary name, synced to disk and renamed, so a
//! killed run (or a machine that loses power) never leaves a half-written
//! checkpoint. The checkpoint and the archive carry a format version
//! ([`CHECKPOINT_FORMAT`], [`ARCHIVE_FORMAT`]); a file of a version this
//! build does not know is refused with an error that says so.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use ccqd_schemas::archive::{ArchiveFile, ExportedElite, ARCHIVE_FORMAT};

use crate::algos::EmitterState;
use crate::qd::mapelites::LoopState;
use crate::qd::metrics::Metrics;
use crate::runs::config::RunConfig;

/// What `checkpoint.msgpack` holds: the generation loop's state with
/// the run's emitter state, whichever algorithm it runs.
pub type RunState = LoopState<EmitterState>;

/// The version of `checkpoint.msgpack`'s format that this build writes
/// and the newest it reads (files written before versions were recorded
/// have none, and are version 1).
pub const CHECKPOINT_FORMAT: u32 = 1;

/// A file's format version, read before the rest of it, so that a newer
/// format is refused as such rather than as whatever field it changed.
#[derive(Deserialize)]
struct FormatVersion {
    #[serde(default)]
    format_version: Option<u32>,
}

/// Refuses `bytes` (a MessagePack map) of a format newer than `newest`.
fn check_format(
    path: &Path,
    bytes: &[u8],
    what: &'static str,
    newest: u32,
) -> Result<(), RunDirError> {
    // A file whose head does not even parse fails below, on its contents.
    let Ok(FormatVersion {
        format_version: Some(v),
    }) = rmp_serde::from_slice::<FormatVersion>(bytes)
    else {
        return Ok(());
    };
    if v > newest {
        return Err(RunDirError::Format {
            path: path.display().to_string(),
            what,
            message: format!(
                "it is of format version {v}, and this build of ccqd reads versions 1 to \
                 {newest}: read it with the newer ccqd that wrote it"
            ),
        });
    }
    Ok(())
}

#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path} is not a readable {what}: {message}")]
    Format {
        path: String,
        what: &'static str,
        message: String,
    },
    #[error("{path} already holds a run ({generations} generations in its metrics.jsonl); continue it with `ccqd resume {path}`, start it over with --overwrite, or choose another --out")]
    Exists { path: String, generations: u64 },
}

/// The elites of `archive` for export, each with the cell it is measured
/// in; `assoc` (per slot) adds CCQD's associations.
pub fn archive_elites(
    archive: &crate::qd::archive::Archive,
    assoc: Option<&[Option<u32>]>,
) -> Vec<ExportedElite> {
    archive
        .elites()
        .map(|(slot, e)| ExportedElite {
            cell: archive.cell_of_slot(slot, e) as u32,
            descriptor: e.descriptor.clone(),
            fitness: e.fitness,
            params: e.params.clone(),
            association: assoc.and_then(|a| a.get(slot).copied().flatten()),
            reset_seed: e.reset_seed,
        })
        .collect()
}

const CSV_HEADER: &str =
    "generation,env_steps,wall_s,qd_score,coverage,max_fitness,mean_fitness,archive_size\n";

fn csv_line(r: &Metrics) -> String {
    format!(
        "{},{},{:.3},{},{},{},{},{}\n",
        r.generation,
        r.env_steps,
        r.wall_s,
        r.qd_score,
        r.coverage,
        r.max_fitness,
        r.mean_fitness,
        r.archive_size
    )
}

fn json_line(r: &Metrics) -> String {
    serde_json::to_string(r).expect("rows serialise") + "\n"
}

pub struct RunDir {
    pub path: PathBuf,
}

/// Everything a run and its commands write into the directory (see the module docs).
const RUN_FILES: &[&str] = &[
    "config.toml",
    "metrics.csv",
    "metrics.jsonl",
    "checkpoint.msgpack",
    "archive.msgpack",
    "corrected_archive.msgpack",
    // write_atomic's temporary names, left by a killed process
    "config.tmp",
    "metrics.tmp",
    "checkpoint.tmp",
    "archive.tmp",
    "corrected_archive.tmp",
    "report",
    "export",
];

fn io(path: &Path, e: impl std::fmt::Display) -> RunDirError {
    RunDirError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Writes `bytes` to `path` whole or not at all (see [`write_atomic_with`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RunDirError> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Writes `path` whole or not at all: `write` fills a temporary file beside
/// it (buffered, so large states stream to disk instead of into memory
/// first), which is synced to disk and renamed over `path`; the directory
/// is synced too, so the rename itself survives a crash.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> Result<(), RunDirError> {
    use std::io::Write;
    let tmp = path.with_extension("tmp");
    let written = (|| {
        let mut out = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&tmp)?);
        write(&mut out)?;
        out.flush()?;
        out.into_inner().map_err(|e| e.into_error())?.sync_all()
    })();
    if let Err(e) = written {
        // A half-written temporary file (a checkpoint can be 100 MB) goes.
        let _ = std::fs::remove_file(&tmp);
        return Err(io(&tmp, e));
    }
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    // Not every file system can sync a directory; the data is synced.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// `value` as named MessagePack, streamed into `w`.
fn write_msgpack<T: Serialize>(w: &mut dyn std::io::Write, value: &T) -> std::io::Result<()> {
    value
        .serialize(&mut rmp_serde::Serializer::new(w).with_struct_map())
        .map_err(std::io::Error::other)
}

impl RunDir {
    /// Creates a new run directory and writes the resolved config. A
    /// directory holding a run is refused, unless the run did no generation
    /// (it failed at its start: nothing is lost by starting it again) or
    /// `overwrite` is set (its run files are removed first).
    pub fn create(path: &Path, config: &RunConfig, overwrite: bool) -> Result<Self, RunDirError> {
        let dir = RunDir {
            path: path.to_path_buf(),
        };
        if dir.holds_run() {
            let generations = dir.metric_rows();
            // A checkpoint is written only after a generation.
            let progressed = generations > 0 || dir.checkpoint_path().exists();
            if progressed && !overwrite {
                return Err(RunDirError::Exists {
                    path: path.display().to_string(),
                    generations,
                });
            }
            if !progressed {
                tracing::info!(dir = %path.display(), "the run in this directory did no generation; starting it again");
            }
            dir.remove_run_files()?;
        }
        std::fs::create_dir_all(path).map_err(|e| io(path, e))?;
        dir.write_config(config)?;
        Ok(dir)
    }

    fn holds_run(&self) -> bool {
        self.path.join("checkpoint.msgpack").exists() || self.path.join("config.toml").exists()
    }

    /// Generations metrics.jsonl records (one row each, never fewer than
    /// the checkpoint's), without loading the checkpoint itself.
    fn metric_rows(&self) -> u64 {
        std::fs::read_to_string(self.path.join("metrics.jsonl")).map_or(0, |t| {
            t.lines().filter(|l| !l.trim().is_empty()).count() as u64
        })
    }

    /// Removes what a run writes (and nothing else a user may keep there).
    fn remove_run_files(&self) -> Result<(), RunDirError> {
        for name in RUN_FILES {
            let p = self.path.join(name);
            let removed = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            match removed {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io(&p, e)),
            }
        }
        Ok(())
    }

    /// (Re)writes the resolved config.
    pub fn write_config(&self, config: &RunConfig) -> Result<(), RunDirError> {
        write_atomic(&self.path.join("config.toml"), config.to_toml().as_bytes())
    }

    /// Opens an existing run directory for `ccqd resume`.
    pub fn open(path: &Path) -> Result<(Self, RunConfig), RunDirError> {
        let cfg_path = path.join("config.toml");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| io(&cfg_path, e))?;
        let config: RunConfig = toml::from_str(&text).map_err(|e| RunDirError::Format {
            path: cfg_path.display().to_string(),
            what: "run config",
            message: e.to_string(),
        })?;
        Ok((
            RunDir {
                path: path.to_path_buf(),
            },
            config,
        ))
    }

    pub fn checkpoint_path(&self) -> PathBuf {
        self.path.join("checkpoint.msgpack")
    }

    pub fn load_checkpoint(&self) -> Result<Option<RunState>, RunDirError> {
        let p = self.checkpoint_path();
        match std::fs::read(&p) {
            Ok(bytes) => {
                check_format(&p, &bytes, "checkpoint", CHECKPOINT_FORMAT)?;
                let mut state: RunState =
                    rmp_serde::from_slice(&bytes).map_err(|e| RunDirError::Format {
                        path: p.display().to_string(),
                        what: "checkpoint",
                        message: e.to_string(),
                    })?;
                // Every version read is held as the current one (there is
                // one so far; a migration from an older one goes here).
                state.format_version = CHECKPOINT_FORMAT;
                Ok(Some(state))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io(&p, e)),
        }
    }

    /// Writes the checkpoint, streamed to disk (a replay buffer alone can
    /// be 100 MB), as format [`CHECKPOINT_FORMAT`].
    pub fn write_checkpoint(&self, state: &RunState) -> Result<(), RunDirError> {
        debug_assert_eq!(state.format_version, CHECKPOINT_FORMAT);
        write_atomic_with(&self.checkpoint_path(), |w| write_msgpack(w, state))
    }

    /// Rewrites metrics.csv and metrics.jsonl from `rows`: at the start of a
    /// run, and on resume (dropping rows written after the last checkpoint).
    pub fn write_metrics(&self, rows: &[Metrics]) -> Result<(), RunDirError> {
        let mut csv = String::from(CSV_HEADER);
        let mut jsonl = String::new();
        for r in rows {
            csv.push_str(&csv_line(r));
            jsonl.push_str(&json_line(r));
        }
        write_atomic(&self.path.join("metrics.csv"), csv.as_bytes())?;
        write_atomic(&self.path.join("metrics.jsonl"), jsonl.as_bytes())
    }

    /// The rows metrics.jsonl records (none when it is absent). A finished
    /// run is its config.toml and these rows: what a study reads of it.
    pub fn read_metrics(&self) -> Result<Vec<Metrics>, RunDirError> {
        let p = self.path.join("metrics.jsonl");
        let text = match std::fs::read_to_string(&p) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(io(&p, e)),
        };
        text.lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                serde_json::from_str::<Metrics>(l).map_err(|e| RunDirError::Format {
                    path: p.display().to_string(),
                    what: "metrics file",
                    message: format!("line {}: {e}", i + 1),
                })
            })
            .collect()
    }

    /// Appends one generation's row to both metrics files.
    pub fn append_metrics(&self, row: &Metrics) -> Result<(), RunDirError> {
        use std::io::Write;
        for (name, line) in [
            ("metrics.csv", csv_line(row)),
            ("metrics.jsonl", json_line(row)),
        ] {
            let path = self.path.join(name);
            let mut f = std::fs::OpenOptions::new()
                .append(true)
                .open(&path)
                .map_err(|e| io(&path, e))?;
            f.write_all(line.as_bytes()).map_err(|e| io(&path, e))?;
        }
        Ok(())
    }

    pub fn write_archive(&self, export: &ArchiveFile) -> Result<(), RunDirError> {
        Self::write_archive_to(&self.path.join("archive.msgpack"), export)
    }

    /// Writes an archive in the `archive.msgpack` format to any path (atomically).
    pub fn write_archive_to(path: &Path, export: &ArchiveFile) -> Result<(), RunDirError> {
        write_atomic_with(path, |w| write_msgpack(w, export))
    }

    pub fn read_archive(path: &Path) -> Result<ArchiveFile, RunDirError> {
        let bytes = std::fs::read(path).map_err(|e| io(path, e))?;
        check_format(path, &bytes, "archive", ARCHIVE_FORMAT)?;
        let format = |message: String| RunDirError::Format {
            path: path.display().to_string(),
            what: "archive",
            message,
        };
        let file: ArchiveFile = rmp_serde::from_slice(&bytes).map_err(|e| format(e.to_string()))?;
        // Version 1 is one elite per cell; a DNS population is version 2.
        let want = ArchiveFile::format_for(file.competition);
        if file.format_version != want {
            return Err(format(format!(
                "format version {} but competition {:?}, which is version {want}",
                file.format_version, file.competition
            )));
        }
        Ok(file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::PolicyLayout;
    use crate::qd::archive::{Competition, Tessellation};

    #[test]
    fn metrics_read_back_as_written_and_a_bad_line_is_named() {
        let path = std::env::temp_dir().join(format!("ccqd-rundir-{}", std::process::id()));
        std::fs::create_dir_all(&path).unwrap();
        let dir = RunDir { path: path.clone() };
        assert!(
            dir.read_metrics().unwrap().is_empty(),
            "no metrics.jsonl yet"
        );
        let rows: Vec<Metrics> = (1..=3)
            .map(|g| Metrics {
                generation: g,
                env_steps: 1000 * g,
                wall_s: 0.1 * g as f64,
                qd_score: 1.0 / 3.0 * g as f64,
                coverage: 12.5,
                max_fitness: -2.0e-7,
                mean_fitness: 1e300,
                archive_size: g as usize,
            })
            .collect();
        dir.write_metrics(&rows[..2]).unwrap();
        dir.append_metrics(&rows[2]).unwrap();
        assert_eq!(dir.read_metrics().unwrap(), rows, "to the last bit");
        let jsonl = path.join("metrics.jsonl");
        let text = std::fs::read_to_string(&jsonl).unwrap();
        std::fs::write(
            &jsonl,
            text.replacen("\"generation\":2", "\"generation\":", 1),
        )
        .unwrap();
        let err = dir.read_metrics().unwrap_err().to_string();
        assert!(
            err.contains("metrics.jsonl") && err.contains("line 2"),
            "{err}"
        );
        std::fs::remove_dir_all(&path).unwrap();
    }

    fn small_archive() -> ArchiveFile {
        let layout = PolicyLayout::Mlp(crate::policy::MlpLayout::new(2, &[3], 1));
        crate::testing::one_elite_archive_file(layout, vec![0.5; 13])
    }

    /// Streamed to disk, an archive is the bytes `to_vec_named` makes, and
    /// reads back; one of a newer format is refused as such, one written
    /// before versions were recorded reads as version 1.
    #[test]
    fn archives_stream_to_disk_and_carry_their_format_version() {
        let path = std::env::temp_dir().join(format!("ccqd-archive-{}", std::process::id()));
        std::fs::create_dir_all(&path).unwrap();
        let file = path.join("archive.msgpack");
        let a = small_archive();
        RunDir::write_archive_to(&file, &a).unwrap();
        let bytes = std::fs::read(&file).unwrap();
        assert_eq!(bytes, rmp_serde::to_vec_named(&a).unwrap());
        assert_eq!(RunDir::read_archive(&file).unwrap(), a);
        assert!(
            !path.join("archive.tmp").exists(),
            "the temporary file is renamed"
        );

        let newer = ArchiveFile {
            format_version: ARCHIVE_FORMAT + 1,
            ..a.clone()
        };
        RunDir::write_archive_to(&file, &newer).unwrap();
        let err = RunDir::read_archive(&file).unwrap_err().to_string();
        assert!(
            err.contains("archive.msgpack")
                && err.contains(&format!("format version {}", ARCHIVE_FORMAT + 1))
                && err.contains("newer ccqd"),
            "{err}"
        );

        // A file of before versions: the same map without the key.
        #[derive(Serialize)]
        struct Old<'a> {
            task: &'a str,
            layout: &'a PolicyLayout,
            tessellation: &'a Tessellation,
            qd_offset: f64,
            elites: &'a [ExportedElite],
        }
        let old = Old {
            task: &a.task,
            layout: &a.layout,
            tessellation: &a.tessellation,
            qd_offset: a.qd_offset,
            elites: &a.elites,
        };
        std::fs::write(&file, rmp_serde::to_vec_named(&old).unwrap()).unwrap();
        let read = RunDir::read_archive(&file).unwrap();
        assert_eq!((read.format_version, read.elites), (1, a.elites.clone()));

        // A DNS population is version 2; a version that contradicts the
        // competition is refused.
        let population = ArchiveFile {
            competition: Competition::Dominated { k: 3 },
            format_version: 2,
            ..a.clone()
        };
        RunDir::write_archive_to(&file, &population).unwrap();
        assert_eq!(RunDir::read_archive(&file).unwrap(), population);
        for bad in [
            ArchiveFile {
                format_version: 1,
                ..population.clone()
            },
            ArchiveFile {
                format_version: 2,
                ..a.clone()
            },
        ] {
            RunDir::write_archive_to(&file, &bad).unwrap();
            let err = RunDir::read_archive(&file).unwrap_err().to_string();
            assert!(err.contains("but competition"), "{err}");
        }
        std::fs::remove_dir_all(&path).unwrap();
    }

    /// A checkpoint of a newer format is refused before its contents are read.
    #[test]
    fn a_checkpoint_of_a_newer_format_is_refused() {
        let path = std::env::temp_dir().join(format!("ccqd-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&path).unwrap();
        let dir = RunDir { path: path.clone() };
        #[derive(Serialize)]
        struct Newer {
            generation: u64,
            format_version: u32,
        }
        let newer = Newer {
            generation: 3,
            format_version: CHECKPOINT_FORMAT + 1,
        };
        std::fs::write(
            dir.checkpoint_path(),
            rmp_serde::to_vec_named(&newer).unwrap(),
        )
        .unwrap();
        let err = dir.load_checkpoint().unwrap_err().to_string();
        assert!(
            err.contains("checkpoint")
                && err.contains(&format!("format version {}", CHECKPOINT_FORMAT + 1)),
            "{err}"
        );
        std::fs::remove_dir_all(&path).unwrap();
    }
}
