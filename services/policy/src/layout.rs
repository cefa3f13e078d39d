//! The part of a policy that a robot-side client needs: field layout, windows, image slots,
//! gripper snap values and serving options, without statistics, tokenizer or image processor.
//!
//! What it owns: [`PolicyLayout`], built either from a checkpoint (by [`crate::PolicySpec`], which
//! checks the stats widths first) or from the wire description a gateway publishes
//! ([`LayoutParams`]); reading a robot state into action or proprio vectors; converting absolute
//! action vectors to and from named parts ([`AbsoluteAction`]); and building the executable
//! command of one action (Gram-Schmidt rotation). The per-client buffers live in
//! [`crate::cadence`], the model-side encoding in [`crate::replan`].
//!
//! Spec: foundry-vla.md §1.8 (field order), §3 (rot_6d rows), §5.2 (windows); golden README
//! `policy_io` → adapter trace ("absolute_action_layout_of_buffers").
//!
//! Field widths follow from the component (xyz 3, rot_6d 6, gripper 1), which is what the
//! spec checks the stats against, so a client can rebuild the exact layout from names alone.

use std::collections::BTreeMap;

use crate::config::{parse_image_name, MAX_IMAGE_TIMESTEPS, MAX_LOWDIM_TIMESTEPS};
use crate::error::{PolicyError, Result};
use crate::gripper::GripperField;
use crate::observation::{ArmPose, FieldComponent, FieldMapping, PosesAndGrippers};
use crate::poses::rot6d_to_matrix;
use crate::spec::PolicyOptions;

/// One lowdim field and where it sits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LowdimField {
    /// Resolved name.
    pub mapping: FieldMapping,
    /// Width.
    pub dim: usize,
    /// Offset in the model vector (and in the absolute buffer entry, which has the same layout
    /// with `_relative` stripped).
    pub offset: usize,
}

/// One image slot of the model input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageSlotSpec {
    /// `<camera>_t<index>`.
    pub name: String,
    /// Camera key in the observation.
    pub camera: String,
    /// The image index (0 = now, −1 = the previous call).
    pub index: i64,
    /// Index into the image buffer.
    pub buffer_index: usize,
}

/// What a layout is built from: the names and numbers a gateway publishes.
#[derive(Debug, Clone, PartialEq)]
pub struct LayoutParams {
    /// `data.action_fields`, in model order.
    pub action_fields: Vec<String>,
    /// `data.proprioception_fields`, in model order.
    pub proprioception_fields: Vec<String>,
    /// `data.image_names`, timestep-major then camera.
    pub image_names: Vec<String>,
    /// Past steps of the lowdim window.
    pub past: usize,
    /// Future steps of the lowdim window.
    pub future: usize,
    /// Gripper fields under hysteresis with their snap values.
    pub grippers: Vec<GripperField>,
    /// Cadence and hysteresis thresholds.
    pub options: PolicyOptions,
    /// Zero-pad missing cameras instead of dropping them.
    pub pad_missing_images: bool,
}

/// One arm's pose as an action buffer holds it: the decoded 6-d rotation is kept raw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionPose {
    /// Position.
    pub translation: [f64; 3],
    /// First two rotation rows, not orthonormalized.
    pub rot_6d: [f64; 6],
}

/// An absolute action vector by name: what one buffer entry means.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AbsoluteAction {
    /// Poses by robot name.
    pub poses: BTreeMap<String, ActionPose>,
    /// Gripper values by gripper name.
    pub grippers: BTreeMap<String, f64>,
}

/// The client-side description of one policy.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyLayout {
    params: LayoutParams,
    action_fields: Vec<LowdimField>,
    proprio_fields: Vec<LowdimField>,
    action_dim: usize,
    proprio_dim: usize,
    cameras: Vec<String>,
    image_slots: Vec<ImageSlotSpec>,
    image_buffer_len: usize,
}

fn invalid(field: &str, value: String, reason: &str) -> PolicyError {
    PolicyError::InvalidConfigValue {
        file: "policy layout".into(),
        field: field.into(),
        value,
        reason: reason.into(),
    }
}

fn fields_of(names: &[String]) -> Result<(Vec<LowdimField>, usize)> {
    let mut out = Vec::with_capacity(names.len());
    let mut offset = 0;
    for name in names {
        let mapping = FieldMapping::parse(name)?;
        let dim = mapping.component.dim();
        out.push(LowdimField {
            mapping,
            dim,
            offset,
        });
        offset += dim;
    }
    Ok((out, offset))
}

