//! Tensors as they cross process boundaries: a name, a dtype, a shape and raw little-endian bytes.
//!
//! DESIGN.md §3: "Tensors cross stages as raw little-endian bytes behind a small versioned header".
//! [`WireTensor`] is that payload unit. It owns no math: constructors turn `f32`/`i64`/`u8` slices
//! into bytes (including round-to-nearest-even `f32` → `bf16`), accessors turn bytes back into
//! `f32`/`i64` vectors, and [`WireTensor::validate`] checks the invariant every frame relies on:
//! shape × dtype size equals the byte length, computed with overflow-checked arithmetic. How
//! tensors are laid out inside a frame is [`crate::frame`]'s business.

use std::fmt;

use half::{bf16, f16};
use serde::{Deserialize, Serialize};

use crate::error::ProtocolError;

/// Element type of a [`WireTensor`]; every multi-byte type is little-endian on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    /// IEEE 754 binary32.
    F32,
    /// bfloat16: the top 16 bits of an `f32`.
    Bf16,
    /// IEEE 754 binary16.
    F16,
    /// Two's complement 64-bit integer.
    I64,
    /// Two's complement 32-bit integer.
    I32,
    /// Unsigned byte.
    U8,
    /// One byte per element: 0 is false, anything else true.
    Bool,
}

impl DType {
    /// Every dtype.
    pub const ALL: [DType; 7] = [
        DType::F32,
        DType::Bf16,
        DType::F16,
        DType::I64,
        DType::I32,
        DType::U8,
        DType::Bool,
    ];

    /// The dtype's name on the wire: "f32", "bf16", "f16", "i64", "i32", "u8", "bool".
    pub const fn as_str(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::Bf16 => "bf16",
            DType::F16 => "f16",
            DType::I64 => "i64",
            DType::I32 => "i32",
            DType::U8 => "u8",
            DType::Bool => "bool",
        }
    }

    /// The dtype named `name` on the wire, if any.
    pub fn from_name(name: &str) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.as_str() == name)
    }

    /// Bytes per element.
    pub const fn size_bytes(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::Bf16 | DType::F16 => 2,
            DType::I64 => 8,
            DType::U8 | DType::Bool => 1,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Product of `shape`, or `None` when it overflows `u64`.
pub fn checked_elements(shape: &[u64]) -> Option<u64> {
    shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d))
}

/// Byte length of a tensor of `dtype` and `shape`, or `None` when it overflows `u64`.
pub fn checked_nbytes(dtype: DType, shape: &[u64]) -> Option<u64> {
    checked_elements(shape)?.checked_mul(dtype.size_bytes() as u64)
}

/// A named tensor as raw little-endian bytes.
///
/// The fields are public for cheap moves in and out; [`WireTensor::validate`] (called by
/// [`crate::encode`] and by every accessor) is what guarantees `data.len()` matches the shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WireTensor {
    /// Name, unique within a frame (for example `images`, or `0/images` in a stage batch).
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first (row-major / C order).
    pub shape: Vec<usize>,
    /// Elements in row-major order, each little-endian; length = product of shape × dtype size.
    pub data: Vec<u8>,
}

impl WireTensor {
    /// A tensor from raw bytes, checking that the length matches shape × dtype size.
    pub fn new(
        name: impl Into<String>,
        dtype: DType,
        shape: Vec<usize>,
        data: Vec<u8>,
    ) -> Result<Self, ProtocolError> {
        let tensor = WireTensor {
            name: name.into(),
            dtype,
            shape,
            data,
        };
        tensor.validate()?;
        Ok(tensor)
    }

    /// An `f32` tensor.
    pub fn from_f32(
        name: impl Into<String>,
        shape: Vec<usize>,
        values: &[f32],
    ) -> Result<Self, ProtocolError> {
        let name = name.into();
        check_count(&name, &shape, values.len())?;
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Ok(WireTensor {
            name,
            dtype: DType::F32,
            shape,
            data,
        })
    }

    /// A `bf16` tensor from `f32` values, rounded to nearest, ties to even (NaN stays NaN).
    pub fn from_f32_as_bf16(
        name: impl Into<String>,
        shape: Vec<usize>,
        values: &[f32],
    ) -> Result<Self, ProtocolError> {
        let name = name.into();
        check_count(&name, &shape, values.len())?;
        let data = values
            .iter()
            .flat_map(|&v| bf16::from_f32(v).to_bits().to_le_bytes())
            .collect();
        Ok(WireTensor {
            name,
            dtype: DType::Bf16,
            shape,
            data,
        })
    }

    /// An `i64` tensor.
    pub fn from_i64(
        name: impl Into<String>,
        shape: Vec<usize>,
        values: &[i64],
    ) -> Result<Self, ProtocolError> {
        let name = name.into();
        check_count(&name, &shape, values.len())?;
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Ok(WireTensor {
            name,
            dtype: DType::I64,
            shape,
            data,
        })
    }

