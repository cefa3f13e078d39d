//! Checkpoint-side configuration files of a Foundry-VLA policy, parsed into typed structs.
//!
//! What it owns: reading and validating `config_normalizer.yaml` ([`NormalizationParams`]),
//! `config_processor.yaml` or the `data:` section of a model's `config.yaml`
//! ([`RoboticsDataParams`]), `preprocessing_config.yaml` ([`PreprocessingConfig`]) and
//! `stats.json` ([`Stats`]). It does not interpret them: the normalizer, adapter and image code do.
//!
//! In: file paths or document text. Out: typed structs, or a [`PolicyError`] naming the file and
//! the key. Spec: foundry-vla.md §3 (normalizer files, stats layout) and §5.3 (preprocessing
//! config); golden README `policy_io` → "The checkpoint-side config files".
//!
//! Keys follow the reference writers (`draccus.dump` of the dataclasses, `json.dump` of the stats)
//! one for one. Unknown keys are ignored because the writers dump every dataclass field, most of
//! which concern training. A default is used only where the reference has the same one; those
//! places say so.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{self, Deserializer, MapAccess, Visitor};
use serde::Deserialize;

use crate::error::{PolicyError, Result};
use crate::images::{ResizeMethod, MAX_IMAGE_SIDE};

/// Largest YAML config accepted; real ones are a few kilobytes.
pub const MAX_CONFIG_BYTES: u64 = 16 << 20;
/// Largest stats.json accepted; T-Digest states can make real files large.
pub const MAX_STATS_BYTES: u64 = 512 << 20;
/// Largest lowdim window (past + 1 + future) accepted; presets use 11 or 16.
pub const MAX_LOWDIM_TIMESTEPS: usize = 1024;
/// Largest image timestep span accepted; presets use 2 (t−1, t0).
pub const MAX_IMAGE_TIMESTEPS: usize = 64;

/// Reads a whole file after checking its size against `limit`.
pub(crate) fn read_limited(path: &Path, limit: u64) -> Result<String> {
    let io = |source| PolicyError::Io {
        path: path.to_path_buf(),
        source,
    };
    let size = std::fs::metadata(path).map_err(io)?.len();
    if size > limit {
        return Err(PolicyError::FileTooLarge {
            path: path.to_path_buf(),
            size,
            limit,
        });
    }
    std::fs::read_to_string(path).map_err(io)
}

fn config_err(file: &str, err: impl fmt::Display) -> PolicyError {
    PolicyError::Config {
        file: file.to_string(),
        message: err.to_string(),
    }
}

/// How one field's center and scale are derived from its statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum NormalizationMethod {
    /// center = mean, scale = std (never re-centered).
    #[serde(rename = "std")]
    Std,
    /// center = p5, scale = p95 − p5.
    #[serde(rename = "percentile_5_95")]
    Percentile5To95,
    /// center = p1, scale = p99 − p1 (the LBM preset).
    #[serde(rename = "percentile_1_99")]
    Percentile1To99,
    /// center = min, scale = max − min.
    #[serde(rename = "min_max")]
    MinMax,
}

impl NormalizationMethod {
    /// The name the config files use.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Std => "std",
            Self::Percentile5To95 => "percentile_5_95",
            Self::Percentile1To99 => "percentile_1_99",
            Self::MinMax => "min_max",
        }
    }
}

/// Whether statistics are one vector for all timesteps or one row per timestep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum NormalizationScope {
    /// Stats of shape `[D]`, broadcast over time.
    #[serde(rename = "global")]
    Global,
    /// Stats of shape `[T_stats, D]`, cropped around the anchor.
    #[serde(rename = "per_timestep")]
    PerTimestep,
}

/// One entry of `field_configs` (`FieldNormalizationParams` in the reference).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct FieldNormalizationParams {
    /// When false the field passes through unnormalized.
    pub enabled: bool,
    /// How center and scale are computed.
    pub method: NormalizationMethod,
    /// Global or per-timestep statistics.
    pub scope: NormalizationScope,
    /// Lower bound on the scale.
    pub epsilon: f64,
}

