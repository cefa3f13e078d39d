//! Checkpoint weights: memory-mapped safetensors, read by vla_foundry's own key names.
//!
//! A [`WeightFile`] maps `model.safetensors` without reading it; [`Weights`] is a view with a key
//! prefix, so a loader reads `blocks.0.ln1.weight` under `vision_language_backbone._model.vit.`
//! and the loading code doubles as the weight map. Tensors stored as f32, bf16 or f16 are
//! converted to f32 by [`Weights::get`]; [`Weights::get_bf16`] reads bf16 tensors as they are
//! (no f32 round trip) and rounds f32/f16 ones to nearest even. Every lookup checks the shape
//! the config implies and names the full key when it fails, because a wrong checkpoint must be
//! a clear error, not garbage actions.
//!
//! The view also carries the [`Precision`] the model is being loaded in (and, optionally, the
//! bf16 kernel to pack for), so every loader keeps its signature and `Linear::load` decides how
//! to hold its weight from the view alone.
//!
//! **Memory.** Pages of a mapped file that a process has read count in its resident set (and
//! its peak, `VmHWM`) until they are unmapped. Once a tensor of at least [`RELEASE_MIN_BYTES`]
//! has been copied or packed out of the mapping, its pages are handed back with
//! `madvise(MADV_DONTNEED)`, so loading a 3.7 GB bf16 checkpoint into 3.7 GB of packed weights
//! peaks near 3.7 GB rather than twice that. The pages stay in the page cache; reading the
//! tensor again simply maps them back.

use std::path::{Path, PathBuf};
use std::rc::Rc;

use half::{bf16, f16};
use memmap2::Mmap;
use safetensors::{Dtype, SafeTensors};

use crate::precision::{bf16_kernel, KernelKind, Precision};
use crate::{Result, RuntimeError};

/// Tensors at least this large have their mapped pages released once read.
pub const RELEASE_MIN_BYTES: usize = 1 << 20;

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

    /// Parses the header and returns the root view (empty prefix), in f32.
    pub fn weights(&self) -> Result<Weights<'_>> {
        self.weights_with(Precision::F32)
    }

    /// Parses the header and returns the root view for loading a model in `precision`.
    /// Also tunes the allocator for forward passes ([`crate::alloc::keep_freed_buffers`]).
    pub fn weights_with(&self, precision: Precision) -> Result<Weights<'_>> {
        crate::alloc::keep_freed_buffers();
        let tensors =
            SafeTensors::deserialize(&self.mmap).map_err(|e| RuntimeError::Safetensors {
                path: self.path.clone(),
                message: e.to_string(),
            })?;
        Ok(Weights {
            tensors: Rc::new(tensors),
            prefix: String::new(),
            precision,
            kernel: None,
            map: Some(&self.mmap),
        })
    }
}

/// A prefixed view of a checkpoint's tensors, with the precision the model is loaded in.
#[derive(Clone)]
pub struct Weights<'a> {
    tensors: Rc<SafeTensors<'a>>,
    prefix: String,
    precision: Precision,
    kernel: Option<KernelKind>,
    map: Option<&'a Mmap>,
}

