//! Throughput of every available bf16 kernel and of the packed f32 kernel against faer's f32 GEMM on
//! Foundry-VLA-1.7B's Linear shapes.
//!
//! Run: `cargo run --release -p vla-kernels --example gemm_bench [-- --m 1,16,64 --kn 2048x6144,768x2304]`
//!
//! For each weight shape `k×n` and row count `m`, times `matmul_bf16` with each kernel, `matmul_f32`
//! (where AVX-512F is present) and
//! `faer::linalg::matmul::matmul` on the same f32 data (W viewed transposed, as `nn.Linear` computes
//! `a · Wᵀ`), in the same process and thread pool, and prints GFLOP/s (2·m·n·k per product), the ratio
//! to faer and the share of the CPU: the rate over the kernel's instruction alone on register operands
//! ([`measure_ceiling`]), measured again right after each entry, so that kernel variants compare across runs
//! on a host whose clock moves. Each entry is the best of several runs within a ~0.4 s budget. Combinations estimated to
//! need more than [`MAX_SECONDS_PER_RUN`] per product are skipped and say so.

mod common;

use std::time::Instant;
use vla_kernels::{
    available_kernels, detection_report, f32_kernel_available, matmul_bf16, matmul_f32,
    measure_ceiling, KernelKind, PackedF32, PackedWeight, Unit,
};

/// The model's Linear shapes, as (k = in features, n = out features).
const SHAPES: [(usize, usize); 6] = [
    (2048, 6144),
    (2048, 11264),
    (5632, 2048),
    (768, 2304),
    (1024, 3072),
    (8192, 1024),
];
/// Row counts: decode, flow-head batches, prefill, vision tokens and a large prefill batch.
const ROWS: [usize; 6] = [1, 16, 64, 256, 560, 4096];
/// Longest single product the benchmark is willing to wait for.
const MAX_SECONDS_PER_RUN: f64 = 3.0;
/// Time budget for the repetitions of one entry.
const BUDGET_SECONDS: f64 = 0.4;

