//! Elementwise math of both precisions, vectorised: exp, tanh-GELU (the Foundry ViT), erf-GELU
//! (VAT), SiLU/SwiGLU, the attention softmax and LayerNorm's row statistics.
//!
//! - GELU, tanh form: `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`; exact form:
//!   `0.5·x·(1 + erf(x/√2))`.
//! - SwiGLU: `silu(gate) ⊙ value`, where the gate is the **first** half of the fused `w12` output
//!   (vla_foundry's chunk order).
//!
//! Accuracy: exp and tanh to ~1 ulp; erf by Abramowitz & Stegun 7.1.26, |error| ≤ 1.5e-7 plus
//! f32 rounding; below 1e-6 absolute on every activation (the tests check against f64). That is
//! the accuracy of the SIMD routines torch's own CPU kernels use, two orders of magnitude inside
//! the golden fixtures' f32 tolerance and four below the bf16 rounding (2⁻⁸ relative) of the
//! products these values feed. They replaced `libm`'s scalar calls, which were a third of an f32
//! vision pass (`expm1f`/`tanhf`/`expf` in the profile) and most of a bf16 one.
//!
//! Every function is branch-free per element, so LLVM vectorises the loops; each loop is compiled
//! three times, for AVX-512, for AVX2 with FMA and for the baseline target, and the best copy
//! the CPU can run is chosen at run time. All copies perform the same IEEE operations in the same
//! order, so they give identical results: the exponential's fused multiply-adds are `mul_add`,
//! one rounding each in every copy (an FMA instruction where the target has one, the C
//! library's `fmaf` in the baseline copy on x86, which only CPUs without AVX2 and FMA run).
//! [`ShortRows`], an attention row written with AVX-512 intrinsics, exists only on machines
//! that have them.

use rayon::prelude::*;

/// Elementwise work is split over the rayon pool in chunks of this many values.
const CHUNK: usize = 1 << 14;

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// 1.5 · 2²³: adding it rounds a float of magnitude below 2²² to an integer, kept in the low
/// mantissa bits.
const ROUND_MAGIC: f32 = 12_582_912.0;
/// ln 2 split into a part exact in few bits and the rest (Cody & Waite), so `x − n·ln 2` loses
/// nothing for the |n| ≤ 127 used here.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `e^x`, ~1 ulp for results in the normal range; inputs are clamped to [−87, 88] (results
/// below 2⁻¹²⁶ become that, which is what every caller here multiplies or adds to 1 anyway).
/// NaN propagates.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let t = x.mul_add(LOG2E, ROUND_MAGIC);
    let n = t - ROUND_MAGIC;
    let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, x));
    // Taylor series to r⁶ on |r| ≤ ln2/2 (truncation below 1.2e-7 relative), by Horner's rule in
    // fused multiply-adds: a third fewer operations than separate products and sums, and the
    // softmax, GELU and SiLU all spend most of their time here.
    let mut p = 1.0f32 / 720.0;
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = p.mul_add(r, c);
    }
    // n + 127 in the exponent field; t's low mantissa bits hold n (t = 1.5·2²³ + n).
    let biased = (t.to_bits() as i32).wrapping_sub(0x4B40_0000) + 127;
    p * f32::from_bits((biased << 23) as u32)
}

/// `tanh(x)` as `(e^{2x} − 1)/(e^{2x} + 1)` on x clamped to ±9 (where tanh rounds to ±1).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let e = exp(2.0 * x.clamp(-9.0, 9.0));
    (e - 1.0) / (e + 1.0)
}

/// `erf(x)`, Abramowitz & Stegun 7.1.26.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let ax = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * ax);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
    (1.0 - poly * exp(-ax * ax)).copysign(x)
}

/// `x · σ(x)`.
#[inline(always)]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + exp(-x))
}

