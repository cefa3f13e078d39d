//! `vla-mesh bench`: per-stage time, GFLOP/s and peak resident memory of a model folder, with
//! the ratios that make sense on a shared machine measured in the same run.
//!
//! The model family is read from the folder: `config.yaml` is Foundry-VLA ([`foundry`]),
//! `config.json` is VAT ([`vat`]). Batch sizes and precisions are lists (`--batch 1,4,16
//! --precision f32,bf16`); every combination runs back to back in this process, one model load
//! per precision, with the peak resident set reset before each load so each precision reports
//! its own peak.
//!
//! Ratios printed:
//! - **plain GEMM**: every stage against a plain GEMM on exactly the matrix products it performs
//!   (same m, k, n, same thread pool): faer's f32 GEMM, and for bf16 also the runtime's bf16
//!   Linear on the same kernel. A ratio near 1 says the stage spends its time in the products;
//!   the gap is attention, norms, activations and data movement. `--no-gemm-baseline` skips it.
//! - **PyTorch** (Foundry-VLA, `--python PATH`): the eager-PyTorch baseline
//!   (services/runtime/bench/pytorch_baseline.py) runs in a process of its own per torch mode
//!   (fp32 eager, bf16 autocast) on the same inputs' shapes and thread count, and every row is
//!   compared with each torch mode (speed-up = torch time / time). The mode of the same
//!   arithmetic as a Rust precision alternates with it round by round (ours, then torch's, for
//!   each of `--repeats` rounds), and the median and range of those rounds' speed-ups are
//!   printed too: a shared machine's load changes within minutes.
//!
//! - **the CPU's ceiling**: every row's GFLOP/s as a share of the arithmetic ceiling of its
//!   precision on this CPU ([`Ceilings`]), measured before every timed round of this run, so the
//!   share does not move with the host's clock as GFLOP/s does. For Foundry-VLA it also gives the
//!   shortest replan the CPU allows, and so the most any implementation could gain on torch here.
//!
//! FLOPs are counted analytically from the config (2·m·k·n per product, 4·q·k·d per attention
//! layer as executed, the causal mask included in full because the kernels compute the masked
//! scores too), so every mode of one shape is credited the same work.

mod foundry;
mod torch;
mod vat;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use faer::{Accum, Mat, Par};
use vla_kernels::{measure_read_bandwidth, Bandwidth, MIN_BANDWIDTH_BYTES};
use vla_runtime::layers::Linear;
use vla_runtime::{arithmetic_ceiling, Ceiling, KernelKind, Precision, Work};

