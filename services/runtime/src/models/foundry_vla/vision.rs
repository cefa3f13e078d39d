//! The vision stage: ViT → pixel shuffle → projector (`models/vit.py`, `ModalityProjector` in
//! `models/vlm.py`).
//!
//! In: images `[n, 3, h, w]`, normalised to about [−1, 1]. Inputs that are not the ViT's size
//! (the SmolVLM processor emits 512×512) are first resized bilinearly to `img_size`, as
//! `vlm_foundry_backbone` does. Out: image-token embeddings `[n · tokens_per_image, llm_dim]`,
//! which fill the prompt's `<image>` positions in order.
//!
//! The ViT: Conv2d patch embedding with bias plus a learned absolute position embedding (no CLS
//! token, no interpolation); pre-norm blocks `x + attn(ln1(x))`, `x + mlp(ln2(x))` with fused
//! `qkv` (bias, split q, k, v), bidirectional attention within each image, GELU (tanh form) MLP;
//! a final LayerNorm on every token. LayerNorm eps is the config's `ln_eps`. The projector is
//! one bias-free Linear from `dim · f²` to the LLM width after a factor-`f` pixel shuffle.

use super::MAX_PASS_ROWS;
use crate::alloc::ScratchBuf;
use crate::layers::attention::{attention_into, AttentionMask, Products, RowView, Segment};
use crate::layers::fastmath;
use crate::layers::patch_embed::PatchEmbed;
use crate::layers::pixel_shuffle::pixel_shuffle;
use crate::layers::resize::bilinear_resize;
use crate::layers::{LayerNorm, Linear};
use crate::precision::{KernelKind, Precision};
use crate::trace::{record, Trace};
use crate::weights::Weights;
use crate::{Result, RuntimeError};

use super::config::VitConfig;

/// Largest image side the vision stage accepts (before its resize).
pub const MAX_IMAGE_SIDE: usize = 4096;

#[derive(Clone, Debug)]
struct VitBlock {
    ln1: LayerNorm,
    qkv: Linear,
    out_proj: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl VitBlock {
    fn load(vb: &Weights, cfg: &VitConfig) -> Result<Self> {
        let d = cfg.dim;
        Ok(VitBlock {
            ln1: LayerNorm::load(&vb.pp("ln1"), d, cfg.eps)?,
            qkv: Linear::load(&vb.pp("attn").pp("qkv_proj"), d, 3 * d, true)?,
            out_proj: Linear::load(&vb.pp("attn").pp("out_proj"), d, d, true)?,
            ln2: LayerNorm::load(&vb.pp("ln2"), d, cfg.eps)?,
            fc1: Linear::load(&vb.pp("mlp").pp("fc1"), d, cfg.mlp_dim, true)?,
            fc2: Linear::load(&vb.pp("mlp").pp("fc2"), cfg.mlp_dim, d, true)?,
        })
    }

    /// One block in place; `scratch` holds the intermediates across blocks (same shapes in
    /// every block, so only the first one allocates).
    fn forward(
        &self,
        x: &mut [f32],
        segments: &[Segment],
        cfg: &VitConfig,
        scratch: &mut VitScratch,
    ) {
        let d = cfg.dim;
        let rows = x.len() / d;
        self.ln1.forward_into(x, scratch.normed.sized(rows * d));
        self.qkv.forward_into(
            scratch.normed.get(rows * d),
            rows,
            scratch.qkv.sized(rows * 3 * d),
        );
        let qkv = scratch.qkv.get(rows * 3 * d);
        let view = |offset| RowView {
            data: qkv,
            stride: 3 * d,
            offset,
        };
        attention_into(
            view(0),
            view(d),
            view(2 * d),
            segments,
            cfg.heads,
            d / cfg.heads,
            AttentionMask::Bidirectional,
            Products::bf16_on(self.qkv.kernel()),
            scratch.attn.sized(rows * d),
        );
        let product = scratch.out.sized(rows * d);
        self.out_proj
            .forward_add_into(scratch.attn.get(rows * d), rows, product, x);
        self.ln2.forward_into(x, scratch.normed.sized(rows * d));
        self.fc1.forward_activated_into(
            scratch.normed.get(rows * d),
            rows,
            scratch.hidden.sized(rows * cfg.mlp_dim),
            fastmath::gelu_tanh_chunk,
        );
        let product = scratch.out.sized(rows * d);
        self.fc2
            .forward_add_into(scratch.hidden.get(rows * cfg.mlp_dim), rows, product, x);
    }
}

/// The ViT blocks' intermediates, reused from block to block (at 8 images the fused qkv and
/// the MLP hidden layer are 19 and 25 MB, which glibc would otherwise zero-fill every block).
#[derive(Default)]
struct VitScratch {
    normed: ScratchBuf,
    qkv: ScratchBuf,
    attn: ScratchBuf,
    hidden: ScratchBuf,
    out: ScratchBuf,
}

/// Images of one request (or one golden sample): `[n, 3, height, width]`.
#[derive(Clone, Copy, Debug)]
pub struct ImageBatch<'a> {
    /// Pixel values, channel-first.
    pub pixels: &'a [f32],
    /// Number of images.
    pub count: usize,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
}