/// GELU, tanh form.
#[inline(always)]
fn gelu_tanh1(u: f32) -> f32 {
    const SQRT_2_OVER_PI: f32 = 0.797_884_6;
    0.5 * u * (1.0 + tanh(SQRT_2_OVER_PI * (u + 0.044715 * u * u * u)))
}

/// GELU, erf form.
#[inline(always)]
fn gelu_erf1(u: f32) -> f32 {
    0.5 * u * (1.0 + erf(u * std::f32::consts::FRAC_1_SQRT_2))
}

/// Compiles `$body` (a function of slices, generic code inlined into it) for AVX-512, for AVX2
/// with FMA and for the baseline, and runs the best copy the CPU has. An `unsafe fn` keeps its
/// callers' contract (for bodies that write through raw pointers).
macro_rules! multiversion {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn inner($($arg: $ty),*) $(-> $ret)? $body
            // SAFETY: `inner` is safe; the copies only add target features that `best_copy!`
            // checks before it calls them.
            unsafe { best_copy!(inner, $($arg: $ty),* $(=> $ret)?) }
        }
    };
    ($(#[$doc:meta])* unsafe fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        pub unsafe fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            unsafe fn inner($($arg: $ty),*) $(-> $ret)? $body
            // SAFETY: the caller's contract, forwarded; the copies as above.
            unsafe { best_copy!(inner, $($arg: $ty),* $(=> $ret)?) }
        }
    };
}

/// The dispatch of [`multiversion!`]: `inner` compiled into each copy, the best one the CPU
/// runs called with the arguments.
macro_rules! best_copy {
    ($inner:ident, $($arg:ident: $ty:ty),* $(=> $ret:ty)?) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
            unsafe fn wide($($arg: $ty),*) $(-> $ret)? {
                // SAFETY: forwarded from the copy's caller.
                #[allow(unused_unsafe)]
                unsafe { $inner($($arg),*) }
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn fused($($arg: $ty),*) $(-> $ret)? {
                // SAFETY: as for `wide`.
                #[allow(unused_unsafe)]
                unsafe { $inner($($arg),*) }
            }
            let fma = std::arch::is_x86_feature_detected!("fma");
            if fma
                && std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("avx512dq")
            {
                // The CPU has every feature `wide` is compiled for (checked above).
                return wide($($arg),*);
            }
            if fma && std::arch::is_x86_feature_detected!("avx2") {
                // As above, for `fused`.
                return fused($($arg),*);
            }
        }
        #[allow(unused_unsafe)]
        unsafe { $inner($($arg),*) }
    }};
}

multiversion! {
    /// GELU (tanh form) in place, one chunk.
    fn gelu_tanh_chunk(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = gelu_tanh1(*v);
        }
    }
}

multiversion! {
    /// GELU (erf form) in place, one chunk.
    fn gelu_erf_chunk(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = gelu_erf1(*v);
        }
    }
}

multiversion! {
    /// `row += other`, elementwise (a Linear layer's bias on one output row, or a product
    /// onto the residual stream).
    fn add_row(row: &mut [f32], other: &[f32]) {
        for (y, x) in row.iter_mut().zip(other) {
            *y += x;
        }
    }
}

multiversion! {
    /// `out`'s rows (its length in whole rows of `width`) ← `factor ·` rows of `x` that start
    /// `x_stride` values apart, from `x[0]` on (a block of attention's queries, scaled, read
    /// from the fused q/k/v rows). One call per block, not per row: per row, the dispatch cost
    /// more than the 64 or 128 multiplies.
    fn scaled_rows_into(out: &mut [f32], width: usize, x: &[f32], x_stride: usize, factor: f32) {
        for (r, o) in out.chunks_exact_mut(width).enumerate() {
            for (o, &v) in o.iter_mut().zip(&x[r * x_stride..r * x_stride + width]) {
                *o = v * factor;
            }
        }
    }
}

