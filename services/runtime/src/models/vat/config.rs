//! VAT configuration, read from the model folder's `config.json` and `eval_config.yaml`.
//!
//! The authors' checkpoint folder carries no architecture file: the sizes live in the
//! `VisionActionTransformer` constructor (`evaluation/modeling_vat.py`, sellerbubble/V_A_T at
//! f34b283) and the run flags in `GenerateConfig` (`evaluation/run_libero_eval.py`). A model
//! folder served here therefore states them in the layout of shared/golden/vat_tiny:
//!
//! - `config.json`: [`RawVatFile`], whose `model` object ([`RawVatModel`]) names every size key
//!   for key as that fixture does (embed_dim, depth_built, end_lastlayer, film.mlp, head_*, …);
//! - `eval_config.yaml` (optional): [`RawEvalConfig`], the `GenerateConfig` flags as
//!   `eval_libero.sh` sets them; its `task_suite_name` picks the instruction table and the
//!   un-normalisation key.
//!
//! [`VatConfig::resolve`] checks both and returns the typed, complete config the model is built
//! from. Redundant keys (head_dim, depth_run, mlp_hidden, head_input_dim, …) are optional but
//! must agree when present; variants the released LIBERO scripts leave off (proprio, diffusion,
//! taskembedding_add, CLS/register tokens, another GELU) are errors naming the field. Defaults
//! exist only where the reference has the same one (spec §1, §3.2, §11). The geometry limits
//! of spec §12 (256 patches per camera, 1–3 cameras) are enforced because the reference raises
//! outside them, so no real checkpoint can have another geometry.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Result, RuntimeError};

/// Largest config or statistics file read (they are a few kilobytes; this stops a wrong path
/// from pulling a checkpoint into memory as text).
pub const MAX_CONFIG_BYTES: u64 = 4 << 20;

/// The ImageNet mean timm falls back to for a module without `pretrained_cfg` (spec §3.2).
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// The ImageNet std of the same fallback.
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// The size override handed to the constructor (`config.json → model.constructor_size_override`).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawSizeOverride {
    /// Width.
    pub embed_dim: usize,
    /// Blocks built.
    pub depth: usize,
    /// Heads.
    pub num_heads: usize,
    /// MLP hidden width over the width.
    pub mlp_ratio: f64,
}

/// `model.film`: the per-block FiLM MLP.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawFilm {
    /// Must be true (`use_film`); taskembedding_add is not supported.
    pub enabled: bool,
    /// Layer widths `[D, 4D, 2D]`.
    pub mlp: Vec<usize>,
    /// Activation between the two layers; must be the erf form.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gelu: Option<String>,
    /// Whether γ is the first half of the output (it is in the reference).
    #[serde(default = "yes")]
    pub gamma_first_half: bool,
    /// Human-readable formula, `a * (1 + gamma) + beta`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub formula: Option<String>,
}

fn yes() -> bool {
    true
}