pub(crate) fn arr<const N: usize>(v: &[f64]) -> [f64; N] {
    let mut a = [0.0; N];
    a.copy_from_slice(&v[..N]);
    a
}

impl PolicyLayout {
    /// Resolves and checks a layout.
    pub fn new(params: LayoutParams) -> Result<Self> {
        if params.options.open_loop_steps == 0 {
            return Err(PolicyError::InvalidConfigValue {
                file: "policy options".into(),
                field: "open_loop_steps".into(),
                value: "0".into(),
                reason: "must be at least 1".into(),
            });
        }
        let steps = params.past as u64 + 1 + params.future as u64;
        if steps > MAX_LOWDIM_TIMESTEPS as u64 {
            return Err(invalid(
                "past + 1 + future",
                steps.to_string(),
                &format!("at most {MAX_LOWDIM_TIMESTEPS}"),
            ));
        }
        let (action_fields, action_dim) = fields_of(&params.action_fields)?;
        let (proprio_fields, proprio_dim) = fields_of(&params.proprioception_fields)?;
        check_output_poses(&action_fields)?;
        for g in &params.grippers {
            let known = action_fields.iter().any(|f| {
                f.mapping.absolute == g.field
                    && matches!(f.mapping.component, FieldComponent::Gripper { .. })
            });
            if !known {
                return Err(invalid(
                    "grippers",
                    g.field.clone(),
                    "not an absolute gripper action field",
                ));
            }
        }

        let mut cameras: Vec<String> = Vec::new();
        let mut parsed = Vec::with_capacity(params.image_names.len());
        for name in &params.image_names {
            let (cam, t) = parse_image_name(name).ok_or_else(|| {
                invalid(
                    "image_names",
                    name.clone(),
                    "expected `<camera>_t<integer>`",
                )
            })?;
            if !cameras.iter().any(|c| c == cam) {
                cameras.push(cam.to_string());
            }
            if parsed
                .iter()
                .any(|(n, _, _): &(String, String, i64)| n == name)
            {
                return Err(invalid("image_names", name.clone(), "listed twice"));
            }
            parsed.push((name.clone(), cam.to_string(), t));
        }
        let (lo, hi) = parsed
            .iter()
            .fold((i64::MAX, i64::MIN), |(lo, hi), (_, _, t)| {
                (lo.min(*t), hi.max(*t))
            });
        let image_buffer_len = if parsed.is_empty() {
            0
        } else {
            if hi > 0 || hi.saturating_sub(lo) >= MAX_IMAGE_TIMESTEPS as i64 {
                return Err(invalid(
                    "image_names",
                    format!("timesteps {lo}..={hi}"),
                    &format!(
                        "image timesteps must be <= 0 and span fewer than {MAX_IMAGE_TIMESTEPS}"
                    ),
                ));
            }
            (hi - lo + 1) as usize
        };
        let image_slots = parsed
            .into_iter()
            .map(|(name, camera, index)| ImageSlotSpec {
                name,
                camera,
                index,
                // hi <= 0 and index >= lo, so this lies in 0..image_buffer_len.
                buffer_index: (image_buffer_len as i64 - 1 + index) as usize,
            })
            .collect();
        Ok(Self {
            params,
            action_fields,
            proprio_fields,
            action_dim,
            proprio_dim,
            cameras,
            image_slots,
            image_buffer_len,
        })
    }

    /// What the layout was built from (the wire description).
    pub fn params(&self) -> &LayoutParams {
        &self.params
    }

    /// The action fields in model order.
    pub fn action_fields(&self) -> &[LowdimField] {
        &self.action_fields
    }

    /// The proprio fields in model order.
    pub fn proprio_fields(&self) -> &[LowdimField] {
        &self.proprio_fields
    }

    /// Width of the action vector.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Width of the proprio vector.
    pub fn proprio_dim(&self) -> usize {
        self.proprio_dim
    }

    /// Past steps (the tensor anchor and the executed index).
    pub fn past(&self) -> usize {
        self.params.past
    }

    /// Future steps.
    pub fn future(&self) -> usize {
        self.params.future
    }

    /// Timesteps of the action chunk: past + 1 + future.
    pub fn action_timesteps(&self) -> usize {
        self.params.past + 1 + self.params.future
    }

    /// Cameras, in first-appearance order of the image names.
    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    /// The image slots in model order.
    pub fn image_slots(&self) -> &[ImageSlotSpec] {
        &self.image_slots
    }

