//! The ceilings of this machine, measured now: the rate of its dot-product or FMA instruction
//! alone on register operands, and the rate at which it reads memory, on as many threads as
//! asked.
//!
//! Owns [`measure_ceiling`] and [`measure_read_bandwidth`]. In: a [`Unit`] (a bf16 kernel's
//! instruction, or the f32 FMA) or a buffer size, and a thread count. Out: a [`Ceiling`] in
//! GFLOP/s, a [`Bandwidth`] in GB/s. A product cannot beat the first, nor read its weights faster
//! than the second, so a stage's GFLOP/s over the ceiling says how much of the CPU it uses, and
//! the longer of its FLOPs at the ceiling and its weight reads at the bandwidth is the shortest
//! the stage can take (a roofline). Both hold while the host's clock moves (it
//! did, by 1.4×, within minutes on the machine of BENCHMARKS.md's fifteenth round) as long as
//! the ceiling is measured in the same run; `vla-mesh bench` does that.
//!
//! The loops are in assembly: written with intrinsics, an array of 24 `__m512` accumulators is
//! spilled to the stack and the loop measures the stack. Each thread runs independent chains
//! (24 accumulators for the vector units, four C tiles for AMX), enough to hide every latency.
//! The operands are registers or tiles only, so the loops measure the unit and never memory;
//! the kernels' probes (`examples/avx512_probe.rs`, `examples/amx_probe.rs`) add their memory
//! traffic.

use std::time::Instant;

use crate::{KernelError, KernelKind};

/// An instruction whose rate bounds a precision's products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    /// The bf16 dot product a kernel runs on: `TDPBF16PS` for [`KernelKind::Amx`],
    /// `VDPBF16PS` for [`KernelKind::Avx512Bf16`]. The portable kernel has no such unit.
    Bf16(KernelKind),
    /// `VFMADD231PS` on 512-bit registers: what the f32 kernel ([`crate::matmul_f32`]) runs on.
    F32Fma,
}

impl Unit {
    /// The instruction measured.
    pub fn instruction(self) -> &'static str {
        match self {
            Unit::Bf16(KernelKind::Amx) => "TDPBF16PS",
            Unit::Bf16(KernelKind::Avx512Bf16) => "VDPBF16PS",
            Unit::Bf16(KernelKind::Portable) => "none",
            Unit::F32Fma => "VFMADD231PS",
        }
    }
}

impl std::fmt::Display for Unit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Unit::Bf16(KernelKind::Portable) => f.write_str("bf16 (portable)"),
            Unit::Bf16(kind) => write!(f, "bf16 ({}, {kind})", self.instruction()),
            Unit::F32Fma => write!(f, "f32 ({})", self.instruction()),
        }
    }
}

/// A measured ceiling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ceiling {
    /// What was measured.
    pub unit: Unit,
    /// Threads that ran the loop at once, one per core the OS gave them.
    pub threads: usize,
    /// GFLOP/s of all threads together (a multiply-add counts as two operations).
    pub gflops: f64,
}

impl Ceiling {
    /// GFLOP/s per thread.
    pub fn gflops_per_thread(&self) -> f64 {
        self.gflops / self.threads as f64
    }
}

/// Most threads [`measure_ceiling`] and [`measure_read_bandwidth`] start.
const MAX_THREADS: usize = 1024;

/// Runs `unit`'s loop on `threads` threads at once, best of three runs of about 25 ms each, and
/// returns their combined rate.
///
/// Errors: [`KernelError::Dimension`] for `threads` outside `1..=1024`;
/// [`KernelError::Unavailable`] when the unit's kernel cannot run here (for AMX that includes
/// the Linux tile permission); [`KernelError::NoCeiling`] for the portable kernel, which has no
/// dot-product instruction, or when the threads cannot be started;
/// [`KernelError::F32Unavailable`] for the FMA without AVX-512F.
pub fn measure_ceiling(unit: Unit, threads: usize) -> Result<Ceiling, KernelError> {
    check_threads(threads)?;
    let (run, flops_per_thread) = loops::for_unit(unit)?;
    let seconds = fastest_of_three(threads, |_| run()).map_err(|e| KernelError::NoCeiling {
        unit: unit.to_string(),
        reason: format!("could not start {threads} threads: {e}"),
    })?;
    Ok(Ceiling {
        unit,
        threads,
        gflops: flops_per_thread * threads as f64 / seconds.max(1e-9) / 1e9,
    })
}

