//! A published Foundry-VLA folder (config files and `checkpoints/`, no `model.safetensors`, as
//! vla_foundry writes it) served and run as it is: the commands that load a model convert its
//! checkpoint on first use.
//!
//! What must hold: three stage workers started at once on one read-only published folder
//! convert it once, into the cache folder, keep the folder's name as their model id, and serve
//! the golden fixture's own weights (every reply equals the in-process model loaded from the
//! fixture's `model.safetensors`); `up` on one serves it under the folder's name; `infer` on a
//! writable one writes the weights into it and computes the golden actions; `convert --model`
//! replaces weights of unknown origin, keeps those converted from the same checkpoint and
//! converts a new one; a folder with neither weights nor a checkpoint is refused with an error
//! that names both.

mod common;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::*;
use vla_runtime::models::foundry_vla::FoundryVla;
use vla_runtime::weights::WeightFile;

const FIXTURE: &str = "tiny_add_causal";
const CONFIG_FILES: [&str; 3] = ["config.yaml", "config_model.yaml", "vlm_config_model.yaml"];

/// `root/published`: the fixture's config files and checkpoints, without its weights.
fn published_folder(fixture: &Path, root: &Path) -> PathBuf {
    let dir = root.join("published");
    std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
    for file in CONFIG_FILES {
        std::fs::copy(fixture.join(file), dir.join(file)).unwrap();
    }
    for entry in std::fs::read_dir(fixture.join("checkpoints")).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(
            &path,
            dir.join("checkpoints").join(path.file_name().unwrap()),
        )
        .unwrap();
    }
    assert!(!dir.join("model.safetensors").exists());
    dir
}

fn set_mode(dir: &Path, mode: u32) {
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn workers_started_together_on_a_read_only_published_folder_convert_it_once_and_serve_its_weights(
) {
    let Some(golden) = golden_dir() else { return };
    let fixture = golden.join(FIXTURE);
    let logs = scratch("published-serve");
    let dir = published_folder(&fixture, &logs);
    let cache = logs.join("cache");
    set_mode(&dir, 0o555);

    let port = free_port();
    let _router = router(&dir, port, &[], &logs);
    let mut workers: Vec<Proc> = ["vision", "llm", "flow"]
        .into_iter()
        .map(|stage| {
            let args: Vec<String> = [
                "serve",
                stage,
                "--model",
                &dir.display().to_string(),
                "--worker-id",
                stage,
                "--connect",
                &format!("tcp/127.0.0.1:{port}"),
            ]
            .map(String::from)
            .to_vec();
            Proc::start_with_env(stage, &args, &[("VLA_MESH_CACHE", &cache)], &logs)
        })
        .collect();

    let session = client(port).await;
    wait_for_workers(
        &session,
        &["vision", "llm", "flow"],
        Duration::from_secs(120),
    )
    .await;
    let logs_text: Vec<String> = workers.iter().map(Proc::log_text).collect();
    let converted = logs_text
        .iter()
        .filter(|log| log.contains("converted the published checkpoint"))
        .count();
    let reused = logs_text
        .iter()
        .filter(|log| log.contains("the published checkpoint was converted before"))
        .count();
    assert_eq!(
        (converted, reused),
        (1, 2),
        "one worker converts, two find it done:\n{}",
        logs_text.join("\n---\n")
    );
    assert!(
        !dir.join("model.safetensors").exists(),
        "the read-only folder was written"
    );

    // The model id is the published folder's name: the router serves `published`, and only
    // workers announcing that id can answer it.
    let want = FoundryVla::load(&fixture).unwrap();
    for tick in 0..3 {
        let p = probe(&want.config, "published", 5, tick, 20_000);
        let (result, _) = send(&session, &p).await;
        let reply = result.unwrap_or_else(|e| panic!("tick {tick}: {e}"));
        let got = actions_or_code(&reply).unwrap_or_else(|code| panic!("tick {tick}: {code}"));
        let d = max_diff(&got, &reference(&want, &p, 8));
        assert!(d <= 1e-6, "tick {tick}: served actions differ by {d}");
    }
    assert!(workers.iter_mut().all(Proc::alive), "a worker exited");
    set_mode(&dir, 0o755);
}

#[test]
fn up_on_a_read_only_published_folder_serves_it_under_the_folders_name() {
    let Some(golden) = golden_dir() else { return };
    let scratch = scratch("published-up");
    let dir = published_folder(&golden.join(FIXTURE), &scratch);
    set_mode(&dir, 0o555);
    let run = Command::new(BIN)
        .args(["up", "--model"])
        .arg(&dir)
        .args(["--robots", "2", "--rate", "5", "--duration", "2"])
        .env("VLA_MESH_CACHE", scratch.join("cache"))
        .output()
        .unwrap();
    set_mode(&dir, 0o755);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "up failed: {stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("serving model `published` from"),
        "not served under the folder's name: {stdout}"
    );
    assert!(
        scratch.join("cache").is_dir() && !dir.join("model.safetensors").exists(),
        "the weights were not converted into the cache"
    );
}

