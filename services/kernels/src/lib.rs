//! Matrix-multiply kernels for vla-mesh's Linear layers, on weights packed once at load.
//!
//! This crate owns one operation in two precisions. The f32 one, `out = a · Wᵀ` in f32 on the
//! AVX-512F kernel of [`matmul_f32`] / [`PackedF32`] (the `--precision f32` path where the CPU has
//! AVX-512F), and the Linear-layer product under torch's CPU bf16 autocast (spec foundry-vla.md
//! §"Precision": "amp_bf16" = autocast bf16 over fp32 weights), the rest of this page:
//!
//! ```text
//! out[m×n] = bf16(a)[m×k] · bf16(W)ᵀ (+ bias) (+ out when accumulating), f32 accumulation
//! ```
//!
//! where `a` is an f32 activation (row-major), `W` a PyTorch `nn.Linear.weight` `[n×k]` and the
//! optional bias its `nn.Linear.bias`, kept in f32. It does not own activation functions or any
//! model logic; the runtime adds those.
//!
//! # Use
//!
//! ```
//! use vla_kernels::{best_kernel, matmul_bf16, PackedWeight};
//! let (m, n, k) = (2, 3, 4);
//! let w: Vec<f32> = (0..n * k).map(|i| i as f32 * 0.25).collect(); // [n×k], as nn.Linear stores it
//! let packed = PackedWeight::from_f32(&w, n, k, best_kernel())?;   // once, at load
//! let a = vec![1.0f32; m * k];
//! let mut out = vec![0.0f32; m * n];
//! matmul_bf16(&a, m, &packed, &mut out, false)?;
//! assert_eq!(out, [1.5, 5.5, 9.5, 1.5, 5.5, 9.5]);
//! # Ok::<(), vla_kernels::KernelError>(())
//! ```
//!
//! A third operation serves products of two activations (attention's), on operands packed per
//! call: [`matmul_split_on_this_thread`] on a [`SplitWeight`] takes every operand as a bf16 head
//! plus a bf16 remainder and keeps about 16 significand bits for three times one bf16 product's
//! work ([`Rounding::Split`]), or rounds each operand to bf16 once ([`Rounding::Bf16`]) (the
//! `split` module).
//!
//! # Kernels
//!
//! Chosen at run time, best first: [`KernelKind::Amx`] (AMX tiles, `TDPBF16PS`),
//! [`KernelKind::Avx512Bf16`] (`VDPBF16PS`) and [`KernelKind::Portable`] (plain Rust). All three read
//! the same packed weights and multiply the same bf16 operands, so they agree to f32
//! accumulation-order noise: a machine without AMX gets the next-best kernel with the same results.
//! [`detection_report`] says which kernels can run and why the others cannot.
//!
//! # Ceilings
//!
//! [`measure_ceiling`] times a kernel's dot-product instruction (or the f32 FMA) alone on register
//! operands, on as many threads as asked: the rate no product can beat on this machine, measured
//! now, so that a stage's rate can be read as a fraction of the CPU (`vla-mesh bench` prints it).
//! [`measure_read_bandwidth`] times reads of a buffer much larger than the caches: no product
//! streams its weights from memory faster.
//!
//! # Numerics
//!
//! - Weights are rounded to bf16 once, at packing (round-to-nearest-even, bit-identical to
//!   `half::bf16::from_f32`); memory is 2 bytes per weight plus padding to 16 columns × 32 `k`.
//! - Activations are rounded the same way inside the kernel, one row block at a time.
//! - Products are accumulated in f32. Subnormal bf16 operands count as zero in every kernel (the AMX
//!   and AVX-512 instructions flush them; the portable kernel mimics that), a difference from exact
//!   bf16 arithmetic below 1.2e-38 per term.
//! - NaN and infinity propagate as in IEEE arithmetic.
//!
//! # Memory
//!
//! A [`PackedWeight`] holds `⌈n/16⌉·16 × ⌈k/32⌉·32` bf16 values (2 bytes per weight for every
//! Foundry-VLA shape), allocated once; packing allocates nothing else. Each thread that runs products
//! keeps one activation panel (at most 512 rows × `k` bf16, e.g. 8 MiB at k = 8192) and, for AMX, one
//! accumulator block (≤ 1 MiB) cached for reuse, so steady-state products do not allocate.
//!
//! # Threads
//!
//! Products use rayon's current pool, split over rows when there are many and over output columns
//! otherwise; kernels never nest parallel regions. Call from inside a rayon pool of the size you want.

