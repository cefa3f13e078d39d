//! The vla-mesh model runtime: the forward passes of the served policies, in f32 or with bf16
//! products ([`Precision::Bf16`]), the Linear products on `vla_kernels` (faer for the rest, and
//! for f32 Linear products on CPUs without AVX-512F).
//!
//! This crate owns the model math and nothing else: it never opens a socket, never speaks Zenoh
//! and never sees a robot. The stage workers call into it; the router never does.
//!
//! - [`layers`]: the building blocks (linear, layer norm, activations, attention, RoPE, patch
//!   embedding, bilinear resize, pixel shuffle), each with its formula and shapes.
//! - [`models::foundry_vla`]: TRI's Foundry-VLA (ViT → pixel shuffle → projector → causal LLM →
//!   flow-matching action head), split into the three stages the mesh serves separately.
//! - [`weights`]: memory-mapped safetensors with vla_foundry's own key names; a view carries the
//!   [`Precision`] its layers are loaded in.
//! - [`precision`]: [`Precision`], the bf16 kernel choice ([`bf16_kernel`], [`kernel_report`]).
//! - [`work`]: the FLOPs and weight bytes of a forward, counted from the config.
//! - [`trace`]: optional capture of every intermediate under the golden fixtures' names.
//!
//! Weights are immutable after loading: every `forward` takes `&self`, and per-request state
//! lives in the arguments. Batches are packed without padding, so a request's result does not
//! depend on what it was batched with.
#![deny(missing_docs)]

pub mod alloc;
pub mod error;
pub mod layers;
pub mod models;
pub mod noise;
pub mod precision;
mod team;
pub mod trace;
pub mod weights;
pub mod work;

pub use error::RuntimeError;
pub use precision::{
    arithmetic_ceiling, available_kernels, bf16_kernel, compute_threads, f32_kernel, kernel_report,
    Ceiling, KernelKind, Precision,
};
pub use work::Work;

/// Result alias used throughout the runtime.
pub type Result<T> = std::result::Result<T, RuntimeError>;
