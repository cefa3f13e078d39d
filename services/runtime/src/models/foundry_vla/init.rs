//! Randomly initialised Foundry-VLA model folders (`vla-mesh init-model`).
//!
//! A preset writes `config.yaml`, `vlm_config_model.yaml` and `model.safetensors` in exactly the
//! layout of a published vla_foundry model (same key set, same shapes, the same unused tensors),
//! so demos, tests and benchmarks run the real loading code without a download. Weights are
//! seeded: linear and conv weights `N(0, 1/fan_in)` (activations keep their scale through deep
//! stacks, unlike PyTorch's std-0.02 default), LayerNorm gains near 1 and biases near 0, the
//! time table initialised sinusoidally as vla_foundry does, RoPE `inv_freq` the standard table.
//!
//! Tensors are generated one at a time while the file is written, so the 1.7B preset (7.4 GB in
//! f32) never holds more than its largest tensor in memory.

use std::path::Path;

use rand::{Rng, SeedableRng};

use super::config::{
    RawBackbone, RawDiffusionPolicy, RawEma, RawExperiment, RawHparams, RawModelData,
    RawNoiseScheduler, RawTransformer, RawVit, RawVlm,
};
use super::{weights_path, FoundryVlaConfig, BACKBONE_PREFIX};
use crate::noise::normal_values;
use crate::weights::{write_safetensors_streamed, StoreAs, StreamedTensor};
use crate::{Result, RuntimeError};

/// The built-in model sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// The golden `tiny_add_causal` geometry: a few hundred thousand weights, for tests and the
    /// embedded demo mesh.
    Tiny,
    /// Foundry-VLA-1.7B's sizes (shared/spec/foundry-vla.md §1): ViT 768×12, LLM 2048×24,
    /// head 1024×24, 8 images, 20-d actions.
    FoundryVla1_7b,
}

impl Preset {
    /// Parses a preset name as the CLI spells it.
    pub fn from_name(name: &str) -> Option<Preset> {
        match name {
            "tiny" => Some(Preset::Tiny),
            "foundry-vla-1.7b" => Some(Preset::FoundryVla1_7b),
            _ => None,
        }
    }

    /// The preset's config files.
    pub fn config(self) -> (RawExperiment, RawVlm) {
        let t = |dim, heads, layers, vocab, max_seq_len, causal| RawTransformer {
            hidden_dim: dim,
            n_heads: heads,
            n_layers: layers,
            norm_eps: 1e-5,
            norm_type: "default_layer_norm".into(),
            ffn_type: "swiglu".into(),
            positional_embedding_type: "rotary".into(),
            post_embed_norm: false,
            qk_norm: false,
            is_causal: causal,
            vocab_size: vocab,
            max_seq_len,
            weight_tying: false,
            kind: "transformer".into(),
        };
        let (vit, llm, head, image_token_id, tokens) = match self {
            Preset::Tiny => (
                (32, 2, 2, 64, 56, 2),
                t(64, 4, 4, 300, 256, true),
                t(32, 2, 2, 0, 64, true),
                256,
                4,
            ),
            Preset::FoundryVla1_7b => (
                (768, 12, 12, 3072, 224, 2),
                t(2048, 16, 24, 49280, 2048, true),
                t(1024, 16, 24, 0, 64, true),
                49190,
                64,
            ),
        };
        let (vit_dim, vit_heads, vit_layers, inter, img, shuffle) = vit;
        let vlm = RawVlm {
            image_token_id,
            transformer: llm,
            vit: RawVit {
                hidden_dim: vit_dim,
                img_size: img,
                inter_dim: inter,
                ln_eps: 1e-6,
                n_heads: vit_heads,
                n_layers: vit_layers,
                patch_size: 14,
                projector_pixel_shuffle_factor: shuffle,
                cls_flag: false,
                kind: "vit".into(),
            },
            kind: "vlm".into(),
        };
        let cameras = [
            "scene_right_0",
            "scene_left_0",
            "wrist_left_plus",
            "wrist_right_minus",
        ];
        let image_names = ["t-1", "t0"]
            .iter()
            .flat_map(|t| cameras.iter().map(move |c| format!("{c}_{t}")))
            .collect();
        let experiment = RawExperiment {
            model: RawDiffusionPolicy {
                action_dim: 20,
                proprioception_dim: 18,
                diffusion_step_conditioning: "add".into(),
                noise_scheduler: RawNoiseScheduler {
                    clamp_range: vec![-1.5, 1.5],
                    num_timesteps: 1000,
                },
                transformer: head,
                vision_language_backbone: RawBackbone {
                    num_vlm_layers_to_use: 4,
                    kind: "vlm_foundry_backbone".into(),
                },
                use_flow_matching_scheduler: true,
                kind: "diffusion_policy".into(),
            },
            data: RawModelData {
                image_names,
                lowdim_past_timesteps: 2,
                lowdim_future_timesteps: 8,
                img_num_tokens: Some(tokens),
            },
            hparams: Some(RawHparams {
                precision: "amp_bf16".into(),
            }),
            ema: Some(RawEma { enabled: false }),
            name: Some(format!("vla-mesh-init-{}", self.name())),
        };
        (experiment, vlm)
    }

