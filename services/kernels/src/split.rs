//! Split-bf16 products: near-f32 accuracy from the bf16 units, for products of two activations.
//!
//! Owns [`SplitWeight`], [`matmul_split_on_this_thread`] and its column-prefix and strided
//! forms. Every f32 operand `x` is taken as `hi + lo` with `hi = bf16(x)` and
//! `lo = bf16(x − hi)`, and the product as `hi_a·hi_w + lo_a·hi_w + hi_a·lo_w`: the one bf16
//! term dropped, `lo_a·lo_w`, and the rounding of the `lo` parts leave about 16 of f32's 24
//! significand bits, 256 times closer to the f32 product than one bf16 product. The three terms
//! are one product over a threefold reduction: the weight is packed once as `[hi | hi | lo]` and
//! each row of `a` converted as `[hi | lo | hi]` (each part padded to 32), so a split product
//! costs three bf16 products and no extra pass. On AMX that is still several times faster than
//! f32 FMAs; the VAT's attention uses it for `q·kᵀ` and `p·v`, where plain bf16 moved its
//! actions further from the reference.
//!
//! The same weights and products come with one part instead of three ([`Rounding::Bf16`]):
//! `hi_a·hi_w` alone, each operand rounded to bf16 once, which is how torch's bf16 autocast
//! multiplies attention's operands (Foundry-VLA's attention). It costs a third of the split
//! product and runs on every bf16 kernel.

use crate::pack::{PackedWeight, Rows, Source, Split, STRIP};
use crate::{
    check_lengths, check_output, kernel_available, rows_overflow, KernelError, KernelKind,
};

/// How the operands of a product of two activations are rounded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rounding {
    /// Each operand rounded to bf16 once: one bf16 product.
    Bf16,
    /// Each operand as a bf16 head plus a bf16 remainder: three bf16 products, about 16
    /// significand bits.
    Split,
}

/// A weight `[n × k]` packed in parts for split products: three for [`Rounding::Split`], one
/// for [`Rounding::Bf16`].
///
/// Memory: `⌈n/16⌉·16 × parts·⌈k/32⌉·32` bf16 values, up to three times a [`PackedWeight`].
pub struct SplitWeight {
    packed: PackedWeight,
    split: Split,
}

impl std::fmt::Debug for SplitWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SplitWeight")
            .field("n", &self.n())
            .field("k", &self.k())
            .field("kind", &self.kind())
            .field("rounding", &self.rounding())
            .finish()
    }
}

impl Drop for SplitWeight {
    fn drop(&mut self) {
        crate::buffer::give_spare(self.packed.take_buffer());
    }
}

impl SplitWeight {
    /// Packs the weight whose output `j` has its `k` inputs at `w[j·row_stride ..][..k]` (a
    /// row-major `[n × k]` matrix when `row_stride == k`, or columns of a wider one), for the
    /// kernel `kind`, in the parts `rounding` asks for. Errors: [`KernelError::Dimension`] when
    /// `n` or `k` is 0 or above 2²⁴ or `row_stride < k`, [`KernelError::WeightLength`] when `w`
    /// ends before the last row does, [`KernelError::Unavailable`] when `kind` cannot run here.
    pub fn from_rows(
        w: &[f32],
        row_stride: usize,
        n: usize,
        k: usize,
        rounding: Rounding,
        kind: KernelKind,
    ) -> Result<Self, KernelError> {
        Self::pack(Source::F32(Rows::view(w, row_stride)), n, k, rounding, kind)
    }

    /// Like [`SplitWeight::from_rows`] for a weight given transposed: input `i`'s `n` outputs at
    /// `wt[i·row_stride ..][..n]` (the right-hand side `B` of `a · B`, row-major `[k × n]` when
    /// `row_stride == n`).
    pub fn from_k_major_rows(
        wt: &[f32],
        row_stride: usize,
        n: usize,
        k: usize,
        rounding: Rounding,
        kind: KernelKind,
    ) -> Result<Self, KernelError> {
        Self::pack(
            Source::F32KMajor(Rows::view(wt, row_stride)),
            n,
            k,
            rounding,
            kind,
        )
    }

    fn pack(
        source: Source,
        n: usize,
        k: usize,
        rounding: Rounding,
        kind: KernelKind,
    ) -> Result<Self, KernelError> {
        let split = Split::new(k, rounding);
        Ok(SplitWeight {
            packed: PackedWeight::pack(source, n, k, Some(split), kind)?,
            split,
        })
    }

    /// Output features.
    pub fn n(&self) -> usize {
        self.packed.n()
    }