    /// Frames the image buffer keeps per camera.
    pub fn image_buffer_len(&self) -> usize {
        self.image_buffer_len
    }

    /// Gripper fields under hysteresis.
    pub fn gripper_fields(&self) -> &[GripperField] {
        &self.params.grippers
    }

    /// Cadence and thresholds.
    pub fn options(&self) -> &PolicyOptions {
        &self.params.options
    }

    /// This layout with other serving options (a client's own cadence or thresholds).
    pub fn with_options(&self, options: PolicyOptions) -> Result<Self> {
        let mut params = self.params.clone();
        params.options = options;
        Self::new(params)
    }

    /// Whether missing cameras are zero-padded.
    pub fn pad_missing_images(&self) -> bool {
        self.params.pad_missing_images
    }

    /// The action vector of a measured state (every field read from the actual pose).
    pub fn read_action(&self, state: &PosesAndGrippers) -> Result<Vec<f64>> {
        read_fields(&self.action_fields, state)
    }

    /// The proprio vector of a measured state.
    pub fn read_proprio(&self, state: &PosesAndGrippers) -> Result<Vec<f64>> {
        read_fields(&self.proprio_fields, state)
    }

    /// `update_reference`: actual-field name → values, for every action and proprio field.
    pub fn reference(&self, state: &PosesAndGrippers) -> Result<BTreeMap<String, Vec<f64>>> {
        let mut out = BTreeMap::new();
        for f in self.action_fields.iter().chain(&self.proprio_fields) {
            out.insert(f.mapping.actual.clone(), f.mapping.read_state(state)?);
        }
        Ok(out)
    }

    /// Names the parts of an absolute action vector.
    pub fn action_parts(&self, row: &[f64]) -> Result<AbsoluteAction> {
        self.check_row(row)?;
        let mut out = AbsoluteAction::default();
        for f in &self.action_fields {
            let v = &row[f.offset..f.offset + f.dim];
            match &f.mapping.component {
                FieldComponent::Gripper { gripper } => {
                    out.grippers.insert(gripper.clone(), v[0]);
                }
                FieldComponent::Xyz { robot } => {
                    out.poses
                        .entry(robot.clone())
                        .or_insert(ActionPose {
                            translation: [0.0; 3],
                            rot_6d: [0.0; 6],
                        })
                        .translation = arr(v);
                }
                FieldComponent::Rot6d { robot } => {
                    out.poses
                        .entry(robot.clone())
                        .or_insert(ActionPose {
                            translation: [0.0; 3],
                            rot_6d: [0.0; 6],
                        })
                        .rot_6d = arr(v);
                }
            }
        }
        Ok(out)
    }

    /// The absolute action vector of named parts; every part the fields read must be present.
    pub fn action_row(&self, parts: &AbsoluteAction) -> Result<Vec<f64>> {
        let mut row = vec![0.0; self.action_dim];
        for f in &self.action_fields {
            let missing = |kind, name: &str| PolicyError::MissingObservation {
                kind,
                name: name.into(),
                field: f.mapping.field.clone(),
            };
            let dst = &mut row[f.offset..f.offset + f.dim];
            match &f.mapping.component {
                FieldComponent::Gripper { gripper } => {
                    dst[0] = *parts
                        .grippers
                        .get(gripper)
                        .ok_or_else(|| missing("gripper action", gripper))?;
                }
                FieldComponent::Xyz { robot } => dst.copy_from_slice(
                    &parts
                        .poses
                        .get(robot)
                        .ok_or_else(|| missing("pose action", robot))?
                        .translation,
                ),
                FieldComponent::Rot6d { robot } => dst.copy_from_slice(
                    &parts
                        .poses
                        .get(robot)
                        .ok_or_else(|| missing("pose action", robot))?
                        .rot_6d,
                ),
            }
        }
        Ok(row)
    }

    /// `create_pose_and_gripper`: the command of one absolute action vector, rotations
    /// Gram-Schmidt'ed from their 6-d form. Grippers are taken as given (snap them first).
    pub fn executable(&self, row: &[f64]) -> Result<PosesAndGrippers> {
        let parts = self.action_parts(row)?;
        Ok(PosesAndGrippers {
            poses: parts
                .poses
                .into_iter()
                .map(|(robot, p)| {
                    (
                        robot,
                        ArmPose {
                            translation: p.translation,
                            rotation: rot6d_to_matrix(&p.rot_6d),
                        },
                    )
                })
                .collect(),
            grippers: parts.grippers,
        })
    }

