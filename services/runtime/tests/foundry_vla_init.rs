//! `init-model` presets write a model folder in exactly vla_foundry's layout.

mod common;

use std::collections::BTreeMap;

use common::golden_dir;
use vla_runtime::models::foundry_vla::init::parameter_count;
use vla_runtime::models::foundry_vla::init::{demo_prompt, element_count, write_model, Preset};
use vla_runtime::models::foundry_vla::{FoundryVla, FoundryVlaConfig, SampleInputs};
use vla_runtime::noise::gaussian_noise;
use vla_runtime::weights::{StoreAs, WeightFile};

fn shapes(path: &std::path::Path) -> BTreeMap<String, Vec<usize>> {
    let file = WeightFile::open(path).unwrap();
    let w = file.weights().unwrap();
    w.keys()
        .into_iter()
        .map(|k| (k.clone(), w.shape(&k).unwrap()))
        .collect()
}

#[test]
fn the_tiny_preset_has_the_golden_key_set_shapes_and_config() {
    let Some(golden) = golden_dir("tiny_add_causal") else {
        return;
    };
    let out = std::env::temp_dir().join(format!("vla-init-tiny-{}", std::process::id()));
    write_model(Preset::Tiny, 3, &out, StoreAs::F32, &|_| {}).unwrap();
    assert_eq!(
        shapes(&out.join("model.safetensors")),
        shapes(&golden.join("model.safetensors"))
    );
    let ours = FoundryVlaConfig::from_dir(&out).unwrap();
    let reference = FoundryVlaConfig::from_dir(&golden).unwrap();
    assert_eq!(ours.vit, reference.vit);
    assert_eq!(ours.llm, reference.llm);
    assert_eq!(ours.head, reference.head);
    assert_eq!(
        (
            ours.cond_layers,
            ours.conditioning,
            ours.clamp,
            ours.horizon(),
            ours.images_per_sample
        ),
        (
            reference.cond_layers,
            reference.conditioning,
            reference.clamp,
            reference.horizon(),
            reference.images_per_sample
        )
    );
    let total: usize = shapes(&out.join("model.safetensors"))
        .values()
        .map(|s| s.iter().product::<usize>())
        .sum();
    assert_eq!(total, element_count(Preset::Tiny).unwrap());

    // The written model runs, and a different seed gives a different model.
    let model = FoundryVla::load(&out).unwrap();
    let cfg = &model.config;
    let (t, a, side) = (cfg.horizon(), cfg.action_dim, cfg.vit.img_size);
    let sample = SampleInputs {
        input_ids: demo_prompt(cfg, cfg.images_per_sample, 5, 1),
        pixel_values: gaussian_noise(1, cfg.images_per_sample * 3 * side * side),
        image_count: cfg.images_per_sample,
        image_height: side,
        image_width: side,
        proprio: vec![0.1; cfg.proprio_steps() * cfg.proprio_dim],
        actions: vec![0.2; t * a],
        past_mask: (0..t).map(|i| i < cfg.past).collect(),
        noise: gaussian_noise(2, t * a),
    };
    let first = model
        .generate(std::slice::from_ref(&sample), 8, None)
        .unwrap();
    assert!(first.iter().all(|v| v.is_finite() && v.abs() <= 1.5));
    let other = std::env::temp_dir().join(format!("vla-init-tiny-b-{}", std::process::id()));
    write_model(Preset::Tiny, 4, &other, StoreAs::F32, &|_| {}).unwrap();
    let second = FoundryVla::load(&other)
        .unwrap()
        .generate(&[sample], 8, None)
        .unwrap();
    assert_ne!(first, second);
    std::fs::remove_dir_all(&out).ok();
    std::fs::remove_dir_all(&other).ok();
}

#[test]
fn the_1_7b_preset_matches_the_spec_parameter_count() {
    // shared/spec/foundry-vla.md §4: 1,852,202,260 parameters with 20-d actions, 18-d proprio.
    assert_eq!(
        parameter_count(Preset::FoundryVla1_7b).unwrap(),
        1_852_202_260
    );
}
