//! What a Linear layer's bias costs: started from inside the bf16 kernel, against a pass of its
//! own over the output.
//!
//! Run: `cargo run --release -p vla-kernels --example bias_bench`
//!
//! For each of the Foundry ViT's four biased shapes at its 2048 rows (8 images of 256 patches),
//! on the best kernel and rayon's pool, times three things in turn in the same process: the plain
//! product, the plain product followed by a parallel pass adding the bias to every row (what the
//! runtime did before), and the product of a weight that carries its bias
//! ([`PackedWeight::with_bias`]). Prints the fastest of [`ROUNDS`] rounds of each and their ratios
//! to the plain product.

mod common;

use rayon::prelude::*;
use std::time::Instant;
use vla_kernels::{best_kernel, matmul_bf16, PackedWeight};

/// The ViT's biased Linear shapes (qkv, out_proj, fc1, fc2) as (k = in features, n = out).
const SHAPES: [(usize, usize); 4] = [(768, 2304), (768, 768), (768, 3072), (3072, 768)];
/// Rows of one ViT pass at 8 images.
const ROWS: usize = 2048;
/// Timed rounds; the fastest of each is reported.
const ROUNDS: usize = 15;

fn main() {
    let kind = best_kernel();
    println!(
        "kernel {kind}, rayon threads {}, {ROWS} rows",
        rayon::current_num_threads()
    );
    let mut random = common::uniform_values(0xB1A5);
    for (k, n) in SHAPES {
        let a = random(ROWS * k);
        let w = random(n * k);
        let bias = random(n);
        let plain = PackedWeight::from_f32(&w, n, k, kind).expect("pack");
        let biased = PackedWeight::from_f32(&w, n, k, kind)
            .and_then(|p| p.with_bias(&bias))
            .expect("pack with bias");
        let mut out = vec![0.0f32; ROWS * n];
        let mut best = [f64::INFINITY; 3];
        for _ in 0..ROUNDS {
            let started = Instant::now();
            matmul_bf16(&a, ROWS, &plain, &mut out, false).expect("product");
            best[0] = best[0].min(started.elapsed().as_secs_f64());

            let started = Instant::now();
            matmul_bf16(&a, ROWS, &plain, &mut out, false).expect("product");
            out.par_chunks_exact_mut(n).for_each(|row| {
                for (o, b) in row.iter_mut().zip(&bias) {
                    *o += b;
                }
            });
            best[1] = best[1].min(started.elapsed().as_secs_f64());

            let started = Instant::now();
            matmul_bf16(&a, ROWS, &biased, &mut out, false).expect("product");
            best[2] = best[2].min(started.elapsed().as_secs_f64());
        }
        let [plain_s, pass_s, biased_s] = best;
        println!(
            "{k:>5} → {n:<5} plain {:6.2} ms, + bias pass {:6.2} ms ({:.2}×), bias in the kernel {:6.2} ms ({:.2}×)",
            plain_s * 1e3,
            pass_s * 1e3,
            pass_s / plain_s,
            biased_s * 1e3,
            biased_s / plain_s
        );
        std::hint::black_box(&out);
    }
}
