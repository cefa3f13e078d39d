//! What streaming the weights from memory costs a bf16 product loop, against the same loop with
//! weights that stay in the last-level cache.
//!
//! Run: `cargo run --release -p vla-kernels --example cold_weights [-- --m 120 --threads 1 --stack flow]`
//!
//! Times one Foundry-VLA-1.7B layer's four products at `m` rows — the flow head's (`--stack
//! flow`: `in_proj` 1024→3072, `out_proj` 1024→1024, `w12` 1024→5632, `w3` 2816→1024) or the
//! LLM's (`--stack llm`: qkv 2048→6144, out 2048→2048, `w12` 2048→11264, `w3` 5632→2048) — 24
//! times per round, once over 24 distinct layers (614 MB or 2.5 GB of bf16 weights, as a pass
//! reads them) and once over one layer repeated (26 MB or 103 MB), on the best kernel, in the
//! same process. Prints each loop's time per round, its rate, and the ratio of the two: the
//! share of a pass's product time that is the weight stream. Then the rate the distinct layers'
//! weights streamed at, against a plain read of as many bytes ([`measure_read_bandwidth`]) on as
//! many threads: whether the packed order costs the stream anything.

mod common;

use std::time::Instant;
use vla_kernels::{
    best_kernel, detection_report, matmul_bf16, measure_read_bandwidth, PackedWeight,
    MIN_BANDWIDTH_BYTES,
};

/// One layer's Linear shapes, as (k = in features, n = out features).
type Layer = [(usize, usize); 4];
/// The flow head's.
const FLOW_SHAPES: Layer = [(1024, 3072), (1024, 1024), (1024, 5632), (2816, 1024)];
/// The LLM's.
const LLM_SHAPES: Layer = [(2048, 6144), (2048, 2048), (2048, 11264), (5632, 2048)];
/// Layers of either stack.
const LAYERS: usize = 24;
/// Timed rounds per loop; the fastest is reported.
const ROUNDS: usize = 5;

fn main() {
    let (m, threads, shapes) = match parse_args() {
        Ok(v) => v,
        Err(msg) => {
            eprintln!(
                "cold_weights: {msg}\nusage: cold_weights [--m ROWS] [--threads N] [--stack flow|llm]"
            );
            std::process::exit(2);
        }
    };
    let pool = match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(pool) => pool,
        Err(e) => {
            eprintln!("cold_weights: thread pool: {e}");
            std::process::exit(1);
        }
    };
    println!("{}", detection_report());
    let kind = best_kernel();
    let mut random = common::uniform_values(0x2545_F491_4F6C_DD1D);
    let layers: Vec<Vec<PackedWeight>> = (0..LAYERS)
        .map(|_| {
            shapes
                .iter()
                .map(|&(k, n)| PackedWeight::from_f32(&random(n * k), n, k, kind))
                .collect::<Result<_, _>>()
        })
        .collect::<Result<_, _>>()
        .unwrap_or_else(|e| {
            eprintln!("cold_weights: packing failed: {e}");
            std::process::exit(1);
        });
    let inputs: Vec<Vec<f32>> = shapes.iter().map(|&(k, _)| random(m * k)).collect();
    // Outputs on a cache line, as the runtime's activation buffers are.
    let mut buffers: Vec<Vec<f32>> = shapes.iter().map(|&(_, n)| vec![0.0; m * n + 16]).collect();
    let flops = LAYERS as f64
        * shapes
            .iter()
            .map(|&(k, n)| 2.0 * (m * k * n) as f64)
            .sum::<f64>();
    let weight_mb = layers[0].iter().map(PackedWeight::bytes).sum::<usize>() as f64 / 1e6;

    let mut run = |distinct: usize| -> f64 {
        pool.install(|| {
            (0..=ROUNDS)
                .map(|_| {
                    let start = Instant::now();
                    for layer in 0..LAYERS {
                        for (i, w) in layers[layer % distinct].iter().enumerate() {
                            let out = &mut buffers[i];
                            let skew = out.as_ptr().align_offset(64);
                            let out = &mut out[skew..skew + m * w.n()];
                            if let Err(e) = matmul_bf16(&inputs[i], m, w, out, false) {
                                eprintln!("cold_weights: product failed: {e}");
                                std::process::exit(1);
                            }
                        }
                    }
                    start.elapsed().as_secs_f64()
                })
                // The first round of the one-layer loop brings its weights into the cache.
                .skip(1)
                .fold(f64::INFINITY, f64::min)
        })
    };
    let cold = run(LAYERS);
    let warm = run(1);
    println!("{kind}, m = {m}, {threads} thread(s); one layer's weights {weight_mb:.1} MB");
    for (name, secs, distinct) in [
        ("24 distinct layers", cold, LAYERS),
        ("1 layer x 24", warm, 1),
    ] {
        println!(
            "{name:>20}: {:7.1} ms per round, {:6.0} GFLOP/s ({:.0} MB of weights)",
            secs * 1e3,
            flops / secs / 1e9,
            weight_mb * distinct as f64
        );
    }
    println!(
        "weights from memory: {:.2}x the time of cache-resident ones",
        cold / warm
    );
    // The packed layout reads each 256-deep slice of W as four strips a row of W apart; this
    // says whether that order streams slower than a plain read of as many bytes, this run.
    let stream_bytes = weight_mb * 1e6 * LAYERS as f64;
    let plain = (stream_bytes as usize).max(MIN_BANDWIDTH_BYTES);
    match measure_read_bandwidth(plain, threads) {
        Ok(b) => println!(
            "weight stream of the distinct layers: {:.1} GB/s; a plain read of {:.0} MB on {threads} \
             thread(s): {:.1} GB/s ({:.2}x)",
            stream_bytes / cold / 1e9,
            b.bytes as f64 / 1e6,
            b.gb_per_s,
            stream_bytes / cold / 1e9 / b.gb_per_s
        ),
        Err(e) => println!("no plain read to compare with: {e}"),
    }
}

fn parse_args() -> Result<(usize, usize, Layer), String> {
    let (mut m, mut threads, mut shapes) = (120, rayon::current_num_threads(), FLOW_SHAPES);
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let value = args.next().ok_or_else(|| format!("{flag} needs a value"))?;
        if flag == "--stack" {
            shapes = match value.as_str() {
                "flow" => FLOW_SHAPES,
                "llm" => LLM_SHAPES,
                other => return Err(format!("--stack takes flow or llm, got {other:?}")),
            };
            continue;
        }
        let number = value
            .parse::<usize>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| format!("{flag} takes a positive number, got {value:?}"))?;
        match flag.as_str() {
            "--m" => m = number,
            "--threads" => threads = number,
            other => return Err(format!("unknown flag {other}")),
        }
    }
    Ok((m, threads, shapes))
}
