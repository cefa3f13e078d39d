//! The AVX-512 BF16 kernel (`VDPBF16PS`), for x86 machines without AMX (Cooper Lake, Zen 4 and later).
//!
//! Owns the activation conversion both x86 kernels share ([`convert_chunks`]) and the ZMM block product.
//! In: an f32 row block and a [`PackedWeight`]. Out: f32 results in `out`.
//!
//! - **Conversion**: `VCVTNE2PS2BF16` rounds 32 floats to bf16 with round-to-nearest-even, as torch's
//!   cast does; it flushes subnormal inputs to zero, which changes nothing because the dot products
//!   below treat subnormal bf16 operands as zero anyway. The tail of `k` is read with masked loads, so
//!   nothing past the end of `a` is touched, and written as zeros up to `k_pad`.
//! - **Panel**: row-major bf16, row stride `k_pad`, so a (k, k+1) pair of one row is one 32-bit
//!   broadcast.
//! - **Micro-kernel**: up to 6 rows × 4 strips (64 columns) of accumulators, 24 ZMM; per pair of `k`,
//!   4 loads of W (one 64-byte row of each strip), 6 broadcasts of A and 24 `VDPBF16PS`. Column tails
//!   use masked loads/stores of `out`; the packed W is zero-padded so padded lanes stay finite.
//! - **Cache blocking**: `K` in blocks of [`KC`] so the 4-strip slice of W (32 KiB) stays in L1 while
//!   every row group of the block uses it; `N` in blocks of [`NC_STRIPS`] so the block's `out` stays in L2
//!   across the `K` blocks.
//! - **Prefetch**: with 7 to [`PREFETCH_MAX_ROWS`] rows, the first row group of each slice of W
//!   prefetches the next slice into L2, one line per pair and strip, so the weights of small batches
//!   stream from memory while a slice is computed instead of stalling its first row group.

use crate::driver::Kernel;
use crate::pack::{PackedWeight, Split, KTILE, STRIP};
use std::arch::x86_64::*;

/// Reduction depth per cache block.
const KC: usize = 256;
/// Strips per cache block of columns (512 columns).
const NC_STRIPS: usize = 32;
/// Rows per register block.
const MR: usize = 6;
/// Strips per register block.
const NS: usize = 4;
/// Most rows for which the first row group of each W slice prefetches the next slice into L2.
const PREFETCH_MAX_ROWS: usize = 24 * MR;

/// The AVX-512 BF16 kernel.
pub(crate) struct Avx512Bf16;

impl Kernel for Avx512Bf16 {
    const MC: usize = 192;
    const ROW_STEP: usize = MR;

    fn panel_bytes(rows: usize, k_pad: usize) -> usize {
        rows * k_pad * 2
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
        let panel = panel.cast::<u16>();
        for r in r0..r1 {
            // SAFETY: row r < rows lies inside `a` (len ≥ rows·k) and its panel row inside the panel
            // (rows·k_pad elements); AVX-512 BF16 is available per the caller's contract.
            unsafe {
                convert_chunks(
                    a.as_ptr().add(r * k),
                    k,
                    k_pad / KTILE,
                    panel.add(r * k_pad),
                    KTILE,
                )
            };
        }
    }

    unsafe fn convert_split(
        a: &[f32],
        a_stride: usize,
        split: Split,
        _rows: usize,
        r0: usize,
        r1: usize,
        panel: *mut u8,
    ) {
        let panel = panel.cast::<u16>();
        for r in r0..r1 {
            // SAFETY: as in `convert`, with row stride parts·seg = k_pad.
            unsafe {
                convert_split_chunks(
                    a.as_ptr().add(r * a_stride),
                    split,
                    panel.add(r * split.depth()),
                    KTILE,
                )
            };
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
        // SAFETY: forwarded from the trait contract.
        unsafe { compute_block(w, panel.cast(), rows, out, s0, s1, accumulate) }
    }
}

/// Converts `k` floats at `src` to bf16, writing `chunks` chunks of 32 (zero beyond `k`), chunk `c` at
/// `dst + c·chunk_stride` elements.
///
/// # Safety
/// `src` readable for `k` floats, each destination chunk writable for 32 u16, `chunks·32 >= k`, and the
/// CPU must have AVX-512F and AVX-512 BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn convert_chunks(
    src: *const f32,
    k: usize,
    chunks: usize,
    dst: *mut u16,
    chunk_stride: usize,
) {
    for c in 0..chunks {
        // SAFETY: `load_chunk` reads inside `src[..k]`; the store writes 64 bytes inside chunk `c`
        // of `dst`.
        unsafe {
            let (lo, hi) = load_chunk(src, k, c * KTILE);
            let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(dst.add(c * chunk_stride).cast(), packed);
        }
    }
}