/// `config.json → model`: the architecture, key for key as shared/golden/vat_tiny states it.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawVatModel {
    /// Backbone id, e.g. `visionaction-siglip-vit-so400m`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone_id: Option<String>,
    /// The reference class (descriptive).
    #[serde(default, rename = "class", skip_serializing_if = "Option::is_none")]
    pub class_name: Option<String>,
    /// Sizes passed to the constructor, when they were overridden.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub constructor_size_override: Option<RawSizeOverride>,
    /// Square input side in pixels.
    pub img_size: usize,
    /// Square patch side.
    pub patch_size: usize,
    /// Channels per camera (3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub in_chans_per_camera: Option<usize>,
    /// Patches per camera, `(img/patch)²`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patches_per_camera: Option<usize>,
    /// Cameras per request, concatenated on the channel axis.
    pub num_cameras: usize,
    /// Camera names in order (descriptive).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_order: Option<Vec<String>>,
    /// Token width D.
    pub embed_dim: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// D / heads.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_dim: Option<usize>,
    /// MLP hidden width over D; the hidden width is `int(D · ratio)` as timm computes it.
    pub mlp_ratio: f64,
    /// The MLP hidden width, when stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mlp_hidden: Option<usize>,
    /// Blocks in the checkpoint.
    pub depth_built: usize,
    /// The forward stops after block `depth_built − end_lastlayer`.
    pub end_lastlayer: usize,
    /// Blocks that run, when stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_run: Option<usize>,
    /// Index of the last block run, when stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub output_block_index: Option<usize>,
    /// Bias on qkv (true in the reference).
    #[serde(default = "yes")]
    pub qkv_bias: bool,
    /// Must be false.
    #[serde(default)]
    pub class_token: bool,
    /// Must be 0.
    #[serde(default)]
    pub reg_tokens: usize,
    /// Must be false.
    #[serde(default)]
    pub pre_norm: bool,
    /// Epsilon of every backbone LayerNorm.
    pub layernorm_eps: f64,
    /// GELU kind; must be the erf form.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gelu: Option<String>,
    /// The FiLM MLP.
    pub film: RawFilm,
    /// Rows of the task-embedding table.
    pub num_task_embeddings: usize,
    /// Action steps per chunk.
    pub action_chunk: usize,
    /// Action tokens per step.
    pub action_dim: usize,
    /// `action_chunk · action_dim`, when stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_action_tokens: Option<usize>,
    /// Must be step-major.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_token_order: Option<String>,
    /// Must be false.
    #[serde(default)]
    pub use_proprio: bool,
    /// Must be false.
    #[serde(default)]
    pub use_diffusion: bool,
    /// Must be false.
    #[serde(default)]
    pub taskembedding_add: bool,
    /// Pooling head (built, never run; descriptive).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub global_pool: Option<String>,
    /// Head class; must be the L1 regression head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_type: Option<String>,
    /// `action_dim · D`, when stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub head_input_dim: Option<usize>,
    /// Hidden width of the MLP-ResNet head.
    pub head_hidden_dim: usize,
    /// Residual blocks of the head.
    pub head_num_resblocks: usize,
    /// Output width of the head (7, a module constant in the reference).
    pub head_output_dim: usize,
    /// Epsilon of every head LayerNorm (1e-5).
    pub head_layernorm_eps: f64,
}

/// `config.json → image_transform`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawImageTransform {
    /// The torchvision chain, in words.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<Vec<String>>,
    /// Per-channel mean after `/255`.
    pub mean: Vec<f64>,
    /// Per-channel std.
    pub std: Vec<f64>,
}

/// `config.json` of a VAT model folder.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct RawVatFile {
    /// Fixture or run name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fixture: Option<String>,
    /// Where the weights came from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// The architecture.
    pub model: RawVatModel,
    /// Pixel normalisation; ImageNet mean/std when absent, as timm falls back to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_transform: Option<RawImageTransform>,
    /// Key of dataset_statistics.json used to un-normalise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unnorm_key: Option<String>,
    /// Must be `BOUNDS_Q99`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalization_type: Option<String>,
}

/// `eval_config.yaml`: `GenerateConfig` flags of `run_libero_eval.py`.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
pub struct RawEvalConfig {
    /// Checkpoint folder (descriptive).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pretrained_checkpoint: Option<String>,
    /// LIBERO suite: picks the instruction table and `<suite>_no_noops` statistics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_suite_name: Option<String>,
    /// Action dimension the head was built for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_dim_input: Option<usize>,
    /// Steps per chunk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_chunk: Option<usize>,
    /// Must be true when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_l1_regression: Option<bool>,
    /// Must be false when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_diffusion: Option<bool>,
    /// Must be false when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_proprio: Option<bool>,
    /// Adds the wrist camera.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_wrist_image: Option<bool>,
    /// Only the wrist camera.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub only_use_wrist: Option<bool>,
    /// Client-side 90% crop (not part of the model).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center_crop: Option<bool>,
    /// Must be false when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vit_large: Option<bool>,
    /// Must be false when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dino: Option<bool>,
    /// Must agree with `model.end_lastlayer`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end_lastlayer: Option<usize>,
    /// Must be true when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_film: Option<bool>,
    /// Must be false when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub taskembedding_add: Option<bool>,
    /// Must be false when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baseline: Option<bool>,
    /// Must be 1 when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vat_small_factor: Option<usize>,
    /// Must be false when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vat_vit: Option<bool>,
    /// `openvla`: the gripper post-processing of spec §9.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_family: Option<String>,
}

