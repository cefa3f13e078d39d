//! Reads PyTorch `.pt` checkpoints into named tensors and writes them as safetensors, in pure
//! Rust; this is the importer behind `vla-mesh convert`.
//!
//! In: a file written by `torch.save` in the zip format (pickle protocol 2 to 5): a Foundry-VLA
//! `checkpoint_N.pt` / `ema_N.pt` (a dict holding `state_dict` or `ema_state_dict`,
//! spec/foundry-vla.md §4) or a VAT `vision_backbone--N_checkpoint.pt` / `action_head--N_checkpoint.pt`
//! (a bare state dict, spec/vat.md §8). Out: a [`StateDict`] of contiguous little-endian
//! [`TensorData`] in the file's order, and optionally a `model.safetensors`.
//!
//! [`published`] inventories a published Foundry-VLA folder and converts its chosen checkpoint to
//! `model.safetensors` on first use.
//!
//! Layout: `pickle` runs the pickle program without executing anything, `zip_entries` reads the
//! archive with size checks, `torch` turns the pickle's tensor descriptions and the storages into
//! tensors, `tensor` holds the data types, and `safetensors_out` writes and merges. Nothing here
//! knows model architectures; the runtime maps names to layers.

#![deny(missing_docs)]

mod error;
pub mod pickle;
pub mod published;
mod safetensors_out;
mod tensor;
mod torch;
mod zip_entries;

pub use error::CheckpointError;
pub use safetensors_out::{merge, write_safetensors, write_safetensors_with_progress};
pub use tensor::{Dtype, StateDict, TensorData};
pub use torch::{
    read_checkpoint, read_checkpoint_with_key, read_checkpoint_with_options, ReadLimits,
    ReadOptions, TopLevelKey,
};
