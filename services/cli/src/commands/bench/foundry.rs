//! The Foundry-VLA benchmark (issues 2 and 6): one replan per batch — vision (ViT, pixel
//! shuffle, projector), LLM (conditioning from the last k layers at the action token), flow (the
//! flow-matching sampler) — per precision and batch size, optionally alternating with the
//! eager-PyTorch baseline on the same shapes ([`super::torch`]), and one table comparing every
//! mode.
//!
//! Each precision loads only the stages asked for, once, and runs every batch size; its peak
//! resident memory is measured from just before its load. Inputs are seeded: random images,
//! the SmolVLM2-shaped demo prompt, and random conditioning / image tokens for a stage whose
//! predecessor is skipped (`--stages flow` times the flow head alone).

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use vla_runtime::models::foundry_vla::init::demo_prompt;
use vla_runtime::models::foundry_vla::{
    weights_path, ActionHead, FlowInput, FoundryVlaConfig, ImageBatch, LanguageModel, PromptInput,
    VisionEncoder, BACKBONE_PREFIX,
};
use vla_runtime::noise::gaussian_noise;
use vla_runtime::weights::WeightFile;
use vla_runtime::{KernelKind, Precision, Work};

use super::torch::{self, TorchRun, TorchServer};
use super::{
    check_weights, compute_label, digits3, mib, peak_rss_bytes, reset_peak_rss, threads, Args,
    Ceilings, GemmBaseline, PRECISIONS,
};

/// The stages, in pipeline order.
pub(crate) const STAGES: [&str; 3] = ["vision", "llm", "flow"];

/// The FLOPs of `stage` at batch `b`.
pub(crate) fn stage_work(
    cfg: &FoundryVlaConfig,
    stage: &str,
    b: usize,
    seq: usize,
    steps: usize,
) -> Work {
    match stage {
        "vision" => cfg.vision_work(b * cfg.images_per_sample),
        "llm" => cfg.llm_work(&vec![seq; b]),
        _ => cfg.flow_work(b, steps),
    }
}

/// One mode's measurements at one batch size.
#[derive(Debug)]
pub(crate) struct Measured {
    /// `f32 on avx512f`, `bf16 on amx`, `torch fp32`, `torch bf16 autocast`.
    pub label: String,
    /// The arithmetic of its products (torch's bf16 autocast: bf16).
    pub precision: Precision,
    /// Requests in the batch.
    pub batch: usize,
    /// Seconds per stage, in [`STAGES`] order; `None` for a stage not run.
    pub stages: [Option<f64>; 3],
    /// Seconds of the whole replan (the sum of the stages for the Rust runs).
    pub total: f64,
    /// Peak resident memory of the mode's process (or load) up to this batch.
    pub peak_rss: Option<u64>,
    /// The bf16 kernel, for the plain-GEMM baseline.
    pub kernel: Option<KernelKind>,
    /// Whether this is a Rust row (gets the plain-GEMM ratio).
    pub rust: bool,
}

/// The loaded stages of one precision.
struct Stages {
    vision: Option<VisionEncoder>,
    llm: Option<LanguageModel>,
    head: Option<ActionHead>,
}

