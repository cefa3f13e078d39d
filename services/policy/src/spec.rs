//! Everything one checkpoint fixes about the policy I/O path, validated once and shared by all
//! client sessions.
//!
//! What it owns: [`PolicySpec`], built from the checkpoint files ([`CheckpointConfigs`]), the
//! processor folder and [`PolicyOptions`]. It checks the stats widths, builds the client-side
//! [`PolicyLayout`] (fields, windows, image slots, gripper snap values), resolves the relative
//! pose groups and the image chain settings, and refuses configurations the reference code would
//! crash on or mishandle. The per-client state lives in `cadence`, the encoding of a replan
//! window into model tensors (and of a chunk back into absolute actions) in `replan`.
//!
//! Spec: foundry-vla.md §1.8 (I/O sizes), §3, §5.2–5.4; golden README `policy_io` → adapter
//! trace config.

use std::path::Path;
use std::sync::Arc;

use crate::config::{CheckpointConfigs, RoboticsDataParams};
use crate::error::{PolicyError, Result};
use crate::gripper::{GripperField, DEFAULT_CLOSE_THRESHOLD, DEFAULT_OPEN_THRESHOLD};
use crate::images::ResizeMethod;
pub use crate::layout::{ImageSlotSpec, LowdimField};
use crate::layout::{LayoutParams, PolicyLayout};
use crate::normalizer::RoboticsNormalizer;
use crate::observation::{FieldComponent, FieldMapping};
use crate::processor::{ProcessorVariant, SmolVlmImageConfig, SmolVlmImageProcessor};
use crate::prompt::{ChatTemplate, PromptProcessor};

/// Serving options that are not in the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyOptions {
    /// Replan when the per-client counter modulo this equals this − 1.
    pub open_loop_steps: usize,
    /// Closed → open when the `[0, 1]` gripper value rises above this.
    pub gripper_open_threshold: f64,
    /// Open → closed when it falls below this.
    pub gripper_close_threshold: f64,
}

impl PolicyOptions {
    /// The settings of the reference `launch_inference_policy.sh`: 8 open-loop steps, 0.6 / 0.4.
    pub fn lbm_launch_defaults() -> Self {
        Self {
            open_loop_steps: 8,
            gripper_open_threshold: DEFAULT_OPEN_THRESHOLD,
            gripper_close_threshold: DEFAULT_CLOSE_THRESHOLD,
        }
    }
}

/// How the prompt is produced.
#[derive(Debug)]
pub enum TextPipeline {
    /// Render, expand and tokenize: model inputs carry `input_ids`.
    Tokenize(Box<PromptProcessor>),
    /// Render only (the optional template, else the reference fallback); `input_ids` stay empty
    /// for a downstream tokenizer.
    RenderOnly(Option<ChatTemplate>),
}

/// A pose group whose fields are relative: converted as one SE(3) pose.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RelativePoseGroup {
    /// Index of the xyz field in its field list.
    pub xyz: usize,
    /// Index of the rot_6d field in its field list.
    pub rot: usize,
}

/// The validated, shared description of one checkpoint's policy I/O.
#[derive(Debug)]
pub struct PolicySpec {
    pub(crate) layout: Arc<PolicyLayout>,
    pub(crate) data: RoboticsDataParams,
    pub(crate) normalizer: RoboticsNormalizer,
    pub(crate) action_groups: Vec<RelativePoseGroup>,
    pub(crate) proprio_groups: Vec<RelativePoseGroup>,
    pub(crate) resize_size: (u32, u32),
    pub(crate) resize_method: ResizeMethod,
    pub(crate) crop_hw: (u32, u32),
    pub(crate) image_processor: SmolVlmImageProcessor,
    pub(crate) text: TextPipeline,
}

fn invalid(field: &str, value: String, reason: &str) -> PolicyError {
    PolicyError::InvalidConfigValue {
        file: "config_processor.yaml".into(),
        field: field.into(),
        value,
        reason: reason.into(),
    }
}

