//! The real `.pt` fixtures (golden/README.md): Foundry-VLA's `checkpoint_1.pt` / `ema_1.pt` and
//! VAT's two checkpoint files must reproduce `model.safetensors` bit for bit.

mod common;

use std::path::Path;

use common::{
    assert_same_tensors, golden_dir, listing, read_safetensors, rewrite_zip, scratch, Edit,
};
use vla_checkpoint::{
    merge, read_checkpoint, read_checkpoint_with_key, read_checkpoint_with_options,
    write_safetensors, CheckpointError, ReadOptions, TopLevelKey,
};

fn foundry(golden: &Path, file: &str) -> std::path::PathBuf {
    golden.join("tiny_add_causal/checkpoints").join(file)
}

const VAT_DIR: &str = "vat_tiny/checkpoints/vat_tiny_libero_spatial--10_ckpt";

#[test]
fn checkpoint_state_dict_equals_model_safetensors_bit_for_bit() {
    let Some(golden) = golden_dir() else { return };
    let want = read_safetensors(&golden.join("tiny_add_causal/model.safetensors"));
    assert_eq!(want.len(), 102, "fixture changed");
    let path = foundry(&golden, "checkpoint_1.pt");
    let auto = read_checkpoint(&path, TopLevelKey::Auto).unwrap();
    assert_same_tensors(&listing(&auto), &want);
    let named = read_checkpoint_with_key(&path, "state_dict").unwrap();
    assert_eq!(named, auto);
    // Zero-size tensors survive with their shapes.
    let empty = auto.get("transformer.embeddings.weight").unwrap();
    assert_eq!(
        (empty.shape.as_slice(), empty.data.len()),
        (&[0usize, 32][..], 0)
    );
}

#[test]
fn ema_state_dict_equals_model_safetensors_bit_for_bit() {
    let Some(golden) = golden_dir() else { return };
    let want = read_safetensors(&golden.join("tiny_add_causal/model.safetensors"));
    let path = foundry(&golden, "ema_1.pt");
    assert_same_tensors(
        &listing(&read_checkpoint(&path, TopLevelKey::Auto).unwrap()),
        &want,
    );
    let named = read_checkpoint_with_key(&path, "ema_state_dict").unwrap();
    assert_same_tensors(&listing(&named), &want);
}

#[test]
fn asking_for_the_other_files_key_is_a_missing_key_error() {
    let Some(golden) = golden_dir() else { return };
    let err = read_checkpoint_with_key(&foundry(&golden, "checkpoint_1.pt"), "ema_state_dict")
        .unwrap_err();
    match err {
        CheckpointError::TopLevelKeyMissing { key, available } => {
            assert_eq!(key, "ema_state_dict");
            assert!(available.iter().any(|k| k == "state_dict"), "{available:?}");
            assert!(
                available.iter().any(|k| k == "datastrings"),
                "{available:?}"
            );
        }
        other => panic!("unexpected error: {other}"),
    }
    let err = read_checkpoint_with_key(&foundry(&golden, "ema_1.pt"), "state_dict").unwrap_err();
    assert!(
        matches!(&err, CheckpointError::TopLevelKeyMissing { key, available }
            if key == "state_dict" && available.iter().any(|k| k == "ema_state_dict")),
        "{err}"
    );
    // A non-tensor entry is fine to parse but not to use as a state dict.
    let err =
        read_checkpoint_with_key(&foundry(&golden, "checkpoint_1.pt"), "datastrings").unwrap_err();
    assert!(
        matches!(err, CheckpointError::TopLevelNotDict { .. }),
        "{err}"
    );
}

#[test]
fn vat_backbone_and_head_merge_into_model_safetensors() {
    let Some(golden) = golden_dir() else { return };
    let dir = golden.join(VAT_DIR);
    let backbone = read_checkpoint(
        &dir.join("vision_backbone--10_checkpoint.pt"),
        TopLevelKey::Auto,
    )
    .unwrap();
    let head = read_checkpoint(
        &dir.join("action_head--10_checkpoint.pt"),
        TopLevelKey::Auto,
    )
    .unwrap();
    // The head file already carries the `model.` prefix the merged file uses; the backbone
    // carries none, so merging needs no renaming.
    assert_eq!(head.len(), 16);
    assert!(
        head.names().all(|n| n.starts_with("model.")),
        "{:?}",
        head.names().collect::<Vec<_>>()
    );
    assert_eq!(backbone.len(), 144);
    assert!(backbone.names().all(|n| !n.starts_with("model.")));
    // Insertion order is the pickle's (Python's pickletools lists these three first).
    let first: Vec<_> = backbone.names().take(3).collect();
    assert_eq!(
        first,
        ["action_token", "pos_embed", "patch_embed.proj.weight"]
    );
    let merged = merge(vec![backbone, head]).unwrap();
    let want = read_safetensors(&golden.join("vat_tiny/model.safetensors"));
    assert_same_tensors(&listing(&merged), &want);
}

#[test]
fn converted_checkpoint_round_trips_through_safetensors() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("roundtrip");
    let mut calls: Vec<(u64, u64)> = Vec::new();
    let mut on_read = |done: u64, total: u64| calls.push((done, total));
    let dict = read_checkpoint_with_options(
        &foundry(&golden, "ema_1.pt"),
        &ReadOptions::default(),
        Some(&mut on_read),
    )
    .unwrap();
    let total = dict.total_bytes();
    assert!(total > 0);
    assert_eq!(calls.first(), Some(&(0, total)));
    assert_eq!(calls.last(), Some(&(total, total)));
    assert!(
        calls
            .windows(2)
            .all(|w| w[0].0 <= w[1].0 && w[0].1 == w[1].1),
        "{calls:?}"
    );

    let out = dir.join("model.safetensors");
    let meta = std::collections::HashMap::from([("source".to_string(), "ema_1.pt".to_string())]);
    write_safetensors(&out, &dict, Some(meta)).unwrap();
    let written = read_safetensors(&out);
    assert_same_tensors(&written, &listing(&dict));
    assert_same_tensors(
        &written,
        &read_safetensors(&golden.join("tiny_add_causal/model.safetensors")),
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn deflate_compressed_and_renamed_root_archives_read_the_same() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("deflate");
    let src = foundry(&golden, "checkpoint_1.pt");
    let dst = dir.join("renamed.pt");
    // Recompress every entry and move it under a root folder named `archive/`.
    rewrite_zip(&src, &dst, zip::CompressionMethod::Deflated, |_, _| {
        Edit::Keep
    });
    let renamed = dir.join("archive.pt");
    {
        let mut archive = zip::ZipArchive::new(std::fs::File::open(&dst).unwrap()).unwrap();
        let mut out = zip::ZipWriter::new(std::fs::File::create(&renamed).unwrap());
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated);
        for i in 0..archive.len() {
            use std::io::{Read, Write};
            let mut e = archive.by_index(i).unwrap();
            let name = e.name().replacen("checkpoint_1/", "archive/", 1);
            let mut bytes = Vec::new();
            e.read_to_end(&mut bytes).unwrap();
            out.start_file(name, options).unwrap();
            out.write_all(&bytes).unwrap();
        }
        out.finish().unwrap();
    }
    let want = listing(&read_checkpoint(&src, TopLevelKey::Auto).unwrap());
    assert_same_tensors(
        &listing(&read_checkpoint(&dst, TopLevelKey::Auto).unwrap()),
        &want,
    );
    assert_same_tensors(
        &listing(&read_checkpoint(&renamed, TopLevelKey::Auto).unwrap()),
        &want,
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
