//! The model architectures the mesh serves, one module per family.
//!
//! - [`foundry_vla`]: TRI's Foundry-VLA, three stages (vision → llm → flow).
//! - [`vat`]: the Vision Action Transformer, one stage (cameras + task id → action chunk).

pub mod foundry_vla;
pub mod vat;
