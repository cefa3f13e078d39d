//! Conversions between the act protocol's messages ([`vla_mesh_protocol::act`]) and the
//! policy types of `vla-policy`, in both directions, with the protocol's limits checked.
//!
//! What it owns: measured states ([`PosesAndGrippers`] ↔ [`RobotState`]), absolute actions
//! ([`AbsoluteAction`] ↔ [`ActionStep`]), camera frames ([`CameraImage`] ↔ a `u8` tensor plus its
//! [`CameraFrame`] entry), and the policy description ([`PolicyInfo`] ↔ [`LayoutParams`]). Both
//! the robot client and the gateway use it, so the two sides cannot drift apart.
//!
//! Decoding treats its input as hostile: names are at most [`MAX_ACT_NAME_BYTES`] bytes and
//! unique per message part, lists at most [`MAX_ACT_PARTS`] / [`MAX_ACT_STEPS`] long, every
//! float finite, raw images `[height, width, 3]` `u8` with sides up to
//! [`vla_policy::images::MAX_IMAGE_SIDE`]. Nothing here decodes JPEG or PNG: that is the
//! gateway's CPU work, done by [`CameraImage::decode`].

use std::collections::BTreeMap;

use vla_mesh_protocol::act::{
    image_tensor_name, ActionPose as WirePose, ActionStep, CameraFrame, GripperSnap, GripperValue,
    ImageCodec, PolicyInfo, RobotState, StatePose, MAX_ACT_NAME_BYTES, MAX_ACT_PARTS,
    MAX_ACT_STEPS,
};
use vla_mesh_protocol::{DType, WireTensor};
use vla_policy::images::MAX_IMAGE_SIDE;
use vla_policy::{
    decode_image, AbsoluteAction, ActionPose, ArmPose, GripperField, ImageEncoding, LayoutParams,
    PolicyError, PolicyLayout, PolicyOptions, PosesAndGrippers, RgbImage,
};

use crate::error::{Result, RobotError};

/// A camera frame as the robot captured it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraImage {
    /// Decoded RGB8.
    Rgb(RgbImage),
    /// A JPEG file.
    Jpeg(Vec<u8>),
    /// A PNG file.
    Png(Vec<u8>),
}

impl CameraImage {
    /// The RGB8 image; `what` names the frame in errors.
    pub fn decode(&self, what: &str) -> std::result::Result<RgbImage, PolicyError> {
        match self {
            CameraImage::Rgb(img) => Ok(img.clone()),
            CameraImage::Jpeg(bytes) | CameraImage::Png(bytes) => {
                decode_image(what, &ImageEncoding::Encoded, bytes)
            }
        }
    }

    /// The tensor and entry of this frame in an act request.
    pub fn to_wire(
        &self,
        camera: &str,
        frame: i64,
        reset_frame: bool,
    ) -> Result<(CameraFrame, WireTensor)> {
        let name = image_tensor_name(camera, frame);
        let (encoding, tensor) = match self {
            CameraImage::Rgb(img) => (
                ImageCodec::RawRgb8,
                WireTensor::new(
                    name,
                    DType::U8,
                    vec![img.height() as usize, img.width() as usize, 3],
                    img.as_bytes().to_vec(),
                )?,
            ),
            CameraImage::Jpeg(bytes) => (
                ImageCodec::Jpeg,
                WireTensor::new(name, DType::U8, vec![bytes.len()], bytes.clone())?,
            ),
            CameraImage::Png(bytes) => (
                ImageCodec::Png,
                WireTensor::new(name, DType::U8, vec![bytes.len()], bytes.clone())?,
            ),
        };
        let entry = CameraFrame {
            camera: camera.to_string(),
            frame,
            encoding,
            reset_frame,
        };
        Ok((entry, tensor))
    }