    /// Input features (of the weight, not of its packed parts).
    pub fn k(&self) -> usize {
        self.split.k
    }

    /// The kernel the product runs on.
    pub fn kind(&self) -> KernelKind {
        self.packed.kind()
    }

    /// How the product rounds its operands.
    pub fn rounding(&self) -> Rounding {
        match self.split.parts {
            1 => Rounding::Bf16,
            _ => Rounding::Split,
        }
    }
}

/// `out[m×n] (+)= a[m×k] · Wᵀ` as a split product (see the module docs), on the calling thread:
/// for callers that already spread their work over the pool, as attention does with its heads.
/// Rows are computed independently and in the same order whatever `m` is.
///
/// Errors as [`crate::matmul_bf16`], with `k` the weight's own depth.
pub fn matmul_split_on_this_thread(
    a: &[f32],
    m: usize,
    w: &SplitWeight,
    out: &mut [f32],
    accumulate: bool,
) -> Result<(), KernelError> {
    check_lengths(a.len(), out.len(), m, w.n(), w.k())?;
    split_product(a, w.k(), m, w, w.packed.strips(), out, accumulate)
}

/// Like [`matmul_split_on_this_thread`] with the rows of `a` `a_stride` values apart: row `r`
/// is `a[r·a_stride ..][..k]`, so the product can read columns of a wider matrix in place
/// (causal attention's weights for one chunk of keys are columns of a block's scores).
///
/// Errors as [`matmul_split_on_this_thread`], except that `a` must hold at least
/// `(m − 1)·a_stride + k` values ([`KernelError::ActivationLength`] with that as `expected`),
/// and [`KernelError::Dimension`] for `a_stride < k`.
pub fn matmul_split_strided_on_this_thread(
    a: &[f32],
    a_stride: usize,
    m: usize,
    w: &SplitWeight,
    out: &mut [f32],
    accumulate: bool,
) -> Result<(), KernelError> {
    let k = w.k();
    if a_stride < k {
        return Err(KernelError::Dimension {
            name: "a_stride",
            value: a_stride,
            min: k,
            max: usize::MAX,
        });
    }
    check_output(out.len(), m, w.n())?;
    let needed = match m {
        0 => 0,
        m => (m - 1)
            .checked_mul(a_stride)
            .and_then(|rows| rows.checked_add(k))
            .ok_or_else(|| rows_overflow(m, a_stride))?,
    };
    if a.len() < needed {
        return Err(KernelError::ActivationLength {
            m,
            k,
            expected: needed,
            actual: a.len(),
        });
    }
    split_product(a, a_stride, m, w, w.packed.strips(), out, accumulate)
}

/// Like [`matmul_split_on_this_thread`] (without accumulation) for the first `columns` outputs
/// only: `out` is `[m × n]` as there, its columns `..columns` are written (rounded up to whole
/// strips of 16, at most `n`) and the rest are left as they were. Causal attention multiplies a
/// block of queries by the keys it may see, a prefix of all the head's keys packed once.
///
/// Errors as [`matmul_split_on_this_thread`], and [`KernelError::Dimension`] for `columns` of
/// 0 or above `n`.
pub fn matmul_split_columns_on_this_thread(
    a: &[f32],
    m: usize,
    w: &SplitWeight,
    columns: usize,
    out: &mut [f32],
) -> Result<(), KernelError> {
    if columns == 0 || columns > w.n() {
        return Err(KernelError::Dimension {
            name: "columns",
            value: columns,
            min: 1,
            max: w.n(),
        });
    }
    check_lengths(a.len(), out.len(), m, w.n(), w.k())?;
    split_product(a, w.k(), m, w, columns.div_ceil(STRIP), out, false)
}

/// The split product over strips `..strips` (`0 < strips <= w.packed.strips()`), its lengths
/// checked by the caller: `a` holds `m` rows `a_stride >= k` apart, `out` is `[m × n]`.
fn split_product(
    a: &[f32],
    a_stride: usize,
    m: usize,
    w: &SplitWeight,
    strips: usize,
    out: &mut [f32],
    accumulate: bool,
) -> Result<(), KernelError> {
    let packed = &w.packed;
    kernel_available(packed.kind())?;
    if m == 0 {
        return Ok(());
    }
    let split = w.split;
    // SAFETY: `kernel_available` passed just above for this kind; lengths were checked by every
    // caller, and `strips` is within the weight's.
    crate::on_kernel!(packed.kind(), K => unsafe {
        crate::driver::run_split::<K>(a, a_stride, m, split, packed, strips, out, accumulate)
    })
}
