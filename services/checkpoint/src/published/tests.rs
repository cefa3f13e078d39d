//! Published-folder inventory, checkpoint choice and convert-on-first-use, on scratch copies of
//! the golden `tiny_add_causal` set (whose `checkpoints/ema_1.pt` equals its
//! `model.safetensors` bit for bit).

use std::path::{Path, PathBuf};

use super::*;

fn golden() -> Option<PathBuf> {
    let root = match std::env::var_os("VLA_GOLDEN_DIR") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden"),
    };
    let dir = root.join("tiny_add_causal");
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "golden fixtures missing at {} (set VLA_GOLDEN_DIR)",
        dir.display()
    );
    eprintln!("notice: {} not found; skipping", dir.display());
    None
}

struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("vla-published-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Scratch(dir)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(&self.0, std::fs::Permissions::from_mode(0o755));
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A folder with the golden model configs and `checkpoints/ema_1.pt`, no safetensors.
fn model_folder(golden: &Path, at: &Path) -> PathBuf {
    let dir = at.join("tiny");
    std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
    for f in ["config.yaml", "config_model.yaml", "vlm_config_model.yaml"] {
        std::fs::copy(golden.join(f), dir.join(f)).unwrap();
    }
    std::fs::copy(
        golden.join("checkpoints/ema_1.pt"),
        dir.join("checkpoints/ema_1.pt"),
    )
    .unwrap();
    dir
}

fn tensors(path: &Path) -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.shape().to_vec(), t.data().to_vec()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn counting() -> (
    std::rc::Rc<std::cell::Cell<u32>>,
    impl FnMut(ConvertPhase, u64, u64),
) {
    let calls = std::rc::Rc::new(std::cell::Cell::new(0));
    let c = calls.clone();
    (calls, move |_: ConvertPhase, _: u64, _: u64| {
        c.set(c.get() + 1)
    })
}

#[test]
fn missing_files_are_all_named() {
    let s = Scratch::new("missing");
    std::fs::write(s.0.join("config.yaml"), "ema: {enabled: true}\n").unwrap();
    let err = PublishedFolder::open(&s.0, &POLICY_FILES).unwrap_err();
    match &err {
        CheckpointError::MissingPublishedFiles { missing, .. } => {
            assert_eq!(missing.len(), 6, "{missing:?}");
            assert!(missing.contains(&"stats.json".to_string()));
            assert!(!missing.contains(&"config.yaml".to_string()));
        }
        other => panic!("expected MissingPublishedFiles, got {other}"),
    }
    assert!(err.to_string().contains("vlm_config_model.yaml"), "{err}");
    // All config files present but neither weights nor the EMA checkpoint.
    for f in POLICY_FILES {
        if f != "config.yaml" {
            std::fs::write(s.0.join(f), "{}").unwrap();
        }
    }
    std::fs::create_dir_all(s.0.join("checkpoints")).unwrap();
    std::fs::write(s.0.join("checkpoints/checkpoint_3.pt"), b"x").unwrap();
    let err = PublishedFolder::open(&s.0, &POLICY_FILES).unwrap_err();
    assert!(
        err.to_string().contains("checkpoints/ema_N.pt")
            && err.to_string().contains("ema.enabled: true"),
        "{err}"
    );
    let err = PublishedFolder::open(&s.0.join("nope"), &MODEL_FILES).unwrap_err();
    assert!(
        matches!(err, CheckpointError::PublishedFolder { .. }),
        "{err}"
    );
    std::fs::write(s.0.join("config.yaml"), "ema: [unclosed\n").unwrap();
    let err = PublishedFolder::open(&s.0, &MODEL_FILES).unwrap_err();
    assert!(
        matches!(err, CheckpointError::PublishedConfig { .. }),
        "{err}"
    );
}

#[test]
fn the_reference_checkpoint_is_the_highest_numbered_of_the_ema_setting() {
    let s = Scratch::new("select");
    let ck = s.0.join("checkpoints");
    std::fs::create_dir_all(&ck).unwrap();
    for f in [
        "checkpoint_2.pt",
        "checkpoint_10.pt",
        "checkpoint_9.pt",
        "ema_3.pt",
        "ema_x.pt",
        "optimizer_11.pt",
        "ema_12.pt.tmp",
    ] {
        std::fs::write(ck.join(f), b"x").unwrap();
    }
    assert_eq!(
        select_checkpoint(&s.0, false).unwrap(),
        Some(ck.join("checkpoint_10.pt"))
    );
    assert_eq!(
        select_checkpoint(&s.0, true).unwrap(),
        Some(ck.join("ema_3.pt"))
    );
    assert_eq!(select_checkpoint(&s.0.join("none"), true).unwrap(), None);
}

#[test]
fn convert_on_first_use_happens_once_and_again_for_a_newer_checkpoint() {
    let Some(golden) = golden() else { return };
    let s = Scratch::new("first-use");
    let dir = model_folder(&golden, &s.0);
    let folder = PublishedFolder::open(&dir, &MODEL_FILES).unwrap();
    assert!(folder.ema_enabled());
    let opts = PrepareOptions {
        cache_root: Some(s.0.join("cache")),
        force: false,
    };
    let (calls, mut cb) = counting();
    let first = folder.prepare_weights(&opts, Some(&mut cb)).unwrap();
    assert_eq!(first.origin, WeightsOrigin::Converted);
    assert_eq!(
        first.model_dir, dir,
        "a writable folder is converted in place"
    );
    assert!(calls.get() > 0, "progress was reported");
    assert_eq!(
        tensors(&first.weights),
        tensors(&golden.join("model.safetensors"))
    );
    let mtime = std::fs::metadata(&first.weights)
        .unwrap()
        .modified()
        .unwrap();

    let (calls, mut cb) = counting();
    let again = PublishedFolder::open(&dir, &MODEL_FILES)
        .unwrap()
        .prepare_weights(&opts, Some(&mut cb))
        .unwrap();
    assert_eq!(again.origin, WeightsOrigin::UpToDate);
    assert_eq!(calls.get(), 0, "nothing was read or written");
    assert_eq!(
        std::fs::metadata(&again.weights)
            .unwrap()
            .modified()
            .unwrap(),
        mtime
    );
    assert!(!s.0.join("cache").exists());

    std::fs::copy(
        dir.join("checkpoints/ema_1.pt"),
        dir.join("checkpoints/ema_2.pt"),
    )
    .unwrap();
    let newer = PublishedFolder::open(&dir, &MODEL_FILES)
        .unwrap()
        .prepare_weights(&opts, None)
        .unwrap();
    assert_eq!(newer.origin, WeightsOrigin::Converted);
    assert_eq!(newer.source, Some(dir.join("checkpoints/ema_2.pt")));
}

#[test]
fn a_read_only_folder_is_converted_into_a_servable_cache_folder() {
    use std::os::unix::fs::PermissionsExt;
    let Some(golden) = golden() else { return };
    let s = Scratch::new("read-only");
    let dir = model_folder(&golden, &s.0);
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o555)).unwrap();
    let opts = PrepareOptions {
        cache_root: Some(s.0.join("cache")),
        force: false,
    };
    let prepared = prepare_model_dir(&dir, &opts, None).unwrap();
    assert_eq!(prepared.origin, WeightsOrigin::Converted);
    assert!(prepared.model_dir.starts_with(s.0.join("cache")));
    assert!(
        !dir.join(WEIGHTS_FILE).exists(),
        "the folder was not written"
    );
    for f in [
        "config.yaml",
        "vlm_config_model.yaml",
        WEIGHTS_FILE,
        SOURCE_MARKER,
    ] {
        assert!(prepared.model_dir.join(f).is_file(), "{f}");
    }
    assert_eq!(
        tensors(&prepared.weights),
        tensors(&golden.join("model.safetensors"))
    );
    let again = prepare_model_dir(&dir, &opts, None).unwrap();
    assert_eq!(again.origin, WeightsOrigin::UpToDate);
    assert_eq!(again.model_dir, prepared.model_dir);
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
}

#[test]
fn unmarked_weights_are_used_as_given_without_writing() {
    let Some(golden) = golden() else { return };
    let before: Vec<_> = std::fs::read_dir(&golden)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    let prepared = prepare_model_dir(&golden, &PrepareOptions::default(), None).unwrap();
    assert_eq!(prepared.origin, WeightsOrigin::AsGiven);
    assert_eq!(prepared.model_dir, golden);
    let after: Vec<_> = std::fs::read_dir(&golden)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(before, after);
}

#[test]
fn concurrent_first_uses_convert_once() {
    let Some(golden) = golden() else { return };
    let s = Scratch::new("concurrent");
    let dir = model_folder(&golden, &s.0);
    let opts = PrepareOptions::default();
    let origins: Vec<WeightsOrigin> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..3)
            .map(|_| scope.spawn(|| prepare_model_dir(&dir, &opts, None).unwrap().origin))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let converted = origins
        .iter()
        .filter(|o| **o == WeightsOrigin::Converted)
        .count();
    assert_eq!(converted, 1, "{origins:?}");
    assert_eq!(
        tensors(&dir.join(WEIGHTS_FILE)),
        tensors(&golden.join("model.safetensors"))
    );
}