/// ViT, pixel shuffle and projector.
#[derive(Clone, Debug)]
pub struct VisionEncoder {
    cfg: VitConfig,
    llm_dim: usize,
    patch_embedding: PatchEmbed,
    position_embedding: Vec<f32>,
    blocks: Vec<VitBlock>,
    layer_norm: LayerNorm,
    projection: Linear,
}

impl VisionEncoder {
    /// Loads from the backbone root (`vision_language_backbone._model.`): `vit.*` and
    /// `projection.proj.weight`.
    pub fn load(vb: &Weights, cfg: &VitConfig, llm_dim: usize) -> Result<Self> {
        let vit = vb.pp("vit");
        let pe = vit.pp("patch_embedding");
        let blocks = (0..cfg.layers)
            .map(|i| VitBlock::load(&vit.pp(format!("blocks.{i}")), cfg))
            .collect::<Result<_>>()?;
        let shuffled = cfg.dim * cfg.shuffle * cfg.shuffle;
        Ok(VisionEncoder {
            patch_embedding: PatchEmbed::load(&pe.pp("conv"), 3, cfg.patch, cfg.dim)?,
            position_embedding: pe.get("position_embedding", &[1, cfg.patches(), cfg.dim])?,
            blocks,
            layer_norm: LayerNorm::load(&vit.pp("layer_norm"), cfg.dim, cfg.eps)?,
            projection: Linear::load(&vb.pp("projection").pp("proj"), shuffled, llm_dim, false)?,
            cfg: cfg.clone(),
            llm_dim,
        })
    }

    /// The ViT geometry.
    pub fn config(&self) -> &VitConfig {
        &self.cfg
    }

    /// The precision the stage's products run in.
    pub fn precision(&self) -> Precision {
        self.projection.precision()
    }