pub(crate) fn run(args: &Args) -> Result<ExitCode> {
    check_weights(&args.model)?;
    let mut run_stage = [false; 3];
    for s in &args.stages {
        match STAGES.iter().position(|x| x == s) {
            Some(i) => run_stage[i] = true,
            None => bail!("--stages takes a subset of vision,llm,flow; got `{s}`"),
        }
    }
    let cfg = FoundryVlaConfig::from_dir(&args.model)?;
    let (n, side) = (cfg.images_per_sample, cfg.vit.img_size);
    let seq = demo_prompt(&cfg, n, args.instruction_tokens, 0).len() + 1;
    println!(
        "vla-mesh bench (Foundry-VLA): {n} images of {side}², prompt {seq} tokens, {} flow steps, stages {}, {} threads, fastest of {} rounds after an untimed one",
        args.flow_steps,
        args.stages.join(","),
        threads(),
        args.repeats.max(1)
    );

    let torch_modes: &[String] = match args.python {
        Some(_) => &args.torch_modes,
        None => &[],
    };
    // Checked before any model is loaded.
    for mode in torch_modes {
        torch::label(mode)?;
    }
    let start_torch = |mode: &str| -> Result<TorchServer> {
        let run = TorchRun {
            python: args.python.as_deref().context("--python")?,
            script: args.torch_script.clone(),
            model: &args.model,
            mode,
            flow_steps: args.flow_steps,
            instruction_tokens: args.instruction_tokens,
            threads: threads(),
            stages: &args.stages,
        };
        TorchServer::start(&run, seq)
    };

    let mut results: Vec<Measured> = Vec::new();
    let mut pairs: Vec<Pairing> = Vec::new();
    let mut ceilings = Ceilings::default();
    // Before any model is loaded, and again after the last is dropped (below).
    ceilings.measure_memory();
    for &precision in &args.precision {
        // The torch mode of the same arithmetic runs right after each of this precision's
        // replans, loaded (in its own process) before this precision's model.
        let mut torch = torch_modes
            .iter()
            .find(|m| *m == torch_mode_of(precision))
            .map(|m| start_torch(m))
            .transpose()?;
        // The previous precision's model is dropped: hand its memory back before measuring.
        vla_runtime::alloc::release_free_memory();
        let reset = reset_peak_rss();
        let start = Instant::now();
        let file = WeightFile::open(&weights_path(&args.model))?;
        let root = file.weights_with(precision)?;
        let backbone = root.pp(BACKBONE_PREFIX);
        let stages = Stages {
            vision: match run_stage[0] {
                true => Some(VisionEncoder::load(&backbone, &cfg.vit, cfg.llm.dim)?),
                false => None,
            },
            llm: match run_stage[1] {
                true => Some(LanguageModel::load(&backbone, &cfg)?),
                false => None,
            },
            head: match run_stage[2] {
                true => Some(ActionHead::load(&root, &cfg)?),
                false => None,
            },
        };
        drop(root);
        drop(file);
        let kernel = stages
            .vision
            .as_ref()
            .and_then(VisionEncoder::kernel)
            .or_else(|| stages.llm.as_ref().and_then(LanguageModel::kernel))
            .or_else(|| stages.head.as_ref().and_then(ActionHead::kernel));
        let label = compute_label(precision, kernel);
        let weights: usize = stages.vision.as_ref().map_or(0, |s| s.weight_bytes())
            + stages.llm.as_ref().map_or(0, |s| s.weight_bytes())
            + stages.head.as_ref().map_or(0, |s| s.weight_bytes());
        println!(
            "{label}: loaded in {:.1} s, weights {:.0} MiB{}",
            start.elapsed().as_secs_f64(),
            mib(weights as u64),
            if reset {
                ""
            } else {
                " (peak RSS mark not reset: includes earlier precisions)"
            }
        );
        if kernel.is_some() {
            println!("kernels: {}", vla_runtime::kernel_report());
        }
        for &b in &args.batch {
            let mut fastest = [None; 3];
            let mut theirs: Option<Measured> = None;
            let mut speedups = Vec::new();
            // Untimed: the first replan of a shape pays for allocations on both sides and for
            // torch's kernel setup (its first bf16 replan took 1.6–1.8× as long as its later
            // ones here), which is not what a serving process pays per replan.
            replan(args, &cfg, &stages, b)?;
            if let Some(torch) = torch.as_mut() {
                torch.replan(b)?;
            }
            for _ in 0..args.repeats.max(1) {
                // The torch round that follows runs the same arithmetic on the same CPU.
                ceilings.measure(precision);
                let round = replan(args, &cfg, &stages, b)?;
                for (best, t) in fastest.iter_mut().zip(round) {
                    *best = t.map(|t| best.map_or(t, |b: f64| b.min(t)));
                }
                if let Some(torch) = torch.as_mut() {
                    let measured = torch.replan(b)?;
                    let ours = round.iter().flatten().sum::<f64>();
                    println!(
                        "  round {}, batch {b}: {label} {:.1} ms, {} {:.1} ms: {:.2}×",
                        speedups.len() + 1,
                        ours * 1e3,
                        measured.label,
                        measured.total * 1e3,
                        measured.total / ours
                    );
                    speedups.push(measured.total / ours);
                    theirs = Some(faster(theirs, measured));
                }
            }
            let total = fastest.iter().flatten().sum();
            println!(
                "{label}, batch {b}: {}total {:.1} ms",
                stage_line(&fastest),
                total * 1e3
            );
            results.push(Measured {
                label: label.clone(),
                precision,
                batch: b,
                stages: fastest,
                total,
                peak_rss: peak_rss_bytes(),
                kernel,
                rust: true,
            });
            if let Some(theirs) = theirs {
                println!(
                    "{}, batch {b}: {}total {:.1} ms",
                    theirs.label,
                    stage_line(&theirs.stages),
                    theirs.total * 1e3
                );
                pairs.push(Pairing {
                    ours: label.clone(),
                    theirs: theirs.label.clone(),
                    batch: b,
                    speedups,
                });
                results.push(theirs);
            }
        }
        if let Some(torch) = torch {
            torch.finish()?;
        }
    }

    // Torch modes that no Rust precision alternates with run on their own.
    for mode in torch_modes
        .iter()
        .filter(|m| !args.precision.iter().any(|&p| torch_mode_of(p) == *m))
    {
        let mut torch = start_torch(mode)?;
        for &b in &args.batch {
            let mut theirs = None;
            torch.replan(b)?; // untimed, as above
            for _ in 0..args.repeats.max(1) {
                ceilings.measure(torch::precision_of(mode)?);
                theirs = Some(faster(theirs, torch.replan(b)?));
            }
            results.extend(theirs);
        }
        torch.finish()?;
    }
    ceilings.measure_memory();
    print_table(args, &cfg, seq, &results, &ceilings)?;
    print_pairings(&pairs);
    print_floors(args, &cfg, seq, &results, &ceilings);
    Ok(ExitCode::SUCCESS)
}