multiversion! {
    /// Row `r` of `block` (rows of `width`) times `1 / sums[r]`, where that sum is positive
    /// (a row with no weights is zero and stays so), written to the `width` floats from
    /// `out + r·out_stride` on: attention's outputs normalised by their softmax sums and stored
    /// into their head's columns, one call per block.
    ///
    /// # Safety
    /// For every row `r` of `block`, `out + r·out_stride` must be valid for writes of `width`
    /// floats that no other thread reads or writes during the call.
    unsafe fn rows_divided_into(
        out: *mut f32,
        out_stride: usize,
        block: &[f32],
        width: usize,
        sums: &[f32]
    ) {
        for (r, (row, &sum)) in block.chunks_exact(width).zip(sums).enumerate() {
            let inv = if sum > 0.0 { 1.0 / sum } else { 1.0 };
            // SAFETY: the caller's contract.
            let out = unsafe { std::slice::from_raw_parts_mut(out.add(r * out_stride), width) };
            for (o, &x) in out.iter_mut().zip(row) {
                *o = x * inv;
            }
        }
    }
}

multiversion! {
    /// `residual += product + bias`, elementwise (a Linear layer's output added to the
    /// residual stream, its bias first).
    fn add_biased_row(residual: &mut [f32], product: &[f32], bias: &[f32]) {
        for ((r, p), b) in residual.iter_mut().zip(product).zip(bias) {
            *r += *p + b;
        }
    }
}

multiversion! {
    /// The rotary embedding of one head vector split in halves: each pair `(lo[i], hi[i])`
    /// turned by the angle whose cosine and sine are `cos[i]`, `sin[i]`.
    fn rotate_halves(lo: &mut [f32], hi: &mut [f32], cos: &[f32], sin: &[f32]) {
        for (((a, b), &c), &s) in lo.iter_mut().zip(hi).zip(cos).zip(sin) {
            let (x0, x1) = (*a, *b);
            *a = x0 * c - x1 * s;
            *b = x1 * c + x0 * s;
        }
    }
}

multiversion! {
    /// `out = silu(gate) ⊙ value` for one row.
    fn swiglu_row(out: &mut [f32], gate: &[f32], value: &[f32]) {
        for ((o, &g), &v) in out.iter_mut().zip(gate).zip(value) {
            *o = silu(g) * v;
        }
    }
}

multiversion! {
    /// Softmax of `scale · row` in place (every value visible).
    fn softmax_row(row: &mut [f32], scale: f32) {
        const L: usize = 16;
        let mut lanes = [f32::NEG_INFINITY; L];
        let mut chunks = row.chunks_exact_mut(L);
        for c in &mut chunks {
            for (m, x) in lanes.iter_mut().zip(c.iter_mut()) {
                *x *= scale;
                *m = larger(*m, *x);
            }
        }
        let mut max = lanes_max(lanes);
        for x in chunks.into_remainder() {
            *x *= scale;
            max = larger(max, *x);
        }
        let inv = 1.0 / exp_shifted_sum(row, max);
        for x in row.iter_mut() {
            *x *= inv;
        }
    }
}

multiversion! {
    /// `row[j] = e^(row[j] − max(row))` in place; returns the sum, by which the caller divides
    /// whatever the weights produce (a softmax whose normalisation is left to fewer values).
    fn exp_shifted_row(row: &mut [f32]) -> f32 {
        const L: usize = 16;
        let mut lanes = [f32::NEG_INFINITY; L];
        let mut chunks = row.chunks_exact(L);
        for c in &mut chunks {
            for (m, &x) in lanes.iter_mut().zip(c) {
                *m = larger(*m, x);
            }
        }
        let mut max = lanes_max(lanes);
        for &x in chunks.remainder() {
            max = larger(max, x);
        }
        exp_shifted_sum(row, max)
    }
}

