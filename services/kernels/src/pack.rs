//! Weight packing: a PyTorch `Linear.weight` `[n × k]` turned, once at load, into bf16 in VNNI pair layout.
//!
//! Owns [`PackedWeight`] and the scalar bf16 rounding every kernel agrees on. In: f32 (rounded here) or
//! bf16 weights, row-major `[n × k]` as `nn.Linear` stores them. Out: about 2 bytes per weight, laid out
//! for the kernels. This implements the "autocast bf16 over fp32 weights" precision of spec
//! foundry-vla.md §"Precision": torch casts the fp32 weight to bf16 with round-to-nearest-even before each
//! matmul; we do that cast once.
//!
//! # Layout
//!
//! `n` is padded to a multiple of 16 (one *strip* of output columns) and `k` to a multiple of 32 (one
//! AMX tile of reduction depth); padding is zero. Strip `s` holds columns `16s .. 16s+16` as `k_pad / 2`
//! rows of 64 bytes, row `p` being `(W[16s+j][2p], W[16s+j][2p+1])` for `j = 0..16`: the pair-interleaved
//! ("VNNI") order that `TDPBF16PS` wants for its B tile and `VDPBF16PS` for its second operand. An AMX
//! B tile (16 pairs × 16 columns) is then 1 KiB of contiguous memory, and a strip is one contiguous
//! stream over `k`. All three kernels read this same layout, so a `PackedWeight` can be re-tagged for
//! another kernel without repacking ([`PackedWeight::with_kind`]).

use crate::buffer::{take_spare, AlignedBuf};
use crate::{kernel_available, KernelError, KernelKind, Rounding};
use rayon::prelude::*;

/// Output columns per strip (one AMX tile's width in f32, one ZMM register).
pub(crate) const STRIP: usize = 16;
/// Reduction depth of one AMX tile (32 bf16 = 64 bytes per row).
pub(crate) const KTILE: usize = 32;
/// Largest `n` or `k` accepted; keeps every index product far from overflow.
pub(crate) const MAX_DIM: usize = 1 << 24;

/// Rounds an f32 to the nearest bf16, ties to even; NaN stays NaN (quiet bit set). Bit-identical to
/// `half::bf16::from_f32` and to torch's `c10::BFloat16` cast for every non-NaN input.
#[inline]
pub(crate) fn bf16_bits_rne(x: f32) -> u16 {
    let bits = x.to_bits();
    if bits & 0x7FFF_FFFF > 0x7F80_0000 {
        return ((bits >> 16) | 0x0040) as u16;
    }
    // Adding 0x7FFF plus the lowest kept bit rounds half-way cases towards the even neighbour; the
    // carry into the exponent is what rounds the largest finite values to infinity.
    let lsb = (bits >> 16) & 1;
    (bits.wrapping_add(0x7FFF + lsb) >> 16) as u16
}

/// Widens bf16 bits to f32, treating subnormals as zero as the AMX and AVX-512 BF16 dot products do, so
/// that every kernel sees the same operands.
#[inline]
pub(crate) fn bf16_bits_to_f32_daz(b: u16) -> f32 {
    let keep = if b & 0x7F80 == 0 { 0x8000 } else { 0xFFFF };
    f32::from_bits(u32::from(b & keep) << 16)
}

/// Packed elements below which a weight is packed on the calling thread.
const PARALLEL_PACK_MIN: usize = 1 << 16;

/// The values a [`PackedWeight`] is packed from.
#[derive(Clone, Copy)]
pub(crate) enum Source<'a> {
    /// Output `j`'s `k` inputs at `j · stride`, f32, rounded at packing.
    F32(Rows<'a>),
    /// Input `i`'s `n` outputs at `i · stride` (the weight transposed), f32, rounded at packing.
    F32KMajor(Rows<'a>),
    /// Row-major `[n × k]` bf16 bit patterns, copied.
    Bf16(&'a [u16]),
}

/// Rows of f32 values `stride` apart.
#[derive(Clone, Copy)]
pub(crate) struct Rows<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) stride: usize,
    /// Whether `data` must end where the last row does (a whole matrix) rather than may go on
    /// (a view into a wider one).
    pub(crate) exact: bool,
}