/// The work of `r`'s whole replan: every stage it ran.
fn replan_work(args: &Args, cfg: &FoundryVlaConfig, seq: usize, r: &Measured) -> Work {
    let mut all = Work::default();
    for (i, s) in STAGES.iter().enumerate() {
        if r.stages[i].is_some() {
            let w = stage_work(cfg, s, r.batch, seq, args.flow_steps);
            all.add(&w);
        }
    }
    all
}

/// The ceilings, then per batch and precision the shortest replan they allow (a roofline): each
/// stage takes at least the longer of its FLOPs at the arithmetic ceiling and its weight reads at
/// the memory rate, and the replan at least their sum. No implementation's replan is shorter on
/// this machine, so a torch mode's time over that floor is the largest speed-up over it that any
/// implementation could show here.
fn print_floors(
    args: &Args,
    cfg: &FoundryVlaConfig,
    seq: usize,
    results: &[Measured],
    ceilings: &Ceilings,
) {
    println!();
    ceilings.print();
    let Some(memory) = ceilings.memory() else {
        return;
    };
    println!("Floors: per stage, the longer of its FLOPs at the ceiling (compute) and its weights read once per product at the memory rate (memory).");
    for &b in &args.batch {
        for precision in PRECISIONS {
            let (Some(ceiling), Some(first)) = (
                ceilings.of(precision),
                results
                    .iter()
                    .find(|r| r.batch == b && r.precision == precision),
            ) else {
                continue;
            };
            let mut floor = 0.0;
            let mut parts = Vec::new();
            for (i, stage) in STAGES.iter().enumerate() {
                if first.stages[i].is_none() {
                    continue;
                }
                let work = stage_work(cfg, stage, b, seq, args.flow_steps);
                let compute = work.flops() / (ceiling.gflops * 1e9);
                let reads = work.weight_bytes(precision) / (memory.gb_per_s * 1e9);
                let (t, bound) = match compute >= reads {
                    true => (compute, "compute"),
                    false => (reads, "memory"),
                };
                floor += t;
                parts.push(format!("{stage} {} ({bound})", digits3(t * 1e3)));
            }
            let mut line = format!(
                "batch {b}, {precision}: floor {} ms = {}",
                digits3(floor * 1e3),
                parts.join(" + ")
            );
            for r in results
                .iter()
                .filter(|r| r.batch == b && r.precision == precision)
            {
                let (ms, over) = (digits3(r.total * 1e3), r.total / floor);
                line += &match r.rust {
                    true => format!("; {} took {ms} ms ({over:.2}× the floor)", r.label),
                    false => format!(
                        "; {} took {ms} ms, so nothing can run more than {over:.2}× faster than it here",
                        r.label
                    ),
                };
            }
            println!("{line}");
        }
    }
}

/// The torch mode with the same arithmetic as `precision`.
fn torch_mode_of(precision: Precision) -> &'static str {
    match precision {
        Precision::F32 => "fp32",
        Precision::Bf16 => "bf16",
    }
}

/// The faster of two runs of one mode, by total.
fn faster(best: Option<Measured>, run: Measured) -> Measured {
    match best {
        Some(best) if best.total <= run.total => best,
        _ => run,
    }
}

/// The speed-ups of one Rust mode over the torch mode that ran right after each of its replans.
struct Pairing {
    ours: String,
    theirs: String,
    batch: usize,
    /// Torch's total / ours, round by round.
    speedups: Vec<f64>,
}