/// `row[j] = e^(row[j] − max)` in place, returning the sum: 16 partial sums over the whole
/// chunks, then the tail. Inlined into both softmax forms, so each is compiled for its caller's
/// target.
#[inline(always)]
fn exp_shifted_sum(row: &mut [f32], max: f32) -> f32 {
    const L: usize = 16;
    let mut sums = [0.0f32; L];
    let mut chunks = row.chunks_exact_mut(L);
    for c in &mut chunks {
        for (s, x) in sums.iter_mut().zip(c.iter_mut()) {
            *x = exp(*x - max);
            *s += *x;
        }
    }
    let mut sum: f32 = sums.iter().sum();
    // The tail's exponentials in one padded vector, summed in order as before. The LLM's
    // causal rows have every length: one at a time, the tail took ~30% of the instructions of
    // an average row's exponentials (7.5 scalar ones beside 17.5 vectors).
    let tail = chunks.into_remainder();
    if !tail.is_empty() {
        let mut padded = [0.0f32; L];
        padded[..tail.len()].copy_from_slice(tail);
        for x in padded.iter_mut() {
            *x = exp(*x - max);
        }
        tail.copy_from_slice(&padded[..tail.len()]);
        for &x in tail.iter() {
            sum += x;
        }
    }
    sum
}

/// `max(m, x)` as one `VMAXPS`: `x` when it is larger, so a NaN `x` is skipped as
/// [`f32::max`] skips it (the running maximum `m` itself is never NaN: it starts at −∞ and
/// only takes larger values). `f32::max` also has to handle a NaN `m`, which cost a compare
/// and a blend per vector and a chain of them per row.
#[inline(always)]
fn larger(m: f32, x: f32) -> f32 {
    if x > m {
        x
    } else {
        m
    }
}

/// The largest of 16 running maxima, by halving (a maximum is the same in any order).
#[inline(always)]
fn lanes_max(lanes: [f32; 16]) -> f32 {
    let halves: [f32; 8] = std::array::from_fn(|i| larger(lanes[i], lanes[i + 8]));
    let quarters: [f32; 4] = std::array::from_fn(|i| larger(halves[i], halves[i + 4]));
    larger(
        larger(quarters[0], quarters[2]),
        larger(quarters[1], quarters[3]),
    )
}

multiversion! {
    /// LayerNorm of one row in f32: mean, then the biased variance of `x − mean` (two passes,
    /// 16 partial sums each), then `(x − mean) · rsqrt(var + eps) · weight + bias`.
    fn layer_norm_row(out: &mut [f32], row: &[f32], weight: &[f32], bias: &[f32], eps: f32) {
        const L: usize = 16;
        let n = row.len() as f32;
        let chunks = row.chunks_exact(L);
        let tail = chunks.remainder();
        let mut sums = [0.0f32; L];
        for c in chunks.clone() {
            for (s, &v) in sums.iter_mut().zip(c) {
                *s += v;
            }
        }
        let mean = (sums.iter().sum::<f32>() + tail.iter().sum::<f32>()) / n;
        let mut squares = [0.0f32; L];
        for c in chunks {
            for (s, &v) in squares.iter_mut().zip(c) {
                *s += (v - mean) * (v - mean);
            }
        }
        let tail_squares: f32 = tail.iter().map(|&v| (v - mean) * (v - mean)).sum();
        let var = (squares.iter().sum::<f32>() + tail_squares) / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (((y, &v), &w), &b) in out.iter_mut().zip(row).zip(weight).zip(bias) {
            *y = (v - mean) * inv * w + b;
        }
    }
}

