//! Writing a [`StateDict`] as a safetensors file, and merging state dicts.
//!
//! In: tensors (already contiguous and little-endian, as `torch.rs` produces them) and optional
//! string metadata. Out: a `model.safetensors` written through the `safetensors` crate. The file
//! is written under a temporary name in the destination folder, flushed to disk, then renamed
//! over the destination, so a crash or a full disk never leaves a half-written model where the
//! runtime would load it. safetensors orders tensors by dtype and name itself; the state dict's
//! order does not survive, which no reader depends on.
//!
//! [`merge`] combines the per-component files of one model (VAT's vision backbone and action
//! head, spec/vat.md §8) into one state dict; a name present twice is an error rather than a
//! silent overwrite.

use std::cell::RefCell;
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use safetensors::View;

use crate::{CheckpointError, Dtype, StateDict, TensorData};

/// Writes `dict` to `path` as safetensors, atomically (temporary file, then rename).
pub fn write_safetensors(
    path: &Path,
    dict: &StateDict,
    metadata: Option<HashMap<String, String>>,
) -> Result<(), CheckpointError> {
    write_safetensors_with_progress(path, dict, metadata, None)
}

/// [`write_safetensors`] with a progress callback, called with `(bytes_done, bytes_total)` of
/// tensor data as tensors are written and once at the end.
pub fn write_safetensors_with_progress(
    path: &Path,
    dict: &StateDict,
    metadata: Option<HashMap<String, String>>,
    progress: Option<&mut dyn FnMut(u64, u64)>,
) -> Result<(), CheckpointError> {
    for (name, t) in dict.iter() {
        t.validate(name)?;
    }
    let total = dict.total_bytes();
    let mut noop = |_: u64, _: u64| {};
    let progress: &mut dyn FnMut(u64, u64) = match progress {
        Some(p) => p,
        None => &mut noop,
    };
    let tracker = RefCell::new(Tracker {
        done: 0,
        total,
        callback: progress,
    });
    let tmp = temp_path(path);
    let result = write_then_rename(path, &tmp, dict, metadata, &tracker);
    if result.is_err() {
        // Best effort: the temporary file may not exist, and the original error matters more.
        let _ = std::fs::remove_file(&tmp);
    }
    result?;
    if let Ok(mut t) = tracker.try_borrow_mut() {
        (t.callback)(total, total);
    }
    Ok(())
}

/// Combines state dicts into one, keeping each dict's order, in the order given; a tensor name
/// that appears in two of them is an error.
pub fn merge(dicts: Vec<StateDict>) -> Result<StateDict, CheckpointError> {
    let mut out = StateDict::new();
    for dict in dicts {
        for (name, tensor) in dict.into_pairs() {
            out.insert(name, tensor)?;
        }
    }
    Ok(out)
}

struct Tracker<'a> {
    done: u64,
    total: u64,
    callback: &'a mut dyn FnMut(u64, u64),
}

/// A tensor as the safetensors crate sees it; reports progress when its bytes are fetched,
/// which `serialize_to_file` does just before writing them.
struct ProgressView<'a, 'b> {
    tensor: &'a TensorData,
    tracker: &'a RefCell<Tracker<'b>>,
}

impl View for ProgressView<'_, '_> {
    fn dtype(&self) -> safetensors::Dtype {
        to_safetensors_dtype(self.tensor.dtype)
    }

    fn shape(&self) -> &[usize] {
        &self.tensor.shape
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        if let Ok(mut t) = self.tracker.try_borrow_mut() {
            let (done, total) = (t.done, t.total);
            (t.callback)(done, total);
            t.done = done + self.tensor.data.len() as u64;
        }
        std::borrow::Cow::Borrowed(&self.tensor.data)
    }

    fn data_len(&self) -> usize {
        self.tensor.data.len()
    }
}

fn to_safetensors_dtype(d: Dtype) -> safetensors::Dtype {
    match d {
        Dtype::F32 => safetensors::Dtype::F32,
        Dtype::F64 => safetensors::Dtype::F64,
        Dtype::F16 => safetensors::Dtype::F16,
        Dtype::BF16 => safetensors::Dtype::BF16,
        Dtype::I64 => safetensors::Dtype::I64,
        Dtype::I32 => safetensors::Dtype::I32,
        Dtype::I16 => safetensors::Dtype::I16,
        Dtype::I8 => safetensors::Dtype::I8,
        Dtype::U8 => safetensors::Dtype::U8,
        Dtype::Bool => safetensors::Dtype::BOOL,
    }
}

/// `.<name>.partial-<pid>-<n>` beside the destination: same folder, so the rename stays on one
/// file system and is atomic.
fn temp_path(path: &Path) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = path
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model.safetensors".to_string());
    path.with_file_name(format!(".{name}.partial-{}-{n}", std::process::id()))
}

