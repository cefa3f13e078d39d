//! Error codes that travel on the wire, and this crate's own error type.
//!
//! Owns three things:
//! - [`ErrorCode`]: the closed set of failure classes a robot or the router can see (DESIGN.md §3,
//!   "Typed errors"). Its [`ErrorCode::as_str`] strings are stable: they are the serialized form,
//!   the metric `reason` label and what a Python client matches on.
//! - [`ErrorBody`]: the error as it goes on the wire (a code plus a human-readable message). A
//!   boxed `dyn Error` never crosses a process boundary; whatever failed is mapped to an
//!   `ErrorBody` once, at the reply edge.
//! - [`ProtocolError`]: why bytes or a key expression could not be decoded (or, rarely, encoded).
//!   Every decoding variant maps to [`ErrorCode::InvalidRequest`] through
//!   [`ProtocolError::code`], because a frame that does not decode is the sender's fault.
//!
//! It does not own the errors of the model runtime, workers or router; those crates map their own
//! errors to an [`ErrorCode`] themselves.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::messages::MessageKind;
use crate::tensor::DType;

/// The class of a failure, as seen by the robot that sent the request.
///
/// The set is closed within a wire version: adding a code is a breaking change, because a robot's
/// reaction is chosen by code (see `protocol/README.md`, "Error codes").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The request itself is wrong (bad frame, missing or misshapen tensor, bad field). Retrying the
    /// same bytes cannot succeed: fix the client.
    InvalidRequest,
    /// No model of that name is served by this fleet. Check the configuration.
    UnknownModel,
    /// The mesh is saturated (queue full, admission refused). Back off and retry later, or replan
    /// less often.
    Overloaded,
    /// No live replica can serve a stage right now (workers down or restarting). Fall back to a
    /// local or safe policy; retrying soon may succeed.
    Unavailable,
    /// The request's deadline passed (or could not be met) before actions were ready. The chunk
    /// would have been stale; keep executing the previous chunk or hold.
    DeadlineExceeded,
    /// A bug or unexpected failure inside the mesh. Report it; fall back.
    Internal,
}

impl ErrorCode {
    /// Every code, in declaration order.
    pub const ALL: [ErrorCode; 6] = [
        ErrorCode::InvalidRequest,
        ErrorCode::UnknownModel,
        ErrorCode::Overloaded,
        ErrorCode::Unavailable,
        ErrorCode::DeadlineExceeded,
        ErrorCode::Internal,
    ];

    /// The stable snake_case name: the serialized form and the metric `reason` label.
    pub const fn as_str(self) -> &'static str {
        match self {
            ErrorCode::InvalidRequest => "invalid_request",
            ErrorCode::UnknownModel => "unknown_model",
            ErrorCode::Overloaded => "overloaded",
            ErrorCode::Unavailable => "unavailable",
            ErrorCode::DeadlineExceeded => "deadline_exceeded",
            ErrorCode::Internal => "internal",
        }
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ErrorCode {
    type Err = ProtocolError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ErrorCode::ALL
            .into_iter()
            .find(|code| code.as_str() == s)
            .ok_or_else(|| ProtocolError::UnknownErrorCode(s.to_owned()))
    }
}

/// An error as it travels on the wire: a machine-readable code and a message for humans.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorBody {
    /// What class of failure this is; robots decide what to do from this alone.
    pub code: ErrorCode,
    /// What went wrong, naming the field, the limit and the value where there is one.
    pub message: String,
}

impl ErrorBody {
    /// An error body with the given code and message.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ErrorBody {
            code,
            message: message.into(),
        }
    }
}

impl fmt::Display for ErrorBody {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.code, self.message)
    }
}

impl From<&ProtocolError> for ErrorBody {
    fn from(err: &ProtocolError) -> Self {
        ErrorBody::new(err.code(), err.to_string())
    }
}