fn main() {
    let (rows, shapes) = match parse_args() {
        Ok(v) => v,
        Err(msg) => {
            eprintln!("gemm_bench: {msg}\nusage: gemm_bench [--m 1,16,...] [--kn 2048x6144,...]");
            std::process::exit(2);
        }
    };
    println!("{}", detection_report());
    println!("rayon threads: {}", rayon::current_num_threads());
    let kinds = available_kernels();
    let mut random = common::uniform_values(0x1234_5678_9ABC_DEF0);

    let packed_f32 = f32_kernel_available();
    print!("{:>12} {:>5} {:>10}", "k x n", "m", "faer f32");
    if packed_f32 {
        print!(" {:>22}", "f32 packed");
    }
    for kind in &kinds {
        print!(" {:>22}", kind.as_str());
    }
    println!(
        "\n{:>12} {:>5} {:>10}   GFLOP/s (× faer, share of the CPU's ceiling for that kernel)",
        "", "", "GFLOP/s"
    );
    let threads = rayon::current_num_threads();
    // The portable kernel has no bf16 instruction, hence no ceiling: its entries print no share.
    let entry = |rate: f64, faer: Option<f64>, unit: Unit| {
        let mut notes = Vec::new();
        if let Some(f) = faer {
            notes.push(format!("{:.2}x", rate / f));
        }
        if let Ok(c) = measure_ceiling(unit, threads) {
            notes.push(format!("{:.0}%", 100.0 * rate / 1e9 / c.gflops));
        }
        format!("{:.1} ({})", rate / 1e9, notes.join(", "))
    };

    // Rough throughputs used only to decide what to skip.
    let estimate = |kind: Option<KernelKind>| match kind {
        None => 100e9,
        Some(KernelKind::Amx) => 500e9,
        Some(KernelKind::Avx512Bf16) => 150e9,
        Some(KernelKind::Portable) => 15e9,
    };
    for &(k, n) in &shapes {
        let w = random(n * k);
        let packed: Vec<PackedWeight> = match kinds
            .iter()
            .map(|&kind| PackedWeight::from_f32(&w, n, k, kind))
            .collect()
        {
            Ok(p) => p,
            Err(e) => {
                eprintln!("gemm_bench: packing {k}x{n} failed: {e}");
                std::process::exit(1);
            }
        };
        let f32_packed = packed_f32.then(|| PackedF32::new(&w, n, k).expect("pack f32"));
        for &m in &rows {
            let flops = 2.0 * m as f64 * n as f64 * k as f64;
            let a = random(m * k);
            // The output on a cache line, as the runtime's activation buffers are (the AMX
            // kernel then stores its finished tiles straight into it).
            let mut out_buf = vec![0.0f32; m * n + 16];
            let skew = out_buf.as_ptr().align_offset(64);
            let out = &mut out_buf[skew..skew + m * n];
            let faer_rate = if flops / estimate(None) > MAX_SECONDS_PER_RUN {
                None
            } else {
                let lhs = faer::MatRef::from_row_major_slice(&a, m, k);
                let rhs = faer::MatRef::from_row_major_slice(&w, n, k).transpose();
                Some(
                    flops
                        / time(|| {
                            let dst = faer::MatMut::from_row_major_slice_mut(out, m, n);
                            faer::linalg::matmul::matmul(
                                dst,
                                faer::Accum::Replace,
                                lhs,
                                rhs,
                                1.0,
                                faer::Par::rayon(0),
                            );
                        }),
                )
            };
            print!(
                "{:>12} {:>5} {:>10}",
                format!("{k}x{n}"),
                m,
                faer_rate.map_or("skipped".into(), |r| format!("{:.1}", r / 1e9))
            );
            if let Some(p) = &f32_packed {
                if flops / estimate(None) > MAX_SECONDS_PER_RUN {
                    print!(" {:>22}", "skipped");
                } else {
                    let rate = flops
                        / time(|| {
                            matmul_f32(&a, m, p, out, false).expect("f32 kernel");
                        });
                    print!(" {:>22}", entry(rate, faer_rate, Unit::F32Fma));
                }
            }
            for (kind, p) in kinds.iter().zip(&packed) {
                if flops / estimate(Some(*kind)) > MAX_SECONDS_PER_RUN {
                    print!(" {:>22}", "skipped");
                    continue;
                }
                let mut failed = None;
                let secs = time(|| {
                    if let Err(e) = matmul_bf16(&a, m, p, out, false) {
                        failed = Some(e);
                    }
                });
                if let Some(e) = failed {
                    eprintln!("gemm_bench: {kind} failed: {e}");
                    std::process::exit(1);
                }
                let rate = flops / secs;
                print!(" {:>22}", entry(rate, faer_rate, Unit::Bf16(*kind)));
            }
            println!();
        }
    }
}

/// Best wall time of `f` over repetitions within the budget (one warm-up run first unless slow).
fn time(mut f: impl FnMut()) -> f64 {
    let start = Instant::now();
    f();
    let first = start.elapsed().as_secs_f64();
    if first > BUDGET_SECONDS {
        return first;
    }
    let mut best = f64::INFINITY;
    let begin = Instant::now();
    let mut reps = 0;
    while reps < 3 || (begin.elapsed().as_secs_f64() < BUDGET_SECONDS && reps < 200) {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
        reps += 1;
    }
    best
}

type Args = (Vec<usize>, Vec<(usize, usize)>);

fn parse_args() -> Result<Args, String> {
    let mut rows = ROWS.to_vec();
    let mut shapes = SHAPES.to_vec();
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let value = args.next().ok_or_else(|| format!("{flag} needs a value"))?;
        match flag.as_str() {
            "--m" => {
                rows = value
                    .split(',')
                    .map(|s| s.trim().parse().map_err(|_| format!("bad row count {s:?}")))
                    .collect::<Result<_, _>>()?;
            }
            "--kn" => {
                shapes = value
                    .split(',')
                    .map(|s| {
                        let (k, n) = s
                            .split_once('x')
                            .ok_or_else(|| format!("shape {s:?} is not KxN"))?;
                        Ok((
                            k.trim().parse().map_err(|_| format!("bad k in {s:?}"))?,
                            n.trim().parse().map_err(|_| format!("bad n in {s:?}"))?,
                        ))
                    })
                    .collect::<Result<_, String>>()?;
            }
            other => return Err(format!("unknown flag {other}")),
        }
    }
    if rows.contains(&0) || shapes.iter().any(|&(k, n)| k == 0 || n == 0) {
        return Err("dimensions must be at least 1".into());
    }
    Ok((rows, shapes))
}
