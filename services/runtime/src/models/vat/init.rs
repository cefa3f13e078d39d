//! Seeded VAT model folders (`vla-mesh init-model vat-tiny | vat-libero`).
//!
//! A preset writes `config.json`, `eval_config.yaml`, `dataset_statistics.json` and
//! `model.safetensors` in the layout of shared/golden/vat_tiny: the same key names and shapes
//! as the authors' two checkpoint files merged (`model.*` is the head), unused tensors
//! included, so the real strict loader runs on it. [`state_dict_shapes`] is the one list of
//! keys; the loader checks checkpoints against it too.
//!
//! - `vat-tiny`: the golden vat_tiny geometry (width 48, 4 heads, 4 built / 3 run, 2 cameras,
//!   4×7 action tokens, 30 tasks).
//! - `vat-libero`: the released LIBERO size (spec §1): SigLIP-So400m/14, width 1152, 16 heads,
//!   MLP 4304, 27 built / 26 run, 2 cameras, 8×7 action tokens; 1,281,412,791 parameters
//!   (5.1 GB in f32).
//!
//! Weights: Linear/Conv `N(0, 1/fan_in)` (the FiLM output layer 0.3× that, so γ and β stay
//! moderate), LayerNorm gains `1 + N(0, 0.02²)`, biases and the small learned tables
//! `N(0, 0.02²)`, the task embedding `N(0, 1)` as `nn.Embedding` initialises it. Each tensor is
//! generated while the file is written, so the real size never holds more than its largest
//! tensor. Statistics are plausible LIBERO-like constants, not measured ones.

use std::path::Path;

use rand::{Rng, SeedableRng};

use super::config::{
    RawEvalConfig, RawFilm, RawImageTransform, RawVatFile, RawVatModel, VatConfig, IMAGENET_MEAN,
    IMAGENET_STD,
};
use super::stats::{RawActionStats, RawDatasetStats, RawProprioStats, RawStatisticsFile};
use super::{statistics_path, weights_path, HEAD_PREFIX};
use crate::noise::normal_values;
use crate::weights::{write_safetensors_streamed, StoreAs, StreamedTensor};
use crate::{Result, RuntimeError};

/// The built-in VAT sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// The golden vat_tiny geometry.
    VatTiny,
    /// The released LIBERO model's geometry.
    VatLibero,
}