    /// The frame of an act request's entry and tensor (the tensor's name is not checked here).
    pub fn from_wire(entry: &CameraFrame, tensor: WireTensor) -> Result<Self> {
        let field = format!("images[{}]", image_tensor_name(&entry.camera, entry.frame));
        let bad = |reason: String| RobotError::InvalidMessage {
            field: field.clone(),
            reason,
        };
        if tensor.dtype != DType::U8 {
            return Err(bad(format!("dtype {}, expected u8", tensor.dtype)));
        }
        match entry.encoding {
            ImageCodec::RawRgb8 => {
                let [h, w, c] = tensor.shape[..] else {
                    return Err(bad(format!(
                        "raw_rgb8 needs shape [height, width, 3], got {:?}",
                        tensor.shape
                    )));
                };
                let side = MAX_IMAGE_SIDE as usize;
                if !(1..=side).contains(&h) || !(1..=side).contains(&w) {
                    return Err(bad(format!("{w}x{h} outside 1..={side} per side")));
                }
                if c != 3 {
                    return Err(bad(format!("{c} channels, expected 3 (RGB8)")));
                }
                let img = RgbImage::from_raw(&field, w as u32, h as u32, 3, tensor.data)?;
                Ok(CameraImage::Rgb(img))
            }
            ImageCodec::Jpeg | ImageCodec::Png => {
                if tensor.shape.len() != 1 {
                    return Err(bad(format!(
                        "{} needs shape [bytes], got {:?}",
                        entry.encoding.as_str(),
                        tensor.shape
                    )));
                }
                Ok(if entry.encoding == ImageCodec::Jpeg {
                    CameraImage::Jpeg(tensor.data)
                } else {
                    CameraImage::Png(tensor.data)
                })
            }
        }
    }
}

fn check_name(field: &str, name: &str) -> Result<()> {
    if name.is_empty() || name.len() > MAX_ACT_NAME_BYTES {
        return Err(RobotError::InvalidMessage {
            field: field.into(),
            reason: format!(
                "name of {} bytes, expected 1..={MAX_ACT_NAME_BYTES}",
                name.len()
            ),
        });
    }
    Ok(())
}

fn check_len(field: &str, len: usize, limit: usize) -> Result<()> {
    if len > limit {
        return Err(RobotError::InvalidMessage {
            field: field.into(),
            reason: format!("{len} entries, over the limit of {limit}"),
        });
    }
    Ok(())
}

fn check_finite(field: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(RobotError::InvalidMessage {
            field: format!("{field}[{i}]"),
            reason: format!("{} is not finite", values[i]),
        }),
    }
}

fn duplicate(field: &str, name: &str) -> RobotError {
    RobotError::InvalidMessage {
        field: field.into(),
        reason: format!("`{name}` appears twice"),
    }
}

/// A measured state on the wire.
pub fn state_to_wire(state: &PosesAndGrippers) -> RobotState {
    RobotState {
        poses: state
            .poses
            .iter()
            .map(|(name, p)| StatePose {
                name: name.clone(),
                translation: p.translation,
                rotation: [
                    p.rotation[0][0],
                    p.rotation[0][1],
                    p.rotation[0][2],
                    p.rotation[1][0],
                    p.rotation[1][1],
                    p.rotation[1][2],
                    p.rotation[2][0],
                    p.rotation[2][1],
                    p.rotation[2][2],
                ],
            })
            .collect(),
        grippers: state
            .grippers
            .iter()
            .map(|(name, &position)| GripperValue {
                name: name.clone(),
                position,
            })
            .collect(),
    }
}

/// A measured state from the wire; `field` names it in errors (e.g. `states[2]`).
pub fn state_from_wire(field: &str, state: &RobotState) -> Result<PosesAndGrippers> {
    check_len(&format!("{field}.poses"), state.poses.len(), MAX_ACT_PARTS)?;
    check_len(
        &format!("{field}.grippers"),
        state.grippers.len(),
        MAX_ACT_PARTS,
    )?;
    let mut out = PosesAndGrippers::default();
    for (i, p) in state.poses.iter().enumerate() {
        let f = format!("{field}.poses[{i}]");
        check_name(&f, &p.name)?;
        check_finite(&format!("{f}.translation"), &p.translation)?;
        check_finite(&format!("{f}.rotation"), &p.rotation)?;
        let r = &p.rotation;
        let pose = ArmPose {
            translation: p.translation,
            rotation: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
        };
        if out.poses.insert(p.name.clone(), pose).is_some() {
            return Err(duplicate(&format!("{field}.poses"), &p.name));
        }
    }
    grippers_from_wire(field, &state.grippers, &mut out.grippers)?;
    Ok(out)
}

