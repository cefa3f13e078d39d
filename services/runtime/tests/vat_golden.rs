//! Parity of the VAT runtime with the authors' code on shared/golden/vat_tiny.
//!
//! The model is loaded from the set's own config.json, eval_config.yaml, model.safetensors and
//! dataset_statistics.json. The end-to-end test runs the golden batch (2 samples, task ids 3
//! and 7) with a trace and compares **every** intermediate meta.json lists, plus the f64
//! un-normalised and env actions, with the README's default tolerance
//! |rust − golden| ≤ 5e-5 + 1e-5·|golden|; `blocks_run` and the gripper column of
//! `env_actions` must match exactly. The stage-isolated tests feed golden tensors into one
//! stage (block i from block_outputs[i−1], the head from action_output, un-normalisation from
//! normalized_actions) and hold it to the tight atol 2e-5, the only check that sees a wrong
//! head LayerNorm eps.

mod common;

use std::path::Path;

use common::{f32s, golden_dir, worst_ratio};
use safetensors::{Dtype, SafeTensors};
use vla_runtime::models::vat::{VatInput, VatModel};
use vla_runtime::trace::{Trace, TraceData};
use vla_runtime::weights::{WeightFile, Weights};

const ATOL: f64 = 5e-5;
const RTOL: f64 = 1e-5;
const TIGHT: f64 = 2e-5;

struct Golden {
    pixels: Vec<f32>,
    pixel_shape: Vec<usize>,
    task_ids: Vec<u32>,
}

fn inputs(dir: &Path) -> Golden {
    let file = WeightFile::open(&dir.join("inputs.safetensors")).unwrap();
    let w = file.weights().unwrap();
    let (pixel_shape, pixels) = w.get_any("pixel_values").unwrap();
    let (id_shape, ids) = w.get_i64("task_id").unwrap();
    assert_eq!(id_shape, vec![pixel_shape[0], 1], "task_id is [B, 1]");
    Golden {
        pixels,
        pixel_shape,
        task_ids: ids.iter().map(|&t| t as u32).collect(),
    }
}

fn batch<'a>(g: &'a Golden, model: &VatModel) -> Vec<VatInput<'a>> {
    let cams = model.config().cameras;
    let (b, h, w) = (g.pixel_shape[0], g.pixel_shape[2], g.pixel_shape[3]);
    assert_eq!(g.pixel_shape[1], 3 * cams);
    let per = 3 * cams * h * w;
    (0..b)
        .map(|i| VatInput {
            pixels: &g.pixels[i * per..(i + 1) * per],
            cameras: cams,
            height: h,
            width: w,
            task_id: g.task_ids[i],
        })
        .collect()
}