/// `config_normalizer.yaml` (`NormalizationParams` in the reference), also nested as
/// `normalization:` inside the data params.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct NormalizationParams {
    /// Master switch.
    pub enabled: bool,
    /// Default method for fields without a field config.
    pub method: NormalizationMethod,
    /// Default scope.
    pub scope: NormalizationScope,
    /// Default epsilon.
    pub epsilon: f64,
    /// Re-center percentile and min/max methods so that [lo, hi] maps to [−1, 1].
    pub centered_norm: bool,
    /// Per-field overrides, in file order: the lookup falls back to the first key that is a
    /// substring of the field name, so the order matters.
    #[serde(deserialize_with = "ordered_map")]
    pub field_configs: Vec<(String, FieldNormalizationParams)>,
    /// Only these fields are normalized.
    pub include_fields: Vec<String>,
    /// Past steps of the preprocessing window: the stats anchor index.
    #[serde(default)]
    pub lowdim_past_timesteps: Option<usize>,
    /// Future steps of the preprocessing window.
    #[serde(default)]
    pub lowdim_future_timesteps: Option<usize>,
}

impl NormalizationParams {
    /// Parses `config_normalizer.yaml` text; `file` labels errors.
    pub fn from_yaml_str(text: &str, file: &str) -> Result<Self> {
        serde_yaml::from_str(text).map_err(|e| config_err(file, e))
    }

    /// Reads and parses a `config_normalizer.yaml`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = read_limited(path, MAX_CONFIG_BYTES)?;
        Self::from_yaml_str(&text, &path.display().to_string())
    }
}

/// Deserializes a mapping into a vector of pairs, keeping document order.
fn ordered_map<'de, D, T>(deserializer: D) -> std::result::Result<Vec<(String, T)>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    struct Ordered<T>(std::marker::PhantomData<T>);
    impl<'de, T: Deserialize<'de>> Visitor<'de> for Ordered<T> {
        type Value = Vec<(String, T)>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a mapping from field names to field configs")
        }
        fn visit_unit<E: de::Error>(self) -> std::result::Result<Self::Value, E> {
            Ok(Vec::new())
        }
        fn visit_map<A: MapAccess<'de>>(
            self,
            mut map: A,
        ) -> std::result::Result<Self::Value, A::Error> {
            let mut out = Vec::new();
            while let Some((k, v)) = map.next_entry::<String, T>()? {
                out.push((k, v));
            }
            Ok(out)
        }
    }
    deserializer.deserialize_any(Ordered(std::marker::PhantomData))
}

/// One `pose_groups` entry: the absolute position and rotation fields that form one SE(3) pose.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct PoseGroup {
    /// Group name (informational).
    pub name: String,
    /// The xyz field, without `_relative`.
    pub position_key: String,
    /// The rot_6d field, without `_relative`.
    pub rotation_key: String,
}

/// `augmentation:` of the data params; only the crop shape matters at inference.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct AugmentationParams {
    /// Image augmentation.
    pub image: ImageAugmentationParams,
}

/// `augmentation.image:`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct ImageAugmentationParams {
    /// `augmentation.image.crop:`.
    pub crop: CropParams,
}

/// `augmentation.image.crop:`. At inference the crop is always a center crop of this shape.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct CropParams {
    /// [height, width] as the reference indexes it (`shape[0]` is passed as the height).
    pub shape: [u32; 2],
}

/// The part of `normalization:` inside the data params the processor reads.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct DataNormalizationSwitch {
    /// The processor normalizes lowdim fields only when this is true.
    pub enabled: bool,
}

fn default_true() -> bool {
    true
}

