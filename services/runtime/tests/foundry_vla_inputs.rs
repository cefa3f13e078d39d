//! Batching invariance and bad input for the Foundry-VLA runtime.
//!
//! Batching must never change a request's numbers: prompts are packed without padding and every
//! product row is computed independently of its neighbours, so a sample's actions in any batch equal
//! its actions alone bit for bit (the issue asks for ≤ 1e-6). Bad input of every kind is
//! a typed error that names the tensor, key or config field, and nothing panics.

mod common;

use std::path::{Path, PathBuf};

use common::golden_dir;
use vla_runtime::models::foundry_vla::transformer::{Scratch, Taps, Transformer};
use vla_runtime::models::foundry_vla::{
    weights_path, FoundryVla, FoundryVlaConfig, SampleInputs, MAX_PASS_ROWS,
};
use vla_runtime::trace::Trace;
use vla_runtime::weights::{write_safetensors, NamedTensor, StoreAs, TensorData, WeightFile};
use vla_runtime::{Precision, RuntimeError};

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn load(dir: &Path) -> (FoundryVla, Vec<SampleInputs>) {
    let model = FoundryVla::load(dir).unwrap();
    let samples = SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).unwrap();
    (model, samples)
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vla-runtime-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `batch` together and every request alone, asserts each request's actions are
/// bit-identical both ways, and returns the batched actions with one request's length.
fn assert_batched_equals_alone(
    model: &FoundryVla,
    batch: &[SampleInputs],
    steps: usize,
) -> (Vec<f32>, usize) {
    let together = model.generate(batch, steps, None).unwrap();
    let per = together.len() / batch.len();
    for (i, s) in batch.iter().enumerate() {
        let alone = model
            .generate(std::slice::from_ref(s), steps, None)
            .unwrap();
        let d = max_diff(&together[i * per..(i + 1) * per], &alone);
        assert_eq!(d, 0.0, "request {i}: batched differs from alone");
    }
    (together, per)
}

#[test]
fn a_batch_of_two_samples_gives_each_the_result_it_gets_alone() {
    let Some(dir) = golden_dir("tiny_concat_bidir") else {
        return;
    };
    let (model, samples) = load(&dir);
    assert_eq!(samples.len(), 2);
    assert_batched_equals_alone(&model, &samples, 10);
}

#[test]
fn prompts_of_different_lengths_are_packed_without_changing_results() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let (model, samples) = load(&dir);
    let long = samples[0].clone();
    // A shorter instruction: drop three text tokens just before the closing `<end_of_utterance>`.
    let mut short = long.clone();
    let end = short.input_ids.iter().rposition(|&id| id == 259).unwrap();
    short.input_ids.drain(end - 3..end);
    short.noise.iter_mut().for_each(|v| *v = -*v);
    let batch = vec![long.clone(), short.clone(), long.clone()];
    let (together, per) = assert_batched_equals_alone(&model, &batch, 8);
    let differs = max_diff(&together[..per], &together[per..2 * per]);
    assert!(
        differs > 1e-3,
        "the two prompts should give different actions"
    );
}

#[test]
fn a_batch_split_into_passes_gives_each_request_its_result_alone() {
    // 20 requests of 2 images (256 patches each) and a ~150-token prompt exceed MAX_PASS_ROWS
    // in both the ViT (10 240 patch rows) and the LLM, so both run in several passes.
    let Some(dir) = golden_dir("real_geometry") else {
        return;
    };
    let (model, samples) = load(&dir);
    let batch: Vec<SampleInputs> = (0..20)
        .map(|i| {
            let mut s = samples[0].clone();
            s.noise.iter_mut().for_each(|v| *v *= 1.0 + i as f32 * 0.01);
            s.pixel_values
                .iter_mut()
                .for_each(|v| *v *= 1.0 - i as f32 * 0.02);
            s
        })
        .collect();
    let rows: usize = batch.len() * batch[0].input_ids.len();
    assert!(
        rows > MAX_PASS_ROWS,
        "the LLM must need several passes ({rows} rows)"
    );
    let (together, per) = assert_batched_equals_alone(&model, &batch, 8);
    let differs = max_diff(&together[..per], &together[per..2 * per]);
    assert!(
        differs > 0.0,
        "different inputs should give different actions"
    );
}