/// One line per pairing: the median speed-up of the alternating rounds and their range. A round's
/// two runs saw about the same load, so their ratio is steadier than the ratio of the table's two
/// fastest runs, which may come from different rounds.
fn print_pairings(pairs: &[Pairing]) {
    if pairs.is_empty() {
        return;
    }
    println!("Alternating rounds (each of our replans followed at once by torch's of the same arithmetic):");
    for p in pairs {
        let mut s = p.speedups.clone();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let median = (s[(n - 1) / 2] + s[n / 2]) / 2.0;
        println!(
            "  {} against {}, batch {}: {:.2}× median of {n} rounds ({:.2}–{:.2}×)",
            p.ours,
            p.theirs,
            p.batch,
            median,
            s[0],
            s[n - 1]
        );
    }
}

fn stage_line(stages: &[Option<f64>; 3]) -> String {
    STAGES
        .iter()
        .zip(stages)
        .filter_map(|(name, t)| t.map(|t| format!("{name} {:.1} ms, ", t * 1e3)))
        .collect()
}

/// Times one replan at batch `b`, each asked-for stage once.
fn replan(
    args: &Args,
    cfg: &FoundryVlaConfig,
    stages: &Stages,
    b: usize,
) -> Result<[Option<f64>; 3]> {
    let (n, side, d) = (cfg.images_per_sample, cfg.vit.img_size, cfg.llm.dim);
    let mut times = [None; 3];
    let per_request_tokens = n * cfg.vit.tokens_per_image() * d;
    let mut tokens = gaussian_noise(7, b * per_request_tokens);
    if let Some(vision) = &stages.vision {
        let pixels: Vec<Vec<f32>> = (0..b)
            .map(|i| gaussian_noise(i as u64, n * 3 * side * side))
            .collect();
        let images: Vec<ImageBatch> = pixels
            .iter()
            .map(|p| ImageBatch {
                pixels: p,
                count: n,
                height: side,
                width: side,
            })
            .collect();
        let mut failed = None;
        let t = timed(|| match vision.forward(&images, None) {
            Ok(out) => tokens = out,
            Err(e) => failed = Some(e),
        });
        if let Some(e) = failed {
            return Err(e).context("vision stage");
        }
        times[0] = Some(t);
    }
    let cd = cfg.cond_dim();
    let mut cond = gaussian_noise(8, b * cd);
    if let Some(llm) = &stages.llm {
        let prompts: Vec<Vec<i64>> = (0..b)
            .map(|i| demo_prompt(cfg, n, args.instruction_tokens, i as u64))
            .collect();
        ensure!(
            tokens.len() == b * per_request_tokens,
            "vision gave {} values",
            tokens.len()
        );
        let inputs: Vec<PromptInput> = prompts
            .iter()
            .enumerate()
            .map(|(i, ids)| PromptInput {
                input_ids: ids,
                image_tokens: &tokens[i * per_request_tokens..(i + 1) * per_request_tokens],
            })
            .collect();
        let mut failed = None;
        let t = timed(|| match llm.forward(&inputs, None) {
            Ok(out) => cond = out,
            Err(e) => failed = Some(e),
        });
        if let Some(e) = failed {
            return Err(e).context("llm stage");
        }
        times[1] = Some(t);
    }
    if let Some(head) = &stages.head {
        let (t_len, a) = (cfg.horizon(), cfg.action_dim);
        let proprio = vec![0.1f32; cfg.proprio_steps() * cfg.proprio_dim];
        let actions = vec![0.0f32; t_len * a];
        let mask: Vec<bool> = (0..t_len).map(|i| i < cfg.past).collect();
        let noise: Vec<Vec<f32>> = (0..b)
            .map(|i| gaussian_noise(100 + i as u64, t_len * a))
            .collect();
        let flows: Vec<FlowInput> = (0..b)
            .map(|i| FlowInput {
                conditioning: &cond[i * cd..(i + 1) * cd],
                proprio: &proprio,
                actions: &actions,
                past_mask: &mask,
                noise: &noise[i],
            })
            .collect();
        let mut failed = None;
        let t = timed(|| {
            if let Err(e) = head.sample(&flows, args.flow_steps, None) {
                failed = Some(e);
            }
        });
        if let Some(e) = failed {
            return Err(e).context("flow stage");
        }
        times[2] = Some(t);
    }
    Ok(times)
}

/// Seconds `f` takes.
fn timed(f: impl FnOnce()) -> f64 {
    let start = Instant::now();
    f();
    start.elapsed().as_secs_f64()
}