impl PolicySpec {
    /// Loads a checkpoint folder (config files + stats) and a processor folder (tokenizer.json,
    /// chat template, preprocessor_config.json, processor_config.json).
    pub fn from_dirs(
        checkpoint_dir: &Path,
        processor_dir: &Path,
        options: PolicyOptions,
    ) -> Result<Self> {
        let configs = CheckpointConfigs::load(checkpoint_dir)?;
        let image_config = SmolVlmImageConfig::from_dir(processor_dir)?;
        let prompt = PromptProcessor::from_dir(processor_dir, configs.data.img_num_tokens, None)?;
        Self::new(
            configs,
            image_config,
            TextPipeline::Tokenize(Box::new(prompt)),
            options,
        )
    }

    /// Assembles and validates a spec. `image_config` is the processor folder's
    /// preprocessor_config.json; the checkpoint's `processor_kwargs` are applied here.
    pub fn new(
        configs: CheckpointConfigs,
        image_config: SmolVlmImageConfig,
        text: TextPipeline,
        options: PolicyOptions,
    ) -> Result<Self> {
        let CheckpointConfigs {
            data,
            normalization,
            stats,
            preprocessing,
        } = configs;
        let normalizer = RoboticsNormalizer::new(normalization, stats)?;
        // Widths come from the stats; the layout derives them from the component, so check that
        // the two agree before the layout is built from names alone.
        for f in data.action_fields.iter().chain(&data.proprioception_fields) {
            let mapping = FieldMapping::parse(f)?;
            let dim = normalizer.field_dimension(f)?;
            if dim != mapping.component.dim() {
                return Err(PolicyError::BadStatsShape {
                    field: f.clone(),
                    key: "mean".into(),
                    reason: format!(
                        "width {dim}, but the field is a {:?} of width {}",
                        mapping.component,
                        mapping.component.dim()
                    ),
                });
            }
        }
        let mut gripper_fields = Vec::new();
        for f in &data.action_fields {
            let mapping = FieldMapping::parse(f)?;
            if mapping.field.contains("gripper")
                && matches!(mapping.component, FieldComponent::Gripper { .. })
            {
                if let Some((closed, open)) = normalizer.global_min_max(&mapping.absolute) {
                    gripper_fields.push(GripperField {
                        field: mapping.absolute.clone(),
                        snap_closed: closed,
                        snap_open: open,
                    });
                }
            }
        }
        let layout = PolicyLayout::new(LayoutParams {
            action_fields: data.action_fields.clone(),
            proprioception_fields: data.proprioception_fields.clone(),
            image_names: data.image_names.clone(),
            past: data.lowdim_past_timesteps,
            future: data.lowdim_future_timesteps,
            grippers: gripper_fields,
            options,
            pad_missing_images: data.pad_missing_images,
        })?;
        for (declared, actual, name) in [
            (data.action_dim, layout.action_dim(), "action_dim"),
            (
                data.proprioception_dim,
                layout.proprio_dim(),
                "proprioception_dim",
            ),
        ] {
            if let Some(d) = declared.filter(|&d| d != actual) {
                return Err(invalid(
                    name,
                    d.to_string(),
                    &format!("the fields' stats add up to {actual}"),
                ));
            }
        }
        if let Some(dup) = data
            .action_fields
            .iter()
            .find(|f| data.proprioception_fields.contains(f))
        {
            return Err(invalid(
                "proprioception_fields",
                dup.clone(),
                "also an action field; the reference's lowdim dict would mix them",
            ));
        }
        let action_groups = relative_groups(&data, layout.action_fields(), "action_fields")?;
        let proprio_groups =
            relative_groups(&data, layout.proprio_fields(), "proprioception_fields")?;

        let variant = if data.use_hf_fast_tokenizer {
            ProcessorVariant::Fast
        } else {
            ProcessorVariant::Slow
        };
        let image_processor =
            SmolVlmImageProcessor::new(image_config.with_kwargs(&data.processor_kwargs)?, variant)?;
        let [crop_h, crop_w] = data.augmentation.image.crop.shape;
        // Refuse a multi-tile configuration at load time rather than on the first replan.
        image_processor.plan(crop_w, crop_h)?;

        Ok(Self {
            layout: Arc::new(layout),
            normalizer,
            action_groups,
            proprio_groups,
            resize_size: preprocessing.resize_images_size,
            resize_method: preprocessing.image_resizing_method,
            crop_hw: (crop_h, crop_w),
            image_processor,
            text,
            data,
        })
    }