    /// The bf16 kernel in use (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.projection.kernel()
    }

    /// Bytes held by the projection weights (patch embedding, blocks, projector).
    pub fn weight_bytes(&self) -> usize {
        let blocks: usize = self
            .blocks
            .iter()
            .map(|b| b.qkv.bytes() + b.out_proj.bytes() + b.fc1.bytes() + b.fc2.bytes())
            .sum();
        blocks + self.patch_embedding.bytes() + self.projection.bytes()
    }

    /// Checks one request's images and returns them at the ViT's size (`[n, 3, img, img]`).
    pub fn prepare(&self, images: ImageBatch) -> Result<Vec<f32>> {
        let ImageBatch {
            pixels,
            count,
            height,
            width,
        } = images;
        if height == 0 || width == 0 || height > MAX_IMAGE_SIDE || width > MAX_IMAGE_SIDE {
            return Err(RuntimeError::input(
                "pixel_values",
                format!("image size {height}×{width} is outside 1..={MAX_IMAGE_SIDE}"),
            ));
        }
        let expected = count * 3 * height * width;
        if pixels.len() != expected {
            return Err(RuntimeError::input(
                "pixel_values",
                format!(
                    "expected {count}×3×{height}×{width} = {expected} values, got {}",
                    pixels.len()
                ),
            ));
        }
        if let Some(i) = pixels.iter().position(|v| !v.is_finite()) {
            return Err(RuntimeError::input(
                "pixel_values",
                format!("value {i} is not finite"),
            ));
        }
        let side = self.cfg.img_size;
        Ok(bilinear_resize(
            pixels,
            count * 3,
            height,
            width,
            side,
            side,
        ))
    }

    /// Encodes every image of every request in one batch; returns `[Σ n · tokens, llm_dim]`.
    ///
    /// Every request is validated before any image is encoded. On the serving path (no trace)
    /// the images go through the ViT at most [`MAX_PASS_ROWS`] patch rows at a time.
    pub fn forward(&self, requests: &[ImageBatch], trace: Option<&mut Trace>) -> Result<Vec<f32>> {
        let cfg = &self.cfg;
        let mut pixels = Vec::new();
        let mut n = 0;
        for images in requests {
            pixels.extend(self.prepare(*images)?);
            n += images.count;
        }
        if trace.is_some() {
            return self.encode(&pixels, n, trace);
        }
        let image_len = 3 * cfg.img_size * cfg.img_size;
        let per_chunk = (MAX_PASS_ROWS / cfg.patches()).max(1);
        let mut out = Vec::with_capacity(n * cfg.tokens_per_image() * self.llm_dim);
        for chunk in pixels.chunks(per_chunk * image_len) {
            out.extend(self.encode(chunk, chunk.len() / image_len, None)?);
        }
        Ok(out)
    }

    /// The ViT, pixel shuffle and projection over `n` prepared images.
    fn encode(&self, pixels: &[f32], n: usize, mut trace: Option<&mut Trace>) -> Result<Vec<f32>> {
        let cfg = &self.cfg;
        let (side, d, patches) = (cfg.img_size, cfg.dim, cfg.patches());
        record(&mut trace, |t| {
            t.set("vit_input", vec![n, 3, side, side], pixels.to_vec())
        });
        let mut x = self.patch_embedding.forward(pixels, n, side, side);
        for image in x.chunks_exact_mut(patches * d) {
            for (a, b) in image.iter_mut().zip(&self.position_embedding) {
                *a += b;
            }
        }
        record(&mut trace, |t| {
            t.set("vit_patch_embeddings", vec![n, patches, d], x.clone())
        });
        let segments: Vec<Segment> = (0..n)
            .map(|i| Segment {
                q_start: i * patches,
                q_len: patches,
                k_start: i * patches,
                k_len: patches,
            })
            .collect();
        let mut scratch = VitScratch::default();
        for block in &self.blocks {
            block.forward(&mut x, &segments, cfg, &mut scratch);
            record(&mut trace, |t| {
                t.push("vit_block_outputs", &[n, patches, d], &x)
            });
        }
        let x = self.layer_norm.forward(&x);
        record(&mut trace, |t| {
            t.set("vit_output", vec![n, patches, d], x.clone())
        });
        let shuffled = pixel_shuffle(&x, n, d, cfg.shuffle)?;
        let (tokens, width) = (cfg.tokens_per_image(), d * cfg.shuffle * cfg.shuffle);
        record(&mut trace, |t| {
            t.set("pixel_shuffled", vec![n, tokens, width], shuffled.clone())
        });
        let projected = self.projection.forward(&shuffled, n * tokens);
        record(&mut trace, |t| {
            t.set(
                "projector_output",
                vec![n, tokens, self.llm_dim],
                projected.clone(),
            )
        });
        Ok(projected)
    }
}
