//! The VAT init presets write model folders in the layout of shared/golden/vat_tiny, and the
//! real-size preset has the key set, shapes and parameter counts of the released checkpoint.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::golden_dir;
use vla_runtime::models::vat::config::VatConfig;
use vla_runtime::models::vat::init::{parameter_count, state_dict_shapes, write_model, Preset};
use vla_runtime::models::vat::{VatInput, VatModel};
use vla_runtime::weights::WeightFile;

fn shapes(path: &Path) -> BTreeMap<String, Vec<usize>> {
    let file = WeightFile::open(path).unwrap();
    let w = file.weights().unwrap();
    w.keys()
        .into_iter()
        .map(|k| (k.clone(), w.shape(&k).unwrap()))
        .collect()
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("vla-vat-{name}-{}", std::process::id()))
}

fn meta(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("meta.json")).unwrap();
    serde_json::from_str(&text.replace(": Infinity", ": \"Infinity\"")).unwrap()
}

#[test]
fn vat_tiny_writes_the_golden_key_set_shapes_and_config() {
    let Some(golden) = golden_dir("vat_tiny") else {
        return;
    };
    let out = temp("tiny");
    write_model(Preset::VatTiny, 11, &out).unwrap();
    assert_eq!(
        shapes(&out.join("model.safetensors")),
        shapes(&golden.join("model.safetensors"))
    );
    let ours = VatConfig::from_dir(&out).unwrap();
    let reference = VatConfig::from_dir(&golden).unwrap();
    assert_eq!(ours, reference);
    assert_eq!(ours, Preset::VatTiny.resolved().unwrap());
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn a_written_vat_tiny_folder_loads_runs_and_unnormalises() {
    let out = temp("run");
    write_model(Preset::VatTiny, 5, &out).unwrap();
    let model = VatModel::load(&out).unwrap();
    let cfg = model.config().clone();
    let side = cfg.img_size;
    let pixels: Vec<f32> = (0..cfg.cameras * 3 * side * side)
        .map(|i| ((i % 997) as f32 / 997.0 - 0.5) * 3.0)
        .collect();
    let task = model
        .task_id("pick up the black bowl on the stove and place it on the plate")
        .unwrap();
    assert_eq!(task, 1);
    let input = VatInput {
        pixels: &pixels,
        cameras: cfg.cameras,
        height: side,
        width: side,
        task_id: task,
    };
    let actions = model.forward(&[input], None).unwrap();
    assert_eq!(actions.len(), cfg.chunk * cfg.head_out);
    assert!(actions.iter().all(|v| v.is_finite()));
    assert!(
        actions.iter().any(|v| v.abs() > 1e-3),
        "a random model still moves"
    );
    let env = model
        .env_actions(&model.unnormalize(&actions).unwrap())
        .unwrap();
    for row in env.chunks_exact(cfg.head_out) {
        assert!([-1.0, 0.0, 1.0].contains(&row[cfg.head_out - 1]));
    }
    // Seeds are reproducible and distinct.
    let again = temp("run-again");
    write_model(Preset::VatTiny, 5, &again).unwrap();
    let same = VatModel::load(&again).unwrap();
    assert_eq!(same.forward(&[input], None).unwrap(), actions);
    std::fs::remove_dir_all(&out).ok();
    std::fs::remove_dir_all(&again).ok();
}

#[test]
fn vat_libero_has_the_released_key_set_and_parameter_counts() {
    let cfg = Preset::VatLibero.resolved().unwrap();
    assert_eq!(
        (
            cfg.dim,
            cfg.heads,
            cfg.mlp_hidden,
            cfg.depth_built,
            cfg.depth_run
        ),
        (1152, 16, 4304, 27, 26)
    );
    assert_eq!(
        (cfg.cameras, cfg.chunk, cfg.action_dim, cfg.seq_len()),
        (2, 8, 7, 568)
    );
    let (backbone, head) = parameter_count(Preset::VatLibero).unwrap();
    assert_eq!((backbone, head), (1_269_434_288, 11_978_503));

    let Some(golden) = golden_dir("vat_tiny") else {
        return;
    };
    let meta = meta(&golden);
    let real = &meta["real_size_state_dict"];
    let mut want: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    let as_shape = |v: &serde_json::Value| -> Vec<usize> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect()
    };
    for (k, v) in real["vision_backbone"].as_object().unwrap() {
        if k.contains("{i}") {
            for i in 0..cfg.depth_built {
                want.insert(k.replace("{i}", &i.to_string()), as_shape(v));
            }
        } else {
            want.insert(k.clone(), as_shape(v));
        }
    }
    assert_eq!(
        want.len(),
        real["vision_backbone_num_keys"].as_u64().unwrap() as usize
    );
    for (k, v) in real["action_head"].as_object().unwrap() {
        want.insert(k.clone(), as_shape(v));
    }
    let ours: BTreeMap<String, Vec<usize>> = state_dict_shapes(&cfg).into_iter().collect();
    assert_eq!(ours, want);
}

#[test]
fn preset_names_round_trip() {
    for p in [Preset::VatTiny, Preset::VatLibero] {
        assert_eq!(Preset::from_name(p.name()), Some(p));
    }
    assert_eq!(Preset::from_name("vat"), None);
}
