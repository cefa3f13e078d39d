//! Message bodies of the mesh and the tensors each one carries.
//!
//! A frame (see [`crate::frame`]) holds exactly one message body plus named tensors. This module
//! owns the bodies (plain serde structs, serialized as MessagePack maps with named fields), the
//! [`MessageKind`] tag that says which body a frame holds, the [`Message`] trait that ties a body
//! type to its kind, the tensor names of each message ([`tensor_names`]), and the
//! `"<item index>/<tensor name>"` convention of stage batches ([`pack_item_tensors`],
//! [`split_item_tensors`]).
//!
//! The flow (DESIGN.md §3): a robot sends an [`InferRequest`] to the router, which answers with an
//! [`InferReply`]. In between, the router sends each stage a [`StageBatchRequest`] holding items of
//! many robots, and the worker answers with a [`StageBatchReply`], item by item, so one bad item
//! does not fail its batch neighbours. [`WorkerInfo`] describes a worker on request.
//!
//! It does not validate semantics (a model name that exists, shapes that fit a model); the router
//! does that against the loaded model's config.

use std::fmt;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{ErrorBody, ProtocolError};
use crate::keys::Stage;
use crate::tensor::WireTensor;

/// Which message a frame's body is; the header's `kind` field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MessageKind {
    /// [`InferRequest`]: robot → router.
    InferRequest,
    /// [`InferReply`]: router → robot.
    InferReply,
    /// [`StageBatchRequest`]: router → worker.
    StageBatchRequest,
    /// [`StageBatchReply`]: worker → router.
    StageBatchReply,
    /// [`WorkerInfo`]: worker → whoever asked.
    WorkerInfo,
    /// [`crate::act::ActRequest`]: robot → policy gateway.
    ActRequest,
    /// [`crate::act::ActReply`]: policy gateway → robot.
    ActReply,
    /// [`crate::act::PolicyInfo`]: policy gateway → whoever asked.
    PolicyInfo,
}

impl MessageKind {
    /// Every kind.
    pub const ALL: [MessageKind; 8] = [
        MessageKind::InferRequest,
        MessageKind::InferReply,
        MessageKind::StageBatchRequest,
        MessageKind::StageBatchReply,
        MessageKind::WorkerInfo,
        MessageKind::ActRequest,
        MessageKind::ActReply,
        MessageKind::PolicyInfo,
    ];

    /// The kind's name on the wire, for example "infer_request".
    pub const fn as_str(self) -> &'static str {
        match self {
            MessageKind::InferRequest => "infer_request",
            MessageKind::InferReply => "infer_reply",
            MessageKind::StageBatchRequest => "stage_batch_request",
            MessageKind::StageBatchReply => "stage_batch_reply",
            MessageKind::WorkerInfo => "worker_info",
            MessageKind::ActRequest => "act_request",
            MessageKind::ActReply => "act_reply",
            MessageKind::PolicyInfo => "policy_info",
        }
    }

    /// The kind named `name` on the wire, if any.
    pub fn from_name(name: &str) -> Option<MessageKind> {
        MessageKind::ALL.into_iter().find(|k| k.as_str() == name)
    }
}

impl fmt::Display for MessageKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A message body that can be framed: its type fixes the header's `kind`.
pub trait Message: Serialize + DeserializeOwned {
    /// The `kind` written into (and required of) frames holding this body.
    const KIND: MessageKind;
}

/// Tensor names used by the messages of this module.
pub mod tensor_names {
    /// Camera images, `[N, 3, H, W]` f32 or bf16 (Foundry-VLA: timestep-major, then camera;
    /// VAT: `[cams, 3, H, W]` in camera order).
    pub const IMAGES: &str = "images";
    /// Prompt token ids, `[L]` i64, without the trailing action token (Foundry-VLA).
    pub const INPUT_IDS: &str = "input_ids";
    /// Normalized proprioception, `[past + 1, P]` f32 (Foundry-VLA).
    pub const PROPRIO: &str = "proprio";
    /// Normalized past actions to in-paint, `[past, A]` f32 (Foundry-VLA).
    pub const PAST_ACTIONS: &str = "past_actions";
    /// Which past actions are valid, `[past]` bool; absent means all valid (Foundry-VLA).
    pub const PAST_MASK: &str = "past_mask";
    /// Initial sampler noise, `[T, A]` f32; overrides `noise_seed` (Foundry-VLA).
    pub const NOISE: &str = "noise";
    /// The action chunk of a successful reply, `[T, A]` f32.
    pub const ACTIONS: &str = "actions";
    /// Vision → LLM: one request's image-token embeddings `[n_images · tokens, llm_dim]` f32.
    pub const IMAGE_TOKENS: &str = "image_tokens";
    /// LLM → flow: one request's backbone conditioning `[k · llm_dim]` f32.
    pub const CONDITIONING: &str = "conditioning";
}

