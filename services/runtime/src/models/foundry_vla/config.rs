//! Foundry-VLA configuration, read straight from vla_foundry's own files.
//!
//! Two layers, as in candle's Llama: the `Raw*` structs mirror `config.yaml` (a
//! `TrainExperimentParams`) and its sibling `vlm_config_model.yaml` (the backbone's
//! `VLMParams`) key for key, with vla_foundry's field names (`vla_foundry/params/
//! model_params.py` at commit 515b045); [`FoundryVlaConfig::resolve`] checks them and returns the
//! complete, validated config the model is built from. Every size, flag and count comes from the
//! files; nothing is hard-coded to one model size. Keys the runtime does not need are ignored;
//! values it does need but cannot honour (another norm type, another FFN, qk-norm, a non-flow
//! scheduler) are errors that name the field.
//!
//! The init-model presets write the same structs back, so a generated model folder has exactly
//! the layout of a published one.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Result, RuntimeError};

/// `vit:` of vlm_config_model.yaml (vla_foundry `ViTParams`).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawVit {
    /// Token width.
    pub hidden_dim: usize,
    /// Square input size in pixels.
    pub img_size: usize,
    /// MLP hidden width.
    pub inter_dim: usize,
    /// LayerNorm epsilon.
    pub ln_eps: f64,
    /// Attention heads.
    pub n_heads: usize,
    /// Blocks.
    pub n_layers: usize,
    /// Square patch size.
    pub patch_size: usize,
    /// Space-to-depth factor before the projector.
    pub projector_pixel_shuffle_factor: usize,
    /// Whether a CLS token is prepended (unsupported: the Foundry presets have none).
    #[serde(default)]
    pub cls_flag: bool,
    /// Architecture tag.
    #[serde(default = "default_vit_type", rename = "type")]
    pub kind: String,
}

fn default_vit_type() -> String {
    "vit".into()
}

/// `transformer:` blocks (vla_foundry `TransformerParams`), used by both the LLM and the head.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawTransformer {
    /// Residual width.
    pub hidden_dim: usize,
    /// Attention heads (no GQA in the native transformer).
    pub n_heads: usize,
    /// Blocks.
    pub n_layers: usize,
    /// LayerNorm epsilon.
    pub norm_eps: f64,
    /// Must be `default_layer_norm`.
    pub norm_type: String,
    /// Must be `swiglu`.
    pub ffn_type: String,
    /// Must be `rotary`.
    pub positional_embedding_type: String,
    /// LayerNorm on the input embeddings.
    #[serde(default)]
    pub post_embed_norm: bool,
    /// Must be false.
    #[serde(default)]
    pub qk_norm: bool,
    /// Causal self-attention.
    pub is_causal: bool,
    /// Token vocabulary (the base vocab for the LLM; 0 or unused for the head).
    pub vocab_size: usize,
    /// Longest sequence the model was built for.
    pub max_seq_len: usize,
    /// Must be false.
    #[serde(default)]
    pub weight_tying: bool,
    /// Architecture tag.
    #[serde(default = "default_transformer_type", rename = "type")]
    pub kind: String,
}

fn default_transformer_type() -> String {
    "transformer".into()
}

/// vlm_config_model.yaml (vla_foundry `VLMParams`).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawVlm {
    /// Id of the `<image>` placeholder token.
    pub image_token_id: i64,
    /// The LLM.
    pub transformer: RawTransformer,
    /// The vision encoder.
    pub vit: RawVit,
    /// Architecture tag, `vlm`.
    #[serde(rename = "type")]
    pub kind: String,
}

/// `model.noise_scheduler:`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawNoiseScheduler {
    /// `[lo, hi]` the sampler clamps to after every step.
    pub clamp_range: Vec<f32>,
    /// Training timesteps (the time-embedding table's rows).
    pub num_timesteps: usize,
}

/// `model.vision_language_backbone:`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawBackbone {
    /// How many of the LLM's last layers condition the head.
    pub num_vlm_layers_to_use: usize,
    /// Must be `vlm_foundry_backbone`.
    #[serde(rename = "type")]
    pub kind: String,
}