/// Arguments of `vla-mesh bench`.
#[derive(clap::Args)]
pub struct Args {
    /// Model folder: Foundry-VLA (`init-model --preset foundry-vla-1.7b`) or VAT
    /// (`init-model --preset vat-libero`); the family is read from the folder.
    #[arg(long)]
    model: PathBuf,
    /// Requests per batch; a comma-separated list runs each size in turn (`1,4,16`).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    batch: Vec<usize>,
    /// Arithmetic of the products, a comma-separated list: `f32` (exact, faer) and/or `bf16`
    /// (bf16 operands, f32 accumulation, on the best kernel or the one VLA_BF16_KERNEL names).
    #[arg(long, value_delimiter = ',', default_value = "f32")]
    precision: Vec<Precision>,
    /// Timed rounds per batch size; the fastest is reported. Foundry-VLA runs an untimed
    /// warm-up round first, and with `--python` follows each round of a precision at once by one
    /// of the torch mode of the same arithmetic.
    #[arg(long, default_value_t = 2)]
    repeats: usize,
    /// Skip the plain-GEMM baseline (it costs about as long as the products themselves).
    #[arg(long)]
    no_gemm_baseline: bool,
    /// Foundry-VLA: flow-matching steps.
    #[arg(long, default_value_t = 8)]
    flow_steps: usize,
    /// Foundry-VLA: text tokens of the instruction (the prompt also holds the image tokens).
    #[arg(long, default_value_t = 18)]
    instruction_tokens: usize,
    /// Foundry-VLA: stages to run, a comma-separated subset of `vision,llm,flow`. A stage whose
    /// predecessor is skipped gets seeded random inputs of the right shape.
    #[arg(long, value_delimiter = ',', default_value = "vision,llm,flow")]
    stages: Vec<String>,
    /// Foundry-VLA: a Python interpreter with torch, safetensors and pyyaml; runs the PyTorch
    /// baseline on the same shapes, alternating with the Rust runs, and prints the speed-ups.
    #[arg(long)]
    python: Option<PathBuf>,
    /// Foundry-VLA: torch modes to run with `--python`: `fp32` (eager) and/or `bf16` (CPU
    /// autocast over fp32 weights).
    #[arg(long, value_delimiter = ',', default_value = "fp32,bf16")]
    torch_modes: Vec<String>,
    /// The baseline script (default: services/runtime/bench/pytorch_baseline.py of this source tree).
    #[arg(long)]
    torch_script: Option<PathBuf>,
    /// VAT: FiLM modes, a comma-separated subset of `unfolded,folded` (the unfolded MLP runs per
    /// request; folded reads a per-task table built at load).
    #[arg(long, value_delimiter = ',', default_value = "unfolded,folded")]
    film: Vec<String>,
}

/// Runs the benchmark for the folder's family and prints the tables.
pub fn run(mut args: Args) -> Result<ExitCode> {
    if args.batch.is_empty() || args.batch.contains(&0) {
        bail!("--batch needs sizes of at least 1, got {:?}", args.batch);
    }
    if args.model.join("config.yaml").is_file() {
        args.model = super::convert::servable_model_dir(&args.model)?;
        foundry::run(&args)
    } else if args.model.join("config.json").is_file() {
        vat::run(&args)
    } else {
        bail!(
            "{} holds neither config.yaml (Foundry-VLA) nor config.json (VAT)",
            args.model.display()
        )
    }
}

/// A precision's index in [`Ceilings`]' per-precision arrays.
fn slot_of(precision: Precision) -> usize {
    match precision {
        Precision::F32 => 0,
        Precision::Bf16 => 1,
    }
}

/// The precisions, in [`slot_of`] order.
pub(crate) const PRECISIONS: [Precision; 2] = [Precision::F32, Precision::Bf16];

/// Shortest time between two measurements of one precision's ceiling.
const CEILING_EVERY: Duration = Duration::from_secs(1);

/// The arithmetic ceiling of each precision on this CPU ([`arithmetic_ceiling`], on the bench's
/// threads), measured again before every timed round; each keeps the highest of its
/// measurements, the one taken at the fastest clock. Rows are the fastest of their rounds, so a
/// row's share of its ceiling compares best with best. The loop is about 80 ms of one
/// instruction on register operands, so it is skipped when the last one of its precision was
/// less than [`CEILING_EVERY`] ago (the flow head alone takes 200 ms a round). The memory read
/// rate is measured when no model is loaded ([`Ceilings::measure_memory`]), since its buffer
/// would count in a peak RSS.
#[derive(Default)]
pub(crate) struct Ceilings {
    /// The highest per precision, in [`slot_of`] order.
    best: [Option<Ceiling>; 2],
    /// Measurements taken, per precision.
    counts: [usize; 2],
    /// When each precision's was last measured.
    last: [Option<Instant>; 2],
    memory: Option<Bandwidth>,
    memory_count: usize,
    /// Why a precision (or memory, `None`) has no ceiling here, when it has none.
    missing: Vec<(Option<Precision>, String)>,
}