/// A robot's request for one action chunk (robot → router, on `vla/<fleet>/infer/<model>`).
///
/// Tensors, by name ([`tensor_names`]):
/// - Foundry-VLA: `images` `[N, 3, H, W]` f32 or bf16 at the model's input size (N = cameras ×
///   frames, timestep-major); `input_ids` `[L]` i64, the chat-templated prompt with its `<image>`
///   placeholders but without the action token (the mesh appends it); `proprio` `[past + 1, P]`
///   f32 and `past_actions` `[past, A]` f32, both normalized; optionally `past_mask` `[past]` bool
///   (absent: all past actions valid) and `noise` `[T, A]` f32 (overrides `noise_seed`).
/// - VAT: `images` `[cams, 3, H, W]` f32 or bf16 in camera order, plus `task_id` or
///   `instruction` in the body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InferRequest {
    /// Model to run; must match the `<model>` chunk of the key the query was sent on.
    pub model: String,
    /// The sending robot, for logs and per-robot accounting.
    pub robot_id: String,
    /// Chosen by the robot, echoed in the reply; unique per robot while in flight.
    pub request_id: u64,
    /// Deadline budget in milliseconds, measured from the request's arrival at the router.
    pub timeout_ms: u32,
    /// Seed for the sampler's initial noise when no `noise` tensor is sent; `None` lets the mesh
    /// choose.
    #[serde(default)]
    pub noise_seed: Option<u64>,
    /// VAT: the task index in the suite's table.
    #[serde(default)]
    pub task_id: Option<u32>,
    /// VAT: the task's language instruction (looked up in the suite's table when `task_id` is
    /// absent). Foundry-VLA carries its prompt as `input_ids` instead.
    #[serde(default)]
    pub instruction: Option<String>,
}

impl Message for InferRequest {
    const KIND: MessageKind = MessageKind::InferRequest;
}

/// The router's answer to one [`InferRequest`]; every request gets exactly one.
///
/// On success the frame carries the tensor `actions` `[T, A]` f32, in the model's normalized
/// action space (the space of the request's `past_actions`); on error it carries no tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InferReply {
    /// The request's `request_id`.
    pub request_id: u64,
    /// The request's model.
    pub model: String,
    /// Success with timings, or a typed error.
    pub result: InferOutcome,
}

impl InferReply {
    /// A successful reply (send the `actions` tensor with it).
    pub fn ok(request_id: u64, model: impl Into<String>, timings: StageTimings) -> Self {
        InferReply {
            request_id,
            model: model.into(),
            result: InferOutcome::Ok { timings },
        }
    }

    /// A failed reply.
    pub fn err(request_id: u64, model: impl Into<String>, error: ErrorBody) -> Self {
        InferReply {
            request_id,
            model: model.into(),
            result: InferOutcome::Err(error),
        }
    }
}

impl Message for InferReply {
    const KIND: MessageKind = MessageKind::InferReply;
}

/// Outcome of an inference; on the wire a map tagged by `status`:
/// `{"status": "ok", "timings": {...}}` or
/// `{"status": "err", "code": "overloaded", "message": "..."}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum InferOutcome {
    /// Actions were computed; the frame carries `actions`.
    Ok {
        /// Where the time went.
        timings: StageTimings,
    },
    /// The request failed; no tensors.
    Err(ErrorBody),
}

/// Where a request's time went, stage by stage, so robots and benchmarks can see it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTimings {
    /// One entry per stage the request went through, in pipeline order.
    pub stages: Vec<StageTiming>,
    /// From arrival at the router to the reply being sent, in milliseconds.
    pub total_ms: f32,
}

/// Time spent in one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTiming {
    /// Stage name ("vision", "llm", "flow", "vat").
    pub stage: String,
    /// Milliseconds waiting in the router's queue for this stage (batch forming included).
    pub queue_ms: f32,
    /// Milliseconds of the worker's compute for the batch that held the request.
    pub compute_ms: f32,
    /// Items in that batch (0 when unknown).
    #[serde(default)]
    pub batch_size: u32,
}

