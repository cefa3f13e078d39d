//! The key map: which keys of an openpi client's observation dict feed which model inputs.
//!
//! What it owns: the YAML file format ([`KeyMapFile`], parsed with unknown settings refused),
//! its validated form [`KeyMap`], and [`KeyMap::map`], which turns one decoded observation
//! [`Value`] into a [`MappedObservation`]: model camera → RGB8 image, model state field →
//! values, prompt. It does not know what a model needs (the backend checks camera names and
//! state widths) and does not decode bytes (`codec`).
//!
//! openpi clients name their keys per robot (`observation/image`, `observation/state`, `prompt`
//! for LIBERO; nested `{"images": {"cam_high": ...}, "state": ..., "prompt": ...}` for ALOHA),
//! so a key is either one top-level key taken literally (`/` included) or a list of keys into
//! nested dicts. Images are uint8 arrays, `[H, W, 3]` or `[3, H, W]` (converted to HWC); state
//! is a numeric array, list or scalar, optionally sliced so one vector feeds several fields.
//! Observation keys the map neither uses nor lists under `ignore_keys` are refused by default
//! (`extra_keys: reject`), so a renamed camera on the robot is an error, not a silent drop.
//!
//! ```yaml
//! cameras:
//!   scene_right_0: { key: observation/image, layout: hwc }   # layout: hwc | chw | auto
//!   wrist_left_0: { key: [images, cam_left_wrist] }         # a path into nested dicts
//! state:
//!   robot__actual__poses__left::panda__xyz: { key: observation/state, slice: [0, 3] }
//!   robot__actual__grippers__left::panda_hand: { key: observation/gripper }
//! prompt: { key: prompt, default: Do the task }
//! extra_keys: reject                                         # reject | ignore
//! ignore_keys: [observation/wrist_image]
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::backend::{CameraImage, MappedObservation};
use crate::error::{OpenpiError, Result};
use crate::value::{DType, Value};

/// A key as written in the file: one top-level key, or a path into nested dicts.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum KeySpec {
    /// A top-level key, taken literally (openpi keys often contain `/`).
    Flat(String),
    /// Keys from the top level down.
    Path(Vec<String>),
}

/// How an image array is laid out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageLayout {
    /// `[H, W, 3]` if the last dimension is 3, else `[3, H, W]` if the first is.
    #[default]
    Auto,
    /// `[H, W, 3]`.
    Hwc,
    /// `[3, H, W]` (planar, as ALOHA clients send).
    Chw,
}

/// What to do with observation keys the map does not mention.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExtraKeys {
    /// Refuse the observation, naming them.
    #[default]
    Reject,
    /// Drop them silently.
    Ignore,
}

/// One camera entry of the file.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraEntry {
    /// Where the image is.
    pub key: KeySpec,
    /// Its layout.
    #[serde(default)]
    pub layout: ImageLayout,
}

/// One state entry of the file.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateEntry {
    /// Where the vector is.
    pub key: KeySpec,
    /// `[start, end)` of the (flattened) vector; the whole vector when absent.
    #[serde(default)]
    pub slice: Option<[usize; 2]>,
}

/// The prompt entry of the file.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromptEntry {
    /// Where the instruction text is.
    pub key: KeySpec,
    /// Used when the key is absent or `None`; without it a missing prompt is an error.
    #[serde(default)]
    pub default: Option<String>,
}