/// A measured memory read rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bandwidth {
    /// Threads that read at once, each its own contiguous share.
    pub threads: usize,
    /// Bytes read per pass, all threads together.
    pub bytes: usize,
    /// GB/s (10⁹ bytes) of all threads together.
    pub gb_per_s: f64,
}

/// Smallest buffer [`measure_read_bandwidth`] takes: 256 MiB, eight times the largest L3 cache
/// of the machines this ran on, so that the reads come from memory.
pub const MIN_BANDWIDTH_BYTES: usize = 256 << 20;
/// Largest buffer [`measure_read_bandwidth`] allocates.
const MAX_BANDWIDTH_BYTES: usize = 16 << 30;

/// Writes a buffer of `bytes` (every page, so none maps to the kernel's shared zero page), then
/// reads it on `threads` threads at once, each summing its own contiguous share, best of three
/// passes; the buffer is freed before returning.
///
/// Plain Rust: a sum of `u64` words is vectorised by the compiler, and even 16-byte loads at two
/// per cycle outrun any memory a core can reach, so no assembly is needed here.
///
/// Errors: [`KernelError::Dimension`] for `threads` outside `1..=1024` or `bytes` outside
/// [`MIN_BANDWIDTH_BYTES`] to 16 GiB; [`KernelError::NoCeiling`] when the buffer cannot be
/// allocated or the threads cannot be started.
pub fn measure_read_bandwidth(bytes: usize, threads: usize) -> Result<Bandwidth, KernelError> {
    check_threads(threads)?;
    if !(MIN_BANDWIDTH_BYTES..=MAX_BANDWIDTH_BYTES).contains(&bytes) {
        return Err(KernelError::Dimension {
            name: "bytes",
            value: bytes,
            min: MIN_BANDWIDTH_BYTES,
            max: MAX_BANDWIDTH_BYTES,
        });
    }
    let refused = |reason: String| KernelError::NoCeiling {
        unit: "memory reads".into(),
        reason,
    };
    let words = bytes / 8;
    let mut buffer: Vec<u64> = Vec::new();
    buffer
        .try_reserve_exact(words)
        .map_err(|e| refused(format!("could not allocate {bytes} bytes: {e}")))?;
    buffer.extend((0..words as u64).map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
    let share = words.div_ceil(threads);
    let seconds = fastest_of_three(threads, |i| {
        let chunk = &buffer[(i * share).min(words)..((i + 1) * share).min(words)];
        std::hint::black_box(chunk.iter().fold(0u64, |a, &w| a.wrapping_add(w)));
    })
    .map_err(|e| refused(format!("could not start {threads} threads: {e}")))?;
    Ok(Bandwidth {
        threads,
        bytes: words * 8,
        gb_per_s: (words * 8) as f64 / seconds.max(1e-9) / 1e9,
    })
}

/// Runs `job(i)` for `i` in `0..threads`, each on a thread of its own and all at once, three
/// times; returns the shortest of the three wall times, in seconds.
fn fastest_of_three(threads: usize, job: impl Fn(usize) + Sync) -> std::io::Result<f64> {
    let job = &job;
    let mut seconds = f64::INFINITY;
    for _ in 0..3 {
        let start = Instant::now();
        std::thread::scope(|scope| {
            (0..threads).try_for_each(|i| {
                std::thread::Builder::new()
                    .name("vla-ceiling".into())
                    .spawn_scoped(scope, move || job(i))
                    .map(drop)
            })
        })?;
        seconds = seconds.min(start.elapsed().as_secs_f64());
    }
    Ok(seconds)
}

fn check_threads(threads: usize) -> Result<(), KernelError> {
    if (1..=MAX_THREADS).contains(&threads) {
        Ok(())
    } else {
        Err(KernelError::Dimension {
            name: "threads",
            value: threads,
            min: 1,
            max: MAX_THREADS,
        })
    }
}

#[cfg(target_arch = "x86_64")]
mod loops {
    use super::Unit;
    use crate::amx::TileConfig;
    use crate::{kernel_available, KernelError, KernelKind};
    use std::arch::asm;

    /// Iterations of a vector loop: 24 instructions each, about 25 ms at two per cycle and 4 GHz.
    const VECTOR_ITERATIONS: u64 = 1 << 23;
    /// Iterations of the AMX loop: four `TDPBF16PS` each, about 25 ms at 2.7 TFLOP/s.
    const TILE_ITERATIONS: u64 = 1 << 20;

    /// One thread's run of `unit`'s loop and the FLOPs it does, once the unit may run here.
    pub(super) fn for_unit(unit: Unit) -> Result<(fn(), f64), KernelError> {
        match unit {
            Unit::Bf16(KernelKind::Portable) => Err(KernelError::NoCeiling {
                unit: unit.to_string(),
                reason: "the portable kernel multiplies widened f32 values, not bf16 pairs".into(),
            }),
            Unit::Bf16(kind) => {
                kernel_available(kind)?;
                let run: fn() = match kind {
                    // SAFETY: AMX detection passed (with the tile permission), and the loop
                    // configures the tiles itself.
                    KernelKind::Amx => || unsafe { tile_dot() },
                    // SAFETY: AVX-512 BF16 detection passed.
                    _ => || unsafe { vector_dot() },
                };
                Ok((run, flops(unit)))
            }
            Unit::F32Fma => {
                if !crate::f32_kernel_available() {
                    return Err(KernelError::F32Unavailable);
                }
                // SAFETY: AVX-512F detected just above.
                Ok((|| unsafe { vector_fma() }, flops(unit)))
            }
        }
    }

    /// FLOPs of one thread's run.
    fn flops(unit: Unit) -> f64 {
        match unit {
            // 4 tiles × 16 × 16 outputs × 32 products × 2 operations.
            Unit::Bf16(KernelKind::Amx) => (TILE_ITERATIONS * 4 * 16 * 16 * 32 * 2) as f64,
            // 24 × 16 lanes × 2 pairs × 2 operations.
            Unit::Bf16(_) => (VECTOR_ITERATIONS * 24 * 16 * 2 * 2) as f64,
            // 24 × 16 lanes × 2 operations.
            Unit::F32Fma => (VECTOR_ITERATIONS * 24 * 16 * 2) as f64,
        }
    }

    /// 24 independent `INSN zmm_i, zmm30, zmm31` per iteration, accumulators zeroed first, the
    /// operands bf16 1.0 in both halves of every lane (as f32 1.0039: finite, never subnormal).
    macro_rules! vector_loop {
        ($insn:literal) => {
            asm!(
                "vpbroadcastd zmm30, {one:e}",
                "vpbroadcastd zmm31, {one:e}",
                "vpxord zmm0, zmm0, zmm0", "vpxord zmm1, zmm1, zmm1", "vpxord zmm2, zmm2, zmm2",
                "vpxord zmm3, zmm3, zmm3", "vpxord zmm4, zmm4, zmm4", "vpxord zmm5, zmm5, zmm5",
                "vpxord zmm6, zmm6, zmm6", "vpxord zmm7, zmm7, zmm7", "vpxord zmm8, zmm8, zmm8",
                "vpxord zmm9, zmm9, zmm9", "vpxord zmm10, zmm10, zmm10", "vpxord zmm11, zmm11, zmm11",
                "vpxord zmm12, zmm12, zmm12", "vpxord zmm13, zmm13, zmm13", "vpxord zmm14, zmm14, zmm14",
                "vpxord zmm15, zmm15, zmm15", "vpxord zmm16, zmm16, zmm16", "vpxord zmm17, zmm17, zmm17",
                "vpxord zmm18, zmm18, zmm18", "vpxord zmm19, zmm19, zmm19", "vpxord zmm20, zmm20, zmm20",
                "vpxord zmm21, zmm21, zmm21", "vpxord zmm22, zmm22, zmm22", "vpxord zmm23, zmm23, zmm23",
                "2:",
                concat!($insn, " zmm0, zmm30, zmm31"), concat!($insn, " zmm1, zmm30, zmm31"),
                concat!($insn, " zmm2, zmm30, zmm31"), concat!($insn, " zmm3, zmm30, zmm31"),
                concat!($insn, " zmm4, zmm30, zmm31"), concat!($insn, " zmm5, zmm30, zmm31"),
                concat!($insn, " zmm6, zmm30, zmm31"), concat!($insn, " zmm7, zmm30, zmm31"),
                concat!($insn, " zmm8, zmm30, zmm31"), concat!($insn, " zmm9, zmm30, zmm31"),
                concat!($insn, " zmm10, zmm30, zmm31"), concat!($insn, " zmm11, zmm30, zmm31"),
                concat!($insn, " zmm12, zmm30, zmm31"), concat!($insn, " zmm13, zmm30, zmm31"),
                concat!($insn, " zmm14, zmm30, zmm31"), concat!($insn, " zmm15, zmm30, zmm31"),
                concat!($insn, " zmm16, zmm30, zmm31"), concat!($insn, " zmm17, zmm30, zmm31"),
                concat!($insn, " zmm18, zmm30, zmm31"), concat!($insn, " zmm19, zmm30, zmm31"),
                concat!($insn, " zmm20, zmm30, zmm31"), concat!($insn, " zmm21, zmm30, zmm31"),
                concat!($insn, " zmm22, zmm30, zmm31"), concat!($insn, " zmm23, zmm30, zmm31"),
                "dec rcx",
                "jnz 2b",
                one = in(reg) 0x3f80_3f80u32,
                // clobber_abi needs every register it names that carries a value to be an
                // explicit output, hence rcx by name.
                inout("rcx") VECTOR_ITERATIONS => _,
                clobber_abi("C"),
                options(nostack, nomem),
            )
        };
    }

    /// # Safety
    /// AVX-512F and AVX-512 BF16 available.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn vector_dot() {
        // SAFETY: register operands only; the features are the caller's promise.
        unsafe { vector_loop!("vdpbf16ps") }
    }

    /// # Safety
    /// AVX-512F available.
    #[target_feature(enable = "avx512f")]
    unsafe fn vector_fma() {
        // SAFETY: as above.
        unsafe { vector_loop!("vfmadd231ps") }
    }

    /// Four C tiles (tmm0..4) accumulating the products of A tiles tmm4, tmm5 and B tiles tmm6,
    /// tmm7, all zero: the kernel's 2 × 2 register block without its loads.
    ///
    /// # Safety
    /// AMX usable on this thread (detection passed, which includes the Linux permission).
    unsafe fn tile_dot() {
        let cfg = TileConfig::full_tiles();
        // SAFETY: a valid, aligned palette-1 configuration; tiles are zeroed before use and
        // released after; the dot products touch no memory.
        unsafe {
            asm!("ldtilecfg [{c}]", c = in(reg) &cfg as *const TileConfig, options(nostack, readonly));
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "tilezero tmm4",
                "tilezero tmm5",
                "tilezero tmm6",
                "tilezero tmm7",
                options(nostack, nomem)
            );
            asm!(
                "2:",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "dec {n}",
                "jnz 2b",
                n = inout(reg) TILE_ITERATIONS => _,
                options(nostack, nomem),
            );
            asm!("tilerelease", options(nostack, nomem));
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod loops {
    use super::Unit;
    use crate::{KernelError, KernelKind};

    pub(super) fn for_unit(unit: Unit) -> Result<(fn(), f64), KernelError> {
        Err(match unit {
            Unit::F32Fma => KernelError::F32Unavailable,
            Unit::Bf16(KernelKind::Portable) => KernelError::NoCeiling {
                unit: unit.to_string(),
                reason: "the portable kernel multiplies widened f32 values, not bf16 pairs".into(),
            },
            Unit::Bf16(kind) => KernelError::Unavailable {
                kind,
                reason: "not built for this architecture".into(),
            },
        })
    }
}