impl<'a> Rows<'a> {
    /// A whole row-major matrix with rows of `len` values.
    pub(crate) fn whole(data: &'a [f32], len: usize) -> Self {
        Rows {
            data,
            stride: len,
            exact: true,
        }
    }

    /// Rows `stride` apart in a wider matrix (`data` may go on past the last row).
    pub(crate) fn view(data: &'a [f32], stride: usize) -> Self {
        Rows {
            data,
            stride,
            exact: false,
        }
    }
}

impl Source<'_> {
    /// Checks that the source holds an `n × k` weight: [`KernelError::WeightLength`] when it is
    /// too short (or, for a whole matrix, not exactly `n × k`), [`KernelError::Dimension`] when
    /// rows overlap or the extent overflows.
    fn check(&self, n: usize, k: usize) -> Result<(), KernelError> {
        let (rows, len, data_len, stride, exact) = match self {
            Source::F32(r) => (n, k, r.data.len(), r.stride, r.exact),
            Source::F32KMajor(r) => (k, n, r.data.len(), r.stride, r.exact),
            Source::Bf16(w) => (n, k, w.len(), k, true),
        };
        if stride < len {
            return Err(KernelError::Dimension {
                name: "row stride",
                value: stride,
                min: len,
                max: usize::MAX,
            });
        }
        // Both dimensions are at most 2^24, so on 64-bit targets this cannot overflow; on 32-bit
        // ones checked arithmetic turns an impossible size into an error rather than a wrap.
        let expected = (rows - 1)
            .checked_mul(stride)
            .and_then(|x| x.checked_add(len))
            .ok_or(KernelError::Dimension {
                name: "n×k",
                value: n,
                min: 1,
                max: usize::MAX / k,
            })?;
        if data_len < expected || (exact && data_len != expected) {
            return Err(KernelError::WeightLength {
                n,
                k,
                expected,
                actual: data_len,
            });
        }
        Ok(())
    }

    /// bf16 bits of packed element (output `j`, stored input `kk`).
    fn bits(&self, shape: Shape, j: usize, kk: usize) -> u16 {
        let (i, low_part) = match shape.split {
            None => (kk, false),
            Some(split) if kk % split.seg >= split.k => return 0,
            Some(split) => (kk % split.seg, kk / split.seg == 2),
        };
        let x = match self {
            Source::F32(r) => r.data[j * r.stride + i],
            Source::F32KMajor(r) => r.data[i * r.stride + j],
            Source::Bf16(w) => return w[j * shape.source_k() + i],
        };
        let hi = bf16_bits_rne(x);
        if low_part {
            bf16_bits_rne(x - f32::from_bits(u32::from(hi) << 16))
        } else {
            hi
        }
    }
}

/// A weight's shape as packed. For a split weight ([`crate::SplitWeight`]) `k` is the stored
/// depth `parts · seg` and `split` holds the weight's own depth: stored input `g·seg + i` is part
/// `g` (hi, hi, lo; or hi alone) of input `i`, zero for `i` past the weight's depth.
#[derive(Clone, Copy)]
struct Shape {
    n: usize,
    k: usize,
    k_pad: usize,
    split: Option<Split>,
}

/// The split of a weight's depth `k` into `parts` segments of `seg` (a multiple of 32): three
/// (hi, hi, lo) for [`Rounding::Split`], one (hi) for [`Rounding::Bf16`].
#[derive(Clone, Copy)]
pub(crate) struct Split {
    pub(crate) k: usize,
    pub(crate) seg: usize,
    pub(crate) parts: usize,
}

impl Split {
    pub(crate) fn new(k: usize, rounding: Rounding) -> Self {
        Split {
            k,
            seg: k.next_multiple_of(KTILE),
            parts: match rounding {
                Rounding::Bf16 => 1,
                Rounding::Split => 3,
            },
        }
    }

