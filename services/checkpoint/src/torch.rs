//! `torch.save` checkpoints to [`StateDict`]: choosing the state dict, describing each tensor
//! from the pickle, and rebuilding it from its storage.
//!
//! In: a `.pt` path and a [`TopLevelKey`]. Out: contiguous little-endian tensors in the order the
//! pickle lists them, with the wrapper prefixes `_orig_mod.` (torch.compile) and `module.`
//! (DDP/FSDP) removed from the front of each name, repeatedly, as Foundry-VLA's
//! `unwrap_state_dict` does (spec/foundry-vla.md §4).
//!
//! Which object is the state dict ([`TopLevelKey::Auto`]): a Foundry-VLA `checkpoint_N.pt` is a
//! dict holding `state_dict` and `ema_N.pt` one holding `ema_state_dict`; exactly one of the two
//! must be there. Failing both, a dict whose values are all tensors is the state dict itself
//! (VAT's files are plain `torch.save(state_dict)`, spec/vat.md §8).
//!
//! A tensor is `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` (possibly
//! wrapped in `_rebuild_parameter`), where `storage` is the persistent id
//! `('storage', torch.<T>Storage, key, location, numel)` naming the zip entry `<root>/data/<key>`.
//! Only these torch globals are interpreted; any other value is an error only if the selected
//! state dict holds it. Views are validated (offset + extent within the storage) and
//! materialised contiguous, including non-contiguous and zero-size ones.
//!
//! Memory: all descriptions are gathered first, then each storage is read exactly once and the
//! tensors viewing it are cut from it before the next storage is read. A storage viewed whole by
//! a single tensor (the usual case) is moved into the tensor without a copy, so peak memory is
//! about one copy of the weights plus one storage.

use std::collections::HashMap;
use std::path::Path;

use crate::pickle::{self, Value};
use crate::zip_entries::Archive;
use crate::{CheckpointError, Dtype, StateDict, TensorData};

/// Which top-level object of the checkpoint holds the tensors.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum TopLevelKey {
    /// `state_dict` or `ema_state_dict` (exactly one present), else the top-level dict itself
    /// when all its values are tensors.
    #[default]
    Auto,
    /// The entry of the top-level dict with this key (e.g. `"ema_state_dict"`).
    Named(String),
}

/// Size limits applied while reading; the defaults accept any real checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadLimits {
    /// Largest storage entry accepted (declared uncompressed size).
    pub max_entry_bytes: u64,
    /// Largest `data.pkl` accepted.
    pub max_pickle_bytes: u64,
    /// Largest materialised tensor (matters for views that expand a small storage).
    pub max_tensor_bytes: u64,
    /// Limits of the pickle machine.
    pub pickle: pickle::Limits,
}

impl Default for ReadLimits {
    fn default() -> Self {
        ReadLimits {
            max_entry_bytes: 64 << 30,
            max_pickle_bytes: 256 << 20,
            max_tensor_bytes: 64 << 30,
            pickle: pickle::Limits::default(),
        }
    }
}

/// Everything [`read_checkpoint_with_options`] can be told.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadOptions {
    /// Which object holds the tensors.
    pub key: TopLevelKey,
    /// Size limits.
    pub limits: ReadLimits,
}

/// Reads the state dict of a `torch.save` zip checkpoint.
pub fn read_checkpoint(path: &Path, key: TopLevelKey) -> Result<StateDict, CheckpointError> {
    let options = ReadOptions {
        key,
        ..ReadOptions::default()
    };
    read_checkpoint_with_options(path, &options, None)
}

/// Reads the tensors stored under top-level key `key` (e.g. `"ema_state_dict"`).
pub fn read_checkpoint_with_key(path: &Path, key: &str) -> Result<StateDict, CheckpointError> {
    read_checkpoint(path, TopLevelKey::Named(key.to_string()))
}