/// `RoboticsDataParams`: `config_processor.yaml`, identical to `config.yaml`'s `data:` section.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RoboticsDataParams {
    /// Action fields in model order (relative ones end in `_relative`).
    pub action_fields: Vec<String>,
    /// Proprioception fields in model order.
    pub proprioception_fields: Vec<String>,
    /// Pose groups tying xyz and rot_6d fields together.
    #[serde(default)]
    pub pose_groups: Vec<PoseGroup>,
    /// Camera names, which are also the observation's camera keys.
    pub camera_names: Vec<String>,
    /// Image timesteps relative to now, e.g. [-1, 0].
    pub image_indices: Vec<i64>,
    /// `<camera>_t<index>` names, timestep-major. Derived from cameras and indices when absent,
    /// as the reference's `__post_init__` does.
    #[serde(default)]
    pub image_names: Vec<String>,
    /// Past steps of the model's lowdim window (the tensor anchor).
    pub lowdim_past_timesteps: usize,
    /// Future steps of the model's lowdim window.
    pub lowdim_future_timesteps: usize,
    /// Augmentation settings; the crop shape is used at inference.
    pub augmentation: AugmentationParams,
    /// Hub name of the VLM processor (informational here: files come from a local folder).
    pub processor: String,
    /// Overrides passed to the HF processor call, e.g. `{do_image_splitting: false}`.
    #[serde(default)]
    pub processor_kwargs: BTreeMap<String, serde_json::Value>,
    /// true selects the fast (torchvision) image processor. Defaults to true, as in the reference.
    #[serde(default = "default_true")]
    pub use_hf_fast_tokenizer: bool,
    /// Image tokens per image for processors without their own setting.
    #[serde(default)]
    pub img_num_tokens: Option<usize>,
    /// The ViT's native size (informational here).
    #[serde(default)]
    pub image_size: Option<u32>,
    /// Zero-pad missing cameras instead of dropping them. Reference default false.
    #[serde(default)]
    pub pad_missing_images: bool,
    /// Declared action width, checked against the stats when present.
    #[serde(default)]
    pub action_dim: Option<usize>,
    /// Declared proprio width, checked against the stats when present.
    #[serde(default)]
    pub proprioception_dim: Option<usize>,
    /// The processor's normalization switch.
    pub normalization: DataNormalizationSwitch,
}

impl RoboticsDataParams {
    /// Parses either a `config_processor.yaml` or a model `config.yaml` (taking its `data:`
    /// section). `file` labels errors.
    pub fn from_yaml_str(text: &str, file: &str) -> Result<Self> {
        let doc: serde_yaml::Value = serde_yaml::from_str(text).map_err(|e| config_err(file, e))?;
        let (section, label) = match &doc {
            serde_yaml::Value::Mapping(m) if !m.contains_key("action_fields") => {
                match m.get("data") {
                    Some(data @ serde_yaml::Value::Mapping(_)) => {
                        (data.clone(), format!("{file}: data"))
                    }
                    _ => (doc.clone(), file.to_string()),
                }
            }
            _ => (doc.clone(), file.to_string()),
        };
        let mut params: Self =
            serde_yaml::from_value(section).map_err(|e| config_err(&label, e))?;
        params.finish(&label)?;
        Ok(params)
    }

    /// Reads a `config_processor.yaml` or `config.yaml`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = read_limited(path, MAX_CONFIG_BYTES)?;
        Self::from_yaml_str(&text, &path.display().to_string())
    }

    /// The image names the reference derives: all cameras at each index, index-major.
    pub fn derived_image_names(&self) -> Vec<String> {
        let mut names = Vec::with_capacity(self.image_indices.len() * self.camera_names.len());
        for idx in &self.image_indices {
            for cam in &self.camera_names {
                names.push(format!("{cam}_t{idx}"));
            }
        }
        names
    }

    fn finish(&mut self, file: &str) -> Result<()> {
        if self.image_names.is_empty() {
            self.image_names = self.derived_image_names();
        }
        for name in &self.image_names {
            parse_image_name(name).ok_or_else(|| PolicyError::InvalidConfigValue {
                file: file.to_string(),
                field: "image_names".into(),
                value: format!("{name:?}"),
                reason: "expected `<camera>_t<integer>`".into(),
            })?;
        }
        let [h, w] = self.augmentation.image.crop.shape;
        if !(1..=MAX_IMAGE_SIDE).contains(&h) || !(1..=MAX_IMAGE_SIDE).contains(&w) {
            return Err(PolicyError::InvalidConfigValue {
                file: file.to_string(),
                field: "augmentation.image.crop.shape".into(),
                value: format!("[{h}, {w}]"),
                reason: format!("each side must be 1..={MAX_IMAGE_SIDE}"),
            });
        }
        let steps = self.lowdim_past_timesteps as u64 + 1 + self.lowdim_future_timesteps as u64;
        if steps > MAX_LOWDIM_TIMESTEPS as u64 {
            return Err(PolicyError::InvalidConfigValue {
                file: file.to_string(),
                field: "lowdim_past_timesteps + 1 + lowdim_future_timesteps".into(),
                value: steps.to_string(),
                reason: format!("at most {MAX_LOWDIM_TIMESTEPS}"),
            });
        }
        let span = self
            .image_names
            .iter()
            .filter_map(|n| parse_image_name(n))
            .map(|(_, t)| t);
        let (lo, hi) = span.fold((i64::MAX, i64::MIN), |(lo, hi), t| (lo.min(t), hi.max(t)));
        if lo <= hi && (hi > 0 || hi.saturating_sub(lo) >= MAX_IMAGE_TIMESTEPS as i64) {
            return Err(PolicyError::InvalidConfigValue {
                file: file.to_string(),
                field: "image_names".into(),
                value: format!("timesteps {lo}..={hi}"),
                reason: format!(
                    "image timesteps must be <= 0 and span fewer than {MAX_IMAGE_TIMESTEPS}"
                ),
            });
        }
        Ok(())
    }
}

