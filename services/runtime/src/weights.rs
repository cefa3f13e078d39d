//! Checkpoint weights: memory-mapped safetensors, read by vla_foundry's own key names.
//!
//! A [`WeightFile`] maps `model.safetensors` without reading it; [`Weights`] is a view with a key
//! prefix, so a loader reads `blocks.0.ln1.weight` under `vision_language_backbone._model.vit.`
//! and the loading code doubles as the weight map. Tensors stored as f32, bf16 or f16 are
//! converted to f32 at load. Every lookup checks the shape the config implies and names the
//! full key when it fails, because a wrong checkpoint must be a clear error, not garbage
//! actions.

use std::path::{Path, PathBuf};
use std::rc::Rc;

use half::{bf16, f16};
use memmap2::Mmap;
use safetensors::{Dtype, SafeTensors};

use crate::{Result, RuntimeError};

/// A memory-mapped safetensors file.
pub struct WeightFile {
    path: PathBuf,
    mmap: Mmap,
}

impl WeightFile {
    /// Maps `path` read-only.
    pub fn open(path: &Path) -> Result<Self> {
        let io = |source| RuntimeError::Io {
            path: path.to_owned(),
            source,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        // SAFETY: the mapping is read-only and lives as long as `self`; a checkpoint truncated
        // by another process while mapped is outside what any safetensors reader can defend
        // against, and the header is validated by the parser before any tensor is touched.
        let mmap = unsafe { Mmap::map(&file) }.map_err(io)?;
        Ok(WeightFile {
            path: path.to_owned(),
            mmap,
        })
    }

    /// Parses the header and returns the root view (empty prefix).
    pub fn weights(&self) -> Result<Weights<'_>> {
        let tensors =
            SafeTensors::deserialize(&self.mmap).map_err(|e| RuntimeError::Safetensors {
                path: self.path.clone(),
                message: e.to_string(),
            })?;
        Ok(Weights {
            tensors: Rc::new(tensors),
            prefix: String::new(),
        })
    }
}

/// A prefixed view of a checkpoint's tensors.
#[derive(Clone)]
pub struct Weights<'a> {
    tensors: Rc<SafeTensors<'a>>,
    prefix: String,
}

impl<'a> Weights<'a> {
    /// The view under `prefix.` (dots are added between segments).
    pub fn pp(&self, segment: impl AsRef<str>) -> Weights<'a> {
        Weights {
            tensors: Rc::clone(&self.tensors),
            prefix: format!("{}{}.", self.prefix, segment.as_ref()),
        }
    }

    /// The full key of `name` under this view.
    pub fn key(&self, name: &str) -> String {
        format!("{}{}", self.prefix, name)
    }

    /// Whether `name` exists under this view.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.tensor(&self.key(name)).is_ok()
    }

    /// The stored shape of `name`.
    pub fn shape(&self, name: &str) -> Result<Vec<usize>> {
        let key = self.key(name);
        let view = self
            .tensors
            .tensor(&key)
            .map_err(|_| RuntimeError::MissingTensor { key })?;
        Ok(view.shape().to_vec())
    }

    /// Reads `name` as f32, checking that its shape is `expected`.
    pub fn get(&self, name: &str, expected: &[usize]) -> Result<Vec<f32>> {
        let key = self.key(name);
        let view = self
            .tensors
            .tensor(&key)
            .map_err(|_| RuntimeError::MissingTensor { key: key.clone() })?;
        if view.shape() != expected {
            return Err(RuntimeError::ShapeMismatch {
                key,
                expected: expected.to_vec(),
                actual: view.shape().to_vec(),
            });
        }
        to_f32(&key, view.dtype(), view.data())
    }

    /// Reads `name` as f32 with whatever shape it has.
    pub fn get_any(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let shape = self.shape(name)?;
        let data = self.get(name, &shape)?;
        Ok((shape, data))
    }

    /// Reads an integer tensor (i64, i32 or u8) as i64, with its shape.
    pub fn get_i64(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
        let key = self.key(name);
        let view = self
            .tensors
            .tensor(&key)
            .map_err(|_| RuntimeError::MissingTensor { key: key.clone() })?;
        let bytes = view.data();
        let data = match view.dtype() {
            Dtype::I64 => bytes
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect(),
            Dtype::I32 => bytes
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
                .collect(),
            Dtype::U8 | Dtype::BOOL => bytes.iter().map(|&b| b as i64).collect(),
            other => {
                return Err(RuntimeError::UnsupportedDtype {
                    key,
                    dtype: format!("{other:?} (expected an integer or bool tensor)"),
                })
            }
        };
        Ok((view.shape().to_vec(), data))
    }

    /// Every key in the file (for diagnostics and converters).
    pub fn keys(&self) -> Vec<String> {
        self.tensors
            .names()
            .into_iter()
            .map(str::to_owned)
            .collect()
    }
}