/// Reads a checkpoint with explicit options. `progress`, when given, is called with
/// `(bytes_done, bytes_total)` of storage data as it is read (at least once per storage and at
/// the end), so a caller can drive a progress bar.
pub fn read_checkpoint_with_options(
    path: &Path,
    options: &ReadOptions,
    progress: Option<&mut dyn FnMut(u64, u64)>,
) -> Result<StateDict, CheckpointError> {
    let mut noop = |_: u64, _: u64| {};
    let progress: &mut dyn FnMut(u64, u64) = match progress {
        Some(p) => p,
        None => &mut noop,
    };
    let limits = &options.limits;
    let mut archive = Archive::open(path)?;
    if let Some(order) = archive.read("byteorder", 64, &mut |_| {})? {
        let order = String::from_utf8_lossy(&order).trim().to_string();
        if order != "little" {
            return Err(CheckpointError::UnsupportedByteOrder { found: order });
        }
    }
    let pkl = archive
        .read("data.pkl", limits.max_pickle_bytes, &mut |_| {})?
        .ok_or(CheckpointError::MissingDataPkl { entries: 0 })?;
    let root = pickle::parse(&pkl, &limits.pickle)?;
    drop(pkl);
    let dict = select_state_dict(&root, &options.key)?;
    let descs = describe_tensors(dict)?;
    drop(root);
    load_tensors(&mut archive, descs, limits, progress)
}

/// Where a tensor's bytes live and how it views them.
#[derive(Debug, Clone, PartialEq)]
struct TensorDesc {
    name: String,
    dtype: Dtype,
    storage_key: String,
    storage_numel: u64,
    offset: u64,
    shape: Vec<usize>,
    stride: Vec<u64>,
}

/// The top-level keys for error messages; a bare state dict can have thousands, so only the
/// first few are listed.
fn dict_keys(v: &Value) -> Vec<String> {
    const SHOWN: usize = 16;
    let Some(d) = v.as_dict() else {
        return Vec::new();
    };
    let mut keys: Vec<String> = d
        .iter()
        .take(SHOWN)
        .map(|(k, _)| k.as_str().map_or_else(|| k.describe(), str::to_string))
        .collect();
    if d.len() > SHOWN {
        keys.push(format!("... and {} more", d.len() - SHOWN));
    }
    keys
}

fn select_state_dict<'a>(
    root: &'a Value,
    key: &TopLevelKey,
) -> Result<&'a [(Value, Value)], CheckpointError> {
    let Some(top) = root.as_dict() else {
        return Err(CheckpointError::TopLevelNotDict {
            found: root.describe(),
        });
    };
    let chosen = match key {
        TopLevelKey::Named(k) => {
            root.dict_get(k)
                .ok_or_else(|| CheckpointError::TopLevelKeyMissing {
                    key: k.clone(),
                    available: dict_keys(root),
                })?
        }
        TopLevelKey::Auto => {
            let plain = root.dict_get("state_dict");
            let ema = root.dict_get("ema_state_dict");
            match (plain, ema) {
                (Some(v), None) | (None, Some(v)) => v,
                (Some(_), Some(_)) => {
                    return Err(CheckpointError::StateDictNotFound {
                        reason: "both state_dict and ema_state_dict are present; name one".into(),
                        available: dict_keys(root),
                    })
                }
                (None, None) if top.iter().all(|(_, v)| looks_like_tensor(v)) => root,
                (None, None) => {
                    return Err(CheckpointError::StateDictNotFound {
                        reason: "no state_dict or ema_state_dict, and not a dict of tensors".into(),
                        available: dict_keys(root),
                    })
                }
            }
        }
    };
    chosen
        .as_dict()
        .ok_or_else(|| CheckpointError::TopLevelNotDict {
            found: format!("selected entry is {}", chosen.describe()),
        })
}

fn is_global(v: &Value, module: &str, name: &str) -> bool {
    matches!(v, Value::Global { module: m, name: n } if m == module && n == name)
}

fn looks_like_tensor(v: &Value) -> bool {
    match v {
        Value::Call { callable, .. } => matches!(
            &**callable,
            Value::Global { module, name } if module == "torch._utils" && name.starts_with("_rebuild_")
        ),
        _ => false,
    }
}

/// Removes wrapper prefixes from the front of a key until none is left.
fn unwrap_name(mut name: &str) -> &str {
    loop {
        if let Some(rest) = name.strip_prefix("_orig_mod.") {
            name = rest;
        } else if let Some(rest) = name.strip_prefix("module.") {
            name = rest;
        } else {
            return name;
        }
    }
}

