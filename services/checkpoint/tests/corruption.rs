//! Corrupt variants of the real fixtures, built in a scratch folder from their bytes: each must
//! give a typed error naming what is wrong, never a panic or a silent success.

mod common;

use std::path::{Path, PathBuf};

use common::{golden_dir, rewrite_zip, scratch, Edit};
use vla_checkpoint::{
    read_checkpoint, read_checkpoint_with_options, CheckpointError, ReadLimits, ReadOptions,
    TopLevelKey,
};
use zip::CompressionMethod;

const HEAD: &str =
    "vat_tiny/checkpoints/vat_tiny_libero_spatial--10_ckpt/action_head--10_checkpoint.pt";
const ROOT: &str = "action_head--10_checkpoint/";

fn read(path: &Path) -> Result<vla_checkpoint::StateDict, CheckpointError> {
    read_checkpoint(path, TopLevelKey::Auto)
}

/// Rewrites the head fixture into `dir/name` (stored entries), editing entries by name relative
/// to the root folder.
fn head_variant(
    golden: &Path,
    dir: &Path,
    name: &str,
    mut edit: impl FnMut(&str, &[u8]) -> Edit,
) -> PathBuf {
    let dst = dir.join(name);
    rewrite_zip(
        &golden.join(HEAD),
        &dst,
        CompressionMethod::Stored,
        |entry, bytes| edit(entry.strip_prefix(ROOT).unwrap_or(entry), bytes),
    );
    dst
}

fn find(hay: &[u8], needle: &[u8]) -> usize {
    hay.windows(needle.len())
        .position(|w| w == needle)
        .expect("pattern present in fixture")
}