/// Per batch size, per stage and end to end: every mode's time, rate and speed-ups.
fn print_table(
    args: &Args,
    cfg: &FoundryVlaConfig,
    seq: usize,
    results: &[Measured],
    ceilings: &Ceilings,
) -> Result<()> {
    let mut baseline = GemmBaseline::new(args.repeats);
    let torch_labels: Vec<String> = results
        .iter()
        .filter(|r| !r.rust)
        .map(|r| r.label.clone())
        .fold(Vec::new(), |mut v, l| {
            if !v.contains(&l) {
                v.push(l);
            }
            v
        });
    println!();
    let mut header = format!(
        "{:<22} {:>5} {:>7} {:>10} {:>10} {:>8} {:>8} {:>7}",
        "mode", "batch", "stage", "time ms", "ms/req", "GFLOP", "GFLOP/s", "of CPU"
    );
    if !args.no_gemm_baseline {
        header += &format!(" {:>10}", "vs GEMM");
    }
    for t in &torch_labels {
        header += &format!(" {:>14}", format!("× {}", t.trim_start_matches("torch ")));
    }
    header += &format!(" {:>9}", "peak MiB");
    println!("{header}");
    // With one stage the end-to-end row would repeat it.
    let rows_per_batch = if args.stages.len() > 1 { 4 } else { 3 };
    for &b in &args.batch {
        for (si, stage) in STAGES
            .iter()
            .chain(["total"].iter())
            .enumerate()
            .take(rows_per_batch)
        {
            for r in results.iter().filter(|r| r.batch == b) {
                let secs = match r.stages.get(si) {
                    Some(t) => match t {
                        Some(t) => *t,
                        None => continue,
                    },
                    None => r.total,
                };
                let work = if si < 3 {
                    stage_work(cfg, stage, b, seq, args.flow_steps)
                } else {
                    replan_work(args, cfg, seq, r)
                };
                let rate = work.flops() / secs / 1e9;
                let mut line = format!(
                    "{:<22} {:>5} {:>7} {:>10.1} {:>10.1} {:>8} {:>8.1} {:>7}",
                    r.label,
                    b,
                    stage,
                    secs * 1e3,
                    secs * 1e3 / b as f64,
                    digits3(work.flops() / 1e9),
                    rate,
                    ceilings.share(r.precision, rate)
                );
                if !args.no_gemm_baseline {
                    let cell = if r.rust {
                        let plain = baseline.rate(&work, r.kernel)?;
                        format!("{:.2}", rate / plain)
                    } else {
                        "-".to_owned()
                    };
                    line += &format!(" {cell:>10}");
                }
                for t in &torch_labels {
                    let other = results
                        .iter()
                        .find(|o| &o.label == t && o.batch == b)
                        .and_then(|o| match o.stages.get(si) {
                            Some(x) => *x,
                            None => Some(o.total),
                        });
                    let cell = other.map_or("-".to_owned(), |o| format!("{:.2}×", o / secs));
                    line += &format!(" {cell:>14}");
                }
                let rss = r
                    .peak_rss
                    .map_or("-".to_owned(), |p| format!("{:.0}", mib(p)));
                line += &format!(" {rss:>9}");
                println!("{line}");
            }
        }
    }
    println!();
    println!("× torch X = torch X's time / this mode's time (above 1: faster than torch X).");
    println!("of CPU = GFLOP/s / the CPU's arithmetic ceiling for that precision, measured in this run (below).");
    if !args.no_gemm_baseline {
        println!("vs GEMM = achieved rate / a plain GEMM on the same products (faer f32, or the bf16 Linear on the same kernel).");
    }
    // The flow head's batching gain, when it ran at more than one size.
    for label in results
        .iter()
        .map(|r| r.label.clone())
        .fold(Vec::<String>::new(), |mut v, l| {
            if !v.contains(&l) {
                v.push(l);
            }
            v
        })
    {
        let flow = |b: usize| {
            results
                .iter()
                .find(|r| r.label == label && r.batch == b)
                .and_then(|r| r.stages[2])
                .map(|t| t / b as f64)
        };
        let smallest = args.batch.iter().copied().min().unwrap_or(1);
        if let Some(base) = flow(smallest) {
            let parts: Vec<String> = args
                .batch
                .iter()
                .filter(|&&b| b != smallest)
                .filter_map(|&b| flow(b).map(|t| format!("batch {b}: {:.3}", t / base)))
                .collect();
            if !parts.is_empty() {
                println!(
                    "{label}: flow per-request cost relative to batch {smallest}: {}",
                    parts.join(", ")
                );
            }
        }
    }
    Ok(())
}