    /// The stored depth: every part.
    pub(crate) fn depth(&self) -> usize {
        self.parts * self.seg
    }
}

impl Shape {
    /// Row length of the source (`k` for whole weights, the weight's own depth for split ones).
    fn source_k(&self) -> usize {
        self.split.map_or(self.k, |s| s.k)
    }
}

/// How strips are filled: element by element anywhere, or 16 columns × 32 `k` at a time with
/// AVX-512 where the CPU has it. Both write the same bits: the vector rounding is the integer
/// form of [`bf16_bits_rne`], not `VCVTNE2PS2BF16`, which would flush subnormals and quiet NaNs
/// differently.
#[derive(Clone, Copy)]
enum Packer {
    Scalar,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Packer {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
        {
            return Packer::Avx512;
        }
        Packer::Scalar
    }

    /// Fills strip `s` (`k_pad × 16` elements, zero on entry).
    fn strip(self, source: Source, shape: Shape, s: usize, strip: &mut [u16]) {
        match self {
            Packer::Scalar => scalar_strip(source, shape, s, strip),
            // SAFETY: `detect` saw AVX-512F and AVX-512BW on this CPU; the strip has `k_pad × 16`
            // elements and the source `n × k`, checked by `pack`.
            #[cfg(target_arch = "x86_64")]
            Packer::Avx512 => unsafe { x86::strip(source, shape, s, strip) },
        }
    }
}

fn scalar_strip(source: Source, shape: Shape, s: usize, strip: &mut [u16]) {
    for jj in 0..STRIP.min(shape.n - s * STRIP) {
        for kk in 0..shape.k {
            strip[(kk / 2) * 2 * STRIP + jj * 2 + (kk & 1)] =
                source.bits(shape, s * STRIP + jj, kk);
        }
    }
}

