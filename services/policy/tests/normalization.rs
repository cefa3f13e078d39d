//! `normalization.safetensors`: center/scale, normalize and denormalize for the LBM, mixed and
//! uncentered normalizer configs, checked bit for bit (README: bit-exact with the formula's op
//! order; recommended tolerance 1e-6).

mod common;

use common::{policy_io_dir, Tensors};
use vla_policy::config::{NormalizationParams, RoboticsDataParams, Stats};
use vla_policy::{PolicyError, RoboticsNormalizer, WindowShape};

struct Fixture {
    tensors: Tensors,
    data: RoboticsDataParams,
    stats: Stats,
    dir: std::path::PathBuf,
}

fn fixture() -> Option<Fixture> {
    let dir = policy_io_dir()?;
    Some(Fixture {
        tensors: Tensors::open(&dir.join("normalization.safetensors")),
        data: RoboticsDataParams::from_file(&dir.join("config_processor.yaml")).unwrap(),
        stats: Stats::from_file(&dir.join("stats.json")).unwrap(),
        dir,
    })
}

fn normalizer(fx: &Fixture, file: &str) -> RoboticsNormalizer {
    let params = NormalizationParams::from_file(&fx.dir.join(file)).unwrap();
    RoboticsNormalizer::new(params, fx.stats.clone()).unwrap()
}

fn assert_bits(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let bad: Vec<_> = got
        .iter()
        .zip(want)
        .enumerate()
        .filter(|(_, (a, b))| a.to_bits() != b.to_bits())
        .collect();
    assert!(
        bad.is_empty(),
        "{what}: {} of {} differ, first {:?}",
        bad.len(),
        got.len(),
        bad.first()
    );
}

/// Applies `op` per field over a [B, T, sum(dims)] window, concatenating like the reference.
fn per_field(
    n: &RoboticsNormalizer,
    fields: &[String],
    values: &[f32],
    shape: &[usize],
    anchor: usize,
    denorm: bool,
) -> Vec<f32> {
    let (b, t, w) = (shape[0], shape[1], shape[2]);
    let mut out = vec![0f32; values.len()];
    let mut offset = 0;
    for f in fields {
        let d = n.field_dimension(f).unwrap();
        let slice: Vec<f32> = values
            .chunks_exact(w)
            .flat_map(|row| row[offset..offset + d].to_vec())
            .collect();
        let ws = WindowShape {
            batch: b,
            timesteps: t,
            dim: d,
        };
        let r = if denorm {
            n.denormalize(f, &slice, ws, Some(anchor))
        } else {
            n.normalize(f, &slice, ws, Some(anchor))
        }
        .unwrap();
        for (row_out, row_in) in out.chunks_exact_mut(w).zip(r.chunks_exact(d)) {
            row_out[offset..offset + d].copy_from_slice(row_in);
        }
        offset += d;
    }
    assert_eq!(offset, w);
    out
}

#[test]
fn centers_and_scales_match_for_every_config() {
    let Some(fx) = fixture() else { return };
    for (case, file) in [
        ("lbm", "config_normalizer.yaml"),
        ("mixed", "config_normalizer_mixed.yaml"),
        ("uncentered", "config_normalizer_uncentered.yaml"),
    ] {
        let n = normalizer(&fx, file);
        for f in n.params().include_fields.clone() {
            let norm = n
                .field_normalization(&f)
                .unwrap()
                .expect("included fields are normalized");
            let (cs, c) = fx.tensors.f32(&format!("{case}.center.{f}"));
            let (_, s) = fx.tensors.f32(&format!("{case}.scale.{f}"));
            assert_eq!(
                cs.iter().product::<usize>(),
                norm.center.len(),
                "{case} {f} shape {cs:?}"
            );
            assert_bits(&format!("{case} center {f}"), &norm.center, &c);
            assert_bits(&format!("{case} scale {f}"), &norm.scale, &s);
        }
    }
}

#[test]
fn mixed_config_uses_the_substring_fallback() {
    let Some(fx) = fixture() else { return };
    let n = normalizer(&fx, "config_normalizer_mixed.yaml");
    let c = n.field_config("robot__action__poses__left::panda__xyz_relative");
    assert_eq!(c.method.as_str(), "std");
    assert_eq!(c.epsilon, 1e-3);
}

