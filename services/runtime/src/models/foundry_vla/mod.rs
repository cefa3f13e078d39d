//! Foundry-VLA (TRI's VLA Foundry, `vla_foundry` commit 515b045), as three stages.
//!
//! ```text
//! images ─► VisionEncoder ─► image tokens ─┐
//! prompt ids ──────────────────────────────┴► LanguageModel ─► conditioning ─┐
//! proprio, past actions, noise ──────────────────────────────────────────────┴► ActionHead ─► actions
//! ```
//!
//! Each stage loads only its own weights, so a vision worker never holds the LLM; [`FoundryVla`]
//! holds all three for in-process use (`vla-mesh infer`, tests, the mesh's reference). Shapes
//! and semantics follow shared/spec/foundry-vla.md §1–2; every size comes from the model
//! folder's `config.yaml` and `vlm_config_model.yaml` ([`config`]).
//!
//! Precision: [`FoundryVla::load`] gives the exact f32 model; [`FoundryVla::load_with`] takes a
//! [`Precision`] (spec §1.8 "Precision": `amp_bf16`), and the stage loaders read it from their
//! [`Weights`] view, so a worker loading one stage from `file.weights_with(Precision::Bf16)`
//! gets bf16 products with unchanged loader signatures. The config's `hparams.precision` (the
//! training precision) is reported, never acted on: f32 stays the default.

pub mod action_head;
pub mod config;
pub mod init;
pub mod llm;
pub mod sharded;
pub mod transformer;
pub mod vision;
pub mod work;

use std::path::Path;

pub use action_head::{ActionHead, FlowInput};
pub use config::FoundryVlaConfig;
pub use llm::{LanguageModel, PromptInput};
pub use vision::{ImageBatch, VisionEncoder};

use crate::precision::{KernelKind, Precision};
use crate::trace::Trace;
use crate::weights::{WeightFile, Weights};
use crate::{Result, RuntimeError};

/// Most rows the serving path runs through the ViT or the LLM in one pass (9 images of 256
/// patches, 4 prompts of 560 tokens). Past a few thousand rows a layer's intermediates no
/// longer fit in cache (the LLM's fused MLP output is rows × 11264 f32: 400 MB for 16
/// requests) and went to memory and back every layer. Each image and each prompt is computed
/// independently, so a batch split into passes gives bit-identical results: at batch 16 the
/// bf16 vision stage went from 787 to 600 ms per request (622 at batch 1) and the LLM from
/// about 1440 to 1370, with 1 GB less resident.
pub const MAX_PASS_ROWS: usize = 2304;

/// Key prefix of the VLM backbone in a Foundry-VLA checkpoint.
pub const BACKBONE_PREFIX: &str = "vision_language_backbone._model";

/// The weights file of a model folder.
pub fn weights_path(dir: &Path) -> std::path::PathBuf {
    dir.join("model.safetensors")
}

/// Everything one request brings to the whole pipeline (the golden `inputs.safetensors`,
/// one sample).
#[derive(Clone, Debug)]
pub struct SampleInputs {
    /// Prompt ids without the action token.
    pub input_ids: Vec<i64>,
    /// Images `[n, 3, h, w]`.
    pub pixel_values: Vec<f32>,
    /// Number of images.
    pub image_count: usize,
    /// Image height.
    pub image_height: usize,
    /// Image width.
    pub image_width: usize,
    /// Normalised proprioception `[past + 1, P]`.
    pub proprio: Vec<f32>,
    /// Action window `[T, A]` with the past rows filled.
    pub actions: Vec<f32>,
    /// `[T]`.
    pub past_mask: Vec<bool>,
    /// Initial noise `[T, A]`.
    pub noise: Vec<f32>,
}

impl SampleInputs {
    /// Reads a batch from a safetensors file with the golden `inputs.safetensors` names:
    /// `input_ids` `[B, L]`, `pixel_values` `[B, N, 3, H, W]`, `proprioception` `[B, past+1, P]`,
    /// `actions` `[B, T, A]`, `past_mask` `[B, T]` (bool or u8) and `noise` `[B, T, A]`. When
    /// `noise` is absent and `noise_seed` is given, sample `b` gets
    /// [`gaussian_noise`](crate::noise::gaussian_noise)`(seed + b)`.
    pub fn read_batch(path: &Path, noise_seed: Option<u64>) -> Result<Vec<SampleInputs>> {
        let file = WeightFile::open(path)?;
        let w = file.weights()?;
        let (ids_shape, ids) = w.get_i64("input_ids")?;
        let (px_shape, pixels) = w.get_any("pixel_values")?;
        let (pr_shape, proprio) = w.get_any("proprioception")?;
        let (ac_shape, actions) = w.get_any("actions")?;
        let (mask_shape, mask) = w.get_i64("past_mask")?;
        let noise = if w.contains("noise") {
            let (shape, data) = w.get_any("noise")?;
            if shape != ac_shape {
                return Err(RuntimeError::input(
                    "noise",
                    format!("shape {shape:?} differs from actions {ac_shape:?}"),
                ));
            }
            data
        } else if let Some(seed) = noise_seed {
            let per = ac_shape.iter().skip(1).product::<usize>();
            (0..ac_shape.first().copied().unwrap_or(0))
                .flat_map(|b| crate::noise::gaussian_noise(seed.wrapping_add(b as u64), per))
                .collect()
        } else {
            return Err(RuntimeError::MissingTensor {
                key: "noise".into(),
            });
        };
        let rank = |name: &str, shape: &[usize], r: usize| {
            if shape.len() == r {
                Ok(())
            } else {
                Err(RuntimeError::input(
                    name,
                    format!("expected rank {r}, got shape {shape:?}"),
                ))
            }
        };
        rank("input_ids", &ids_shape, 2)?;
        rank("pixel_values", &px_shape, 5)?;
        rank("proprioception", &pr_shape, 3)?;
        rank("actions", &ac_shape, 3)?;
        rank("past_mask", &mask_shape, 2)?;
        let b = ids_shape[0];
        for (name, shape) in [
            ("pixel_values", &px_shape),
            ("proprioception", &pr_shape),
            ("actions", &ac_shape),
            ("past_mask", &mask_shape),
        ] {
            if shape[0] != b {
                return Err(RuntimeError::input(
                    name,
                    format!("batch size {} differs from input_ids' {b}", shape[0]),
                ));
            }
        }
        if px_shape[2] != 3 {
            return Err(RuntimeError::input(
                "pixel_values",
                format!("expected 3 channels, got {}", px_shape[2]),
            ));
        }
        let chunk = |data: &[f32], shape: &[usize], i: usize| {
            let per: usize = shape[1..].iter().product();
            data[i * per..(i + 1) * per].to_vec()
        };
        let per_ids = ids_shape[1];
        let per_mask = mask_shape[1];
        Ok((0..b)
            .map(|i| SampleInputs {
                input_ids: ids[i * per_ids..(i + 1) * per_ids].to_vec(),
                pixel_values: chunk(&pixels, &px_shape, i),
                image_count: px_shape[1],
                image_height: px_shape[3],
                image_width: px_shape[4],
                proprio: chunk(&proprio, &pr_shape, i),
                actions: chunk(&actions, &ac_shape, i),
                past_mask: mask[i * per_mask..(i + 1) * per_mask]
                    .iter()
                    .map(|&m| m != 0)
                    .collect(),
                noise: chunk(&noise, &ac_shape, i),
            })
            .collect())
    }
}