/// The complete, validated VAT configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct VatConfig {
    /// Token width D.
    pub dim: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP hidden width of both streams.
    pub mlp_hidden: usize,
    /// Blocks in the checkpoint.
    pub depth_built: usize,
    /// Blocks that run (`depth_built − end_lastlayer + 1`).
    pub depth_run: usize,
    /// Input side in pixels.
    pub img_size: usize,
    /// Patch side.
    pub patch: usize,
    /// Cameras per request.
    pub cameras: usize,
    /// Backbone LayerNorm epsilon.
    pub eps: f64,
    /// FiLM hidden width (4D).
    pub film_hidden: usize,
    /// Task-embedding rows.
    pub num_tasks: usize,
    /// Steps per chunk.
    pub chunk: usize,
    /// Action tokens per step.
    pub action_dim: usize,
    /// Head hidden width.
    pub head_hidden: usize,
    /// Head residual blocks.
    pub head_resblocks: usize,
    /// Head output width per step.
    pub head_out: usize,
    /// Head LayerNorm epsilon.
    pub head_eps: f64,
    /// Pixel normalisation mean per channel.
    pub pixel_mean: [f32; 3],
    /// Pixel normalisation std per channel.
    pub pixel_std: [f32; 3],
    /// The statistics key to un-normalise with, when the folder says.
    pub unnorm_key: Option<String>,
    /// The LIBERO suite, when eval_config.yaml names one.
    pub task_suite: Option<String>,
}

impl VatConfig {
    /// Width of one head.
    pub fn head_dim(&self) -> usize {
        self.dim / self.heads
    }

    /// Patches per camera.
    pub fn patches(&self) -> usize {
        (self.img_size / self.patch).pow(2)
    }

    /// Visual tokens per request.
    pub fn visual_tokens(&self) -> usize {
        self.cameras * self.patches()
    }

    /// Action tokens per request (`chunk · action_dim`).
    pub fn action_tokens(&self) -> usize {
        self.chunk * self.action_dim
    }

    /// Sequence length entering each block (`A + C·P`).
    pub fn seq_len(&self) -> usize {
        self.action_tokens() + self.visual_tokens()
    }

    /// Width of the head's input rows (`action_dim · D`).
    pub fn head_in(&self) -> usize {
        self.action_dim * self.dim
    }

