//! `vla-mesh bench`: per-stage time, GFLOP/s, and the ratio to a plain GEMM of the same shapes
//! timed in the same run, plus peak resident memory, in f32 or bf16 (`--precision`).
//!
//! Bare times on shared machines mean little, so every stage is reported against a plain GEMM
//! on exactly the matrix products that stage performs (same m, k, n, same thread pool),
//! measured back to back: faer's own for `--precision f32`, the runtime's bf16 Linear on the
//! same kernel for `--precision bf16`. Peak resident memory is read right after the stages ran,
//! before the baseline matrices are built, so it is the model's (mapped checkpoint pages that
//! were read count too; the runtime releases them tensor by tensor while loading). A ratio near 1 says the stage spends its time in the products; the
//! gap is the attention, norms, activations and data movement around them.
//!
//! FLOPs are counted analytically from the config (2·m·k·n per product, 4·q·k·d per attention
//! layer as executed, the causal mask included in full because the kernel computes the masked
//! scores too).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use faer::{Accum, Mat, Par};
use vla_runtime::layers::Linear;
use vla_runtime::models::foundry_vla::init::demo_prompt;
use vla_runtime::models::foundry_vla::{
    FlowInput, FoundryVla, FoundryVlaConfig, ImageBatch, PromptInput,
};
use vla_runtime::noise::gaussian_noise;
use vla_runtime::{KernelKind, Precision};

/// Arguments of `vla-mesh bench`.
#[derive(clap::Args)]
pub struct Args {
    /// Model folder (for example from `vla-mesh init-model --preset foundry-vla-1.7b`).
    #[arg(long)]
    model: PathBuf,
    /// Requests per batch.
    #[arg(long, default_value_t = 1)]
    batch: usize,
    /// Flow-matching steps.
    #[arg(long, default_value_t = 8)]
    flow_steps: usize,
    /// Text tokens of the instruction (the prompt also holds the image tokens and wrappers).
    #[arg(long, default_value_t = 18)]
    instruction_tokens: usize,
    /// Timed repetitions per measurement; the fastest is reported.
    #[arg(long, default_value_t = 2)]
    repeats: usize,
    /// Arithmetic of the products: `f32` (exact, faer) or `bf16` (bf16 operands, f32
    /// accumulation, on the best kernel or the one VLA_BF16_KERNEL names).
    #[arg(long, default_value_t = Precision::F32)]
    precision: Precision,
}

/// Products of one stage: `(m, k, n, how many times)`, plus FLOPs outside products.
#[derive(Default)]
struct Work {
    gemms: Vec<(usize, usize, usize, usize)>,
    other_flops: f64,
}

impl Work {
    fn gemm(&mut self, m: usize, k: usize, n: usize, times: usize) {
        self.gemms.push((m, k, n, times));
    }

    fn gemm_flops(&self) -> f64 {
        self.gemms
            .iter()
            .map(|&(m, k, n, t)| 2.0 * (m * k * n * t) as f64)
            .sum()
    }

    fn flops(&self) -> f64 {
        self.gemm_flops() + self.other_flops
    }
}

fn vision_work(cfg: &FoundryVlaConfig, images: usize) -> Work {
    let v = &cfg.vit;
    let (p, d) = (v.patches(), v.dim);
    let rows = images * p;
    let mut w = Work::default();
    w.gemm(rows, 3 * v.patch * v.patch, d, 1);
    w.gemm(rows, d, 3 * d, v.layers);
    w.gemm(rows, d, d, v.layers);
    w.gemm(rows, d, v.mlp_dim, v.layers);
    w.gemm(rows, v.mlp_dim, d, v.layers);
    w.gemm(
        images * v.tokens_per_image(),
        d * v.shuffle * v.shuffle,
        cfg.llm.dim,
        1,
    );
    w.other_flops = 4.0 * (images * p * p * d * v.layers) as f64;
    w
}

fn llm_work(cfg: &FoundryVlaConfig, batch: usize, seq: usize) -> Work {
    let t = &cfg.llm;
    let (d, f, l) = (t.dim, t.ffn_dim, t.layers);
    let rows = batch * seq;
    let mut w = Work::default();
    w.gemm(rows, d, 3 * d, l);
    w.gemm(rows, d, d, l - 1);
    w.gemm(rows, d, 2 * f, l - 1);
    w.gemm(rows, f, d, l - 1);
    // The last layer computes only the action-token row.
    w.gemm(batch.max(2), d, d, 1);
    w.gemm(batch.max(2), d, 2 * f, 1);
    w.gemm(batch.max(2), f, d, 1);
    w.other_flops = 4.0 * (batch * seq * seq * d * (l - 1) + batch * seq * d) as f64;
    w
}

