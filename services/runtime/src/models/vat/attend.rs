//! Bidirectional softmax attention over packed segments, with a softmax that stays fast after
//! faer's SIMD products.
//!
//! Same contract and math as [`crate::layers::attention::attention`] with
//! `AttentionMask::Bidirectional`: for each [`Segment`] and head,
//! `softmax(q·kᵀ / √d) · v` over the segment's keys only, results `[Σ q_len, heads·d]` in
//! segment order, each (segment, head) pair one rayon task, so a sample's rows never depend on
//! what it is packed with.
//!
//! Why a copy: the shared layer exponentiates with `f32::exp`, i.e. glibc's `expf`, and right
//! after a faer product (whose AVX-512 kernels leave the upper vector state dirty) that call
//! was measured 100× slower on this machine (17 ms instead of 0.16 ms per 256×256 score
//! matrix), which made attention 90% of a vat-tiny forward. `libm::expf` is compiled Rust and
//! does not suffer from the transition. The fix belongs in the shared layer; until it lands
//! there, VAT uses this one.

use rayon::prelude::*;

use crate::layers::attention::{RowView, Segment};
use crate::layers::matmul_transposed;

/// Attention of every segment and head; returns `[Σ q_len, heads·head_dim]`.
pub(crate) fn attend(
    q: RowView,
    k: RowView,
    v: RowView,
    segments: &[Segment],
    heads: usize,
    head_dim: usize,
) -> Vec<f32> {
    let width = heads * head_dim;
    let scale = 1.0 / (head_dim as f32).sqrt();
    let tasks: Vec<(usize, usize)> = (0..segments.len())
        .flat_map(|s| (0..heads).map(move |h| (s, h)))
        .collect();
    let results: Vec<Vec<f32>> = tasks
        .par_iter()
        .map(|&(s, h)| one_head(q, k, v, segments[s], h * head_dim, head_dim, scale))
        .collect();
    let mut row_base = Vec::with_capacity(segments.len());
    let mut total = 0;
    for seg in segments {
        row_base.push(total);
        total += seg.q_len;
    }
    let mut out = vec![0.0; total * width];
    for (&(s, h), result) in tasks.iter().zip(&results) {
        for (i, row) in result.chunks_exact(head_dim).enumerate() {
            let at = (row_base[s] + i) * width + h * head_dim;
            out[at..at + head_dim].copy_from_slice(row);
        }
    }
    out
}

fn gather(view: RowView, start: usize, len: usize, col: usize, head_dim: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(len * head_dim);
    for r in start..start + len {
        let at = r * view.stride + view.offset + col;
        out.extend_from_slice(&view.data[at..at + head_dim]);
    }
    out
}

fn one_head(
    q: RowView,
    k: RowView,
    v: RowView,
    seg: Segment,
    col: usize,
    head_dim: usize,
    scale: f32,
) -> Vec<f32> {
    let (lq, lk) = (seg.q_len, seg.k_len);
    let qh = gather(q, seg.q_start, lq, col, head_dim);
    let kh = gather(k, seg.k_start, lk, col, head_dim);
    let mut scores = vec![0.0; lq * lk];
    matmul_transposed(&qh, lq, head_dim, &kh, lk, &mut scores, false);
    for row in scores.chunks_exact_mut(lk.max(1)) {
        softmax(row, scale);
    }
    // P · V as P · (Vᵀ)ᵀ, so the one row-independent product routine serves both.
    let mut vt = vec![0.0; head_dim * lk];
    for j in 0..lk {
        let at = (seg.k_start + j) * v.stride + v.offset + col;
        for (d, &x) in v.data[at..at + head_dim].iter().enumerate() {
            vt[d * lk + j] = x;
        }
    }
    let mut out = vec![0.0; lq * head_dim];
    matmul_transposed(&scores, lq, lk, &vt, head_dim, &mut out, false);
    out
}

/// Softmax of `scale · row`, summed in f64.
fn softmax(row: &mut [f32], scale: f32) {
    for x in row.iter_mut() {
        *x *= scale;
    }
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f64;
    for x in row.iter_mut() {
        *x = libm::expf(*x - max);
        sum += *x as f64;
    }
    let inv = (1.0 / sum) as f32;
    for x in row.iter_mut() {
        *x *= inv;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::attention::{attention, AttentionMask};

    fn data(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 37 + seed * 11) % 41) as f32 - 20.0) / 9.0)
            .collect()
    }

    #[test]
    fn matches_the_shared_layer_on_packed_cross_attention() {
        // Queries from one matrix (5 + 3 rows), keys/values from a fused [k | v] matrix.
        let (heads, hd) = (2, 3);
        let w = heads * hd;
        let q = data(8 * w, 1);
        let kv = data(13 * 2 * w, 2);
        let qv = RowView {
            data: &q,
            stride: w,
            offset: 0,
        };
        let kview = |offset| RowView {
            data: &kv,
            stride: 2 * w,
            offset,
        };
        let segs = [
            Segment {
                q_start: 0,
                q_len: 5,
                k_start: 0,
                k_len: 6,
            },
            Segment {
                q_start: 5,
                q_len: 3,
                k_start: 6,
                k_len: 7,
            },
        ];
        let ours = attend(qv, kview(0), kview(w), &segs, heads, hd);
        let shared = attention(
            qv,
            kview(0),
            kview(w),
            &segs,
            heads,
            hd,
            AttentionMask::Bidirectional,
        );
        for (a, b) in ours.iter().zip(&shared) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }
}
