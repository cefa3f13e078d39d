//! The robot side of the router's contract, for simulated fleets, tools and tests.
//!
//! In: an [`InferRequest`] and its tensors. Out: the router's one [`InferReply`] and its tensors
//! (`actions` on success). A typed error reply from the router (`overloaded`, `unavailable`, ...)
//! is a successful call here: it comes back as the reply's [`vla_mesh_protocol::InferOutcome::Err`],
//! because deciding what to do about it (back off, fall back) is the robot's job. [`ClientError`]
//! is for calls that got no usable reply at all.
//!
//! A separate error type from [`crate::RouterError`]: it is what a robot sees, not what the router
//! does, and the two never meet in one function.

use std::time::Duration;

use vla_mesh_protocol::{
    decode, encode, keys, InferReply, InferRequest, Limits, ProtocolError, WireTensor,
};
use zenoh::query::ConsolidationMode;
use zenoh::Session;

/// Why a call got no usable reply.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The request could not be encoded, its model id is not a valid key chunk, or the reply did
    /// not decode.
    #[error("protocol: {0}")]
    Protocol(#[from] ProtocolError),
    /// Zenoh refused the query.
    #[error("zenoh refused the query on {key}: {message}")]
    Zenoh {
        /// The key expression queried.
        key: String,
        /// Zenoh's reason.
        message: String,
    },
    /// No router answered within the timeout (none is running, or none serves this fleet).
    #[error("no reply on {key} within {timeout:?}")]
    NoReply {
        /// The key expression queried.
        key: String,
        /// The timeout.
        timeout: Duration,
    },
    /// An error reply whose payload is not an `InferReply` frame.
    #[error("error reply on {key}: {message}")]
    ErrorReply {
        /// The key expression queried.
        key: String,
        /// The payload as text.
        message: String,
    },
}

/// Sends one request to the router of `fleet` and waits up to `timeout` for its reply.
///
/// `timeout` should exceed the request's `timeout_ms` by the network round trip, so the router's
/// own `deadline_exceeded` answer can arrive.
pub async fn infer(
    session: &Session,
    fleet: &str,
    request: &InferRequest,
    tensors: &[WireTensor],
    timeout: Duration,
) -> Result<(InferReply, Vec<WireTensor>), ClientError> {
    let key = keys::infer(fleet, &request.model)?;
    let frame = encode(request, tensors)?;
    infer_bytes(session, &key, frame, timeout).await
}

/// Sends raw bytes as the payload of an inference query on `key` (for tests of malformed frames)
/// and decodes the one reply.
pub async fn infer_bytes(
    session: &Session,
    key: &str,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<(InferReply, Vec<WireTensor>), ClientError> {
    let zenoh_error = |err: zenoh::Error| ClientError::Zenoh {
        key: key.to_owned(),
        message: err.to_string(),
    };
    let replies = session
        .get(key)
        .payload(payload)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(zenoh_error)?;
    let no_reply = || ClientError::NoReply {
        key: key.to_owned(),
        timeout,
    };
    // Zenoh ends the query at its timeout; the outer guard only covers a stalled channel.
    let reply = tokio::time::timeout(timeout + Duration::from_secs(1), replies.recv_async())
        .await
        .map_err(|_| no_reply())?
        .map_err(|_| no_reply())?;
    let limits = Limits::default();
    match reply.result() {
        Ok(sample) => Ok(decode::<InferReply>(&sample.payload().to_bytes(), &limits)?),
        Err(err) => {
            let bytes = err.payload().to_bytes();
            if let Ok(decoded) = decode::<InferReply>(&bytes, &limits) {
                return Ok(decoded);
            }
            let message = String::from_utf8_lossy(&bytes[..bytes.len().min(512)]).into_owned();
            if message == "Timeout" {
                return Err(no_reply());
            }
            Err(ClientError::ErrorReply {
                key: key.to_owned(),
                message,
            })
        }
    }
}