    /// Reads `dir/config.json` and, when present, `dir/eval_config.yaml`.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let raw: RawVatFile = read_json(&dir.join("config.json"))?;
        let eval_path = dir.join("eval_config.yaml");
        let eval = if eval_path.is_file() {
            Some(read_yaml(&eval_path)?)
        } else {
            None
        };
        Self::resolve(&raw, eval.as_ref())
    }

    /// Checks the raw files and builds the config.
    pub fn resolve(raw: &RawVatFile, eval: Option<&RawEvalConfig>) -> Result<Self> {
        let m = &raw.model;
        let f = |name: &str| format!("model.{name}");
        for (name, value) in [
            ("embed_dim", m.embed_dim),
            ("num_heads", m.num_heads),
            ("img_size", m.img_size),
            ("patch_size", m.patch_size),
            ("depth_built", m.depth_built),
            ("num_task_embeddings", m.num_task_embeddings),
            ("action_chunk", m.action_chunk),
            ("action_dim", m.action_dim),
            ("head_hidden_dim", m.head_hidden_dim),
            ("head_output_dim", m.head_output_dim),
        ] {
            if value == 0 {
                return Err(RuntimeError::config(f(name), "must be positive, got 0"));
            }
        }
        if !m.embed_dim.is_multiple_of(m.num_heads) {
            return Err(RuntimeError::config(
                f("num_heads"),
                format!("{} heads do not divide width {}", m.num_heads, m.embed_dim),
            ));
        }
        let head_dim = m.embed_dim / m.num_heads;
        agree(&f("head_dim"), m.head_dim, head_dim)?;
        if !(m.mlp_ratio.is_finite() && m.mlp_ratio > 0.0) {
            return Err(RuntimeError::config(
                f("mlp_ratio"),
                format!("must be a positive number, got {}", m.mlp_ratio),
            ));
        }
        // timm: `int(embed_dim * mlp_ratio)`, a float64 product truncated.
        let mlp_hidden = (m.embed_dim as f64 * m.mlp_ratio).floor() as usize;
        if mlp_hidden == 0 {
            return Err(RuntimeError::config(
                f("mlp_ratio"),
                format!("gives an empty MLP at width {}", m.embed_dim),
            ));
        }
        agree(&f("mlp_hidden"), m.mlp_hidden, mlp_hidden)?;
        if m.end_lastlayer == 0 || m.end_lastlayer > m.depth_built {
            return Err(RuntimeError::config(
                f("end_lastlayer"),
                format!(
                    "must be in 1..={} (depth_built), got {}",
                    m.depth_built, m.end_lastlayer
                ),
            ));
        }
        let depth_run = m.depth_built - m.end_lastlayer + 1;
        agree(&f("depth_run"), m.depth_run, depth_run)?;
        agree(
            &f("output_block_index"),
            m.output_block_index,
            depth_run - 1,
        )?;
        if let Some(o) = &m.constructor_size_override {
            agree(
                &f("constructor_size_override.embed_dim"),
                Some(o.embed_dim),
                m.embed_dim,
            )?;
            agree(
                &f("constructor_size_override.depth"),
                Some(o.depth),
                m.depth_built,
            )?;
            agree(
                &f("constructor_size_override.num_heads"),
                Some(o.num_heads),
                m.num_heads,
            )?;
            if o.mlp_ratio != m.mlp_ratio {
                return Err(RuntimeError::config(
                    f("constructor_size_override.mlp_ratio"),
                    format!("is {}, but model.mlp_ratio is {}", o.mlp_ratio, m.mlp_ratio),
                ));
            }
        }
        if !m.img_size.is_multiple_of(m.patch_size) {
            return Err(RuntimeError::config(
                f("patch_size"),
                format!(
                    "patch {} does not divide image size {}",
                    m.patch_size, m.img_size
                ),
            ));
        }
        let patches = (m.img_size / m.patch_size).pow(2);
        agree(&f("patches_per_camera"), m.patches_per_camera, patches)?;
        if patches != 256 {
            return Err(RuntimeError::config(
                f("img_size"),
                format!(
                    "the reference attention accepts only 256 patches per camera \
                     (224/14; spec §12), this geometry gives {patches}"
                ),
            ));
        }
        if !(1..=3).contains(&m.num_cameras) {
            return Err(RuntimeError::config(
                f("num_cameras"),
                format!(
                    "the reference handles 1 to 3 cameras (spec §12), got {}",
                    m.num_cameras
                ),
            ));
        }
        agree(&f("in_chans_per_camera"), m.in_chans_per_camera, 3)?;
        for (name, bad, why) in [
            ("qkv_bias", !m.qkv_bias, "must be true"),
            ("class_token", m.class_token, "a CLS token is not supported"),
            (
                "reg_tokens",
                m.reg_tokens != 0,
                "register tokens are not supported",
            ),
            ("pre_norm", m.pre_norm, "a pre-norm is not supported"),
            (
                "use_proprio",
                m.use_proprio,
                "the proprio token is not supported",
            ),
            (
                "use_diffusion",
                m.use_diffusion,
                "the diffusion head is not supported",
            ),
            (
                "taskembedding_add",
                m.taskembedding_add,
                "only FiLM task conditioning is supported",
            ),
            ("film.enabled", !m.film.enabled, "FiLM must be enabled"),
            (
                "film.gamma_first_half",
                !m.film.gamma_first_half,
                "the reference takes γ from the first half",
            ),
        ] {
            if bad {
                return Err(RuntimeError::config(f(name), why));
            }
        }
        for (name, value) in [("gelu", &m.gelu), ("film.gelu", &m.film.gelu)] {
            if let Some(g) = value {
                if !g.starts_with("erf") {
                    return Err(RuntimeError::config(
                        f(name),
                        format!("only the exact erf GELU is supported, got `{g}`"),
                    ));
                }
            }
        }
        if let Some(order) = &m.action_token_order {
            if !order.starts_with("step-major") {
                return Err(RuntimeError::config(
                    f("action_token_order"),
                    format!("only step-major action tokens are supported, got `{order}`"),
                ));
            }
        }
        if let Some(head) = &m.head_type {
            if !head.starts_with("L1RegressionActionHead") {
                return Err(RuntimeError::config(
                    f("head_type"),
                    format!("only L1RegressionActionHead is supported, got `{head}`"),
                ));
            }
        }
        let d = m.embed_dim;
        if m.film.mlp != [d, 4 * d, 2 * d] {
            return Err(RuntimeError::config(
                f("film.mlp"),
                format!("expected [{d}, {}, {}], got {:?}", 4 * d, 2 * d, m.film.mlp),
            ));
        }
        let tokens = m.action_chunk * m.action_dim;
        agree(&f("num_action_tokens"), m.num_action_tokens, tokens)?;
        agree(&f("head_input_dim"), m.head_input_dim, m.action_dim * d)?;
        for (name, eps) in [
            ("layernorm_eps", m.layernorm_eps),
            ("head_layernorm_eps", m.head_layernorm_eps),
        ] {
            if !(eps > 0.0 && eps < 1.0) {
                return Err(RuntimeError::config(
                    f(name),
                    format!("must be in (0, 1), got {eps}"),
                ));
            }
        }
        let (pixel_mean, pixel_std) = resolve_transform(raw.image_transform.as_ref())?;
        if let Some(kind) = &raw.normalization_type {
            if kind != "BOUNDS_Q99" {
                return Err(RuntimeError::config(
                    "normalization_type",
                    format!("only BOUNDS_Q99 is supported, got `{kind}`"),
                ));
            }
        }
        let mut task_suite = None;
        if let Some(e) = eval {
            check_eval(e, m)?;
            task_suite = e.task_suite_name.clone();
        }
        let unnorm_key = raw
            .unnorm_key
            .clone()
            .or_else(|| task_suite.as_ref().map(|s| format!("{s}_no_noops")));
        Ok(VatConfig {
            dim: d,
            heads: m.num_heads,
            mlp_hidden,
            depth_built: m.depth_built,
            depth_run,
            img_size: m.img_size,
            patch: m.patch_size,
            cameras: m.num_cameras,
            eps: m.layernorm_eps,
            film_hidden: 4 * d,
            num_tasks: m.num_task_embeddings,
            chunk: m.action_chunk,
            action_dim: m.action_dim,
            head_hidden: m.head_hidden_dim,
            head_resblocks: m.head_num_resblocks,
            head_out: m.head_output_dim,
            head_eps: m.head_layernorm_eps,
            pixel_mean,
            pixel_std,
            unnorm_key,
            task_suite,
        })
    }
}