#![deny(missing_docs)]

/// `Ok($body)` with `$k` naming the kernel type of the [`KernelKind`] `$kind`, or
/// [`KernelError::Unavailable`] for a kind this architecture does not build. Callers check that
/// the kind can run here first: the body may then call its target-feature code.
macro_rules! on_kernel {
    ($kind:expr, $k:ident => $body:expr) => {
        match $kind {
            $crate::KernelKind::Portable => {
                type $k = $crate::portable::Portable;
                Ok($body)
            }
            #[cfg(target_arch = "x86_64")]
            $crate::KernelKind::Avx512Bf16 => {
                type $k = $crate::avx512::Avx512Bf16;
                Ok($body)
            }
            #[cfg(target_arch = "x86_64")]
            $crate::KernelKind::Amx => {
                type $k = $crate::amx::Amx;
                Ok($body)
            }
            #[cfg(not(target_arch = "x86_64"))]
            other => Err($crate::KernelError::Unavailable {
                kind: other,
                reason: "not built for this architecture".into(),
            }),
        }
    };
}
pub(crate) use on_kernel;

#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod buffer;
mod ceiling;
mod detect;
mod driver;
mod error;
mod pack;
mod portable;
mod sgemm;
mod split;

pub use ceiling::{
    measure_ceiling, measure_read_bandwidth, Bandwidth, Ceiling, Unit, MIN_BANDWIDTH_BYTES,
};
pub use error::KernelError;
pub use pack::PackedWeight;
pub use sgemm::{f32_kernel_available, matmul_f32, PackedF32};
pub use split::{
    matmul_split_columns_on_this_thread, matmul_split_on_this_thread,
    matmul_split_strided_on_this_thread, Rounding, SplitWeight,
};

/// A bf16 GEMM implementation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum KernelKind {
    /// Intel AMX tiles (`TDPBF16PS`): Sapphire Rapids and later, Linux only.
    Amx,
    /// AVX-512 BF16 (`VDPBF16PS`): Cooper Lake, Sapphire Rapids, Zen 4 and later.
    Avx512Bf16,
    /// Plain Rust on widened bf16 values; runs everywhere.
    Portable,
}

impl KernelKind {
    /// Every kernel, best first.
    pub const ALL: [KernelKind; 3] = [
        KernelKind::Amx,
        KernelKind::Avx512Bf16,
        KernelKind::Portable,
    ];

    /// The stable name: `"amx"`, `"avx512_bf16"` or `"portable"`.
    pub fn as_str(self) -> &'static str {
        match self {
            KernelKind::Amx => "amx",
            KernelKind::Avx512Bf16 => "avx512_bf16",
            KernelKind::Portable => "portable",
        }
    }
}

impl std::fmt::Display for KernelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The fastest kernel that can run on this machine. The first call detects the CPU and, for AMX, asks
/// Linux for tile permission; later calls return the cached answer.
pub fn best_kernel() -> KernelKind {
    KernelKind::ALL
        .into_iter()
        .find(|k| kernel_available(*k).is_ok())
        .unwrap_or(KernelKind::Portable)
}

/// Every kernel that can run on this machine, best first; always ends with [`KernelKind::Portable`].
pub fn available_kernels() -> Vec<KernelKind> {
    KernelKind::ALL
        .into_iter()
        .filter(|k| kernel_available(*k).is_ok())
        .collect()
}

/// One line per kernel saying whether it can run here and, if not, why (missing CPU flag, XCR0 state,
/// refused AMX permission, architecture), then the kernel [`best_kernel`] picks.
pub fn detection_report() -> String {
    let mut report = String::new();
    for kind in KernelKind::ALL {
        let line = match kernel_available(kind) {
            Ok(()) => format!("{kind}: available"),
            Err(KernelError::Unavailable { reason, .. }) => {
                format!("{kind}: unavailable ({reason})")
            }
            Err(other) => format!("{kind}: unavailable ({other})"),
        };
        report.push_str(&line);
        if kind == KernelKind::Portable {
            report.push_str(portable_note());
        }
        report.push('\n');
    }
    report.push_str(&format!("best: {}", best_kernel()));
    report
}

