//! Attention alone, f32 products against split-bf16 and plain bf16 ones, on Foundry-VLA-1.7B's two
//! long shapes.
//!
//! Run: `cargo run --release -p vla-runtime --example attention_bench`
//!
//! The ViT's (8 images of 256 patches, 12 heads of 64, bidirectional) and the LLM's (one prompt
//! of 560 tokens, 16 heads of 128, causal) attention over one layer's fused q/k/v rows, on the
//! process's rayon pool. Prints the best time of several runs for each kind of products and
//! their ratio to f32, measured in the same run. Plain bf16 (what Foundry-VLA's bf16 stages run)
//! uses the best bf16 kernel here; split bf16 (the VAT's) needs AMX and is skipped elsewhere.

use std::time::Instant;

use vla_runtime::layers::attention::{attention, AttentionMask, Products, RowView, Segment};
use vla_runtime::KernelKind;

fn main() {
    let shapes = [
        (
            "vit (8 × 256, 12 × 64)",
            8,
            256,
            12,
            64,
            AttentionMask::Bidirectional,
        ),
        (
            "llm (560, 16 × 128, causal)",
            1,
            560,
            16,
            128,
            AttentionMask::Causal,
        ),
    ];
    let split = Products::for_kernel(Some(KernelKind::Amx));
    let amx = vla_kernels_available();
    let best = vla_runtime::precision::available_kernels()[0];
    println!(
        "rayon threads: {}, best bf16 kernel {best}",
        rayon::current_num_threads()
    );
    for (name, sequences, len, heads, head_dim, mask) in shapes {
        let width = heads * head_dim;
        let rows = sequences * len;
        let qkv: Vec<f32> = (0..rows * 3 * width)
            .map(|i: usize| ((i.wrapping_mul(2_654_435_761) >> 7) % 2001) as f32 / 1000.0 - 1.0)
            .collect();
        let view = |offset| RowView {
            data: &qkv,
            stride: 3 * width,
            offset,
        };
        let segments: Vec<Segment> = (0..sequences)
            .map(|s| Segment {
                q_start: s * len,
                q_len: len,
                k_start: s * len,
                k_len: len,
            })
            .collect();
        let time = |products| {
            let mut best = f64::INFINITY;
            let started = Instant::now();
            while started.elapsed().as_secs_f64() < 1.5 {
                let t = Instant::now();
                let out = attention(
                    view(0),
                    view(width),
                    view(2 * width),
                    &segments,
                    heads,
                    head_dim,
                    mask,
                    products,
                );
                best = best.min(t.elapsed().as_secs_f64());
                std::hint::black_box(out);
            }
            best * 1e3
        };
        let f32_ms = time(Products::F32);
        let bf16_ms = time(Products::bf16_on(Some(best)));
        let split = if amx {
            let split_ms = time(split);
            format!(
                "split bf16 {split_ms:.2} ms ({:.2}× f32)",
                f32_ms / split_ms
            )
        } else {
            "split bf16 not run (no AMX)".to_string()
        };
        println!(
            "{name}: f32 {f32_ms:.2} ms, {split}, plain bf16 {bf16_ms:.2} ms ({:.2}× f32)",
            f32_ms / bf16_ms
        );
    }
}

fn vla_kernels_available() -> bool {
    vla_runtime::precision::available_kernels().contains(&KernelKind::Amx)
}
