//! The bf16 compute path (`Precision::Bf16`) against the reference's own bf16 autocast, on every
//! golden set, on every kernel this machine runs, and batched.
//!
//! - **Drift.** Each golden set stores `actions_final` (the fp32 chain) and
//!   `actions_bf16_autocast` (the same inputs under `torch.autocast("cpu", bfloat16)`). The
//!   Rust bf16 path must land within `max(2 × max|autocast − final|, 0.05)` of `actions_final`
//!   (for vat_tiny: the un-normalised actions and their autocast twin). Each test prints its
//!   distance, the reference's and their ratio.
//! - **Kernels.** Every kernel `available_kernels()` lists gives the same output within bf16
//!   rounding noise (their f32 accumulation orders differ, and an activation on the edge of a
//!   bf16 rounding step may round the other way): vision tokens within one bf16 ulp, actions
//!   closer than the reference's own autocast drift. The kernels that ran are printed, so a
//!   machine without AMX visibly tests the next-best ones.
//! - **Batching.** A request's bf16 actions are bitwise the same alone or batched, in any order:
//!   the kernels compute a row the same way whatever the batch, like the f32 path.

mod common;

use std::path::Path;

use common::golden_dir;
use safetensors::{Dtype, SafeTensors};
use vla_runtime::models::foundry_vla::{FoundryVla, FoundryVlaConfig, SampleInputs};
use vla_runtime::models::vat::{LoadOptions, VatInput, VatModel};
use vla_runtime::trace::Trace;
use vla_runtime::weights::WeightFile;
use vla_runtime::{available_kernels, kernel_report, KernelKind, Precision};

/// The floor of the drift bound, from shared/golden/README.md's advice for bf16 paths.
const DRIFT_FLOOR: f64 = 0.05;

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            if x.is_finite() && y.is_finite() {
                (x - y).abs() as f64
            } else {
                f64::INFINITY
            }
        })
        .fold(0.0, f64::max)
}

fn steps(dir: &Path) -> usize {
    common::meta(dir)["sampler"]["num_inference_steps"]
        .as_u64()
        .expect("meta.sampler.num_inference_steps") as usize
}

fn samples(dir: &Path) -> Vec<SampleInputs> {
    SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).expect("inputs")
}

/// Loads a golden set's Foundry-VLA in bf16, on `kernel` or the process default.
fn load_bf16(dir: &Path, kernel: Option<KernelKind>) -> FoundryVla {
    match kernel {
        None => FoundryVla::load_with(dir, Precision::Bf16).expect("bf16 model loads"),
        Some(kind) => {
            let config = FoundryVlaConfig::from_dir(dir).expect("config");
            let file = WeightFile::open(&dir.join("model.safetensors")).expect("weights");
            let root = file
                .weights_with(Precision::Bf16)
                .and_then(|w| w.with_kernel(kind))
                .expect("weight view");
            FoundryVla::from_weights(config, &root).expect("bf16 model loads")
        }
    }
}

fn check_drift(name: &str) {
    let Some(dir) = golden_dir(name) else { return };
    let model = load_bf16(&dir, None);
    assert_eq!(model.precision(), Precision::Bf16);
    assert!(
        model.kernel().is_some(),
        "{name}: a bf16 model names its kernel"
    );
    let f32_model = FoundryVla::load(&dir).expect("f32 model loads");
    assert!(
        model.weight_bytes() < f32_model.weight_bytes(),
        "{name}: bf16 weights ({} B) must be smaller than f32 ({} B)",
        model.weight_bytes(),
        f32_model.weight_bytes()
    );
    let batch = samples(&dir);
    let got = model
        .generate(&batch, steps(&dir), None)
        .expect("bf16 forward");
    let golden = WeightFile::open(&dir.join("intermediates.safetensors")).unwrap();
    let golden = golden.weights().unwrap();
    let (_, fp32) = golden.get_any("actions_final").unwrap();
    let (_, autocast) = golden.get_any("actions_bf16_autocast").unwrap();
    let ours = max_abs(&got, &fp32);
    let theirs = max_abs(&autocast, &fp32);
    let bound = (2.0 * theirs).max(DRIFT_FLOOR);
    eprintln!(
        "{name}: max|rust bf16 − fp32 golden| = {ours:.4e}, max|torch autocast − fp32 golden| = \
         {theirs:.4e}, ratio {:.3}, bound {bound:.4} ({})",
        ours / theirs,
        kernel_report()
    );
    assert!(
        ours <= bound,
        "{name}: bf16 actions are {ours:.4e} from the fp32 golden, over the bound {bound:.4}"
    );
    // The bf16 path really rounds: it is further from the golden than the exact path's floor.
    let exact = f32_model
        .generate(&batch, steps(&dir), None)
        .expect("f32 forward");
    assert!(
        max_abs(&got, &exact) > 1e-4,
        "{name}: bf16 actions equal the f32 ones ({:.2e}): the bf16 path did not run",
        max_abs(&got, &exact)
    );
}