#[test]
fn normalize_and_denormalize_match_bitwise() {
    let Some(fx) = fixture() else { return };
    let actions = &fx.data.action_fields;
    let proprio = &fx.data.proprioception_fields;
    for (case, file) in [
        ("lbm", "config_normalizer.yaml"),
        ("mixed", "config_normalizer_mixed.yaml"),
        ("uncentered", "config_normalizer_uncentered.yaml"),
    ] {
        let n = normalizer(&fx, file);
        let run = |input: &str, output: &str, fields: &[String], anchor: usize, denorm: bool| {
            let (shape, x) = fx.tensors.f32(input);
            let (_, want) = fx.tensors.f32(&format!("{case}.{output}"));
            let got = per_field(&n, fields, &x, &shape, anchor, denorm);
            assert_bits(&format!("{case}.{output}"), &got, &want);
            got
        };
        run("input.actions_raw", "actions_normalized", actions, 2, false);
        run("input.proprio_raw", "proprio_normalized", proprio, 2, false);
        run(
            "input.full_window_actions_raw",
            "full_window_actions_normalized",
            actions,
            5,
            false,
        );
        run(
            "input.alt_anchor_actions_raw",
            "alt_anchor_actions_normalized",
            actions,
            1,
            false,
        );
        run(
            "input.model_output_normalized",
            "model_output_denormalized",
            actions,
            2,
            true,
        );

        // Round trip of the raw actions: README bound 7.5e-9.
        let (shape, x) = fx.tensors.f32("input.actions_raw");
        let y = per_field(&n, actions, &x, &shape, 2, false);
        let back = per_field(&n, actions, &y, &shape, 2, true);
        let err = x
            .iter()
            .zip(&back)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(err <= 7.5e-9, "{case}: round trip error {err:e}");
    }
}

#[test]
fn stats_fields_outside_include_fields_pass_through() {
    let Some(fx) = fixture() else { return };
    let n = normalizer(&fx, "config_normalizer.yaml");
    let ws = WindowShape {
        batch: 1,
        timesteps: 1,
        dim: 1,
    };
    // In stats.json but not included: returned unchanged.
    let out = n
        .normalize(
            "robot__actual__grippers__left::panda_hand",
            &[0.5],
            ws,
            Some(0),
        )
        .unwrap();
    assert_eq!(out, vec![0.5]);
    // Neither included nor in stats: an error naming the field.
    let err = n
        .normalize(
            "robot__actual__grippers__left::panda_hnd",
            &[0.5],
            ws,
            Some(0),
        )
        .unwrap_err();
    assert!(matches!(err, PolicyError::UnknownField { ref field } if field.ends_with("panda_hnd")));
}

#[test]
fn removing_a_needed_statistic_is_a_named_error() {
    let Some(fx) = fixture() else { return };
    let params = NormalizationParams::from_file(&fx.dir.join("config_normalizer.yaml")).unwrap();
    let mut stats = fx.stats.clone();
    let f = "robot__actual__poses__left::panda__xyz";
    stats.fields.get_mut(f).unwrap().percentile_99_per_timestep = None;
    let err = RoboticsNormalizer::new(params.clone(), stats).unwrap_err();
    assert!(
        matches!(err, PolicyError::MissingStatsKey { ref field, ref key, .. } if field == f && key == "percentile_99_per_timestep"),
        "{err}"
    );
    let mut stats = fx.stats.clone();
    stats.fields.remove(f);
    let err = RoboticsNormalizer::new(params, stats).unwrap_err();
    assert!(err.to_string().contains(f), "{err}");
}

#[test]
fn a_window_longer_than_the_stats_is_refused() {
    let Some(fx) = fixture() else { return };
    let n = normalizer(&fx, "config_normalizer.yaml");
    let f = "robot__action__grippers__left::panda_hand";
    // 27 steps around anchor 2 would need stats rows [3, 30) of 26.
    let ws = WindowShape {
        batch: 1,
        timesteps: 27,
        dim: 1,
    };
    let err = n.normalize(f, &[0.0; 27], ws, Some(2)).unwrap_err();
    assert!(
        matches!(
            err,
            PolicyError::WindowOutOfRange {
                start: 3,
                end: 30,
                stats_timesteps: 26,
                ..
            }
        ),
        "{err}"
    );
}
