//! The archive file's plain data: what `archive.msgpack` holds, as
//! `schemas/ARCHIVE.md` specifies it for readers in any language, and how
//! its descriptors map to cells ([`Tessellation`]).

use serde::{Deserialize, Serialize};

use crate::nets::layout::PolicyLayout;

/// The newest version of `archive.msgpack`'s format (`schemas/ARCHIVE.md`)
/// that this build reads; absent, 1. It writes 1 for MAP-Elites archives
/// and 2 for Dominated Novelty Search populations
/// ([`ArchiveFile::format_for`]), so a reader that knows only 1 refuses a
/// population instead of reading it as one elite per cell.
pub const ARCHIVE_FORMAT: u32 = 2;

/// How an archive's elites compete for its slots.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Competition {
    /// MAP-Elites: one elite per cell of the tessellation, the fittest.
    #[default]
    Cells,
    /// Dominated Novelty Search: a population of one slot per cell, ranked
    /// by the mean distance to each solution's `k` nearest fitter ones.
    Dominated { k: usize },
}

impl Competition {
    pub fn is_cells(&self) -> bool {
        *self == Competition::Cells
    }
}

/// How descriptors map to cells.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Tessellation {
    /// Nearest centroid (squared Euclidean), `centroids[k]` of length d.
    Cvt { centroids: Vec<Vec<f32>> },
    /// `cells[i]` equal bins of `[low[i], high[i]]` per dimension; values
    /// outside are clipped into the edge bins. Cell index is row-major.
    Grid {
        cells: Vec<usize>,
        low: Vec<f32>,
        high: Vec<f32>,
    },
}

impl Tessellation {
    pub fn num_cells(&self) -> usize {
        match self {
            Tessellation::Cvt { centroids } => centroids.len(),
            Tessellation::Grid { cells, .. } => cells.iter().product(),
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            Tessellation::Cvt { centroids } => centroids.first().map_or(0, |c| c.len()),
            Tessellation::Grid { cells, .. } => cells.len(),
        }
    }

    /// The cell of descriptor `d` (length `dim()`).
    pub fn cell_of(&self, d: &[f32]) -> usize {
        match self {
            Tessellation::Cvt { centroids } => {
                let mut best = (f32::INFINITY, 0);
                for (k, c) in centroids.iter().enumerate() {
                    let dist: f32 = c.iter().zip(d).map(|(a, b)| (a - b) * (a - b)).sum();
                    if dist < best.0 {
                        best = (dist, k);
                    }
                }
                best.1
            }
            Tessellation::Grid { cells, low, high } => {
                let mut index = 0;
                for i in 0..cells.len() {
                    let t = ((d[i] - low[i]) / (high[i] - low[i])).clamp(0.0, 1.0);
                    let bin = ((t * cells[i] as f32) as usize).min(cells[i] - 1);
                    index = index * cells[i] + bin;
                }
                index
            }
        }
    }
}

/// One elite in the exported archive.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExportedElite {
    pub cell: u32,
    pub descriptor: Vec<f32>,
    pub fitness: f64,
    /// Flat policy parameters in the layout's order (see [`crate::nets`]).
    pub params: Vec<f32>,
    /// CCQD: the representation this elite is associated with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub association: Option<u32>,
    /// The reset seed of the episode that scored `fitness`: the policy run
    /// from it on the same task replays that episode exactly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reset_seed: Option<u64>,
}

/// `archive.msgpack`: MessagePack with named fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArchiveFile {
    pub task: String,
    pub layout: PolicyLayout,
    pub tessellation: Tessellation,
    /// QD-score offset of the task (reward_offset * episode_len).
    pub qd_offset: f64,
    pub elites: Vec<ExportedElite>,
    /// The task's descriptor bounds and names, per dimension (empty in
    /// archives written before they were recorded).
    #[serde(default)]
    pub descriptor_low: Vec<f64>,
    #[serde(default)]
    pub descriptor_high: Vec<f64>,
    #[serde(default)]
    pub descriptor_names: Vec<String>,
    /// `TaskSpec::hash_hex` of the task as the env server described it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_spec_hash: Option<String>,
    /// Steps per episode the elites were scored with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_len: Option<u32>,
    /// The file's format version ([`ArchiveFile::format_for`]; absent in
    /// files written before versions were recorded: 1).
    #[serde(default = "first_format")]
    pub format_version: u32,
    /// How the elites competed (absent: `Cells`, one elite per cell).
    /// `Dominated`: the elites are a DNS population, each `cell` the
    /// tessellation's cell of its descriptor, which several may share.
    #[serde(default, skip_serializing_if = "Competition::is_cells")]
    pub competition: Competition,
}

impl ArchiveFile {
    /// The index in `elites` of the fittest elite of each filled cell, in
    /// cell order (ties: the earlier elite): every elite of a MAP-Elites
    /// archive; of a DNS population, the ones its QD-score counts.
    pub fn cell_elite_indices(&self) -> Vec<usize> {
        let mut best: std::collections::BTreeMap<u32, usize> = Default::default();
        for (i, e) in self.elites.iter().enumerate() {
            let b = best.entry(e.cell).or_insert(i);
            if e.fitness > self.elites[*b].fitness {
                *b = i;
            }
        }
        best.into_values().collect()
    }

    /// The elites of [`ArchiveFile::cell_elite_indices`].
    pub fn cell_elites(&self) -> Vec<&ExportedElite> {
        self.cell_elite_indices()
            .into_iter()
            .map(|i| &self.elites[i])
            .collect()
    }

    /// The format version a file of `competition` is written with.
    pub fn format_for(competition: Competition) -> u32 {
        match competition {
            Competition::Cells => 1,
            Competition::Dominated { .. } => 2,
        }
    }
}

fn first_format() -> u32 {
    1
}
