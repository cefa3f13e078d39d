//! Request validation: a decoded [`InferRequest`] plus its tensors in, a [`ValidRequest`] out.
//!
//! Everything downstream of this module (admission, batching, dispatch) takes only
//! `ValidRequest`s, so a request that reaches a worker has the shapes, dtypes and value ranges its
//! model expects, and a bad request is answered `invalid_request` before it costs a batch slot.
//! Frame-level checks (magic, version, kind, size limits) happened earlier in
//! [`vla_mesh_protocol::decode`]; this module checks the contents against the served model's
//! [`ModelSpec`] (DESIGN.md §3, "validates each request"; protocol README §4, `infer_request`).
//!
//! Foundry-VLA rules, with `cfg` the model's config:
//!
//! | tensor | dtype | shape | values |
//! |---|---|---|---|
//! | `images` | f32 or bf16 | `[cfg.images_per_sample, 3, H, W]`, `1 ≤ H, W ≤ 4096` | finite |
//! | `input_ids` | i64 | `[L]`, `1 ≤ L < 16384` | in `0..base_vocab`, exactly `images · tokens_per_image` equal to `image_token_id` |
//! | `proprio` | f32 or bf16 | `[past + 1, P]` | finite |
//! | `past_actions` | f32 or bf16 | `[past, A]` | finite |
//! | `past_mask` (optional) | bool | `[past]` | |
//! | `noise` (optional) | f32 or bf16 | `[T, A]` | finite |
//!
//! VAT rules: see `vat` (images of the model's own size and cameras; a task id or instruction).
//!
//! Any other tensor name is refused, so a misspelt optional tensor is reported rather than
//! silently ignored.
//!
//! **Image size.** Images of any size up to 4096 × 4096 are accepted, not only the ViT's
//! `img_size`: the vision stage resizes bilinearly exactly as the reference backbone does, and
//! the reference processor (SmolVLM2) emits 512 × 512 for a 224 ViT (the `real_geometry` golden
//! set). Requiring the robot to resize first would give different numbers from the reference
//! pipeline. The 4096 cap is the vision stage's own (`vision::MAX_IMAGE_SIDE`), so a request the
//! router accepts is one the stage accepts; the frame's element limit bounds the bytes.
//!
//! **Dtypes.** The small float tensors (`proprio`, `past_actions`, `noise`) are converted to f32
//! here when they arrive as bf16, so workers see one dtype; images keep their dtype (halving the
//! bytes that cross the mesh is the point of sending bf16).
//!
//! **Noise.** When the request has neither a `noise` tensor nor a `noise_seed`, the router picks a
//! fresh random seed; the result always carries a seed, which the flow stage uses when no noise
//! tensor is given.

use std::time::Duration;

use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::{DType, InferRequest, WireTensor};
use vla_runtime::models::foundry_vla::llm::MAX_PROMPT_TOKENS;
use vla_runtime::models::foundry_vla::vision::MAX_IMAGE_SIDE;

use crate::model::{FoundryVlaRules, ModelFamily, ModelSpec};

mod vat;
use crate::RouterError;

/// A request that passed validation: the only kind the rest of the router accepts.
#[derive(Debug, Clone, PartialEq)]
pub struct ValidRequest {
    /// The robot's request id.
    pub request_id: u64,
    /// The robot.
    pub robot_id: String,
    /// The model id.
    pub model: String,
    /// The deadline budget from arrival (the request's `timeout_ms`, or the router's default
    /// when that is 0).
    pub timeout: Duration,
    /// The sampler seed: the robot's, or a fresh random one.
    pub noise_seed: u64,
    /// VAT: task index, as sent or resolved from the instruction (always set for VAT).
    pub task_id: Option<u32>,
    /// VAT: task instruction, passed through to the workers.
    pub instruction: Option<String>,
    /// The request's tensors, checked and in canonical dtypes.
    pub tensors: Vec<WireTensor>,
}

