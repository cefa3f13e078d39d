//! The portable kernel: plain Rust loops over bf16 values widened to f32, for any CPU.
//!
//! Owns the fallback for machines with neither AMX nor AVX-512 BF16 (and non-x86 targets). In: an f32
//! row block and a [`PackedWeight`]. Out: f32 results in `out`, equal to the accelerated kernels'
//! within f32 accumulation-order noise.
//!
//! The operands are exactly the accelerated kernels' operands: A rounded to bf16 with
//! round-to-nearest-even, W as packed, and subnormal bf16 values of either treated as zero, as
//! `TDPBF16PS` and `VDPBF16PS` do. A product of two bf16 values is exact in f32 (8 + 8 significant bits),
//! so multiply-then-add here and the fused dot products there differ only in the order of the f32
//! additions.
//!
//! - **Panel**: A rounded and widened to f32, row-major, row stride `k_pad`, zero beyond `k`.
//! - **Blocking**: one strip (16 columns) of W at a time, `k` in blocks of [`KC`], is widened into a
//!   `[KC][16]` f32 buffer (16 KiB, L1-resident) and used by every row of the block; rows go 4 at a
//!   time through a 4 × 16 accumulator that the compiler keeps in vector registers.
//! - **Instruction sets**: on x86_64 with AVX2 the same code is compiled a second time with AVX2 enabled
//!   and chosen at run time; results are identical (no FMA contraction, same order).

use crate::driver::Kernel;
use crate::pack::{bf16_bits_rne, bf16_bits_to_f32_daz, PackedWeight, STRIP};

/// Reduction depth per widened block of W.
const KC: usize = 256;
/// Rows per register block.
const MR: usize = 4;

/// The portable kernel.
pub(crate) struct Portable;

impl Kernel for Portable {
    const MC: usize = 128;
    const ROW_STEP: usize = MR;

    fn panel_bytes(rows: usize, k_pad: usize) -> usize {
        rows * k_pad * 4
    }

    unsafe fn convert(
        a: &[f32],
        k: usize,
        k_pad: usize,
        _rows: usize,
        r0: usize,
        r1: usize,
        panel: *mut u8,
    ) {
        // SAFETY: rows r0..r1 of the panel (rows·k_pad floats, 64-byte aligned) belong to this caller.
        let dst = unsafe {
            std::slice::from_raw_parts_mut(panel.cast::<f32>().add(r0 * k_pad), (r1 - r0) * k_pad)
        };
        for (dst_row, src_row) in dst
            .chunks_exact_mut(k_pad)
            .zip(a[r0 * k..r1 * k].chunks_exact(k))
        {
            let (head, tail) = dst_row.split_at_mut(k);
            for (d, s) in head.iter_mut().zip(src_row) {
                *d = bf16_bits_to_f32_daz(bf16_bits_rne(*s));
            }
            tail.fill(0.0);
        }
    }

    unsafe fn compute(
        w: &PackedWeight,
        panel: *const u8,
        rows: usize,
        out: *mut f32,
        s0: usize,
        s1: usize,
        accumulate: bool,
    ) {
        // SAFETY: the panel holds `rows` rows of k_pad converted floats (trait contract).
        let panel = unsafe { std::slice::from_raw_parts(panel.cast::<f32>(), rows * w.k_pad()) };
        #[cfg(target_arch = "x86_64")]
        if crate::detect::portable_has_avx2() {
            // SAFETY: AVX2 was detected at run time; the rest is forwarded from the trait contract.
            unsafe { compute_avx2(w, panel, rows, out, s0, s1, accumulate) };
            return;
        }
        // SAFETY: forwarded from the trait contract.
        unsafe { compute_generic(w, panel, rows, out, s0, s1, accumulate) }
    }
}

/// [`compute_generic`] compiled with AVX2.
///
/// # Safety
/// The CPU must have AVX2; otherwise as [`compute_generic`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn compute_avx2(
    w: &PackedWeight,
    panel: &[f32],
    rows: usize,
    out: *mut f32,
    s0: usize,
    s1: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded.
    unsafe { compute_generic(w, panel, rows, out, s0, s1, accumulate) }
}