impl Preset {
    /// Parses a preset name as the CLI spells it.
    pub fn from_name(name: &str) -> Option<Preset> {
        match name {
            "vat-tiny" => Some(Preset::VatTiny),
            "vat-libero" => Some(Preset::VatLibero),
            _ => None,
        }
    }

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::VatTiny => "vat-tiny",
            Preset::VatLibero => "vat-libero",
        }
    }

    /// The preset's `config.json` and `eval_config.yaml`.
    pub fn config(self) -> (RawVatFile, RawEvalConfig) {
        // (width, heads, mlp_ratio, built, chunk)
        let (d, heads, ratio, depth, chunk) = match self {
            Preset::VatTiny => (48, 4, 2.0, 4, 4),
            Preset::VatLibero => (1152, 16, 3.7362, 27, 8),
        };
        let (end_lastlayer, action_dim, suite) = (2, 7, "libero_spatial");
        let model = RawVatModel {
            backbone_id: Some("visionaction-siglip-vit-so400m".into()),
            class_name: Some("evaluation/modeling_vat.py: VisionActionTransformer".into()),
            constructor_size_override: None,
            img_size: 224,
            patch_size: 14,
            in_chans_per_camera: Some(3),
            patches_per_camera: Some(256),
            num_cameras: 2,
            camera_order: Some(vec![
                "agentview (full_image)".into(),
                "robot0_eye_in_hand (wrist_image)".into(),
            ]),
            embed_dim: d,
            num_heads: heads,
            head_dim: Some(d / heads),
            mlp_ratio: ratio,
            mlp_hidden: Some((d as f64 * ratio).floor() as usize),
            depth_built: depth,
            end_lastlayer,
            depth_run: Some(depth - end_lastlayer + 1),
            output_block_index: Some(depth - end_lastlayer),
            qkv_bias: true,
            class_token: false,
            reg_tokens: 0,
            pre_norm: false,
            layernorm_eps: 1e-6,
            gelu: Some("erf (torch.nn.GELU approximate='none')".into()),
            film: RawFilm {
                enabled: true,
                mlp: vec![d, 4 * d, 2 * d],
                gelu: Some("erf".into()),
                gamma_first_half: true,
                formula: Some("a * (1 + gamma) + beta".into()),
            },
            num_task_embeddings: 30,
            action_chunk: chunk,
            action_dim,
            num_action_tokens: Some(chunk * action_dim),
            action_token_order: Some("step-major: token t = step*action_dim + dim".into()),
            use_proprio: false,
            use_diffusion: false,
            taskembedding_add: false,
            global_pool: Some("map (attn_pool built, never run)".into()),
            head_type: Some("L1RegressionActionHead (MLPResNet)".into()),
            head_input_dim: Some(action_dim * d),
            head_hidden_dim: d,
            head_num_resblocks: 2,
            head_output_dim: 7,
            head_layernorm_eps: 1e-5,
        };
        let file = RawVatFile {
            fixture: Some(format!("vla-mesh-init-{}", self.name())),
            source: Some("vla-mesh init-model (seeded random weights)".into()),
            model,
            image_transform: Some(RawImageTransform {
                steps: Some(vec![
                    "ToTensor (/255)".into(),
                    "Normalize(ImageNet mean/std)".into(),
                ]),
                mean: IMAGENET_MEAN.to_vec(),
                std: IMAGENET_STD.to_vec(),
            }),
            unnorm_key: Some(format!("{suite}_no_noops")),
            normalization_type: Some("BOUNDS_Q99".into()),
        };
        let eval = RawEvalConfig {
            pretrained_checkpoint: None,
            task_suite_name: Some(suite.into()),
            action_dim_input: Some(action_dim),
            action_chunk: Some(chunk),
            use_l1_regression: Some(true),
            use_diffusion: Some(false),
            use_proprio: Some(false),
            use_wrist_image: Some(true),
            only_use_wrist: Some(false),
            center_crop: Some(true),
            vit_large: Some(false),
            dino: Some(false),
            end_lastlayer: Some(end_lastlayer),
            use_film: Some(true),
            taskembedding_add: Some(false),
            baseline: Some(false),
            vat_small_factor: Some(1),
            vat_vit: Some(false),
            model_family: Some("openvla".into()),
        };
        (file, eval)
    }

    /// The resolved config of the preset.
    pub fn resolved(self) -> Result<VatConfig> {
        let (file, eval) = self.config();
        VatConfig::resolve(&file, Some(&eval))
    }
}

/// How one tensor is initialised.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Init {
    /// `N(0, std²)`.
    Normal(f32),
    /// `1 + N(0, 0.02²)`.
    Gain,
    /// `N(0, 0.02²)`.
    Small,
}

struct Spec {
    name: String,
    shape: Vec<usize>,
    init: Init,
}

#[derive(Default)]
struct Specs(Vec<Spec>);

impl Specs {
    fn push(&mut self, name: String, shape: Vec<usize>, init: Init) {
        self.0.push(Spec { name, shape, init });
    }

    fn linear(&mut self, prefix: &str, inp: usize, out: usize, gain: f32) {
        let std = gain / (inp.max(1) as f32).sqrt();
        self.push(
            format!("{prefix}.weight"),
            vec![out, inp],
            Init::Normal(std),
        );
        self.push(format!("{prefix}.bias"), vec![out], Init::Small);
    }

    fn norm(&mut self, prefix: &str, dim: usize) {
        self.push(format!("{prefix}.weight"), vec![dim], Init::Gain);
        self.push(format!("{prefix}.bias"), vec![dim], Init::Small);
    }
}