    /// The CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Tiny => "tiny",
            Preset::FoundryVla1_7b => "foundry-vla-1.7b",
        }
    }
}

/// How one tensor is initialised.
#[derive(Clone, Copy, Debug)]
enum Init {
    /// `N(0, std²)`.
    Normal(f32),
    /// `1 + N(0, 0.02²)`: a LayerNorm gain.
    Gain,
    /// `N(0, 0.02²)`: a bias.
    Bias,
    /// RoPE `10000^(−2j/d)`.
    InvFreq,
    /// vla_foundry's sinusoidal frequencies `exp(−ln(10⁴)·j/(half − 1))`.
    SinusoidFreqs,
    /// Row `t` = `[sin(t·f), cos(t·f)]` with the frequencies above.
    TimeTable,
}

struct Spec {
    name: String,
    shape: Vec<usize>,
    init: Init,
}

fn push(specs: &mut Vec<Spec>, name: String, shape: Vec<usize>, init: Init) {
    specs.push(Spec { name, shape, init });
}

fn linear(specs: &mut Vec<Spec>, prefix: &str, inp: usize, out: usize, bias: bool) {
    let std = 1.0 / (inp.max(1) as f32).sqrt();
    push(
        specs,
        format!("{prefix}.weight"),
        vec![out, inp],
        Init::Normal(std),
    );
    if bias {
        push(specs, format!("{prefix}.bias"), vec![out], Init::Bias);
    }
}

fn norm(specs: &mut Vec<Spec>, prefix: &str, dim: usize) {
    push(specs, format!("{prefix}.weight"), vec![dim], Init::Gain);
    push(specs, format!("{prefix}.bias"), vec![dim], Init::Bias);
}

fn transformer(specs: &mut Vec<Spec>, prefix: &str, t: &super::config::TransformerConfig) {
    push(
        specs,
        format!("{prefix}.embeddings.weight"),
        vec![t.vocab_rows, t.dim],
        Init::Normal(0.02),
    );
    if t.post_embed_norm {
        norm(specs, &format!("{prefix}.post_embed_norm"), t.dim);
    }
    for i in 0..t.layers {
        let l = format!("{prefix}.layers.{i}");
        linear(
            specs,
            &format!("{l}.attention.in_proj"),
            t.dim,
            3 * t.dim,
            false,
        );
        linear(
            specs,
            &format!("{l}.attention.out_proj"),
            t.dim,
            t.dim,
            false,
        );
        push(
            specs,
            format!("{l}.attention.pos_embed.inv_freq"),
            vec![t.head_dim() / 2],
            Init::InvFreq,
        );
        linear(
            specs,
            &format!("{l}.feed_forward.w12"),
            t.dim,
            2 * t.ffn_dim,
            false,
        );
        linear(
            specs,
            &format!("{l}.feed_forward.w3"),
            t.ffn_dim,
            t.dim,
            false,
        );
        norm(specs, &format!("{l}.attention_norm"), t.dim);
        norm(specs, &format!("{l}.ffn_norm"), t.dim);
    }
    norm(specs, &format!("{prefix}.norm"), t.dim);
    push(
        specs,
        format!("{prefix}.output.weight"),
        vec![t.vocab_rows, t.dim],
        Init::Normal(0.02),
    );
}