/// # Safety
/// `out` valid for `rows` rows of `w.n()` floats, with the columns of strips `s0..s1` not touched by
/// anyone else during the call; `panel` holds `rows × k_pad` converted values.
#[inline(always)]
unsafe fn compute_generic(
    w: &PackedWeight,
    panel: &[f32],
    rows: usize,
    out: *mut f32,
    s0: usize,
    s1: usize,
    accumulate: bool,
) {
    let (n, k_pad, strip_len) = (w.n(), w.k_pad(), w.strip_len());
    let data = w.data();
    // A product that does not accumulate starts from the weight's bias, or from zero without one.
    let bias = if accumulate { None } else { w.bias() };
    let mut wide = [[0.0f32; STRIP]; KC];
    for s in s0..s1 {
        let strip = &data[s * strip_len..][..strip_len];
        let col0 = s * STRIP;
        let valid = (n - col0).min(STRIP);
        let start = match bias {
            Some(bias) => Start::Bias(&bias[col0..col0 + STRIP]),
            None => Start::Zero,
        };
        for kb in (0..k_pad).step_by(KC) {
            let kc = KC.min(k_pad - kb);
            let start = if accumulate || kb > 0 {
                Start::Out
            } else {
                start
            };
            let src = &strip[kb * STRIP..][..kc * STRIP];
            for (pair_rows, src) in wide[..kc]
                .chunks_exact_mut(2)
                .zip(src.chunks_exact(2 * STRIP))
            {
                for j in 0..STRIP {
                    pair_rows[0][j] = bf16_bits_to_f32_daz(src[2 * j]);
                    pair_rows[1][j] = bf16_bits_to_f32_daz(src[2 * j + 1]);
                }
            }
            let b = &wide[..kc];
            for r0 in (0..rows).step_by(MR) {
                let mr = MR.min(rows - r0);
                let a = |r: usize| &panel[(r0 + r) * k_pad + kb..][..kc];
                // SAFETY: rows r0..r0+mr, columns col0..col0+valid are inside `out` and owned by this
                // call per the contract; the slices are dropped before the next block is formed.
                let o = |r: usize| unsafe {
                    std::slice::from_raw_parts_mut(out.add((r0 + r) * n + col0), valid)
                };
                match mr {
                    1 => micro::<1>([a(0)], b, [o(0)], start),
                    2 => micro::<2>([a(0), a(1)], b, [o(0), o(1)], start),
                    3 => micro::<3>([a(0), a(1), a(2)], b, [o(0), o(1), o(2)], start),
                    _ => micro::<4>([a(0), a(1), a(2), a(3)], b, [o(0), o(1), o(2), o(3)], start),
                }
            }
        }
    }
}

/// What a block's sums start from.
#[derive(Clone, Copy)]
enum Start<'a> {
    Zero,
    /// What `out` holds (accumulating, or a later k block).
    Out,
    /// The strip's 16 bias values.
    Bias(&'a [f32]),
}

/// `out[r] = start + Σ_kk a[r][kk] · b[kk]` for `R` rows and one strip.
#[inline(always)]
fn micro<const R: usize>(
    a: [&[f32]; R],
    b: &[[f32; STRIP]],
    out: [&mut [f32]; R],
    start: Start<'_>,
) {
    // Equal lengths let the compiler drop the bounds checks in the hot loop.
    let a = a.map(|a| &a[..b.len()]);
    let mut acc = [[0.0f32; STRIP]; R];
    match start {
        Start::Zero => {}
        Start::Out => {
            for (acc, o) in acc.iter_mut().zip(&out) {
                acc[..o.len()].copy_from_slice(o);
            }
        }
        Start::Bias(bias) => {
            for acc in acc.iter_mut() {
                acc.copy_from_slice(bias);
            }
        }
    }
    for (kk, bk) in b.iter().enumerate() {
        for (acc, a) in acc.iter_mut().zip(&a) {
            let av = a[kk];
            for j in 0..STRIP {
                acc[j] += av * bk[j];
            }
        }
    }
    for (acc, o) in acc.iter().zip(out) {
        let len = o.len();
        o.copy_from_slice(&acc[..len]);
    }
}