/// The AVX-512 packer. A strip is built one 16 × 32 block (one AMX B tile, 1 KiB) at a time: for
/// `[n × k]` sources the 16 weight rows' `k` pairs are loaded as 16 registers of 32-bit pairs
/// and transposed, so that register `p` holds pair `p` of every column; for `[k × n]` sources
/// the two rows of a pair are interleaved directly.
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Shape, Source, KTILE, STRIP};
    use std::arch::x86_64::*;

    /// Elements in one 16 × 32 tile of a strip.
    const TILE: usize = 16 * KTILE;

    /// Lanes selected by the low `count` bits (count ≤ 16).
    fn mask16(count: usize) -> __mmask16 {
        ((1u32 << count.min(16)) - 1) as __mmask16
    }

    /// [`super::bf16_bits_rne`] on 16 lanes: the bf16 bits in the low half of each 32-bit lane.
    #[target_feature(enable = "avx512f")]
    fn round16(x: __m512) -> __m512i {
        let bits = _mm512_castps_si512(x);
        let abs = _mm512_and_si512(bits, _mm512_set1_epi32(0x7FFF_FFFF));
        let nan = _mm512_cmpgt_epu32_mask(abs, _mm512_set1_epi32(0x7F80_0000));
        let high = _mm512_srli_epi32::<16>(bits);
        let lsb = _mm512_and_si512(high, _mm512_set1_epi32(1));
        let bias = _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF));
        let rounded = _mm512_srli_epi32::<16>(_mm512_add_epi32(bits, bias));
        let quiet = _mm512_or_si512(high, _mm512_set1_epi32(0x40));
        _mm512_mask_blend_epi32(nan, rounded, quiet)
    }

    /// `count` (≤ 16) floats at `src` rounded, zero beyond; for the `lo` part of a split weight,
    /// what is left of each after its rounding, rounded.
    ///
    /// # Safety
    /// `src` readable for `count` floats; AVX-512F available.
    #[target_feature(enable = "avx512f")]
    unsafe fn rounded_lanes(src: *const f32, count: usize, low_part: bool) -> __m512i {
        // SAFETY: masked-off lanes are not read.
        let x = unsafe { _mm512_maskz_loadu_ps(mask16(count), src) };
        let hi = round16(x);
        if low_part {
            let widened = _mm512_castsi512_ps(_mm512_slli_epi32::<16>(hi));
            round16(_mm512_sub_ps(x, widened))
        } else {
            hi
        }
    }

    /// Where tile `t`'s 32 stored inputs come from: source inputs from `i0` on, and whether as
    /// the lo part of a split weight.
    fn tile_source(shape: Shape, t: usize) -> (usize, bool) {
        match shape.split {
            None => (t * KTILE, false),
            Some(split) => {
                let seg_tiles = split.seg / KTILE;
                ((t % seg_tiles) * KTILE, t / seg_tiles == 2)
            }
        }
    }

    /// Pairs `p = 0..16` of the 32 values of one weight row from source input `i0` on (zero past
    /// the row), pair `p` in lane `p` with the even element in the low half.
    ///
    /// # Safety
    /// `j < n`; AVX-512F and AVX-512BW available.
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn row_pairs(
        source: Source,
        shape: Shape,
        j: usize,
        i0: usize,
        low_part: bool,
    ) -> __m512i {
        let rem = shape.source_k().saturating_sub(i0);
        if rem == 0 {
            return _mm512_setzero_si512();
        }
        match source {
            Source::F32(r) => {
                // SAFETY: row j holds the source's k floats; the loads read `rem` of them from i0.
                let (lo, hi) = unsafe {
                    let row = r.data.as_ptr().add(j * r.stride + i0);
                    (
                        rounded_lanes(row, rem, low_part),
                        rounded_lanes(row.add(16.min(rem)), rem.saturating_sub(16), low_part),
                    )
                };
                let lo = _mm512_castsi256_si512(_mm512_cvtepi32_epi16(lo));
                _mm512_inserti64x4::<1>(lo, _mm512_cvtepi32_epi16(hi))
            }
            Source::Bf16(w) => {
                let mask = if rem >= KTILE {
                    u32::MAX
                } else {
                    (1u32 << rem) - 1
                };
                // SAFETY: as above, masked-off elements are not read.
                unsafe {
                    let row = w.as_ptr().add(j * shape.source_k() + i0);
                    _mm512_maskz_loadu_epi16(mask, row.cast())
                }
            }
            Source::F32KMajor(_) => unreachable!("k-major sources are packed by pairs of rows"),
        }
    }

    /// `r` transposed as a 16 × 16 matrix of 32-bit lanes (register = row). Stage `b` swaps bit
    /// `b` of the row index with bit `b` of the lane index, by two-source permutes of the register
    /// pairs that differ in that bit.
    #[target_feature(enable = "avx512f")]
    fn transpose16(r: &mut [__m512i; 16]) {
        for b in 0..4 {
            let step = 1usize << b;
            let (mut low, mut high) = ([0i32; 16], [0i32; 16]);
            for c in 0..16 {
                let (lo, hi) = if c & step == 0 {
                    (c, c + step)
                } else {
                    (16 + c - step, 16 + c)
                };
                (low[c], high[c]) = (lo as i32, hi as i32);
            }
            // SAFETY: 64-byte loads of 16-element arrays.
            let (low, high) = unsafe {
                (
                    _mm512_loadu_si512(low.as_ptr().cast()),
                    _mm512_loadu_si512(high.as_ptr().cast()),
                )
            };
            for r0 in (0..16).filter(|r| r & step == 0) {
                let (a, bb) = (r[r0], r[r0 | step]);
                r[r0] = _mm512_permutex2var_epi32(a, low, bb);
                r[r0 | step] = _mm512_permutex2var_epi32(a, high, bb);
            }
        }
    }

    /// Fills strip `s` as [`super::scalar_strip`] does.
    ///
    /// # Safety
    /// AVX-512F and AVX-512BW available; `strip` holds `k_pad × 16` elements; the source holds
    /// `n × k` values.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn strip(source: Source, shape: Shape, s: usize, strip: &mut [u16]) {
        let cols = STRIP.min(shape.n - s * STRIP);
        let seg_tiles = shape.split.map_or(0, |split| split.seg / KTILE);
        for t in 0..shape.k_pad / KTILE {
            if (seg_tiles..2 * seg_tiles).contains(&t) {
                // The second part of a split weight repeats the first.
                let first = (t - seg_tiles) * TILE;
                strip.copy_within(first..first + TILE, t * TILE);
                continue;
            }
            let (i0, low_part) = tile_source(shape, t);
            let mut rows = [_mm512_setzero_si512(); 16];
            match source {
                Source::F32KMajor(r) => {
                    // SAFETY: source row i < k of `wt` holds n floats, of which the 16-column
                    // strip reads `cols` from column 16·s.
                    let at = |i: usize| unsafe {
                        if i < shape.source_k() {
                            let row = r.data.as_ptr().add(i * r.stride + s * STRIP);
                            rounded_lanes(row, cols, low_part)
                        } else {
                            _mm512_setzero_si512()
                        }
                    };
                    for (p, row) in rows.iter_mut().enumerate() {
                        let i = i0 + 2 * p;
                        *row = _mm512_or_si512(at(i), _mm512_slli_epi32::<16>(at(i + 1)));
                    }
                }
                _ => {
                    for (jj, row) in rows.iter_mut().enumerate().take(cols) {
                        // SAFETY: column s·16 + jj < n; past the row nothing is read.
                        *row = unsafe { row_pairs(source, shape, s * STRIP + jj, i0, low_part) };
                    }
                    transpose16(&mut rows);
                }
            }
            let tile = &mut strip[t * TILE..(t + 1) * TILE];
            for (p, row) in rows.iter().enumerate() {
                // SAFETY: pair row p of the tile is 32 elements (64 bytes) inside it; the store
                // needs no alignment.
                unsafe { _mm512_storeu_si512(tile.as_mut_ptr().add(p * 32).cast(), *row) };
            }
        }
    }
}