/// Every tensor of a Foundry-VLA state dict, in vla_foundry's order.
fn state_dict_specs(cfg: &FoundryVlaConfig) -> Vec<Spec> {
    let mut s = Vec::new();
    let v = &cfg.vit;
    let vit = format!("{BACKBONE_PREFIX}.vit");
    let std_pe = 0.02;
    push(
        &mut s,
        format!("{vit}.patch_embedding.position_embedding"),
        vec![1, v.patches(), v.dim],
        Init::Normal(std_pe),
    );
    let fan_in = 3 * v.patch * v.patch;
    push(
        &mut s,
        format!("{vit}.patch_embedding.conv.weight"),
        vec![v.dim, 3, v.patch, v.patch],
        Init::Normal(1.0 / (fan_in as f32).sqrt()),
    );
    push(
        &mut s,
        format!("{vit}.patch_embedding.conv.bias"),
        vec![v.dim],
        Init::Bias,
    );
    for i in 0..v.layers {
        let b = format!("{vit}.blocks.{i}");
        norm(&mut s, &format!("{b}.ln1"), v.dim);
        linear(
            &mut s,
            &format!("{b}.attn.qkv_proj"),
            v.dim,
            3 * v.dim,
            true,
        );
        linear(&mut s, &format!("{b}.attn.out_proj"), v.dim, v.dim, true);
        norm(&mut s, &format!("{b}.ln2"), v.dim);
        linear(&mut s, &format!("{b}.mlp.fc1"), v.dim, v.mlp_dim, true);
        linear(&mut s, &format!("{b}.mlp.fc2"), v.mlp_dim, v.dim, true);
    }
    norm(&mut s, &format!("{vit}.layer_norm"), v.dim);
    transformer(&mut s, &format!("{BACKBONE_PREFIX}.transformer"), &cfg.llm);
    linear(
        &mut s,
        &format!("{BACKBONE_PREFIX}.projection.proj"),
        v.dim * v.shuffle * v.shuffle,
        cfg.llm.dim,
        false,
    );
    transformer(&mut s, "transformer", &cfg.head);
    let cond = cfg.cond_dim();
    push(
        &mut s,
        "time_encoding.weight".into(),
        vec![cfg.num_timesteps, cond],
        Init::TimeTable,
    );
    push(
        &mut s,
        "sinusoidal_position_embeddings.emb".into(),
        vec![cond / 2],
        Init::SinusoidFreqs,
    );
    let dh = cfg.head.dim;
    linear(&mut s, "output_layer", dh, cfg.action_dim, true);
    linear(&mut s, "action_encode", cfg.action_dim, dh, true);
    linear(&mut s, "condition_encode", cond, dh, true);
    linear(&mut s, "proprioception_encode", cfg.proprio_dim, dh, true);
    s
}

fn sinusoid_freqs(half: usize) -> Vec<f32> {
    let denom = (half.max(2) - 1) as f32;
    (0..half)
        .map(|j| (-(10000f32.ln()) * j as f32 / denom).exp())
        .collect()
}