/// Why a frame, tensor or key expression was rejected.
///
/// Variants carry the field or tensor name, the limit and the value found, so that the message
/// alone tells the sender what to fix.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ProtocolError {
    /// Fewer bytes than the fixed 10-byte prefix (magic, version, header length).
    #[error("frame is {available} bytes, shorter than the {needed}-byte prefix (magic, version, header length)")]
    Truncated {
        /// Bytes the prefix needs.
        needed: usize,
        /// Bytes received.
        available: usize,
    },
    /// The first four bytes are not `b"VLAM"`.
    #[error("bad magic {found:02x?}: a vla-mesh frame starts with b\"VLAM\" (56 4c 41 4d)")]
    BadMagic {
        /// The four bytes found.
        found: [u8; 4],
    },
    /// The frame was written for another wire version.
    #[error("unsupported wire version {got}: this build speaks version {supported} only")]
    UnsupportedVersion {
        /// The version in the frame.
        got: u16,
        /// The version this build speaks ([`crate::WIRE_VERSION`]).
        supported: u16,
    },
    /// The whole frame is over [`crate::Limits::max_frame_bytes`].
    #[error("frame is {size} bytes, over the limit of {limit} bytes")]
    FrameTooLarge {
        /// Frame size in bytes.
        size: usize,
        /// The limit in bytes.
        limit: usize,
    },
    /// The header length field is over [`crate::Limits::max_header_bytes`] (or, when encoding,
    /// over what a `u32` length field can express).
    #[error("header is {size} bytes, over the limit of {limit} bytes")]
    HeaderTooLarge {
        /// Declared (or encoded) header size in bytes.
        size: usize,
        /// The limit in bytes.
        limit: usize,
    },
    /// The header length field points past the end of the frame.
    #[error(
        "header length field says {declared} bytes, but only {available} bytes follow the prefix"
    )]
    HeaderBeyondFrame {
        /// Header length declared in the prefix.
        declared: usize,
        /// Bytes actually present after the prefix.
        available: usize,
    },
    /// The header is not valid MessagePack of the expected schema.
    #[error("malformed header: {0}")]
    MalformedHeader(String),
    /// Bytes are left inside the declared header after its MessagePack map ends.
    #[error("header has {trailing} bytes after the end of its MessagePack map")]
    TrailingHeaderBytes {
        /// Bytes left over.
        trailing: usize,
    },
    /// The header's `kind` names no message of this wire version.
    #[error("unknown message kind {0:?}")]
    UnknownKind(String),
    /// The frame holds a different message than the one the receiver expects.
    #[error("wrong message kind: expected {expected}, got {got}")]
    WrongKind {
        /// The kind the receiver asked for.
        expected: MessageKind,
        /// The kind in the frame.
        got: MessageKind,
    },
    /// More tensor entries than [`crate::Limits::max_tensors`].
    #[error("frame declares {count} tensors, over the limit of {limit}")]
    TooManyTensors {
        /// Declared number of tensors (at least this many).
        count: usize,
        /// The limit.
        limit: usize,
    },
    /// A tensor's rank is over [`crate::Limits::max_rank`].
    #[error("tensor {name:?} has rank {rank}, over the limit of {limit}")]
    RankTooLarge {
        /// Tensor name (empty when the name came after the shape in the header).
        name: String,
        /// Declared rank (at least this many dimensions).
        rank: usize,
        /// The limit.
        limit: usize,
    },
    /// A tensor's element count is over [`crate::Limits::max_tensor_elements`].
    #[error(
        "tensor {name:?} of shape {shape:?} has {elements} elements, over the limit of {limit}"
    )]
    TooManyElements {
        /// Tensor name.
        name: String,
        /// Declared shape.
        shape: Vec<u64>,
        /// Product of the shape.
        elements: u64,
        /// The limit.
        limit: u64,
    },
    /// A tensor's element count or byte size does not fit in 64 bits.
    #[error("tensor {name:?} of shape {shape:?} and dtype {dtype} overflows a 64-bit byte count")]
    ShapeOverflow {
        /// Tensor name.
        name: String,
        /// Declared shape.
        shape: Vec<u64>,
        /// Declared dtype.
        dtype: DType,
    },
    /// A tensor's byte length is not shape × dtype size.
    #[error("tensor {name:?}: shape and dtype need {expected} bytes, but it has {actual}")]
    TensorByteLength {
        /// Tensor name.
        name: String,
        /// Bytes implied by shape × dtype size.
        expected: u64,
        /// Bytes declared (`nbytes`) or held.
        actual: u64,
    },
    /// A tensor's byte range ends past the payload.
    #[error("tensor {name:?} at offset {offset} with {nbytes} bytes runs past the {payload}-byte payload")]
    TensorOutOfRange {
        /// Tensor name.
        name: String,
        /// Declared offset from the payload start.
        offset: u64,
        /// Declared byte count.
        nbytes: u64,
        /// Payload size in bytes.
        payload: u64,
    },
    /// A tensor starts before the previous tensor (in header order) ends.
    #[error("tensor {name:?} starts at payload offset {offset}, before the previous tensor ends at {previous_end}")]
    TensorOverlap {
        /// Tensor name.
        name: String,
        /// Declared offset.
        offset: u64,
        /// End offset of the previous tensor in header order.
        previous_end: u64,
    },
    /// Payload bytes follow the last tensor.
    #[error("payload has {trailing} bytes after the end of the last tensor")]
    TrailingPayload {
        /// Bytes left over.
        trailing: u64,
    },
    /// A tensor's dtype string is not one of [`DType::ALL`].
    #[error("tensor {name:?} has unknown dtype {dtype:?} (expected one of f32, bf16, f16, i64, i32, u8, bool)")]
    UnknownDType {
        /// Tensor name.
        name: String,
        /// The dtype string found.
        dtype: String,
    },
    /// Two tensors of one frame share a name.
    #[error("duplicate tensor name {name:?}")]
    DuplicateTensor {
        /// The repeated name.
        name: String,
    },
    /// A tensor the message requires is absent.
    #[error("missing tensor {name:?}")]
    MissingTensor {
        /// The required name.
        name: String,
    },
    /// A tensor has a dtype the accessor cannot convert from.
    #[error("tensor {name:?} has dtype {got}, expected {expected}")]
    WrongDType {
        /// Tensor name.
        name: String,
        /// The dtypes accepted, for example "f32, bf16 or f16".
        expected: &'static str,
        /// The dtype found.
        got: DType,
    },
    /// A constructor got a number of values different from the product of the shape.
    #[error("tensor {name:?}: shape {shape:?} holds {elements} elements, but {values} values were given")]
    ValueCount {
        /// Tensor name.
        name: String,
        /// Requested shape.
        shape: Vec<usize>,
        /// Product of the shape (saturated at `usize::MAX`).
        elements: usize,
        /// Number of values given.
        values: usize,
    },
    /// A chunk of a key expression (fleet, model, worker id, ...) is empty, too long or has a
    /// character outside `[A-Za-z0-9._-]`.
    #[error("invalid {what} {chunk:?} in key expression: {reason}")]
    InvalidKeyChunk {
        /// Which chunk: "fleet", "model", "worker id", "router id".
        what: &'static str,
        /// The offending text.
        chunk: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A key expression does not follow the scheme of `keys`.
    #[error("malformed key expression {key:?}: {reason}")]
    MalformedKey {
        /// The key expression.
        key: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A stage name is not one of vision, llm, flow, vat.
    #[error("unknown stage {0:?} (expected one of vision, llm, flow, vat)")]
    UnknownStage(String),
    /// An error code string is not one of [`ErrorCode::ALL`].
    #[error("unknown error code {0:?}")]
    UnknownErrorCode(String),
    /// A liveliness token's capacity is not a canonical decimal integer in 1..=u32::MAX.
    #[error("invalid worker capacity {value:?}: expected a decimal integer from 1 to 4294967295 without sign or leading zeros")]
    InvalidCapacity {
        /// The capacity text found.
        value: String,
    },
    /// A stage batch tensor name is not `"<item index>/<tensor name>"`.
    #[error("batch tensor name {name:?} is not of the form \"<item index>/<tensor name>\"")]
    BadItemTensorName {
        /// The tensor name.
        name: String,
    },
    /// A stage batch tensor refers to an item the batch does not have.
    #[error("batch tensor {name:?} refers to item {index}, but the batch has {items} items")]
    ItemIndexOutOfRange {
        /// The tensor name.
        name: String,
        /// The item index in the name.
        index: usize,
        /// Number of items in the batch.
        items: usize,
    },
    /// The MessagePack serializer failed while encoding a header.
    #[error("could not encode header: {0}")]
    Encode(String),
}

impl ProtocolError {
    /// The wire error code for this failure: [`ErrorCode::InvalidRequest`] for everything that
    /// rejects received bytes or names, [`ErrorCode::Internal`] for an encoder failure (which only
    /// our own code can cause).
    pub fn code(&self) -> ErrorCode {
        match self {
            ProtocolError::Encode(_) => ErrorCode::Internal,
            _ => ErrorCode::InvalidRequest,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_code_strings_are_stable_and_round_trip() {
        let expected = [
            "invalid_request",
            "unknown_model",
            "overloaded",
            "unavailable",
            "deadline_exceeded",
            "internal",
        ];
        let got: Vec<&str> = ErrorCode::ALL.iter().map(|c| c.as_str()).collect();
        assert_eq!(got, expected);
        for code in ErrorCode::ALL {
            assert_eq!(code.as_str().parse::<ErrorCode>(), Ok(code));
            assert_eq!(code.to_string(), code.as_str());
        }
        assert_eq!(
            "Overloaded".parse::<ErrorCode>(),
            Err(ProtocolError::UnknownErrorCode("Overloaded".into()))
        );
    }

    #[test]
    fn error_code_serializes_as_its_stable_string() {
        for code in ErrorCode::ALL {
            let bytes = rmp_serde::to_vec_named(&code).unwrap();
            // A MessagePack fixstr: marker 0xa0 | len, then the UTF-8 bytes.
            let s = code.as_str();
            assert_eq!(bytes[0], 0xa0 | s.len() as u8);
            assert_eq!(&bytes[1..], s.as_bytes());
            let back: ErrorCode = rmp_serde::from_slice(&bytes).unwrap();
            assert_eq!(back, code);
        }
    }

    #[test]
    fn error_body_round_trips_and_protocol_errors_map_to_invalid_request() {
        let err = ProtocolError::UnsupportedVersion {
            got: 7,
            supported: 1,
        };
        let body = ErrorBody::from(&err);
        assert_eq!(body.code, ErrorCode::InvalidRequest);
        assert!(body.message.contains('7') && body.message.contains('1'));
        let bytes = rmp_serde::to_vec_named(&body).unwrap();
        let back: ErrorBody = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(back, body);
        assert_eq!(
            ProtocolError::Encode("x".into()).code(),
            ErrorCode::Internal
        );
        assert_eq!(
            ProtocolError::MalformedHeader("x".into()).code(),
            ErrorCode::InvalidRequest
        );
    }
}
