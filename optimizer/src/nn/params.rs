//! Flat parameter vectors and candle tensors, converted in this one place.
//!
//! What travels (policy genomes in the archive, the protocol's MLP layout,
//! checkpoints) is a flat `f32` vector: per layer `W [in, out]` row-major,
//! then `b [out]`. A training call turns the vectors it trains into
//! [`ParamSet`]s (one candle `Var` per tensor), the ones it only reads into
//! constants, runs, and writes the trained ones back with
//! [`ParamSet::to_flat`]. Networks take their tensors from a
//! `candle_nn::VarBuilder` by name (`0.weight`, `0.bias`, ...), so the same
//! constructor serves trainable, frozen and exported (safetensors) weights.

use std::collections::HashMap;

use candle_core::{CpuStorage, DType, Device, InplaceOp2, Layout, Result, Tensor, Var};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// Names and shapes of a network's tensors, in the order of its flat vector.
pub type Shapes = Vec<(String, Vec<usize>)>;

/// The number of values `shapes` hold.
pub fn num_values(shapes: &Shapes) -> usize {
    shapes
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum()
}

/// `flat` cut into one slice per tensor of `shapes`.
fn cut<'a>(shapes: &Shapes, flat: &'a [f32]) -> Result<Vec<&'a [f32]>> {
    if flat.len() != num_values(shapes) {
        candle_core::bail!(
            "{} parameters for a network of {}",
            flat.len(),
            num_values(shapes)
        );
    }
    let mut rest = flat;
    Ok(shapes
        .iter()
        .map(|(_, s)| {
            let (here, tail) = rest.split_at(s.iter().product());
            rest = tail;
            here
        })
        .collect())
}

fn builder(names: &[String], tensors: Vec<Tensor>, dev: &Device) -> VarBuilder<'static> {
    let map: HashMap<String, Tensor> = names.iter().cloned().zip(tensors).collect();
    VarBuilder::from_tensors(map, DType::F32, dev)
}

/// A frozen network's tensors, copied from `flat`: constants, so nothing
/// downstream differentiates them.
pub fn constants(shapes: &Shapes, flat: &[f32], dev: &Device) -> Result<VarBuilder<'static>> {
    let tensors = cut(shapes, flat)?
        .into_iter()
        .zip(shapes)
        .map(|(v, (_, s))| Tensor::from_slice(v, s.as_slice(), dev))
        .collect::<Result<Vec<_>>>()?;
    let names: Vec<String> = shapes.iter().map(|(n, _)| n.clone()).collect();
    Ok(builder(&names, tensors, dev))
}

/// A network's trainable parameters: one candle `Var` per tensor.
pub struct ParamSet {
    names: Vec<String>,
    vars: Vec<Var>,
    device: Device,
}

impl ParamSet {
    /// Variables holding a copy of `flat`, cut by `shapes`.
    pub fn from_flat(shapes: &Shapes, flat: &[f32], dev: &Device) -> Result<Self> {
        let vars = cut(shapes, flat)?
            .into_iter()
            .zip(shapes)
            .map(|(v, (_, s))| Var::from_slice(v, s.as_slice(), dev))
            .collect::<Result<Vec<_>>>()?;
        Ok(ParamSet {
            names: shapes.iter().map(|(n, _)| n.clone()).collect(),
            vars,
            device: dev.clone(),
        })
    }

    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The variables themselves: what a network built from this trains.
    pub fn trainable(&self) -> VarBuilder<'static> {
        let t = self.vars.iter().map(|v| v.as_tensor().clone()).collect();
        builder(&self.names, t, &self.device)
    }

    /// Views without gradients that share the variables' storage: they see
    /// later in-place updates (Adam, soft updates) of this set.
    pub fn frozen(&self) -> VarBuilder<'static> {
        let t = self.vars.iter().map(|v| v.as_detached_tensor()).collect();
        builder(&self.names, t, &self.device)
    }

    /// The flat vector, in the order of the shapes it was built from.
    pub fn to_flat(&self) -> Result<Vec<f32>> {
        let mut out = Vec::new();
        for v in &self.vars {
            out.extend(v.as_tensor().flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// A set of new variables holding these values now, made on the device
    /// (a target network's copy: nothing is read back to the host).
    pub fn copy(&self) -> Result<Self> {
        let vars = self
            .vars
            .iter()
            // A variable made from a plain tensor holds a copy of its storage.
            .map(|v| Var::from_tensor(&v.as_detached_tensor()))
            .collect::<Result<Vec<_>>>()?;
        Ok(ParamSet {
            names: self.names.clone(),
            vars,
            device: self.device.clone(),
        })
    }

    /// Polyak averaging in place: `self = (1 - tau) * self + tau * online`.
    pub fn soft_update(&self, online: &ParamSet, tau: f32) -> Result<()> {
        if self.vars.len() != online.vars.len() {
            candle_core::bail!("soft update between networks of different shapes");
        }
        for (t, o) in self.vars.iter().zip(&online.vars) {
            if t.device().is_cpu() {
                t.as_tensor().inplace_op2(o.as_tensor(), &Polyak(tau))?;
            } else {
                let mixed =
                    ((t.as_tensor() * (1.0 - tau) as f64)? + (o.as_tensor() * tau as f64)?)?;
                t.set(&mixed)?;
                super::count::in_place();
            }
        }
        Ok(())
    }
}

/// The two storages of an in-place CPU op (`s1` written, `s2` read) as
/// contiguous f32 slices of the same length.
pub(crate) fn in_place_operands<'a>(
    s1: &'a mut CpuStorage,
    l1: &Layout,
    s2: &'a CpuStorage,
    l2: &Layout,
    what: &str,
) -> Result<(&'a mut [f32], &'a [f32])> {
    match (s1, l1.contiguous_offsets(), s2, l2.contiguous_offsets()) {
        (CpuStorage::F32(a), Some((a0, a1)), CpuStorage::F32(b), Some((b0, b1)))
            if a1 - a0 == b1 - b0 =>
        {
            Ok((&mut a[a0..a1], &b[b0..b1]))
        }
        _ => candle_core::bail!(
            "{what}: two contiguous f32 tensors of one shape are required, got {:?} and {:?}",
            l1.shape(),
            l2.shape()
        ),
    }
}

/// `t = (1 - tau) * t + tau * o`, element by element, in place.
struct Polyak(f32);

impl InplaceOp2 for Polyak {
    fn name(&self) -> &'static str {
        "ccqd-polyak"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        super::count::in_place();
        let (t, o) = in_place_operands(s1, l1, s2, l2, "soft update")?;
        let tau = self.0;
        t.iter_mut()
            .zip(o)
            .for_each(|(t, o)| *t = (1.0 - tau) * *t + tau * o);
        Ok(())
    }
}

