//! A published Foundry-VLA policy folder and a processor folder for the end-to-end policy tests,
//! assembled from the golden sets: the model of `tiny_add_causal` (its config files and
//! `checkpoints/ema_1.pt`, no safetensors: the way a published folder ships) with the
//! checkpoint-side policy files of `policy_io` (normalizer, processor params, preprocessing
//! config, stats), which describe the same LBM 4-camera layout (20-d actions, 18-d proprio,
//! past 2 / future 8, 8 images). The processor folder gets a tokenizer small enough for the
//! tiny model's 300-token vocabulary with the SmolVLM2 special tokens at the model's ids
//! (`<image>` = 256), a SmolVLM2-style chat template, the SmolVLM2 image-processor settings the
//! golden `policy_io` images were made with, and 4 image tokens per image (the tiny ViT's).
//! Also the trace's observations (`adapter_trace.json`), with the camera frames it defines.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use serde_json::{json, Value};
use vla_policy::{ArmPose, PosesAndGrippers, RgbImage};

/// The folders of one fixture.
pub struct PolicyFixture {
    /// The published policy folder, named `tiny-policy` (the model id everywhere).
    pub policy: PathBuf,
    /// The processor folder.
    pub processor: PathBuf,
}

/// The model id the fixture's folder name gives.
pub const MODEL_ID: &str = "tiny-policy";

const MODEL_FILES: [&str; 3] = ["config.yaml", "config_model.yaml", "vlm_config_model.yaml"];
const POLICY_FILES: [&str; 4] = [
    "config_normalizer.yaml",
    "config_processor.yaml",
    "preprocessing_config.yaml",
    "stats.json",
];

/// SmolVLM2's template shape: role capitalized, ':' before images, one `<image>` per image
/// entry, the text, `<end_of_utterance>`.
pub const TEMPLATE: &str = "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}";

/// Builds the fixture under `root`.
pub fn build(golden: &Path, root: &Path) -> PolicyFixture {
    let model = golden.join("tiny_add_causal");
    let io = golden.join("policy_io");
    let policy = root.join(MODEL_ID);
    std::fs::create_dir_all(policy.join("checkpoints")).unwrap();
    for f in MODEL_FILES {
        std::fs::copy(model.join(f), policy.join(f)).unwrap();
    }
    std::fs::copy(
        model.join("checkpoints/ema_1.pt"),
        policy.join("checkpoints/ema_1.pt"),
    )
    .unwrap();
    for f in POLICY_FILES {
        std::fs::copy(io.join(f), policy.join(f)).unwrap();
    }
    let processor = root.join("processor");
    write_processor(&io, &processor, 4);
    PolicyFixture { policy, processor }
}

/// Writes a processor folder whose `processor_config.json` says `image_seq_len`.
pub fn write_processor(policy_io: &Path, dir: &Path, image_seq_len: usize) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("tokenizer.json"), tokenizer_json()).unwrap();
    std::fs::write(
        dir.join("chat_template.json"),
        json!({ "chat_template": TEMPLATE }).to_string(),
    )
    .unwrap();
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(policy_io.join("meta.json")).unwrap())
            .unwrap();
    std::fs::write(
        dir.join("preprocessor_config.json"),
        meta["images"]["preprocessor_config_used"].to_string(),
    )
    .unwrap();
    std::fs::write(
        dir.join("processor_config.json"),
        json!({"image_seq_len": image_seq_len, "processor_class": "SmolVLMProcessor"}).to_string(),
    )
    .unwrap();
}

