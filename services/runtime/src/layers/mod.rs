//! The building blocks every model here is made of.
//!
//! Activations are row-major `f32` slices: a `[rows, dim]` matrix is `rows * dim` values. Each
//! layer's module doc gives its formula and shapes. Layers are plain structs loaded from a
//! [`Weights`](crate::weights::Weights) view with the checkpoint's own names, and their forward
//! passes take `&self`. [`Linear`] (and the patch embedding built on it) runs in the precision
//! of the view it was loaded from; everything else here is f32 in both precisions, with the
//! transcendentals of the activations and the attention softmax from the vectorised [`fastmath`].

pub mod attention;
pub mod embedding;
pub mod fastmath;
pub mod layer_norm;
pub mod linear;
pub mod patch_embed;
pub mod pixel_shuffle;
pub mod resize;
pub mod rope;

pub use attention::{attention, AttentionMask};
pub use embedding::Embedding;
pub use layer_norm::LayerNorm;
pub use linear::{matmul_transposed, Linear};
pub use rope::Rope;
