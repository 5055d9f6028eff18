//! N-dimensional arrays on the wire: `{dtype, shape, data}`, row-major,
//! little-endian bytes. Encoded as a MessagePack map whose `data` is `bin`.

use serde::{Deserialize, Serialize};

/// Element type of an [`Array`]. Encoded as its lowercase name (`"f32"`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    F64,
    I32,
    I64,
    U8,
    /// One byte per element, 0 or 1.
    Bool,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F64 | DType::I64 => 8,
            DType::U8 | DType::Bool => 1,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F64 => "f64",
            DType::I32 => "i32",
            DType::I64 => "i64",
            DType::U8 => "u8",
            DType::Bool => "bool",
        }
    }

    pub const ALL: [DType; 6] = [
        DType::F32,
        DType::F64,
        DType::I32,
        DType::I64,
        DType::U8,
        DType::Bool,
    ];
}

/// From its name; an unknown name is the protocol's `invalid_shape` (a
/// wrong dtype), not a malformed message.
impl<'de> Deserialize<'de> for DType {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        DType::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| {
                serde::de::Error::custom(format!(
                    "{}{name:?} (allowed: f32, f64, i32, i64, u8, bool)",
                    crate::wire::strict::UNKNOWN_DTYPE
                ))
            })
    }
}

/// Why an [`Array`] could not be read as the caller expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArrayError {
    #[error("array has {got} bytes but dtype {dtype} and shape {shape:?} need {want}")]
    ByteLength {
        dtype: &'static str,
        shape: Vec<u64>,
        got: usize,
        want: usize,
    },
    #[error("array shape {shape:?} overflows")]
    ShapeOverflow { shape: Vec<u64> },
    #[error("expected shape {want:?}, got {got:?}")]
    Shape { want: Vec<u64>, got: Vec<u64> },
    #[error("expected dtype {want}, got {got}")]
    DType { want: String, got: &'static str },
    #[error("bool array holds byte {byte} at element {index}; only 0 and 1 are allowed")]
    BadBool { index: usize, byte: u8 },
}

