//! `vla-mesh bench`: per-stage time, GFLOP/s, and the ratio to a plain faer GEMM of the same
//! shapes timed in the same run, plus peak resident memory.
//!
//! Bare times on shared machines mean little, so every stage is reported against faer's own
//! GEMM on exactly the matrix products that stage performs (same m, k, n, same thread pool),
//! measured back to back. A ratio near 1 says the stage spends its time in the products; the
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
use vla_runtime::models::foundry_vla::init::demo_prompt;
use vla_runtime::models::foundry_vla::{
    FlowInput, FoundryVla, FoundryVlaConfig, ImageBatch, PromptInput,
};
use vla_runtime::noise::gaussian_noise;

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

/// Time of faer's GEMM on the stage's products, fastest of `repeats`.
fn plain_gemm_seconds(work: &Work, repeats: usize) -> f64 {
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
    let model = FoundryVla::load(&args.model)
        .with_context(|| format!("loading {}", args.model.display()))?;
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

    println!(
        "vla-mesh bench: batch {b}, {n} images of {side}², prompt {seq} tokens, {} flow steps, {} threads, load {load_secs:.1} s",
        args.flow_steps,
        rayon_threads()
    );
    println!(
        "{:<8} {:>10} {:>10} {:>12} {:>12} {:>9}",
        "stage", "time ms", "GFLOP", "GFLOP/s", "faer GEMM/s", "ratio"
    );
    let works = [
        ("vision", vision_work(&cfg, b * n), vision_t),
        ("llm", llm_work(&cfg, b, seq), llm_t),
        ("flow", flow_work(&cfg, b, args.flow_steps), flow_t),
    ];
    let mut total = (0.0, 0.0);
    for (name, work, time) in &works {
        let secs = time.as_secs_f64();
        let gemm_secs = plain_gemm_seconds(work, args.repeats);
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
    if let Some(rss) = peak_rss_bytes() {
        println!(
            "peak resident memory: {:.2} GiB",
            rss as f64 / (1u64 << 30) as f64
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