/// Every tensor of a VAT checkpoint, in the training class's key order, head last.
fn specs(cfg: &VatConfig) -> Vec<Spec> {
    let (d, h) = (cfg.dim, cfg.mlp_hidden);
    let mut s = Specs::default();
    s.push("pos_embed".into(), vec![1, cfg.patches(), d], Init::Small);
    s.push(
        "action_token".into(),
        vec![1, cfg.action_tokens(), d],
        Init::Small,
    );
    let fan_in = 3 * cfg.patch * cfg.patch;
    s.push(
        "patch_embed.proj.weight".into(),
        vec![d, 3, cfg.patch, cfg.patch],
        Init::Normal(1.0 / (fan_in as f32).sqrt()),
    );
    s.push("patch_embed.proj.bias".into(), vec![d], Init::Small);
    for i in 0..cfg.depth_built {
        let b = format!("blocks.{i}");
        s.norm(&format!("{b}.norm1_act"), d);
        s.norm(&format!("{b}.norm1_non_act"), d);
        s.linear(&format!("{b}.attn.qkv_non_act"), d, 3 * d, 1.0);
        s.linear(&format!("{b}.attn.q_act"), d, d, 1.0);
        s.linear(&format!("{b}.attn.kv_act"), d, 2 * d, 1.0);
        s.linear(&format!("{b}.attn.proj_non_act"), d, d, 1.0);
        s.linear(&format!("{b}.attn.proj_act"), d, d, 1.0);
        s.norm(&format!("{b}.norm2_act"), d);
        s.norm(&format!("{b}.norm2_non_act"), d);
        s.linear(&format!("{b}.mlp_non_act.fc1"), d, h, 1.0);
        s.linear(&format!("{b}.mlp_non_act.fc2"), h, d, 1.0);
        s.linear(&format!("{b}.mlp_act.fc1"), d, h, 1.0);
        s.linear(&format!("{b}.mlp_act.fc2"), h, d, 1.0);
        s.linear(&format!("{b}.film_modulator.0"), d, 4 * d, 1.0);
        s.linear(&format!("{b}.film_modulator.2"), 4 * d, 2 * d, 0.3);
    }
    s.push("attn_pool.latent".into(), vec![1, 1, d], Init::Small);
    s.linear("attn_pool.q", d, d, 1.0);
    s.linear("attn_pool.kv", d, 2 * d, 1.0);
    s.linear("attn_pool.proj", d, d, 1.0);
    s.norm("attn_pool.norm", d);
    s.linear("attn_pool.mlp.fc1", d, h, 1.0);
    s.linear("attn_pool.mlp.fc2", h, d, 1.0);
    s.push(
        "action_pos_embed_generator.action_embed".into(),
        vec![cfg.chunk, d],
        Init::Small,
    );
    s.push(
        "action_pos_embed_generator.dim_embed".into(),
        vec![cfg.action_dim, d],
        Init::Small,
    );
    s.push(
        "task_embedding.weight".into(),
        vec![cfg.num_tasks, d],
        Init::Normal(1.0),
    );
    s.norm("norm_non_act", d);
    s.norm("norm_act", d);
    let m = HEAD_PREFIX;
    let (hi, hh) = (cfg.head_in(), cfg.head_hidden);
    s.norm(&format!("{m}.layer_norm1"), hi);
    s.linear(&format!("{m}.fc1"), hi, hh, 1.0);
    for j in 0..cfg.head_resblocks {
        s.norm(&format!("{m}.mlp_resnet_blocks.{j}.ffn.0"), hh);
        s.linear(&format!("{m}.mlp_resnet_blocks.{j}.ffn.1"), hh, hh, 1.0);
    }
    s.norm(&format!("{m}.layer_norm2"), hh);
    s.linear(&format!("{m}.fc2"), hh, cfg.head_out, 1.0);
    s.0
}

/// Every key of a checkpoint for `cfg` with its shape (backbone keys bare, head under `model.`).
pub fn state_dict_shapes(cfg: &VatConfig) -> Vec<(String, Vec<usize>)> {
    specs(cfg).into_iter().map(|s| (s.name, s.shape)).collect()
}

/// Parameters of a preset: `(backbone, head)`, as spec §1 counts them.
pub fn parameter_count(preset: Preset) -> Result<(usize, usize)> {
    let cfg = preset.resolved()?;
    let head = format!("{HEAD_PREFIX}.");
    Ok(specs(&cfg).iter().fold((0, 0), |(bb, hd), s| {
        let n: usize = s.shape.iter().product();
        if s.name.starts_with(&head) {
            (bb, hd + n)
        } else {
            (bb + n, hd)
        }
    }))
}

/// Values of one tensor; `seed` is the tensor's own stream.
fn generate(spec: &Spec, seed: u64) -> Vec<f32> {
    let len: usize = spec.shape.iter().product();
    match spec.init {
        Init::Normal(std) => normal_values(len, 0.0, std, seed),
        Init::Gain => normal_values(len, 1.0, 0.02, seed),
        Init::Small => normal_values(len, 0.0, 0.02, seed),
    }
}

