//! Published Foundry-VLA folders (the HF hub layout of spec/foundry-vla.md §0), and turning their
//! torch checkpoint into the `model.safetensors` the mesh serves from, once.
//!
//! What it owns: the inventory of a published folder ([`PublishedFolder::open`], which names
//! every required file that is missing at once), the reference server's choice of checkpoint
//! (`checkpoints/ema_N.pt` when `config.yaml` has `ema.enabled`, else `checkpoints/checkpoint_N.pt`,
//! highest N), and convert-on-first-use ([`PublishedFolder::prepare_weights`]). It does not
//! parse any config beyond `ema.enabled`: `vla-runtime` reads the model configs, `vla-policy` the
//! normalizer, processor and stats files.
//!
//! Where the weights go:
//! - a folder with a `model.safetensors` and no provenance marker is taken as given (converted
//!   by hand, or shipped that way);
//! - otherwise the chosen checkpoint is converted to `model.safetensors` **in the folder** when
//!   it is writable, else in a per-folder directory under a cache root
//!   ([`default_cache_root`]), together with copies of the folder's config files, so the result
//!   is always one servable model folder ([`PreparedWeights::model_dir`]);
//! - a marker `model.safetensors.source` beside the weights records which checkpoint (path,
//!   size, modification time) they came from, so a later call reuses them and a newer
//!   checkpoint is converted again;
//! - concurrent callers (three stage workers starting on one folder) serialise on an exclusive
//!   file lock, and all but the first find the weights ready.
//!
//! A folder counts as read-only when no write permission bit is set on it, even for root, so a
//! shared fixture or a mounted hub snapshot is never written into.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use crate::{read_checkpoint_with_options, write_safetensors_with_progress, CheckpointError};
use crate::{ReadOptions, TopLevelKey};

/// Every config file of a published policy folder (processing_metadata.json is optional).
pub const POLICY_FILES: [&str; 7] = [
    "config.yaml",
    "config_model.yaml",
    "config_normalizer.yaml",
    "config_processor.yaml",
    "preprocessing_config.yaml",
    "stats.json",
    "vlm_config_model.yaml",
];

/// The files a stage worker needs besides the weights.
pub const MODEL_FILES: [&str; 2] = ["config.yaml", "vlm_config_model.yaml"];

/// The weights file of a servable model folder.
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// The provenance marker written beside converted weights.
pub const SOURCE_MARKER: &str = "model.safetensors.source";

/// Files copied next to weights converted into the cache, so the cache folder is servable.
const COPIED_FILES: [&str; 8] = [
    "config.yaml",
    "config_model.yaml",
    "config_normalizer.yaml",
    "config_processor.yaml",
    "preprocessing_config.yaml",
    "stats.json",
    "vlm_config_model.yaml",
    "processing_metadata.json",
];

/// Largest config.yaml read for its `ema` section.
const MAX_CONFIG_BYTES: u64 = 16 << 20;

/// Which part of a conversion a progress callback reports on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvertPhase {
    /// Reading the `.pt` file's storages.
    Reading,
    /// Writing `model.safetensors`.
    Writing,
}

/// A progress callback: `(phase, bytes_done, bytes_total)`.
pub type Progress<'p> = &'p mut dyn FnMut(ConvertPhase, u64, u64);

/// How [`PublishedFolder::prepare_weights`] may work.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PrepareOptions {
    /// Root of the per-folder caches used for read-only folders (default
    /// [`default_cache_root`]).
    pub cache_root: Option<PathBuf>,
    /// Convert even when up-to-date or unmarked weights exist (`vla-mesh convert`).
    pub force: bool,
}

/// Where the servable weights came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightsOrigin {
    /// A `model.safetensors` without a provenance marker, used as it is.
    AsGiven,
    /// Converted earlier from the same checkpoint (the marker matches).
    UpToDate,
    /// Converted by this call.
    Converted,
}

/// The result of [`PublishedFolder::prepare_weights`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PreparedWeights {
    /// A folder with the model configs and `model.safetensors`: the folder itself, or its cache.
    pub model_dir: PathBuf,
    /// `model_dir/model.safetensors`.
    pub weights: PathBuf,
    /// The checkpoint the weights came from, when known.
    pub source: Option<PathBuf>,
    /// What this call did.
    pub origin: WeightsOrigin,
}

/// An inventoried published folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PublishedFolder {
    dir: PathBuf,
    ema: bool,
    checkpoint: Option<PathBuf>,
}