/// Values of one tensor; `seed` is the tensor's own stream.
fn generate(spec: &Spec, seed: u64) -> Vec<f32> {
    let len: usize = spec.shape.iter().product();
    match spec.init {
        Init::Normal(std) => normal_values(len, 0.0, std, seed),
        Init::Gain => normal_values(len, 1.0, 0.02, seed),
        Init::Bias => normal_values(len, 0.0, 0.02, seed),
        Init::InvFreq => {
            let d = 2 * len;
            (0..len)
                .map(|j| 1.0 / 10000f32.powf((2 * j) as f32 / d as f32))
                .collect()
        }
        Init::SinusoidFreqs => sinusoid_freqs(len),
        Init::TimeTable => {
            let (rows, width) = (spec.shape[0], spec.shape[1]);
            let freqs = sinusoid_freqs(width / 2);
            (0..rows)
                .flat_map(|t| {
                    let angles: Vec<f32> = freqs.iter().map(|f| t as f32 * f).collect();
                    let sines: Vec<f32> = angles.iter().map(|a| a.sin()).collect();
                    let cosines: Vec<f32> = angles.iter().map(|a| a.cos()).collect();
                    sines.into_iter().chain(cosines)
                })
                .collect()
        }
    }
}

/// Learned parameters of a preset, buffers (`inv_freq`, the sinusoid frequencies) excluded:
/// the convention of the spec's parameter table.
pub fn parameter_count(preset: Preset) -> Result<usize> {
    let (exp, vlm) = preset.config();
    let cfg = FoundryVlaConfig::resolve(&exp, &vlm)?;
    Ok(state_dict_specs(&cfg)
        .iter()
        .filter(|s| !matches!(s.init, Init::InvFreq | Init::SinusoidFreqs))
        .map(|s| s.shape.iter().product::<usize>())
        .sum())
}

/// Every value a preset writes, buffers included (for progress bars).
pub fn element_count(preset: Preset) -> Result<usize> {
    let (exp, vlm) = preset.config();
    let cfg = FoundryVlaConfig::resolve(&exp, &vlm)?;
    Ok(state_dict_specs(&cfg)
        .iter()
        .map(|s| s.shape.iter().product::<usize>())
        .sum())
}

/// Writes a randomly initialised model folder. `progress` is called with the number of weights
/// written so far.
pub fn write_model(
    preset: Preset,
    seed: u64,
    out: &Path,
    store: StoreAs,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<()> {
    let (experiment, vlm) = preset.config();
    let cfg = FoundryVlaConfig::resolve(&experiment, &vlm)?;
    let write_err = |path: &Path, e: String| RuntimeError::Write {
        path: path.to_owned(),
        message: e,
    };
    std::fs::create_dir_all(out).map_err(|e| write_err(out, e.to_string()))?;
    for (name, text) in [
        ("config.yaml", serde_yaml::to_string(&experiment)),
        ("vlm_config_model.yaml", serde_yaml::to_string(&vlm)),
    ] {
        let path = out.join(name);
        let text = text.map_err(|e| write_err(&path, e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| write_err(&path, e.to_string()))?;
    }
    let specs = state_dict_specs(&cfg);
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

/// A SmolVLM2-style prompt for `images` images: `<|im_start|>User:`, per image
/// `<fake_token_around_image><global-img>` + the image tokens + `<fake_token_around_image>`, then
/// `instruction_tokens` text tokens and `<end_of_utterance>\n`. Ids other than the image token
/// are stand-ins inside the config's vocabulary (the tiny vocab's layout of the golden sets when
/// it fits); the action token is not included. Used by the simulated fleet and benchmarks.
pub fn demo_prompt(
    cfg: &FoundryVlaConfig,
    images: usize,
    instruction_tokens: usize,
    seed: u64,
) -> Vec<i64> {
    let image = cfg.image_token_id;
    let (fake, global, end, im_start, user, newline) = if cfg.base_vocab == 300 {
        (257, 258, 259, 1, [17, 42], 11)
    } else {
        let top = cfg.base_vocab as i64;
        (image - 1, image - 2, top - 1, 1, [2, 3], 4)
    };
    let mut ids = vec![im_start, user[0], user[1]];
    for _ in 0..images {
        ids.extend([fake, global]);
        ids.extend(std::iter::repeat_n(image, cfg.vit.tokens_per_image()));
        ids.push(fake);
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let text_hi = (cfg.base_vocab as i64).min(image).max(13);
    ids.extend((0..instruction_tokens).map(|_| rng.random_range(12..text_hi)));
    ids.extend([end, newline]);
    ids
}
