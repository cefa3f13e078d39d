//! Shared helpers of the golden-fixture tests: locating `shared/golden`, reading tensors from
//! safetensors files and comparing arrays.
#![allow(dead_code)]

use std::path::PathBuf;

/// `<CARGO_MANIFEST_DIR>/../../../shared/golden/policy_io`, or `$VLA_GOLDEN_DIR/policy_io`.
/// `None` (with a notice) when absent, unless `CI=true`, where a missing folder fails the test.
pub fn policy_io_dir() -> Option<PathBuf> {
    let root = match std::env::var_os("VLA_GOLDEN_DIR") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden"),
    };
    let dir = root.join("policy_io");
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("golden fixtures not found at {} (CI=true)", dir.display());
    }
    eprintln!(
        "notice: golden fixtures not found at {}; skipping",
        dir.display()
    );
    None
}

/// A loaded safetensors file.
pub struct Tensors {
    bytes: Vec<u8>,
}

/// One tensor: shape and raw little-endian bytes.
pub struct Raw<'a> {
    pub shape: Vec<usize>,
    pub dtype: safetensors::Dtype,
    pub data: &'a [u8],
}

impl Tensors {
    pub fn open(path: &std::path::Path) -> Self {
        Self {
            bytes: std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        }
    }

    pub fn raw(&self, name: &str) -> Raw<'_> {
        let st = safetensors::SafeTensors::deserialize(&self.bytes).expect("valid safetensors");
        let t = st
            .tensor(name)
            .unwrap_or_else(|e| panic!("tensor {name}: {e}"));
        let (start, len) = {
            let base = self.bytes.as_ptr() as usize;
            (t.data().as_ptr() as usize - base, t.data().len())
        };
        Raw {
            shape: t.shape().to_vec(),
            dtype: t.dtype(),
            data: &self.bytes[start..start + len],
        }
    }

    pub fn f32(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let r = self.raw(name);
        assert_eq!(r.dtype, safetensors::Dtype::F32, "{name}");
        (
            r.shape,
            r.data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }

    pub fn f64(&self, name: &str) -> (Vec<usize>, Vec<f64>) {
        let r = self.raw(name);
        assert_eq!(r.dtype, safetensors::Dtype::F64, "{name}");
        (
            r.shape,
            r.data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        )
    }

    pub fn u8(&self, name: &str) -> (Vec<usize>, Vec<u8>) {
        let r = self.raw(name);
        assert_eq!(r.dtype, safetensors::Dtype::U8, "{name}");
        (r.shape, r.data.to_vec())
    }
}

/// Largest absolute difference, asserting equal lengths.
pub fn max_abs_diff(what: &str, got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
}

/// Asserts `|got − want| <= atol + rtol·|want|` everywhere.
pub fn assert_close(what: &str, got: &[f64], want: &[f64], atol: f64, rtol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        assert!(
            (a - b).abs() <= atol + rtol * b.abs(),
            "{what}[{i}]: got {a:e}, want {b:e} (diff {:e})",
            (a - b).abs()
        );
    }
}

pub fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}