/// LIBERO-like bounds for 7-D delta-EEF actions (gripper raw in [0, 1], unmasked).
fn statistics(key: &str) -> RawStatisticsFile {
    let action = RawActionStats {
        mean: vec![0.15, 0.14, -0.16, -0.005, -0.001, -0.007, 0.53],
        std: vec![0.41, 0.34, 0.50, 0.038, 0.071, 0.078, 0.50],
        max: vec![0.9375, 0.9375, 0.9375, 0.20, 0.34, 0.37, 1.0],
        min: vec![-0.9375, -0.9375, -0.9375, -0.19, -0.37, -0.36, 0.0],
        q01: vec![-0.74, -0.66, -0.9375, -0.11, -0.16, -0.19, 0.0],
        q99: vec![0.9375, 0.87, 0.9375, 0.13, 0.17, 0.31, 1.0],
        mask: Some(vec![true, true, true, true, true, true, false]),
    };
    let proprio = RawProprioStats {
        mean: vec![-0.02, 0.11, 1.06, 3.0, -0.02, -0.12, 0.028, -0.028],
        std: vec![0.10, 0.15, 0.074, 0.13, 0.45, 0.33, 0.014, 0.014],
        max: vec![0.17, 0.35, 1.28, 3.27, 2.65, 1.12, 0.043, 0.001],
        min: vec![-0.48, -0.33, 0.91, -3.13, -1.58, -1.62, -0.001, -0.042],
        q01: vec![-0.35, -0.26, 0.92, 2.25, -1.41, -1.12, 0.001, -0.040],
        q99: vec![0.13, 0.32, 1.23, 3.23, 1.85, 0.65, 0.041, -0.001],
    };
    let mut file = RawStatisticsFile::new();
    file.insert(
        key.to_owned(),
        RawDatasetStats {
            action,
            proprio: Some(proprio),
            num_transitions: Some(52_000),
            num_trajectories: Some(430),
        },
    );
    file
}

/// Writes a seeded model folder in f32.
pub fn write_model(preset: Preset, seed: u64, out: &Path) -> Result<()> {
    write_model_with(preset, seed, out, StoreAs::F32, &|_| {})
}

/// Writes a seeded model folder; `progress` gets the number of weights written so far.
pub fn write_model_with(
    preset: Preset,
    seed: u64,
    out: &Path,
    store: StoreAs,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<()> {
    let (file, eval) = preset.config();
    let cfg = VatConfig::resolve(&file, Some(&eval))?;
    let write_err = |path: &Path, e: String| RuntimeError::Write {
        path: path.to_owned(),
        message: e,
    };
    std::fs::create_dir_all(out).map_err(|e| write_err(out, e.to_string()))?;
    let key = cfg.unnorm_key.clone().unwrap_or_else(|| "dataset".into());
    let texts = [
        (
            out.join("config.json"),
            serde_json::to_string_pretty(&file).map_err(|e| e.to_string()),
        ),
        (
            out.join("eval_config.yaml"),
            serde_yaml::to_string(&eval).map_err(|e| e.to_string()),
        ),
        (
            statistics_path(out),
            serde_json::to_string_pretty(&statistics(&key)).map_err(|e| e.to_string()),
        ),
    ];
    for (path, text) in texts {
        let text = text.map_err(|e| write_err(&path, e))?;
        std::fs::write(&path, text).map_err(|e| write_err(&path, e.to_string()))?;
    }
    let specs = specs(&cfg);
    let mut seeds = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let tensors: Vec<StreamedTensor> = specs
        .iter()
        .map(|spec| {
            let seed = seeds.random();
            StreamedTensor {
                name: spec.name.clone(),
                shape: spec.shape.clone(),
                make: Box::new(move || generate(spec, seed)),
            }
        })
        .collect();
    write_safetensors_streamed(&weights_path(out), &tensors, store, progress)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_libero_preset_has_the_spec_parameter_counts() {
        // spec §1: backbone 1,269,434,288; head 11,978,503.
        assert_eq!(
            parameter_count(Preset::VatLibero).unwrap(),
            (1_269_434_288, 11_978_503)
        );
        let cfg = Preset::VatLibero.resolved().unwrap();
        assert_eq!(
            (cfg.depth_built, cfg.depth_run, cfg.mlp_hidden),
            (27, 26, 4304)
        );
        assert_eq!(state_dict_shapes(&cfg).len(), 834 + 16);
    }
}