/// `model:` of config.yaml (vla_foundry `DiffusionPolicyParams`).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawDiffusionPolicy {
    /// Action width per timestep.
    pub action_dim: usize,
    /// Proprioception width per timestep.
    pub proprioception_dim: usize,
    /// `add` or `concat`.
    pub diffusion_step_conditioning: String,
    /// Sampler settings.
    pub noise_scheduler: RawNoiseScheduler,
    /// The action head.
    pub transformer: RawTransformer,
    /// The VLM backbone wrapper.
    pub vision_language_backbone: RawBackbone,
    /// Must be true: only flow matching works at inference.
    pub use_flow_matching_scheduler: bool,
    /// Must be `diffusion_policy`.
    #[serde(rename = "type")]
    pub kind: String,
}

/// The parts of `data:` the model needs (the full `RoboticsDataParams` lives in vla-policy).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawModelData {
    /// Camera images per sample, timestep-major then camera.
    pub image_names: Vec<String>,
    /// Past timesteps in the action window.
    pub lowdim_past_timesteps: usize,
    /// Future timesteps in the action window.
    pub lowdim_future_timesteps: usize,
    /// Image tokens per image after the shuffle, when stated.
    #[serde(default)]
    pub img_num_tokens: Option<usize>,
}

/// `hparams:` (only the precision matters at inference).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawHparams {
    /// `float32` or `amp_bf16`.
    pub precision: String,
}

/// `ema:`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawEma {
    /// Whether `checkpoints/ema_N.pt` holds the weights to serve.
    pub enabled: bool,
}

/// config.yaml (vla_foundry `TrainExperimentParams`), the parts inference reads.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawExperiment {
    /// The policy.
    pub model: RawDiffusionPolicy,
    /// Data layout.
    pub data: RawModelData,
    /// Training hyperparameters.
    #[serde(default)]
    pub hparams: Option<RawHparams>,
    /// EMA settings.
    #[serde(default)]
    pub ema: Option<RawEma>,
    /// Experiment name.
    #[serde(default)]
    pub name: Option<String>,
}

/// Validated ViT geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct VitConfig {
    /// Token width.
    pub dim: usize,
    /// Blocks.
    pub layers: usize,
    /// Heads.
    pub heads: usize,
    /// MLP width.
    pub mlp_dim: usize,
    /// Patch size.
    pub patch: usize,
    /// Input size.
    pub img_size: usize,
    /// LayerNorm epsilon.
    pub eps: f64,
    /// Pixel-shuffle factor.
    pub shuffle: usize,
}

impl VitConfig {
    /// Patches per image.
    pub fn patches(&self) -> usize {
        (self.img_size / self.patch).pow(2)
    }

    /// Image tokens per image after the shuffle.
    pub fn tokens_per_image(&self) -> usize {
        self.patches() / (self.shuffle * self.shuffle)
    }
}

/// Validated transformer geometry (LLM or action head).
#[derive(Clone, Debug, PartialEq)]
pub struct TransformerConfig {
    /// Residual width.
    pub dim: usize,
    /// Blocks.
    pub layers: usize,
    /// Heads.
    pub heads: usize,
    /// SwiGLU hidden width.
    pub ffn_dim: usize,
    /// LayerNorm epsilon.
    pub eps: f64,
    /// Causal attention.
    pub causal: bool,
    /// LayerNorm on input embeddings.
    pub post_embed_norm: bool,
    /// Vocabulary rows of the stored `embeddings`/`output` tensors.
    pub vocab_rows: usize,
}

impl TransformerConfig {
    /// Width of one head.
    pub fn head_dim(&self) -> usize {
        self.dim / self.heads
    }
}

/// How the timestep meets the backbone conditioning.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepConditioning {
    /// One token: `condition_encode(cond + time)`.
    Add,
    /// Two tokens: `condition_encode(time)`, `condition_encode(cond)`.
    Concat,
}