/// A Linear weight packed once for the bf16 kernels, with its bias if it has one.
///
/// Memory is `n_pad × k_pad × 2` bytes (`n_pad`, `k_pad`: `n`, `k` rounded up to 16 and 32), i.e.
/// 2 bytes per weight for the model's shapes, plus `n_pad × 4` for a bias. Immutable after packing
/// and `Sync`: one `PackedWeight` serves any number of concurrent products.
pub struct PackedWeight {
    n: usize,
    k: usize,
    k_pad: usize,
    strips: usize,
    kind: KernelKind,
    data: AlignedBuf,
    /// f32, zero past `n` to the last strip's end, 64-byte aligned (see [`PackedWeight::with_bias`]).
    bias: Option<AlignedBuf>,
}

impl std::fmt::Debug for PackedWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedWeight")
            .field("n", &self.n)
            .field("k", &self.k)
            .field("kind", &self.kind)
            .field("bytes", &self.bytes())
            .finish()
    }
}

impl PackedWeight {
    /// Packs an f32 weight `w` (row-major `[n × k]`, as `nn.Linear.weight`), rounding each element to
    /// bf16 with round-to-nearest-even, for the kernel `kind`.
    ///
    /// Errors: [`KernelError::Dimension`] when `n` or `k` is 0 or above 2²⁴,
    /// [`KernelError::WeightLength`] when `w.len() != n × k`, [`KernelError::Unavailable`] when `kind`
    /// cannot run on this machine.
    pub fn from_f32(w: &[f32], n: usize, k: usize, kind: KernelKind) -> Result<Self, KernelError> {
        Self::pack(Source::F32(Rows::whole(w, k)), n, k, None, kind)
    }

