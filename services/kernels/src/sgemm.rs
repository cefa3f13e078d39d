//! The f32 kernel: AVX-512F FMA on weights packed once at load.
//!
//! Owns [`PackedF32`] (a weight `[n × k]` cut into strips of 32 output columns, each strip `k` rows
//! of 32 contiguous floats, zero past `n`) and [`matmul_f32`]. It exists because the products of
//! the f32 path are most of an f32 replan and faer's general GEMM reaches about 0.7× the rate of
//! the sgemm PyTorch calls on these shapes (BENCHMARKS.md, `gemm_bench`), and far less at a few
//! rows: it repacks the weight on every call. Here the weight is packed once and the A rows are
//! packed per block, as BLIS does.
//!
//! - **Register block** 14 rows × 32 columns: 28 ZMM accumulators, two B vectors and one
//!   broadcast of A per step, i.e. 28 FMAs per 2 B loads and 14 broadcasts.
//! - **Cache blocks**: `k` in blocks of [`KC`] (one strip's B block, 32 KiB, stays in L1 across
//!   every row block), rows in blocks of [`MC`] packed as `[row block][p][14]` (at most 768 KiB,
//!   L2-resident while the strips sweep over it).
//! - **Threads**: the strips are split among rayon's threads; each thread packs its own A blocks.
//!
//! **Results.** Every output element is one chain of FMAs over `p = 0, 1, …, k − 1` in order,
//! continued across `k` blocks through `out`; nothing depends on `m`, on the row or column
//! blocking or on the thread count, so a request's rows come out bit for bit the same whatever
//! it is batched with. The rounding differs from faer's (another summation order), within the
//! f32 rounding of a `k`-term dot product.

use crate::buffer::{give_back, take, AlignedBuf, Slot};
use crate::pack::MAX_DIM;
use crate::KernelError;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Output columns per strip (two ZMM vectors).
const NR: usize = 32;
/// Rows per register block.
const MR: usize = 14;
/// Reduction depth per cache block.
const KC: usize = 256;
/// Rows per packed A block (a multiple of [`MR`]).
const MC: usize = 54 * MR;
/// Below this many multiply-adds a product runs on the calling thread.
const SERIAL_MACS: usize = 1 << 20;

/// Whether [`matmul_f32`] can run here (AVX-512F, detected at run time).
pub fn f32_kernel_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// An f32 weight `[n × k]` (`nn.Linear.weight`) packed for [`matmul_f32`]: 4 bytes per weight,
/// plus zero columns up to a multiple of 32.
pub struct PackedF32 {
    n: usize,
    k: usize,
    data: AlignedBuf,
}

impl std::fmt::Debug for PackedF32 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedF32")
            .field("n", &self.n)
            .field("k", &self.k)
            .field("bytes", &self.bytes())
            .finish()
    }
}

impl PackedF32 {
    /// Packs `w` (row-major `[n × k]`). Errors: [`KernelError::Dimension`] when `n` or `k` is 0 or
    /// above 2²⁴, [`KernelError::WeightLength`] when `w.len() != n × k`.
    pub fn new(w: &[f32], n: usize, k: usize) -> Result<Self, KernelError> {
        for (name, value) in [("n", n), ("k", k)] {
            if value == 0 || value > MAX_DIM {
                return Err(KernelError::Dimension {
                    name,
                    value,
                    min: 1,
                    max: MAX_DIM,
                });
            }
        }
        if w.len() != n * k {
            return Err(KernelError::WeightLength {
                n,
                k,
                expected: n * k,
                actual: w.len(),
            });
        }
        let strip_len = k * NR;
        let mut data = AlignedBuf::zeroed(n.div_ceil(NR) * strip_len * 4);
        data.as_f32_mut()
            .par_chunks_mut(strip_len)
            .enumerate()
            .for_each(|(s, strip)| {
                for j in 0..NR.min(n - s * NR) {
                    let row = &w[(s * NR + j) * k..][..k];
                    for (p, &x) in row.iter().enumerate() {
                        strip[p * NR + j] = x;
                    }
                }
            });
        Ok(PackedF32 { n, k, data })
    }