/// The complete, validated Foundry-VLA configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct FoundryVlaConfig {
    /// Vision encoder.
    pub vit: VitConfig,
    /// LLM backbone.
    pub llm: TransformerConfig,
    /// Action head.
    pub head: TransformerConfig,
    /// `<image>` token id.
    pub image_token_id: i64,
    /// Base vocabulary; the action token's id equals it.
    pub base_vocab: usize,
    /// LLM layers whose last-position outputs condition the head.
    pub cond_layers: usize,
    /// Add or concat.
    pub conditioning: StepConditioning,
    /// Sampler clamp range.
    pub clamp: (f32, f32),
    /// Time-embedding rows.
    pub num_timesteps: usize,
    /// Action width.
    pub action_dim: usize,
    /// Proprioception width.
    pub proprio_dim: usize,
    /// Past timesteps.
    pub past: usize,
    /// Future timesteps.
    pub future: usize,
    /// Images per sample.
    pub images_per_sample: usize,
    /// Whether EMA weights are the ones to serve.
    pub ema_enabled: bool,
    /// The training precision (`float32`, `amp_bf16`).
    pub precision: String,
}

impl FoundryVlaConfig {
    /// Action window length `past + 1 + future`.
    pub fn horizon(&self) -> usize {
        self.past + 1 + self.future
    }

    /// Proprioception tokens `past + 1`.
    pub fn proprio_steps(&self) -> usize {
        self.past + 1
    }

    /// Width of the backbone conditioning vector.
    pub fn cond_dim(&self) -> usize {
        self.llm.dim * self.cond_layers
    }

    /// Conditioning tokens in the head's sequence.
    pub fn cond_tokens(&self) -> usize {
        match self.conditioning {
            StepConditioning::Add => 1,
            StepConditioning::Concat => 2,
        }
    }

    /// Head sequence length.
    pub fn head_seq_len(&self) -> usize {
        self.cond_tokens() + self.proprio_steps() + self.horizon()
    }

    /// The action token's id.
    pub fn action_token_id(&self) -> i64 {
        self.base_vocab as i64
    }