/// Splits `<camera>_t<index>` at the last `_t`, as the reference's `rsplit("_t", 1)` does.
pub fn parse_image_name(name: &str) -> Option<(&str, i64)> {
    let pos = name.rfind("_t")?;
    let idx = name[pos + 2..].parse::<i64>().ok()?;
    Some((&name[..pos], idx))
}

/// The parts of `preprocessing_config.yaml` inference needs.
#[derive(Debug, Clone, PartialEq)]
pub struct PreprocessingConfig {
    /// Target of `resize_and_crop_image`, as (width, height).
    pub resize_images_size: (u32, u32),
    /// `image_resizing_method`, stored by name in capitals and lowercased by the policy;
    /// `center_crop` when absent, as in the reference.
    pub image_resizing_method: ResizeMethod,
    /// Past steps of the preprocessing window.
    pub past_lowdim_steps: Option<usize>,
    /// Future steps of the preprocessing window.
    pub future_lowdim_steps: Option<usize>,
}

impl PreprocessingConfig {
    /// Parses the document. The multi-source layout (`{0: {...}, 1: {...}}`, all keys integers)
    /// uses source 0, as the reference does.
    pub fn from_yaml_str(text: &str, file: &str) -> Result<Self> {
        let doc: serde_yaml::Value = serde_yaml::from_str(text).map_err(|e| config_err(file, e))?;
        let map = doc
            .as_mapping()
            .ok_or_else(|| config_err(file, "top level is not a mapping"))?;
        let all_int = !map.is_empty()
            && map
                .keys()
                .all(|k| k.as_i64().is_some() || k.as_u64().is_some());
        let entry = if all_int {
            let zero = map
                .iter()
                .find(|(k, _)| k.as_i64() == Some(0))
                .map(|(_, v)| v)
                .ok_or_else(|| PolicyError::MissingConfigField {
                    file: file.into(),
                    field: "0".into(),
                })?;
            zero.as_mapping()
                .ok_or_else(|| config_err(file, "source 0 is not a mapping"))?
        } else {
            map
        };
        let size = entry
            .get("resize_images_size")
            .filter(|v| !v.is_null())
            .ok_or_else(|| PolicyError::MissingConfigField {
                file: file.into(),
                field: "resize_images_size".into(),
            })?;
        let size: Vec<u32> = serde_yaml::from_value(size.clone())
            .map_err(|e| config_err(file, format!("resize_images_size: {e}")))?;
        let resize_images_size = match size.as_slice() {
            [w, h] if (1..=MAX_IMAGE_SIDE).contains(w) && (1..=MAX_IMAGE_SIDE).contains(h) => {
                (*w, *h)
            }
            _ => {
                return Err(PolicyError::InvalidConfigValue {
                    file: file.into(),
                    field: "resize_images_size".into(),
                    value: format!("{size:?}"),
                    reason: format!("expected [width, height], each 1..={MAX_IMAGE_SIDE}"),
                })
            }
        };
        let image_resizing_method = match entry.get("image_resizing_method") {
            None | Some(serde_yaml::Value::Null) => ResizeMethod::CenterCrop,
            Some(serde_yaml::Value::String(s)) => {
                ResizeMethod::from_name(s).ok_or_else(|| PolicyError::InvalidConfigValue {
                    file: file.into(),
                    field: "image_resizing_method".into(),
                    value: format!("{s:?}"),
                    reason: "expected CENTER_CROP, RESIZE_NO_CROP or RESIZE_FIT".into(),
                })?
            }
            Some(other) => {
                return Err(PolicyError::InvalidConfigValue {
                    file: file.into(),
                    field: "image_resizing_method".into(),
                    value: format!("{other:?}"),
                    reason: "expected a method name".into(),
                })
            }
        };
        let steps = |key: &str| -> Result<Option<usize>> {
            match entry.get(key) {
                None | Some(serde_yaml::Value::Null) => Ok(None),
                Some(v) => serde_yaml::from_value(v.clone())
                    .map(Some)
                    .map_err(|e| config_err(file, format!("{key}: {e}"))),
            }
        };
        Ok(Self {
            resize_images_size,
            image_resizing_method,
            past_lowdim_steps: steps("past_lowdim_steps")?,
            future_lowdim_steps: steps("future_lowdim_steps")?,
        })
    }

