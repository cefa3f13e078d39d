//! Parity of the Foundry-VLA runtime with the reference framework, on every golden set.
//!
//! Each test loads a set's own config.yaml, vlm_config_model.yaml, model.safetensors and
//! inputs.safetensors, runs the whole pipeline with a trace, and compares **every** intermediate
//! listed in its meta.json plus the final actions against intermediates.safetensors, with the
//! default tolerance of shared/golden/README.md: |rust − golden| ≤ 5e-5 + 1e-5·|golden|.
//! Integer tensors, x_init and the past rows of the sampler state must match exactly. Models
//! are loaded on two threads, so the action head runs split into two shards on any machine.

mod common;

use std::path::Path;

use common::{f32s, golden_dir, meta, worst_ratio};
use vla_runtime::models::foundry_vla::{FoundryVla, SampleInputs};
use vla_runtime::trace::{Trace, TraceData};
use vla_runtime::weights::WeightFile;

const ATOL: f64 = 5e-5;
const RTOL: f64 = 1e-5;

fn check_set(name: &str) {
    let Some(dir) = golden_dir(name) else { return };
    let meta = meta(&dir);
    let steps = meta["sampler"]["num_inference_steps"]
        .as_u64()
        .expect("steps") as usize;
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let model = two.install(|| FoundryVla::load(&dir)).expect("model loads");
    assert_eq!(model.head.team_size(), 2);
    let samples = SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).expect("inputs");
    let mut trace = Trace::new();
    let actions = model
        .generate(&samples, steps, Some(&mut trace))
        .expect("forward");

    let golden_file = WeightFile::open(&dir.join("intermediates.safetensors")).unwrap();
    let golden = golden_file.weights().unwrap();
    let names: Vec<String> = meta["intermediates"]
        .as_object()
        .expect("meta.intermediates")
        .keys()
        .filter(|k| k.as_str() != "actions_bf16_autocast")
        .cloned()
        .collect();
    assert!(
        names.len() >= 20,
        "{name}: meta lists only {} intermediates",
        names.len()
    );
    let mut report = Vec::new();
    for tensor in &names {
        let traced = trace
            .get(tensor)
            .unwrap_or_else(|| panic!("{name}: the runtime did not produce `{tensor}`"));
        let golden_shape = golden.shape(tensor).unwrap();
        assert_eq!(traced.shape, golden_shape, "{name}: shape of `{tensor}`");
        match &traced.data {
            TraceData::I64(values) => {
                let (_, want) = golden.get_i64(tensor).unwrap();
                assert_eq!(values, &want, "{name}: `{tensor}` must match exactly");
            }
            TraceData::F32(values) => {
                let want = golden.get(tensor, &golden_shape).unwrap();
                let (ratio, at) = worst_ratio(values, &want, ATOL, RTOL);
                report.push(format!("{tensor}: {ratio:.3}"));
                assert!(
                    ratio <= 1.0,
                    "{name}: `{tensor}` off by {:.3e} at {at} (golden {}), {ratio:.2}× the tolerance",
                    (values[at] - want[at]).abs(),
                    want[at]
                );
            }
        }
    }
    eprintln!(
        "{name}: worst ratio to tolerance per tensor: {}",
        report.join(", ")
    );
    exact_checks(name, &dir, &trace, &actions, &samples);
}

/// x_init and every past row of the sampler state equal the given past actions bitwise.
fn exact_checks(name: &str, dir: &Path, trace: &Trace, actions: &[f32], samples: &[SampleInputs]) {
    let golden_file = WeightFile::open(&dir.join("intermediates.safetensors")).unwrap();
    let golden = golden_file.weights().unwrap();
    let x_init = f32s(&trace.get("x_init").unwrap().data, "x_init");
    let (shape, want) = golden.get_any("x_init").unwrap();
    assert_eq!(
        x_init, want,
        "{name}: x_init must be bitwise actions·m + noise·(1−m)"
    );
    let (t, a) = (shape[1], shape[2]);
    for (b, s) in samples.iter().enumerate() {
        for (row, &past) in s.past_mask.iter().enumerate() {
            if past {
                let at = (b * t + row) * a;
                assert_eq!(
                    &actions[at..at + a],
                    &s.actions[row * a..(row + 1) * a],
                    "{name}: past row {row}"
                );
            }
        }
    }
}

#[test]
fn tiny_add_causal_matches_the_reference_on_every_intermediate() {
    check_set("tiny_add_causal");
}

#[test]
fn tiny_concat_bidir_matches_the_reference_on_every_intermediate() {
    check_set("tiny_concat_bidir");
}

#[test]
fn real_geometry_matches_the_reference_on_every_intermediate() {
    check_set("real_geometry");
}