/// One item of a stage batch: which request of which robot it belongs to.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BatchItem {
    /// The robot's request id.
    pub request_id: u64,
    /// The robot.
    pub robot_id: String,
    /// The request's `noise_seed`, for the stage that draws the initial noise.
    #[serde(default)]
    pub noise_seed: Option<u64>,
    /// The request's `task_id` (VAT).
    #[serde(default)]
    pub task_id: Option<u32>,
    /// The request's `instruction` (VAT).
    #[serde(default)]
    pub instruction: Option<String>,
}

impl BatchItem {
    /// An item with only the request and robot ids set.
    pub fn new(request_id: u64, robot_id: impl Into<String>) -> Self {
        BatchItem {
            request_id,
            robot_id: robot_id.into(),
            noise_seed: None,
            task_id: None,
            instruction: None,
        }
    }
}

/// A batch of items for one stage (router → worker, on the worker's stage key).
///
/// Tensors are named `"<item index>/<tensor name>"` (see [`pack_item_tensors`]); which tensors a
/// stage takes is the stage's contract with the router (for the flow stage, for example, the
/// LLM's conditioning plus the request's `proprio`, `past_actions` and optional `noise`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct StageBatchRequest {
    /// Chosen by the router, echoed in the reply.
    pub batch_id: u64,
    /// Model the batch is for; the worker rejects a model it has not loaded.
    pub model: String,
    /// Stage the batch is for.
    pub stage: Stage,
    /// The items, in tensor index order; at most the worker's capacity.
    pub items: Vec<BatchItem>,
    /// Milliseconds left before the tightest deadline in the batch; a worker that cannot start in
    /// time answers `deadline_exceeded` instead of computing.
    pub budget_ms: u32,
}

impl Message for StageBatchRequest {
    const KIND: MessageKind = MessageKind::StageBatchRequest;
}

/// A worker's answer to one [`StageBatchRequest`].
///
/// Tensors are named like the request's, `"<item index>/<tensor name>"`, for the items that
/// succeeded only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageBatchReply {
    /// The request's `batch_id`.
    pub batch_id: u64,
    /// The worker that computed it.
    pub worker_id: String,
    /// Milliseconds of compute for the whole batch.
    pub compute_ms: f32,
    /// One result per request item, same order.
    pub items: Vec<ItemResult>,
}

impl Message for StageBatchReply {
    const KIND: MessageKind = MessageKind::StageBatchReply;
}

/// The result of one item of a batch.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ItemResult {
    /// The item's request id.
    pub request_id: u64,
    /// `None` on success (the item's tensors are in the frame), else why this item failed.
    #[serde(default)]
    pub error: Option<ErrorBody>,
}

/// What a worker serves (worker → asker, on the worker's info key).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkerInfo {
    /// The worker's id.
    pub worker_id: String,
    /// The stage it runs.
    pub stage: Stage,
    /// The model it has loaded.
    pub model: String,
    /// The most items it takes per batch.
    pub capacity: u32,
    /// An identifier of the loaded weights (for example a hash), so the router can tell replicas
    /// of different checkpoints apart.
    pub model_fingerprint: String,
    /// The GEMM kernel in use (for example "amx", "avx512_bf16", "portable").
    pub kernel: String,
}

impl Message for WorkerInfo {
    const KIND: MessageKind = MessageKind::WorkerInfo;
}

/// The batch name of tensor `name` of item `index`: `"<index>/<name>"`.
pub fn item_tensor_name(index: usize, name: &str) -> String {
    format!("{index}/{name}")
}

/// Flattens per-item tensors into one batch list, renaming each to `"<item index>/<name>"`.
pub fn pack_item_tensors(per_item: Vec<Vec<WireTensor>>) -> Vec<WireTensor> {
    let mut out = Vec::with_capacity(per_item.iter().map(Vec::len).sum());
    for (index, tensors) in per_item.into_iter().enumerate() {
        for mut tensor in tensors {
            tensor.name = item_tensor_name(index, &tensor.name);
            out.push(tensor);
        }
    }
    out
}

