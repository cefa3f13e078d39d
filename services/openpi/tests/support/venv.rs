//! A Python virtual environment holding the real openpi client (PyPI `openpi-client` 0.1.2), and
//! a runner for `openpi_stream.py` inside it.
//!
//! Shared by vla-openpi's `tests/python_client.rs` and the root `tests/openpi_client.rs` (which
//! includes this file by path). The environment is built once under the target dir's tmp folder
//! and reused: it is created under a process-unique name and renamed into place only after pip
//! succeeds, so a half-built or concurrently built environment is never used. openpi-client
//! 0.1.2 imports `typing_extensions` without declaring it, so that is installed beside it.
//!
//! When Python, venv or PyPI is unavailable: under `CI=true` the test fails; otherwise it prints
//! a notice and the caller returns.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The client script, written next to the environment on first use.
pub const STREAM_SCRIPT: &str = include_str!("openpi_stream.py");

const ENV_NAME: &str = "openpi-client-0.1.2-venv";

fn unavailable(what: &str) -> Option<PathBuf> {
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "openpi client environment unavailable under CI=true: {what}"
    );
    eprintln!("notice: {what}; skipping the openpi-client test");
    None
}

/// The environment's python, with openpi-client importable, or `None` (with a notice) when it
/// cannot be built outside CI.
pub fn openpi_python(tmp: &Path) -> Option<PathBuf> {
    let env = tmp.join(ENV_NAME);
    let python = env.join("bin").join("python");
    let importable = |py: &Path| {
        Command::new(py)
            .args(["-c", "import openpi_client.websocket_client_policy"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    if importable(&python) {
        return Some(python);
    }
    let staging = tmp.join(format!("{ENV_NAME}-building-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&staging);
    if std::fs::create_dir_all(tmp).is_err() {
        return unavailable(&format!("cannot create {}", tmp.display()));
    }
    let created = Command::new("python3")
        .args(["-m", "venv"])
        .arg(&staging)
        .output();
    match created {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            return unavailable(&format!(
                "python3 -m venv failed: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            ))
        }
        Err(e) => return unavailable(&format!("python3 not runnable: {e}")),
    }
    let pip = Command::new(staging.join("bin").join("pip"))
        .args([
            "install",
            "--disable-pip-version-check",
            "--quiet",
            "openpi-client==0.1.2",
            "typing_extensions",
        ])
        .output();
    match pip {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            let _ = std::fs::remove_dir_all(&staging);
            return unavailable(&format!(
                "pip install openpi-client==0.1.2 failed: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            ));
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return unavailable(&format!("pip not runnable: {e}"));
        }
    }
    // A venv's python finds its site-packages through pyvenv.cfg beside bin/, so the renamed
    // environment still works (only pip's own shebang would not, and it is not used again).
    if std::fs::rename(&staging, &env).is_err() {
        // Another test built it first; use theirs.
        let _ = std::fs::remove_dir_all(&staging);
    }
    if importable(&python) {
        Some(python)
    } else {
        unavailable(&format!(
            "openpi_client not importable from {}",
            python.display()
        ))
    }
}

/// Runs `openpi_stream.py` with `spec` and returns the JSON lines it printed; panics with its
/// stderr if it fails or outlives `limit`.
pub fn run_stream(
    python: &Path,
    dir: &Path,
    spec: &serde_json::Value,
    limit: Duration,
) -> Vec<serde_json::Value> {
    std::fs::create_dir_all(dir).unwrap();
    let script = dir.join("openpi_stream.py");
    std::fs::write(&script, STREAM_SCRIPT).unwrap();
    let stderr_path = dir.join(format!("openpi_stream-{}.stderr", std::process::id()));
    let mut child = Command::new(python)
        .arg(&script)
        .arg(spec.to_string())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&stderr_path).unwrap())
        .spawn()
        .expect("spawn the openpi client script");
    let stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
            .collect::<Vec<String>>()
    });
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "openpi client script ran past {limit:?}; stderr:\n{}",
                std::fs::read_to_string(&stderr_path).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let lines = reader.join().unwrap();
    assert!(
        status.success(),
        "openpi client script failed ({status}); stdout:\n{}\nstderr:\n{}",
        lines.join("\n"),
        std::fs::read_to_string(&stderr_path).unwrap_or_default()
    );
    lines
        .iter()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad line {l:?}: {e}")))
        .collect()
}
