//! The model architectures the mesh serves, one module per family.
//!
//! - [`foundry_vla`]: TRI's Foundry-VLA, three stages (vision → llm → flow).

pub mod foundry_vla;
