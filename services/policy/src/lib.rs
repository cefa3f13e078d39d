//! `vla-policy`: the robot-facing input/output path of a Foundry-VLA policy.
//!
//! Everything between a robot observation (camera images, arm poses, grippers, instruction)
//! and the model tensors, in both directions, reproducing TRI's VLA Foundry reference code
//! (commit 515b045) to the tolerances of the golden `policy_io` fixtures. No networking and no
//! model math live here: the model call is a closure handed to [`PolicySession::step`].
//!
//! Map of the crate (spec: `foundry-vla.md` §3 and §5):
//! - [`config`]: the checkpoint's YAML/JSON files as typed structs;
//! - [`normalizer`]: per-field, per-timestep normalization and its inverse;
//! - [`poses`]: rot_6d, Gram-Schmidt, 4×4 poses, relative/absolute conversion (f64);
//! - [`gripper`]: hysteresis on executed gripper commands;
//! - [`observation`]: observation/action types and field-name mapping;
//! - [`images`], [`resample`], [`processor`]: decode, LANCZOS cover-resize and crop, the SmolVLM2
//!   image processor (slow PIL LANCZOS or fast torch AA bicubic) and its normalization;
//! - [`prompt`]: chat template, image-token expansion, tokenization, action token;
//! - [`spec`]: one checkpoint's validated settings, shared by sessions;
//! - [`layout`]: the client-side part of a spec (fields, windows, image slots, grippers), which a
//!   robot can rebuild from the names a gateway publishes;
//! - [`cadence`]: one client's buffers and replan cadence, whatever runs the model;
//! - [`replan`]: the stateless encoding of a replan window into model inputs and of the model's
//!   chunk back into absolute actions;
//! - [`adapter`]: [`PolicySession`], the two halves glued with an in-process model closure.
//!
//! Typical in-process use: build a [`PolicySpec`] once per checkpoint with
//! [`PolicySpec::from_dirs`], wrap it in an `Arc`, create one [`PolicySession`] per robot client,
//! call [`PolicySession::reset`] on the client's reset and [`PolicySession::step`] on every
//! observation. Across a network, the robot keeps a [`PolicyState`] over the [`PolicyLayout`] and
//! the server runs [`PolicySpec::encode_window`] / [`PolicySpec::decode_chunk`].

#![deny(missing_docs)]

pub mod adapter;
pub mod cadence;
pub mod config;
pub mod error;
pub mod gripper;
pub mod images;
pub mod layout;
pub mod normalizer;
pub mod observation;
pub mod poses;
pub mod processor;
pub mod prompt;
pub mod replan;
pub mod resample;
pub mod spec;

pub use adapter::{PolicySession, ReplanRecord, StepOutput};
pub use cadence::{ExecutedAction, Frame, PolicyState, ReplanWindow};
pub use config::{
    CheckpointConfigs, NormalizationParams, PreprocessingConfig, RoboticsDataParams, Stats,
};
pub use error::{PolicyError, Result, StepError};
pub use gripper::GripperField;
pub use images::{decode_image, encode_jpeg, encode_png, ImageEncoding, ResizeMethod, RgbImage};
pub use layout::{AbsoluteAction, ActionPose, LayoutParams, PolicyLayout};
pub use normalizer::{RoboticsNormalizer, WindowShape};
pub use observation::{ArmPose, Observation, PosesAndGrippers};
pub use processor::{PixelValues, ProcessorVariant, SmolVlmImageConfig, SmolVlmImageProcessor};
pub use prompt::{ChatTemplate, Prompt, PromptProcessor};
pub use replan::{DecodedChunk, EncodedReplan, ImageSlot, ModelInputs};
pub use spec::{PolicyOptions, PolicySpec, TextPipeline};