/// An f64 tensor of a safetensors file (the runtime's reader is f32/int only).
fn f64s(dir: &Path, name: &str) -> (Vec<usize>, Vec<f64>) {
    let bytes = std::fs::read(dir.join("intermediates.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor(name).unwrap();
    assert_eq!(view.dtype(), Dtype::F64, "{name} is f64 in the golden set");
    let values = view
        .data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (view.shape().to_vec(), values)
}

/// meta.json of vat_tiny writes `Infinity` (Python's json) in its mutation table, which is not
/// JSON; quote it before parsing (common::meta would reject the file).
fn meta(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("meta.json")).expect("meta.json");
    let text = text.replace(": Infinity", ": \"Infinity\"");
    serde_json::from_str(&text).expect("meta.json parses once Infinity is quoted")
}

fn worst_ratio_f64(got: &[f64], want: &[f64], atol: f64, rtol: f64) -> (f64, usize) {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .enumerate()
        .map(|(i, (g, w))| ((g - w).abs() / (atol + rtol * w.abs()), i))
        .fold((0.0, 0), |a, b| if b.0 > a.0 { b } else { a })
}

fn check_close(name: &str, got: &[f32], want: &[f32], atol: f64, rtol: f64) -> f64 {
    let (ratio, at) = worst_ratio(got, want, atol, rtol);
    assert!(
        ratio <= 1.0,
        "`{name}` off by {:.3e} at {at} (golden {}), {ratio:.2}× the tolerance",
        (got[at] - want[at]).abs(),
        want[at]
    );
    ratio
}

fn load(dir: &Path) -> (VatModel, WeightFile) {
    let model = VatModel::load(dir).expect("vat_tiny loads");
    let golden = WeightFile::open(&dir.join("intermediates.safetensors")).unwrap();
    (model, golden)
}

fn golden_f32(w: &Weights, name: &str) -> (Vec<usize>, Vec<f32>) {
    w.get_any(name)
        .unwrap_or_else(|e| panic!("golden `{name}`: {e}"))
}

#[test]
fn vat_tiny_matches_the_reference_on_every_intermediate() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let meta = meta(&dir);
    let (model, golden_file) = load(&dir);
    let golden = golden_file.weights().unwrap();
    let g = inputs(&dir);
    let mut trace = Trace::new();
    let normalized = model
        .forward(&batch(&g, &model), Some(&mut trace))
        .expect("forward");

    let names: Vec<&String> = meta["tensors"]["intermediates"]
        .as_object()
        .expect("meta.tensors.intermediates")
        .keys()
        .collect();
    assert!(
        names.len() >= 26,
        "meta lists only {} intermediates",
        names.len()
    );
    let unnormalized = model.unnormalize(&normalized).unwrap();
    let env = model.env_actions(&unnormalized).unwrap();
    let mut report = Vec::new();
    for name in names {
        match name.as_str() {
            // A drift reference for bf16 autocast, not a parity target (README).
            "actions_unnormalized_bf16_autocast_cpu" => continue,
            "actions_unnormalized" | "env_actions" => {
                let got = if name == "env_actions" {
                    &env
                } else {
                    &unnormalized
                };
                let (shape, want) = f64s(&dir, name);
                assert_eq!(shape, vec![2, 4, 7], "shape of `{name}`");
                let (ratio, at) = worst_ratio_f64(got, &want, ATOL, RTOL);
                assert!(
                    ratio <= 1.0,
                    "`{name}` at {at}: {} vs {}",
                    got[at],
                    want[at]
                );
                report.push(format!("{name}: {ratio:.3}"));
                continue;
            }
            _ => {}
        }
        let traced = trace
            .get(name)
            .unwrap_or_else(|| panic!("the runtime did not produce `{name}`"));
        let shape = golden.shape(name).unwrap();
        assert_eq!(traced.shape, shape, "shape of `{name}`");
        match &traced.data {
            TraceData::I64(values) => {
                let (_, want) = golden.get_i64(name).unwrap();
                assert_eq!(values, &want, "`{name}` must match exactly");
            }
            TraceData::F32(values) => {
                let want = golden.get(name, &shape).unwrap();
                let ratio = check_close(name, values, &want, ATOL, RTOL);
                report.push(format!("{name}: {ratio:.3}"));
            }
        }
    }
    eprintln!(
        "vat_tiny: worst ratio to the default tolerance: {}",
        report.join(", ")
    );
    assert_eq!(
        f32s(
            &trace.get("normalized_actions").unwrap().data,
            "normalized_actions"
        ),
        normalized,
        "the returned actions are the traced head output"
    );

    let (_, want_env) = f64s(&dir, "env_actions");
    for (row, (got, want)) in env
        .chunks_exact(7)
        .zip(want_env.chunks_exact(7))
        .enumerate()
    {
        assert_eq!(
            got[6], want[6],
            "env gripper of row {row} must match exactly"
        );
        assert!(got[6] == 1.0 || got[6] == -1.0);
    }
    let (_, blocks_run) = golden.get_i64("blocks_run").unwrap();
    assert_eq!(blocks_run, vec![0, 1, 2]);
    assert_eq!(
        model.config().depth_built,
        4,
        "block 3 is built but does not run"
    );
}