/// Dot product over 16 lanes (one ZMM of partial sums), then the tail.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 16;
    let mut lanes = [0.0f32; L];
    let (ac, bc) = (a.chunks_exact(L), b.chunks_exact(L));
    let tail: f32 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (ca, cb) in ac.zip(bc) {
        for ((s, x), y) in lanes.iter_mut().zip(ca).zip(cb) {
            *s += x * y;
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// The keys and values one query row attends to: row `j` of each starts at `j · stride` of
/// `k` / `v`, and the first `visible` rows are seen.
#[derive(Clone, Copy, Debug)]
pub struct KeyRows<'a> {
    /// Keys, from the head's first column of the first row.
    pub k: &'a [f32],
    /// Values, laid out like `k`.
    pub v: &'a [f32],
    /// Values between consecutive rows.
    pub stride: usize,
    /// Rows the query sees.
    pub visible: usize,
}

multiversion! {
    /// One query row of attention over a few keys, with nothing materialised but the scores:
    /// `out = softmax(scale · q · Kᵀ) · V` over the visible rows of `keys` (each `out.len()`
    /// wide). `scores` holds at least `keys.visible` values. With no visible key the row is
    /// zero, as the masked softmax gives.
    fn attend_row(out: &mut [f32], q: &[f32], keys: KeyRows<'_>, scale: f32, scores: &mut [f32]) {
        let (d, stride, visible) = (out.len(), keys.stride, keys.visible);
        let (k, v) = (keys.k, keys.v);
        let scores = &mut scores[..visible];
        for (j, s) in scores.iter_mut().enumerate() {
            *s = dot(q, &k[j * stride..j * stride + d]);
        }
        out.fill(0.0);
        if visible == 0 {
            return;
        }
        softmax_row(scores, scale);
        for (j, &p) in scores.iter().enumerate() {
            for (o, &x) in out.iter_mut().zip(&v[j * stride..j * stride + d]) {
                *o += p * x;
            }
        }
    }
}

/// Most keys [`ShortRows::attend`] takes: one 16-lane register of scores.
pub const SHORT_KEYS: usize = 16;

/// One head's keys of a short sequence held transposed, and its values: `kt[c · SHORT_KEYS + j]`
/// is key `j`'s column `c` (key slots past the sequence are zero), value row `j` starts at
/// `j · stride` of `v`, and the first `visible` keys are seen.
#[derive(Clone, Copy, Debug)]
pub struct ShortKeys<'a> {
    /// `[head width, SHORT_KEYS]`.
    pub kt: &'a [f32],
    /// Values, from the head's first column of the first row.
    pub v: &'a [f32],
    /// Values between consecutive value rows.
    pub stride: usize,
    /// Keys the query sees.
    pub visible: usize,
}

/// Attention rows over at most [`SHORT_KEYS`] keys (the flow head's 15 tokens) in AVX-512
/// registers; a value of this type exists only where the CPU has AVX-512F.
///
/// With the keys transposed, a query's scores for all keys build up in one register, lane `j`
/// for key `j`, so there is no horizontal sum per key, and the softmax runs on that register in
/// one go. Written with intrinsics (and fused multiply-adds) because LLVM kept the portable
/// form's accumulators in memory: that form took 5.2% of the batch-16 flow head, this one 3.5%,
/// the per-key dot products of [`attend_row`] 7.3%. Machines without AVX-512 run `attend_row`.
#[derive(Clone, Copy, Debug)]
pub struct ShortRows(());

impl ShortRows {
    /// `Some` where the CPU has AVX-512F.
    pub fn detect() -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Some(ShortRows(()));
        }
        None
    }

    /// `out = softmax(scale · q · Kᵀ) · V` over the visible keys, as [`attend_row`]; `out.len()`
    /// (the head width) must be a multiple of 16 and `keys.kt` hold `out.len() · SHORT_KEYS`
    /// values. With no visible key the row is zero.
    ///
    /// # Panics
    /// When `out.len()` is not a multiple of 16, or `q`, `keys.kt` or a visible value row is
    /// shorter than that.
    pub fn attend(self, out: &mut [f32], q: &[f32], keys: ShortKeys<'_>, scale: f32) {
        let d = out.len();
        let visible = keys.visible.min(SHORT_KEYS);
        assert!(
            d.is_multiple_of(16) && q.len() >= d && keys.kt.len() >= d * SHORT_KEYS,
            "short attention row: head width {d}, query {}, keys {}",
            q.len(),
            keys.kt.len()
        );
        if visible > 0 {
            assert!(keys.v.len() >= (visible - 1) * keys.stride + d);
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a `ShortRows` exists only where AVX-512F is present; the lengths are checked.
        unsafe {
            short_row::attend(out, &q[..d], keys, visible, scale)
        };
    }
}

