//! Shared helpers for the parity tests: locating shared/golden and comparing tensors.

#![allow(dead_code)]

use std::path::PathBuf;

use vla_runtime::trace::TraceData;

/// The golden fixture folder `name`, or `None` (with a notice) when it is absent outside CI.
/// Under CI (`CI=true`) a missing fixture is a failure, never a skip.
pub fn golden_dir(name: &str) -> Option<PathBuf> {
    let root = std::env::var_os("VLA_GOLDEN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden")
        });
    let dir = root.join(name);
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("golden fixture {} is missing under CI", dir.display());
    }
    eprintln!(
        "notice: golden fixture {} not found; skipping",
        dir.display()
    );
    None
}

/// Reads meta.json of a golden set.
pub fn meta(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("meta.json")).expect("meta.json");
    serde_json::from_str(&text).expect("meta.json parses")
}

/// Worst ratio of |got − want| to `atol + rtol·|want|` (≤ 1 passes), and the index.
pub fn worst_ratio(got: &[f32], want: &[f32], atol: f64, rtol: f64) -> (f64, usize) {
    assert_eq!(got.len(), want.len(), "lengths differ");
    let mut worst = (0.0, 0);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let bound = atol + rtol * (w as f64).abs();
        let ratio = if g.is_finite() {
            ((g - w) as f64).abs() / bound
        } else {
            f64::INFINITY
        };
        if ratio > worst.0 {
            worst = (ratio, i);
        }
    }
    worst
}

/// The traced tensor as f32 values, or panics naming it.
pub fn f32s(data: &TraceData, name: &str) -> Vec<f32> {
    match data {
        TraceData::F32(v) => v.clone(),
        TraceData::I64(_) => panic!("{name} is an integer tensor"),
    }
}
