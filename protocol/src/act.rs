//! The robot-facing policy messages: raw observations in, executable actions out.
//!
//! [`crate::messages::InferRequest`] speaks model tensors (normalized, tokenized, resized); a robot
//! speaks camera frames, arm poses and gripper openings. The policy gateway (`vla-gateway`)
//! translates between the two, in front of the router, on `vla/<fleet>/act/<model>`
//! ([`crate::keys::act`]):
//!
//! - an [`ActRequest`] frame carries one replan's observation window: the camera frames of every
//!   image slot (`data.image_names`, e.g. `scene_right_0_t-1` and `scene_right_0_t0`) as `u8`
//!   tensors (JPEG, PNG or raw RGB8), the robot's measured state at the last `past + 1` steps
//!   (poses as translation + 3×3 rotation, gripper openings), the `past` executed actions, the
//!   past mask and the instruction; the reply is an [`ActReply`] with the decoded chunk: one
//!   [`ActionStep`] per timestep of the model's window (`past + 1 + future`), absolute poses and
//!   raw (pre-hysteresis) gripper values, or a typed error;
//! - a query with an **empty payload** is answered with a [`PolicyInfo`] frame: the field layout,
//!   windows, cameras and serving defaults a client needs to keep the per-robot buffers that the
//!   reference server keeps (foundry-vla.md §5.2).
//!
//! Why actions carry `rot_6d` next to the rotation matrix: the reference keeps the model's decoded
//! 6-d rotation in its action buffer (not orthonormalized) and feeds exactly those values back as
//! past actions at the next replan; only the executed command is Gram-Schmidt'ed. A client that
//! wants the reference's numbers must send back the `rot_6d` it received, so the reply carries
//! both, and past actions carry `rot_6d`.
//!
//! Pose values are MessagePack floats (f64), not tensors: the reference computes poses in f64,
//! and the tensor dtypes of this protocol stop at f32. This module holds data only; the gateway
//! checks the contents against the served policy and the limits below (see `protocol/README.md`,
//! "act_request").

use serde::{Deserialize, Serialize};

use crate::error::ErrorBody;
use crate::messages::{Message, MessageKind, StageTimings};

/// Most camera frames in one request.
pub const MAX_ACT_IMAGES: usize = 64;
/// Most entries in `states` or `past_actions`.
pub const MAX_ACT_STEPS: usize = 1024;
/// Most poses, or grippers, in one state or action step.
pub const MAX_ACT_PARTS: usize = 64;
/// Longest camera, pose or gripper name, in bytes.
pub const MAX_ACT_NAME_BYTES: usize = 256;
/// Longest instruction, in bytes.
pub const MAX_ACT_INSTRUCTION_BYTES: usize = 16 << 10;

/// How one camera frame's tensor is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageCodec {
    /// `u8` `[height, width, 3]`: RGB, rows top to bottom.
    RawRgb8,
    /// `u8` `[bytes]`: a JPEG file.
    Jpeg,
    /// `u8` `[bytes]`: a PNG file.
    Png,
}

impl ImageCodec {
    /// The name on the wire.
    pub const fn as_str(self) -> &'static str {
        match self {
            ImageCodec::RawRgb8 => "raw_rgb8",
            ImageCodec::Jpeg => "jpeg",
            ImageCodec::Png => "png",
        }
    }
}

/// One camera frame of the window; its bytes are the tensor named
/// [`image_tensor_name`]`(camera, frame)`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraFrame {
    /// The camera's semantic name (`data.camera_names`, e.g. `scene_right_0`).
    pub camera: String,
    /// The frame's image index: 0 for the current frame, −1 for the previous one, as in
    /// `data.image_indices`.
    pub frame: i64,
    /// How the tensor is encoded.
    pub encoding: ImageCodec,
    /// True for a frame captured at the client's reset that the reference feeds to the processor
    /// *without* its resize-and-crop (its image buffer starts with raw frames). Default false.
    #[serde(default)]
    pub reset_frame: bool,
}

/// The tensor name of one camera frame: `"<camera>_t<frame>"`, the `data.image_names` slot name.
pub fn image_tensor_name(camera: &str, frame: i64) -> String {
    format!("{camera}_t{frame}")
}

/// A measured pose: translation and row-major rotation matrix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatePose {
    /// Robot (arm) name, e.g. `left::panda`.
    pub name: String,
    /// Position in meters.
    pub translation: [f64; 3],
    /// Rotation matrix, row-major (`rotation[3 * row + col]`).
    pub rotation: [f64; 9],
}