#[cfg(target_arch = "x86_64")]
mod short_row {
    use super::{ShortKeys, LN2_HI, LN2_LO, LOG2E, ROUND_MAGIC, SHORT_KEYS as L};
    use std::arch::x86_64::*;

    /// # Safety
    /// AVX-512F present; `out.len() == q.len()` a multiple of 16, `keys.kt` at least
    /// `out.len() · 16` long, the first `visible` value rows inside `keys.v`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn attend(
        out: &mut [f32],
        q: &[f32],
        keys: ShortKeys<'_>,
        visible: usize,
        scale: f32,
    ) {
        if visible == 0 {
            out.fill(0.0);
            return;
        }
        // Four chains over the columns in turn, so the adds do not wait on each other.
        let mut chains = [_mm512_setzero_ps(); 4];
        for (q4, k4) in q.chunks_exact(4).zip(keys.kt.chunks_exact(4 * L)) {
            for (r, chain) in chains.iter_mut().enumerate() {
                // SAFETY: `k4` holds 4 · 16 values.
                let k = unsafe { _mm512_loadu_ps(k4.as_ptr().add(r * L)) };
                *chain = _mm512_fmadd_ps(_mm512_set1_ps(q4[r]), k, *chain);
            }
        }
        let dots = _mm512_add_ps(
            _mm512_add_ps(chains[0], chains[1]),
            _mm512_add_ps(chains[2], chains[3]),
        );
        let live: __mmask16 = ((1u32 << visible) - 1) as u16;
        let scores = _mm512_mask_mul_ps(
            _mm512_set1_ps(f32::NEG_INFINITY),
            live,
            dots,
            _mm512_set1_ps(scale),
        );
        let max = _mm512_reduce_max_ps(scores);
        let weights = _mm512_maskz_mov_ps(live, exp(_mm512_sub_ps(scores, _mm512_set1_ps(max))));
        let inv = 1.0 / _mm512_reduce_add_ps(weights);
        let mut p = [0.0f32; L];
        // SAFETY: `p` holds 16 values.
        unsafe { _mm512_storeu_ps(p.as_mut_ptr(), _mm512_mul_ps(weights, _mm512_set1_ps(inv))) };
        for (c, o) in out.chunks_exact_mut(16).enumerate() {
            let mut sum = _mm512_setzero_ps();
            for (j, &pj) in p[..visible].iter().enumerate() {
                let at = j * keys.stride + c * 16;
                let x = &keys.v[at..at + 16];
                // SAFETY: `x` is 16 values.
                let x = unsafe { _mm512_loadu_ps(x.as_ptr()) };
                sum = _mm512_fmadd_ps(_mm512_set1_ps(pj), x, sum);
            }
            // SAFETY: `o` is 16 values.
            unsafe { _mm512_storeu_ps(o.as_mut_ptr(), sum) };
        }
    }

    /// [`super::exp`] on 16 lanes, the same operations (lanes of −∞ give the clamp's tiny
    /// value, which the caller masks).
    #[target_feature(enable = "avx512f")]
    fn exp(x: __m512) -> __m512 {
        let x = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(-87.0)),
            _mm512_set1_ps(88.0),
        );
        let magic = _mm512_set1_ps(ROUND_MAGIC);
        let t = _mm512_fmadd_ps(x, _mm512_set1_ps(LOG2E), magic);
        let n = _mm512_sub_ps(t, magic);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
        let mut p = _mm512_set1_ps(1.0 / 720.0);
        for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        let biased = _mm512_add_epi32(
            _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(0x4B40_0000)),
            _mm512_set1_epi32(127),
        );
        _mm512_mul_ps(p, _mm512_castsi512_ps(_mm512_slli_epi32::<23>(biased)))
    }
}