impl Ceilings {
    /// Measures `precision`'s ceiling now, unless it was measured less than [`CEILING_EVERY`]
    /// ago, and keeps it if it is the highest so far.
    pub(crate) fn measure(&mut self, precision: Precision) {
        let i = slot_of(precision);
        if self.last[i].is_some_and(|t| t.elapsed() < CEILING_EVERY) {
            return;
        }
        self.last[i] = Some(Instant::now());
        match arithmetic_ceiling(precision, threads()) {
            Ok(now) => {
                self.counts[i] += 1;
                if self.best[i].is_none_or(|b| now.gflops > b.gflops) {
                    self.best[i] = Some(now);
                }
            }
            Err(e) => self.note_missing(Some(precision), e.to_string()),
        }
    }

    /// Measures the memory read rate over a buffer far larger than the caches and keeps it if
    /// it is the highest so far.
    pub(crate) fn measure_memory(&mut self) {
        match measure_read_bandwidth(2 * MIN_BANDWIDTH_BYTES, threads()) {
            Ok(now) => {
                self.memory_count += 1;
                if self.memory.is_none_or(|m| now.gb_per_s > m.gb_per_s) {
                    self.memory = Some(now);
                }
            }
            Err(e) => self.note_missing(None, e.to_string()),
        }
    }

    /// Keeps the first reason each ceiling could not be measured.
    fn note_missing(&mut self, what: Option<Precision>, why: String) {
        if !self.missing.iter().any(|(w, _)| *w == what) {
            self.missing.push((what, why));
        }
    }

    /// The highest memory read rate measured so far.
    pub(crate) fn memory(&self) -> Option<Bandwidth> {
        self.memory
    }

    /// The highest ceiling of `precision` measured so far.
    pub(crate) fn of(&self, precision: Precision) -> Option<Ceiling> {
        self.best[slot_of(precision)]
    }

    /// `gflops` as a percentage of `precision`'s ceiling, or `-` without one.
    pub(crate) fn share(&self, precision: Precision, gflops: f64) -> String {
        self.of(precision).map_or("-".to_owned(), |c| {
            format!("{:.0}%", 100.0 * gflops / c.gflops)
        })
    }

    /// One line per precision and one for memory: the ceiling and how it was measured, or why
    /// there is none.
    pub(crate) fn print(&self) {
        for precision in PRECISIONS {
            let i = slot_of(precision);
            if let Some(c) = self.best[i] {
                println!(
                    "{precision} ceiling: {:.1} GFLOP/s, {} alone on {} threads at once ({:.1} each), the highest of {} measurements in this run",
                    c.gflops,
                    c.unit.instruction(),
                    c.threads,
                    c.gflops_per_thread(),
                    self.counts[i]
                );
            }
        }
        if let Some(m) = self.memory {
            println!(
                "memory: {:.1} GB/s read on {} threads at once, over {} MiB, the highest of {} measurements in this run",
                m.gb_per_s,
                m.threads,
                m.bytes >> 20,
                self.memory_count
            );
        }
        for (what, why) in &self.missing {
            match what {
                Some(precision) => println!("{precision} ceiling: none measured ({why})"),
                None => println!("memory: none measured ({why})"),
            }
        }
    }
}

/// Plain-GEMM timings, one measurement per distinct shape and engine, reused across stages,
/// modes and batch sizes of one run.
#[derive(Default)]
pub(crate) struct GemmBaseline {
    repeats: usize,
    seconds: HashMap<(usize, usize, usize, Option<KernelKind>), f64>,
}

impl GemmBaseline {
    pub(crate) fn new(repeats: usize) -> Self {
        GemmBaseline {
            repeats: repeats.max(2),
            seconds: HashMap::new(),
        }
    }