fn agree(field: &str, stated: Option<usize>, derived: usize) -> Result<()> {
    match stated {
        Some(v) if v != derived => Err(RuntimeError::config(
            field,
            format!("says {v}, but the other sizes give {derived}"),
        )),
        _ => Ok(()),
    }
}

fn resolve_transform(t: Option<&RawImageTransform>) -> Result<([f32; 3], [f32; 3])> {
    let (mean, std) = match t {
        Some(t) => (t.mean.as_slice(), t.std.as_slice()),
        None => (&IMAGENET_MEAN[..], &IMAGENET_STD[..]),
    };
    let three = |name: &str, v: &[f64], positive: bool| -> Result<[f32; 3]> {
        match v {
            [a, b, c]
                if [a, b, c]
                    .iter()
                    .all(|x| x.is_finite() && (!positive || **x > 0.0)) =>
            {
                Ok([*a as f32, *b as f32, *c as f32])
            }
            other => Err(RuntimeError::config(
                format!("image_transform.{name}"),
                format!("expected 3 finite values (std > 0), got {other:?}"),
            )),
        }
    };
    Ok((three("mean", mean, false)?, three("std", std, true)?))
}

fn check_eval(e: &RawEvalConfig, m: &RawVatModel) -> Result<()> {
    let f = |name: &str| format!("{name} (eval_config.yaml)");
    agree(&f("action_chunk"), e.action_chunk, m.action_chunk)?;
    agree(&f("action_dim_input"), e.action_dim_input, m.action_dim)?;
    agree(&f("end_lastlayer"), e.end_lastlayer, m.end_lastlayer)?;
    agree(&f("vat_small_factor"), e.vat_small_factor, 1)?;
    for (name, value, want) in [
        ("use_l1_regression", e.use_l1_regression, true),
        ("use_diffusion", e.use_diffusion, false),
        ("use_proprio", e.use_proprio, false),
        ("vit_large", e.vit_large, false),
        ("dino", e.dino, false),
        ("use_film", e.use_film, true),
        ("taskembedding_add", e.taskembedding_add, false),
        ("baseline", e.baseline, false),
        ("vat_vit", e.vat_vit, false),
    ] {
        if value.is_some_and(|v| v != want) {
            return Err(RuntimeError::config(
                f(name),
                format!("must be {want} for the served variant"),
            ));
        }
    }
    if let Some(wrist) = e.use_wrist_image {
        let cams = if e.only_use_wrist == Some(true) {
            1
        } else if wrist {
            2
        } else {
            1
        };
        agree(
            &f("use_wrist_image / only_use_wrist (cameras)"),
            Some(cams),
            m.num_cameras,
        )?;
    }
    Ok(())
}