/// A WordLevel tokenizer: the trace's instruction words, the chat template's words, and the
/// SmolVLM2 special tokens at the tiny model's ids (256..=259), all below its base vocab 300.
pub fn tokenizer_json() -> String {
    let words = [
        "User", ":", "put", "the", "red", "bell", "pepper", "in", "bin", "now", "stack", "plates",
        "pick", "up", "mug", "Do", "task",
    ];
    let mut vocab = serde_json::Map::new();
    vocab.insert("<unk>".into(), json!(0));
    vocab.insert("<|im_start|>".into(), json!(1));
    for (i, w) in words.iter().enumerate() {
        vocab.insert(w.to_string(), json!(10 + i));
    }
    let special = [
        ("<image>", 256),
        ("<fake_token_around_image>", 257),
        ("<global-img>", 258),
        ("<end_of_utterance>", 259),
    ];
    let mut added = vec![
        json!({"id": 1, "content": "<|im_start|>", "single_word": false,
        "lstrip": false, "rstrip": false, "normalized": false, "special": true}),
    ];
    for (t, id) in special {
        vocab.insert(t.into(), json!(id));
        added.push(
            json!({"id": id, "content": t, "single_word": false, "lstrip": false,
            "rstrip": false, "normalized": false, "special": true}),
        );
    }
    json!({
        "version": "1.0", "truncation": null, "padding": null, "added_tokens": added,
        "normalizer": null, "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null,
        "decoder": null, "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"}
    })
    .to_string()
}

/// One call of the golden adapter trace.
pub struct TraceCall {
    /// 1-based within its episode (1 means the reference reset before it).
    pub call_in_episode: u64,
    /// Measured state.
    pub actual: PosesAndGrippers,
    /// Camera frames in `data.camera_names` order.
    pub images: Vec<(String, RgbImage)>,
    /// Instruction.
    pub instruction: String,
}

fn nums(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn state(v: &Value) -> PosesAndGrippers {
    let mut out = PosesAndGrippers::default();
    for (name, p) in v["poses"].as_object().unwrap() {
        let t = nums(&p["translation"]);
        let r = nums(&p["rotation_row_major"]);
        out.poses.insert(
            name.clone(),
            ArmPose {
                translation: [t[0], t[1], t[2]],
                rotation: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
            },
        );
    }
    for (name, g) in v["grippers"].as_object().unwrap() {
        out.grippers.insert(name.clone(), g.as_f64().unwrap());
    }
    out
}

/// `img[y,x,c] = (x*(3+cam) + y*(5+c) + 37*call + 11*cam + 80*c) % 256` (the trace's formula).
pub fn camera_image(call: u64, cam: u64, h: u32, w: u32) -> RgbImage {
    let mut data = Vec::with_capacity((h * w * 3) as usize);
    for y in 0..h as u64 {
        for x in 0..w as u64 {
            for c in 0..3u64 {
                data.push(
                    ((x * (3 + cam) + y * (5 + c) + 37 * call + 11 * cam + 80 * c) % 256) as u8,
                );
            }
        }
    }
    RgbImage::from_raw("trace camera", w, h, 3, data).unwrap()
}

/// The 32 calls of `policy_io/adapter_trace.json` (two episodes: 23 calls, then 9).
pub fn trace_calls(golden: &Path) -> Vec<TraceCall> {
    let trace: Value = serde_json::from_str(
        &std::fs::read_to_string(golden.join("policy_io/adapter_trace.json")).unwrap(),
    )
    .unwrap();
    trace["calls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let obs = &c["observation"];
            let mut images: Vec<(String, u64, RgbImage)> = obs["images"]
                .as_object()
                .unwrap()
                .iter()
                .map(|(cam, spec)| {
                    let shape = nums(&spec["shape_hwc"]);
                    let index = spec["cam_index"].as_u64().unwrap();
                    let img = camera_image(
                        spec["formula_call"].as_u64().unwrap(),
                        index,
                        shape[0] as u32,
                        shape[1] as u32,
                    );
                    (cam.clone(), index, img)
                })
                .collect();
            images.sort_by_key(|(_, i, _)| *i);
            TraceCall {
                call_in_episode: c["call_in_episode"].as_u64().unwrap(),
                actual: state(&obs["actual"]),
                images: images.into_iter().map(|(c, _, i)| (c, i)).collect(),
                instruction: obs["language_instruction"].as_str().unwrap().to_string(),
            }
        })
        .collect()
}
