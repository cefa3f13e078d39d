//! The vision stage: a request's camera images → its image-token embeddings.
//!
//! In, per item: `images` `[N, 3, H, W]` (f32, bf16 or f16; N = the model's images per sample,
//! timestep-major then camera; 1 ≤ H, W ≤ the runtime's largest side; every value finite).
//! Out, per item: `image_tokens` `[N · tokens_per_image, llm_dim]` f32, the projector's output
//! in image order, which the llm stage scatters into the prompt's `<image>` placeholders.
//! Implements the ViT → pixel shuffle → projector part of shared/spec/foundry-vla.md §1 by
//! calling [`VisionEncoder::forward`] once per batch.

use vla_mesh_protocol::messages::tensor_names::{IMAGES, IMAGE_TOKENS};
use vla_mesh_protocol::{BatchItem, Stage as StageKind, WireTensor};
use vla_runtime::models::foundry_vla::vision::MAX_IMAGE_SIDE;
use vla_runtime::models::foundry_vla::{
    FoundryVlaConfig, ImageBatch, VisionEncoder, BACKBONE_PREFIX,
};

use vla_runtime::precision::{KernelKind, Precision};

use super::{compute_error, expect_rank, finite_f32, load_foundry, output_f32, ItemTensors, Stage};
use crate::{WorkerConfig, WorkerError};

/// The loaded vision encoder.
pub struct Vision {
    cfg: FoundryVlaConfig,
    encoder: VisionEncoder,
}

/// One item's checked images.
#[derive(Debug)]
pub struct VisionInput {
    pixels: Vec<f32>,
    count: usize,
    height: usize,
    width: usize,
}

impl Stage for Vision {
    const KIND: StageKind = StageKind::Vision;
    const ACCEPTS: &'static str = "`images`";
    type Input = VisionInput;

    fn load(config: &WorkerConfig) -> Result<Self, WorkerError> {
        let (cfg, encoder) = load_foundry(config, |cfg, root| {
            VisionEncoder::load(&root.pp(BACKBONE_PREFIX), &cfg.vit, cfg.llm.dim)
        })?;
        Ok(Vision { cfg, encoder })
    }

    fn describe(&self) -> String {
        let c = &self.cfg;
        format!(
            "{} images of 3×H×W per item (resized to {}×{}) → {} tokens each of width {}",
            c.images_per_sample,
            c.vit.img_size,
            c.vit.img_size,
            c.vit.tokens_per_image(),
            c.llm.dim
        )
    }

    fn precision(&self) -> Precision {
        self.encoder.precision()
    }

    fn kernel(&self) -> Option<KernelKind> {
        self.encoder.kernel()
    }

    fn validate(&self, _: &BatchItem, mut t: ItemTensors) -> Result<VisionInput, WorkerError> {
        let item = t.item();
        let images = t.required(IMAGES)?;
        t.finish::<Self>()?;
        expect_rank(item, &images, 4)?;
        let &[count, channels, height, width] = images.shape.as_slice() else {
            return Err(super::invalid(item, IMAGES, "expected rank 4"));
        };
        let want = self.cfg.images_per_sample;
        if count != want || channels != 3 {
            return Err(super::invalid(
                item,
                IMAGES,
                format!(
                    "expected shape [{want}, 3, H, W] ({want} images per sample), got {:?}",
                    images.shape
                ),
            ));
        }
        let side_ok = |side: usize| (1..=MAX_IMAGE_SIDE).contains(&side);
        if !side_ok(height) || !side_ok(width) {
            return Err(super::invalid(
                item,
                IMAGES,
                format!("image size {height}×{width} is outside 1..={MAX_IMAGE_SIDE}"),
            ));
        }
        Ok(VisionInput {
            pixels: finite_f32(item, &images)?,
            count,
            height,
            width,
        })
    }

    fn item_flop(&self, input: &VisionInput) -> f64 {
        self.cfg.vision_work(input.count).flops()
    }

    fn compute(&self, inputs: &[VisionInput]) -> Result<Vec<Vec<WireTensor>>, WorkerError> {
        let batches: Vec<ImageBatch> = inputs
            .iter()
            .map(|i| ImageBatch {
                pixels: &i.pixels,
                count: i.count,
                height: i.height,
                width: i.width,
            })
            .collect();
        let tokens = self
            .encoder
            .forward(&batches, None)
            .map_err(|err| compute_error(Self::KIND, err))?;
        let (per_image, dim) = (self.cfg.vit.tokens_per_image(), self.cfg.llm.dim);
        let expected: usize = inputs.iter().map(|i| i.count * per_image * dim).sum();
        if tokens.len() != expected {
            return Err(WorkerError::Internal(format!(
                "vision encoder returned {} values, expected {expected}",
                tokens.len()
            )));
        }
        let mut offset = 0;
        inputs
            .iter()
            .map(|input| {
                let rows = input.count * per_image;
                let values = &tokens[offset..offset + rows * dim];
                offset += rows * dim;
                Ok(vec![output_f32(IMAGE_TOKENS, vec![rows, dim], values)?])
            })
            .collect()
    }
}