    /// Output features.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Input features.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Bytes of packed data.
    pub fn bytes(&self) -> usize {
        self.data.bytes()
    }

    /// The weight back in row-major `[n × k]`.
    pub fn to_f32(&self) -> Vec<f32> {
        let (n, k) = (self.n, self.k);
        let data = self.data.as_f32();
        let mut w = vec![0.0; n * k];
        for (r, row) in w.chunks_exact_mut(k).enumerate() {
            let strip = &data[(r / NR) * k * NR..];
            for (p, x) in row.iter_mut().enumerate() {
                *x = strip[p * NR + r % NR];
            }
        }
        w
    }

    fn strips(&self) -> usize {
        self.n.div_ceil(NR)
    }
}

/// `out[m×n] = a[m×k] · Wᵀ` in f32 (row-major), added to `out` instead when `accumulate`.
///
/// Errors: [`KernelError::ActivationLength`] / [`KernelError::OutputLength`] when `a` or `out`
/// does not hold `m × k` / `m × n` values, [`KernelError::F32Unavailable`] where
/// [`f32_kernel_available`] is false. `out` is untouched on error; `m = 0` is a no-op.
pub fn matmul_f32(
    a: &[f32],
    m: usize,
    w: &PackedF32,
    out: &mut [f32],
    accumulate: bool,
) -> Result<(), KernelError> {
    let (n, k) = (w.n, w.k);
    crate::check_lengths(a.len(), out.len(), m, n, k)?;
    if !f32_kernel_available() {
        return Err(KernelError::F32Unavailable);
    }
    if m == 0 {
        return Ok(());
    }
    let strips = w.strips();
    let threads = rayon::current_num_threads().max(1);
    let out_ptr = OutPtr(out.as_mut_ptr());
    let sweep = |s0: usize, s1: usize| {
        // SAFETY: AVX-512F was detected above; lengths were checked; each call writes only the
        // columns of strips s0..s1, and concurrent calls get disjoint strip ranges.
        #[cfg(target_arch = "x86_64")]
        unsafe {
            sweep_strips(a, m, w, out_ptr, s0, s1, accumulate)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (s0, s1, out_ptr);
    };
    if threads == 1 || strips == 1 || m.saturating_mul(n).saturating_mul(k) < SERIAL_MACS {
        sweep(0, strips);
    } else {
        let tasks = threads.min(strips);
        let per_task = strips.div_ceil(tasks);
        (0..tasks).into_par_iter().for_each(|t| {
            let (s0, s1) = (t * per_task, ((t + 1) * per_task).min(strips));
            if s0 < s1 {
                sweep(s0, s1);
            }
        });
    }
    Ok(())
}

/// `out` as a pointer that may cross to rayon's threads.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: tasks write disjoint column ranges (strips) of `out`, which `matmul_f32` borrows
// mutably for the whole parallel region.
unsafe impl Send for OutPtr {}
// SAFETY: see `Send`.
unsafe impl Sync for OutPtr {}

/// All rows against strips `s0..s1`, block by block.
///
/// # Safety
/// AVX-512F available; `a` holds `m × k`, `out` `m × n` values; no other thread touches the
/// columns of strips `s0..s1`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sweep_strips(
    a: &[f32],
    m: usize,
    w: &PackedF32,
    out: OutPtr,
    s0: usize,
    s1: usize,
    accumulate: bool,
) {
    let (n, k) = (w.n, w.k);
    let bdata = w.data.as_f32().as_ptr();
    let mut panel = take(Slot::Panel, MC.min(m.next_multiple_of(MR)) * KC * 4);
    for p0 in (0..k).step_by(KC) {
        let kc = KC.min(k - p0);
        let load = accumulate || p0 > 0;
        for r0 in (0..m).step_by(MC) {
            let rows = MC.min(m - r0);
            let panel_f32 = panel.as_f32_mut();
            pack_a(a, k, r0, rows, p0, kc, panel_f32);
            let panel_ptr = panel_f32.as_ptr();
            for s in s0..s1 {
                let cols = NR.min(n - s * NR);
                let b = bdata.wrapping_add(s * k * NR + p0 * NR);
                for i0 in (0..rows).step_by(MR) {
                    let mr = MR.min(rows - i0);
                    let block = Block {
                        a: panel_ptr.wrapping_add(i0 * kc),
                        b,
                        kc,
                        c: out.0.wrapping_add((r0 + i0) * n + s * NR),
                        ldc: n,
                        cols,
                        load,
                    };
                    // SAFETY: the panel holds `mr` rows × `kc` of this row block, B holds `kc`
                    // rows of 32 for strip s, and C rows r0+i0 .. +mr, columns s·32 .. +cols
                    // lie inside `out` and belong to this call.
                    unsafe { micro_dispatch(mr, &block) };
                }
            }
        }
    }
    give_back(Slot::Panel, panel);
}