    /// Like [`PackedWeight::from_f32`] for a weight given transposed: `wt` is row-major `[k × n]`
    /// (row `i` holds input feature `i` of every output), as a product's right-hand side `B` in
    /// `a · B` is usually stored. Packs the same layout `from_f32` gives for `wt`'s transpose.
    pub fn from_f32_k_major(
        wt: &[f32],
        n: usize,
        k: usize,
        kind: KernelKind,
    ) -> Result<Self, KernelError> {
        Self::pack(Source::F32KMajor(Rows::whole(wt, n)), n, k, None, kind)
    }

    /// Packs a bf16 weight `w` (row-major `[n × k]`) unchanged, for the kernel `kind`. Same errors as
    /// [`PackedWeight::from_f32`].
    pub fn from_bf16(
        w: &[half::bf16],
        n: usize,
        k: usize,
        kind: KernelKind,
    ) -> Result<Self, KernelError> {
        // SAFETY: `half::bf16` is a `repr(transparent)` wrapper of `u16`.
        let bits = unsafe { std::slice::from_raw_parts(w.as_ptr().cast::<u16>(), w.len()) };
        Self::pack(Source::Bf16(bits), n, k, None, kind)
    }

    /// Packs `n × k` values; for `split` weights ([`crate::SplitWeight`]) as three segments of
    /// `k` rounded up to 32, so the packed weight's own `k` is three times that.
    pub(crate) fn pack(
        source: Source,
        n: usize,
        k: usize,
        split: Option<Split>,
        kind: KernelKind,
    ) -> Result<Self, KernelError> {
        check_dim("n", n)?;
        check_dim("k", k)?;
        source.check(n, k)?;
        kernel_available(kind)?;
        let expected = n * k;
        let source_k = k;
        let k = split.map_or(k, |split| split.depth());
        let k_pad = k.next_multiple_of(KTILE);
        let strips = n.div_ceil(STRIP);
        let strip_len = k_pad * STRIP;
        let too_big = || KernelError::Dimension {
            name: "n×k (packed bytes)",
            value: expected,
            min: 1,
            max: isize::MAX as usize / 2,
        };
        let total = strips.checked_mul(strip_len).ok_or_else(too_big)?;
        let bytes = total
            .checked_mul(2)
            .filter(|b| *b <= isize::MAX as usize)
            .ok_or_else(too_big)?;
        let packer = Packer::detect();
        // Split weights are short-lived (attention packs them per head and layer): their
        // buffers come from and go back to this thread's spares. The vector packer writes every
        // element; the scalar one leaves the padding as it finds it.
        let mut data = match split {
            Some(_) => take_spare(bytes, matches!(packer, Packer::Scalar)),
            None => AlignedBuf::zeroed(bytes),
        };
        let shape = Shape { n, k, k_pad, split };
        debug_assert_eq!(shape.source_k(), source_k);
        let strips_data = data.as_u16_mut()[..total].chunks_exact_mut(strip_len);
        // Packing a whole model runs over every strip in parallel; a small operand packed
        // inside a product (attention's keys and values) stays on its thread.
        if total >= PARALLEL_PACK_MIN {
            strips_data
                .collect::<Vec<_>>()
                .into_par_iter()
                .enumerate()
                .for_each(|(s, strip)| packer.strip(source, shape, s, strip));
        } else {
            for (s, strip) in strips_data.enumerate() {
                packer.strip(source, shape, s, strip);
            }
        }
        Ok(PackedWeight {
            n,
            k,
            k_pad,
            strips,
            kind,
            data,
            bias: None,
        })
    }