    /// A `u8` tensor (for example raw camera pixels).
    pub fn from_u8(
        name: impl Into<String>,
        shape: Vec<usize>,
        values: Vec<u8>,
    ) -> Result<Self, ProtocolError> {
        let name = name.into();
        check_count(&name, &shape, values.len())?;
        Ok(WireTensor {
            name,
            dtype: DType::U8,
            shape,
            data: values,
        })
    }

    /// A `bool` tensor (for example a past-action mask), one byte per element.
    pub fn from_bool(
        name: impl Into<String>,
        shape: Vec<usize>,
        values: &[bool],
    ) -> Result<Self, ProtocolError> {
        let name = name.into();
        check_count(&name, &shape, values.len())?;
        Ok(WireTensor {
            name,
            dtype: DType::Bool,
            shape,
            data: values.iter().map(|&b| u8::from(b)).collect(),
        })
    }

    /// Number of elements (product of the shape, saturated at `usize::MAX`).
    pub fn numel(&self) -> usize {
        self.shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .unwrap_or(usize::MAX)
    }

    /// Checks that `data.len()` is exactly shape × dtype size.
    pub fn validate(&self) -> Result<(), ProtocolError> {
        let shape: Vec<u64> = self.shape.iter().map(|&d| d as u64).collect();
        let expected = checked_nbytes(self.dtype, &shape).ok_or(ProtocolError::ShapeOverflow {
            name: self.name.clone(),
            shape: shape.clone(),
            dtype: self.dtype,
        })?;
        let actual = self.data.len() as u64;
        if expected != actual {
            return Err(ProtocolError::TensorByteLength {
                name: self.name.clone(),
                expected,
                actual,
            });
        }
        Ok(())
    }

    /// The elements as `f32`, converting from `f32`, `bf16` or `f16`.
    pub fn to_f32(&self) -> Result<Vec<f32>, ProtocolError> {
        self.validate()?;
        let out = match self.dtype {
            DType::F32 => self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            DType::Bf16 => self
                .data
                .chunks_exact(2)
                .map(|c| bf16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
                .collect(),
            DType::F16 => self
                .data
                .chunks_exact(2)
                .map(|c| f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
                .collect(),
            got => {
                return Err(ProtocolError::WrongDType {
                    name: self.name.clone(),
                    expected: "f32, bf16 or f16",
                    got,
                })
            }
        };
        Ok(out)
    }

    /// The elements as `i64`, converting from `i64` or `i32`.
    pub fn to_i64(&self) -> Result<Vec<i64>, ProtocolError> {
        self.validate()?;
        let out = match self.dtype {
            DType::I64 => self
                .data
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
            DType::I32 => self
                .data
                .chunks_exact(4)
                .map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect(),
            got => {
                return Err(ProtocolError::WrongDType {
                    name: self.name.clone(),
                    expected: "i64 or i32",
                    got,
                })
            }
        };
        Ok(out)
    }

    /// The elements as `bool`, from a `bool` or `u8` tensor (nonzero is true).
    pub fn to_bool(&self) -> Result<Vec<bool>, ProtocolError> {
        self.validate()?;
        match self.dtype {
            DType::Bool | DType::U8 => Ok(self.data.iter().map(|&b| b != 0).collect()),
            got => Err(ProtocolError::WrongDType {
                name: self.name.clone(),
                expected: "bool or u8",
                got,
            }),
        }
    }
}

/// The tensor called `name`, or [`ProtocolError::MissingTensor`].
pub fn find<'t>(tensors: &'t [WireTensor], name: &str) -> Result<&'t WireTensor, ProtocolError> {
    tensors
        .iter()
        .find(|t| t.name == name)
        .ok_or_else(|| ProtocolError::MissingTensor {
            name: name.to_owned(),
        })
}

/// Removes and returns the tensor called `name`, or [`ProtocolError::MissingTensor`].
pub fn take(tensors: &mut Vec<WireTensor>, name: &str) -> Result<WireTensor, ProtocolError> {
    match tensors.iter().position(|t| t.name == name) {
        Some(i) => Ok(tensors.swap_remove(i)),
        None => Err(ProtocolError::MissingTensor {
            name: name.to_owned(),
        }),
    }
}