/// Packs rows `r0 .. r0 + rows`, columns `p0 .. p0 + kc` of `a` as `[row block][p][MR]`, rows
/// past the end of a short last block zero.
fn pack_a(a: &[f32], k: usize, r0: usize, rows: usize, p0: usize, kc: usize, panel: &mut [f32]) {
    for (blk, dst) in panel[..rows.next_multiple_of(MR) * kc]
        .chunks_exact_mut(MR * kc)
        .enumerate()
    {
        for i in 0..MR {
            let r = blk * MR + i;
            if r < rows {
                let src = &a[(r0 + r) * k + p0..][..kc];
                for (p, &x) in src.iter().enumerate() {
                    dst[p * MR + i] = x;
                }
            } else {
                for p in 0..kc {
                    dst[p * MR + i] = 0.0;
                }
            }
        }
    }
}

/// One register block's operands.
struct Block {
    /// Packed A, `[p][MR]`.
    a: *const f32,
    /// Packed B of the strip from depth `p0`, `[p][32]`.
    b: *const f32,
    kc: usize,
    /// First C element and its row stride.
    c: *mut f32,
    ldc: usize,
    /// Valid columns of the strip (32 except at the right edge).
    cols: usize,
    /// Whether C holds a partial sum to continue (else it is overwritten).
    load: bool,
}

/// # Safety
/// As [`micro`], with `1 <= mr <= MR`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn micro_dispatch(mr: usize, blk: &Block) {
    // SAFETY: forwarded.
    unsafe {
        match mr {
            14 => micro::<14>(blk),
            13 => micro::<13>(blk),
            12 => micro::<12>(blk),
            11 => micro::<11>(blk),
            10 => micro::<10>(blk),
            9 => micro::<9>(blk),
            8 => micro::<8>(blk),
            7 => micro::<7>(blk),
            6 => micro::<6>(blk),
            5 => micro::<5>(blk),
            4 => micro::<4>(blk),
            3 => micro::<3>(blk),
            2 => micro::<2>(blk),
            _ => micro::<1>(blk),
        }
    }
}

