//! `ccqd export`: a run's archive in self-describing formats other tools
//! read without this crate.
//!
//! ```text
//! archive.safetensors  every elite's policy, descriptor and fitness as tensors
//!                      (rows in the order of cells.csv); the layout and the
//!                      task in the metadata. safetensors' numpy and torch
//!                      loaders read it as it is.
//! cells.csv            one row per elite: index, cell, fitness, descriptor,
//!                      association, reset seed
//! cells.json           the same rows, and the metadata, as JSON
//! ```
//!
//! Tensors (`n` elites, `d` descriptor dimensions, layer `l` of the policy):
//! `policy.{l}.weight [n, in, out]` and `policy.{l}.bias [n, out]` (f32;
//! the MLP is `a = tanh(... tanh(o @ W_0 + b_0) ... @ W_L + b_L)`; a conv
//! policy's convolutions have `policy.{l}.weight [n, filters, channels, k, k]`,
//! and the metadata's `policy_layout` holds its whole layout),
//! `descriptor [n, d]` (f32), `fitness [n]` (f64), `cell [n]` (i64),
//! `association [n]` (i64, CCQD's representation, -1 for none),
//! `reset_seed [n]` (u64, the seed of the episode that scored each elite;
//! only when every elite has one), and for CVT archives `centroids [cells, d]` (f32).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};

use crate::nn::conv::Conv;
use crate::nn::Shapes;
use crate::policy::PolicyLayout;
use crate::qd::archive::{Competition, Tessellation};
use crate::runs::rundir::ArchiveFile;

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("safetensors: {0}")]
    Safetensors(#[from] safetensors::SafeTensorError),
    #[error("elite in cell {cell} has {got} parameters; the layout {layout} has {want}")]
    Params {
        cell: u32,
        got: usize,
        want: usize,
        layout: String,
    },
    #[error("the archive's policy layout does not fit together: {0}")]
    Layout(String),
}

/// What [`export`] wrote.
pub struct Exported {
    pub safetensors: PathBuf,
    pub csv: PathBuf,
    pub json: PathBuf,
    pub elites: usize,
}

fn io(path: &Path, e: impl std::fmt::Display) -> ExportError {
    ExportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// The metadata every exported file carries (all values strings, as
/// safetensors' header requires).
pub fn metadata(a: &ArchiveFile) -> HashMap<String, String> {
    let json = |v: serde_json::Value| v.to_string();
    let (kind, cells) = match &a.tessellation {
        Tessellation::Cvt { centroids } => ("cvt", json(centroids.len().into())),
        Tessellation::Grid { cells, .. } => ("grid", json(serde_json::json!(cells))),
    };
    HashMap::from([
        ("format".into(), "ccqd-archive".into()),
        ("format_version".into(), a.format_version.to_string()),
        ("task".into(), a.task.clone()),
        (
            "layout_sizes".into(),
            json(serde_json::json!(a.layout.mlp_sizes())),
        ),
        (
            "policy_layout".into(),
            serde_json::to_string(&a.layout).expect("layouts are JSON"),
        ),
        ("policy".into(), policy_formula(&a.layout).into()),
        ("qd_offset".into(), json(a.qd_offset.into())),
        (
            "qd_score".into(),
            "sum over cells of (fitness + qd_offset) of the cell's fittest elite".into(),
        ),
        (
            "competition".into(),
            match a.competition {
                Competition::Cells => "cells".into(),
                Competition::Dominated { k } => format!("dns, k = {k}"),
            },
        ),
        ("tessellation".into(), kind.into()),
        ("cells".into(), cells),
        (
            "descriptor_names".into(),
            json(serde_json::json!(a.descriptor_names)),
        ),
        (
            "descriptor_low".into(),
            json(serde_json::json!(a.descriptor_low)),
        ),
        (
            "descriptor_high".into(),
            json(serde_json::json!(a.descriptor_high)),
        ),
        (
            "task_spec_hash".into(),
            a.task_spec_hash.clone().unwrap_or_default(),
        ),
        (
            "episode_len".into(),
            a.episode_len.map_or(String::new(), |l| l.to_string()),
        ),
    ])
}

/// How the exported tensors compute an action.
fn policy_formula(layout: &PolicyLayout) -> &'static str {
    match layout {
        PolicyLayout::Mlp(_) => "a = tanh(... tanh(o @ W_0 + b_0) ... @ W_L + b_L), W_l [in, out]",
        PolicyLayout::Conv(_) => "q = dense layers (W [in, out]) after valid convolutions (W [filters, channels, k, k]) of frames [C, H, W] / 255, the last convolution flattened (channel, row, column), activations as policy_layout says, none after the last layer; a = argmax q",
    }
}