fn to_f32(key: &str, dtype: Dtype, bytes: &[u8]) -> Result<Vec<f32>> {
    let out = match dtype {
        Dtype::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::BF16 => bytes
            .chunks_exact(2)
            .map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::F16 => bytes
            .chunks_exact(2)
            .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        other => {
            return Err(RuntimeError::UnsupportedDtype {
                key: key.to_owned(),
                dtype: format!("{other:?}"),
            })
        }
    };
    Ok(out)
}

/// Storage precision for [`write_safetensors`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreAs {
    /// 4 bytes per weight, exact.
    F32,
    /// 2 bytes per weight, rounded to nearest even.
    Bf16,
}

/// Tensor values the runtime reads and writes besides weights: activations and integer ids.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    /// Activations.
    F32(Vec<f32>),
    /// Token ids, timesteps.
    I64(Vec<i64>),
}

/// One named tensor to write.
#[derive(Clone, Debug)]
pub struct NamedTensor {
    /// Full key.
    pub name: String,
    /// Row-major shape.
    pub shape: Vec<usize>,
    /// Values; `shape.iter().product()` of them.
    pub data: TensorData,
}

impl NamedTensor {
    /// An f32 tensor.
    pub fn f32(name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) -> Self {
        NamedTensor {
            name: name.into(),
            shape,
            data: TensorData::F32(data),
        }
    }
}

/// Writes tensors to `path` as safetensors, through a temporary file in the same folder that is
/// renamed into place, so an interrupted write never leaves a half-written checkpoint. `store`
/// applies to f32 tensors; integer tensors are written as i64.
pub fn write_safetensors(path: &Path, tensors: &[NamedTensor], store: StoreAs) -> Result<()> {
    let write_err = |message: String| RuntimeError::Write {
        path: path.to_owned(),
        message,
    };
    let encoded: Vec<(String, Vec<usize>, Dtype, Vec<u8>)> = tensors
        .iter()
        .map(|t| {
            let (dtype, bytes) = match (&t.data, store) {
                (TensorData::F32(v), StoreAs::F32) => {
                    (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
                (TensorData::F32(v), StoreAs::Bf16) => (
                    Dtype::BF16,
                    v.iter()
                        .flat_map(|x| bf16::from_f32(*x).to_le_bytes())
                        .collect(),
                ),
                (TensorData::I64(v), _) => {
                    (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect())
                }
            };
            (t.name.clone(), t.shape.clone(), dtype, bytes)
        })
        .collect();
    let views = encoded
        .iter()
        .map(|(name, shape, dtype, bytes)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes)
                .map(|view| (name.clone(), view))
                .map_err(|e| write_err(format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let tmp = path.with_extension("safetensors.partial");
    safetensors::serialize_to_file(views, None, &tmp).map_err(|e| write_err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| write_err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_tensors_read_back_with_shape_checks_and_prefixes() {
        let dir = std::env::temp_dir().join(format!("vla-weights-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("w.safetensors");
        let values = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5];
        let tensors = vec![
            NamedTensor::f32("a.b.weight", vec![2, 3], values.clone()),
            NamedTensor {
                name: "ids".into(),
                shape: vec![2],
                data: TensorData::I64(vec![-3, 1 << 40]),
            },
        ];
        write_safetensors(&path, &tensors, StoreAs::Bf16).unwrap();
        let file = WeightFile::open(&path).unwrap();
        let root = file.weights().unwrap();
        let view = root.pp("a").pp("b");
        assert_eq!(view.get("weight", &[2, 3]).unwrap(), values);
        assert_eq!(root.get_i64("ids").unwrap(), (vec![2], vec![-3, 1 << 40]));
        match view.get("weight", &[3, 2]) {
            Err(RuntimeError::ShapeMismatch { key, .. }) => assert_eq!(key, "a.b.weight"),
            other => panic!("expected a shape mismatch, got {:?}", other.map(|_| ())),
        }
        assert!(matches!(
            view.get("bias", &[3]),
            Err(RuntimeError::MissingTensor { key }) if key == "a.b.bias"
        ));
        std::fs::remove_dir_all(&dir).ok();
    }
}
