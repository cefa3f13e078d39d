//! The vla-mesh model runtime: the forward passes of the served policies, on faer, in f32.
//!
//! This crate owns the model math and nothing else: it never opens a socket, never speaks Zenoh
//! and never sees a robot. The stage workers call into it; the router never does.
//!
//! - [`layers`]: the building blocks (linear, layer norm, activations, attention, RoPE, patch
//!   embedding, bilinear resize, pixel shuffle), each with its formula and shapes.
//! - [`models::foundry_vla`]: TRI's Foundry-VLA (ViT → pixel shuffle → projector → causal LLM →
//!   flow-matching action head), split into the three stages the mesh serves separately.
//! - [`weights`]: memory-mapped safetensors with vla_foundry's own key names.
//! - [`trace`]: optional capture of every intermediate under the golden fixtures' names.
//!
//! Weights are immutable after loading: every `forward` takes `&self`, and per-request state
//! lives in the arguments. Batches are packed without padding, so a request's result does not
//! depend on what it was batched with.
#![deny(missing_docs)]

pub mod error;
pub mod layers;
pub mod models;
pub mod noise;
pub mod trace;
pub mod weights;

pub use error::RuntimeError;

/// Result alias used throughout the runtime.
pub type Result<T> = std::result::Result<T, RuntimeError>;
