//! The crate's one error type, [`RobotError`].
//!
//! A robot has to tell "back off" from "fall back" from "fix the client": a typed error reply of
//! the gateway keeps its wire [`ErrorCode`] ([`RobotError::Gateway`]), a call that got no usable
//! reply is [`RobotError::NoReply`] / [`RobotError::Zenoh`] (treat as `unavailable`), and
//! everything about the robot's own data (a missing arm, a camera frame that does not encode, a
//! message that breaks the wire limits) names the field, the limit and the value.

use std::time::Duration;

use vla_mesh_protocol::{ErrorBody, ErrorCode, ProtocolError};
use vla_policy::PolicyError;

/// Everything that can go wrong on the robot side of the act protocol.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RobotError {
    /// The gateway answered with a typed error.
    #[error("gateway: {0}")]
    Gateway(ErrorBody),
    /// No reply arrived within the timeout (no gateway serves this model, or it is down).
    #[error("no reply on {key} within {timeout:?}")]
    NoReply {
        /// The key expression queried.
        key: String,
        /// The timeout.
        timeout: Duration,
    },
    /// Zenoh refused the query.
    #[error("zenoh refused the query on {key}: {message}")]
    Zenoh {
        /// The key expression queried.
        key: String,
        /// Zenoh's reason.
        message: String,
    },
    /// An error reply whose payload is not a frame of the act protocol.
    #[error("error reply on {key}: {message}")]
    ErrorReply {
        /// The key expression queried.
        key: String,
        /// The payload as text.
        message: String,
    },
    /// A frame could not be encoded or decoded, or a key chunk is invalid.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// An act message breaks a rule of the protocol (a limit, a shape, a duplicate name).
    #[error("act message field `{field}`: {reason}")]
    InvalidMessage {
        /// The field, e.g. `states[2].poses[0].rotation`.
        field: String,
        /// What is wrong, with the limit and the value.
        reason: String,
    },
    /// The robot's observation or the policy state refused a step (missing arm, bad layout).
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

impl RobotError {
    /// The wire code this failure corresponds to, for the robot's back-off / fall-back choice:
    /// the gateway's own code, `unavailable` when no usable reply came, `invalid_request` for the
    /// robot's own data.
    pub fn code(&self) -> ErrorCode {
        match self {
            RobotError::Gateway(body) => body.code,
            RobotError::NoReply { .. }
            | RobotError::Zenoh { .. }
            | RobotError::ErrorReply { .. } => ErrorCode::Unavailable,
            RobotError::Protocol(err) => err.code(),
            RobotError::InvalidMessage { .. } | RobotError::Policy(_) => ErrorCode::InvalidRequest,
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = RobotError> = std::result::Result<T, E>;