/// The 32 floats of `src` from `base` on as two halves, zero past `k`: full chunks with plain
/// loads, the tail with masked ones, which do not access masked-off elements.
///
/// # Safety
/// `src` readable for `k` floats; AVX-512F available.
#[target_feature(enable = "avx512f")]
unsafe fn load_chunk(src: *const f32, k: usize, base: usize) -> (__m512, __m512) {
    // SAFETY: every load lies inside `src[..k]` (see above).
    unsafe {
        if base + KTILE <= k {
            (
                _mm512_loadu_ps(src.add(base)),
                _mm512_loadu_ps(src.add(base + 16)),
            )
        } else {
            let rem = k.saturating_sub(base);
            let mask = |count: usize| -> __mmask16 { ((1u32 << count.min(16)) - 1) as __mmask16 };
            let lo = _mm512_maskz_loadu_ps(mask(rem), src.add(base.min(k)));
            let hi =
                _mm512_maskz_loadu_ps(mask(rem.saturating_sub(16)), src.add((base + 16).min(k)));
            (lo, hi)
        }
    }
}

/// Like [`convert_chunks`] for the left operand of a split product ([`Split`], `seg_chunks =
/// split.seg / 32`): the chunks of `hi = bf16(x)` go to chunks `0..seg_chunks` and, with three
/// parts, again to `2·seg_chunks..`, those of `lo = bf16(x − hi)` to `seg_chunks..2·seg_chunks`.
///
/// # Safety
/// As [`convert_chunks`] with `k = split.k` and `split.parts · seg_chunks` destination chunks.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn convert_split_chunks(
    src: *const f32,
    split: Split,
    dst: *mut u16,
    chunk_stride: usize,
) {
    let seg_chunks = split.seg / KTILE;
    if split.parts == 1 {
        // SAFETY: forwarded contract; one part is the plain conversion.
        return unsafe { convert_chunks(src, split.k, seg_chunks, dst, chunk_stride) };
    }
    let widen =
        |half: __m256i| _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(half)));
    for c in 0..seg_chunks {
        // SAFETY: `load_chunk` reads inside `src[..k]`; the three stores write 64 bytes inside
        // chunks c, seg_chunks + c and 2·seg_chunks + c of `dst`.
        unsafe {
            let (lo, hi) = load_chunk(src, split.k, c * KTILE);
            let head: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            let rest_lo = _mm512_sub_ps(lo, widen(_mm512_castsi512_si256(head)));
            let rest_hi = _mm512_sub_ps(hi, widen(_mm512_extracti64x4_epi64::<1>(head)));
            let tail: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(rest_hi, rest_lo));
            _mm512_storeu_si512(dst.add(c * chunk_stride).cast(), head);
            _mm512_storeu_si512(dst.add((seg_chunks + c) * chunk_stride).cast(), tail);
            _mm512_storeu_si512(dst.add((2 * seg_chunks + c) * chunk_stride).cast(), head);
        }
    }
}

/// # Safety
/// As [`Kernel::compute`], with `panel` the row-major bf16 panel of this kernel.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn compute_block(
    w: &PackedWeight,
    panel: *const u16,
    rows: usize,
    out: *mut f32,
    s0: usize,
    s1: usize,
    accumulate: bool,
) {
    let (n, k_pad, strip_len) = (w.n(), w.k_pad(), w.strip_len());
    let wbase = w.data().as_ptr();
    // A product that does not accumulate starts from the weight's bias, or from zero without one.
    let bias = if accumulate { None } else { w.bias() };
    // With a few row groups, the first reads each slice of W from memory and the others from
    // L1, so the stream stalls on memory; prefetching the next slice into L2 while this one is
    // computed hides that (issue 6: the flow head at batch 1, 15 rows, 1.1-1.2x; `cold_weights`).
    // One row group has nothing to overlap the prefetches with, and many reuse each slice enough.
    let prefetching = (MR + 1..=PREFETCH_MAX_ROWS).contains(&rows);
    for nb in (s0..s1).step_by(NC_STRIPS) {
        let ne = (nb + NC_STRIPS).min(s1);
        for kb in (0..k_pad).step_by(KC) {
            let pairs = KC.min(k_pad - kb) / 2;
            let load = accumulate || kb > 0;
            for sg in (nb..ne).step_by(NS) {
                // The slice the loops visit next: the next strips, else the next k block of
                // this column block, else the next column block.
                let next = if !prefetching {
                    None
                } else if sg + NS < ne {
                    Some((kb, sg + NS))
                } else if kb + KC < k_pad {
                    Some((kb + KC, nb))
                } else if ne < s1 {
                    Some((0, ne))
                } else {
                    None
                };
                let prefetch = next.map_or(std::ptr::null(), |(kb, sg)| {
                    wbase.wrapping_add(sg * strip_len + kb * STRIP)
                });
                let ns = NS.min(ne - sg);
                let mut masks = [0 as __mmask16; NS];
                for (s, mask) in masks.iter_mut().enumerate().take(ns) {
                    let valid = n.saturating_sub((sg + s) * STRIP).min(STRIP);
                    *mask = ((1u32 << valid) - 1) as __mmask16;
                }
                // Pair p of strip s sits at s·strip_len + p·32; block kb starts at pair kb/2.
                let b = wbase.wrapping_add(sg * strip_len + kb * STRIP);
                for r0 in (0..rows).step_by(MR) {
                    let mr = MR.min(rows - r0);
                    let a = panel.wrapping_add(r0 * k_pad + kb);
                    let o = out.wrapping_add(r0 * n + sg * STRIP);
                    let args = MicroArgs {
                        a,
                        lda: k_pad,
                        b,
                        strip_len,
                        pairs,
                        prefetch: if r0 == 0 { prefetch } else { std::ptr::null() },
                        out: o,
                        ldo: n,
                        masks,
                        load,
                        bias: bias
                            .map_or(std::ptr::null(), |b| b.as_ptr().wrapping_add(sg * STRIP)),
                    };
                    // SAFETY: rows r0..r0+mr exist in the panel and in `out`; strips sg..sg+ns exist in
                    // the packed weight (pairs kb/2 .. kb/2+pairs lie inside each strip) and in its
                    // bias (16 values each); lanes of `out` past column n are masked off.
                    unsafe { dispatch(mr, ns, &args) };
                }
            }
        }
    }
}

