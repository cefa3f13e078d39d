//! The eager-PyTorch baseline (services/runtime/bench/pytorch_baseline.py) as a resident
//! process that times one replan whenever it is asked.
//!
//! One process per torch mode, so each mode's peak resident memory is its own. The script loads
//! once with `--serve`, then reads one batch size per stdin line and answers each with one
//! `BENCH_JSON {…}` line (stage seconds, total, peak RSS bytes, prompt length); its other output
//! is passed through. Asking for one replan at a time is what lets the benchmark alternate the
//! two runtimes round by round: on a shared machine the load changes within minutes, and a
//! ratio of two times taken minutes apart measures the load as much as the code.

use std::io::{BufRead, BufReader, Lines, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{bail, Context, Result};
use serde_json::Value;
use vla_runtime::Precision;

use super::foundry::{Measured, STAGES};

/// What to start.
pub(crate) struct TorchRun<'a> {
    pub python: &'a Path,
    pub script: Option<PathBuf>,
    pub model: &'a Path,
    /// `fp32` or `bf16`.
    pub mode: &'a str,
    pub flow_steps: usize,
    pub instruction_tokens: usize,
    pub threads: usize,
    pub stages: &'a [String],
}

/// The script of this source tree.
fn default_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("services/runtime/bench/pytorch_baseline.py")
}

/// The row label of a torch mode; an error for a mode the script does not have.
pub(crate) fn label(mode: &str) -> Result<&'static str> {
    match mode {
        "fp32" => Ok("torch fp32"),
        "bf16" => Ok("torch bf16 autocast"),
        _ => bail!("--torch-modes takes fp32 and/or bf16, got `{mode}`"),
    }
}

/// The arithmetic of a torch mode's products: autocast runs them in bf16.
pub(crate) fn precision_of(mode: &str) -> Result<Precision> {
    label(mode)?;
    Ok(match mode {
        "fp32" => Precision::F32,
        _ => Precision::Bf16,
    })
}

/// A running baseline process of one torch mode.
pub(crate) struct TorchServer {
    child: Child,
    /// `None` once closed, which tells the script to exit.
    stdin: Option<ChildStdin>,
    stdout: Lines<BufReader<ChildStdout>>,
    mode: String,
    label: &'static str,
    /// The Rust runs' prompt length, which the script's must match.
    seq: usize,
}

impl TorchServer {
    /// Starts the script for `run.mode`; it loads the model before it answers the first replan.
    pub(crate) fn start(run: &TorchRun, seq: usize) -> Result<Self> {
        let label = label(run.mode)?;
        let script = run.script.clone().unwrap_or_else(default_script);
        anyhow::ensure!(
            script.is_file(),
            "the PyTorch baseline {} is missing (--torch-script)",
            script.display()
        );
        let mut child = Command::new(run.python)
            .arg(&script)
            .arg("--model")
            .arg(run.model)
            .arg("--precision")
            .arg(run.mode)
            .arg("--flow-steps")
            .arg(run.flow_steps.to_string())
            .arg("--instruction-tokens")
            .arg(run.instruction_tokens.to_string())
            .arg("--threads")
            .arg(run.threads.to_string())
            .arg("--stages")
            .arg(run.stages.join(","))
            .arg("--serve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {} {}", run.python.display(), script.display()))?;
        let stdin = child.stdin.take().context("the baseline's stdin")?;
        let stdout = child.stdout.take().context("the baseline's stdout")?;
        let mut server = Self {
            child,
            stdin: Some(stdin),
            stdout: BufReader::new(stdout).lines(),
            mode: run.mode.to_owned(),
            label,
            seq,
        };
        server.await_line("BENCH_READY", "loading")?;
        Ok(server)
    }

    /// Passes the baseline's output through up to its next line starting with `prefix`, and
    /// returns the rest of that line; `doing` names the step for the error when it exits first.
    fn await_line(&mut self, prefix: &str, doing: &str) -> Result<String> {
        loop {
            let Some(line) = self.stdout.next() else {
                let status = self.child.wait().context("waiting for the baseline")?;
                bail!(
                    "the PyTorch baseline ({}) exited while {doing}: {status}",
                    self.mode
                );
            };
            let line = line.context("reading the baseline's output")?;
            match line.strip_prefix(prefix) {
                Some(rest) => return Ok(rest.to_owned()),
                None => println!("  [torch {}] {line}", self.mode),
            }
        }
    }

    /// Times one replan at batch `batch` in the baseline process.
    pub(crate) fn replan(&mut self, batch: usize) -> Result<Measured> {
        let stdin = self.stdin.as_mut().context("the baseline was closed")?;
        writeln!(stdin, "{batch}")
            .and_then(|()| stdin.flush())
            .with_context(|| format!("asking the torch {} baseline for a replan", self.mode))?;
        let json = self.await_line("BENCH_JSON ", &format!("computing batch {batch}"))?;
        self.measured(&json, batch)
    }

    /// Reads one answer, which must be for `batch`.
    fn measured(&self, json: &str, batch: usize) -> Result<Measured> {
        let v: Value = serde_json::from_str(json)
            .with_context(|| format!("the baseline printed unreadable results: {json}"))?;
        let num = |key: &str| v.get(key).and_then(Value::as_f64);
        let answered = num("batch").context("batch in the baseline's results")?;
        if answered != batch as f64 {
            bail!("the baseline answered batch {answered} when asked for batch {batch}");
        }
        if let Some(their) = num("seq") {
            if their != self.seq as f64 {
                println!(
                    "  warning: the baseline's prompt is {their} tokens, the Rust runs' {}",
                    self.seq
                );
            }
        }
        let mut stages = [None; 3];
        for (i, s) in STAGES.iter().enumerate() {
            stages[i] = num(s);
        }
        Ok(Measured {
            label: self.label.to_owned(),
            precision: precision_of(&self.mode)?,
            batch,
            stages,
            total: num("total").context("total in the baseline's results")?,
            peak_rss: num("peak_rss_bytes").map(|b| b as u64),
            kernel: None,
            rust: false,
        })
    }

    /// Closes the baseline's input and waits for it to exit cleanly.
    pub(crate) fn finish(mut self) -> Result<()> {
        drop(self.stdin.take());
        for line in self.stdout.by_ref() {
            println!("  [torch {}] {}", self.mode, line?);
        }
        let status = self.child.wait().context("waiting for the baseline")?;
        if !status.success() {
            bail!("the PyTorch baseline ({}) failed: {status}", self.mode);
        }
        Ok(())
    }
}