    /// Reads `dir/config.yaml` and `dir/vlm_config_model.yaml`.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let experiment: RawExperiment = read_yaml(&dir.join("config.yaml"))?;
        let vlm: RawVlm = read_yaml(&dir.join("vlm_config_model.yaml"))?;
        Self::resolve(&experiment, &vlm)
    }

    /// Checks the raw files and builds the config.
    pub fn resolve(exp: &RawExperiment, vlm: &RawVlm) -> Result<Self> {
        let m = &exp.model;
        expect_eq("model.type", &m.kind, "diffusion_policy")?;
        expect_eq(
            "model.vision_language_backbone.type",
            &m.vision_language_backbone.kind,
            "vlm_foundry_backbone",
        )?;
        expect_eq("type (vlm_config_model.yaml)", &vlm.kind, "vlm")?;
        if !m.use_flow_matching_scheduler {
            return Err(RuntimeError::config(
                "model.use_flow_matching_scheduler",
                "only flow matching works at inference (the DDPM step takes no step size)",
            ));
        }
        let vit = resolve_vit(&vlm.vit)?;
        let llm = resolve_transformer("transformer (vlm_config_model.yaml)", &vlm.transformer, 1)?;
        let head = resolve_transformer("model.transformer", &m.transformer, 0)?;
        if !llm.causal {
            return Err(RuntimeError::config(
                "transformer.is_causal (vlm_config_model.yaml)",
                "the LLM backbone must be causal",
            ));
        }
        let conditioning = match m.diffusion_step_conditioning.as_str() {
            "add" => StepConditioning::Add,
            "concat" => StepConditioning::Concat,
            other => {
                return Err(RuntimeError::config(
                    "model.diffusion_step_conditioning",
                    format!("expected `add` or `concat`, got `{other}`"),
                ))
            }
        };
        let k = m.vision_language_backbone.num_vlm_layers_to_use;
        if k == 0 || k > llm.layers {
            return Err(RuntimeError::config(
                "model.vision_language_backbone.num_vlm_layers_to_use",
                format!("must be in 1..={} (the LLM's layers), got {k}", llm.layers),
            ));
        }
        let clamp = match m.noise_scheduler.clamp_range.as_slice() {
            [lo, hi] if lo.is_finite() && hi.is_finite() && lo < hi => (*lo, *hi),
            other => {
                return Err(RuntimeError::config(
                    "model.noise_scheduler.clamp_range",
                    format!("expected [lo, hi] with lo < hi, got {other:?}"),
                ))
            }
        };
        let num_timesteps = m.noise_scheduler.num_timesteps;
        if num_timesteps < 2 {
            return Err(RuntimeError::config(
                "model.noise_scheduler.num_timesteps",
                format!("must be at least 2, got {num_timesteps}"),
            ));
        }
        positive("model.action_dim", m.action_dim)?;
        positive("model.proprioception_dim", m.proprioception_dim)?;
        let images_per_sample = exp.data.image_names.len();
        positive("data.image_names (count)", images_per_sample)?;
        if let Some(stated) = exp.data.img_num_tokens {
            if stated != vit.tokens_per_image() {
                return Err(RuntimeError::config(
                    "data.img_num_tokens",
                    format!(
                        "says {stated}, but the ViT geometry gives {} tokens per image",
                        vit.tokens_per_image()
                    ),
                ));
            }
        }
        if vlm.image_token_id < 0 || vlm.image_token_id as usize >= vlm.transformer.vocab_size {
            return Err(RuntimeError::config(
                "image_token_id (vlm_config_model.yaml)",
                format!(
                    "must be inside the base vocab 0..{}, got {}",
                    vlm.transformer.vocab_size, vlm.image_token_id
                ),
            ));
        }
        Ok(FoundryVlaConfig {
            vit,
            base_vocab: vlm.transformer.vocab_size,
            llm,
            head,
            image_token_id: vlm.image_token_id,
            cond_layers: k,
            conditioning,
            clamp,
            num_timesteps,
            action_dim: m.action_dim,
            proprio_dim: m.proprioception_dim,
            past: exp.data.lowdim_past_timesteps,
            future: exp.data.lowdim_future_timesteps,
            images_per_sample,
            ema_enabled: exp.ema.as_ref().is_some_and(|e| e.enabled),
            precision: exp
                .hparams
                .as_ref()
                .map_or_else(|| "float32".to_owned(), |h| h.precision.clone()),
        })
    }
}

/// Parses a YAML file into `T`, naming the file on failure.
pub fn read_yaml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|source| RuntimeError::Io {
        path: path.to_owned(),
        source,
    })?;
    serde_yaml::from_str(&text).map_err(|e| RuntimeError::ConfigParse {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

fn expect_eq(field: &str, got: &str, want: &str) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(RuntimeError::config(
            field,
            format!("expected `{want}`, got `{got}` (not supported by this runtime)"),
        ))
    }
}

fn positive(field: &str, value: usize) -> Result<()> {
    if value == 0 {
        Err(RuntimeError::config(field, "must be positive, got 0"))
    } else {
        Ok(())
    }
}