#[cfg(target_arch = "x86_64")]
fn portable_note() -> &'static str {
    if detect::portable_has_avx2() {
        " (AVX2 build)"
    } else {
        " (baseline build)"
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn portable_note() -> &'static str {
    ""
}

/// `Ok(())` when `kind` can run here, else [`KernelError::Unavailable`] with the detection reason.
pub(crate) fn kernel_available(kind: KernelKind) -> Result<(), KernelError> {
    let found = match kind {
        KernelKind::Portable => return Ok(()),
        KernelKind::Amx => &detect::detection().amx,
        KernelKind::Avx512Bf16 => &detect::detection().avx512_bf16,
    };
    found
        .clone()
        .map_err(|reason| KernelError::Unavailable { kind, reason })
}

/// Checks that an activation of `a_len` and an output of `out_len` values fit an `m`-row product
/// against an `n × k` weight: [`KernelError::Dimension`] when `m × k` or `m × n` overflows,
/// [`KernelError::ActivationLength`] / [`KernelError::OutputLength`] on a mismatch.
pub(crate) fn check_lengths(
    a_len: usize,
    out_len: usize,
    m: usize,
    n: usize,
    k: usize,
) -> Result<(), KernelError> {
    let expected_a = m.checked_mul(k).ok_or_else(|| rows_overflow(m, k))?;
    if a_len != expected_a {
        return Err(KernelError::ActivationLength {
            m,
            k,
            expected: expected_a,
            actual: a_len,
        });
    }
    check_output(out_len, m, n)
}

/// Checks that an output of `out_len` values is `m × n`.
pub(crate) fn check_output(out_len: usize, m: usize, n: usize) -> Result<(), KernelError> {
    let expected = m.checked_mul(n).ok_or_else(|| rows_overflow(m, n))?;
    if out_len != expected {
        return Err(KernelError::OutputLength {
            m,
            n,
            expected,
            actual: out_len,
        });
    }
    Ok(())
}

/// `m` rows of `per_row` values overflow.
pub(crate) fn rows_overflow(m: usize, per_row: usize) -> KernelError {
    KernelError::Dimension {
        name: "m",
        value: m,
        min: 0,
        max: usize::MAX / per_row.max(1),
    }
}

/// `out[m×n] = bf16(a)[m×k] · bf16(W)ᵀ (+ bias)` (row-major, f32), added to `out` instead when
/// `accumulate`, with f32 accumulation, on the kernel `w.kind()`. A weight with a bias
/// ([`PackedWeight::with_bias`]) starts each sum from it; accumulating, the bias is added to `out`
/// first.
///
/// `a` is row-major `[m × k]` f32 and is rounded to bf16 (round-to-nearest-even, as torch autocast
/// casts) block by block inside the kernel; it is never copied whole. `m = 0` is a no-op.
///
/// Errors: [`KernelError::ActivationLength`] when `a.len() != m × k`, [`KernelError::OutputLength`]
/// when `out.len() != m × n`, [`KernelError::Dimension`] when `m × k` or `m × n` overflows,
/// [`KernelError::Unavailable`] when `w.kind()` cannot run on this machine. `out` is untouched on error.
pub fn matmul_bf16(
    a: &[f32],
    m: usize,
    w: &PackedWeight,
    out: &mut [f32],
    accumulate: bool,
) -> Result<(), KernelError> {
    let (n, k) = (w.n(), w.k());
    check_lengths(a.len(), out.len(), m, n, k)?;
    kernel_available(w.kind())?;
    if m == 0 {
        return Ok(());
    }
    if let (true, Some(bias)) = (accumulate, w.bias()) {
        for row in out.chunks_exact_mut(n) {
            for (o, b) in row.iter_mut().zip(bias) {
                *o += b;
            }
        }
    }
    // SAFETY: `kernel_available` passed just above for this kind (for AMX that includes the Linux
    // tile permission); lengths were checked against m, n, k.
    on_kernel!(w.kind(), K => unsafe { driver::run::<K>(a, m, w, out, accumulate) })
}