    /// Reads a `preprocessing_config.yaml`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = read_limited(path, MAX_CONFIG_BYTES)?;
        Self::from_yaml_str(&text, &path.display().to_string())
    }
}

/// One field's entry in stats.json. Global statistics are `[D]`; `*_per_timestep` are `[T_stats, D]`.
/// Values are kept as the f64 the JSON holds; the normalizer rounds them to f32 as torch does.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[allow(missing_docs)]
pub struct FieldStats {
    #[serde(default)]
    pub mean: Option<Vec<f64>>,
    #[serde(default)]
    pub std: Option<Vec<f64>>,
    #[serde(default)]
    pub min: Option<Vec<f64>>,
    #[serde(default)]
    pub max: Option<Vec<f64>>,
    #[serde(default)]
    pub percentile_1: Option<Vec<f64>>,
    #[serde(default)]
    pub percentile_5: Option<Vec<f64>>,
    #[serde(default)]
    pub percentile_95: Option<Vec<f64>>,
    #[serde(default)]
    pub percentile_99: Option<Vec<f64>>,
    #[serde(default)]
    pub mean_per_timestep: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub std_per_timestep: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub min_per_timestep: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub max_per_timestep: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub percentile_1_per_timestep: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub percentile_5_per_timestep: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub percentile_95_per_timestep: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub percentile_99_per_timestep: Option<Vec<Vec<f64>>>,
}

impl FieldStats {
    /// A global statistic by its stats.json key.
    pub fn global(&self, key: &str) -> Option<&[f64]> {
        let v = match key {
            "mean" => &self.mean,
            "std" => &self.std,
            "min" => &self.min,
            "max" => &self.max,
            "percentile_1" => &self.percentile_1,
            "percentile_5" => &self.percentile_5,
            "percentile_95" => &self.percentile_95,
            "percentile_99" => &self.percentile_99,
            _ => return None,
        };
        v.as_deref()
    }

    /// A per-timestep statistic by its stats.json key.
    pub fn per_timestep(&self, key: &str) -> Option<&[Vec<f64>]> {
        let v = match key {
            "mean_per_timestep" => &self.mean_per_timestep,
            "std_per_timestep" => &self.std_per_timestep,
            "min_per_timestep" => &self.min_per_timestep,
            "max_per_timestep" => &self.max_per_timestep,
            "percentile_1_per_timestep" => &self.percentile_1_per_timestep,
            "percentile_5_per_timestep" => &self.percentile_5_per_timestep,
            "percentile_95_per_timestep" => &self.percentile_95_per_timestep,
            "percentile_99_per_timestep" => &self.percentile_99_per_timestep,
            _ => return None,
        };
        v.as_deref()
    }
}

/// stats.json: one [`FieldStats`] per field name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Stats {
    /// Entries by field name.
    pub fields: BTreeMap<String, FieldStats>,
}

impl Stats {
    /// Parses stats.json text. A list of stats (several datasets to merge) is refused: the
    /// checkpoint's stats.json is already merged.
    pub fn from_json_str(text: &str, file: &str) -> Result<Self> {
        let fields: BTreeMap<String, FieldStats> =
            serde_json::from_str(text).map_err(|e| config_err(file, e))?;
        Ok(Self { fields })
    }

    /// Reads a stats.json.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = read_limited(path, MAX_STATS_BYTES)?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// The entry of one field.
    pub fn get(&self, field: &str) -> Option<&FieldStats> {
        self.fields.get(field)
    }
}