impl<'a> Weights<'a> {
    /// The view under `prefix.` (dots are added between segments).
    pub fn pp(&self, segment: impl AsRef<str>) -> Weights<'a> {
        Weights {
            tensors: Rc::clone(&self.tensors),
            prefix: format!("{}{}.", self.prefix, segment.as_ref()),
            precision: self.precision,
            kernel: self.kernel,
            map: self.map,
        }
    }

    /// The precision loaders build layers for.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The same view, loading in `precision`.
    pub fn with_precision(&self, precision: Precision) -> Weights<'a> {
        Weights {
            precision,
            ..self.clone()
        }
    }

    /// The same view, packing bf16 layers for `kind` instead of the process default
    /// ([`bf16_kernel`]). Errors when `kind` cannot run on this machine.
    pub fn with_kernel(&self, kind: KernelKind) -> Result<Weights<'a>> {
        if !vla_kernels::available_kernels().contains(&kind) {
            return Err(RuntimeError::config(
                "kernel",
                format!(
                    "bf16 kernel `{kind}` cannot run on this machine: {}",
                    vla_kernels::detection_report().replace('\n', "; ")
                ),
            ));
        }
        Ok(Weights {
            kernel: Some(kind),
            ..self.clone()
        })
    }

    /// The kernel bf16 layers loaded from this view are packed for.
    pub fn kernel(&self) -> Result<KernelKind> {
        match self.kernel {
            Some(kind) => Ok(kind),
            None => bf16_kernel(),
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

    /// The stored dtype of `name`.
    pub fn dtype(&self, name: &str) -> Result<Dtype> {
        let key = self.key(name);
        let view = self
            .tensors
            .tensor(&key)
            .map_err(|_| RuntimeError::MissingTensor { key })?;
        Ok(view.dtype())
    }

    /// The tensor `name` with its shape checked against `expected`: (full key, dtype, bytes).
    fn checked(&self, name: &str, expected: &[usize]) -> Result<(String, Dtype, &'a [u8])> {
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
        Ok((key, view.dtype(), view.data()))
    }

    /// Reads `name` as f32, checking that its shape is `expected`.
    pub fn get(&self, name: &str, expected: &[usize]) -> Result<Vec<f32>> {
        let (key, dtype, bytes) = self.checked(name, expected)?;
        let out = to_f32(&key, dtype, bytes);
        self.release(bytes);
        out
    }

    /// Reads `name` as bf16, checking that its shape is `expected`: bf16 tensors are copied as
    /// stored, f32 and f16 ones rounded to nearest even (bit-identical to torch's cast).
    pub fn get_bf16(&self, name: &str, expected: &[usize]) -> Result<Vec<bf16>> {
        self.with_bf16(name, expected, <[bf16]>::to_vec)
    }

    /// Runs `f` on the bf16 values of `name` (shape checked against `expected`), borrowing them
    /// straight from the mapping when the file stores bf16 at 2-byte alignment on a
    /// little-endian machine, else on a converted copy; releases the tensor's pages afterwards.
    pub(crate) fn with_bf16<R>(
        &self,
        name: &str,
        expected: &[usize],
        f: impl FnOnce(&[bf16]) -> R,
    ) -> Result<R> {
        let (key, dtype, bytes) = self.checked(name, expected)?;
        let out = match dtype {
            Dtype::BF16 => match borrow_bf16(bytes) {
                Some(values) => f(values),
                None => f(&bytes
                    .chunks_exact(2)
                    .map(|c| bf16::from_le_bytes([c[0], c[1]]))
                    .collect::<Vec<_>>()),
            },
            Dtype::F32 | Dtype::F16 => {
                let wide = to_f32(&key, dtype, bytes)?;
                f(&wide.iter().map(|&x| bf16::from_f32(x)).collect::<Vec<_>>())
            }
            other => {
                return Err(RuntimeError::UnsupportedDtype {
                    key,
                    dtype: format!("{other:?}"),
                })
            }
        };
        self.release(bytes);
        Ok(out)
    }

    /// Hands the mapped pages under `bytes` back to the kernel when they are worth a system call.
    fn release(&self, bytes: &[u8]) {
        let Some(map) = self.map else { return };
        if bytes.len() < RELEASE_MIN_BYTES {
            return;
        }
        let offset = (bytes.as_ptr() as usize).wrapping_sub(map.as_ptr() as usize);
        if offset > map.len() || bytes.len() > map.len() - offset {
            return;
        }
        #[cfg(unix)]
        {
            // SAFETY: `map` is a read-only shared mapping of a file. MADV_DONTNEED on such a
            // mapping only drops this process's page-table entries; the next access maps the
            // file's pages again, so every live borrow of the mapping keeps reading the same
            // bytes (the assumption of mapping the file at all: nobody rewrites it meanwhile).
            // memmap2 rounds the start down to a page; neighbouring tensors that share those
            // pages are re-read on demand the same way. Failure only means the pages stay.
            let _ = unsafe {
                map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, offset, bytes.len())
            };
        }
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

/// The stored bytes as bf16 values without a copy, when their address is 2-byte aligned and the
/// machine is little-endian (safetensors is little-endian).
fn borrow_bf16(bytes: &[u8]) -> Option<&[bf16]> {
    if cfg!(target_endian = "big") {
        return None;
    }
    // SAFETY: bf16 is a `repr(transparent)` u16, for which every bit pattern is valid; align_to
    // only yields the correctly aligned middle part of the slice.
    let (head, mid, tail) = unsafe { bytes.align_to::<bf16>() };
    (head.is_empty() && tail.is_empty()).then_some(mid)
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

/// A tensor for [`write_safetensors_streamed`]: its values are made only when the writer
/// reaches it.
pub struct StreamedTensor<'a> {
    /// Full key.
    pub name: String,
    /// Row-major shape.
    pub shape: Vec<usize>,
    /// Produces the `shape.iter().product()` values.
    pub make: Box<dyn Fn() -> Vec<f32> + Sync + 'a>,
}

struct StreamedView<'a, 'b> {
    tensor: &'b StreamedTensor<'a>,
    store: StoreAs,
    on_done: &'b (dyn Fn(usize) + Sync),
}

impl safetensors::tensor::View for &StreamedView<'_, '_> {
    fn dtype(&self) -> Dtype {
        match self.store {
            StoreAs::F32 => Dtype::F32,
            StoreAs::Bf16 => Dtype::BF16,
        }
    }

    fn shape(&self) -> &[usize] {
        &self.tensor.shape
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        let values = (self.tensor.make)();
        let bytes = match self.store {
            StoreAs::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            StoreAs::Bf16 => values
                .iter()
                .flat_map(|v| bf16::from_f32(*v).to_le_bytes())
                .collect(),
        };
        (self.on_done)(values.len());
        std::borrow::Cow::Owned(bytes)
    }

    fn data_len(&self) -> usize {
        let n: usize = self.tensor.shape.iter().product();
        n * match self.store {
            StoreAs::F32 => 4,
            StoreAs::Bf16 => 2,
        }
    }
}

/// Writes tensors whose values are generated one at a time as the file is written, so a
/// multi-gigabyte checkpoint never holds more than its largest tensor in memory. `progress`
/// gets the number of values written so far. Same temporary-file-then-rename as
/// [`write_safetensors`].
pub fn write_safetensors_streamed(
    path: &Path,
    tensors: &[StreamedTensor],
    store: StoreAs,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<()> {
    let write_err = |p: &Path, message: String| RuntimeError::Write {
        path: p.to_owned(),
        message,
    };
    let done = std::sync::atomic::AtomicUsize::new(0);
    let on_done = |n: usize| progress(done.fetch_add(n, std::sync::atomic::Ordering::Relaxed) + n);
    let views: Vec<StreamedView> = tensors
        .iter()
        .map(|tensor| StreamedView {
            tensor,
            store,
            on_done: &on_done,
        })
        .collect();
    let tmp = path.with_extension("safetensors.partial");
    let named = views.iter().map(|v| (v.tensor.name.clone(), v));
    safetensors::serialize_to_file(named, None, &tmp)
        .map_err(|e| write_err(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| write_err(path, e.to_string()))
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

    #[test]
    fn bf16_reads_keep_stored_bits_round_f32_to_nearest_even_and_survive_page_release() {
        let dir = std::env::temp_dir().join(format!("vla-weights-bf16-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // Large enough (2 MiB in f32) that reading it releases its pages.
        let n = RELEASE_MIN_BYTES / 2;
        let values: Vec<f32> = (0..n).map(|i| (i as f32 * 0.618_034).sin() * 3.0).collect();
        let rounded: Vec<bf16> = values.iter().map(|&x| bf16::from_f32(x)).collect();
        for store in [StoreAs::F32, StoreAs::Bf16] {
            let path = dir.join(format!("{store:?}.safetensors"));
            let tensors = vec![NamedTensor::f32("w", vec![n], values.clone())];
            write_safetensors(&path, &tensors, store).unwrap();
            let file = WeightFile::open(&path).unwrap();
            let root = file.weights_with(Precision::Bf16).unwrap();
            assert_eq!(root.precision(), Precision::Bf16);
            assert_eq!(root.pp("x").precision(), Precision::Bf16);
            for _ in 0..2 {
                assert_eq!(root.get_bf16("w", &[n]).unwrap(), rounded, "{store:?}");
            }
            let wide = root.get("w", &[n]).unwrap();
            match store {
                StoreAs::F32 => assert_eq!(wide, values),
                StoreAs::Bf16 => assert!(wide.iter().zip(&rounded).all(|(a, b)| *a == b.to_f32())),
            }
            assert!(matches!(
                root.get_bf16("w", &[n + 1]),
                Err(RuntimeError::ShapeMismatch { .. })
            ));
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
