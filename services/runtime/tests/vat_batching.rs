//! Folded and unfolded FiLM give the same actions, and a batch gives each sample exactly what
//! it gets alone (bitwise: packed segments and row-independent products).
//!
//! Runs on the golden vat_tiny weights when present (their conditioning makes every tensor
//! matter) and on a seeded `vat-tiny` init folder otherwise, so it never skips.

use std::path::PathBuf;

use vla_runtime::models::vat::init::{write_model, Preset};
use vla_runtime::models::vat::{LoadOptions, VatInput, VatModel};
use vla_runtime::trace::Trace;

/// The model folder to use, and whether it is a temporary one to delete.
fn folder() -> (PathBuf, bool) {
    let golden = std::env::var_os("VLA_GOLDEN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden"))
        .join("vat_tiny");
    if golden.is_dir() {
        return (golden, false);
    }
    let out = std::env::temp_dir().join(format!("vla-vat-batching-{}", std::process::id()));
    write_model(Preset::VatTiny, 9, &out).unwrap();
    (out, true)
}

/// Smooth, camera- and sample-dependent pixels in the normalised range.
fn pixels(model: &VatModel, sample: usize) -> Vec<f32> {
    let cfg = model.config();
    let side = cfg.img_size;
    (0..cfg.cameras * 3 * side * side)
        .map(|i| {
            let (plane, at) = (i / (side * side), i % (side * side));
            let (y, x) = ((at / side) as f32, (at % side) as f32);
            ((x * 0.031 + plane as f32 * 0.7 + sample as f32).sin() + (y * 0.017).cos()) * 0.9
        })
        .collect()
}

fn input<'a>(model: &VatModel, pixels: &'a [f32], task_id: u32) -> VatInput<'a> {
    let cfg = model.config();
    VatInput {
        pixels,
        cameras: cfg.cameras,
        height: cfg.img_size,
        width: cfg.img_size,
        task_id,
    }
}

#[test]
fn folded_and_unfolded_film_agree_bitwise_on_every_task() {
    let (dir, temp) = folder();
    let unfolded = VatModel::load(&dir).unwrap();
    let folded = VatModel::load_with(&dir, LoadOptions { fold_film: true }).unwrap();
    let mut folded_later = unfolded.clone();
    folded_later.fold_film();
    assert!(!unfolded.film_folded());
    assert!(folded.film_folded() && folded_later.film_folded());

    let px: Vec<Vec<f32>> = (0..3).map(|s| pixels(&unfolded, s)).collect();
    let tasks = [0, 17, unfolded.config().num_tasks as u32 - 1];
    let batch: Vec<VatInput> = px
        .iter()
        .zip(tasks)
        .map(|(p, t)| input(&unfolded, p, t))
        .collect();
    let (mut ta, mut tb) = (Trace::new(), Trace::new());
    let a = unfolded.forward(&batch, Some(&mut ta)).unwrap();
    let b = folded.forward(&batch, Some(&mut tb)).unwrap();
    assert_eq!(a, b, "folded FiLM must not change the actions");
    assert_eq!(folded_later.forward(&batch, None).unwrap(), a);
    for name in ["film_gamma", "film_beta", "act_modulated"] {
        assert_eq!(
            ta.get(name).unwrap().data,
            tb.get(name).unwrap().data,
            "{name}"
        );
    }
    if temp {
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[test]
fn a_batch_of_two_with_different_tasks_equals_each_sample_alone() {
    let (dir, temp) = folder();
    for options in [
        LoadOptions { fold_film: false },
        LoadOptions { fold_film: true },
    ] {
        let model = VatModel::load_with(&dir, options).unwrap();
        let (p0, p1) = (pixels(&model, 0), pixels(&model, 1));
        let (s0, s1) = (input(&model, &p0, 3), input(&model, &p1, 7));
        let both = model.forward(&[s0, s1], None).unwrap();
        let alone0 = model.forward(&[s0], None).unwrap();
        let alone1 = model.forward(&[s1], None).unwrap();
        let per = alone0.len();
        assert_eq!(&both[..per], &alone0[..], "sample 0 ({options:?})");
        assert_eq!(&both[per..], &alone1[..], "sample 1 ({options:?})");
        // Order does not matter either.
        let swapped = model.forward(&[s1, s0], None).unwrap();
        assert_eq!(&swapped[..per], &alone1[..]);

        // The task id reaches the actions: same pixels, other task, other actions.
        let other_task = model.forward(&[input(&model, &p0, 7)], None).unwrap();
        let moved = alone0
            .iter()
            .zip(&other_task)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            moved > 1e-3,
            "FiLM must change the actions, moved only {moved}"
        );
    }
    if temp {
        std::fs::remove_dir_all(&dir).ok();
    }
}