/// The key-map file as written (see the module doc for an example).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyMapFile {
    /// Model camera name → where its image is.
    #[serde(default)]
    pub cameras: BTreeMap<String, CameraEntry>,
    /// Model state field name → where its values are.
    #[serde(default)]
    pub state: BTreeMap<String, StateEntry>,
    /// Where the instruction is; absent: observations carry no prompt.
    #[serde(default)]
    pub prompt: Option<PromptEntry>,
    /// Unmentioned keys: reject (default) or ignore.
    #[serde(default)]
    pub extra_keys: ExtraKeys,
    /// Keys accepted and not used.
    #[serde(default)]
    pub ignore_keys: Vec<KeySpec>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct Camera {
    name: String,
    path: Vec<String>,
    layout: ImageLayout,
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct StateField {
    name: String,
    path: Vec<String>,
    slice: Option<(usize, usize)>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct PromptField {
    path: Vec<String>,
    default: Option<String>,
}

/// A validated key map, shared read-only by every connection.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyMap {
    cameras: Vec<Camera>,
    state: Vec<StateField>,
    prompt: Option<PromptField>,
    extra_keys: ExtraKeys,
    ignore: Vec<Vec<String>>,
}

fn show(path: &[String]) -> String {
    path.join("/")
}

fn resolve_key(setting: &str, key: &KeySpec) -> Result<Vec<String>> {
    let path = match key {
        KeySpec::Flat(k) => vec![k.clone()],
        KeySpec::Path(p) => p.clone(),
    };
    if path.is_empty() || path.iter().any(String::is_empty) {
        return Err(OpenpiError::ConfigInvalid {
            field: setting.into(),
            value: format!("{path:?}"),
            reason: "a key must be a non-empty string or a list of non-empty strings".into(),
        });
    }
    Ok(path)
}

impl KeyMap {
    /// Reads and validates a key-map YAML file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| OpenpiError::ConfigRead {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates key-map YAML text.
    pub fn from_yaml_str(text: &str) -> Result<Self> {
        Self::parse(text, Path::new("<inline>"))
    }

    fn parse(text: &str, path: &Path) -> Result<Self> {
        let file: KeyMapFile =
            serde_yaml::from_str(text).map_err(|source| OpenpiError::ConfigParse {
                path: path.to_path_buf(),
                source,
            })?;
        Self::new(file)
    }

    /// Validates a parsed file.
    pub fn new(file: KeyMapFile) -> Result<Self> {
        if file.cameras.is_empty() && file.state.is_empty() {
            return Err(OpenpiError::ConfigInvalid {
                field: "cameras, state".into(),
                value: "{}".into(),
                reason: "the key map must map at least one camera or state field".into(),
            });
        }
        let mut cameras = Vec::with_capacity(file.cameras.len());
        for (name, entry) in &file.cameras {
            cameras.push(Camera {
                name: name.clone(),
                path: resolve_key(&format!("cameras.{name}.key"), &entry.key)?,
                layout: entry.layout,
            });
        }
        let mut state = Vec::with_capacity(file.state.len());
        for (name, entry) in &file.state {
            if let Some([start, end]) = entry.slice {
                if start >= end {
                    return Err(OpenpiError::ConfigInvalid {
                        field: format!("state.{name}.slice"),
                        value: format!("[{start}, {end}]"),
                        reason: "start must be below end ([start, end) is half-open)".into(),
                    });
                }
            }
            state.push(StateField {
                name: name.clone(),
                path: resolve_key(&format!("state.{name}.key"), &entry.key)?,
                slice: entry.slice.map(|[s, e]| (s, e)),
            });
        }
        let prompt = match &file.prompt {
            Some(p) => Some(PromptField {
                path: resolve_key("prompt.key", &p.key)?,
                default: p.default.clone(),
            }),
            None => None,
        };
        let ignore = file
            .ignore_keys
            .iter()
            .map(|k| resolve_key("ignore_keys", k))
            .collect::<Result<Vec<_>>>()?;
        // A camera's image is moved out of the observation, so nothing else may read its key;
        // state fields may share a key (slices of one vector).
        let mut used: Vec<(String, &Vec<String>)> = Vec::new();
        used.extend(
            cameras
                .iter()
                .map(|c| (format!("cameras.{}", c.name), &c.path)),
        );
        used.extend(state.iter().map(|f| (format!("state.{}", f.name), &f.path)));
        used.extend(prompt.iter().map(|p| ("prompt".to_string(), &p.path)));
        for (i, (a, pa)) in used.iter().enumerate() {
            for (b, pb) in &used[i + 1..] {
                let both_state = a.starts_with("state.") && b.starts_with("state.");
                let overlap = pa.starts_with(pb) || pb.starts_with(pa);
                if overlap && !(both_state && pa == pb) {
                    return Err(OpenpiError::ConfigInvalid {
                        field: format!("{a}.key"),
                        value: show(pa),
                        reason: format!("overlaps {b}.key `{}`", show(pb)),
                    });
                }
            }
        }
        let map = Self {
            cameras,
            state,
            prompt,
            extra_keys: file.extra_keys,
            ignore,
        };
        for ig in &map.ignore {
            if let Some(used) = map
                .used_paths()
                .find(|u| u.starts_with(ig) || ig.starts_with(u))
            {
                return Err(OpenpiError::ConfigInvalid {
                    field: "ignore_keys".into(),
                    value: show(ig),
                    reason: format!("overlaps the mapped key `{}`", show(used)),
                });
            }
        }
        Ok(map)
    }

    /// The model camera names this map produces.
    pub fn camera_names(&self) -> impl Iterator<Item = &str> {
        self.cameras.iter().map(|c| c.name.as_str())
    }

    /// The model state fields this map produces, with their width when a slice fixes it.
    pub fn state_fields(&self) -> impl Iterator<Item = (&str, Option<usize>)> {
        self.state
            .iter()
            .map(|f| (f.name.as_str(), f.slice.map(|(s, e)| e - s)))
    }

    /// Whether observations carry a prompt.
    pub fn has_prompt(&self) -> bool {
        self.prompt.is_some()
    }

    fn used_paths(&self) -> impl Iterator<Item = &Vec<String>> {
        self.cameras
            .iter()
            .map(|c| &c.path)
            .chain(self.state.iter().map(|f| &f.path))
            .chain(self.prompt.iter().map(|p| &p.path))
    }

    /// Maps one decoded observation (consumed, so image bytes move rather than copy).
    pub fn map(&self, observation: Value) -> Result<MappedObservation> {
        if !matches!(observation, Value::Map(_)) {
            return Err(OpenpiError::NotADict {
                found: observation.type_name(),
            });
        }
        if self.extra_keys == ExtraKeys::Reject {
            let mut unknown = Vec::new();
            self.collect_unknown(&observation, &mut Vec::new(), &mut unknown);
            if !unknown.is_empty() {
                return Err(OpenpiError::UnknownKeys { keys: unknown });
            }
        }
        let mut observation = observation;
        let mut out = MappedObservation::default();
        for cam in &self.cameras {
            let v = take(&mut observation, &cam.path, &format!("camera {}", cam.name))?;
            out.images
                .insert(cam.name.clone(), to_image(v, &cam.path, cam.layout)?);
        }
        // Several fields may slice one vector, so state is read without taking it.
        for field in &self.state {
            let v = lookup(&observation, &field.path, &format!("state {}", field.name))?;
            out.state
                .insert(field.name.clone(), to_state(v, &field.path, field)?);
        }
        if let Some(p) = &self.prompt {
            out.prompt = Some(prompt_text(&observation, p)?);
        }
        Ok(out)
    }

    /// Paths of `value`'s keys (below `prefix`) that the map does not account for.
    fn collect_unknown(&self, value: &Value, prefix: &mut Vec<String>, out: &mut Vec<String>) {
        let Value::Map(entries) = value else {
            return;
        };
        for (k, v) in entries {
            let Some(key) = k.key_text() else {
                out.push(format!("{}{k:?}", show_prefix(prefix)));
                continue;
            };
            prefix.push(key.to_owned());
            let used = self.used_paths().chain(self.ignore.iter());
            let (mut exact, mut below) = (false, false);
            for u in used {
                exact |= u == prefix;
                below |= u.len() > prefix.len() && u.starts_with(prefix);
            }
            if exact {
                // Accounted for as a whole.
            } else if below && matches!(v, Value::Map(_)) {
                self.collect_unknown(v, prefix, out);
            } else {
                out.push(show(prefix));
            }
            prefix.pop();
        }
    }
}

fn show_prefix(prefix: &[String]) -> String {
    if prefix.is_empty() {
        String::new()
    } else {
        format!("{}/", show(prefix))
    }
}

fn missing(root: &Value, path: &[String], depth: usize, needed_for: &str) -> OpenpiError {
    let mut level = root;
    for k in &path[..depth] {
        match level.get(k) {
            Some(v) => level = v,
            None => break,
        }
    }
    let available = match level {
        Value::Map(entries) => entries
            .iter()
            .map(|(k, _)| k.key_text().map_or_else(|| format!("{k:?}"), str::to_owned))
            .collect(),
        _ => Vec::new(),
    };
    OpenpiError::MissingKey {
        key: show(path),
        needed_for: needed_for.into(),
        available,
    }
}

fn lookup<'v>(root: &'v Value, path: &[String], needed_for: &str) -> Result<&'v Value> {
    let mut v = root;
    for (i, k) in path.iter().enumerate() {
        v = v.get(k).ok_or_else(|| missing(root, path, i, needed_for))?;
    }
    Ok(v)
}

