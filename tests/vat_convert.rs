//! `vla-mesh convert --model DIR` on the authors' VAT checkpoint folder of shared/golden/vat_tiny
//! (`vision_backbone--10_checkpoint.pt`, `action_head--10_checkpoint.pt`,
//! `dataset_statistics.json`), through the real binary.
//!
//! What must hold: the converted folder's `model.safetensors` holds exactly the golden
//! `model.safetensors`'s tensors (names, shapes, every bit), whether its config comes from
//! `--config`/`--eval-config` or from `--preset vat-tiny`, and the converted folder runs to the
//! same actions as the golden folder. A folder without a config source, or with a preset of
//! another size, is refused before anything is written; VAT-only flags on a Foundry-VLA folder
//! are refused.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{golden_dir, scratch, BIN};
use vla_runtime::models::vat::{VatInput, VatModel};
use vla_runtime::weights::WeightFile;

const CHECKPOINT: &str = "vat_tiny/checkpoints/vat_tiny_libero_spatial--10_ckpt";

fn convert(args: &[&str]) -> Output {
    Command::new(BIN)
        .arg("convert")
        .args(args)
        .output()
        .expect("run vla-mesh convert")
}

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

fn assert_success(out: &Output) {
    assert!(
        out.status.success(),
        "convert failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn assert_refused(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "expected a refusal, got {:?}: {stderr}",
        out.status
    );
    assert!(stderr.contains(needle), "{stderr:?} lacks {needle:?}");
}

/// Every tensor of both files, by name: same names, shapes and bits.
fn assert_same_weights(got: &Path, want: &Path) {
    let (got, want) = (
        WeightFile::open(got).unwrap(),
        WeightFile::open(want).unwrap(),
    );
    let (got, want) = (got.weights().unwrap(), want.weights().unwrap());
    let (mut got_keys, mut want_keys) = (got.keys(), want.keys());
    got_keys.sort();
    want_keys.sort();
    assert_eq!(got_keys, want_keys, "tensor names differ");
    assert_eq!(
        want_keys.len(),
        160,
        "the golden model has 144 backbone + 16 head tensors"
    );
    for name in &want_keys {
        let (gs, gv) = got.get_any(name).unwrap();
        let (ws, wv) = want.get_any(name).unwrap();
        assert_eq!(gs, ws, "{name}: shape");
        assert!(
            gv.iter().zip(&wv).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{name}: values differ"
        );
    }
}

/// The golden batch's un-normalised actions from the model folder `dir`.
fn golden_actions(golden: &Path, dir: &Path) -> Vec<f64> {
    let file = WeightFile::open(&golden.join("vat_tiny/inputs.safetensors")).unwrap();
    let w = file.weights().unwrap();
    let (shape, pixels) = w.get_any("pixel_values").unwrap();
    let (_, ids) = w.get_i64("task_id").unwrap();
    let model = VatModel::load(dir).unwrap();
    let c = model.config();
    let per = pixels.len() / shape[0];
    let batch: Vec<VatInput> = (0..shape[0])
        .map(|i| VatInput {
            pixels: &pixels[i * per..(i + 1) * per],
            cameras: c.cameras,
            height: c.img_size,
            width: c.img_size,
            task_id: ids[i] as u32,
        })
        .collect();
    model
        .unnormalize(&model.forward(&batch, None).unwrap())
        .unwrap()
}

fn fresh(root: &Path, name: &str) -> PathBuf {
    let dir = root.join(name);
    std::fs::remove_dir_all(&dir).ok();
    dir
}

#[test]
fn the_authors_checkpoint_folder_converts_to_the_golden_weights() {
    let Some(golden) = golden_dir() else { return };
    let root = scratch("vat-convert");
    let ckpt = golden.join(CHECKPOINT);
    let want = golden.join("vat_tiny/model.safetensors");
    let reference = golden_actions(&golden, &golden.join("vat_tiny"));

    // Config files given explicitly: the golden folder's own.
    let out = fresh(&root, "explicit");
    let config = golden.join("vat_tiny/config.json");
    let eval = golden.join("vat_tiny/eval_config.yaml");
    assert_success(&convert(&[
        "--model",
        path(&ckpt),
        "--out",
        path(&out),
        "--config",
        path(&config),
        "--eval-config",
        path(&eval),
    ]));
    assert_same_weights(&out.join("model.safetensors"), &want);
    for file in ["config.json", "eval_config.yaml", "dataset_statistics.json"] {
        let (a, b) = (
            std::fs::read(out.join(file)).unwrap(),
            std::fs::read(golden.join("vat_tiny").join(file)).unwrap(),
        );
        assert_eq!(a, b, "{file} is copied unchanged");
    }
    assert_eq!(
        golden_actions(&golden, &out),
        reference,
        "the converted folder runs differently"
    );

    // Config from the preset; the suite comes from the statistics file's key.
    let out = fresh(&root, "preset");
    assert_success(&convert(&[
        "--model",
        path(&ckpt),
        "--out",
        path(&out),
        "--preset",
        "vat-tiny",
    ]));
    assert_same_weights(&out.join("model.safetensors"), &want);
    let eval = std::fs::read_to_string(out.join("eval_config.yaml")).unwrap();
    assert!(
        eval.contains("task_suite_name: \"libero_spatial\""),
        "{eval}"
    );
    assert_eq!(
        golden_actions(&golden, &out),
        reference,
        "the preset-configured folder runs differently"
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn conversions_without_a_fitting_config_are_refused_before_writing() {
    let Some(golden) = golden_dir() else { return };
    let root = scratch("vat-convert-refused");
    let ckpt = golden.join(CHECKPOINT);

    let out = fresh(&root, "no-config");
    assert_refused(
        &convert(&["--model", path(&ckpt), "--out", path(&out)]),
        "--config FILE",
    );
    assert!(
        !out.join("model.safetensors").exists(),
        "nothing is written without a config"
    );

    let out = fresh(&root, "wrong-size");
    assert_refused(
        &convert(&[
            "--model",
            path(&ckpt),
            "--out",
            path(&out),
            "--preset",
            "vat-libero",
        ]),
        "the config implies",
    );
    assert!(
        !out.join("model.safetensors").exists(),
        "nothing is written for a mismatched config"
    );

    let out = fresh(&root, "bad-suite");
    assert_refused(
        &convert(&[
            "--model",
            path(&ckpt),
            "--out",
            path(&out),
            "--preset",
            "vat-tiny",
            "--suite",
            "libero_10",
        ]),
        "libero_10_no_noops",
    );

    // VAT-only flags on a Foundry-VLA folder, whose own conversion stays as it was.
    let foundry = golden.join("tiny_add_causal");
    assert_refused(
        &convert(&["--model", path(&foundry), "--out", path(&root.join("x"))]),
        "VAT checkpoint folders only",
    );
    std::fs::remove_dir_all(&root).ok();
}