/// All checkpoint-side files the policy I/O path reads, loaded from one checkpoint folder.
#[derive(Debug, Clone)]
pub struct CheckpointConfigs {
    /// Data params from `config_processor.yaml`, or `config.yaml`'s `data:` when the former is absent.
    pub data: RoboticsDataParams,
    /// `config_normalizer.yaml`.
    pub normalization: NormalizationParams,
    /// `stats.json`.
    pub stats: Stats,
    /// `preprocessing_config.yaml`.
    pub preprocessing: PreprocessingConfig,
}

impl CheckpointConfigs {
    /// Loads the four files from a checkpoint folder.
    pub fn load(dir: &Path) -> Result<Self> {
        let processor = dir.join("config_processor.yaml");
        let data_path = if processor.exists() {
            processor
        } else {
            dir.join("config.yaml")
        };
        if !data_path.exists() {
            return Err(missing(
                dir,
                "config_processor.yaml (or config.yaml with a data: section)",
            ));
        }
        let need = |name: &str| -> Result<PathBuf> {
            let p = dir.join(name);
            if p.exists() {
                Ok(p)
            } else {
                Err(missing(dir, name))
            }
        };
        Ok(Self {
            data: RoboticsDataParams::from_file(&data_path)?,
            normalization: NormalizationParams::from_file(&need("config_normalizer.yaml")?)?,
            stats: Stats::from_file(&need("stats.json")?)?,
            preprocessing: PreprocessingConfig::from_file(&need("preprocessing_config.yaml")?)?,
        })
    }
}

fn missing(dir: &Path, file: &str) -> PolicyError {
    PolicyError::MissingConfigField {
        file: dir.display().to_string(),
        field: file.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_names_split_at_the_last_t() {
        assert_eq!(
            parse_image_name("scene_right_0_t-1"),
            Some(("scene_right_0", -1))
        );
        assert_eq!(parse_image_name("wrist_t_cam_t0"), Some(("wrist_t_cam", 0)));
        assert_eq!(parse_image_name("nocam"), None);
        assert_eq!(parse_image_name("cam_tx"), None);
    }

    #[test]
    fn data_params_load_from_a_model_config_data_section() {
        let text = "model: {type: x}\ndata:\n  action_fields: [a]\n  proprioception_fields: [b]\n  camera_names: [c0, c1]\n  image_indices: [-1, 0]\n  lowdim_past_timesteps: 2\n  lowdim_future_timesteps: 8\n  augmentation: {image: {crop: {shape: [224, 224]}}}\n  processor: p\n  normalization: {enabled: true}\n";
        let p = RoboticsDataParams::from_yaml_str(text, "config.yaml").unwrap();
        assert_eq!(p.image_names, ["c0_t-1", "c1_t-1", "c0_t0", "c1_t0"]);
        assert!(p.use_hf_fast_tokenizer);
    }

    #[test]
    fn missing_data_field_is_named() {
        let text = "action_fields: [a]\nproprioception_fields: [b]\n";
        let err = RoboticsDataParams::from_yaml_str(text, "config_processor.yaml").unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("config_processor.yaml") && msg.contains("camera_names"),
            "{msg}"
        );
    }

    #[test]
    fn unknown_method_is_named() {
        let text = "enabled: true\nmethod: median\nscope: global\nepsilon: 0.01\ncentered_norm: true\nfield_configs: {}\ninclude_fields: []\n";
        let msg = NormalizationParams::from_yaml_str(text, "config_normalizer.yaml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("median") && msg.contains("method"), "{msg}");
    }

    #[test]
    fn preprocessing_config_without_size_is_refused() {
        let err = PreprocessingConfig::from_yaml_str(
            "0: {image_resizing_method: CENTER_CROP}\n",
            "pp.yaml",
        )
        .unwrap_err();
        assert!(
            matches!(err, PolicyError::MissingConfigField { ref field, .. } if field == "resize_images_size")
        );
        let err = PreprocessingConfig::from_yaml_str(
            "resize_images_size: [4, 4]\nimage_resizing_method: STRETCH\n",
            "pp.yaml",
        )
        .unwrap_err();
        assert!(err.to_string().contains("STRETCH"));
    }
}