fn resolve_vit(v: &RawVit) -> Result<VitConfig> {
    expect_eq("vit.type", &v.kind, "vit")?;
    for (field, value) in [
        ("vit.hidden_dim", v.hidden_dim),
        ("vit.n_heads", v.n_heads),
        ("vit.n_layers", v.n_layers),
        ("vit.inter_dim", v.inter_dim),
        ("vit.patch_size", v.patch_size),
        ("vit.img_size", v.img_size),
        (
            "vit.projector_pixel_shuffle_factor",
            v.projector_pixel_shuffle_factor,
        ),
    ] {
        positive(field, value)?;
    }
    if v.cls_flag {
        return Err(RuntimeError::config(
            "vit.cls_flag",
            "a CLS token is not supported",
        ));
    }
    if !v.hidden_dim.is_multiple_of(v.n_heads) {
        return Err(RuntimeError::config(
            "vit.n_heads",
            format!("{} heads do not divide width {}", v.n_heads, v.hidden_dim),
        ));
    }
    if !v.img_size.is_multiple_of(v.patch_size) {
        return Err(RuntimeError::config(
            "vit.patch_size",
            format!(
                "patch {} does not divide image size {}",
                v.patch_size, v.img_size
            ),
        ));
    }
    let grid = v.img_size / v.patch_size;
    if !grid.is_multiple_of(v.projector_pixel_shuffle_factor) {
        return Err(RuntimeError::config(
            "vit.projector_pixel_shuffle_factor",
            format!(
                "factor {} does not divide the {grid}×{grid} patch grid",
                v.projector_pixel_shuffle_factor
            ),
        ));
    }
    if !(v.ln_eps > 0.0 && v.ln_eps < 1.0) {
        return Err(RuntimeError::config(
            "vit.ln_eps",
            format!("must be in (0, 1), got {}", v.ln_eps),
        ));
    }
    Ok(VitConfig {
        dim: v.hidden_dim,
        layers: v.n_layers,
        heads: v.n_heads,
        mlp_dim: v.inter_dim,
        patch: v.patch_size,
        img_size: v.img_size,
        eps: v.ln_eps,
        shuffle: v.projector_pixel_shuffle_factor,
    })
}

/// vla_foundry's SwiGLU width: `256·⌈⌊8h/3⌋ / 256⌉`.
pub fn swiglu_hidden(dim: usize) -> usize {
    let raw = 8 * dim / 3;
    raw.div_ceil(256) * 256
}

fn resolve_transformer(
    section: &str,
    t: &RawTransformer,
    extra_vocab_rows: usize,
) -> Result<TransformerConfig> {
    let field = |name: &str| format!("{section}.{name}");
    expect_eq(&field("type"), &t.kind, "transformer")?;
    expect_eq(&field("norm_type"), &t.norm_type, "default_layer_norm")?;
    expect_eq(&field("ffn_type"), &t.ffn_type, "swiglu")?;
    expect_eq(
        &field("positional_embedding_type"),
        &t.positional_embedding_type,
        "rotary",
    )?;
    if t.qk_norm {
        return Err(RuntimeError::config(
            field("qk_norm"),
            "qk-norm is not supported",
        ));
    }
    if t.weight_tying {
        return Err(RuntimeError::config(
            field("weight_tying"),
            "weight tying is not supported",
        ));
    }
    positive(&field("hidden_dim"), t.hidden_dim)?;
    positive(&field("n_heads"), t.n_heads)?;
    positive(&field("n_layers"), t.n_layers)?;
    if !t.hidden_dim.is_multiple_of(t.n_heads) || !(t.hidden_dim / t.n_heads).is_multiple_of(2) {
        return Err(RuntimeError::config(
            field("n_heads"),
            format!(
                "{} heads must divide width {} into even head widths (RoPE rotates halves)",
                t.n_heads, t.hidden_dim
            ),
        ));
    }
    if !(t.norm_eps > 0.0 && t.norm_eps < 1.0) {
        return Err(RuntimeError::config(
            field("norm_eps"),
            format!("must be in (0, 1), got {}", t.norm_eps),
        ));
    }
    Ok(TransformerConfig {
        dim: t.hidden_dim,
        layers: t.n_layers,
        heads: t.n_heads,
        ffn_dim: swiglu_hidden(t.hidden_dim),
        eps: t.norm_eps,
        causal: t.is_causal,
        post_embed_norm: t.post_embed_norm,
        vocab_rows: if t.vocab_size == 0 {
            0
        } else {
            t.vocab_size + extra_vocab_rows
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn swiglu_width_follows_the_reference_rounding() {
        assert_eq!(swiglu_hidden(2048), 5632);
        assert_eq!(swiglu_hidden(1024), 2816);
        assert_eq!(swiglu_hidden(64), 256);
    }
}