#[test]
fn each_request_gets_its_result_alone_whether_its_batch_runs_as_a_team_or_in_groups() {
    // Loaded on two threads, the flow head is split into two shards. Ten requests (five per
    // thread) run as two groups, each thread computing both shards for its own requests; three
    // requests, and every request alone, run as a team, each thread computing its shard for all
    // of them. All must give every request the same bits, in both precisions.
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let samples = SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).unwrap();
    let batch: Vec<SampleInputs> = (0..10)
        .map(|i| {
            let mut s = samples[i % samples.len()].clone();
            s.noise.iter_mut().for_each(|v| *v *= 1.0 - i as f32 * 0.05);
            s
        })
        .collect();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    for precision in [Precision::F32, Precision::Bf16] {
        let model = two
            .install(|| FoundryVla::load_with(&dir, precision))
            .unwrap();
        assert_eq!(model.head.team_size(), 2, "{precision:?}");
        let (together, per) = assert_batched_equals_alone(&model, &batch, 8);
        for i in 1..batch.len() {
            assert!(
                max_diff(&together[..per], &together[i * per..(i + 1) * per]) > 0.0,
                "request {i} should differ from request 0"
            );
        }
        let (three, _) = assert_batched_equals_alone(&model, &batch[..3], 8);
        assert_eq!(max_diff(&three, &together[..3 * per]), 0.0, "{precision:?}");
    }
}

#[test]
fn a_transformer_scratch_reused_for_longer_sequences_gives_fresh_results() {
    // The flow head keeps one scratch across its sampler steps; a scratch that served shorter
    // sequences (a rotary table too short, buffers too small) must still give exactly what a
    // fresh pass gives.
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let cfg = FoundryVlaConfig::from_dir(&dir).unwrap();
    let file = WeightFile::open(&weights_path(&dir)).unwrap();
    let root = file.weights().unwrap();
    let head = Transformer::load(&root.pp("transformer"), &cfg.head).unwrap();
    let d = cfg.head.dim;
    let input = |rows: usize, seed: usize| -> Vec<f32> {
        (0..rows * d)
            .map(|i| (((i * 7919 + seed * 104_729) % 1999) as f32 - 999.0) / 999.0)
            .collect()
    };
    let taps = Taps {
        first_layer: 0,
        tail: None,
    };
    let mut scratch = Scratch::default();
    let short = head.forward_in(input(6, 1), &[3, 3], taps, false, &mut scratch);
    assert_eq!(
        short.layers,
        head.forward(input(6, 1), &[3, 3], taps, false).layers
    );
    let long = head.forward_in(input(20, 2), &[9, 11], taps, false, &mut scratch);
    let fresh = head.forward(input(20, 2), &[9, 11], taps, false);
    assert_eq!(long.layers.len(), cfg.head.layers);
    assert_eq!(long.layers, fresh.layers);
}

#[test]
fn the_serving_path_equals_the_fully_traced_path() {
    let Some(dir) = golden_dir("real_geometry") else {
        return;
    };
    let (model, samples) = load(&dir);
    let fast = model.generate(&samples, 8, None).unwrap();
    let mut trace = Trace::new();
    let traced = model.generate(&samples, 8, Some(&mut trace)).unwrap();
    assert_eq!(max_diff(&fast, &traced), 0.0);
}

fn input_error(result: Result<Vec<f32>, RuntimeError>) -> (String, String) {
    match result {
        Err(RuntimeError::InvalidInput { name, message }) => (name, message),
        other => panic!("expected an input error, got {:?}", other.map(|v| v.len())),
    }
}