    fn check_row(&self, row: &[f64]) -> Result<()> {
        if row.len() != self.action_dim {
            return Err(PolicyError::ShapeMismatch {
                what: "absolute action vector".into(),
                expected: self.action_dim,
                actual: row.len(),
            });
        }
        Ok(())
    }
}

fn read_fields(fields: &[LowdimField], state: &PosesAndGrippers) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(fields.iter().map(|f| f.dim).sum());
    for f in fields {
        out.extend(f.mapping.read_state(state)?);
    }
    Ok(out)
}

/// Every robot named by an action pose field needs both xyz and rot_6d to form an action pose.
fn check_output_poses(fields: &[LowdimField]) -> Result<()> {
    for f in fields {
        let (robot, want_rot) = match &f.mapping.component {
            FieldComponent::Xyz { robot } => (robot, true),
            FieldComponent::Rot6d { robot } => (robot, false),
            FieldComponent::Gripper { .. } => continue,
        };
        let has = fields.iter().any(|g| match &g.mapping.component {
            FieldComponent::Rot6d { robot: r } if want_rot => r == robot,
            FieldComponent::Xyz { robot: r } if !want_rot => r == robot,
            _ => false,
        });
        if !has {
            return Err(PolicyError::InvalidConfigValue {
                file: "config_processor.yaml".into(),
                field: "action_fields".into(),
                value: f.mapping.field.clone(),
                reason: "pose needs both xyz and rot_6d action fields".into(),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> LayoutParams {
        LayoutParams {
            action_fields: vec![
                "robot__action__poses__left::panda__xyz_relative".into(),
                "robot__action__poses__left::panda__rot_6d_relative".into(),
                "robot__action__grippers__left::panda_hand".into(),
            ],
            proprioception_fields: vec!["robot__actual__poses__left::panda__xyz".into()],
            image_names: vec!["cam_t-1".into(), "cam_t0".into()],
            past: 2,
            future: 3,
            grippers: vec![GripperField {
                field: "robot__action__grippers__left::panda_hand".into(),
                snap_closed: 0.0,
                snap_open: 0.08,
            }],
            options: PolicyOptions::lbm_launch_defaults(),
            pad_missing_images: false,
        }
    }

    #[test]
    fn widths_offsets_and_slots_follow_the_names() {
        let l = PolicyLayout::new(params()).unwrap();
        assert_eq!(
            (l.action_dim(), l.proprio_dim(), l.action_timesteps()),
            (10, 3, 6)
        );
        assert_eq!(l.action_fields()[2].offset, 9);
        assert_eq!(l.image_buffer_len(), 2);
        let slots: Vec<(usize, i64)> = l
            .image_slots()
            .iter()
            .map(|s| (s.buffer_index, s.index))
            .collect();
        assert_eq!(slots, [(0, -1), (1, 0)]);
    }

    #[test]
    fn action_vectors_round_trip_through_named_parts() {
        let l = PolicyLayout::new(params()).unwrap();
        let row: Vec<f64> = (0..10).map(|i| i as f64 * 0.1 + 1e-17).collect();
        let parts = l.action_parts(&row).unwrap();
        assert_eq!(parts.poses["left::panda"].rot_6d[0], row[3]);
        assert_eq!(l.action_row(&parts).unwrap(), row);
        let mut missing = parts.clone();
        missing.grippers.clear();
        let err = l.action_row(&missing).unwrap_err();
        assert!(err.to_string().contains("left::panda_hand"), "{err}");
        assert!(matches!(
            l.action_parts(&row[..9]),
            Err(PolicyError::ShapeMismatch { .. })
        ));
    }

    #[test]
    fn bad_layouts_are_refused() {
        let mut p = params();
        p.options.open_loop_steps = 0;
        assert!(PolicyLayout::new(p).is_err());
        let mut p = params();
        p.image_names.push("cam_t1".into());
        assert!(PolicyLayout::new(p)
            .unwrap_err()
            .to_string()
            .contains("<= 0"));
        let mut p = params();
        p.grippers[0].field = "robot__action__grippers__right::panda_hand".into();
        assert!(PolicyLayout::new(p).is_err());
        let mut p = params();
        p.action_fields.remove(1);
        assert!(PolicyLayout::new(p)
            .unwrap_err()
            .to_string()
            .contains("rot_6d"));
        let mut p = params();
        p.image_names.push("cam_t0".into());
        assert!(PolicyLayout::new(p)
            .unwrap_err()
            .to_string()
            .contains("twice"));
    }
}
