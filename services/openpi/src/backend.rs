//! The contract between the WebSocket endpoint and whatever computes actions.
//!
//! What it owns: [`PolicyBackend`] (implemented by the gateway, which turns a mapped observation
//! into a model request on the router and decodes the chunk), the observation the endpoint hands
//! it ([`MappedObservation`], [`CameraImage`]), the chunk it returns ([`ActionChunk`]) and how it
//! fails ([`BackendError`]). Nothing here touches bytes or sockets: `server` drives the trait and
//! `mapping` builds the observations.
//!
//! One [`PolicyBackend::Session`] lives per WebSocket connection, because an openpi client has no
//! client id: the connection is the robot. Foundry-VLA's adapter needs per-robot state (previous
//! frame, past executed actions, open-loop counter; spec foundry-vla.md §5.2), so it lives there.
//! The endpoint awaits one `infer` at a time per connection, in frame order, matching the
//! synchronous openpi client.

use std::collections::BTreeMap;
use std::future::Future;

use vla_mesh_protocol::ErrorCode;

use crate::error::OpenpiError;
use crate::value::Value;

/// An RGB8 image, rows top to bottom, pixels `[r, g, b]` (HWC, the layout of `vla_policy`'s
/// `RgbImage::from_raw` with 3 channels).
#[derive(Clone, PartialEq, Eq)]
pub struct CameraImage {
    /// Pixels per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `height * width * 3` bytes.
    pub rgb: Vec<u8>,
}

impl std::fmt::Debug for CameraImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "CameraImage({}x{})", self.width, self.height)
    }
}

/// One openpi observation after the key mapping: everything a backend needs, named the model's
/// way.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MappedObservation {
    /// Model camera name → image.
    pub images: BTreeMap<String, CameraImage>,
    /// Model field name (e.g. a proprioception field) → values, finite.
    pub state: BTreeMap<String, Vec<f64>>,
    /// The instruction: the mapped key's text, else the mapping's default; `None` when the
    /// mapping configures no prompt at all.
    pub prompt: Option<String>,
}

/// An action chunk `[horizon, action_dim]`, row-major f64, sent to the client as a float64
/// numpy array under `"actions"`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    horizon: usize,
    action_dim: usize,
    values: Vec<f64>,
}

impl ActionChunk {
    /// A chunk from row-major values; the length must be `horizon * action_dim`.
    pub fn new(horizon: usize, action_dim: usize, values: Vec<f64>) -> Result<Self, OpenpiError> {
        let expected = horizon.checked_mul(action_dim);
        if expected != Some(values.len()) {
            return Err(OpenpiError::ChunkShape {
                horizon,
                action_dim,
                values: values.len(),
            });
        }
        Ok(Self {
            horizon,
            action_dim,
            values,
        })
    }

    /// A chunk from rows of equal length.
    pub fn from_rows(rows: &[Vec<f64>]) -> Result<Self, OpenpiError> {
        let action_dim = rows.first().map_or(0, Vec::len);
        if let Some(bad) = rows.iter().find(|r| r.len() != action_dim) {
            return Err(OpenpiError::ChunkShape {
                horizon: rows.len(),
                action_dim,
                values: bad.len(),
            });
        }
        Self::new(rows.len(), action_dim, rows.concat())
    }

    /// Timesteps.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Values per timestep.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Row-major values.
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    /// Row `t`, if in range.
    pub fn row(&self, t: usize) -> Option<&[f64]> {
        (t < self.horizon).then(|| &self.values[t * self.action_dim..(t + 1) * self.action_dim])
    }
}

/// Why a backend could not produce a chunk: a wire [`ErrorCode`] (so a client can tell "fix your
/// request" from "back off" from "fall back") and a message naming the cause.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{code}: {message}")]
pub struct BackendError {
    /// The failure class.
    pub code: ErrorCode,
    /// Human-readable cause (field, limit, value).
    pub message: String,
}

impl BackendError {
    /// An error of class `code`.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    /// The observation is wrong for this model (missing camera, wrong state width, ...).
    pub fn invalid_request(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::InvalidRequest, message)
    }
}

/// What computes actions for the endpoint. Implemented by the gateway; tests implement small
/// ones.
pub trait PolicyBackend: Send + Sync + 'static {
    /// Per-connection state (one robot's adapter buffers).
    type Session: Send + 'static;

    /// Sent to every client right after it connects (`WebsocketClientPolicy.get_server_metadata`).
    /// Called once per connection, so it may reflect the current model.
    fn metadata(&self) -> Value;

    /// Fresh state for a new connection.
    fn open_session(&self) -> Self::Session;

    /// One observation in, one chunk out. Errors are reported to that client only; the
    /// connection stays open and the session is reused for its next frame.
    fn infer(
        &self,
        session: &mut Self::Session,
        observation: MappedObservation,
    ) -> impl Future<Output = Result<ActionChunk, BackendError>> + Send;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_length_must_match_its_shape() {
        assert!(ActionChunk::new(2, 3, vec![0.0; 6]).is_ok());
        assert!(matches!(
            ActionChunk::new(2, 3, vec![0.0; 5]),
            Err(OpenpiError::ChunkShape { values: 5, .. })
        ));
        assert!(ActionChunk::new(usize::MAX, 2, vec![]).is_err());
    }

    #[test]
    fn chunk_rows_round_trip_and_ragged_rows_are_refused() {
        let c = ActionChunk::from_rows(&[vec![1.0, 2.0], vec![3.0, 4.0]]).unwrap();
        assert_eq!((c.horizon(), c.action_dim()), (2, 2));
        assert_eq!(c.row(1), Some(&[3.0, 4.0][..]));
        assert_eq!(c.row(2), None);
        assert!(ActionChunk::from_rows(&[vec![1.0, 2.0], vec![3.0]]).is_err());
    }

    #[test]
    fn backend_errors_carry_their_code_in_the_message() {
        let e = BackendError::new(ErrorCode::Overloaded, "queue full (limit 64)");
        assert_eq!(e.to_string(), "overloaded: queue full (limit 64)");
    }
}