/// A gripper opening.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GripperValue {
    /// Gripper name, e.g. `left::panda_hand`.
    pub name: String,
    /// Opening, in the units of the dataset.
    pub position: f64,
}

/// The robot's measured state at one step (`MultiarmObservation.robot.actual`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RobotState {
    /// Arm poses.
    pub poses: Vec<StatePose>,
    /// Gripper openings.
    pub grippers: Vec<GripperValue>,
}

/// One arm's pose in an action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionPose {
    /// Robot (arm) name.
    pub name: String,
    /// Position in meters.
    pub translation: [f64; 3],
    /// The first two rows of the rotation as the model decoded them (not orthonormalized): the
    /// values the reference keeps in its buffer and feeds back as past actions.
    pub rot_6d: [f64; 6],
    /// Replies only: the executable rotation, Gram-Schmidt of `rot_6d`, row-major. Ignored in
    /// requests.
    #[serde(default)]
    pub rotation: Option<[f64; 9]>,
}

/// One timestep of actions: absolute poses and gripper values.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ActionStep {
    /// Arm poses, one per arm of the action fields.
    pub poses: Vec<ActionPose>,
    /// Gripper values. In replies they are the decoded values *before* the hysteresis, which is
    /// per-robot state and the client's job.
    pub grippers: Vec<GripperValue>,
}

/// A robot's request for one decoded action chunk (robot → gateway, on
/// `vla/<fleet>/act/<model>`).
///
/// Tensors: one `u8` tensor per entry of `images`, named [`image_tensor_name`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActRequest {
    /// Policy to run; must match the `<model>` chunk of the key.
    pub model: String,
    /// The sending robot, for logs and per-robot accounting.
    pub robot_id: String,
    /// Chosen by the robot, echoed in the reply.
    pub request_id: u64,
    /// Deadline budget in milliseconds for the model call (0: the gateway's default).
    pub timeout_ms: u32,
    /// Seed of the sampler's initial noise; `None` lets the mesh choose.
    #[serde(default)]
    pub noise_seed: Option<u64>,
    /// The task instruction.
    pub instruction: String,
    /// One entry per image slot of the policy (cameras × image indices).
    pub images: Vec<CameraFrame>,
    /// Measured state at the last `past + 1` steps, oldest first; the last entry is now and is
    /// the reference of the relative poses.
    pub states: Vec<RobotState>,
    /// The `past` executed actions, oldest first.
    pub past_actions: Vec<ActionStep>,
    /// Which past actions are valid (`past` entries); absent means all valid. All false right
    /// after a reset.
    #[serde(default)]
    pub past_mask: Option<Vec<bool>>,
}

impl Message for ActRequest {
    const KIND: MessageKind = MessageKind::ActRequest;
}

/// The gateway's answer to one [`ActRequest`]; every request gets exactly one. It carries no
/// tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActReply {
    /// The request's `request_id`.
    pub request_id: u64,
    /// The request's model.
    pub model: String,
    /// The chunk, or a typed error.
    pub result: ActOutcome,
}

impl Message for ActReply {
    const KIND: MessageKind = MessageKind::ActReply;
}

/// Outcome of an act request; on the wire a map tagged by `status`, like
/// [`crate::InferOutcome`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum ActOutcome {
    /// The decoded chunk.
    Ok {
        /// `past + 1 + future` steps, oldest first; step `past` is the one to execute now.
        steps: Vec<ActionStep>,
        /// The router's per-stage timings.
        timings: StageTimings,
        /// Milliseconds the gateway spent on pre- and post-processing.
        gateway_ms: f32,
    },
    /// The request failed.
    Err(ErrorBody),
}

/// A gripper field under hysteresis and its snap values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GripperSnap {
    /// The absolute action field, e.g. `robot__action__grippers__left::panda_hand`.
    pub field: String,
    /// Value commanded when closed (min of the field's global `min` stats).
    pub closed: f64,
    /// Value commanded when open (max of the field's global `max` stats).
    pub open: f64,
}

/// What a client needs to keep the reference server's per-robot state (gateway → asker, the
/// reply to an empty query on the act key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyInfo {
    /// The policy's model id.
    pub model: String,
    /// Action fields in model order (`data.action_fields`).
    pub action_fields: Vec<String>,
    /// Proprioception fields in model order.
    pub proprioception_fields: Vec<String>,
    /// Image slots, timestep-major then camera (`data.image_names`).
    pub image_names: Vec<String>,
    /// Past steps of the lowdim window.
    pub past_timesteps: u32,
    /// Future steps of the lowdim window.
    pub future_timesteps: u32,
    /// The gateway's replan cadence default (the reference's `--open_loop_steps`).
    pub open_loop_steps: u32,
    /// Gripper hysteresis: closed → open above this, in `[0, 1]` space.
    pub gripper_open_threshold: f64,
    /// Gripper hysteresis: open → closed below this.
    pub gripper_close_threshold: f64,
    /// Gripper fields under hysteresis.
    pub grippers: Vec<GripperSnap>,
    /// Whether missing cameras are zero-padded (else a request must carry every slot).
    pub pad_missing_images: bool,
}