/// Reads a small text file, refusing anything over [`MAX_CONFIG_BYTES`] before reading it.
pub fn read_small_text(path: &Path) -> Result<String> {
    let io = |source| RuntimeError::Io {
        path: path.to_owned(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_CONFIG_BYTES {
        return Err(RuntimeError::ConfigParse {
            path: path.to_owned(),
            message: format!("{len} bytes is over the {MAX_CONFIG_BYTES}-byte limit"),
        });
    }
    std::fs::read_to_string(path).map_err(io)
}

/// Parses a JSON file into `T`, naming the file on failure.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = read_small_text(path)?;
    serde_json::from_str(&text).map_err(|e| RuntimeError::ConfigParse {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

/// Parses a YAML file into `T`, naming the file on failure.
pub fn read_yaml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = read_small_text(path)?;
    serde_yaml::from_str(&text).map_err(|e| RuntimeError::ConfigParse {
        path: path.to_owned(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> RawVatFile {
        serde_json::from_value(serde_json::json!({
            "model": {
                "img_size": 224, "patch_size": 14, "num_cameras": 2,
                "embed_dim": 48, "num_heads": 4, "mlp_ratio": 2.0,
                "depth_built": 4, "end_lastlayer": 2, "layernorm_eps": 1e-6,
                "film": {"enabled": true, "mlp": [48, 192, 96]},
                "num_task_embeddings": 30, "action_chunk": 4, "action_dim": 7,
                "head_hidden_dim": 48, "head_num_resblocks": 2, "head_output_dim": 7,
                "head_layernorm_eps": 1e-5
            }
        }))
        .unwrap()
    }

    #[test]
    fn minimal_config_resolves_with_reference_defaults() {
        let cfg = VatConfig::resolve(&tiny(), None).unwrap();
        assert_eq!((cfg.depth_run, cfg.mlp_hidden, cfg.seq_len()), (3, 96, 540));
        assert_eq!(cfg.pixel_mean, [0.485, 0.456, 0.406]);
        assert_eq!(cfg.unnorm_key, None);
    }

    #[test]
    fn so400m_mlp_width_truncates_like_timm() {
        let mut raw = tiny();
        raw.model.embed_dim = 1152;
        raw.model.num_heads = 16;
        raw.model.mlp_ratio = 3.7362;
        raw.model.film.mlp = vec![1152, 4608, 2304];
        assert_eq!(VatConfig::resolve(&raw, None).unwrap().mlp_hidden, 4304);
    }

    #[test]
    fn inconsistent_or_unsupported_fields_are_named() {
        let mut raw = tiny();
        raw.model.depth_run = Some(4);
        let err = VatConfig::resolve(&raw, None).unwrap_err();
        assert!(
            matches!(err, RuntimeError::Config { ref field, .. } if field == "model.depth_run")
        );
        let mut raw = tiny();
        raw.model.taskembedding_add = true;
        let err = VatConfig::resolve(&raw, None).unwrap_err();
        assert!(
            matches!(err, RuntimeError::Config { ref field, .. } if field == "model.taskembedding_add")
        );
        let mut raw = tiny();
        raw.model.num_cameras = 4;
        let err = VatConfig::resolve(&raw, None).unwrap_err();
        assert!(
            matches!(err, RuntimeError::Config { ref field, .. } if field == "model.num_cameras")
        );
        let eval = RawEvalConfig {
            end_lastlayer: Some(1),
            ..Default::default()
        };
        let err = VatConfig::resolve(&tiny(), Some(&eval)).unwrap_err();
        assert!(matches!(err, RuntimeError::Config { ref field, .. }
            if field == "end_lastlayer (eval_config.yaml)"));
    }

    #[test]
    fn the_suite_name_gives_the_unnormalisation_key() {
        let eval = RawEvalConfig {
            task_suite_name: Some("libero_10".into()),
            ..Default::default()
        };
        let cfg = VatConfig::resolve(&tiny(), Some(&eval)).unwrap();
        assert_eq!(cfg.unnorm_key.as_deref(), Some("libero_10_no_noops"));
    }
}