/// GELU (tanh form) in place, split over the rayon pool.
pub fn gelu_tanh(x: &mut [f32]) {
    x.par_chunks_mut(CHUNK).for_each(gelu_tanh_chunk);
}

/// GELU (erf form) in place, split over the rayon pool.
pub fn gelu_erf(x: &mut [f32]) {
    x.par_chunks_mut(CHUNK).for_each(gelu_erf_chunk);
}

/// SwiGLU on a fused `[rows, 2·hidden]` matrix (gate first): `[rows, hidden]`.
pub fn swiglu(fused: &[f32], hidden: usize) -> Vec<f32> {
    let mut out = vec![0.0; fused.len() / 2];
    swiglu_into(fused, hidden, &mut out);
    out
}

/// Like [`swiglu`], writing into `out` (`[rows, hidden]`).
pub fn swiglu_into(fused: &[f32], hidden: usize, out: &mut [f32]) {
    if hidden == 0 {
        return;
    }
    out.par_chunks_mut(hidden)
        .zip(fused.par_chunks_exact(2 * hidden))
        .for_each(|(out_row, row)| {
            let (gate, value) = row.split_at(hidden);
            swiglu_row(out_row, gate, value);
        });
}

/// The softmax of `row[..visible]` without its division: `e^(x − max)` over the visible
/// values, the masked tail exactly zero; returns the sum of the weights (0 when nothing is
/// visible).
pub fn softmax_weights_prefix(row: &mut [f32], visible: usize) -> f32 {
    let (live, masked) = row.split_at_mut(visible.min(row.len()));
    masked.fill(0.0);
    if live.is_empty() {
        return 0.0;
    }
    exp_shifted_row(live)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> impl Iterator<Item = f32> {
        (-40_000..=40_000).map(|i| i as f32 * 1e-3)
    }

    #[test]
    fn exp_is_within_two_ulps_over_the_normal_range() {
        for x in (-8_700..=8_800).map(|i| i as f32 * 0.01) {
            let (got, want) = (exp(x) as f64, (x as f64).exp());
            assert!(
                ((got - want) / want).abs() < 2.5e-7,
                "exp({x}) = {got}, want {want}"
            );
        }
        assert!(exp(f32::NAN).is_nan());
        // Far below the clamp the result is that of the clamp: tiny, positive, normal.
        assert_eq!(exp(-1e4), exp(-87.0));
        assert!(exp(-87.0) >= f32::MIN_POSITIVE);
    }

    #[test]
    fn activations_match_the_exact_forms_to_a_few_e7() {
        for u in grid() {
            let tanh_gelu = 0.5
                * u as f64
                * (1.0 + (0.797_884_6 * (u as f64 + 0.044715 * (u as f64).powi(3))).tanh());
            let erf_gelu = 0.5 * u as f64 * (1.0 + libm::erf(u as f64 / std::f64::consts::SQRT_2));
            let silu_exact = u as f64 / (1.0 + (-(u as f64)).exp());
            // A&S 7.1.26 is within 1.5e-7; `1 − poly·e^{−x²}` adds a few f32 roundings near 1.
            let tol = 8e-7 * (1.0 + (u as f64).abs());
            assert!(
                (gelu_tanh1(u) as f64 - tanh_gelu).abs() < tol,
                "tanh GELU({u})"
            );
            assert!(
                (gelu_erf1(u) as f64 - erf_gelu).abs() < tol,
                "erf GELU({u})"
            );
            assert!((silu(u) as f64 - silu_exact).abs() < tol, "silu({u})");
            assert!(
                (erf(u) as f64 - libm::erf(u as f64)).abs() < 8e-7,
                "erf({u})"
            );
        }
    }

    /// The plain loops the vector forms must reproduce bit for bit: `f32::max`, one exponential
    /// at a time, sixteen partial sums and then the tail in order.
    fn plain_exp_shifted(row: &mut [f32]) -> f32 {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sums = [0.0f32; 16];
        let whole = row.len() / 16 * 16;
        for (i, x) in row[..whole].iter_mut().enumerate() {
            *x = exp(*x - max);
            sums[i % 16] += *x;
        }
        let mut sum: f32 = sums.iter().sum();
        for x in &mut row[whole..] {
            *x = exp(*x - max);
            sum += *x;
        }
        sum
    }

    #[test]
    fn exp_shifted_rows_of_every_length_are_the_plain_loops_bit_for_bit() {
        for len in 1..=70 {
            let row: Vec<f32> = (0..len)
                .map(|i| ((i * 37 + len) as f32 * 0.61).sin() * 12.0)
                .collect();
            let mut with_nan = row.clone();
            with_nan[len / 2] = f32::NAN;
            let mut with_zeros = row.clone();
            with_zeros[0] = -0.0;
            with_zeros[len - 1] = 0.0;
            for source in [&row, &with_nan, &with_zeros] {
                let (mut got, mut want) = (source.clone(), source.clone());
                let (got_sum, want_sum) = (exp_shifted_row(&mut got), plain_exp_shifted(&mut want));
                assert_eq!(got_sum.to_bits(), want_sum.to_bits(), "len {len}: sum");
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "len {len}: weights");
                let (mut scaled, mut plain) = (source.clone(), source.clone());
                softmax_row(&mut scaled, 0.3);
                plain.iter_mut().for_each(|x| *x *= 0.3);
                let inv = 1.0 / plain_exp_shifted(&mut plain);
                plain.iter_mut().for_each(|x| *x *= inv);
                assert_eq!(bits(&scaled), bits(&plain), "len {len}: softmax");
            }
        }
    }

    #[test]
    fn slice_forms_agree_with_the_scalar_ones_and_the_softmax_sums_to_one() {
        let mut x: Vec<f32> = grid().step_by(7).collect();
        let want: Vec<f32> = x.iter().map(|&u| gelu_tanh1(u)).collect();
        gelu_tanh(&mut x);
        assert_eq!(x, want);
        let mut row: Vec<f32> = (0..37).map(|i| (i as f32 * 0.7).sin() * 9.0).collect();
        let exact: Vec<f64> = {
            let s: Vec<f64> = row[..30].iter().map(|&v| v as f64 * 0.3).collect();
            let m = s.iter().cloned().fold(f64::MIN, f64::max);
            let e: Vec<f64> = s.iter().map(|v| (v - m).exp()).collect();
            let t: f64 = e.iter().sum();
            e.iter().map(|v| v / t).collect()
        };
        let mut scaled: Vec<f32> = row.iter().map(|v| v * 0.3).collect();
        let sum = softmax_weights_prefix(&mut scaled, 30);
        softmax_row(&mut row[..30], 0.3);
        for ((g, s), w) in row.iter().zip(&scaled).zip(&exact) {
            assert!((*g as f64 - w).abs() < 1e-6, "{g} vs {w}");
            assert!(
                (*s as f64 / sum as f64 - w).abs() < 1e-6,
                "{s} / {sum} vs {w}"
            );
        }
        assert!(scaled[30..].iter().all(|&v| v == 0.0));
        assert_eq!(softmax_weights_prefix(&mut scaled, 0), 0.0);
        let fused: Vec<f32> = (0..40).map(|i| i as f32 * 0.1 - 2.0).collect();
        let y = swiglu(&fused, 20);
        for i in 0..20 {
            assert_eq!(y[i], silu(fused[i]) * fused[20 + i]);
        }
    }
}