fn flow_work(cfg: &FoundryVlaConfig, batch: usize, steps: usize) -> Work {
    let t = &cfg.head;
    let (d, f, l) = (t.dim, t.ffn_dim, t.layers);
    let (seq, horizon) = (cfg.head_seq_len(), cfg.horizon());
    let rows = batch * seq;
    let mut w = Work::default();
    w.gemm(batch * cfg.cond_tokens(), cfg.cond_dim(), d, steps);
    w.gemm(batch * horizon, cfg.action_dim, d, steps);
    w.gemm(rows, d, 3 * d, l * steps);
    w.gemm(rows, d, d, (l - 1) * steps);
    w.gemm(rows, d, 2 * f, (l - 1) * steps);
    w.gemm(rows, f, d, (l - 1) * steps);
    w.gemm(batch * horizon, d, d, steps);
    w.gemm(batch * horizon, d, 2 * f, steps);
    w.gemm(batch * horizon, f, d, steps);
    w.gemm(batch * horizon, d, cfg.action_dim, steps);
    w.other_flops = 4.0 * (batch * seq * seq * d * l * steps) as f64;
    w
}

/// Time of a plain GEMM on the stage's products, fastest of `repeats`: faer's in f32, the bf16
/// Linear on `kernel` otherwise.
fn plain_gemm_seconds(work: &Work, repeats: usize, kernel: Option<KernelKind>) -> Result<f64> {
    let Some(kind) = kernel else {
        return Ok(faer_gemm_seconds(work, repeats));
    };
    let mut layers = Vec::with_capacity(work.gemms.len());
    for &(m, k, n, times) in &work.gemms {
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 7) % 11) as f32 * 0.01).collect();
        let layer = Linear::from_parts(w, None, k, n)
            .into_bf16(kind)
            .context("packing a baseline weight")?;
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 31) % 13) as f32 * 0.01).collect();
        layers.push((layer, a, vec![0.0f32; m * n], m, times));
    }
    Ok(best_of(repeats, || {
        for (layer, a, out, m, times) in layers.iter_mut() {
            for _ in 0..*times {
                layer.forward_into(a, *m, out);
            }
        }
    })
    .as_secs_f64())
}

/// Time of faer's f32 GEMM on the stage's products, fastest of `repeats`.
fn faer_gemm_seconds(work: &Work, repeats: usize) -> f64 {
    let mut mats: Vec<(Mat<f32>, Mat<f32>, Mat<f32>, usize)> = work
        .gemms
        .iter()
        .map(|&(m, k, n, times)| {
            let a = Mat::from_fn(m, k, |i, j| ((i * 31 + j * 17) % 13) as f32 * 0.01);
            let b = Mat::from_fn(k, n, |i, j| ((i * 7 + j * 3) % 11) as f32 * 0.01);
            (a, b, Mat::zeros(m, n), times)
        })
        .collect();
    best_of(repeats, || {
        for (a, b, c, times) in mats.iter_mut() {
            for _ in 0..*times {
                faer::linalg::matmul::matmul(
                    c.as_mut(),
                    Accum::Replace,
                    a.as_ref(),
                    b.as_ref(),
                    1.0f32,
                    Par::rayon(0),
                );
            }
        }
    })
    .as_secs_f64()
}