fn grippers_from_wire(
    field: &str,
    grippers: &[GripperValue],
    out: &mut BTreeMap<String, f64>,
) -> Result<()> {
    for (i, g) in grippers.iter().enumerate() {
        let f = format!("{field}.grippers[{i}]");
        check_name(&f, &g.name)?;
        check_finite(&format!("{f}.position"), &[g.position])?;
        if out.insert(g.name.clone(), g.position).is_some() {
            return Err(duplicate(&format!("{field}.grippers"), &g.name));
        }
    }
    Ok(())
}

/// An absolute action on the wire; with `executable` the Gram-Schmidt rotation is added.
pub fn action_to_wire(action: &AbsoluteAction, executable: bool) -> ActionStep {
    ActionStep {
        poses: action
            .poses
            .iter()
            .map(|(name, p)| WirePose {
                name: name.clone(),
                translation: p.translation,
                rot_6d: p.rot_6d,
                rotation: executable.then(|| {
                    let m = vla_policy::poses::rot6d_to_matrix(&p.rot_6d);
                    [
                        m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1],
                        m[2][2],
                    ]
                }),
            })
            .collect(),
        grippers: action
            .grippers
            .iter()
            .map(|(name, &position)| GripperValue {
                name: name.clone(),
                position,
            })
            .collect(),
    }
}

/// An absolute action from the wire (its `rotation`, if any, is ignored: `rot_6d` is the value).
pub fn action_from_wire(field: &str, step: &ActionStep) -> Result<AbsoluteAction> {
    check_len(&format!("{field}.poses"), step.poses.len(), MAX_ACT_PARTS)?;
    check_len(
        &format!("{field}.grippers"),
        step.grippers.len(),
        MAX_ACT_PARTS,
    )?;
    let mut out = AbsoluteAction::default();
    for (i, p) in step.poses.iter().enumerate() {
        let f = format!("{field}.poses[{i}]");
        check_name(&f, &p.name)?;
        check_finite(&format!("{f}.translation"), &p.translation)?;
        check_finite(&format!("{f}.rot_6d"), &p.rot_6d)?;
        let pose = ActionPose {
            translation: p.translation,
            rot_6d: p.rot_6d,
        };
        if out.poses.insert(p.name.clone(), pose).is_some() {
            return Err(duplicate(&format!("{field}.poses"), &p.name));
        }
    }
    grippers_from_wire(field, &step.grippers, &mut out.grippers)?;
    Ok(out)
}

/// The description a gateway publishes for a layout.
pub fn layout_to_info(model: &str, layout: &PolicyLayout) -> PolicyInfo {
    let p = layout.params();
    PolicyInfo {
        model: model.to_string(),
        action_fields: p.action_fields.clone(),
        proprioception_fields: p.proprioception_fields.clone(),
        image_names: p.image_names.clone(),
        past_timesteps: p.past as u32,
        future_timesteps: p.future as u32,
        open_loop_steps: p.options.open_loop_steps as u32,
        gripper_open_threshold: p.options.gripper_open_threshold,
        gripper_close_threshold: p.options.gripper_close_threshold,
        grippers: p
            .grippers
            .iter()
            .map(|g| GripperSnap {
                field: g.field.clone(),
                closed: g.snap_closed,
                open: g.snap_open,
            })
            .collect(),
        pad_missing_images: p.pad_missing_images,
    }
}