/// Removes and returns the value at `path`.
fn take(root: &mut Value, path: &[String], needed_for: &str) -> Result<Value> {
    lookup(root, path, needed_for)?;
    let mut v = &mut *root;
    for (i, k) in path.iter().enumerate() {
        let Value::Map(entries) = v else {
            break;
        };
        let Some(pos) = entries
            .iter()
            .position(|(key, _)| key.key_text() == Some(k))
        else {
            break;
        };
        if i + 1 == path.len() {
            return Ok(std::mem::replace(&mut entries[pos].1, Value::Nil));
        }
        v = &mut entries[pos].1;
    }
    // `lookup` just found it; reaching here would mean the tree changed in between.
    Err(missing(root, path, 0, needed_for))
}

fn to_image(v: Value, path: &[String], layout: ImageLayout) -> Result<CameraImage> {
    let key = show(path);
    let Value::NdArray(a) = v else {
        return Err(OpenpiError::WrongType {
            key,
            expected: "a uint8 image array [H, W, 3] or [3, H, W]".into(),
            found: v.type_name(),
        });
    };
    if a.dtype() != DType::U8 {
        return Err(OpenpiError::WrongType {
            key,
            expected: "a uint8 image array (convert float images to uint8 on the robot)".into(),
            found: format!("dtype {}", a.dtype().numpy_str()),
        });
    }
    let shape = a.shape().to_vec();
    let bad = |reason: &str| OpenpiError::ImageShape {
        key: key.clone(),
        shape: shape.clone(),
        reason: reason.into(),
    };
    let &[d0, d1, d2] = shape.as_slice() else {
        return Err(bad("must have 3 dimensions ([H, W, 3] or [3, H, W])"));
    };
    let chw = match layout {
        ImageLayout::Hwc => false,
        ImageLayout::Chw => true,
        ImageLayout::Auto => d2 != 3 && d0 == 3,
    };
    let (h, w, c) = if chw { (d1, d2, d0) } else { (d0, d1, d2) };
    if c != 3 {
        return Err(bad(if chw {
            "has a first dimension other than 3; layout chw needs RGB planes"
        } else {
            "has a last dimension other than 3; layout hwc needs RGB pixels"
        }));
    }
    if h == 0 || w == 0 {
        return Err(bad("has no pixels"));
    }
    let (Ok(width), Ok(height)) = (u32::try_from(w), u32::try_from(h)) else {
        return Err(bad("is wider or taller than 2^32 - 1"));
    };
    let data = a.into_data();
    let rgb = if chw { chw_to_hwc(&data, h, w) } else { data };
    Ok(CameraImage { width, height, rgb })
}

