//! Bad requests and bad model folders get typed errors that name the input, field or tensor.

use std::path::{Path, PathBuf};

use vla_runtime::models::vat::init::{write_model, Preset};
use vla_runtime::models::vat::{VatInput, VatModel};
use vla_runtime::weights::{write_safetensors, NamedTensor, StoreAs, WeightFile};
use vla_runtime::RuntimeError;

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("vla-vat-inputs-{name}-{}", std::process::id()))
}

fn tiny(name: &str) -> PathBuf {
    let out = temp(name);
    write_model(Preset::VatTiny, 2, &out).unwrap();
    out
}

fn input_error(result: Result<Vec<f32>, RuntimeError>) -> (String, String) {
    match result {
        Err(RuntimeError::InvalidInput { name, message }) => (name, message),
        other => panic!(
            "expected an InvalidInput error, got {:?}",
            other.map(|v| v.len())
        ),
    }
}

#[test]
fn requests_with_the_wrong_cameras_size_values_or_task_are_rejected_by_name() {
    let dir = tiny("req");
    let model = VatModel::load(&dir).unwrap();
    let cfg = model.config().clone();
    let side = cfg.img_size;
    let good = vec![0.1f32; cfg.cameras * 3 * side * side];
    let ok = VatInput {
        pixels: &good,
        cameras: cfg.cameras,
        height: side,
        width: side,
        task_id: 0,
    };
    assert!(model.forward(&[ok], None).is_ok());

    let one_camera = vec![0.1f32; 3 * side * side];
    let (name, message) = input_error(model.forward(
        &[
            ok,
            VatInput {
                pixels: &one_camera,
                cameras: 1,
                ..ok
            },
        ],
        None,
    ));
    assert_eq!(name, "pixel_values");
    assert!(
        message.contains("sample 1") && message.contains("1 cameras"),
        "{message}"
    );

    let small = vec![0.1f32; cfg.cameras * 3 * 112 * 112];
    let (name, message) = input_error(model.forward(
        &[VatInput {
            pixels: &small,
            height: 112,
            width: 112,
            ..ok
        }],
        None,
    ));
    assert_eq!(name, "pixel_values");
    assert!(
        message.contains("112×112") && message.contains("224×224"),
        "{message}"
    );

    let (name, message) = input_error(model.forward(
        &[VatInput {
            pixels: &good[1..],
            ..ok
        }],
        None,
    ));
    assert_eq!(name, "pixel_values");
    assert!(message.contains("values"), "{message}");

    let mut nan = good.clone();
    nan[77] = f32::NAN;
    let (name, message) = input_error(model.forward(&[VatInput { pixels: &nan, ..ok }], None));
    assert_eq!(name, "pixel_values");
    assert!(message.contains("77"), "{message}");

    let (name, message) = input_error(model.forward(
        &[VatInput {
            task_id: cfg.num_tasks as u32,
            ..ok
        }],
        None,
    ));
    assert_eq!(name, "task_id");
    assert!(
        message.contains("30") && message.contains("0..30"),
        "{message}"
    );

    let (name, _) = input_error(model.forward(&[], None));
    assert_eq!(name, "batch");

    match model.task_id("pick up the black bowl and dance") {
        Err(RuntimeError::InvalidInput { name, message }) => {
            assert_eq!(name, "instruction");
            assert!(message.contains("libero_spatial"), "{message}");
        }
        other => panic!("expected an unknown-instruction error, got {other:?}"),
    }
    assert!(matches!(
        model.pixels_from_rgb8(&[0u8; 10], 2, side, side),
        Err(RuntimeError::InvalidInput { name, .. }) if name == "images_uint8"
    ));
    std::fs::remove_dir_all(&dir).ok();
}