    /// The same weight with a bias: every product then computes `a · Wᵀ + bias`. The kernels
    /// start each output tile from the bias instead of from zero (AMX loads a bias tile whose 16
    /// rows are the same 64 bytes), so a Linear layer's bias costs no pass over its output of its
    /// own: that pass was ~5% of a bf16 ViT pass. Errors with [`KernelError::BiasLength`] unless
    /// `bias` holds `n` values.
    pub fn with_bias(mut self, bias: &[f32]) -> Result<Self, KernelError> {
        if bias.len() != self.n {
            return Err(KernelError::BiasLength {
                n: self.n,
                actual: bias.len(),
            });
        }
        let mut padded = AlignedBuf::zeroed(self.strips * STRIP * 4);
        padded.as_f32_mut()[..self.n].copy_from_slice(bias);
        self.bias = Some(padded);
        Ok(self)
    }

    /// The bias, zero past `n` up to the last strip's end.
    pub(crate) fn bias(&self) -> Option<&[f32]> {
        self.bias
            .as_ref()
            .map(|b| &b.as_f32()[..self.strips * STRIP])
    }

    /// The same packed data, tagged to run on another kernel (the layout is shared, nothing is repacked).
    /// Errors with [`KernelError::Unavailable`] when `kind` cannot run here.
    pub fn with_kind(mut self, kind: KernelKind) -> Result<Self, KernelError> {
        kernel_available(kind)?;
        self.kind = kind;
        Ok(self)
    }

    /// Output features (rows of the PyTorch weight).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Input features (columns of the PyTorch weight).
    pub fn k(&self) -> usize {
        self.k
    }

    /// The kernel [`crate::matmul_bf16`] runs for this weight.
    pub fn kind(&self) -> KernelKind {
        self.kind
    }

    /// Heap bytes held by the packed data and bias.
    pub fn bytes(&self) -> usize {
        self.data.bytes() + self.bias.as_ref().map_or(0, AlignedBuf::bytes)
    }

    /// Unpacks to row-major `[n × k]` bf16, exactly the values the kernels multiply by.
    pub fn to_bf16(&self) -> Vec<half::bf16> {
        let data = self.data.as_u16();
        let strip_len = self.strip_len();
        let mut out = Vec::with_capacity(self.n * self.k);
        for j in 0..self.n {
            let strip = &data[(j / STRIP) * strip_len..];
            out.extend((0..self.k).map(|kk| {
                half::bf16::from_bits(strip[(kk / 2) * 2 * STRIP + (j % STRIP) * 2 + (kk & 1)])
            }));
        }
        out
    }

    /// `k` rounded up to a multiple of 32.
    pub(crate) fn k_pad(&self) -> usize {
        self.k_pad
    }

    /// Number of 16-column strips.
    pub(crate) fn strips(&self) -> usize {
        self.strips
    }

    /// bf16 elements per strip (`k_pad × 16`).
    pub(crate) fn strip_len(&self) -> usize {
        self.k_pad * STRIP
    }

    /// The packed data as bf16 bit patterns.
    pub(crate) fn data(&self) -> &[u16] {
        self.data.as_u16()
    }

    /// Moves the buffer out, leaving an empty one (for [`crate::SplitWeight`]'s drop).
    pub(crate) fn take_buffer(&mut self) -> AlignedBuf {
        std::mem::take(&mut self.data)
    }
}

