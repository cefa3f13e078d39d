//! The VAT benchmark (issue 7): one forward per request batch of a VAT folder, with FiLM
//! unfolded (the per-block MLP runs on each request's task embedding) and folded (a `(γ, β)`
//! table per task and block, built at load), in each precision, at each batch size.
//!
//! Per row: per-request time, GFLOP/s over the analytic FLOP count of that mode (the unfolded
//! mode is credited its FiLM products), and the rate of a plain faer f32 GEMM on exactly the
//! products of that mode timed in the same run (plus the bf16 Linear on the same kernel for
//! bf16). Peak resident memory is that of each precision's load and runs.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use vla_runtime::models::vat::{LoadOptions, VatConfig, VatInput, VatModel};
use vla_runtime::noise::gaussian_noise;
use vla_runtime::{Precision, Work};

use super::{
    best_of, check_weights, compute_label, mib, peak_rss_bytes, reset_peak_rss, rss_bytes, threads,
    Args, Ceilings, GemmBaseline,
};

struct Row {
    label: String,
    precision: Precision,
    batch: usize,
    film: &'static str,
    secs: f64,
    work: Work,
}

/// Loads the folder once per precision and times every (FiLM mode, batch) pair.
pub(crate) fn run(args: &Args) -> Result<ExitCode> {
    check_weights(&args.model)?;
    let mut modes: Vec<&'static str> = Vec::new();
    for m in &args.film {
        modes.push(match m.as_str() {
            "unfolded" => "unfolded",
            "folded" => "folded",
            other => bail!("--film takes `unfolded` and/or `folded`, got `{other}`"),
        });
    }
    // Unfolded first: folding is one-way, done on the loaded model between the two.
    modes.sort_by_key(|m| *m == "folded");
    modes.dedup();
    let cfg = VatConfig::from_dir(&args.model)?;
    println!(
        "vla-mesh bench (VAT): {} blocks run of {}, width {}, {} heads, MLP {}, {} cameras of {}² ({} patches each), {} action tokens, {} threads, best of {}",
        cfg.depth_run,
        cfg.depth_built,
        cfg.dim,
        cfg.heads,
        cfg.mlp_hidden,
        cfg.cameras,
        cfg.img_size,
        cfg.patches(),
        cfg.action_tokens(),
        threads(),
        args.repeats.max(1)
    );
    let film_params = cfg.depth_run * (cfg.dim * cfg.film_hidden + cfg.film_hidden * 2 * cfg.dim);
    println!(
        "FiLM MLPs: {:.1} M weights over the blocks run ({:.1} MFLOP per request); folding trades them for a {}×{} table per block",
        film_params as f64 / 1e6,
        2.0 * film_params as f64 / 1e6,
        cfg.num_tasks,
        2 * cfg.dim
    );
    let side = cfg.img_size;
    let per_sample = cfg.cameras * 3 * side * side;
    let max_batch = args.batch.iter().copied().max().unwrap_or(1);
    let pixels: Vec<Vec<f32>> = (0..max_batch)
        .map(|i| gaussian_noise(i as u64, per_sample))
        .collect();

    let mut rows = Vec::new();
    let mut rss = Vec::new();
    let mut ceilings = Ceilings::default();
    for &precision in &args.precision {
        // The previous precision's model is dropped: hand its memory back before measuring.
        vla_runtime::alloc::release_free_memory();
        let reset = reset_peak_rss();
        let before = rss_bytes();
        let start = Instant::now();
        let mut model =
            VatModel::load_with_precision(&args.model, LoadOptions { fold_film: false }, precision)
                .with_context(|| format!("loading {} in {precision}", args.model.display()))?;
        let load = start.elapsed().as_secs_f64();
        let label = compute_label(model.precision(), model.kernel());
        println!("{label}: loaded in {load:.1} s");
        if model.kernel().is_some() {
            println!("kernels: {}", vla_runtime::kernel_report());
        }
        for &film in &modes {
            if film == "folded" {
                let t = Instant::now();
                model.fold_film();
                println!("{label}: FiLM folded in {:.2} s", t.elapsed().as_secs_f64());
            }
            for &b in &args.batch {
                let batch: Vec<VatInput> = (0..b)
                    .map(|i| VatInput {
                        pixels: &pixels[i],
                        cameras: cfg.cameras,
                        height: side,
                        width: side,
                        task_id: (i % cfg.num_tasks) as u32,
                    })
                    .collect();
                let mut failed = None;
                ceilings.measure(precision);
                let t = best_of(args.repeats, || {
                    if let Err(e) = model.forward(&batch, None) {
                        failed = Some(e);
                    }
                });
                if let Some(e) = failed {
                    return Err(e).context("VAT forward");
                }
                let secs = t.as_secs_f64();
                println!(
                    "{label}: FiLM {film}, batch {b}: {:.1} ms ({:.1} ms per request)",
                    secs * 1e3,
                    secs * 1e3 / b as f64
                );
                rows.push(Row {
                    label: label.clone(),
                    precision,
                    batch: b,
                    film,
                    secs,
                    work: cfg.work(b, film == "unfolded"),
                });
            }
        }
        rss.push((label, precision, reset, before, peak_rss_bytes()));
        drop(model);
    }

    let mut baseline = GemmBaseline::new(args.repeats);
    let kernel = vla_runtime::bf16_kernel().ok();
    println!();
    println!(
        "{:<16} {:>5} {:>9} {:>11} {:>12} {:>8} {:>9} {:>7} {:>11} {:>8} {:>11} {:>8}",
        "compute",
        "batch",
        "FiLM",
        "time ms",
        "ms/request",
        "GFLOP",
        "GFLOP/s",
        "of CPU",
        "faer GF/s",
        "ratio",
        "bf16 GF/s",
        "ratio"
    );
    for row in &rows {
        let rate = row.work.flops() / row.secs / 1e9;
        let (faer, bf16) = if args.no_gemm_baseline {
            (None, None)
        } else {
            let faer = baseline.rate(&row.work, None)?;
            let bf16 = match (row.label.starts_with("bf16"), kernel) {
                (true, Some(kind)) => Some(baseline.rate(&row.work, Some(kind))?),
                _ => None,
            };
            (Some(faer), bf16)
        };
        let cell = |r: Option<f64>| r.map_or("-".to_owned(), |r| format!("{r:.1}"));
        let ratio = |r: Option<f64>| r.map_or("-".to_owned(), |r| format!("{:.2}", rate / r));
        println!(
            "{:<16} {:>5} {:>9} {:>11.1} {:>12.1} {:>8.1} {:>9.1} {:>7} {:>11} {:>8} {:>11} {:>8}",
            row.label,
            row.batch,
            row.film,
            row.secs * 1e3,
            row.secs * 1e3 / row.batch as f64,
            row.work.flops() / 1e9,
            rate,
            ceilings.share(row.precision, rate),
            cell(faer),
            ratio(faer),
            cell(bf16),
            ratio(bf16)
        );
    }
    println!(
        "of CPU = GFLOP/s / the CPU's arithmetic ceiling for that precision, measured in this run:"
    );
    ceilings.print();
    println!();
    let unfolded_vs_folded = |label: &str, b: usize| {
        let find = |film: &str| {
            rows.iter()
                .find(|r| r.label == label && r.batch == b && r.film == film)
                .map(|r| r.secs)
        };
        find("unfolded").zip(find("folded"))
    };
    for (label, ..) in &rss {
        for &b in &args.batch {
            if let Some((u, f)) = unfolded_vs_folded(label, b) {
                println!(
                    "{label}, batch {b}: folding FiLM is {:.3}× (unfolded time / folded time)",
                    u / f
                );
            }
        }
    }
    let label_of = |p: Precision| rss.iter().find(|r| r.1 == p).map(|r| r.0.clone());
    if let (Some(f32_label), Some(bf16_label)) =
        (label_of(Precision::F32), label_of(Precision::Bf16))
    {
        for &b in &args.batch {
            let find = |label: &str| {
                rows.iter()
                    .filter(|r| r.label == label && r.batch == b)
                    .map(|r| r.secs)
                    .reduce(f64::min)
            };
            if let (Some(a), Some(c)) = (find(&f32_label), find(&bf16_label)) {
                println!(
                    "batch {b}: {bf16_label} is {:.2}× faster than {f32_label} (fastest FiLM mode of each)",
                    a / c
                );
            }
        }
    }
    for (label, _, reset, before, peak) in &rss {
        if let (Some(before), Some(peak)) = (before, peak) {
            let note = if *reset {
                ""
            } else {
                " (peak mark could not be reset: includes earlier precisions)"
            };
            println!(
                "{label}: peak resident memory {:.0} MiB (process at {:.0} MiB before loading){note}",
                mib(*peak),
                mib(*before)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