/// `C[R × cols] (+)= A[R × kc] · B[kc × 32]` with the 2·R accumulators in registers.
///
/// # Safety
/// AVX-512F available; `blk.a` readable for `kc · MR` floats, `blk.b` for `kc · 32` (64-byte
/// aligned), `blk.c` for `R` rows of `cols` floats at stride `ldc`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn micro<const R: usize>(blk: &Block) {
    let mask_lo: __mmask16 = if blk.cols >= 16 {
        0xFFFF
    } else {
        (1u16 << blk.cols) - 1
    };
    let mask_hi: __mmask16 = if blk.cols >= 32 {
        0xFFFF
    } else if blk.cols > 16 {
        (1u16 << (blk.cols - 16)) - 1
    } else {
        0
    };
    let mut lo = [_mm512_setzero_ps(); R];
    let mut hi = [_mm512_setzero_ps(); R];
    // SAFETY: the contract above covers every access; masked loads and stores touch only the
    // `cols` valid columns of each C row.
    unsafe {
        if blk.load {
            for i in 0..R {
                let row = blk.c.add(i * blk.ldc);
                lo[i] = _mm512_maskz_loadu_ps(mask_lo, row);
                hi[i] = _mm512_maskz_loadu_ps(mask_hi, row.add(16));
            }
        }
        let (mut a, mut b) = (blk.a, blk.b);
        for _ in 0..blk.kc {
            let b0 = _mm512_load_ps(b);
            let b1 = _mm512_load_ps(b.add(16));
            for i in 0..R {
                let x = _mm512_set1_ps(*a.add(i));
                lo[i] = _mm512_fmadd_ps(x, b0, lo[i]);
                hi[i] = _mm512_fmadd_ps(x, b1, hi[i]);
            }
            a = a.add(MR);
            b = b.add(NR);
        }
        for i in 0..R {
            let row = blk.c.add(i * blk.ldc);
            _mm512_mask_storeu_ps(row, mask_lo, lo[i]);
            _mm512_mask_storeu_ps(row.add(16), mask_hi, hi[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn reference(a: &[f32], m: usize, w: &[f32], n: usize, k: usize) -> Vec<f64> {
        let mut out = vec![0.0; m * n];
        for r in 0..m {
            for c in 0..n {
                out[r * n + c] = (0..k)
                    .map(|p| a[r * k + p] as f64 * w[c * k + p] as f64)
                    .sum();
            }
        }
        out
    }

    #[test]
    fn odd_shapes_match_an_f64_reference_to_f32_rounding() {
        if !f32_kernel_available() {
            eprintln!("no AVX-512F here: the f32 kernel is not used on this machine");
            return;
        }
        for &(m, n, k) in &[
            (1, 1, 1),
            (13, 33, 300),
            (15, 31, 257),
            (29, 70, 513),
            (800, 40, 20),
        ] {
            let (a, w) = (values(m * k, 1), values(n * k, 2));
            let packed = PackedF32::new(&w, n, k).unwrap();
            assert_eq!(packed.to_f32(), w);
            let want = reference(&a, m, &w, n, k);
            let mut out = vec![f32::NAN; m * n];
            matmul_f32(&a, m, &packed, &mut out, false).unwrap();
            let tol = 4.0 * (k as f64) * f32::EPSILON as f64;
            for (i, (&got, &want)) in out.iter().zip(&want).enumerate() {
                assert!(
                    (got as f64 - want).abs() <= tol,
                    "{m}x{n}x{k} [{i}]: {got} vs {want}"
                );
            }
            let mut acc = out.clone();
            matmul_f32(&a, m, &packed, &mut acc, true).unwrap();
            for (i, (&twice, &once)) in acc.iter().zip(&out).enumerate() {
                assert!(
                    (twice - 2.0 * once).abs() <= 2.0 * tol as f32,
                    "accumulate [{i}]"
                );
            }
        }
    }

    #[test]
    fn a_row_comes_out_the_same_whatever_it_is_batched_with() {
        if !f32_kernel_available() {
            return;
        }
        let (n, k) = (100, 700);
        let w = values(n * k, 3);
        let packed = PackedF32::new(&w, n, k).unwrap();
        let batch = values(40 * k, 4);
        let mut all = vec![0.0; 40 * n];
        matmul_f32(&batch, 40, &packed, &mut all, false).unwrap();
        for r in [0, 13, 14, 39] {
            let mut one = vec![0.0; n];
            matmul_f32(&batch[r * k..(r + 1) * k], 1, &packed, &mut one, false).unwrap();
            assert_eq!(one, all[r * n..(r + 1) * n], "row {r}");
        }
    }

    #[test]
    fn bad_lengths_are_typed_errors_and_leave_out_untouched() {
        let w = values(4 * 3, 5);
        let packed = PackedF32::new(&w, 4, 3).unwrap();
        let mut out = vec![7.0; 8];
        assert!(matches!(
            matmul_f32(&[0.0; 5], 2, &packed, &mut out, false),
            Err(KernelError::ActivationLength { .. })
        ));
        assert!(matches!(
            matmul_f32(&[0.0; 6], 2, &packed, &mut out[..7], false),
            Err(KernelError::OutputLength { .. })
        ));
        assert_eq!(out, vec![7.0; 8]);
        assert!(matches!(
            PackedF32::new(&w, 4, 4),
            Err(KernelError::WeightLength { .. })
        ));
        assert!(matches!(
            PackedF32::new(&[], 0, 3),
            Err(KernelError::Dimension { .. })
        ));
    }
}