/// Validates `request` and its `tensors` against `spec`.
///
/// `default_timeout` replaces a `timeout_ms` of 0; `fresh_seed` is called only when the request
/// brings neither noise nor a seed.
pub fn validate(
    request: InferRequest,
    tensors: Vec<WireTensor>,
    spec: &ModelSpec,
    default_timeout: Duration,
    fresh_seed: impl FnOnce() -> u64,
) -> Result<ValidRequest, RouterError> {
    if request.model != spec.id {
        return Err(RouterError::ModelMismatch {
            key: spec.id.clone(),
            body: request.model,
        });
    }
    let (tensors, task_id) = match &spec.family {
        ModelFamily::FoundryVla(rules) => (validate_foundry_vla(rules, tensors)?, request.task_id),
        ModelFamily::Vat(rules) => {
            let tensors = vat::validate_vat(rules, tensors)?;
            let id = vat::resolve_task(rules, request.task_id, request.instruction.as_deref())?;
            (tensors, Some(id))
        }
    };
    let has_noise = tensors.iter().any(|t| t.name == names::NOISE);
    let draws_noise = spec.stages.iter().any(|s| s.draws_noise);
    let noise_seed = match request.noise_seed {
        Some(seed) => seed,
        None if has_noise || !draws_noise => 0,
        None => fresh_seed(),
    };
    let timeout = match request.timeout_ms {
        0 => default_timeout,
        ms => Duration::from_millis(u64::from(ms)),
    };
    Ok(ValidRequest {
        request_id: request.request_id,
        robot_id: request.robot_id,
        model: request.model,
        timeout,
        noise_seed,
        task_id,
        instruction: request.instruction,
        tensors,
    })
}

const FOUNDRY_VLA_TENSORS: [&str; 6] = [
    names::IMAGES,
    names::INPUT_IDS,
    names::PROPRIO,
    names::PAST_ACTIONS,
    names::PAST_MASK,
    names::NOISE,
];

fn validate_foundry_vla(
    rules: &FoundryVlaRules,
    mut tensors: Vec<WireTensor>,
) -> Result<Vec<WireTensor>, RouterError> {
    if let Some(extra) = tensors
        .iter()
        .find(|t| !FOUNDRY_VLA_TENSORS.contains(&t.name.as_str()))
    {
        return Err(invalid(
            &extra.name,
            format!("one of {}", FOUNDRY_VLA_TENSORS.join(", ")),
            "a tensor this model does not take",
        ));
    }
    let mut out = Vec::with_capacity(tensors.len());

    let images = take(&mut tensors, names::IMAGES)?;
    check_float(&images)?;
    let shape = &images.shape;
    let sides_ok = shape.len() == 4
        && (1..=MAX_IMAGE_SIDE).contains(&shape[2])
        && (1..=MAX_IMAGE_SIDE).contains(&shape[3]);
    if !sides_ok || shape[0] != rules.images || shape[1] != 3 {
        return Err(invalid(
            names::IMAGES,
            format!(
                "shape [{}, 3, H, W] with 1 ≤ H, W ≤ {MAX_IMAGE_SIDE} (the model's input size is \
                 {}×{})",
                rules.images, rules.img_size, rules.img_size
            ),
            format!("shape {shape:?}"),
        ));
    }
    check_finite(&images)?;
    out.push(images);

    let ids = take(&mut tensors, names::INPUT_IDS)?;
    check_dtype(&ids, &[DType::I64], "i64")?;
    let max_len = MAX_PROMPT_TOKENS - 1;
    if ids.shape.len() != 1 || ids.shape[0] == 0 || ids.shape[0] > max_len {
        return Err(invalid(
            names::INPUT_IDS,
            format!("shape [L] with 1 ≤ L ≤ {max_len} (the action token is appended)"),
            format!("shape {:?}", ids.shape),
        ));
    }
    check_prompt(rules, &ids)?;
    out.push(ids);

    let proprio = take(&mut tensors, names::PROPRIO)?;
    out.push(small_float(proprio, &[rules.past + 1, rules.proprio_dim])?);
    let past_actions = take(&mut tensors, names::PAST_ACTIONS)?;
    out.push(small_float(past_actions, &[rules.past, rules.action_dim])?);
    if let Ok(mask) = take(&mut tensors, names::PAST_MASK) {
        check_dtype(&mask, &[DType::Bool], "bool")?;
        check_shape(&mask, &[rules.past])?;
        out.push(mask);
    }
    if let Ok(noise) = take(&mut tensors, names::NOISE) {
        out.push(small_float(noise, &[rules.horizon, rules.action_dim])?);
    }
    Ok(out)
}