/// A flat parameter vector, stored compactly in checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Param(#[serde(with = "serde_bytes_f32")] pub Vec<f32>);

/// f32 vectors as MessagePack binary (4 bytes per value instead of 5);
/// checkpoints hold millions of them.
pub mod serde_bytes_f32 {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        s.serialize_bytes(&bytes)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        let bytes = serde_bytes::ByteBuf::deserialize(d)?;
        if bytes.len() % 4 != 0 {
            return Err(serde::de::Error::custom(format!(
                "{} bytes is not a whole number of f32 values",
                bytes.len()
            )));
        }
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shapes() -> Shapes {
        vec![("0.weight".into(), vec![2, 3]), ("0.bias".into(), vec![3])]
    }

    #[test]
    fn flat_vectors_round_trip_and_wrong_lengths_are_errors() {
        let flat: Vec<f32> = (0..9).map(|i| i as f32 * 0.5).collect();
        let p = ParamSet::from_flat(&shapes(), &flat, &Device::Cpu).unwrap();
        assert_eq!(p.to_flat().unwrap(), flat);
        let w = p.trainable().get((2, 3), "0.weight").unwrap();
        assert_eq!(w.to_vec2::<f32>().unwrap()[1], vec![1.5, 2.0, 2.5]);
        assert!(ParamSet::from_flat(&shapes(), &flat[..8], &Device::Cpu).is_err());
        assert!(constants(&shapes(), &[0.0; 10], &Device::Cpu).is_err());
    }

    #[test]
    fn soft_update_matches_the_formula_and_frozen_views_follow_it() {
        let t = ParamSet::from_flat(&shapes(), &[1.0; 9], &Device::Cpu).unwrap();
        let o = ParamSet::from_flat(&shapes(), &[3.0; 9], &Device::Cpu).unwrap();
        let frozen = t.frozen();
        t.soft_update(&o, 0.25).unwrap();
        assert_eq!(t.to_flat().unwrap(), vec![0.75 * 1.0 + 0.25 * 3.0; 9]);
        let read = |vb: &VarBuilder| vb.get(3, "0.bias").unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(read(&frozen), vec![1.5; 3]);
    }

    /// A copy (a target network's) keeps its values while the original
    /// moves in place, and so do networks built on it.
    #[test]
    fn a_copy_does_not_follow_the_original() {
        let t = ParamSet::from_flat(&shapes(), &[1.0; 9], &Device::Cpu).unwrap();
        let o = ParamSet::from_flat(&shapes(), &[3.0; 9], &Device::Cpu).unwrap();
        let copy = t.copy().unwrap();
        let built = copy.frozen();
        t.soft_update(&o, 0.5).unwrap();
        assert_eq!(copy.to_flat().unwrap(), vec![1.0; 9]);
        let bias = built.get(3, "0.bias").unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(bias, vec![1.0; 3]);
        assert_eq!(t.to_flat().unwrap(), vec![2.0; 9]);
    }
}