impl Message for PolicyInfo {
    const KIND: MessageKind = MessageKind::PolicyInfo;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorCode;
    use crate::frame::{decode, encode, Limits};
    use crate::tensor::WireTensor;

    fn request() -> ActRequest {
        ActRequest {
            model: "m".into(),
            robot_id: "r".into(),
            request_id: 7,
            timeout_ms: 100,
            noise_seed: Some(3),
            instruction: "pick".into(),
            images: vec![CameraFrame {
                camera: "cam".into(),
                frame: -1,
                encoding: ImageCodec::RawRgb8,
                reset_frame: true,
            }],
            states: vec![RobotState {
                poses: vec![StatePose {
                    name: "left::panda".into(),
                    translation: [0.1, -0.2, 1.0 / 3.0],
                    rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                }],
                grippers: vec![GripperValue {
                    name: "left::panda_hand".into(),
                    position: 0.04,
                }],
            }],
            past_actions: vec![ActionStep {
                poses: vec![ActionPose {
                    name: "left::panda".into(),
                    translation: [0.0; 3],
                    rot_6d: [1.0, 1e-17, 0.0, 0.0, 1.0, 0.0],
                    rotation: None,
                }],
                grippers: vec![],
            }],
            past_mask: Some(vec![false]),
        }
    }

    #[test]
    fn act_requests_round_trip_with_f64_poses_bit_for_bit() {
        let req = request();
        let img = WireTensor::from_u8(image_tensor_name("cam", -1), vec![1, 1, 3], vec![1, 2, 3])
            .unwrap();
        let frame = encode(&req, std::slice::from_ref(&img)).unwrap();
        let (back, tensors): (ActRequest, _) = decode(&frame, &Limits::default()).unwrap();
        assert_eq!(back, req);
        assert_eq!(
            back.states[0].poses[0].translation[2].to_bits(),
            (1.0f64 / 3.0).to_bits()
        );
        assert_eq!(tensors, vec![img]);
        assert_eq!(tensors[0].name, "cam_t-1");
    }

    #[test]
    fn act_outcomes_are_tagged_by_status() {
        let ok = ActReply {
            request_id: 1,
            model: "m".into(),
            result: ActOutcome::Ok {
                steps: vec![ActionStep::default()],
                timings: StageTimings::default(),
                gateway_ms: 1.5,
            },
        };
        let err = ActReply {
            request_id: 2,
            model: "m".into(),
            result: ActOutcome::Err(ErrorBody::new(ErrorCode::InvalidRequest, "camera x")),
        };
        for reply in [ok, err] {
            let frame = encode(&reply, &[]).unwrap();
            let (back, _): (ActReply, _) = decode(&frame, &Limits::default()).unwrap();
            assert_eq!(back, reply);
        }
        #[derive(Deserialize)]
        struct Loose {
            status: String,
        }
        let bytes = rmp_serde::to_vec_named(&ActOutcome::Err(ErrorBody::new(
            ErrorCode::Overloaded,
            "busy",
        )))
        .unwrap();
        assert_eq!(
            rmp_serde::from_slice::<Loose>(&bytes).unwrap().status,
            "err"
        );
    }

    #[test]
    fn a_short_rotation_is_a_decode_error_not_a_panic() {
        #[derive(Serialize)]
        struct BadPose<'a> {
            name: &'a str,
            translation: [f64; 3],
            rotation: [f64; 4],
        }
        #[derive(Serialize)]
        struct BadState<'a> {
            poses: Vec<BadPose<'a>>,
            grippers: Vec<GripperValue>,
        }
        let bytes = rmp_serde::to_vec_named(&BadState {
            poses: vec![BadPose {
                name: "a",
                translation: [0.0; 3],
                rotation: [0.0; 4],
            }],
            grippers: vec![],
        })
        .unwrap();
        assert!(rmp_serde::from_slice::<RobotState>(&bytes).is_err());
        assert_eq!(ImageCodec::RawRgb8.as_str(), "raw_rgb8");
        let s = rmp_serde::to_vec_named(&ImageCodec::Jpeg).unwrap();
        assert_eq!(&s[1..], b"jpeg");
    }
}