/// The policy's tensors in flat order: `{l}.weight`, `{l}.bias` per layer.
fn policy_shapes(layout: &PolicyLayout) -> Result<Shapes, ExportError> {
    Ok(match layout {
        PolicyLayout::Mlp(m) => m
            .layers()
            .enumerate()
            .flat_map(|(l, (i, o))| {
                [
                    (format!("{l}.weight"), vec![i, o]),
                    (format!("{l}.bias"), vec![o]),
                ]
            })
            .collect(),
        PolicyLayout::Conv(c) => Conv::new(c.clone()).map_err(ExportError::Layout)?.shapes(),
    })
}

fn bytes<T: Copy>(v: &[T], to_le: impl Fn(T) -> Vec<u8>) -> Vec<u8> {
    v.iter().flat_map(|&x| to_le(x)).collect()
}

/// A CSV field, quoted where it holds a comma, a quote or a line break
/// (descriptor names come from the env server and may hold anything).
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Writes `a` into `out` (created if missing).
pub fn export(a: &ArchiveFile, out: &Path) -> Result<Exported, ExportError> {
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let n = a.elites.len();
    let want = a.layout.num_params();
    for e in &a.elites {
        if e.params.len() != want {
            return Err(ExportError::Params {
                cell: e.cell,
                got: e.params.len(),
                want,
                layout: a.layout.describe(),
            });
        }
    }
    let d = a.tessellation.dim();
    // (name, dtype, shape, little-endian bytes)
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut offset = 0;
    for (name, shape) in policy_shapes(&a.layout)? {
        let len: usize = shape.iter().product();
        let mut values = Vec::with_capacity(n * len);
        for e in &a.elites {
            values.extend_from_slice(&e.params[offset..offset + len]);
        }
        offset += len;
        tensors.push((
            format!("policy.{name}"),
            Dtype::F32,
            [vec![n], shape].concat(),
            bytes(&values, |x| x.to_le_bytes().to_vec()),
        ));
    }
    let desc: Vec<f32> = a
        .elites
        .iter()
        .flat_map(|e| e.descriptor.iter().copied())
        .collect();
    tensors.push((
        "descriptor".into(),
        Dtype::F32,
        vec![n, d],
        bytes(&desc, |x| x.to_le_bytes().to_vec()),
    ));
    let fit: Vec<f64> = a.elites.iter().map(|e| e.fitness).collect();
    tensors.push((
        "fitness".into(),
        Dtype::F64,
        vec![n],
        bytes(&fit, |x| x.to_le_bytes().to_vec()),
    ));
    let cells: Vec<i64> = a.elites.iter().map(|e| e.cell as i64).collect();
    tensors.push((
        "cell".into(),
        Dtype::I64,
        vec![n],
        bytes(&cells, |x| x.to_le_bytes().to_vec()),
    ));
    let assoc: Vec<i64> = a
        .elites
        .iter()
        .map(|e| e.association.map_or(-1, |r| r as i64))
        .collect();
    tensors.push((
        "association".into(),
        Dtype::I64,
        vec![n],
        bytes(&assoc, |x| x.to_le_bytes().to_vec()),
    ));
    let seeds: Option<Vec<u64>> = a.elites.iter().map(|e| e.reset_seed).collect();
    if let Some(seeds) = seeds {
        tensors.push((
            "reset_seed".into(),
            Dtype::U64,
            vec![n],
            bytes(&seeds, |x| x.to_le_bytes().to_vec()),
        ));
    }
    if let Tessellation::Cvt { centroids } = &a.tessellation {
        let c: Vec<f32> = centroids.iter().flatten().copied().collect();
        tensors.push((
            "centroids".into(),
            Dtype::F32,
            vec![centroids.len(), d],
            bytes(&c, |x| x.to_le_bytes().to_vec()),
        ));
    }
    let views = tensors
        .iter()
        .map(|(name, dtype, shape, data)| {
            Ok((name.clone(), TensorView::new(*dtype, shape.clone(), data)?))
        })
        .collect::<Result<Vec<_>, ExportError>>()?;
    let meta = metadata(a);
    let st = out.join("archive.safetensors");
    safetensors::serialize_to_file(views, Some(meta.clone()), &st)?;

    let csv = out.join("cells.csv");
    let mut text = String::from("index,cell,fitness");
    for k in 0..d {
        match a.descriptor_names.get(k) {
            Some(name) => text.push_str(&format!(
                ",{}",
                csv_field(&format!("descriptor_{k}_{name}"))
            )),
            None => text.push_str(&format!(",descriptor_{k}")),
        }
    }
    text.push_str(",association,reset_seed\n");
    for (i, e) in a.elites.iter().enumerate() {
        text.push_str(&format!("{i},{},{}", e.cell, e.fitness));
        for v in &e.descriptor {
            text.push_str(&format!(",{v}"));
        }
        let assoc = e.association.map_or(String::new(), |r| r.to_string());
        let seed = e.reset_seed.map_or(String::new(), |s| s.to_string());
        text.push_str(&format!(",{assoc},{seed}\n"));
    }
    std::fs::write(&csv, text).map_err(|e| io(&csv, e))?;

    let json = out.join("cells.json");
    let rows: Vec<serde_json::Value> = a
        .elites
        .iter()
        .enumerate()
        .map(|(i, e)| {
            serde_json::json!({
                "index": i, "cell": e.cell, "fitness": e.fitness,
                "descriptor": e.descriptor, "association": e.association,
                "reset_seed": e.reset_seed,
            })
        })
        .collect();
    let doc = serde_json::json!({ "metadata": meta, "elites": rows });
    std::fs::write(
        &json,
        serde_json::to_string_pretty(&doc).expect("JSON values"),
    )
    .map_err(|e| io(&json, e))?;
    Ok(Exported {
        safetensors: st,
        csv,
        json,
        elites: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::MlpLayout;
    use crate::runs::rundir::ExportedElite;

    #[test]
    fn the_safetensors_file_holds_every_elite_and_the_metadata() {
        let layout = MlpLayout::new(2, &[3], 1);
        let params = |k: f32| {
            (0..layout.num_params())
                .map(|i| i as f32 + k)
                .collect::<Vec<_>>()
        };
        let a = ArchiveFile {
            format_version: 1,
            competition: Default::default(),
            task: "toy".into(),
            layout: layout.clone().into(),
            tessellation: Tessellation::Cvt {
                centroids: vec![vec![0.0, 0.0], vec![1.0, 1.0], vec![0.5, 0.2]],
            },
            qd_offset: 2.5,
            elites: vec![
                ExportedElite {
                    cell: 2,
                    descriptor: vec![0.4, 0.1],
                    fitness: -1.5,
                    params: params(0.0),
                    association: Some(3),
                    reset_seed: Some(u64::MAX),
                },
                ExportedElite {
                    cell: 0,
                    descriptor: vec![0.1, 0.0],
                    fitness: 7.0,
                    params: params(100.0),
                    association: None,
                    reset_seed: Some(7),
                },
            ],
            descriptor_low: vec![0.0, 0.0],
            descriptor_high: vec![1.0, 1.0],
            descriptor_names: vec!["x".into(), "y".into()],
            task_spec_hash: Some("ab12".into()),
            episode_len: Some(250),
        };
        let dir = std::env::temp_dir().join(format!("ccqd-export-{}", std::process::id()));
        let out = export(&a, &dir).unwrap();
        assert_eq!(out.elites, 2);
        let bytes = std::fs::read(&out.safetensors).unwrap();
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().clone().unwrap();
        assert_eq!(meta["layout_sizes"], "[2,3,1]");
        assert_eq!(meta["qd_offset"], "2.5");
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let w1 = st.tensor("policy.1.weight").unwrap();
        assert_eq!(w1.shape(), &[2, 3, 1]);
        // Elite 1's second layer weights start at offset 2*3 + 3 of its params (100 + 9).
        let first = f32::from_le_bytes(w1.data()[12..16].try_into().unwrap());
        assert_eq!(first, 109.0);
        assert_eq!(st.tensor("fitness").unwrap().dtype(), Dtype::F64);
        let assoc = st.tensor("association").unwrap();
        assert_eq!(
            i64::from_le_bytes(assoc.data()[8..16].try_into().unwrap()),
            -1
        );
        assert_eq!(st.tensor("centroids").unwrap().shape(), &[3, 2]);
        let csv = std::fs::read_to_string(&out.csv).unwrap();
        assert_eq!(
            csv,
            "index,cell,fitness,descriptor_0_x,descriptor_1_y,association,reset_seed\n0,2,-1.5,0.4,0.1,3,18446744073709551615\n1,0,7,0.1,0,,7\n"
        );
        let seeds = st.tensor("reset_seed").unwrap();
        assert_eq!(seeds.dtype(), Dtype::U64);
        assert_eq!(
            u64::from_le_bytes(seeds.data()[8..16].try_into().unwrap()),
            7
        );
        assert_eq!(meta["task_spec_hash"], "ab12");
        assert_eq!(meta["episode_len"], "250");
        assert_eq!(csv_field("speed, x"), "\"speed, x\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        let bad = ArchiveFile {
            elites: vec![ExportedElite {
                params: vec![0.0],
                ..a.elites[0].clone()
            }],
            ..a
        };
        assert!(matches!(
            export(&bad, &dir),
            Err(ExportError::Params { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn conv_policies_export_their_filters_in_the_protocols_shapes() {
        use ccqd_schemas::nets::conv::ConvLayout;
        use rand::SeedableRng;
        let conv = ConvLayout::dqn([1, 36, 36], 3);
        let layout = PolicyLayout::Conv(conv.clone());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let params = crate::policy::LayoutInit::init(&layout, &mut rng);
        let a = crate::testing::one_elite_archive_file(layout.clone(), params.clone());
        let dir = std::env::temp_dir().join(format!("ccqd-export-conv-{}", std::process::id()));
        let out = export(&a, &dir).unwrap();
        let bytes = std::fs::read(&out.safetensors).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        // 36x36 frames: 8x8 at stride 4 -> 8x8, 4x4 at 2 -> 3x3, 3x3 -> 1x1.
        assert_eq!(
            st.tensor("policy.0.weight").unwrap().shape(),
            &[1, 32, 1, 8, 8]
        );
        assert_eq!(st.tensor("policy.2.bias").unwrap().shape(), &[1, 64]);
        assert_eq!(st.tensor("policy.3.weight").unwrap().shape(), &[1, 64, 512]);
        let last = st.tensor("policy.4.bias").unwrap();
        assert_eq!(last.shape(), &[1, 3]);
        let tail: Vec<f32> = last
            .data()
            .chunks(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(tail, params[params.len() - 3..]);
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().clone().unwrap();
        assert_eq!(meta["layout_sizes"], "[]");
        let back: PolicyLayout = serde_json::from_str(&meta["policy_layout"]).unwrap();
        assert_eq!(back, layout);
        assert!(meta["policy"].contains("argmax"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
