//! `vla-openpi`: an openpi-compatible WebSocket policy endpoint, so robots already integrated
//! with openpi's `WebsocketClientPolicy` (PyPI `openpi-client` 0.1.2) switch to vla-mesh without
//! code changes.
//!
//! The protocol, as openpi-client 0.1.2 speaks it: the client opens a WebSocket; the server sends
//! one binary msgpack frame of metadata (a dict); then each `infer(obs)` sends the observation
//! dict as a binary msgpack frame and reads one reply, a dict holding `"actions"`. numpy arrays
//! travel as msgpack-numpy maps (`value`, `codec`). A **text** reply is how the server reports an
//! error: the client raises `RuntimeError("Error in inference server:\n" + text)`.
//!
//! Map of the crate (spec: foundry-vla.md §5.1–5.2 for what a backend keeps per client):
//! - [`value`]: the decoded value tree with typed numpy arrays;
//! - [`codec`]: msgpack-numpy bytes ↔ [`Value`], with size, depth and count limits;
//! - [`mapping`]: the YAML key map from the client's observation keys to model cameras, state
//!   fields and prompt, producing a [`MappedObservation`];
//! - [`backend`]: the [`PolicyBackend`] trait the gateway implements;
//! - [`server`]: the WebSocket server driving a backend, one session per connection;
//! - [`error`]: [`OpenpiError`] and its wire code.

#![deny(missing_docs)]

pub mod backend;
pub mod codec;
pub mod error;
pub mod mapping;
pub mod server;
pub mod value;

pub use backend::{ActionChunk, BackendError, CameraImage, MappedObservation, PolicyBackend};
pub use codec::{decode, encode, DecodeLimits};
pub use error::{OpenpiError, Result};
pub use mapping::{ExtraKeys, ImageLayout, KeyMap, KeyMapFile};
pub use server::{serve, serve_with_config, ServerConfig};
pub use value::{DType, NdArray, Value};