fn check_dim(name: &'static str, value: usize) -> Result<(), KernelError> {
    if (1..=MAX_DIM).contains(&value) {
        Ok(())
    } else {
        Err(KernelError::Dimension {
            name,
            value,
            min: 1,
            max: MAX_DIM,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_matches_half_on_edge_values() {
        let specials = [
            0.0f32,
            -0.0,
            1.0,
            -1.0,
            f32::MAX,
            f32::MIN,
            f32::MIN_POSITIVE,
            1e-40,
            -3e-39,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7F80_0001),
            f32::from_bits(0x3F80_8000),
            f32::from_bits(0x3F81_8000),
            f32::from_bits(0x3F80_8001),
            f32::from_bits(0x7F7F_FFFF),
        ];
        for x in specials {
            assert_eq!(
                bf16_bits_rne(x),
                half::bf16::from_f32(x).to_bits(),
                "x = {x:e} ({:#010x})",
                x.to_bits()
            );
        }
        // Every 2^-13 of the bit space, including the tie patterns in the low 16 bits.
        for hi in (0..=u32::MAX).step_by(1 << 13) {
            for lo in [0u32, 0x7FFF, 0x8000, 0x8001] {
                let x = f32::from_bits((hi & 0xFFFF_0000) | lo);
                assert_eq!(
                    bf16_bits_rne(x),
                    half::bf16::from_f32(x).to_bits(),
                    "bits {:#010x}",
                    x.to_bits()
                );
            }
        }
    }

    /// Weights with every kind of value the rounding treats specially, at odd positions.
    fn awkward(len: usize) -> Vec<f32> {
        let specials = [
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7F80_0001),
            f32::INFINITY,
            1e-40,
            -3e-39,
            f32::from_bits(0x3F80_8000),
            f32::from_bits(0x3F81_8000),
            f32::MAX,
            -0.0,
        ];
        (0..len)
            .map(|i| match i % 37 {
                7 => specials[(i / 37) % specials.len()],
                _ => ((i * 7919 % 1009) as f32 - 504.0) * 0.0137,
            })
            .collect()
    }

    #[test]
    fn the_vector_packer_writes_the_scalar_packers_bits_for_every_source() {
        let vector = Packer::detect();
        if matches!(vector, Packer::Scalar) {
            println!("no AVX-512F/BW here: only the scalar packer runs");
        }
        // Columns and depths that are and are not whole strips and tiles.
        for (n, k) in [(1, 1), (16, 32), (17, 33), (5, 70), (40, 64), (33, 100)] {
            let w = awkward(n * k);
            let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect();
            let bits: Vec<u16> = w.iter().map(|x| bf16_bits_rne(*x)).collect();
            let whole = Shape {
                n,
                k,
                k_pad: k.next_multiple_of(KTILE),
                split: None,
            };
            let split = Split::new(k, Rounding::Split);
            let parts = Shape {
                k: split.depth(),
                k_pad: split.depth(),
                split: Some(split),
                ..whole
            };
            for (source, shape) in [
                (Source::F32(Rows::whole(&w, k)), whole),
                (Source::F32KMajor(Rows::whole(&wt, n)), whole),
                (Source::Bf16(&bits), whole),
                (Source::F32(Rows::whole(&w, k)), parts),
                (Source::F32KMajor(Rows::whole(&wt, n)), parts),
            ] {
                let strip_len = shape.k_pad * STRIP;
                let mut want = vec![0u16; n.div_ceil(STRIP) * strip_len];
                let mut got = want.clone();
                for (s, strip) in want.chunks_exact_mut(strip_len).enumerate() {
                    Packer::Scalar.strip(source, shape, s, strip);
                }
                for (s, strip) in got.chunks_exact_mut(strip_len).enumerate() {
                    vector.strip(source, shape, s, strip);
                }
                assert_eq!(got, want, "n={n} k={k}");
            }
            // Both orientations describe the same weight.
            let a = PackedWeight::from_f32(&w, n, k, KernelKind::Portable).unwrap();
            let b = PackedWeight::from_f32_k_major(&wt, n, k, KernelKind::Portable).unwrap();
            assert_eq!(a.data(), b.data(), "n={n} k={k}");
            assert_eq!(
                a.to_bf16().iter().map(|b| b.to_bits()).collect::<Vec<_>>(),
                bits,
                "n={n} k={k}"
            );
        }
    }

    #[test]
    fn widening_flushes_subnormals_and_keeps_normals() {
        assert_eq!(bf16_bits_to_f32_daz(0x0001), 0.0);
        assert_eq!(bf16_bits_to_f32_daz(0x807F).to_bits(), 0x8000_0000);
        assert_eq!(bf16_bits_to_f32_daz(0x3F80), 1.0);
        assert_eq!(bf16_bits_to_f32_daz(0x0080), f32::MIN_POSITIVE);
        assert!(bf16_bits_to_f32_daz(0x7FC0).is_nan());
    }
}