impl PublishedFolder {
    /// Inventories `dir`: every name in `required` must be a file there (all missing ones are
    /// reported together), and the folder needs either `model.safetensors` or the checkpoint the
    /// reference would load. `ema.enabled` is read from config.yaml when present.
    pub fn open(dir: &Path, required: &[&str]) -> Result<Self, CheckpointError> {
        if !dir.is_dir() {
            return Err(CheckpointError::PublishedFolder {
                dir: dir.to_path_buf(),
                problem: "it is not a directory".into(),
            });
        }
        let missing: Vec<String> = required
            .iter()
            .filter(|f| !dir.join(f).is_file())
            .map(|f| f.to_string())
            .collect();
        if !missing.is_empty() {
            return Err(CheckpointError::MissingPublishedFiles {
                dir: dir.to_path_buf(),
                missing,
            });
        }
        let config = dir.join("config.yaml");
        let ema = if config.is_file() {
            read_ema_enabled(&config)?
        } else {
            false
        };
        let checkpoint = select_checkpoint(dir, ema)?;
        if checkpoint.is_none() && !dir.join(WEIGHTS_FILE).is_file() {
            let prefix = if ema { "ema_" } else { "checkpoint_" };
            return Err(CheckpointError::MissingPublishedFiles {
                dir: dir.to_path_buf(),
                missing: vec![format!(
                    "{WEIGHTS_FILE} or checkpoints/{prefix}N.pt (config.yaml has ema.enabled: {ema})"
                )],
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            ema,
            checkpoint,
        })
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// `config.yaml`'s `ema.enabled`.
    pub fn ema_enabled(&self) -> bool {
        self.ema
    }

    /// The checkpoint the reference server would load, if the folder has one.
    pub fn checkpoint(&self) -> Option<&Path> {
        self.checkpoint.as_deref()
    }

    /// Makes sure a servable `model.safetensors` exists for this folder, converting the chosen
    /// checkpoint on first use (see the module docs for where it goes), and returns where.
    pub fn prepare_weights(
        &self,
        options: &PrepareOptions,
        mut progress: Option<Progress<'_>>,
    ) -> Result<PreparedWeights, CheckpointError> {
        let in_place = self.dir.join(WEIGHTS_FILE);
        let Some(checkpoint) = self.checkpoint.clone() else {
            // open() guarantees the weights file exists when there is no checkpoint.
            return Ok(PreparedWeights {
                model_dir: self.dir.clone(),
                weights: in_place,
                source: None,
                origin: WeightsOrigin::AsGiven,
            });
        };
        let stamp = Stamp::of(&checkpoint)?;
        // A folder this code ever converted in keeps its lock file; weights without a marker
        // there may be mid-conversion, so only a folder without one has weights "as given".
        let managed = self.dir.join(format!("{WEIGHTS_FILE}.lock")).exists();
        if !options.force && in_place.is_file() {
            match read_marker(&self.dir)? {
                None if !managed => {
                    return Ok(PreparedWeights {
                        model_dir: self.dir.clone(),
                        weights: in_place,
                        source: None,
                        origin: WeightsOrigin::AsGiven,
                    })
                }
                Some(m) if m == stamp => {
                    return Ok(self.prepared(self.dir.clone(), &checkpoint, false));
                }
                _ => {}
            }
        }
        let target = if is_writable(&self.dir) {
            self.dir.clone()
        } else {
            let root = match &options.cache_root {
                Some(r) => r.clone(),
                None => default_cache_root(),
            };
            cache_dir_for(&root, &self.dir)?
        };
        std::fs::create_dir_all(&target).map_err(io("create", &target))?;
        let lock_path = target.join(format!("{WEIGHTS_FILE}.lock"));
        let lock = ExclusiveLock::acquire(&lock_path)?;
        if target != self.dir {
            copy_configs(&self.dir, &target)?;
        }
        let weights = target.join(WEIGHTS_FILE);
        // Another process may have converted while this one waited for the lock.
        let fresh = !options.force
            && weights.is_file()
            && read_marker(&target)?.is_some_and(|m| m == stamp);
        if !fresh {
            let mut report = |phase: ConvertPhase, done: u64, total: u64| {
                if let Some(p) = progress.as_mut() {
                    p(phase, done, total);
                }
            };
            convert(&checkpoint, &weights, &mut report)?;
            write_marker(&target, &stamp)?;
        }
        // Dropping the file releases the lock; the lock file itself stays (harmless, reused).
        drop(lock);
        Ok(self.prepared(target, &checkpoint, !fresh))
    }

    fn prepared(&self, dir: PathBuf, checkpoint: &Path, converted: bool) -> PreparedWeights {
        PreparedWeights {
            weights: dir.join(WEIGHTS_FILE),
            model_dir: dir,
            source: Some(checkpoint.to_path_buf()),
            origin: if converted {
                WeightsOrigin::Converted
            } else {
                WeightsOrigin::UpToDate
            },
        }
    }
}

/// Convenience for a stage worker: inventories a model folder (config.yaml,
/// vlm_config_model.yaml, weights or checkpoint) and prepares its weights. The returned
/// `model_dir` is what the worker should load from.
pub fn prepare_model_dir(
    dir: &Path,
    options: &PrepareOptions,
    progress: Option<Progress<'_>>,
) -> Result<PreparedWeights, CheckpointError> {
    PublishedFolder::open(dir, &MODEL_FILES)?.prepare_weights(options, progress)
}

/// `$VLA_MESH_CACHE`, else `$XDG_CACHE_HOME/vla-mesh`, else `$HOME/.cache/vla-mesh`, else
/// `<temp>/vla-mesh-cache`.
pub fn default_cache_root() -> PathBuf {
    let var = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if let Some(dir) = var("VLA_MESH_CACHE") {
        return dir;
    }
    if let Some(dir) = var("XDG_CACHE_HOME") {
        return dir.join("vla-mesh");
    }
    if let Some(home) = var("HOME") {
        return home.join(".cache").join("vla-mesh");
    }
    std::env::temp_dir().join("vla-mesh-cache")
}

/// The checkpoint `inference_policy.py` loads: `checkpoints/ema_N.pt` with EMA on, else
/// `checkpoints/checkpoint_N.pt`, highest N; `None` when the folder has none.
pub fn select_checkpoint(dir: &Path, ema: bool) -> Result<Option<PathBuf>, CheckpointError> {
    let prefix = if ema { "ema_" } else { "checkpoint_" };
    let folder = dir.join("checkpoints");
    if !folder.is_dir() {
        return Ok(None);
    }
    let entries = std::fs::read_dir(&folder).map_err(io("list", &folder))?;
    let mut best: Option<(u64, PathBuf)> = None;
    for entry in entries {
        let path = entry.map_err(io("list", &folder))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(number) = name
            .strip_prefix(prefix)
            .and_then(|n| n.strip_suffix(".pt"))
        else {
            continue;
        };
        if let Ok(n) = number.parse::<u64>() {
            if path.is_file() && best.as_ref().is_none_or(|(b, _)| n > *b) {
                best = Some((n, path));
            }
        }
    }
    Ok(best.map(|(_, p)| p))
}

/// `ema.enabled` of a config.yaml (false when the section is absent).
pub fn read_ema_enabled(config: &Path) -> Result<bool, CheckpointError> {
    #[derive(serde::Deserialize)]
    struct Experiment {
        #[serde(default)]
        ema: Option<Ema>,
    }
    #[derive(serde::Deserialize)]
    struct Ema {
        #[serde(default)]
        enabled: bool,
    }
    let size = std::fs::metadata(config).map_err(io("stat", config))?.len();
    if size > MAX_CONFIG_BYTES {
        return Err(CheckpointError::PublishedConfig {
            path: config.to_path_buf(),
            message: format!("{size} bytes, over the {MAX_CONFIG_BYTES}-byte limit"),
        });
    }
    let text = std::fs::read_to_string(config).map_err(io("read", config))?;
    let exp: Experiment =
        serde_yaml::from_str(&text).map_err(|e| CheckpointError::PublishedConfig {
            path: config.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(exp.ema.is_some_and(|e| e.enabled))
}

fn io<'p>(op: &'static str, path: &'p Path) -> impl FnOnce(std::io::Error) -> CheckpointError + 'p {
    move |source| CheckpointError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

fn convert(
    checkpoint: &Path,
    output: &Path,
    progress: &mut dyn FnMut(ConvertPhase, u64, u64),
) -> Result<(), CheckpointError> {
    let options = ReadOptions {
        key: TopLevelKey::Auto,
        ..ReadOptions::default()
    };
    let dict = {
        let mut on_read = |done: u64, total: u64| progress(ConvertPhase::Reading, done, total);
        read_checkpoint_with_options(checkpoint, &options, Some(&mut on_read))?
    };
    let mut on_write = |done: u64, total: u64| progress(ConvertPhase::Writing, done, total);
    let metadata = [(
        "source".to_string(),
        checkpoint
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    )]
    .into_iter()
    .collect();
    write_safetensors_with_progress(output, &dict, Some(metadata), Some(&mut on_write))
}

/// A checkpoint's identity for the marker: canonical path, size, modification time.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Stamp {
    path: String,
    size: u64,
    modified_ns: u128,
}

impl Stamp {
    fn of(checkpoint: &Path) -> Result<Self, CheckpointError> {
        let meta = std::fs::metadata(checkpoint).map_err(io("stat", checkpoint))?;
        let path = std::fs::canonicalize(checkpoint).map_err(io("resolve", checkpoint))?;
        let modified_ns = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos());
        Ok(Self {
            path: path.to_string_lossy().into_owned(),
            size: meta.len(),
            modified_ns,
        })
    }

    fn render(&self) -> String {
        format!(
            "checkpoint={}\nsize={}\nmodified_ns={}\n",
            self.path, self.size, self.modified_ns
        )
    }

    /// `None` for a marker this code did not write; it then counts as stale.
    fn parse(text: &str) -> Option<Self> {
        let mut path = None;
        let mut size = None;
        let mut modified_ns = None;
        for line in text.lines() {
            match line.split_once('=') {
                Some(("checkpoint", v)) => path = Some(v.to_string()),
                Some(("size", v)) => size = v.parse().ok(),
                Some(("modified_ns", v)) => modified_ns = v.parse().ok(),
                _ => {}
            }
        }
        Some(Self {
            path: path?,
            size: size?,
            modified_ns: modified_ns?,
        })
    }
}

/// The marker of `dir`: `Ok(None)` when there is none, a stamp that never matches when it is
/// not one this code wrote.
fn read_marker(dir: &Path) -> Result<Option<Stamp>, CheckpointError> {
    let path = dir.join(SOURCE_MARKER);
    if !path.is_file() {
        return Ok(None);
    }
    let stale = Stamp {
        path: String::new(),
        size: u64::MAX,
        modified_ns: 0,
    };
    let size = std::fs::metadata(&path).map_err(io("stat", &path))?.len();
    if size > 64 << 10 {
        return Ok(Some(stale));
    }
    let text = std::fs::read_to_string(&path).map_err(io("read", &path))?;
    Ok(Some(Stamp::parse(&text).unwrap_or(stale)))
}

fn write_marker(dir: &Path, stamp: &Stamp) -> Result<(), CheckpointError> {
    write_atomic(&dir.join(SOURCE_MARKER), stamp.render().as_bytes())
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    let mut file = std::fs::File::create(&tmp).map_err(io("create", &tmp))?;
    file.write_all(bytes).map_err(io("write", &tmp))?;
    file.sync_all().map_err(io("sync", &tmp))?;
    drop(file);
    std::fs::rename(&tmp, path).map_err(io("rename", path))
}

fn copy_configs(from: &Path, to: &Path) -> Result<(), CheckpointError> {
    for name in COPIED_FILES {
        let src = from.join(name);
        if !src.is_file() {
            continue;
        }
        let bytes = std::fs::read(&src).map_err(io("read", &src))?;
        let dst = to.join(name);
        if std::fs::read(&dst).ok().as_deref() != Some(&bytes[..]) {
            write_atomic(&dst, &bytes)?;
        }
    }
    Ok(())
}

/// An exclusive `flock` on a lock file, held until dropped (closing the descriptor releases it,
/// also when the process dies, so a crashed conversion never leaves a stale lock).
struct ExclusiveLock {
    _file: std::fs::File,
}

impl ExclusiveLock {
    fn acquire(path: &Path) -> Result<Self, CheckpointError> {
        use std::os::fd::AsRawFd;
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(path)
            .map_err(io("open", path))?;
        loop {
            // SAFETY: `file` owns the descriptor and outlives the call; flock takes no pointers.
            let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX) };
            if rc == 0 {
                return Ok(Self { _file: file });
            }
            let err = std::io::Error::last_os_error();
            if err.kind() != std::io::ErrorKind::Interrupted {
                return Err(io("lock", path)(err));
            }
        }
    }
}

/// No write bit anywhere means read-only whoever asks; otherwise a probe file decides.
fn is_writable(dir: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    let Ok(meta) = std::fs::metadata(dir) else {
        return false;
    };
    if meta.permissions().mode() & 0o222 == 0 {
        return false;
    }
    let probe = dir.join(format!(".vla-mesh-write-probe-{}", std::process::id()));
    match std::fs::File::create(&probe) {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            true
        }
        Err(_) => false,
    }
}

/// `<root>/<folder name>-<16 hex digits of FNV-1a over the canonical path>`.
fn cache_dir_for(root: &Path, dir: &Path) -> Result<PathBuf, CheckpointError> {
    let canonical = std::fs::canonicalize(dir).map_err(io("resolve", dir))?;
    let text = canonical.to_string_lossy();
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        hash ^= u64::from(b);
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    let name: String = canonical
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".into())
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '_'
            }
        })
        .take(64)
        .collect();
    Ok(root.join(format!("{name}-{hash:016x}")))
}

#[cfg(test)]
mod tests;