#[test]
fn tiny_add_causal_bf16_stays_within_the_references_autocast_drift() {
    check_drift("tiny_add_causal");
}

#[test]
fn tiny_concat_bidir_bf16_stays_within_the_references_autocast_drift() {
    check_drift("tiny_concat_bidir");
}

#[test]
fn real_geometry_bf16_stays_within_the_references_autocast_drift() {
    check_drift("real_geometry");
}

/// bf16's spacing just below `x`'s magnitude: 2⁻⁷ relative (8 significant bits).
fn bf16_ulp(x: f64) -> f64 {
    2f64.powi(x.abs().log2().floor() as i32 - 7)
}

fn traced(trace: &Trace, name: &str) -> Vec<f32> {
    common::f32s(&trace.get(name).expect("traced").data, name)
}

/// Kernels sum in different orders, so an activation sitting on a bf16 rounding boundary can
/// round the other way on another kernel: a one-ulp step that the layers after it carry along.
/// "The same within bf16 rounding noise" is therefore: the vision tokens within one bf16 ulp of
/// the tensor's largest magnitude, and the final actions closer to each other than the
/// reference's own bf16 autocast is to its fp32 run.
#[test]
fn every_available_kernel_gives_the_same_bf16_actions_within_rounding_noise() {
    let kernels = available_kernels();
    eprintln!("kernels run: {kernels:?} ({})", kernel_report());
    assert_eq!(kernels.last(), Some(&KernelKind::Portable));
    for name in ["tiny_add_causal", "tiny_concat_bidir", "real_geometry"] {
        let Some(dir) = golden_dir(name) else { return };
        let batch = samples(&dir);
        let golden = WeightFile::open(&dir.join("intermediates.safetensors")).unwrap();
        let golden = golden.weights().unwrap();
        let (_, fp32) = golden.get_any("actions_final").unwrap();
        let (_, autocast) = golden.get_any("actions_bf16_autocast").unwrap();
        let drift = max_abs(&autocast, &fp32);
        let runs: Vec<(KernelKind, Trace)> = kernels
            .iter()
            .map(|&kind| {
                let model = load_bf16(&dir, Some(kind));
                assert_eq!(
                    model.kernel(),
                    Some(kind),
                    "{name}: model packed for {kind}"
                );
                let mut trace = Trace::new();
                model
                    .generate(&batch, steps(&dir), Some(&mut trace))
                    .expect("forward");
                (kind, trace)
            })
            .collect();
        let (best, first) = &runs[0];
        let tokens = traced(first, "projector_output");
        let actions = traced(first, "actions_final");
        let largest = tokens.iter().fold(0.0f64, |m, x| m.max(x.abs() as f64));
        let token_tol = bf16_ulp(largest);
        for (kind, trace) in &runs[1..] {
            let dt = max_abs(&traced(trace, "projector_output"), &tokens);
            let da = max_abs(&traced(trace, "actions_final"), &actions);
            eprintln!(
                "{name}: {kind} vs {best}: vision tokens max|Δ| {dt:.3e} (1 ulp: {token_tol:.3e}), \
                 actions max|Δ| {da:.3e} (autocast drift {drift:.3e})"
            );
            assert!(
                dt <= token_tol,
                "{name}: {kind}'s vision tokens differ from {best}'s by {dt:.3e} > {token_tol:.3e}"
            );
            assert!(
                da <= drift,
                "{name}: {kind}'s actions differ from {best}'s by {da:.3e}, more than the \
                 reference's own autocast drift {drift:.3e}"
            );
        }
    }
}

