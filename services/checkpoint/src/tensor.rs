//! Named tensors as this crate hands them out: [`Dtype`], [`TensorData`] and [`StateDict`].
//!
//! A `TensorData` owns contiguous, row-major, little-endian bytes (the layout both safetensors
//! and the runtime's loaders expect), so nothing downstream deals with torch strides or storage
//! sharing. A `StateDict` keeps the checkpoint's insertion order, which is the order torch wrote
//! the parameters in (spec/vat.md §8 notes it follows the training class), and refuses duplicate
//! names. Reading `.pt` files lives in `torch.rs`; writing in `safetensors_out.rs`.

use std::collections::HashMap;
use std::fmt;

use crate::CheckpointError;

/// Element type of a tensor: the dtypes of the `torch.*Storage` classes this crate reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dtype {
    /// IEEE binary32 (`torch.float32`, `FloatStorage`).
    F32,
    /// IEEE binary64 (`torch.float64`, `DoubleStorage`).
    F64,
    /// IEEE binary16 (`torch.float16`, `HalfStorage`).
    F16,
    /// bfloat16 (`torch.bfloat16`, `BFloat16Storage`).
    BF16,
    /// Signed 64-bit (`torch.int64`, `LongStorage`).
    I64,
    /// Signed 32-bit (`torch.int32`, `IntStorage`).
    I32,
    /// Signed 16-bit (`torch.int16`, `ShortStorage`).
    I16,
    /// Signed 8-bit (`torch.int8`, `CharStorage`).
    I8,
    /// Unsigned 8-bit (`torch.uint8`, `ByteStorage`).
    U8,
    /// Boolean, one byte per element (`torch.bool`, `BoolStorage`).
    Bool,
}

impl Dtype {
    /// Bytes per element.
    pub fn size_in_bytes(self) -> usize {
        match self {
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F16 | Dtype::BF16 | Dtype::I16 => 2,
            Dtype::I8 | Dtype::U8 | Dtype::Bool => 1,
        }
    }

    /// The dtype stored by a `torch.<name>` storage class (`FloatStorage` → F32), if supported.
    pub fn from_storage_name(name: &str) -> Option<Dtype> {
        Some(match name {
            "FloatStorage" => Dtype::F32,
            "DoubleStorage" => Dtype::F64,
            "HalfStorage" => Dtype::F16,
            "BFloat16Storage" => Dtype::BF16,
            "LongStorage" => Dtype::I64,
            "IntStorage" => Dtype::I32,
            "ShortStorage" => Dtype::I16,
            "CharStorage" => Dtype::I8,
            "ByteStorage" => Dtype::U8,
            "BoolStorage" => Dtype::Bool,
            _ => return None,
        })
    }
}

impl fmt::Display for Dtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            Dtype::F32 => "F32",
            Dtype::F64 => "F64",
            Dtype::F16 => "F16",
            Dtype::BF16 => "BF16",
            Dtype::I64 => "I64",
            Dtype::I32 => "I32",
            Dtype::I16 => "I16",
            Dtype::I8 => "I8",
            Dtype::U8 => "U8",
            Dtype::Bool => "BOOL",
        };
        f.write_str(s)
    }
}

/// One tensor: dtype, shape and contiguous row-major little-endian bytes.
///
/// Invariant when produced by this crate: `data.len() == shape.iter().product() * dtype size`
/// (a zero-size dimension gives empty `data`). Code that builds one by hand can check it with
/// [`TensorData::validate`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorData {
    /// Element type.
    pub dtype: Dtype,
    /// Dimensions, outermost first; empty for a scalar.
    pub shape: Vec<usize>,
    /// `numel * dtype.size_in_bytes()` bytes, row-major, little-endian.
    pub data: Vec<u8>,
}

impl TensorData {
    /// Number of elements (product of the shape; 1 for a scalar).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Checks that `data` has exactly the length implied by dtype and shape.
    pub fn validate(&self, name: &str) -> Result<(), CheckpointError> {
        let expected = self
            .shape
            .iter()
            .try_fold(self.dtype.size_in_bytes() as u64, |acc, &d| {
                acc.checked_mul(d as u64)
            });
        match expected {
            Some(n) if n == self.data.len() as u64 => Ok(()),
            other => Err(CheckpointError::TensorDataLength {
                tensor: name.to_string(),
                dtype: self.dtype.to_string(),
                shape: self.shape.clone(),
                expected: other.unwrap_or(u64::MAX),
                actual: self.data.len() as u64,
            }),
        }
    }