/// Rewrites `dir/model.safetensors` through `edit` on its tensor list.
fn rewrite(dir: &Path, edit: impl FnOnce(&mut Vec<NamedTensor>)) {
    let path = dir.join("model.safetensors");
    let mut tensors: Vec<NamedTensor> = {
        let file = WeightFile::open(&path).unwrap();
        let w = file.weights().unwrap();
        w.keys()
            .into_iter()
            .map(|k| {
                let (shape, data) = w.get_any(&k).unwrap();
                NamedTensor::f32(k, shape, data)
            })
            .collect()
    };
    edit(&mut tensors);
    write_safetensors(&path, &tensors, StoreAs::F32).unwrap();
}

#[test]
fn checkpoints_load_strictly_unused_keys_included() {
    // A dropped block's tensor missing is an error, although the forward never reads it.
    let dir = tiny("missing");
    rewrite(&dir, |t| {
        t.retain(|x| x.name != "blocks.3.mlp_act.fc2.bias")
    });
    match VatModel::load(&dir) {
        Err(RuntimeError::MissingTensor { key }) => assert_eq!(key, "blocks.3.mlp_act.fc2.bias"),
        other => panic!("expected a missing tensor, got {:?}", other.map(|_| ())),
    }
    std::fs::remove_dir_all(&dir).ok();

    let dir = tiny("extra");
    rewrite(&dir, |t| {
        t.push(NamedTensor::f32(
            "blocks.4.norm1_act.weight",
            vec![48],
            vec![1.0; 48],
        ))
    });
    match VatModel::load(&dir) {
        Err(RuntimeError::Config { message, .. }) => {
            assert!(message.contains("blocks.4.norm1_act.weight"), "{message}")
        }
        other => panic!(
            "expected an unexpected-key error, got {:?}",
            other.map(|_| ())
        ),
    }
    std::fs::remove_dir_all(&dir).ok();

    let dir = tiny("shape");
    rewrite(&dir, |t| {
        for x in t.iter_mut().filter(|x| x.name == "task_embedding.weight") {
            *x = NamedTensor::f32(x.name.clone(), vec![10, 48], vec![0.0; 480]);
        }
    });
    match VatModel::load(&dir) {
        Err(RuntimeError::ShapeMismatch {
            key,
            expected,
            actual,
        }) => {
            assert_eq!(key, "task_embedding.weight");
            assert_eq!((expected, actual), (vec![30, 48], vec![10, 48]));
        }
        other => panic!("expected a shape mismatch, got {:?}", other.map(|_| ())),
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn config_and_statistics_problems_name_the_field() {
    let dir = tiny("cfg");
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(
        &path,
        text.replace("\"num_cameras\": 2", "\"num_cameras\": 4"),
    )
    .unwrap();
    match VatModel::load(&dir) {
        Err(RuntimeError::Config { field, .. }) => assert_eq!(field, "model.num_cameras"),
        other => panic!("expected a config error, got {:?}", other.map(|_| ())),
    }
    std::fs::write(&path, &text).unwrap();
    std::fs::write(
        &path,
        text.replace("\"end_lastlayer\": 2", "\"end_lastlayer\": 3"),
    )
    .unwrap();
    match VatModel::load(&dir) {
        Err(RuntimeError::Config { field, .. }) => {
            assert!(
                field.starts_with("model.depth_run") || field.contains("end_lastlayer"),
                "{field}"
            )
        }
        other => panic!("expected a config error, got {:?}", other.map(|_| ())),
    }
    std::fs::write(&path, &text).unwrap();

    let stats = dir.join("dataset_statistics.json");
    let s = std::fs::read_to_string(&stats).unwrap();
    std::fs::write(
        &stats,
        s.replace("libero_spatial_no_noops", "libero_goal_no_noops"),
    )
    .unwrap();
    match VatModel::load(&dir) {
        Err(RuntimeError::Config { field, message }) => {
            assert_eq!(field, "unnorm_key");
            assert!(message.contains("libero_spatial_no_noops"), "{message}");
        }
        other => panic!(
            "expected a statistics key error, got {:?}",
            other.map(|_| ())
        ),
    }
    std::fs::remove_dir_all(&dir).ok();
}
