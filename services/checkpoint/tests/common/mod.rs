//! Shared helpers of the integration tests: locating the golden fixtures, scratch folders, and
//! rewriting a `.pt` zip entry by entry (to build corrupt or recompressed variants of the real
//! fixtures with valid CRCs).

#![allow(dead_code)]

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use zip::write::SimpleFileOptions;
use zip::CompressionMethod;

/// The golden folder, or `None` (after a notice) when it is absent outside CI.
pub fn golden_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("VLA_GOLDEN_DIR") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden"),
    };
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "golden fixtures missing at {} (set VLA_GOLDEN_DIR)",
        dir.display()
    );
    eprintln!(
        "notice: golden fixtures not found at {}; skipping",
        dir.display()
    );
    None
}

/// A fresh, empty folder unique to this process and `name`.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vla-checkpoint-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch folder");
    dir
}

/// What to do with one entry while rewriting an archive.
pub enum Edit {
    Keep,
    Drop,
    Replace(Vec<u8>),
}

/// Copies the zip at `src` to `dst`, entry by entry in the original order, applying `edit` to
/// each (name, bytes) and storing every entry with `method`.
pub fn rewrite_zip(
    src: &Path,
    dst: &Path,
    method: CompressionMethod,
    mut edit: impl FnMut(&str, &[u8]) -> Edit,
) {
    let mut archive = zip::ZipArchive::new(std::fs::File::open(src).expect("open fixture"))
        .expect("fixture is a zip");
    let mut out = zip::ZipWriter::new(std::fs::File::create(dst).expect("create rewritten zip"));
    let options = SimpleFileOptions::default().compression_method(method);
    for i in 0..archive.len() {
        let mut entry = archive.by_index(i).expect("fixture entry");
        let name = entry.name().to_string();
        let mut bytes = Vec::new();
        entry.read_to_end(&mut bytes).expect("read fixture entry");
        let bytes = match edit(&name, &bytes) {
            Edit::Keep => bytes,
            Edit::Drop => continue,
            Edit::Replace(b) => b,
        };
        out.start_file(name, options).expect("start entry");
        out.write_all(&bytes).expect("write entry");
    }
    out.finish().expect("finish zip");
}

/// The tensors of a safetensors file as (name, dtype, shape, bytes), sorted by name.
pub fn read_safetensors(path: &Path) -> Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).expect("read safetensors");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse safetensors");
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(name, v)| (name, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The same listing for a state dict.
pub fn listing(
    dict: &vla_checkpoint::StateDict,
) -> Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let mut out: Vec<_> = dict
        .iter()
        .map(|(name, t)| {
            (
                name.to_string(),
                st_dtype(t.dtype),
                t.shape.clone(),
                t.data.clone(),
            )
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn st_dtype(d: vla_checkpoint::Dtype) -> safetensors::Dtype {
    use vla_checkpoint::Dtype;
    match d {
        Dtype::F32 => safetensors::Dtype::F32,
        Dtype::F64 => safetensors::Dtype::F64,
        Dtype::F16 => safetensors::Dtype::F16,
        Dtype::BF16 => safetensors::Dtype::BF16,
        Dtype::I64 => safetensors::Dtype::I64,
        Dtype::I32 => safetensors::Dtype::I32,
        Dtype::I16 => safetensors::Dtype::I16,
        Dtype::I8 => safetensors::Dtype::I8,
        Dtype::U8 => safetensors::Dtype::U8,
        Dtype::Bool => safetensors::Dtype::BOOL,
    }
}

/// Asserts two listings are equal, reporting the first differing tensor by name.
pub fn assert_same_tensors(
    got: &[(String, safetensors::Dtype, Vec<usize>, Vec<u8>)],
    want: &[(String, safetensors::Dtype, Vec<usize>, Vec<u8>)],
) {
    let got_names: Vec<_> = got.iter().map(|t| &t.0).collect();
    let want_names: Vec<_> = want.iter().map(|t| &t.0).collect();
    assert_eq!(got_names, want_names, "key sets differ");
    for (g, w) in got.iter().zip(want) {
        assert_eq!(g.1, w.1, "dtype of {}", g.0);
        assert_eq!(g.2, w.2, "shape of {}", g.0);
        assert!(g.3 == w.3, "bytes of {} differ", g.0);
    }
}
