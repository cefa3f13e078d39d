//! Spawning the eager-PyTorch baseline (services/runtime/bench/pytorch_baseline.py) for one
//! torch mode and reading its results back.
//!
//! One process per mode, so each mode's peak resident memory is its own; all batch sizes run
//! in that process after one load. The script prints one `BENCH_JSON {…}` line per batch
//! (stage seconds, total, peak RSS bytes, prompt length); its other output is passed through.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};
use serde_json::Value;

use super::foundry::{Measured, STAGES};

/// What to run.
pub(crate) struct TorchRun<'a> {
    pub python: &'a Path,
    pub script: Option<PathBuf>,
    pub model: &'a Path,
    pub batches: &'a [usize],
    /// `fp32` or `bf16`.
    pub mode: &'a str,
    pub repeats: usize,
    pub flow_steps: usize,
    pub instruction_tokens: usize,
    pub threads: usize,
    pub stages: &'a [String],
}

/// The script of this source tree.
fn default_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("services/runtime/bench/pytorch_baseline.py")
}

/// Runs the script for one mode; `seq` is the Rust prompt length, which the script must match.
pub(crate) fn run(run: &TorchRun, seq: usize) -> Result<Vec<Measured>> {
    let label = match run.mode {
        "fp32" => "torch fp32",
        "bf16" => "torch bf16 autocast",
        other => bail!("--torch-modes takes fp32 and/or bf16, got `{other}`"),
    };
    let script = run.script.clone().unwrap_or_else(default_script);
    anyhow::ensure!(
        script.is_file(),
        "the PyTorch baseline {} is missing (--torch-script)",
        script.display()
    );
    let batches: Vec<String> = run.batches.iter().map(usize::to_string).collect();
    let mut child = Command::new(run.python)
        .arg(&script)
        .arg("--model")
        .arg(run.model)
        .arg("--batches")
        .arg(batches.join(","))
        .arg("--precision")
        .arg(run.mode)
        .arg("--repeats")
        .arg(run.repeats.max(1).to_string())
        .arg("--flow-steps")
        .arg(run.flow_steps.to_string())
        .arg("--instruction-tokens")
        .arg(run.instruction_tokens.to_string())
        .arg("--threads")
        .arg(run.threads.to_string())
        .arg("--stages")
        .arg(run.stages.join(","))
        .arg("--json")
        .stdout(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {} {}", run.python.display(), script.display()))?;
    let stdout = child.stdout.take().context("the baseline's stdout")?;
    let mut out = Vec::new();
    for line in BufReader::new(stdout).lines() {
        let line = line.context("reading the baseline's output")?;
        let Some(json) = line.strip_prefix("BENCH_JSON ") else {
            println!("  [torch {}] {line}", run.mode);
            continue;
        };
        let v: Value = serde_json::from_str(json)
            .with_context(|| format!("the baseline printed unreadable results: {json}"))?;
        let num = |key: &str| v.get(key).and_then(Value::as_f64);
        if let Some(their) = num("seq") {
            if their as usize != seq {
                println!(
                    "  warning: the baseline's prompt is {their} tokens, the Rust runs' {seq}"
                );
            }
        }
        let mut stages = [None; 3];
        for (i, s) in STAGES.iter().enumerate() {
            stages[i] = num(s);
        }
        out.push(Measured {
            label: label.to_owned(),
            batch: num("batch").context("batch in the baseline's results")? as usize,
            stages,
            total: num("total").context("total in the baseline's results")?,
            peak_rss: num("peak_rss_bytes").map(|b| b as u64),
            kernel: None,
            rust: false,
        });
    }
    let status = child.wait().context("waiting for the baseline")?;
    if !status.success() {
        bail!("the PyTorch baseline ({}) failed: {status}", run.mode);
    }
    Ok(out)
}