/// Splits a batch's tensors back into `items` per-item lists, stripping the `"<index>/"` prefix.
///
/// Rejects a name without a canonical decimal index (so "01/x" cannot alias "1/x"), with an empty
/// tensor name, or with an index of `items` or more. An item may end up with no tensors.
pub fn split_item_tensors(
    tensors: Vec<WireTensor>,
    items: usize,
) -> Result<Vec<Vec<WireTensor>>, ProtocolError> {
    let mut out: Vec<Vec<WireTensor>> = (0..items).map(|_| Vec::new()).collect();
    for mut tensor in tensors {
        let bad = || ProtocolError::BadItemTensorName {
            name: tensor.name.clone(),
        };
        let (index, rest) = tensor.name.split_once('/').ok_or_else(bad)?;
        let canonical = !index.is_empty()
            && index.bytes().all(|b| b.is_ascii_digit())
            && !(index.len() > 1 && index.starts_with('0'));
        if !canonical || rest.is_empty() {
            return Err(bad());
        }
        let index: usize = index.parse().map_err(|_| bad())?;
        let Some(slot) = out.get_mut(index) else {
            return Err(ProtocolError::ItemIndexOutOfRange {
                name: tensor.name.clone(),
                index,
                items,
            });
        };
        let prefix = tensor.name.len() - rest.len();
        tensor.name.drain(..prefix);
        slot.push(tensor);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorCode;

    #[test]
    fn message_kind_names_are_stable() {
        let names: Vec<&str> = MessageKind::ALL.iter().map(|k| k.as_str()).collect();
        assert_eq!(
            names,
            [
                "infer_request",
                "infer_reply",
                "stage_batch_request",
                "stage_batch_reply",
                "worker_info",
                "act_request",
                "act_reply",
                "policy_info"
            ]
        );
        for kind in MessageKind::ALL {
            assert_eq!(MessageKind::from_name(kind.as_str()), Some(kind));
            let bytes = rmp_serde::to_vec_named(&kind).unwrap();
            assert_eq!(&bytes[1..], kind.as_str().as_bytes());
        }
    }

    #[test]
    fn infer_outcome_is_tagged_by_status() {
        #[derive(Deserialize)]
        struct Loose {
            status: String,
            code: Option<String>,
            timings: Option<StageTimings>,
        }
        let err = InferOutcome::Err(ErrorBody::new(ErrorCode::Overloaded, "queue full"));
        let loose: Loose = rmp_serde::from_slice(&rmp_serde::to_vec_named(&err).unwrap()).unwrap();
        assert_eq!(loose.status, "err");
        assert_eq!(loose.code.as_deref(), Some("overloaded"));
        let ok = InferOutcome::Ok {
            timings: StageTimings {
                stages: vec![StageTiming {
                    stage: "llm".into(),
                    queue_ms: 1.5,
                    compute_ms: 20.0,
                    batch_size: 4,
                }],
                total_ms: 30.0,
            },
        };
        let bytes = rmp_serde::to_vec_named(&ok).unwrap();
        let loose: Loose = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(loose.status, "ok");
        assert_eq!(loose.timings.map(|t| t.stages.len()), Some(1));
        assert_eq!(rmp_serde::from_slice::<InferOutcome>(&bytes).unwrap(), ok);
    }

    #[test]
    fn item_tensors_pack_and_split_back() {
        let t = |name: &str, v: f32| WireTensor::from_f32(name, vec![1], &[v]).unwrap();
        let per_item = vec![
            vec![t("images", 0.0), t("proprio", 1.0)],
            vec![],
            vec![t("images", 2.0)],
        ];
        let packed = pack_item_tensors(per_item.clone());
        let names: Vec<&str> = packed.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["0/images", "0/proprio", "2/images"]);
        assert_eq!(split_item_tensors(packed, 3).unwrap(), per_item);
        // A tensor name may itself contain '/': only the first one splits.
        let nested = split_item_tensors(vec![t("1/a/b", 0.0)], 2).unwrap();
        assert_eq!(nested[1][0].name, "a/b");
    }

    #[test]
    fn malformed_item_tensor_names_are_rejected() {
        let t = |name: &str| WireTensor::from_f32(name, vec![1], &[0.0]).unwrap();
        for bad in [
            "images",
            "/images",
            "0/",
            "01/images",
            "+1/images",
            "a/images",
            "-1/x",
        ] {
            assert_eq!(
                split_item_tensors(vec![t(bad)], 4),
                Err(ProtocolError::BadItemTensorName { name: bad.into() }),
                "{bad:?}"
            );
        }
        assert_eq!(
            split_item_tensors(vec![t("4/images")], 4),
            Err(ProtocolError::ItemIndexOutOfRange {
                name: "4/images".into(),
                index: 4,
                items: 4
            })
        );
        assert!(matches!(
            split_item_tensors(vec![t("99999999999999999999999/x")], 4),
            Err(ProtocolError::BadItemTensorName { .. })
        ));
    }
}