/// Ids in range, no action token, and exactly one `<image>` placeholder per image token.
fn check_prompt(rules: &FoundryVlaRules, ids: &WireTensor) -> Result<(), RouterError> {
    let values = ids.to_i64().map_err(RouterError::Frame)?;
    let vocab = rules.base_vocab as i64;
    if let Some((pos, &id)) = values
        .iter()
        .enumerate()
        .find(|(_, id)| !(0..vocab).contains(*id))
    {
        let what = if id == vocab {
            format!("the action token {id} at position {pos} (the mesh appends it)")
        } else {
            format!("id {id} at position {pos}")
        };
        return Err(invalid(
            names::INPUT_IDS,
            format!("ids in 0..{vocab}"),
            what,
        ));
    }
    let placeholders = values
        .iter()
        .filter(|&&id| id == rules.image_token_id)
        .count();
    let expected = rules.images * rules.tokens_per_image;
    if placeholders != expected {
        return Err(invalid(
            names::INPUT_IDS,
            format!(
                "{expected} <image> placeholders (id {}): {} images × {} tokens",
                rules.image_token_id, rules.images, rules.tokens_per_image
            ),
            format!("{placeholders}"),
        ));
    }
    Ok(())
}

/// Checks a small f32/bf16 tensor's shape and values and returns it as f32.
fn small_float(tensor: WireTensor, shape: &[usize]) -> Result<WireTensor, RouterError> {
    check_float(&tensor)?;
    check_shape(&tensor, shape)?;
    check_finite(&tensor)?;
    if tensor.dtype == DType::F32 {
        return Ok(tensor);
    }
    let values = tensor.to_f32().map_err(RouterError::Frame)?;
    WireTensor::from_f32(tensor.name, tensor.shape, &values).map_err(RouterError::Frame)
}

fn take(tensors: &mut Vec<WireTensor>, name: &str) -> Result<WireTensor, RouterError> {
    vla_mesh_protocol::tensor::take(tensors, name).map_err(|_| RouterError::InvalidTensor {
        tensor: name.to_owned(),
        expected: "present".to_owned(),
        actual: "missing".to_owned(),
    })
}

fn check_float(tensor: &WireTensor) -> Result<(), RouterError> {
    check_dtype(tensor, &[DType::F32, DType::Bf16], "f32 or bf16")
}

fn check_dtype(tensor: &WireTensor, allowed: &[DType], expected: &str) -> Result<(), RouterError> {
    if allowed.contains(&tensor.dtype) {
        Ok(())
    } else {
        Err(invalid(
            &tensor.name,
            format!("dtype {expected}"),
            format!("dtype {}", tensor.dtype),
        ))
    }
}

fn check_shape(tensor: &WireTensor, shape: &[usize]) -> Result<(), RouterError> {
    if tensor.shape == shape {
        Ok(())
    } else {
        Err(invalid(
            &tensor.name,
            format!("shape {shape:?}"),
            format!("shape {:?}", tensor.shape),
        ))
    }
}

/// Rejects NaN and ±inf, naming the first bad element. Works on the raw little-endian bytes
/// (an IEEE value is non-finite exactly when its exponent bits are all ones), so a large image
/// tensor is scanned without being converted.
fn check_finite(tensor: &WireTensor) -> Result<(), RouterError> {
    let bad = match tensor.dtype {
        DType::F32 => tensor.data.chunks_exact(4).position(|c| {
            u32::from_le_bytes([c[0], c[1], c[2], c[3]]) & 0x7f80_0000 == 0x7f80_0000
        }),
        DType::Bf16 => tensor
            .data
            .chunks_exact(2)
            .position(|c| u16::from_le_bytes([c[0], c[1]]) & 0x7f80 == 0x7f80),
        _ => None,
    };
    match bad {
        None => Ok(()),
        Some(index) => Err(invalid(
            &tensor.name,
            "finite values",
            format!("a NaN or infinity at flat index {index}"),
        )),
    }
}