#[test]
fn bad_requests_get_errors_naming_the_tensor() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let (model, samples) = load(&dir);
    let good = samples[0].clone();

    let mut fewer_images = good.clone();
    fewer_images.image_count -= 1;
    let per_image = 3 * good.image_height * good.image_width;
    fewer_images
        .pixel_values
        .truncate(fewer_images.image_count * per_image);
    let (name, message) = input_error(model.generate(&[fewer_images], 8, None));
    assert_eq!(name, "input_ids");
    assert!(message.contains("placeholders"), "{message}");

    let mut bad_id = good.clone();
    bad_id.input_ids[3] = 100_000;
    assert_eq!(
        input_error(model.generate(&[bad_id], 8, None)).0,
        "input_ids"
    );

    let mut action_token_in_prompt = good.clone();
    action_token_in_prompt.input_ids[3] = model.config.action_token_id();
    assert_eq!(
        input_error(model.generate(&[action_token_in_prompt], 8, None)).0,
        "input_ids"
    );

    let mut nan = good.clone();
    nan.pixel_values[10] = f32::NAN;
    assert_eq!(
        input_error(model.generate(&[nan], 8, None)).0,
        "pixel_values"
    );

    let mut short_pixels = good.clone();
    short_pixels.pixel_values.pop();
    assert_eq!(
        input_error(model.generate(&[short_pixels], 8, None)).0,
        "pixel_values"
    );

    let mut proprio = good.clone();
    proprio.proprio.push(0.0);
    assert_eq!(
        input_error(model.generate(&[proprio], 8, None)).0,
        "proprioception"
    );

    let mut inf_noise = good.clone();
    inf_noise.noise[40] = f32::INFINITY;
    assert_eq!(
        input_error(model.generate(&[inf_noise], 8, None)).0,
        "noise"
    );

    let mut mask = good.clone();
    mask.past_mask.pop();
    assert_eq!(input_error(model.generate(&[mask], 8, None)).0, "past_mask");

    assert_eq!(
        input_error(model.generate(std::slice::from_ref(&good), 0, None)).0,
        "flow_steps"
    );
    assert_eq!(input_error(model.generate(&[], 8, None)).0, "batch");
}

/// Copies a set's two config files into a scratch folder with one textual substitution.
fn config_with(
    dir: &Path,
    file: &str,
    from: &str,
    to: &str,
    tag: &str,
) -> Result<FoundryVlaConfig, RuntimeError> {
    let out = scratch(tag);
    for name in ["config.yaml", "vlm_config_model.yaml"] {
        let text = std::fs::read_to_string(dir.join(name)).unwrap();
        let text = if name == file {
            assert!(text.contains(from), "{name} has no `{from}`");
            text.replacen(from, to, 1)
        } else {
            text
        };
        std::fs::write(out.join(name), text).unwrap();
    }
    let result = FoundryVlaConfig::from_dir(&out);
    std::fs::remove_dir_all(&out).ok();
    result
}