fn write_then_rename(
    path: &Path,
    tmp: &Path,
    dict: &StateDict,
    metadata: Option<HashMap<String, String>>,
    tracker: &RefCell<Tracker<'_>>,
) -> Result<(), CheckpointError> {
    let views = dict
        .iter()
        .map(|(name, tensor)| (name, ProgressView { tensor, tracker }));
    safetensors::tensor::serialize_to_file(views, metadata, tmp).map_err(|source| {
        CheckpointError::Safetensors {
            path: path.to_path_buf(),
            source,
        }
    })?;
    let io_err = |op, p: &Path, source| CheckpointError::Io {
        op,
        path: p.to_path_buf(),
        source,
    };
    File::open(tmp)
        .and_then(|f| f.sync_all())
        .map_err(|e| io_err("sync", tmp, e))?;
    std::fs::rename(tmp, path).map_err(|e| io_err("rename", path, e))?;
    // Persist the rename itself; not every platform can open a directory, so this is best effort.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) -> TensorData {
        TensorData { dtype, shape, data }
    }

    fn scratch(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("vla-checkpoint-st-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn written_file_reads_back_identically_with_metadata_and_every_dtype() {
        let dir = scratch("roundtrip");
        let path = dir.join("model.safetensors");
        let mut dict = StateDict::new();
        dict.insert(
            "f32".into(),
            t(
                Dtype::F32,
                vec![2, 1],
                [1.5f32, -0.0]
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            ),
        )
        .unwrap();
        dict.insert("empty".into(), t(Dtype::F32, vec![0, 4], vec![]))
            .unwrap();
        dict.insert(
            "i64".into(),
            t(Dtype::I64, vec![], (-7i64).to_le_bytes().to_vec()),
        )
        .unwrap();
        dict.insert("bool".into(), t(Dtype::Bool, vec![3], vec![1, 0, 1]))
            .unwrap();
        dict.insert("bf16".into(), t(Dtype::BF16, vec![1], vec![0x80, 0x3f]))
            .unwrap();
        for (name, dtype) in [
            ("f64", Dtype::F64),
            ("f16", Dtype::F16),
            ("i32", Dtype::I32),
            ("i16", Dtype::I16),
            ("i8", Dtype::I8),
            ("u8", Dtype::U8),
        ] {
            let data: Vec<u8> = (0..dtype.size_in_bytes() * 2)
                .map(|b| b as u8 + 3)
                .collect();
            dict.insert(name.into(), t(dtype, vec![2], data)).unwrap();
        }
        let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
        let mut calls = Vec::new();
        let mut cb = |d: u64, tot: u64| calls.push((d, tot));
        write_safetensors_with_progress(&path, &dict, Some(meta), Some(&mut cb)).unwrap();

        let bytes = std::fs::read(&path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.len(), dict.len());
        for (name, tensor) in dict.iter() {
            let v = st.tensor(name).unwrap();
            assert_eq!(v.dtype(), to_safetensors_dtype(tensor.dtype), "{name}");
            assert_eq!(v.shape(), tensor.shape.as_slice(), "{name}");
            assert_eq!(v.data(), tensor.data.as_slice(), "{name}");
        }
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(
            header
                .metadata()
                .as_ref()
                .and_then(|m| m.get("format"))
                .map(String::as_str),
            Some("pt")
        );
        let total = dict.total_bytes();
        assert_eq!(calls.last(), Some(&(total, total)));
        assert!(calls.windows(2).all(|w| w[0].0 <= w[1].0), "{calls:?}");
        let leftovers: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(Result::ok)
            .map(|e| e.file_name())
            .collect();
        assert_eq!(
            leftovers,
            vec![std::ffi::OsString::from("model.safetensors")]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_tensor_with_the_wrong_byte_count_is_refused_and_nothing_is_left_behind() {
        let dir = scratch("badlen");
        let path = dir.join("model.safetensors");
        let dict =
            StateDict::from_pairs(vec![("w".into(), t(Dtype::F32, vec![3], vec![0; 8]))]).unwrap();
        let err = write_safetensors(&path, &dict, None).unwrap_err();
        assert!(
            matches!(
                err,
                CheckpointError::TensorDataLength {
                    expected: 12,
                    actual: 8,
                    ..
                }
            ),
            "{err}"
        );
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_write_keeps_the_previous_file_and_cleans_up_the_temporary() {
        let dir = scratch("keep");
        let path = dir.join("model.safetensors");
        std::fs::write(&path, b"previous").unwrap();
        let bad =
            StateDict::from_pairs(vec![("w".into(), t(Dtype::U8, vec![2], vec![9]))]).unwrap();
        assert!(write_safetensors(&path, &bad, None).is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"previous");

        // A directory at the destination makes the final rename fail after the data was written.
        let blocked = dir.join("blocked.safetensors");
        std::fs::create_dir(&blocked).unwrap();
        let good =
            StateDict::from_pairs(vec![("w".into(), t(Dtype::U8, vec![1], vec![9]))]).unwrap();
        let err = write_safetensors(&blocked, &good, None).unwrap_err();
        assert!(
            matches!(err, CheckpointError::Io { op: "rename", .. }),
            "{err}"
        );
        let mut names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(Result::ok)
            .map(|e| e.file_name())
            .collect();
        names.sort();
        assert_eq!(
            names,
            vec![
                std::ffi::OsString::from("blocked.safetensors"),
                "model.safetensors".into()
            ]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn merge_keeps_order_and_rejects_duplicates() {
        let a = StateDict::from_pairs(vec![("x".into(), t(Dtype::U8, vec![1], vec![1]))]).unwrap();
        let b = StateDict::from_pairs(vec![("y".into(), t(Dtype::U8, vec![1], vec![2]))]).unwrap();
        let merged = merge(vec![a.clone(), b]).unwrap();
        assert_eq!(merged.names().collect::<Vec<_>>(), vec!["x", "y"]);
        let err = merge(vec![a.clone(), a]).unwrap_err();
        assert!(matches!(err, CheckpointError::DuplicateTensor { name } if name == "x"));
    }
}