/// A dense, row-major array with little-endian element bytes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Array {
    pub dtype: DType,
    pub shape: Vec<u64>,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl Array {
    /// Number of elements the shape describes, or an error on overflow.
    pub fn numel(&self) -> Result<usize, ArrayError> {
        self.shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(usize::try_from(d).ok()?))
            .ok_or_else(|| ArrayError::ShapeOverflow {
                shape: self.shape.clone(),
            })
    }

    /// Checks that `data` has exactly `numel * dtype.size()` bytes.
    pub fn validate(&self) -> Result<(), ArrayError> {
        let want = self
            .numel()?
            .checked_mul(self.dtype.size())
            .ok_or_else(|| ArrayError::ShapeOverflow {
                shape: self.shape.clone(),
            })?;
        if self.data.len() != want {
            return Err(ArrayError::ByteLength {
                dtype: self.dtype.name(),
                shape: self.shape.clone(),
                got: self.data.len(),
                want,
            });
        }
        if self.dtype == DType::Bool {
            if let Some((index, &byte)) = self.data.iter().enumerate().find(|(_, &b)| b > 1) {
                return Err(ArrayError::BadBool { index, byte });
            }
        }
        Ok(())
    }

    /// Checks the shape exactly.
    pub fn expect_shape(&self, want: &[u64]) -> Result<(), ArrayError> {
        if self.shape != want {
            return Err(ArrayError::Shape {
                want: want.to_vec(),
                got: self.shape.clone(),
            });
        }
        Ok(())
    }

    pub fn from_f32(shape: Vec<u64>, values: &[f32]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Array {
            dtype: DType::F32,
            shape,
            data,
        }
    }

    pub fn from_f64(shape: Vec<u64>, values: &[f64]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Array {
            dtype: DType::F64,
            shape,
            data,
        }
    }

    pub fn from_bool(shape: Vec<u64>, values: &[bool]) -> Self {
        Array {
            dtype: DType::Bool,
            shape,
            data: values.iter().map(|&b| b as u8).collect(),
        }
    }

    pub fn from_i32(shape: Vec<u64>, values: &[i32]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Array {
            dtype: DType::I32,
            shape,
            data,
        }
    }

    pub fn from_i64(shape: Vec<u64>, values: &[i64]) -> Self {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Array {
            dtype: DType::I64,
            shape,
            data,
        }
    }

    /// Elements of an i64 array.
    pub fn to_i64(&self) -> Result<Vec<i64>, ArrayError> {
        self.validate()?;
        match self.dtype {
            DType::I64 => Ok(self
                .data
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect()),
            other => Err(ArrayError::DType {
                want: "i64".into(),
                got: other.name(),
            }),
        }
    }

    /// Elements of an i32 array.
    pub fn to_i32(&self) -> Result<Vec<i32>, ArrayError> {
        self.validate()?;
        match self.dtype {
            DType::I32 => Ok(self
                .data
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
                .collect()),
            other => Err(ArrayError::DType {
                want: "i32".into(),
                got: other.name(),
            }),
        }
    }

    /// Elements as f32; accepts f32 and f64 (narrowed) arrays.
    pub fn to_f32(&self) -> Result<Vec<f32>, ArrayError> {
        self.validate()?;
        match self.dtype {
            DType::F32 => Ok(self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()),
            DType::F64 => Ok(self
                .data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect()),
            other => Err(ArrayError::DType {
                want: "f32 or f64".into(),
                got: other.name(),
            }),
        }
    }

    /// As [`Array::to_f32`], and u8 arrays too (exactly: image frames).
    pub fn to_f32_with_u8(&self) -> Result<Vec<f32>, ArrayError> {
        if self.dtype != DType::U8 {
            return self.to_f32();
        }
        self.validate()?;
        Ok(self.data.iter().map(|&v| v as f32).collect())
    }

    /// As [`Array::to_f32`], with finite f64 values beyond f32's range
    /// saturated to ±`f32::MAX` (instead of rounded to infinity); NaN and
    /// infinities stay as they are.
    pub fn to_f32_saturating(&self) -> Result<Vec<f32>, ArrayError> {
        if self.dtype != DType::F64 {
            return self.to_f32();
        }
        let max = f32::MAX as f64;
        Ok(self
            .to_f64()?
            .into_iter()
            .map(|v| {
                if v.is_finite() {
                    v.clamp(-max, max) as f32
                } else {
                    v as f32
                }
            })
            .collect())
    }

    /// Elements as f64; accepts f32 (widened) and f64 arrays.
    pub fn to_f64(&self) -> Result<Vec<f64>, ArrayError> {
        self.validate()?;
        match self.dtype {
            DType::F32 => Ok(self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect()),
            DType::F64 => Ok(self
                .data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect()),
            other => Err(ArrayError::DType {
                want: "f32 or f64".into(),
                got: other.name(),
            }),
        }
    }

    pub fn to_bool(&self) -> Result<Vec<bool>, ArrayError> {
        self.validate()?;
        match self.dtype {
            DType::Bool | DType::U8 => Ok(self.data.iter().map(|&b| b != 0).collect()),
            other => Err(ArrayError::DType {
                want: "bool".into(),
                got: other.name(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trip_and_widening() {
        let a = Array::from_f32(vec![2, 2], &[1.0, -2.5, 3.25, f32::INFINITY]);
        assert_eq!(a.data.len(), 16);
        assert_eq!(a.to_f32().unwrap(), vec![1.0, -2.5, 3.25, f32::INFINITY]);
        assert_eq!(a.to_f64().unwrap()[1], -2.5f64);
        assert_eq!(&a.data[0..4], &1.0f32.to_le_bytes());
    }

    #[test]
    fn frames_widen_exactly_and_actions_encode_as_i64() {
        let frames = Array {
            dtype: DType::U8,
            shape: vec![1, 3],
            data: vec![0, 128, 255],
        };
        assert!(frames.to_f32().is_err(), "plain to_f32 takes floats only");
        assert_eq!(frames.to_f32_with_u8().unwrap(), vec![0.0, 128.0, 255.0]);
        let short = Array {
            shape: vec![1, 4],
            ..frames
        };
        assert!(short.to_f32_with_u8().is_err());
        let a = Array::from_i64(vec![2, 1], &[3, -1]);
        assert_eq!((a.dtype, a.data.len()), (DType::I64, 16));
        assert_eq!(&a.data[8..16], &(-1i64).to_le_bytes());
        assert_eq!(a.to_i64().unwrap(), vec![3, -1]);
        assert!(a.to_i32().is_err());
    }

    #[test]
    fn wrong_byte_length_is_rejected() {
        let mut a = Array::from_f64(vec![3], &[1.0, 2.0, 3.0]);
        a.data.pop();
        assert!(matches!(
            a.to_f64(),
            Err(ArrayError::ByteLength {
                want: 24,
                got: 23,
                ..
            })
        ));
    }

    #[test]
    fn overflowing_shape_is_rejected() {
        let a = Array {
            dtype: DType::F32,
            shape: vec![u64::MAX, 4],
            data: vec![],
        };
        assert!(matches!(
            a.validate(),
            Err(ArrayError::ShapeOverflow { .. })
        ));
    }

    #[test]
    fn bool_bytes_other_than_0_1_are_rejected() {
        let a = Array {
            dtype: DType::Bool,
            shape: vec![2],
            data: vec![1, 7],
        };
        assert_eq!(a.validate(), Err(ArrayError::BadBool { index: 1, byte: 7 }));
    }

    #[test]
    fn dtype_mismatch_names_both() {
        let a = Array::from_bool(vec![1], &[true]);
        let e = a.to_f32().unwrap_err().to_string();
        assert!(e.contains("bool") && e.contains("f32"), "{e}");
    }
}