/// The three stages together.
#[derive(Clone, Debug)]
pub struct FoundryVla {
    /// The resolved config.
    pub config: FoundryVlaConfig,
    /// Stage 1.
    pub vision: VisionEncoder,
    /// Stage 2.
    pub llm: LanguageModel,
    /// Stage 3.
    pub head: ActionHead,
}

/// Which stages to load from a model folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StageSet {
    /// Only the vision encoder.
    Vision,
    /// Only the LLM.
    Llm,
    /// Only the action head.
    Flow,
}

impl FoundryVla {
    /// Loads all three stages from a model folder, in f32.
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_with(dir, Precision::F32)
    }

    /// Loads all three stages from a model folder in `precision` (bf16 layers are packed for
    /// [`bf16_kernel`](crate::precision::bf16_kernel)).
    pub fn load_with(dir: &Path, precision: Precision) -> Result<Self> {
        let config = FoundryVlaConfig::from_dir(dir)?;
        let file = WeightFile::open(&weights_path(dir))?;
        let root = file.weights_with(precision)?;
        Self::from_weights(config, &root)
    }

    /// The precision the products run in.
    pub fn precision(&self) -> Precision {
        self.head.precision()
    }

    /// The bf16 kernel in use (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.head.kernel()
    }

    /// Bytes of weights the three stages hold (projections, embedding and time tables; norms
    /// and RoPE tables, a few MB at most, are not counted).
    pub fn weight_bytes(&self) -> usize {
        self.vision.weight_bytes() + self.llm.weight_bytes() + self.head.weight_bytes()
    }

    /// Builds all three stages from a checkpoint view, in the view's precision.
    pub fn from_weights(config: FoundryVlaConfig, root: &Weights) -> Result<Self> {
        let backbone = root.pp(BACKBONE_PREFIX);
        Ok(FoundryVla {
            vision: VisionEncoder::load(&backbone, &config.vit, config.llm.dim)?,
            llm: LanguageModel::load(&backbone, &config)?,
            head: ActionHead::load(root, &config)?,
            config,
        })
    }

    /// Runs the whole pipeline for every sample in one batch per stage; returns `[B, T, A]`.
    /// With a trace, every intermediate is recorded under its golden name.
    pub fn generate(
        &self,
        samples: &[SampleInputs],
        flow_steps: usize,
        mut trace: Option<&mut Trace>,
    ) -> Result<Vec<f32>> {
        if samples.is_empty() {
            return Err(RuntimeError::input("batch", "no samples"));
        }
        let images: Vec<ImageBatch> = samples
            .iter()
            .map(|s| ImageBatch {
                pixels: &s.pixel_values,
                count: s.image_count,
                height: s.image_height,
                width: s.image_width,
            })
            .collect();
        let tokens = self.vision.forward(&images, trace.as_deref_mut())?;
        let per_image = self.config.vit.tokens_per_image() * self.config.llm.dim;
        let mut offset = 0;
        let prompts: Vec<PromptInput> = samples
            .iter()
            .map(|s| {
                let len = s.image_count * per_image;
                let p = PromptInput {
                    input_ids: &s.input_ids,
                    image_tokens: &tokens[offset..offset + len],
                };
                offset += len;
                p
            })
            .collect();
        let cond = self.llm.forward(&prompts, trace.as_deref_mut())?;
        let cd = self.config.cond_dim();
        let flows: Vec<FlowInput> = samples
            .iter()
            .enumerate()
            .map(|(i, s)| FlowInput {
                conditioning: &cond[i * cd..(i + 1) * cd],
                proprio: &s.proprio,
                actions: &s.actions,
                past_mask: &s.past_mask,
                noise: &s.noise,
            })
            .collect();
        self.head.sample(&flows, flow_steps, trace)
    }
}