/// The layout a published description stands for (checked by [`PolicyLayout::new`]).
pub fn info_to_layout(info: &PolicyInfo) -> Result<PolicyLayout> {
    let steps = info.past_timesteps as u64 + 1 + info.future_timesteps as u64;
    check_len("policy_info.timesteps", steps as usize, MAX_ACT_STEPS)?;
    let params = LayoutParams {
        action_fields: info.action_fields.clone(),
        proprioception_fields: info.proprioception_fields.clone(),
        image_names: info.image_names.clone(),
        past: info.past_timesteps as usize,
        future: info.future_timesteps as usize,
        grippers: info
            .grippers
            .iter()
            .map(|g| GripperField {
                field: g.field.clone(),
                snap_closed: g.closed,
                snap_open: g.open,
            })
            .collect(),
        options: PolicyOptions {
            open_loop_steps: info.open_loop_steps as usize,
            gripper_open_threshold: info.gripper_open_threshold,
            gripper_close_threshold: info.gripper_close_threshold,
        },
        pad_missing_images: info.pad_missing_images,
    };
    Ok(PolicyLayout::new(params)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_and_actions_round_trip_exactly() {
        let mut s = PosesAndGrippers::default();
        s.poses.insert(
            "left::panda".into(),
            ArmPose {
                translation: [0.1, 1.0 / 3.0, -2.5e-17],
                rotation: [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            },
        );
        s.grippers.insert("left::panda_hand".into(), 0.0801);
        assert_eq!(state_from_wire("s", &state_to_wire(&s)).unwrap(), s);

        let mut a = AbsoluteAction::default();
        a.poses.insert(
            "left::panda".into(),
            ActionPose {
                translation: [1.0, 2.0, 3.0],
                rot_6d: [1.1, 0.0, 0.1, 0.0, 0.9, 0.0],
            },
        );
        a.grippers.insert("left::panda_hand".into(), 0.03);
        let wire = action_to_wire(&a, true);
        let rot = wire.poses[0].rotation.unwrap();
        assert!((rot[0] * rot[0] + rot[1] * rot[1] + rot[2] * rot[2] - 1.0).abs() < 1e-12);
        assert_eq!(action_from_wire("a", &wire).unwrap(), a);
    }

    #[test]
    fn hostile_parts_are_named_errors() {
        let mut wire = state_to_wire(&PosesAndGrippers::default());
        wire.poses.push(StatePose {
            name: "a".into(),
            translation: [0.0, f64::NAN, 0.0],
            rotation: [0.0; 9],
        });
        let err = state_from_wire("states[1]", &wire).unwrap_err();
        assert!(
            err.to_string()
                .contains("states[1].poses[0].translation[1]"),
            "{err}"
        );
        wire.poses[0].translation[1] = 0.0;
        wire.poses.push(wire.poses[0].clone());
        assert!(state_from_wire("s", &wire)
            .unwrap_err()
            .to_string()
            .contains("twice"));
        wire.poses.truncate(1);
        wire.poses[0].name = "x".repeat(MAX_ACT_NAME_BYTES + 1);
        assert!(state_from_wire("s", &wire)
            .unwrap_err()
            .to_string()
            .contains("257 bytes"));
    }

    #[test]
    fn camera_frames_round_trip_and_bad_tensors_are_refused() {
        let img = RgbImage::from_raw("t", 2, 1, 3, vec![1, 2, 3, 4, 5, 6]).unwrap();
        let (entry, tensor) = CameraImage::Rgb(img.clone())
            .to_wire("cam", -1, true)
            .unwrap();
        assert_eq!(
            (tensor.name.as_str(), tensor.shape.clone()),
            ("cam_t-1", vec![1, 2, 3])
        );
        assert!(entry.reset_frame);
        assert_eq!(
            CameraImage::from_wire(&entry, tensor.clone()).unwrap(),
            CameraImage::Rgb(img)
        );
        let four = WireTensor::new("cam_t-1", DType::U8, vec![1, 1, 4], vec![0; 4]).unwrap();
        let err = CameraImage::from_wire(&entry, four).unwrap_err();
        assert!(err.to_string().contains("4 channels"), "{err}");
        let f32s = WireTensor::from_f32("cam_t-1", vec![1, 1, 3], &[0.0; 3]).unwrap();
        assert!(CameraImage::from_wire(&entry, f32s).is_err());
        let jpeg = CameraFrame {
            encoding: ImageCodec::Jpeg,
            ..entry
        };
        let (_, raw) = CameraImage::Jpeg(b"not a jpeg".to_vec())
            .to_wire("cam", 0, false)
            .unwrap();
        let got = CameraImage::from_wire(&jpeg, raw).unwrap();
        assert!(matches!(
            got.decode("cam_t0"),
            Err(PolicyError::ImageFormat { .. } | PolicyError::ImageDecode { .. })
        ));
    }
}
