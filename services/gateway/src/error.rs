//! The crate's one error type, [`GatewayError`], and its mapping to wire error codes.
//!
//! Load-time variants (a folder missing a file, a processor folder that does not fit the model)
//! stop the gateway before it serves; request-time variants become the `ActReply` error of one
//! request and never affect another robot's request. [`GatewayError::code`] is the single place
//! that maps them to an [`ErrorCode`], at the reply edge.

use std::path::PathBuf;

use vla_checkpoint::CheckpointError;
use vla_mesh_protocol::{ErrorBody, ErrorCode, ProtocolError};
use vla_policy::PolicyError;
use vla_robot::RobotError;
use vla_runtime::RuntimeError;

/// Everything that can go wrong in the gateway.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GatewayError {
    /// The published policy folder is incomplete or unreadable.
    #[error(transparent)]
    Folder(#[from] CheckpointError),
    /// The model configs (config.yaml, vlm_config_model.yaml) do not resolve.
    #[error("model config of {dir}: {error}")]
    ModelConfig {
        /// The policy folder.
        dir: PathBuf,
        /// The runtime's reason.
        error: Box<RuntimeError>,
    },
    /// The policy side (data params, processor folder) disagrees with the model config.
    #[error("{what}: the policy files say {policy}, the model config says {model}")]
    Mismatch {
        /// What disagrees.
        what: &'static str,
        /// The value from the policy or processor files.
        policy: String,
        /// The value from the model config.
        model: String,
    },
    /// A policy file, or a request's content, was refused by the policy I/O path.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// A request does not fit the served policy.
    #[error("invalid request: {field}: {reason}")]
    InvalidRequest {
        /// The field, e.g. `states` or `images[scene_left_0_t0]`.
        field: String,
        /// What is wrong, with the expected and the given value.
        reason: String,
    },
    /// One camera frame could not be decoded or preprocessed.
    #[error("image {slot}: {error}")]
    Image {
        /// The image slot, `<camera>_t<frame>`.
        slot: String,
        /// The image path's error.
        error: PolicyError,
    },
    /// A frame did not decode, or a reply could not be encoded.
    #[error(transparent)]
    Frame(#[from] ProtocolError),
    /// The router answered with a typed error.
    #[error("router: {0}")]
    Router(ErrorBody),
    /// The router could not be reached, or its reply did not decode.
    #[error("router unreachable: {message}")]
    RouterUnreachable {
        /// What the client reported.
        message: String,
    },
    /// The router's successful reply does not fit the policy.
    #[error("router reply: {reason}")]
    BadRouterReply {
        /// What is wrong with it.
        reason: String,
    },
    /// The gateway is at its in-flight limit.
    #[error("the gateway has {limit} requests in flight, its limit")]
    Overloaded {
        /// The limit.
        limit: usize,
    },
    /// Zenoh refused a declaration or a reply.
    #[error("zenoh: {what}: {message}")]
    Zenoh {
        /// What was being done.
        what: &'static str,
        /// Zenoh's reason.
        message: String,
    },
    /// The openpi endpoint failed (its configuration, or the listener).
    #[error(transparent)]
    Openpi(#[from] vla_openpi::OpenpiError),
    /// A blocking task failed to complete (a bug: it panicked).
    #[error("internal: {0}")]
    Internal(String),
}

impl GatewayError {
    /// The wire code of this failure.
    pub fn code(&self) -> ErrorCode {
        match self {
            GatewayError::InvalidRequest { .. }
            | GatewayError::Image { .. }
            | GatewayError::Frame(_) => ErrorCode::InvalidRequest,
            GatewayError::Policy(err) => match err {
                PolicyError::BadModelOutput { .. } | PolicyError::ReplanPending => {
                    ErrorCode::Internal
                }
                _ => ErrorCode::InvalidRequest,
            },
            GatewayError::Router(body) => body.code,
            GatewayError::RouterUnreachable { .. } => ErrorCode::Unavailable,
            GatewayError::Overloaded { .. } => ErrorCode::Overloaded,
            GatewayError::Folder(_)
            | GatewayError::ModelConfig { .. }
            | GatewayError::Mismatch { .. }
            | GatewayError::BadRouterReply { .. }
            | GatewayError::Zenoh { .. }
            | GatewayError::Internal(_) => ErrorCode::Internal,
            GatewayError::Openpi(e) => e.code(),
        }
    }

    /// The error as it goes on the wire. A router error keeps its own message.
    pub fn body(&self) -> ErrorBody {
        match self {
            GatewayError::Router(body) => body.clone(),
            other => ErrorBody::new(other.code(), other.to_string()),
        }
    }
}

impl From<RobotError> for GatewayError {
    /// Wire-conversion failures of a request (`vla_robot::wire`) are the request's fault.
    fn from(err: RobotError) -> Self {
        match err {
            RobotError::InvalidMessage { field, reason } => {
                GatewayError::InvalidRequest { field, reason }
            }
            RobotError::Policy(p) => GatewayError::Policy(p),
            RobotError::Protocol(p) => GatewayError::Frame(p),
            other => GatewayError::InvalidRequest {
                field: "request".into(),
                reason: other.to_string(),
            },
        }
    }
}