/// `[3, H, W]` planes → `[H, W, 3]` pixels.
fn chw_to_hwc(planes: &[u8], h: usize, w: usize) -> Vec<u8> {
    let plane = h * w;
    let mut out = vec![0u8; plane * 3];
    for (i, px) in out.chunks_exact_mut(3).enumerate() {
        for (c, slot) in px.iter_mut().enumerate() {
            *slot = planes[c * plane + i];
        }
    }
    out
}

fn to_state(v: &Value, path: &[String], field: &StateField) -> Result<Vec<f64>> {
    let key = show(path);
    let wrong = |found: String| OpenpiError::WrongType {
        key: key.clone(),
        expected: "a number, a list of numbers or a 1-d numeric array".into(),
        found,
    };
    let number = |v: &Value| match v {
        Value::Float(f) => Some(*f),
        Value::Int(i) => Some(*i as f64),
        Value::UInt(u) => Some(*u as f64),
        Value::Bool(b) => Some(f64::from(u8::from(*b))),
        Value::NdArray(a) if a.shape().is_empty() && a.dtype().is_numeric() => {
            a.to_f64_vec("").ok().and_then(|v| v.first().copied())
        }
        _ => None,
    };
    let values = match v {
        Value::NdArray(a) if a.shape().len() <= 1 => a.to_f64_vec(&key)?,
        Value::NdArray(_) => {
            return Err(OpenpiError::WrongType {
                key: key.clone(),
                expected: "a 1-d numeric array (flatten it on the robot)".into(),
                found: v.type_name(),
            })
        }
        Value::Array(items) => items
            .iter()
            .map(|i| number(i).ok_or_else(|| wrong(format!("a list holding {}", i.type_name()))))
            .collect::<Result<Vec<_>>>()?,
        other => vec![number(other).ok_or_else(|| wrong(other.type_name()))?],
    };
    let (start, end) = field.slice.unwrap_or((0, values.len()));
    if end > values.len() {
        return Err(OpenpiError::SliceOutOfRange {
            key,
            field: field.name.clone(),
            start,
            end,
            len: values.len(),
        });
    }
    let out = values[start..end].to_vec();
    if let Some((i, &value)) = out.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(OpenpiError::NonFinite {
            key,
            index: start + i,
            value,
        });
    }
    Ok(out)
}

fn prompt_text(root: &Value, p: &PromptField) -> Result<String> {
    let key = show(&p.path);
    let found = match lookup(root, &p.path, "the prompt") {
        Ok(Value::Nil) | Err(OpenpiError::MissingKey { .. }) if p.default.is_some() => None,
        Ok(v) => Some(v),
        Err(e) => return Err(e),
    };
    let Some(v) = found else {
        return Ok(p.default.clone().unwrap_or_default());
    };
    match v {
        Value::Str(s) => Ok(s.clone()),
        Value::Bin(b) => String::from_utf8(b.clone()).map_err(|e| OpenpiError::InvalidText {
            what: key,
            reason: e.to_string(),
        }),
        Value::NdArray(a) => a.to_text(&key),
        other => Err(OpenpiError::WrongType {
            key,
            expected: "a string".into(),
            found: other.type_name(),
        }),
    }
}

#[cfg(test)]
#[path = "mapping_tests.rs"]
mod tests;
