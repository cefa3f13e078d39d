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

use crate::buffer::AlignedBuf;
use crate::{kernel_available, KernelError, KernelKind};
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

/// A Linear weight packed once for the bf16 kernels.
///
/// Memory is `n_pad × k_pad × 2` bytes (`n_pad`, `k_pad`: `n`, `k` rounded up to 16 and 32), i.e.
/// 2 bytes per weight for the model's shapes. Immutable after packing and `Sync`: one `PackedWeight`
/// serves any number of concurrent products.
pub struct PackedWeight {
    n: usize,
    k: usize,
    k_pad: usize,
    strips: usize,
    kind: KernelKind,
    data: AlignedBuf,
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
        Self::pack(w, n, k, kind, |x: &f32| bf16_bits_rne(*x))
    }

    /// Packs a bf16 weight `w` (row-major `[n × k]`) unchanged, for the kernel `kind`. Same errors as
    /// [`PackedWeight::from_f32`].
    pub fn from_bf16(
        w: &[half::bf16],
        n: usize,
        k: usize,
        kind: KernelKind,
    ) -> Result<Self, KernelError> {
        Self::pack(w, n, k, kind, |x: &half::bf16| x.to_bits())
    }

    fn pack<T: Sync>(
        w: &[T],
        n: usize,
        k: usize,
        kind: KernelKind,
        to_bits: impl Fn(&T) -> u16 + Sync,
    ) -> Result<Self, KernelError> {
        check_dim("n", n)?;
        check_dim("k", k)?;
        // Both factors are at most 2^24, so the product fits in u64 and usize on 64-bit targets; on
        // 32-bit targets checked_mul turns an impossible size into an error rather than a wrap.
        let expected = n.checked_mul(k).ok_or(KernelError::Dimension {
            name: "n×k",
            value: n,
            min: 1,
            max: usize::MAX / k,
        })?;
        if w.len() != expected {
            return Err(KernelError::WeightLength {
                n,
                k,
                expected,
                actual: w.len(),
            });
        }
        kernel_available(kind)?;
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
        let mut data = AlignedBuf::zeroed(bytes);
        data.as_u16_mut()[..total]
            .par_chunks_mut(strip_len)
            .enumerate()
            .for_each(|(s, strip)| {
                for jj in 0..STRIP.min(n - s * STRIP) {
                    let row = &w[(s * STRIP + jj) * k..][..k];
                    for (kk, x) in row.iter().enumerate() {
                        strip[(kk / 2) * 2 * STRIP + jj * 2 + (kk & 1)] = to_bits(x);
                    }
                }
            });
        Ok(PackedWeight {
            n,
            k,
            k_pad,
            strips,
            kind,
            data,
        })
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

    /// Heap bytes held by the packed data.
    pub fn bytes(&self) -> usize {
        self.data.bytes()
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

    #[test]
    fn widening_flushes_subnormals_and_keeps_normals() {
        assert_eq!(bf16_bits_to_f32_daz(0x0001), 0.0);
        assert_eq!(bf16_bits_to_f32_daz(0x807F).to_bits(), 0x8000_0000);
        assert_eq!(bf16_bits_to_f32_daz(0x3F80), 1.0);
        assert_eq!(bf16_bits_to_f32_daz(0x0080), f32::MIN_POSITIVE);
        assert!(bf16_bits_to_f32_daz(0x7FC0).is_nan());
    }
}