fn check_count(name: &str, shape: &[usize], values: usize) -> Result<(), ProtocolError> {
    let elements = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
    if elements == Some(values) {
        return Ok(());
    }
    Err(ProtocolError::ValueCount {
        name: name.to_owned(),
        shape: shape.to_vec(),
        elements: elements.unwrap_or(usize::MAX),
        values,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_names_and_sizes() {
        let names: Vec<&str> = DType::ALL.iter().map(|d| d.as_str()).collect();
        assert_eq!(names, ["f32", "bf16", "f16", "i64", "i32", "u8", "bool"]);
        for d in DType::ALL {
            assert_eq!(DType::from_name(d.as_str()), Some(d));
            let bytes = rmp_serde::to_vec_named(&d).unwrap();
            assert_eq!(&bytes[1..], d.as_str().as_bytes());
        }
        assert_eq!(DType::from_name("F32"), None);
        let sizes: Vec<usize> = DType::ALL.iter().map(|d| d.size_bytes()).collect();
        assert_eq!(sizes, [4, 2, 2, 8, 4, 1, 1]);
    }

    #[test]
    fn f32_tensor_is_little_endian_and_round_trips() {
        let t = WireTensor::from_f32("x", vec![2, 2], &[1.0, -2.5, 0.0, 3.25]).unwrap();
        assert_eq!(t.numel(), 4);
        assert_eq!(&t.data[0..4], &[0x00, 0x00, 0x80, 0x3f]);
        assert_eq!(t.to_f32().unwrap(), [1.0, -2.5, 0.0, 3.25]);
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        // 1 + 2^-8 is exactly halfway between bf16 1.0 (0x3f80, even) and 0x3f81: stays 0x3f80.
        // 1 + 2^-7 + 2^-8 is halfway between 0x3f81 (odd) and 0x3f82: goes up to 0x3f82.
        // 1 + 2^-8 + 2^-20 is just above halfway: goes up to 0x3f81.
        let values = [
            f32::from_bits(0x3f80_8000),
            f32::from_bits(0x3f81_8000),
            f32::from_bits(0x3f80_8008),
            f32::from_bits(0x3f80_7fff),
        ];
        let t = WireTensor::from_f32_as_bf16("x", vec![4], &values).unwrap();
        let bits: Vec<u16> = t
            .data
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        assert_eq!(bits, [0x3f80, 0x3f82, 0x3f81, 0x3f80]);
        let back = t.to_f32().unwrap();
        assert_eq!(back[0], 1.0);
        assert_eq!(back[1], 1.0 + 2.0 * 2f32.powi(-7));
        let nan = WireTensor::from_f32_as_bf16("n", vec![1], &[f32::NAN]).unwrap();
        assert!(nan.to_f32().unwrap()[0].is_nan());
    }

    #[test]
    fn f16_and_i32_widen_on_access() {
        let h = f16::from_f32(0.5).to_bits().to_le_bytes();
        let t = WireTensor::new("h", DType::F16, vec![1], h.to_vec()).unwrap();
        assert_eq!(t.to_f32().unwrap(), [0.5]);
        let mut data = Vec::new();
        for v in [-3i32, 7] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        let t = WireTensor::new("i", DType::I32, vec![2], data).unwrap();
        assert_eq!(t.to_i64().unwrap(), [-3, 7]);
        let t = WireTensor::from_i64("ids", vec![3], &[i64::MIN, 0, i64::MAX]).unwrap();
        assert_eq!(t.to_i64().unwrap(), [i64::MIN, 0, i64::MAX]);
    }

    #[test]
    fn accessors_reject_other_dtypes() {
        let t = WireTensor::from_i64("ids", vec![1], &[1]).unwrap();
        assert!(matches!(
            t.to_f32(),
            Err(ProtocolError::WrongDType {
                got: DType::I64,
                ..
            })
        ));
        let t = WireTensor::from_f32("x", vec![1], &[1.0]).unwrap();
        assert!(matches!(
            t.to_i64(),
            Err(ProtocolError::WrongDType {
                got: DType::F32,
                ..
            })
        ));
        assert!(t.to_bool().is_err());
        let m = WireTensor::from_bool("m", vec![3], &[true, false, true]).unwrap();
        assert_eq!(m.to_bool().unwrap(), [true, false, true]);
    }

    #[test]
    fn byte_length_must_match_shape_and_dtype() {
        assert_eq!(
            WireTensor::new("x", DType::F32, vec![2, 3], vec![0; 23]),
            Err(ProtocolError::TensorByteLength {
                name: "x".into(),
                expected: 24,
                actual: 23
            })
        );
        assert!(WireTensor::new("x", DType::F32, vec![2, 0, 3], vec![]).is_ok());
        let mut t = WireTensor::from_f32("x", vec![2], &[1.0, 2.0]).unwrap();
        t.data.pop();
        assert!(matches!(
            t.to_f32(),
            Err(ProtocolError::TensorByteLength { .. })
        ));
        assert!(matches!(
            WireTensor::new("big", DType::I64, vec![1 << 40, 1 << 30], vec![]),
            Err(ProtocolError::ShapeOverflow { .. })
        ));
        assert!(matches!(
            WireTensor::from_f32("x", vec![3], &[1.0]),
            Err(ProtocolError::ValueCount {
                elements: 3,
                values: 1,
                ..
            })
        ));
        assert!(matches!(
            WireTensor::from_f32("x", vec![usize::MAX, 2], &[]),
            Err(ProtocolError::ValueCount {
                elements: usize::MAX,
                ..
            })
        ));
    }

    #[test]
    fn find_and_take_report_missing_tensors() {
        let mut ts = vec![
            WireTensor::from_f32("a", vec![1], &[1.0]).unwrap(),
            WireTensor::from_f32("b", vec![1], &[2.0]).unwrap(),
        ];
        assert_eq!(find(&ts, "b").unwrap().to_f32().unwrap(), [2.0]);
        assert_eq!(
            find(&ts, "c"),
            Err(ProtocolError::MissingTensor { name: "c".into() })
        );
        assert_eq!(take(&mut ts, "a").unwrap().name, "a");
        assert_eq!(ts.len(), 1);
        assert!(take(&mut ts, "a").is_err());
    }
}
