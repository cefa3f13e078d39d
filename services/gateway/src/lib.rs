//! `vla-gateway`: the policy gateway. Robot observations in, executable actions out, in front of
//! a vla-mesh router.
//!
//! The router speaks model tensors; a robot speaks camera frames, arm poses and grippers. The
//! gateway does everything TRI's reference policy server does between the two
//! (spec/foundry-vla.md §3, §5): the image chain (decode, resize-and-crop, center crop, the
//! SmolVLM2 processor in its fast or slow variant), the chat-templated prompt with its image
//! tokens, relative poses against the current actual pose, per-timestep normalization, and on
//! the way back denormalization and relative → absolute poses. The model itself runs on the
//! mesh: the gateway sends one `InferRequest` per replan to the router through the shared Zenoh
//! session. It keeps no per-robot state; robots (`vla-robot`) keep their buffers and cadence and
//! send the window a replan reads.
//!
//! - [`load`]: a published policy folder plus a processor folder → [`LoadedPolicy`], refusing
//!   files that disagree with the model config;
//! - [`front`]: [`PolicyFront`], the reusable core (`act(window) → chunk`), also behind the
//!   openpi endpoint;
//! - [`serve`]: the Zenoh queryable on `vla/<fleet>/act/<model>` ([`start`], [`run`]);
//! - [`openpi`]: the same front behind openpi's WebSocket endpoint ([`OpenpiBackend`], one
//!   session of reference-style history per connection);
//! - [`error`]: [`GatewayError`] and its wire codes.

#![deny(missing_docs)]

pub mod error;
pub mod front;
pub mod load;
pub mod openpi;
pub mod serve;

/// The openpi endpoint crate [`OpenpiBackend`] plugs into (its key map, observation and server).
pub use vla_openpi;

pub use error::GatewayError;
pub use front::{ActWindow, ActionChunk, FrontConfig, PolicyFront, WindowImage};
pub use load::{load_policy, LoadedPolicy};
pub use openpi::{serve_openpi, OpenpiBackend, OpenpiConfig, OpenpiSession};
pub use serve::{run, start, GatewayHandle, ServeConfig};