fn invalid(tensor: &str, expected: impl Into<String>, actual: impl Into<String>) -> RouterError {
    RouterError::InvalidTensor {
        tensor: tensor.to_owned(),
        expected: expected.into(),
        actual: actual.into(),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::tests::tiny_spec;

    /// A valid tiny_add_causal request whose values all derive from `fill`.
    pub(crate) fn tiny_request(
        spec: &ModelSpec,
        request_id: u64,
        fill: f32,
    ) -> (InferRequest, Vec<WireTensor>) {
        let ModelFamily::FoundryVla(r) = &spec.family else {
            panic!("not a Foundry-VLA spec: {spec:?}")
        };
        let mut ids = vec![1i64, 17, 42];
        for _ in 0..r.images {
            ids.push(257);
            ids.extend(std::iter::repeat_n(r.image_token_id, r.tokens_per_image));
            ids.push(257);
        }
        ids.extend([5, 6, 7, 259, 11]);
        let images = vec![fill; r.images * 3 * r.img_size * r.img_size];
        let tensors = vec![
            WireTensor::from_f32(
                names::IMAGES,
                vec![r.images, 3, r.img_size, r.img_size],
                &images,
            )
            .unwrap(),
            WireTensor::from_i64(names::INPUT_IDS, vec![ids.len()], &ids).unwrap(),
            WireTensor::from_f32(
                names::PROPRIO,
                vec![r.past + 1, r.proprio_dim],
                &vec![fill; (r.past + 1) * r.proprio_dim],
            )
            .unwrap(),
            WireTensor::from_f32(
                names::PAST_ACTIONS,
                vec![r.past, r.action_dim],
                &vec![fill; r.past * r.action_dim],
            )
            .unwrap(),
        ];
        let request = InferRequest {
            model: spec.id.clone(),
            robot_id: format!("robot-{request_id}"),
            request_id,
            timeout_ms: 500,
            noise_seed: None,
            task_id: None,
            instruction: None,
        };
        (request, tensors)
    }

    pub(crate) fn run(
        spec: &ModelSpec,
        request: InferRequest,
        tensors: Vec<WireTensor>,
    ) -> Result<ValidRequest, RouterError> {
        validate(request, tensors, spec, Duration::from_secs(1), || 42)
    }

    fn replace(tensors: &mut [WireTensor], tensor: WireTensor) {
        let slot = tensors.iter_mut().find(|t| t.name == tensor.name).unwrap();
        *slot = tensor;
    }

    pub(crate) fn expect_invalid(
        result: Result<ValidRequest, RouterError>,
        tensor: &str,
        needle: &str,
    ) {
        match result {
            Err(RouterError::InvalidTensor {
                tensor: t,
                expected,
                actual,
            }) => {
                assert_eq!(t, tensor);
                let text = format!("{expected} / {actual}");
                assert!(text.contains(needle), "{text:?} lacks {needle:?}");
            }
            other => panic!("expected InvalidTensor for {tensor}, got {other:?}"),
        }
    }

    #[test]
    fn a_well_formed_request_passes_and_gets_a_seed_and_the_default_timeout() {
        let Some(spec) = tiny_spec() else { return };
        let (mut request, tensors) = tiny_request(&spec, 7, 0.25);
        request.timeout_ms = 0;
        let valid = run(&spec, request.clone(), tensors.clone()).unwrap();
        assert_eq!(valid.noise_seed, 42);
        assert_eq!(valid.timeout, Duration::from_secs(1));
        assert_eq!(valid.tensors.len(), 4);
        request.noise_seed = Some(9);
        request.timeout_ms = 80;
        let valid = run(&spec, request, tensors).unwrap();
        assert_eq!(valid.noise_seed, 9);
        assert_eq!(valid.timeout, Duration::from_millis(80));
    }

    #[test]
    fn images_of_another_count_channel_or_oversize_side_are_refused_but_other_sizes_pass() {
        let Some(spec) = tiny_spec() else { return };
        let (request, mut tensors) = tiny_request(&spec, 1, 0.0);
        let resized =
            WireTensor::from_f32("images", vec![8, 3, 64, 48], &vec![0.1; 8 * 3 * 64 * 48]);
        replace(&mut tensors, resized.unwrap());
        assert!(run(&spec, request.clone(), tensors.clone()).is_ok());
        for shape in [
            vec![7, 3, 56, 56],
            vec![8, 1, 56, 56],
            vec![8, 3, 4097, 1],
            vec![8, 3, 56],
        ] {
            let n = shape.iter().product::<usize>();
            let bad = WireTensor::from_f32("images", shape, &vec![0.0; n]).unwrap();
            replace(&mut tensors, bad);
            expect_invalid(
                run(&spec, request.clone(), tensors.clone()),
                "images",
                "[8, 3, H, W]",
            );
        }
    }

    #[test]
    fn nan_or_infinity_anywhere_is_refused_with_its_index() {
        let Some(spec) = tiny_spec() else { return };
        let (request, tensors) = tiny_request(&spec, 1, 0.5);
        for (name, value) in [
            ("images", f32::NAN),
            ("proprio", f32::INFINITY),
            ("past_actions", f32::NEG_INFINITY),
        ] {
            let mut tensors = tensors.clone();
            let t = tensors.iter().find(|t| t.name == name).unwrap();
            let mut values = t.to_f32().unwrap();
            values[3] = value;
            let bad = WireTensor::from_f32(name, t.shape.clone(), &values).unwrap();
            replace(&mut tensors, bad);
            expect_invalid(run(&spec, request.clone(), tensors), name, "flat index 3");
        }
        let mut bf = tensors.clone();
        let t = &bf[0];
        let mut values = t.to_f32().unwrap();
        values[10] = f32::NAN;
        let bad = WireTensor::from_f32_as_bf16("images", t.shape.clone(), &values).unwrap();
        replace(&mut bf, bad);
        expect_invalid(run(&spec, request, bf), "images", "flat index 10");
    }

    #[test]
    fn prompts_out_of_vocab_with_the_action_token_or_wrong_placeholder_count_are_refused() {
        let Some(spec) = tiny_spec() else { return };
        let (request, tensors) = tiny_request(&spec, 1, 0.0);
        let ids = tensors[1].to_i64().unwrap();
        let with = |f: &dyn Fn(&mut Vec<i64>)| {
            let mut ids = ids.clone();
            f(&mut ids);
            let mut t = tensors.clone();
            replace(
                &mut t,
                WireTensor::from_i64("input_ids", vec![ids.len()], &ids).unwrap(),
            );
            run(&spec, request.clone(), t)
        };
        expect_invalid(with(&|ids| ids.push(300)), "input_ids", "action token 300");
        expect_invalid(with(&|ids| ids.push(-1)), "input_ids", "id -1");
        expect_invalid(with(&|ids| ids.push(256)), "input_ids", "33");
        expect_invalid(
            with(&|ids| ids.retain(|&i| i != 256)),
            "input_ids",
            "32 <image>",
        );
        let mut t = tensors.clone();
        let as_i32 = WireTensor::new(
            "input_ids",
            DType::I32,
            vec![ids.len()],
            ids.iter().flat_map(|&i| (i as i32).to_le_bytes()).collect(),
        )
        .unwrap();
        replace(&mut t, as_i32);
        expect_invalid(run(&spec, request, t), "input_ids", "dtype i64");
    }

    #[test]
    fn low_dimensional_tensors_are_shape_checked_and_bf16_becomes_f32() {
        let Some(spec) = tiny_spec() else { return };
        let (request, tensors) = tiny_request(&spec, 1, 0.5);
        let mut t = tensors.clone();
        replace(
            &mut t,
            WireTensor::from_f32("proprio", vec![3, 17], &[0.0; 51]).unwrap(),
        );
        expect_invalid(run(&spec, request.clone(), t), "proprio", "[3, 18]");
        let mut t = tensors.clone();
        replace(
            &mut t,
            WireTensor::from_f32_as_bf16("past_actions", vec![2, 20], &[0.5; 40]).unwrap(),
        );
        t.push(WireTensor::from_f32_as_bf16("noise", vec![11, 20], &[0.25; 220]).unwrap());
        t.push(WireTensor::from_bool("past_mask", vec![2], &[true, false]).unwrap());
        let valid = run(&spec, request.clone(), t).unwrap();
        for tensor in &valid.tensors {
            if tensor.name != "past_mask" && tensor.name != "input_ids" {
                assert_eq!(tensor.dtype, DType::F32, "{}", tensor.name);
            }
        }
        let noise = valid.tensors.iter().find(|t| t.name == "noise").unwrap();
        assert_eq!(noise.to_f32().unwrap(), vec![0.25; 220]);
        let mut t = tensors.clone();
        t.push(WireTensor::from_f32("past_mask", vec![2], &[1.0, 0.0]).unwrap());
        expect_invalid(run(&spec, request.clone(), t), "past_mask", "dtype bool");
        let mut t = tensors.clone();
        t.push(WireTensor::from_f32("noise", vec![10, 20], &[0.0; 200]).unwrap());
        expect_invalid(run(&spec, request.clone(), t), "noise", "[11, 20]");
        let mut t = tensors.clone();
        t.remove(2);
        expect_invalid(run(&spec, request.clone(), t), "proprio", "missing");
        let mut t = tensors;
        t.push(WireTensor::from_f32("nosie", vec![1], &[0.0]).unwrap());
        expect_invalid(run(&spec, request, t), "nosie", "one of");
    }

    #[test]
    fn a_body_naming_another_model_than_the_key_is_refused() {
        let Some(spec) = tiny_spec() else { return };
        let (mut request, tensors) = tiny_request(&spec, 1, 0.5);
        request.model = "other".into();
        assert!(matches!(
            run(&spec, request, tensors),
            Err(RouterError::ModelMismatch { .. })
        ));
    }
}