#[test]
fn truncated_files_are_errors_at_every_tried_length() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("truncated");
    // Every length near both ends (headers, then the central directory), strided in between.
    for (file, stride, tail) in [
        (HEAD, 613usize, 300usize),
        ("tiny_add_causal/checkpoints/checkpoint_1.pt", 48_611, 40),
    ] {
        let bytes = std::fs::read(golden.join(file)).unwrap();
        let n = bytes.len();
        let mut lengths: Vec<usize> = (0..64)
            .chain((64..n).step_by(stride))
            .chain(n.saturating_sub(tail)..n)
            .collect();
        lengths.dedup();
        for len in lengths {
            let path = dir.join("cut.pt");
            std::fs::write(&path, &bytes[..len]).unwrap();
            assert!(
                read(&path).is_err(),
                "{file} cut to {len} of {n} bytes was accepted"
            );
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn flipped_storage_bytes_fail_the_crc_check() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("crc");
    let mut bytes = std::fs::read(golden.join(HEAD)).unwrap();
    // data/2 (model.fc1.weight, 64,512 bytes) makes up most of the file; hit its middle.
    let at = find(&bytes, b"action_head--10_checkpoint/data/2") + 30_000;
    bytes[at] ^= 0x5a;
    let path = dir.join("flipped.pt");
    std::fs::write(&path, &bytes).unwrap();
    let err = read(&path).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::EntryRead { entry, .. } if entry.ends_with("data/2")),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_archive_without_data_pkl_is_refused() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("nopkl");
    let dropped = head_variant(&golden, &dir, "dropped.pt", |e, _| {
        if e == "data.pkl" {
            Edit::Drop
        } else {
            Edit::Keep
        }
    });
    assert!(
        matches!(read(&dropped), Err(CheckpointError::MissingDataPkl { entries }) if entries > 10)
    );
    // Renaming the entry in place (names are not covered by the CRC) must be caught too.
    let mut bytes = std::fs::read(golden.join(HEAD)).unwrap();
    while let Some(i) = bytes.windows(8).position(|w| w == b"data.pkl") {
        bytes[i + 7] = b'x';
    }
    let renamed = dir.join("renamed.pt");
    std::fs::write(&renamed, &bytes).unwrap();
    assert!(matches!(
        read(&renamed),
        Err(CheckpointError::MissingDataPkl { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_unknown_opcode_is_reported_at_its_offset() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("opcode");
    let mut offset = 0;
    let path = head_variant(&golden, &dir, "opcode.pt", |e, b| {
        if e != "data.pkl" {
            return Edit::Keep;
        }
        let mut pkl = b.to_vec();
        offset = find(&pkl, b")R"); // EMPTY_TUPLE before the OrderedDict REDUCE
        pkl[offset] = 0xff;
        Edit::Replace(pkl)
    });
    let err = read(&path).unwrap_err();
    assert!(
        matches!(err, CheckpointError::UnknownOpcode { offset: o, opcode: 0xff } if o == offset),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn truncated_pickles_inside_a_valid_zip_are_errors() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("pklcut");
    let pkl_len = 2180; // golden/README: the head's data.pkl
    for cut in (0..pkl_len).step_by(97).chain([pkl_len - 1]) {
        let path = head_variant(&golden, &dir, "cut.pt", |e, b| {
            if e == "data.pkl" {
                assert_eq!(b.len(), pkl_len, "fixture changed");
                Edit::Replace(b[..cut].to_vec())
            } else {
                Edit::Keep
            }
        });
        assert!(read(&path).is_err(), "pickle cut at {cut} was accepted");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_view_larger_than_its_storage_names_the_tensor() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("small");
    // The first persistent id is ('storage', FloatStorage, '0', 'cpu', 336) with 336 as BININT2
    // right after the memoised 'cpu'; declare 300 elements and ship 300, while the tensor still
    // views 336 of them.
    let path = head_variant(&golden, &dir, "small.pt", |e, b| match e {
        "data.pkl" => {
            let mut pkl = b.to_vec();
            let at = find(&pkl, b"cpuq\x07M") + 6;
            assert_eq!(&pkl[at..at + 2], &336u16.to_le_bytes(), "fixture changed");
            pkl[at..at + 2].copy_from_slice(&300u16.to_le_bytes());
            Edit::Replace(pkl)
        }
        "data/0" => Edit::Replace(b[..1200].to_vec()),
        _ => Edit::Keep,
    });
    let err = read(&path).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::StorageTooSmall { tensor, needed: 336, available: 300 }
            if tensor == "model.layer_norm1.weight"),
        "{err}"
    );
    // A storage entry shorter than the pickle declares is caught before any tensor is cut.
    let short = head_variant(&golden, &dir, "short.pt", |e, b| {
        if e == "data/0" {
            Edit::Replace(b[..1000].to_vec())
        } else {
            Edit::Keep
        }
    });
    let err = read(&short).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::StorageSizeMismatch { entry, declared: 1344, actual: 1000 }
            if entry == "action_head--10_checkpoint/data/0"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_storage_key_without_an_entry_names_the_tensor_and_entry() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("missing");
    let dropped = head_variant(&golden, &dir, "dropped.pt", |e, _| {
        if e == "data/2" {
            Edit::Drop
        } else {
            Edit::Keep
        }
    });
    let err = read(&dropped).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::MissingStorage { tensor, entry }
            if tensor == "model.fc1.weight" && entry == "action_head--10_checkpoint/data/2"),
        "{err}"
    );
    // The pickle naming a key that was never written.
    let renamed = head_variant(&golden, &dir, "renamed.pt", |e, b| {
        if e != "data.pkl" {
            return Edit::Keep;
        }
        let mut pkl = b.to_vec();
        let at = find(&pkl, b"X\x01\x00\x00\x000q") + 5; // BINUNICODE '0'
        pkl[at] = b'z';
        Edit::Replace(pkl)
    });
    let err = read(&renamed).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::MissingStorage { tensor, entry }
            if tensor == "model.layer_norm1.weight" && entry.ends_with("data/z")),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Sets the uncompressed size of every record (local and central) of entries ending in `name`.
fn patch_declared_size(zip: &mut [u8], name: &[u8], size: u32) -> usize {
    let mut patched = 0;
    let mut i = 0;
    while i + 46 <= zip.len() {
        let sig = &zip[i..i + 4];
        let (size_at, name_len_at, name_at) = match sig {
            b"PK\x03\x04" => (i + 22, i + 26, i + 30),
            b"PK\x01\x02" => (i + 24, i + 28, i + 46),
            _ => {
                i += 1;
                continue;
            }
        };
        let name_len = u16::from_le_bytes([zip[name_len_at], zip[name_len_at + 1]]) as usize;
        if zip
            .get(name_at..name_at + name_len)
            .is_some_and(|n| n.ends_with(name))
        {
            zip[size_at..size_at + 4].copy_from_slice(&size.to_le_bytes());
            patched += 1;
        }
        i += 4;
    }
    patched
}

#[test]
fn an_entry_inflating_past_its_declared_size_is_refused() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("bomb");
    let deflated = dir.join("deflated.pt");
    rewrite_zip(
        &golden.join(HEAD),
        &deflated,
        CompressionMethod::Deflated,
        |_, _| Edit::Keep,
    );
    assert!(
        read(&deflated).is_ok(),
        "the unpatched recompressed file must read"
    );
    let mut bytes = std::fs::read(&deflated).unwrap();
    assert_eq!(patch_declared_size(&mut bytes, b"/data.pkl", 100), 2);
    let bomb = dir.join("bomb.pt");
    std::fs::write(&bomb, &bytes).unwrap();
    let err = read(&bomb).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::EntrySizeMismatch { entry, declared: 100, actual: None } if entry.ends_with("data.pkl")),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn size_limits_are_checked_before_reading() {
    let Some(golden) = golden_dir() else { return };
    let path = golden.join(HEAD);
    let with = |limits: ReadLimits| {
        let options = ReadOptions {
            key: TopLevelKey::Auto,
            limits,
        };
        read_checkpoint_with_options(&path, &options, None)
    };
    let err = with(ReadLimits {
        max_pickle_bytes: 1000,
        ..ReadLimits::default()
    })
    .unwrap_err();
    assert!(
        matches!(
            &err,
            CheckpointError::EntryTooLarge {
                size: 2180,
                limit: 1000,
                ..
            }
        ),
        "{err}"
    );
    let err = with(ReadLimits {
        max_entry_bytes: 10_000,
        ..ReadLimits::default()
    })
    .unwrap_err();
    assert!(
        matches!(&err, CheckpointError::EntryTooLarge { entry, size: 64_512, .. } if entry.ends_with("data/2")),
        "{err}"
    );
    let err = with(ReadLimits {
        max_tensor_bytes: 1000,
        ..ReadLimits::default()
    })
    .unwrap_err();
    assert!(
        matches!(&err, CheckpointError::TensorTooLarge { bytes: 1344, .. }),
        "{err}"
    );
}

#[test]
fn wrong_containers_get_their_own_errors() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("containers");
    let legacy = dir.join("legacy.pt");
    std::fs::write(&legacy, b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19.").unwrap();
    assert!(matches!(
        read(&legacy),
        Err(CheckpointError::LegacyFormat { .. })
    ));
    let text = dir.join("text.pt");
    std::fs::write(&text, b"not a checkpoint at all").unwrap();
    assert!(matches!(read(&text), Err(CheckpointError::NotAZip { .. })));
    assert!(matches!(
        read(&dir.join("absent.pt")),
        Err(CheckpointError::Io { op: "open", .. })
    ));
    let big_endian = head_variant(&golden, &dir, "be.pt", |e, _| {
        if e == "byteorder" {
            Edit::Replace(b"big".to_vec())
        } else {
            Edit::Keep
        }
    });
    assert!(
        matches!(read(&big_endian), Err(CheckpointError::UnsupportedByteOrder { found }) if found == "big")
    );
    // Files without the optional entries newer torch writes still read.
    let minimal = head_variant(&golden, &dir, "minimal.pt", |e, _| {
        if e.starts_with('.') || e == "byteorder" {
            Edit::Drop
        } else {
            Edit::Keep
        }
    });
    assert_eq!(read(&minimal).unwrap().len(), 16);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn random_byte_changes_in_the_pickle_never_panic() {
    let Some(golden) = golden_dir() else { return };
    let dir = scratch("mutate");
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        // xorshift64: deterministic, so a failure reproduces.
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let (mut errors, mut ok) = (0, 0);
    for round in 0..300 {
        let (pos, byte) = (next(), next() as u8);
        let path = head_variant(&golden, &dir, "mutated.pt", |e, b| {
            if e != "data.pkl" {
                return Edit::Keep;
            }
            let mut pkl = b.to_vec();
            let at = (pos % pkl.len() as u64) as usize;
            pkl[at] = byte;
            Edit::Replace(pkl)
        });
        match read(&path) {
            Ok(dict) => {
                ok += 1;
                assert!(dict.len() <= 16, "round {round}: {} tensors", dict.len());
            }
            Err(_) => errors += 1,
        }
    }
    assert!(
        errors > 100,
        "only {errors} of 300 mutations were rejected ({ok} accepted)"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