    /// The client-side part: fields, windows, image slots, grippers, options.
    pub fn layout(&self) -> &Arc<PolicyLayout> {
        &self.layout
    }

    /// Width of the model's action vector.
    pub fn action_dim(&self) -> usize {
        self.layout.action_dim()
    }

    /// Width of the model's proprio vector.
    pub fn proprio_dim(&self) -> usize {
        self.layout.proprio_dim()
    }

    /// Timesteps of the action chunk: past + 1 + future.
    pub fn action_timesteps(&self) -> usize {
        self.layout.action_timesteps()
    }

    /// Past steps (the tensor anchor).
    pub fn past_timesteps(&self) -> usize {
        self.layout.past()
    }

    /// The action fields in model order.
    pub fn action_fields(&self) -> &[LowdimField] {
        self.layout.action_fields()
    }

    /// The proprio fields in model order.
    pub fn proprio_fields(&self) -> &[LowdimField] {
        self.layout.proprio_fields()
    }

    /// The image slots in model order.
    pub fn image_slots(&self) -> &[ImageSlotSpec] {
        self.layout.image_slots()
    }

    /// The normalizer.
    pub fn normalizer(&self) -> &RoboticsNormalizer {
        &self.normalizer
    }

    /// The image processor.
    pub fn image_processor(&self) -> &SmolVlmImageProcessor {
        &self.image_processor
    }

    /// How the prompt is produced.
    pub fn text(&self) -> &TextPipeline {
        &self.text
    }

    /// The serving options.
    pub fn options(&self) -> &PolicyOptions {
        self.layout.options()
    }

    /// The data params.
    pub fn data(&self) -> &RoboticsDataParams {
        &self.data
    }

    /// Gripper fields under hysteresis with their snap values.
    pub fn gripper_fields(&self) -> &[GripperField] {
        self.layout.gripper_fields()
    }
}

/// Pairs the relative pose fields of `fields` into groups; refuses layouts the reference cannot
/// convert (a relative pose field outside any pose group, a group with only one relative part,
/// relative grippers).
fn relative_groups(
    data: &RoboticsDataParams,
    fields: &[LowdimField],
    list: &str,
) -> Result<Vec<RelativePoseGroup>> {
    let mut groups = Vec::new();
    for f in fields {
        if !f.mapping.relative {
            continue;
        }
        if matches!(f.mapping.component, FieldComponent::Gripper { .. }) {
            return Err(invalid(
                list,
                f.mapping.field.clone(),
                "relative non-pose fields are not supported by the reference",
            ));
        }
        let group = data
            .pose_groups
            .iter()
            .find(|g| g.position_key == f.mapping.absolute || g.rotation_key == f.mapping.absolute)
            .ok_or_else(|| {
                invalid(
                    list,
                    f.mapping.field.clone(),
                    "relative pose field without a pose group",
                )
            })?;
        let find = |key: &str| {
            fields
                .iter()
                .position(|g| g.mapping.relative && g.mapping.absolute == key)
        };
        let (xyz, rot) =
            match (find(&group.position_key), find(&group.rotation_key)) {
                (Some(x), Some(r)) => (x, r),
                _ => return Err(invalid(
                    list,
                    group.name.clone(),
                    "a pose group needs both its xyz and rot_6d fields relative to be converted",
                )),
            };
        let ok = matches!(fields[xyz].mapping.component, FieldComponent::Xyz { .. })
            && matches!(fields[rot].mapping.component, FieldComponent::Rot6d { .. });
        if !ok {
            return Err(invalid(
                list,
                group.name.clone(),
                "position_key must be an xyz field and rotation_key a rot_6d field",
            ));
        }
        if !groups.iter().any(|g: &RelativePoseGroup| g.xyz == xyz) {
            groups.push(RelativePoseGroup { xyz, rot });
        }
    }
    Ok(groups)
}