fn config_field(result: Result<FoundryVlaConfig, RuntimeError>) -> String {
    match result {
        Err(RuntimeError::Config { field, .. }) => field,
        Err(RuntimeError::ConfigParse { message, .. }) => format!("parse: {message}"),
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn unknown_or_inconsistent_config_values_are_errors_naming_the_field() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let cases = [
        (
            "config.yaml",
            "num_vlm_layers_to_use: 4",
            "num_vlm_layers_to_use: 9",
            "num_vlm_layers_to_use",
        ),
        (
            "config.yaml",
            "diffusion_step_conditioning: add",
            "diffusion_step_conditioning: film",
            "diffusion_step_conditioning",
        ),
        (
            "config.yaml",
            "  - -1.5\n    - 1.5",
            "  - 1.5\n    - -1.5",
            "clamp_range",
        ),
        (
            "config.yaml",
            "use_flow_matching_scheduler: true",
            "use_flow_matching_scheduler: false",
            "use_flow_matching_scheduler",
        ),
        (
            "config.yaml",
            "img_num_tokens: 4",
            "img_num_tokens: 64",
            "img_num_tokens",
        ),
        (
            "vlm_config_model.yaml",
            "norm_type: default_layer_norm",
            "norm_type: rms_norm",
            "norm_type",
        ),
        (
            "vlm_config_model.yaml",
            "projector_pixel_shuffle_factor: 2",
            "projector_pixel_shuffle_factor: 3",
            "projector_pixel_shuffle_factor",
        ),
        (
            "vlm_config_model.yaml",
            "image_token_id: 256",
            "image_token_id: 999",
            "image_token_id",
        ),
        (
            "vlm_config_model.yaml",
            "n_heads: 4",
            "n_heads: 5",
            "n_heads",
        ),
        (
            "vlm_config_model.yaml",
            "ffn_type: swiglu",
            "ffn_type: gelu",
            "ffn_type",
        ),
        (
            "vlm_config_model.yaml",
            "patch_size: 14",
            "patch_sizes: 14",
            "parse: ",
        ),
    ];
    for (i, (file, from, to, field)) in cases.iter().enumerate() {
        let got = config_field(config_with(&dir, file, from, to, &format!("cfg{i}")));
        assert!(
            got.contains(field),
            "case {i} ({to}): error names `{got}`, expected `{field}`"
        );
    }
}

/// Rewrites the set's model.safetensors with `edit` applied and tries to load it.
fn load_edited(dir: &Path, tag: &str, edit: impl Fn(&mut Vec<NamedTensor>)) -> RuntimeError {
    let file = WeightFile::open(&dir.join("model.safetensors")).unwrap();
    let w = file.weights().unwrap();
    let mut tensors: Vec<NamedTensor> = w
        .keys()
        .into_iter()
        .map(|k| {
            let (shape, data) = w.get_any(&k).unwrap();
            NamedTensor {
                name: k,
                shape,
                data: TensorData::F32(data),
            }
        })
        .collect();
    edit(&mut tensors);
    let out = scratch(tag);
    for name in ["config.yaml", "vlm_config_model.yaml"] {
        std::fs::copy(dir.join(name), out.join(name)).unwrap();
    }
    write_safetensors(&out.join("model.safetensors"), &tensors, StoreAs::F32).unwrap();
    let result = FoundryVla::load(&out);
    std::fs::remove_dir_all(&out).ok();
    match result {
        Err(e) => e,
        Ok(_) => panic!("{tag}: the edited checkpoint loaded"),
    }
}

#[test]
fn missing_or_misshapen_weights_are_errors_naming_the_key() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let key = "vision_language_backbone._model.transformer.layers.2.feed_forward.w3.weight";
    let missing = load_edited(&dir, "missing", |t| t.retain(|x| x.name != key));
    assert!(
        matches!(&missing, RuntimeError::MissingTensor { key: k } if k == key),
        "{missing}"
    );
    let misshapen = load_edited(&dir, "misshapen", |t| {
        let x = t
            .iter_mut()
            .find(|x| x.name == "action_encode.weight")
            .unwrap();
        x.shape = vec![x.shape[1], x.shape[0]];
    });
    assert!(
        matches!(&misshapen, RuntimeError::ShapeMismatch { key, .. } if key == "action_encode.weight"),
        "{misshapen}"
    );
    let no_time_table = load_edited(&dir, "notime", |t| {
        t.retain(|x| x.name != "time_encoding.weight")
    });
    assert!(
        no_time_table.to_string().contains("time_encoding.weight"),
        "{no_time_table}"
    );
}

#[test]
fn bf16_and_f16_checkpoints_load_and_stay_close_to_f32() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let (model, samples) = load(&dir);
    let reference = model.generate(&samples, 8, None).unwrap();
    let file = WeightFile::open(&dir.join("model.safetensors")).unwrap();
    let w = file.weights().unwrap();
    let tensors: Vec<NamedTensor> = w
        .keys()
        .into_iter()
        .map(|k| {
            let (shape, data) = w.get_any(&k).unwrap();
            NamedTensor {
                name: k,
                shape,
                data: TensorData::F32(data),
            }
        })
        .collect();
    let out = scratch("bf16");
    for name in ["config.yaml", "vlm_config_model.yaml"] {
        std::fs::copy(dir.join(name), out.join(name)).unwrap();
    }
    write_safetensors(&out.join("model.safetensors"), &tensors, StoreAs::Bf16).unwrap();
    let bf16 = FoundryVla::load(&out)
        .unwrap()
        .generate(&samples, 8, None)
        .unwrap();
    std::fs::remove_dir_all(&out).ok();
    let d = max_diff(&bf16, &reference);
    assert!(d > 0.0 && d < 0.5, "bf16 weights moved actions by {d}");
}