/// Operands of one register block.
struct MicroArgs {
    a: *const u16,
    lda: usize,
    b: *const u16,
    strip_len: usize,
    pairs: usize,
    /// The next slice of W, laid out as `b` (null: none): its line at pair `p` of strip `s` is
    /// prefetched into L2 with this block's pair `p`. Only an address hint; never read.
    prefetch: *const u16,
    out: *mut f32,
    ldo: usize,
    masks: [__mmask16; NS],
    load: bool,
    /// The bias of strip 0 of the block, the others following (null: none), from which the
    /// accumulators start when they do not load `out`.
    bias: *const f32,
}

/// Picks the register block shape for `mr` rows and `ns` strips.
///
/// # Safety
/// As [`micro`].
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dispatch(mr: usize, ns: usize, args: &MicroArgs) {
    macro_rules! by_strips {
        ($r:literal, $p:literal) => {
            match ns {
                1 => micro::<$r, 1, $p>(args),
                2 => micro::<$r, 2, $p>(args),
                3 => micro::<$r, 3, $p>(args),
                _ => micro::<$r, 4, $p>(args),
            }
        };
    }
    // SAFETY: forwarded; mr and ns are within 1..=MR and 1..=NS by construction. Only full row
    // groups prefetch (see `compute_block`), and a check per pair costs the 1-row block a fifth
    // of its time, hence a variant of its own.
    unsafe {
        match (mr, args.prefetch.is_null()) {
            (1, _) => by_strips!(1, false),
            (2, _) => by_strips!(2, false),
            (3, _) => by_strips!(3, false),
            (4, _) => by_strips!(4, false),
            (5, _) => by_strips!(5, false),
            (_, true) => by_strips!(6, false),
            (_, false) => by_strips!(6, true),
        }
    }
}

/// `out[R rows × S strips] (+)= a[R × 2·pairs] · b[S strips × pairs]`, accumulating in f32 registers;
/// with `PREFETCH`, each pair also prefetches the same line of `args.prefetch` into L2.
///
/// # Safety
/// `a` readable for R rows of `2·pairs` bf16 at stride `lda`; `b` readable for S strips of `pairs` rows
/// of 32 bf16 at stride `strip_len`; `out` valid for R rows at stride `ldo` in the lanes `masks` enable;
/// a non-null `bias` readable for S·16 floats; AVX-512F and AVX-512 BF16 available.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn micro<const R: usize, const S: usize, const PREFETCH: bool>(args: &MicroArgs) {
    let mut acc = [[_mm512_setzero_ps(); S]; R];
    // SAFETY: every access stays inside the regions the contract names.
    unsafe {
        if args.load {
            for (r, row) in acc.iter_mut().enumerate() {
                for (s, v) in row.iter_mut().enumerate() {
                    *v = _mm512_maskz_loadu_ps(
                        args.masks[s],
                        args.out.add(r * args.ldo + s * STRIP),
                    );
                }
            }
        } else if !args.bias.is_null() {
            for row in acc.iter_mut() {
                for (s, v) in row.iter_mut().enumerate() {
                    *v = _mm512_loadu_ps(args.bias.add(s * STRIP));
                }
            }
        }
        for p in 0..args.pairs {
            if PREFETCH {
                for s in 0..S {
                    let line = args
                        .prefetch
                        .wrapping_add(s * args.strip_len + p * 2 * STRIP);
                    _mm_prefetch::<_MM_HINT_T1>(line.cast());
                }
            }
            let mut bv: [__m512bh; S] =
                [std::mem::transmute::<__m512i, __m512bh>(_mm512_setzero_si512()); S];
            for (s, v) in bv.iter_mut().enumerate() {
                *v = std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(
                    args.b.add(s * args.strip_len + p * 2 * STRIP).cast(),
                ));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let pair = args
                    .a
                    .add(r * args.lda + 2 * p)
                    .cast::<i32>()
                    .read_unaligned();
                let av = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(pair));
                for (s, v) in row.iter_mut().enumerate() {
                    *v = _mm512_dpbf16_ps(*v, av, bv[s]);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (s, v) in row.iter().enumerate() {
                _mm512_mask_storeu_ps(args.out.add(r * args.ldo + s * STRIP), args.masks[s], *v);
            }
        }
    }
}