fn describe_tensors(dict: &[(Value, Value)]) -> Result<Vec<TensorDesc>, CheckpointError> {
    let mut seen: HashMap<&str, ()> = HashMap::with_capacity(dict.len());
    let mut out = Vec::with_capacity(dict.len());
    for (index, (k, v)) in dict.iter().enumerate() {
        let key = k.as_str().ok_or_else(|| CheckpointError::NonStringKey {
            index,
            found: k.describe(),
        })?;
        let name = unwrap_name(key);
        if seen.insert(name, ()).is_some() {
            return Err(CheckpointError::DuplicateTensor {
                name: name.to_string(),
            });
        }
        out.push(tensor_desc(name, v)?);
    }
    Ok(out)
}

fn not_a_tensor(name: &str, problem: String) -> CheckpointError {
    CheckpointError::NotATensor {
        tensor: name.to_string(),
        problem,
    }
}

fn tensor_desc(name: &str, v: &Value) -> Result<TensorDesc, CheckpointError> {
    let Value::Call { callable, args } = v else {
        return Err(not_a_tensor(name, format!("found {}", v.describe())));
    };
    let items = args
        .as_sequence()
        .ok_or_else(|| not_a_tensor(name, format!("arguments are {}", args.describe())))?;
    if is_global(callable, "torch._utils", "_rebuild_parameter")
        || is_global(callable, "torch._utils", "_rebuild_parameter_with_state")
    {
        let data = items
            .first()
            .ok_or_else(|| not_a_tensor(name, "_rebuild_parameter without data".into()))?;
        return tensor_desc(name, data);
    }
    if !is_global(callable, "torch._utils", "_rebuild_tensor_v2") {
        return Err(not_a_tensor(name, format!("found {}", v.describe())));
    }
    let [storage, offset, size, stride, ..] = items else {
        return Err(not_a_tensor(
            name,
            format!(
                "_rebuild_tensor_v2 takes at least 4 arguments, got {}",
                items.len()
            ),
        ));
    };
    let (dtype, storage_key, storage_numel) = storage_ref(name, storage)?;
    let offset = non_negative(name, "storage offset", offset)?;
    let shape = int_tuple(name, "size", size)?
        .into_iter()
        .map(|d| {
            usize::try_from(d).map_err(|_| not_a_tensor(name, format!("dimension {d} too large")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let stride = int_tuple(name, "stride", stride)?;
    if stride.len() != shape.len() {
        return Err(not_a_tensor(
            name,
            format!(
                "size has {} dimensions but stride has {}",
                shape.len(),
                stride.len()
            ),
        ));
    }
    Ok(TensorDesc {
        name: name.to_string(),
        dtype,
        storage_key,
        storage_numel,
        offset,
        shape,
        stride,
    })
}

fn storage_ref(name: &str, storage: &Value) -> Result<(Dtype, String, u64), CheckpointError> {
    let Value::PersistentId(pid) = storage else {
        return Err(not_a_tensor(
            name,
            format!("storage is {}", storage.describe()),
        ));
    };
    let Some([tag, storage_type, key, _location, numel, ..]) = pid.as_sequence() else {
        return Err(not_a_tensor(
            name,
            format!("storage id is {}", pid.describe()),
        ));
    };
    if tag.as_str() != Some("storage") {
        return Err(not_a_tensor(
            name,
            format!("storage id tag is {}", tag.describe()),
        ));
    }
    let dtype = match storage_type {
        Value::Global {
            module,
            name: class,
        } => match Dtype::from_storage_name(class) {
            Some(d) if module == "torch" => d,
            _ => {
                return Err(CheckpointError::UnsupportedStorage {
                    tensor: name.to_string(),
                    storage_type: format!("{module}.{class}"),
                })
            }
        },
        other => {
            return Err(CheckpointError::UnsupportedStorage {
                tensor: name.to_string(),
                storage_type: other.describe(),
            })
        }
    };
    let key = match key {
        Value::Str(s) => s.clone(),
        // Older writers used integer keys; the entry name is the decimal form either way.
        Value::Int(i) if *i >= 0 => i.to_string(),
        other => {
            return Err(not_a_tensor(
                name,
                format!("storage key is {}", other.describe()),
            ))
        }
    };
    let numel = non_negative(name, "storage numel", numel)?;
    Ok((dtype, key, numel))
}

fn non_negative(name: &str, what: &str, v: &Value) -> Result<u64, CheckpointError> {
    match v {
        Value::Int(i) if *i >= 0 => Ok(*i as u64),
        other => Err(not_a_tensor(
            name,
            format!("{what} is {}", other.describe()),
        )),
    }
}

fn int_tuple(name: &str, what: &str, v: &Value) -> Result<Vec<u64>, CheckpointError> {
    let items = v
        .as_sequence()
        .ok_or_else(|| not_a_tensor(name, format!("{what} is {}", v.describe())))?;
    items.iter().map(|i| non_negative(name, what, i)).collect()
}

/// A storage entry and the tensors (indices into the description list) that view it.
struct StorageUse {
    key: String,
    dtype: Dtype,
    numel: u64,
    users: Vec<usize>,
    bytes: u64,
}

fn load_tensors(
    archive: &mut Archive,
    descs: Vec<TensorDesc>,
    limits: &ReadLimits,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<StateDict, CheckpointError> {
    let mut storages: Vec<StorageUse> = Vec::new();
    let mut by_key: HashMap<&str, usize> = HashMap::new();
    for (i, d) in descs.iter().enumerate() {
        match by_key.get(d.storage_key.as_str()) {
            Some(&s) => {
                let st = &mut storages[s];
                if st.dtype != d.dtype {
                    return Err(CheckpointError::StorageDtypeConflict {
                        key: st.key.clone(),
                        first: st.dtype.to_string(),
                        second: d.dtype.to_string(),
                    });
                }
                st.numel = st.numel.max(d.storage_numel);
                st.users.push(i);
            }
            None => {
                by_key.insert(&d.storage_key, storages.len());
                storages.push(StorageUse {
                    key: d.storage_key.clone(),
                    dtype: d.dtype,
                    numel: d.storage_numel,
                    users: vec![i],
                    bytes: 0,
                });
            }
        }
    }

    // Check every entry's presence and size before reading any, so a bad file fails fast.
    let mut total = 0u64;
    for st in &mut storages {
        let rel = format!("data/{}", st.key);
        let entry = archive.entry_name(&rel);
        let size = archive
            .entry_size(&rel)?
            .ok_or_else(|| CheckpointError::MissingStorage {
                tensor: descs[st.users[0]].name.clone(),
                entry: entry.clone(),
            })?;
        let declared = st.numel.saturating_mul(st.dtype.size_in_bytes() as u64);
        if declared != size {
            return Err(CheckpointError::StorageSizeMismatch {
                entry,
                declared,
                actual: size,
            });
        }
        if size > limits.max_entry_bytes {
            return Err(CheckpointError::EntryTooLarge {
                entry,
                size,
                limit: limits.max_entry_bytes,
            });
        }
        for &u in &st.users {
            check_view(&descs[u], st.numel, limits)?;
        }
        st.bytes = size;
        total = total.saturating_add(size);
    }

    let mut slots: Vec<Option<TensorData>> = vec![None; descs.len()];
    let mut done = 0u64;
    progress(0, total);
    for st in storages {
        let rel = format!("data/{}", st.key);
        let base = done;
        let bytes = archive
            .read(&rel, limits.max_entry_bytes, &mut |n| {
                progress(base + n, total)
            })?
            .ok_or_else(|| CheckpointError::MissingStorage {
                tensor: descs[st.users[0]].name.clone(),
                entry: archive.entry_name(&rel),
            })?;
        done += st.bytes;
        progress(done, total);
        let mut bytes = Some(bytes);
        let single = st.users.len() == 1;
        for &u in &st.users {
            let d = &descs[u];
            let data = match bytes.take() {
                Some(buf) if single && covers_whole(d, buf.len()) => buf,
                Some(buf) => {
                    let out = materialise(d, &buf)?;
                    bytes = Some(buf);
                    out
                }
                None => Vec::new(),
            };
            slots[u] = Some(TensorData {
                dtype: d.dtype,
                shape: d.shape.clone(),
                data,
            });
        }
    }

    let mut dict = StateDict::new();
    for (d, slot) in descs.into_iter().zip(slots) {
        let tensor = slot.ok_or_else(|| CheckpointError::MissingStorage {
            tensor: d.name.clone(),
            entry: format!("data/{}", d.storage_key),
        })?;
        dict.insert(d.name, tensor)?;
    }
    Ok(dict)
}

fn numel(d: &TensorDesc) -> Option<u64> {
    d.shape
        .iter()
        .try_fold(1u64, |acc, &s| acc.checked_mul(s as u64))
}

/// Row-major contiguity; a dimension of size 1 may carry any stride.
fn is_contiguous(d: &TensorDesc) -> bool {
    let mut expected = 1u64;
    for (&size, &stride) in d.shape.iter().zip(&d.stride).rev() {
        if size != 1 && stride != expected {
            return false;
        }
        expected = expected.saturating_mul(size as u64);
    }
    true
}

fn covers_whole(d: &TensorDesc, storage_bytes: usize) -> bool {
    let elem = d.dtype.size_in_bytes() as u64;
    d.offset == 0
        && is_contiguous(d)
        && numel(d).and_then(|n| n.checked_mul(elem)) == Some(storage_bytes as u64)
}

/// Checks that the view stays within `storage_numel` elements and fits the size limit.
fn check_view(
    d: &TensorDesc,
    storage_numel: u64,
    limits: &ReadLimits,
) -> Result<(), CheckpointError> {
    let elem = d.dtype.size_in_bytes() as u64;
    let too_large = |bytes| CheckpointError::TensorTooLarge {
        tensor: d.name.clone(),
        bytes,
        limit: limits.max_tensor_bytes,
    };
    let n = numel(d).ok_or_else(|| too_large(u64::MAX))?;
    let bytes = n.checked_mul(elem).ok_or_else(|| too_large(u64::MAX))?;
    if bytes > limits.max_tensor_bytes {
        return Err(too_large(bytes));
    }
    if n == 0 {
        return Ok(());
    }
    let extent = d
        .shape
        .iter()
        .zip(&d.stride)
        .try_fold(1u64, |acc, (&size, &stride)| {
            (size as u64 - 1)
                .checked_mul(stride)
                .and_then(|x| acc.checked_add(x))
        });
    let needed = extent
        .and_then(|e| e.checked_add(d.offset))
        .unwrap_or(u64::MAX);
    if needed > storage_numel {
        return Err(CheckpointError::StorageTooSmall {
            tensor: d.name.clone(),
            needed,
            available: storage_numel,
        });
    }
    Ok(())
}

/// Copies the view out of its storage into contiguous row-major bytes. The view was checked by
/// [`check_view`]; indexing is still bounds-checked, so a broken invariant is an error, not UB.
fn materialise(d: &TensorDesc, storage: &[u8]) -> Result<Vec<u8>, CheckpointError> {
    let elem = d.dtype.size_in_bytes();
    let n = numel(d).unwrap_or(0) as usize;
    let out_len = n * elem;
    let mut out = Vec::new();
    out.try_reserve_exact(out_len)
        .map_err(|_| CheckpointError::OutOfMemory {
            what: format!("tensor {:?}", d.name),
            bytes: out_len as u64,
        })?;
    if n == 0 {
        return Ok(out);
    }
    let too_small = || CheckpointError::StorageTooSmall {
        tensor: d.name.clone(),
        needed: d.offset + 1,
        available: (storage.len() / elem) as u64,
    };
    let slice = |start_elem: u64, count: usize| -> Result<&[u8], CheckpointError> {
        let start = usize::try_from(start_elem)
            .ok()
            .and_then(|s| s.checked_mul(elem))
            .ok_or_else(too_small)?;
        let end = count
            .checked_mul(elem)
            .and_then(|len| start.checked_add(len))
            .ok_or_else(too_small)?;
        storage.get(start..end).ok_or_else(too_small)
    };
    if is_contiguous(d) {
        out.extend_from_slice(slice(d.offset, n)?);
        return Ok(out);
    }
    // Odometer over all dimensions but the last; the last is copied as one run when its stride
    // is 1, element by element otherwise.
    let ndim = d.shape.len();
    let (last_size, last_stride) = (d.shape[ndim - 1], d.stride[ndim - 1]);
    let mut index = vec![0usize; ndim - 1];
    loop {
        let base = d.offset
            + index
                .iter()
                .zip(&d.stride)
                .map(|(&i, &s)| i as u64 * s)
                .sum::<u64>();
        if last_stride == 1 {
            out.extend_from_slice(slice(base, last_size)?);
        } else {
            for j in 0..last_size as u64 {
                out.extend_from_slice(slice(base + j * last_stride, 1)?);
            }
        }
        let mut dim = ndim - 1;
        loop {
            if dim == 0 {
                return Ok(out);
            }
            dim -= 1;
            index[dim] += 1;
            if index[dim] < d.shape[dim] {
                break;
            }
            index[dim] = 0;
        }
    }
}

#[cfg(test)]
mod tests;