fn best_of(repeats: usize, mut f: impl FnMut()) -> Duration {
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
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Runs the benchmark and prints the table.
pub fn run(args: Args) -> Result<ExitCode> {
    let load_start = Instant::now();
    let model = FoundryVla::load_with(&args.model, args.precision)
        .with_context(|| format!("loading {} in {}", args.model.display(), args.precision))?;
    let load_secs = load_start.elapsed().as_secs_f64();
    let cfg = model.config.clone();
    let (b, n, side) = (args.batch.max(1), cfg.images_per_sample, cfg.vit.img_size);
    let pixels: Vec<Vec<f32>> = (0..b)
        .map(|i| gaussian_noise(i as u64, n * 3 * side * side))
        .collect();
    let prompts: Vec<Vec<i64>> = (0..b)
        .map(|i| demo_prompt(&cfg, n, args.instruction_tokens, i as u64))
        .collect();
    let seq = prompts[0].len() + 1;
    let images: Vec<ImageBatch> = pixels
        .iter()
        .map(|p| ImageBatch {
            pixels: p,
            count: n,
            height: side,
            width: side,
        })
        .collect();

    let mut tokens = Vec::new();
    let vision_t = best_of(args.repeats, || {
        tokens = model.vision.forward(&images, None).unwrap_or_default()
    });
    anyhow::ensure!(!tokens.is_empty(), "vision stage failed");
    let per = tokens.len() / b;
    let prompt_inputs: Vec<PromptInput> = prompts
        .iter()
        .enumerate()
        .map(|(i, ids)| PromptInput {
            input_ids: ids,
            image_tokens: &tokens[i * per..(i + 1) * per],
        })
        .collect();
    let mut cond = Vec::new();
    let llm_t = best_of(args.repeats, || {
        cond = model.llm.forward(&prompt_inputs, None).unwrap_or_default()
    });
    anyhow::ensure!(!cond.is_empty(), "llm stage failed");
    let (t, a) = (cfg.horizon(), cfg.action_dim);
    let proprio = vec![0.1f32; cfg.proprio_steps() * cfg.proprio_dim];
    let actions = vec![0.0f32; t * a];
    let mask: Vec<bool> = (0..t).map(|i| i < cfg.past).collect();
    let noise: Vec<Vec<f32>> = (0..b)
        .map(|i| gaussian_noise(100 + i as u64, t * a))
        .collect();
    let cd = cfg.cond_dim();
    let flows: Vec<FlowInput> = (0..b)
        .map(|i| FlowInput {
            conditioning: &cond[i * cd..(i + 1) * cd],
            proprio: &proprio,
            actions: &actions,
            past_mask: &mask,
            noise: &noise[i],
        })
        .collect();
    let mut out = Vec::new();
    let flow_t = best_of(args.repeats, || {
        out = model
            .head
            .sample(&flows, args.flow_steps, None)
            .unwrap_or_default()
    });
    anyhow::ensure!(!out.is_empty(), "flow stage failed");
    let model_rss = peak_rss_bytes();
    let kernel = model.kernel();
    let compute = match kernel {
        Some(kind) => format!("{} on {kind}", model.precision()),
        None => format!("{} on faer", model.precision()),
    };

    println!(
        "vla-mesh bench: {compute}, batch {b}, {n} images of {side}², prompt {seq} tokens, {} flow steps, {} threads, weights {:.1} MiB, load {load_secs:.1} s",
        args.flow_steps,
        rayon_threads(),
        model.weight_bytes() as f64 / (1u64 << 20) as f64
    );
    if kernel.is_some() {
        println!("kernels: {}", vla_runtime::kernel_report());
    }
    let baseline = match kernel {
        Some(_) => "bf16 GEMM/s",
        None => "faer GEMM/s",
    };
    println!(
        "{:<8} {:>10} {:>10} {:>12} {:>12} {:>9}",
        "stage", "time ms", "GFLOP", "GFLOP/s", baseline, "ratio"
    );
    let works = [
        ("vision", vision_work(&cfg, b * n), vision_t),
        ("llm", llm_work(&cfg, b, seq), llm_t),
        ("flow", flow_work(&cfg, b, args.flow_steps), flow_t),
    ];
    let mut total = (0.0, 0.0);
    for (name, work, time) in &works {
        let secs = time.as_secs_f64();
        let gemm_secs = plain_gemm_seconds(work, args.repeats, kernel)?;
        let rate = work.flops() / secs / 1e9;
        let plain = work.gemm_flops() / gemm_secs / 1e9;
        total.0 += secs;
        total.1 += work.flops();
        println!(
            "{name:<8} {:>10.1} {:>10.2} {:>12.1} {:>12.1} {:>9.2}",
            secs * 1e3,
            work.flops() / 1e9,
            rate,
            plain,
            rate / plain
        );
    }
    println!(
        "{:<8} {:>10.1} {:>10.2} {:>12.1}",
        "total",
        total.0 * 1e3,
        total.1 / 1e9,
        total.1 / total.0 / 1e9
    );
    let mib = |bytes: u64| bytes as f64 / (1u64 << 20) as f64;
    if let (Some(model), Some(all)) = (model_rss, peak_rss_bytes()) {
        println!(
            "peak resident memory: {:.0} MiB for load and stages, {:.0} MiB with the GEMM baselines",
            mib(model),
            mib(all)
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