    /// The elements as f32, converting from F32, F16, BF16 or F64 (the runtime computes in f32).
    pub fn to_f32_vec(&self) -> Result<Vec<f32>, CheckpointError> {
        let unsupported = || CheckpointError::UnsupportedConversion {
            dtype: self.dtype.to_string(),
            target: "f32",
        };
        let out = match self.dtype {
            Dtype::F32 => self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F16 => self
                .data
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => self
                .data
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::F64 => self
                .data
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b) as f32
                })
                .collect(),
            _ => return Err(unsupported()),
        };
        Ok(out)
    }
}

/// Named tensors in insertion order, with unique names.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct StateDict {
    tensors: Vec<(String, TensorData)>,
    index: HashMap<String, usize>,
}

impl StateDict {
    /// An empty state dict.
    pub fn new() -> Self {
        Self::default()
    }

    /// Builds a state dict from pairs, rejecting duplicate names.
    pub fn from_pairs(pairs: Vec<(String, TensorData)>) -> Result<Self, CheckpointError> {
        let mut dict = StateDict::new();
        for (name, tensor) in pairs {
            dict.insert(name, tensor)?;
        }
        Ok(dict)
    }

    /// Appends a tensor; a name already present is an error.
    pub fn insert(&mut self, name: String, tensor: TensorData) -> Result<(), CheckpointError> {
        if self.index.contains_key(&name) {
            return Err(CheckpointError::DuplicateTensor { name });
        }
        self.index.insert(name.clone(), self.tensors.len());
        self.tensors.push((name, tensor));
        Ok(())
    }

    /// The tensor called `name`.
    pub fn get(&self, name: &str) -> Option<&TensorData> {
        let &i = self.index.get(name)?;
        self.tensors.get(i).map(|(_, t)| t)
    }

    /// Whether a tensor called `name` exists.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Names in insertion order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.iter().map(|(n, _)| n.as_str())
    }

    /// `(name, tensor)` pairs in insertion order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &TensorData)> {
        self.tensors.iter().map(|(n, t)| (n.as_str(), t))
    }

    /// Total tensor bytes.
    pub fn total_bytes(&self) -> u64 {
        self.tensors.iter().map(|(_, t)| t.data.len() as u64).sum()
    }

    /// Gives up the pairs, in insertion order.
    pub fn into_pairs(self) -> Vec<(String, TensorData)> {
        self.tensors
    }

    /// Renames every tensor to `prefix + name` (e.g. to namespace a component before a merge).
    pub fn with_prefix(self, prefix: &str) -> Result<StateDict, CheckpointError> {
        let pairs = self
            .tensors
            .into_iter()
            .map(|(n, t)| (format!("{prefix}{n}"), t))
            .collect();
        StateDict::from_pairs(pairs)
    }

    /// Removes one leading `prefix` from every name that has it; names without it are kept.
    /// Two names that collide afterwards are an error.
    pub fn strip_prefix(self, prefix: &str) -> Result<StateDict, CheckpointError> {
        let pairs = self
            .tensors
            .into_iter()
            .map(|(n, t)| match n.strip_prefix(prefix) {
                Some(rest) => (rest.to_string(), t),
                None => (n, t),
            })
            .collect();
        StateDict::from_pairs(pairs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scalar(v: f32) -> TensorData {
        TensorData {
            dtype: Dtype::F32,
            shape: vec![],
            data: v.to_le_bytes().to_vec(),
        }
    }

    #[test]
    fn insert_rejects_a_name_already_present() {
        let mut d = StateDict::new();
        d.insert("a".into(), scalar(1.0)).unwrap();
        let err = d.insert("a".into(), scalar(2.0)).unwrap_err();
        assert!(matches!(err, CheckpointError::DuplicateTensor { name } if name == "a"));
        assert_eq!(d.len(), 1);
    }

    #[test]
    fn strip_prefix_reports_collisions() {
        let d = StateDict::from_pairs(vec![
            ("module.x".into(), scalar(1.0)),
            ("x".into(), scalar(2.0)),
        ])
        .unwrap();
        assert!(matches!(
            d.strip_prefix("module."),
            Err(CheckpointError::DuplicateTensor { .. })
        ));
    }

    #[test]
    fn validate_catches_wrong_length_and_to_f32_converts_halves() {
        let bad = TensorData {
            dtype: Dtype::F32,
            shape: vec![2],
            data: vec![0; 4],
        };
        assert!(bad.validate("bad").is_err());
        let h = TensorData {
            dtype: Dtype::BF16,
            shape: vec![2],
            data: [half::bf16::from_f32(1.5), half::bf16::from_f32(-2.0)]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        };
        h.validate("h").unwrap();
        assert_eq!(h.to_f32_vec().unwrap(), vec![1.5, -2.0]);
        let i = TensorData {
            dtype: Dtype::I64,
            shape: vec![],
            data: vec![0; 8],
        };
        assert!(i.to_f32_vec().is_err());
    }
}