#[test]
fn bf16_batches_give_each_request_bitwise_what_it_gets_alone_on_every_kernel() {
    for name in ["tiny_concat_bidir", "tiny_add_causal"] {
        let Some(dir) = golden_dir(name) else { return };
        let mut batch = samples(&dir);
        if batch.len() < 2 {
            // A second request with other noise, so the two rows of every product differ.
            let mut other = batch[0].clone();
            other.noise.reverse();
            batch.push(other);
        }
        let steps = steps(&dir);
        for kind in available_kernels() {
            let model = load_bf16(&dir, Some(kind));
            let both = model.generate(&batch, steps, None).expect("batch");
            let per = both.len() / batch.len();
            for (i, sample) in batch.iter().enumerate() {
                let alone = model
                    .generate(std::slice::from_ref(sample), steps, None)
                    .expect("alone");
                assert_eq!(
                    alone,
                    both[i * per..(i + 1) * per],
                    "{name} on {kind}: request {i} batched differs from alone"
                );
            }
            let swapped: Vec<SampleInputs> = batch.iter().rev().cloned().collect();
            let back = model.generate(&swapped, steps, None).expect("swapped");
            assert_eq!(back[..per], both[per..2 * per], "{name} on {kind}: order");
            assert_ne!(both[..per], both[per..2 * per], "{name}: requests differ");
        }
    }
}

/// An f64 tensor of vat_tiny's intermediates (the runtime's reader is f32/int only).
fn f64s(dir: &Path, name: &str) -> Vec<f64> {
    let bytes = std::fs::read(dir.join("intermediates.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor(name).unwrap();
    assert_eq!(view.dtype(), Dtype::F64, "{name} is f64 in the golden set");
    view.data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn vat_tiny_bf16_stays_within_the_references_autocast_drift_and_batches_bitwise() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let model = VatModel::load_with_precision(&dir, LoadOptions::default(), Precision::Bf16)
        .expect("bf16 VAT loads");
    assert_eq!(model.precision(), Precision::Bf16);
    let file = WeightFile::open(&dir.join("inputs.safetensors")).unwrap();
    let w = file.weights().unwrap();
    let (shape, pixels) = w.get_any("pixel_values").unwrap();
    let (_, ids) = w.get_i64("task_id").unwrap();
    let cams = model.config().cameras;
    let (b, h, wd) = (shape[0], shape[2], shape[3]);
    let per = 3 * cams * h * wd;
    let batch: Vec<VatInput> = (0..b)
        .map(|i| VatInput {
            pixels: &pixels[i * per..(i + 1) * per],
            cameras: cams,
            height: h,
            width: wd,
            task_id: ids[i] as u32,
        })
        .collect();
    let normalized = model.forward(&batch, None).expect("bf16 forward");
    let got = model.unnormalize(&normalized).expect("unnormalize");
    let fp32 = f64s(&dir, "actions_unnormalized");
    let autocast = f64s(&dir, "actions_unnormalized_bf16_autocast_cpu");
    let dist = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    let (ours, theirs) = (dist(&got, &fp32), dist(&autocast, &fp32));
    let bound = (2.0 * theirs).max(DRIFT_FLOOR);
    eprintln!(
        "vat_tiny: max|rust bf16 − fp32 golden| = {ours:.4e}, max|torch autocast − fp32 golden| = \
         {theirs:.4e}, ratio {:.3}, bound {bound:.4}",
        ours / theirs
    );
    assert!(
        ours <= bound,
        "vat_tiny: {ours:.4e} over the bound {bound:.4}"
    );
    let exact = VatModel::load(&dir).unwrap().forward(&batch, None).unwrap();
    assert!(
        max_abs(&normalized, &exact) > 1e-4,
        "vat_tiny: bf16 output equals f32: the bf16 path did not run"
    );

    let per_sample = normalized.len() / b;
    for (i, input) in batch.iter().enumerate() {
        let alone = model.forward(std::slice::from_ref(input), None).unwrap();
        assert_eq!(
            alone,
            normalized[i * per_sample..(i + 1) * per_sample],
            "vat_tiny: sample {i} batched differs from alone"
        );
    }
}