impl Drop for TorchServer {
    /// A benchmark that fails halfway must not leave a 10 GB process behind.
    fn drop(&mut self) {
        if self.stdin.is_some() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stand-in for the script, in sh, that speaks the `--serve` protocol: it answers each
    /// batch size with a chatter line and a record whose total is the batch size in seconds.
    const FAKE: &str = r#"
echo "loading"
echo BENCH_READY
while read -r b; do
  echo "chatter for $b"
  if [ "$b" = 99 ]; then echo 'BENCH_JSON {"batch": 98, "total": 1.0}'; continue; fi
  if [ "$b" = 7 ]; then exit 3; fi
  echo "BENCH_JSON {\"batch\": $b, \"vision\": 0.25, \"flow\": 0.5, \"total\": $b.0, \"seq\": 555}"
done
"#;

    /// The fake script, written for one test; the file is removed once the server started.
    fn fake_server(test: &str) -> TorchServer {
        let script =
            std::env::temp_dir().join(format!("vla-bench-torch-{}-{test}.sh", std::process::id()));
        std::fs::write(&script, FAKE).unwrap();
        let run = TorchRun {
            python: Path::new("/bin/sh"),
            script: Some(script.clone()),
            model: Path::new("."),
            mode: "bf16",
            flow_steps: 8,
            instruction_tokens: 18,
            threads: 2,
            stages: &["vision".to_owned(), "flow".to_owned()],
        };
        let mut server = TorchServer::start(&run, 555).unwrap();
        // Once sh has answered it holds the script open, and the file may go.
        assert_eq!(server.replan(2).unwrap().total, 2.0);
        std::fs::remove_file(&script).unwrap();
        server
    }

    #[test]
    fn each_replan_is_answered_in_turn_and_a_clean_exit_finishes() {
        let mut server = fake_server("in_turn");
        for batch in [1, 4, 1] {
            let m = server.replan(batch).unwrap();
            assert_eq!(m.label, "torch bf16 autocast");
            assert_eq!(m.batch, batch);
            assert_eq!(m.total, batch as f64);
            assert_eq!(m.stages, [Some(0.25), None, Some(0.5)]);
            assert!(!m.rust);
        }
        server.finish().unwrap();
    }

    #[test]
    fn a_wrong_answer_or_an_early_exit_is_an_error_naming_it() {
        let mut server = fake_server("errors");
        let wrong = server.replan(99).unwrap_err().to_string();
        assert!(wrong.contains("answered batch 98"), "{wrong}");
        let gone = server.replan(7).unwrap_err().to_string();
        assert!(gone.contains("exited while computing batch 7"), "{gone}");
        assert!(server.replan(1).is_err());
    }

    #[test]
    fn an_unknown_mode_is_refused_before_anything_starts() {
        let run = TorchRun {
            python: Path::new("/nonexistent/python"),
            script: None,
            model: Path::new("."),
            mode: "fp16",
            flow_steps: 8,
            instruction_tokens: 18,
            threads: 2,
            stages: &[],
        };
        let err = TorchServer::start(&run, 1).err().unwrap().to_string();
        assert!(err.contains("fp32 and/or bf16, got `fp16`"), "{err}");
    }
}