#[test]
fn each_block_alone_matches_from_the_golden_block_input() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let (model, golden_file) = load(&dir);
    let golden = golden_file.weights().unwrap();
    let g = inputs(&dir);
    let (shape, outputs) = golden_f32(&golden, "block_outputs");
    let (_, tokens_in) = golden_f32(&golden, "tokens_in");
    let per_block: usize = shape[1..].iter().product();
    let runs = shape[0];
    assert_eq!(runs, model.config().depth_run);
    for i in 0..runs {
        let input = if i == 0 {
            &tokens_in[..]
        } else {
            &outputs[(i - 1) * per_block..i * per_block]
        };
        let got = model.forward_block(i, input, &g.task_ids).unwrap();
        let ratio = check_close(
            &format!("block_outputs[{i}]"),
            &got,
            &outputs[i * per_block..(i + 1) * per_block],
            TIGHT,
            0.0,
        );
        eprintln!("block {i} alone: {ratio:.3} of atol 2e-5");
    }
    assert!(
        model.forward_block(runs, &tokens_in, &g.task_ids).is_err(),
        "block {runs} never runs"
    );
}

#[test]
fn the_head_alone_matches_from_the_golden_action_output() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let (model, golden_file) = load(&dir);
    let golden = golden_file.weights().unwrap();
    let (shape, action_output) = golden_f32(&golden, "action_output");
    let mut trace = Trace::new();
    let got = model
        .forward_head(&action_output, shape[0], Some(&mut trace))
        .unwrap();
    for name in [
        "head_input_rearranged",
        "head_ln1_out",
        "head_fc1_relu_out",
        "head_resblock_outputs",
        "head_ln2_out",
        "normalized_actions",
    ] {
        let (_, want) = golden_f32(&golden, name);
        let traced = f32s(&trace.get(name).unwrap().data, name);
        let ratio = check_close(name, &traced, &want, TIGHT, 0.0);
        eprintln!("head alone, {name}: {ratio:.3} of atol 2e-5");
    }
    let (_, want) = golden_f32(&golden, "normalized_actions");
    check_close("normalized_actions", &got, &want, TIGHT, 0.0);
}

#[test]
fn unnormalisation_alone_matches_from_the_golden_normalized_actions() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let (model, golden_file) = load(&dir);
    let golden = golden_file.weights().unwrap();
    let (_, normalized) = golden_f32(&golden, "normalized_actions");
    let got = model.unnormalize(&normalized).unwrap();
    let (_, want) = f64s(&dir, "actions_unnormalized");
    let (ratio, at) = worst_ratio_f64(&got, &want, TIGHT, 0.0);
    assert!(ratio <= 1.0, "at {at}: {} vs {}", got[at], want[at]);
    // The gripper is passed through untouched.
    for (g, n) in got.chunks_exact(7).zip(normalized.chunks_exact(7)) {
        assert_eq!(g[6], n[6] as f64);
    }
    let env = model.env_actions(&want).unwrap();
    let (_, want_env) = f64s(&dir, "env_actions");
    assert_eq!(
        env, want_env,
        "env actions from the golden un-normalised ones are exact"
    );
}

#[test]
fn pixel_values_from_the_uint8_frames_are_bit_exact() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let model = VatModel::load(&dir).unwrap();
    let bytes = std::fs::read(dir.join("inputs.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let frames = st.tensor("images_uint8").unwrap();
    let shape = frames.shape().to_vec();
    assert_eq!(frames.dtype(), Dtype::U8);
    let (b, cams, h, w) = (shape[0], shape[1], shape[2], shape[3]);
    let g = inputs(&dir);
    let per_in = cams * h * w * 3;
    for i in 0..b {
        let got = model
            .pixels_from_rgb8(&frames.data()[i * per_in..(i + 1) * per_in], cams, h, w)
            .unwrap();
        assert_eq!(got, g.pixels[i * per_in..(i + 1) * per_in], "sample {i}");
    }
}

#[test]
fn the_suite_table_resolves_the_golden_task_ids() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let model = VatModel::load(&dir).unwrap();
    let table = model
        .task_table()
        .expect("eval_config.yaml names libero_spatial");
    assert_eq!(table.suite(), "libero_spatial");
    for id in inputs(&dir).task_ids {
        let text = table.instruction(id).unwrap();
        assert_eq!(model.task_id(text).unwrap(), id);
    }
    assert_eq!(model.statistics().unwrap().key, "libero_spatial_no_noops");
}
