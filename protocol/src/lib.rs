//! The vla-mesh wire contract: everything two processes of the mesh must agree on, and nothing else.
//!
//! Workers, the router, robot clients and the end-to-end tests all link this crate, so it holds pure
//! data and encoding only: no model math, no Zenoh, no async. DESIGN.md §3 ("The mesh") is the part
//! of the design it implements; `protocol/README.md` restates the contract byte by byte for clients
//! written in other languages.
//!
//! - [`keys`] builds and parses every Zenoh key expression of the mesh (and is the only code that
//!   does), with [`Stage`] naming the four stage services.
//! - [`liveliness`] defines the tokens workers and routers announce themselves with.
//! - [`act`] holds the robot-facing policy messages of the gateway (raw observations in, absolute
//!   actions out).
//! - [`messages`] holds the message bodies (requests, replies, stage batches) and the [`Message`]
//!   trait that ties each to its [`MessageKind`].
//! - [`tensor`] holds [`WireTensor`]: a named, shaped block of raw little-endian bytes.
//! - [`frame`] encodes a message plus its tensors into one frame and decodes it back under
//!   [`Limits`] that are checked before anything of a declared size is allocated.
//! - [`error`] defines the wire error codes ([`ErrorCode`], [`ErrorBody`]) and this crate's own
//!   error type, [`ProtocolError`].
//!
//! # Compatibility promise
//!
//! Every frame starts with the magic `b"VLAM"` and a `u16` wire version, currently
//! [`WIRE_VERSION`]. A decoder accepts exactly its own version: a frame of any other version is
//! rejected with [`ProtocolError::UnsupportedVersion`], which names both the version received and
//! the version supported, and never decoded on a best-effort basis. Within one version, decoders
//! ignore header fields they do not know, so a field may be added (always optional, with a default)
//! without a version bump; removing or retyping a field, changing the frame layout, a key
//! expression or the meaning of an error code is a breaking change, gets a new version number and,
//! in this crate, a new version module beside the old one for as long as both must be served.

#![deny(missing_docs)]

pub mod act;
pub mod error;
pub mod frame;
pub mod keys;
pub mod liveliness;
pub mod messages;
mod msgpack;
pub mod tensor;

pub use act::{ActOutcome, ActReply, ActRequest, PolicyInfo};
pub use error::{ErrorBody, ErrorCode, ProtocolError};
pub use frame::{decode, encode, peek_kind, Limits, MAGIC, PREFIX_LEN};
pub use keys::Stage;
pub use liveliness::{RouterToken, WorkerToken};
pub use messages::{
    BatchItem, InferOutcome, InferReply, InferRequest, ItemResult, Message, MessageKind,
    StageBatchReply, StageBatchRequest, StageTiming, StageTimings, WorkerInfo,
};
pub use tensor::{DType, WireTensor};

/// The wire version this build speaks, written into (and required of) every frame.
pub const WIRE_VERSION: u16 = 1;