#[test]
fn infer_on_a_writable_published_folder_writes_its_weights_and_computes_the_golden_actions() {
    let Some(golden) = golden_dir() else { return };
    let fixture = golden.join(FIXTURE);
    let scratch = scratch("published-infer");
    let dir = published_folder(&fixture, &scratch);
    let output = scratch.join("actions.safetensors");
    let run = Command::new(BIN)
        .args(["infer", "--model"])
        .arg(&dir)
        .arg("--inputs")
        .arg(fixture.join("inputs.safetensors"))
        .arg("--output")
        .arg(&output)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "infer failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    for file in ["model.safetensors", "model.safetensors.source"] {
        assert!(dir.join(file).is_file(), "{file} was not written");
    }
    let read = |path: &Path| {
        let file = WeightFile::open(path).unwrap();
        let tensors = file.weights().unwrap();
        tensors.get_any("actions_final").unwrap()
    };
    let (got_shape, got) = read(&output);
    let (want_shape, want) = read(&fixture.join("intermediates.safetensors"));
    assert_eq!(got_shape, want_shape);
    let d = max_diff(&got, &want);
    assert!(d <= 1e-4, "actions differ from the golden ones by {d}");
}

#[test]
fn a_folder_with_neither_weights_nor_a_checkpoint_is_refused_by_name() {
    let Some(golden) = golden_dir() else { return };
    let scratch = scratch("published-empty");
    let dir = published_folder(&golden.join(FIXTURE), &scratch);
    std::fs::remove_dir_all(dir.join("checkpoints")).unwrap();
    let run = Command::new(BIN)
        .args(["serve", "vision", "--model"])
        .arg(&dir)
        .args(["--connect", &format!("tcp/127.0.0.1:{}", free_port())])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "serve started without weights");
    assert!(
        stderr.contains("model.safetensors or checkpoints/ema_N.pt"),
        "the error does not name what is missing: {stderr}"
    );
}

#[test]
fn convert_model_keeps_weights_converted_from_the_same_checkpoint_and_replaces_the_others() {
    let Some(golden) = golden_dir() else { return };
    let fixture = golden.join(FIXTURE);
    let scratch = scratch("published-convert");
    let dir = published_folder(&fixture, &scratch);
    let weights = dir.join("model.safetensors");
    let convert = || {
        let run = Command::new(BIN)
            .args(["convert", "--model"])
            .arg(&dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
        assert!(
            run.status.success(),
            "convert failed: {stdout}{}",
            String::from_utf8_lossy(&run.stderr)
        );
        stdout
    };
    let modified = || std::fs::metadata(&weights).unwrap().modified().unwrap();
    let golden_weights = || {
        let ours = WeightFile::open(&weights).unwrap();
        let theirs = WeightFile::open(&fixture.join("model.safetensors")).unwrap();
        let (ours, theirs) = (ours.weights().unwrap(), theirs.weights().unwrap());
        let name = "vision_language_backbone._model.vit.patch_embedding.conv.weight";
        assert_eq!(ours.get_any(name).unwrap(), theirs.get_any(name).unwrap());
    };

    // Weights of unknown origin (no provenance marker) are replaced by the checkpoint's.
    std::fs::write(&weights, b"not the checkpoint's weights").unwrap();
    assert!(convert().starts_with("wrote"), "unmarked weights were kept");
    golden_weights();
    let first = modified();

    // Run again on the same checkpoint (as a deployment's init step does on every start).
    let again = convert();
    assert!(again.contains("up to date"), "{again}");
    assert_eq!(modified(), first, "up-to-date weights were written again");

    // A new checkpoint of the same name (a newer training run) is converted again.
    let checkpoint = dir.join("checkpoints/ema_1.pt");
    let bytes = std::fs::read(&checkpoint).unwrap();
    std::fs::remove_file(&checkpoint).unwrap();
    std::thread::sleep(Duration::from_millis(20));
    std::fs::write(&checkpoint, bytes).unwrap();
    assert!(
        convert().starts_with("wrote"),
        "a new checkpoint was not converted"
    );
    assert_ne!(modified(), first);
    golden_weights();
}