    /// GFLOP/s of the stage's products on faer f32 (`kernel` None) or the bf16 Linear.
    pub(crate) fn rate(&mut self, work: &Work, kernel: Option<KernelKind>) -> Result<f64> {
        let mut secs = 0.0;
        for &(m, k, n, times) in work.gemms() {
            let key = (m, k, n, kernel);
            let one = match self.seconds.get(&key) {
                Some(s) => *s,
                None => {
                    let s = time_gemm(m, k, n, kernel, self.repeats)?;
                    self.seconds.insert(key, s);
                    s
                }
            };
            secs += one * times as f64;
        }
        Ok(work.gemm_flops() / secs.max(1e-12) / 1e9)
    }
}

/// The fastest of `repeats` runs of one product.
fn time_gemm(
    m: usize,
    k: usize,
    n: usize,
    kernel: Option<KernelKind>,
    repeats: usize,
) -> Result<f64> {
    let secs = match kernel {
        None => {
            let a = Mat::from_fn(m, k, |i, j| ((i * 31 + j * 17) % 13) as f32 * 0.01);
            let b = Mat::from_fn(k, n, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.01);
            let mut c = Mat::<f32>::zeros(m, n);
            best_of(repeats, || {
                faer::linalg::matmul::matmul(
                    c.as_mut(),
                    Accum::Replace,
                    a.as_ref(),
                    b.as_ref(),
                    1.0f32,
                    Par::rayon(0),
                )
            })
        }
        Some(kind) => {
            let w: Vec<f32> = (0..n * k).map(|i| ((i * 7) % 11) as f32 * 0.01).collect();
            let layer = Linear::from_parts(w, None, k, n)
                .into_bf16(kind)
                .context("packing a baseline weight")?;
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 31) % 13) as f32 * 0.01).collect();
            let mut out = vec![0.0f32; m * n];
            best_of(repeats, || layer.forward_into(&a, m, &mut out))
        }
    };
    Ok(secs.as_secs_f64())
}

/// The fastest of `repeats` runs (at least one).
pub(crate) fn best_of(repeats: usize, mut f: impl FnMut()) -> Duration {
    (0..repeats.max(1))
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed()
        })
        .min()
        .unwrap_or_default()
}

/// Peak resident set size of this process, from /proc (Linux).
pub fn peak_rss_bytes() -> Option<u64> {
    proc_status_kib("VmHWM:").map(|kb| kb * 1024)
}

/// Current resident set size of this process, from /proc (Linux).
pub fn rss_bytes() -> Option<u64> {
    proc_status_kib("VmRSS:").map(|kb| kb * 1024)
}

fn proc_status_kib(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// Resets the kernel's peak-RSS mark to the current RSS (Linux ≥ 4.0), so the next
/// [`peak_rss_bytes`] covers only what runs after. Returns false where that is not possible.
pub(crate) fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// `x` with at least three significant digits and at least one decimal: `1846.0`, `73.7`,
/// `0.0123`. Floors and times of the tiny presets are small fractions of what the 1.7B's are.
pub(crate) fn digits3(x: f64) -> String {
    let decimals = if x.is_finite() && x > 0.0 {
        (2 - x.log10().floor() as i64).clamp(1, 12) as usize
    } else {
        1
    };
    format!("{x:.decimals$}")
}

pub(crate) fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1u64 << 20) as f64
}

/// The threads the runtime's products use (`RAYON_NUM_THREADS` sets them; the PyTorch baseline
/// is given the same number).
pub(crate) fn threads() -> usize {
    vla_runtime::compute_threads()
}

/// The compute label of a loaded model: `f32 on avx512f` (or `f32 on faer`) or `bf16 on amx`.
pub(crate) fn compute_label(precision: Precision, kernel: Option<KernelKind>) -> String {
    match kernel {
        Some(kind) => format!("{precision} on {kind}"),
        None => format!("{precision} on {}", vla_runtime::f32_kernel()),
    }
}

/// The model folder must exist and hold a weights file before anything is timed.
pub(crate) fn check_weights(dir: &Path) -> Result<()> {
    let file = dir.join("model.safetensors");
    anyhow::ensure!(file.is_file(), "{} is missing", file.display());
    Ok(())
}
