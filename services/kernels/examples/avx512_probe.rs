//! Ceilings of this core's AVX-512 units, for reasoning about the AVX-512 BF16 kernel on machines
//! without AMX (the AMX tile unit has `amx_probe`).
//!
//! Run: `cargo run --release -p vla-kernels --example avx512_probe`
//!
//! Every case is a tight loop in assembly, so that no accumulator is spilled (the compiler spills
//! an array of 24 `__m512` accumulators written with intrinsics, and the loop then measures the
//! stack):
//! - `VDPBF16PS` into 24 independent accumulators with register operands: the core's bf16 ceiling.
//!   `VFMADD231PS` the same way: its f32 ceiling (the packed f32 kernel's). Both are the library's
//!   own measurement, [`vla_kernels::measure_ceiling`], which `vla-mesh bench` runs too.
//! - The bf16 kernel's 6 × 4 register block as the kernel runs it: per pair of k, four 64-byte
//!   loads of W (one per 16-column strip) and six 32-bit broadcasts of A feed 24 `VDPBF16PS`. The 24
//!   accumulators are loaded before and stored after every 128 pairs, one of the kernel's k blocks.
//!   W comes from L1 (one 32 KiB slice, reused) or streams from L2 (a new slice each call, over
//!   512 KiB); A stays in L1.
//! - The ceiling and the block on both cores at once, one thread each: whether the cores keep their
//!   rate when both are busy (shared units, a shared clock or a busy host show up here).
//! - `VPDPBUSD` (AVX-512 VNNI, u8 × s8 into i32) the same way as the bf16 ceiling, its 128
//!   integer operations per instruction counted as FLOPs: the ceiling an int8 (W8A8) path would
//!   have. BENCHMARKS.md (nineteenth round) says why there is none.
//!
//! Each line prints GFLOP/s per core and its ratio to the first line, measured in the same run.
//! Compare the kernel's own single-thread rate: `RAYON_NUM_THREADS=1 gemm_bench`.

#[cfg(target_arch = "x86_64")]
fn main() {
    use std::time::Instant;
    use vla_kernels::{measure_ceiling, KernelKind, Unit};

    if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")) {
        println!("avx512_probe: this CPU lacks AVX-512F or AVX-512 BF16");
        return;
    }
    let dot = Unit::Bf16(KernelKind::Avx512Bf16);
    let cases = [
        ("VDPBF16PS, registers only", Case::Ceiling(dot), 1),
        (
            "VFMADD231PS (f32), registers only",
            Case::Ceiling(Unit::F32Fma),
            1,
        ),
        (
            "6 x 4 block, A and W from L1",
            Case::Block { w_bytes: 32 << 10 },
            1,
        ),
        (
            "6 x 4 block, W streaming from L2 (512 KiB)",
            Case::Block { w_bytes: 512 << 10 },
            1,
        ),
        (
            "VDPBF16PS, registers only, both cores",
            Case::Ceiling(dot),
            2,
        ),
        (
            "6 x 4 block, A and W from L1, both cores",
            Case::Block { w_bytes: 32 << 10 },
            2,
        ),
        ("VPDPBUSD (int8), registers only", Case::Int8Dot, 1),
    ];
    let mut first = None;
    for (name, case, threads) in cases {
        let gflops = match case {
            // The library's measurement: best of three runs, all threads at once.
            Case::Ceiling(unit) => match measure_ceiling(unit, threads) {
                Ok(c) => c.gflops_per_thread(),
                Err(e) => {
                    println!("{name:>46}: {e}");
                    continue;
                }
            },
            Case::Block { w_bytes } => {
                // Best of three runs; with two threads, a run lasts until both are done.
                let secs = (0..3)
                    .map(|_| {
                        let start = Instant::now();
                        std::thread::scope(|scope| {
                            for _ in 0..threads {
                                // SAFETY: AVX-512F and AVX-512 BF16 were detected above.
                                scope.spawn(move || unsafe { probe::block(w_bytes) });
                            }
                        });
                        start.elapsed().as_secs_f64()
                    })
                    .fold(f64::INFINITY, f64::min);
                probe::BLOCK_FLOPS / secs / 1e9
            }
            Case::Int8Dot if !is_x86_feature_detected!("avx512vnni") => {
                println!("{name:>46}: this CPU lacks AVX-512 VNNI");
                continue;
            }
            Case::Int8Dot => {
                let secs = (0..3)
                    // SAFETY: AVX-512F and AVX-512 VNNI were detected above.
                    .map(|_| unsafe { probe::int8_dot() })
                    .fold(f64::INFINITY, f64::min);
                probe::INT8_DOT_OPS / secs / 1e9
            }
        };
        let base = *first.get_or_insert(gflops);
        println!(
            "{name:>46}: {gflops:6.1} GFLOP/s per core  ({:.2} of the first line)",
            gflops / base
        );
    }
}

#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
enum Case {
    /// An instruction alone on register operands ([`vla_kernels::measure_ceiling`]).
    Ceiling(vla_kernels::Unit),
    /// The register block with W cycling through `w_bytes` (whole 32 KiB slices).
    Block { w_bytes: usize },
    /// `VPDPBUSD` alone on register operands.
    Int8Dot,
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("avx512_probe: AVX-512 exists only on x86_64");
}

#[cfg(target_arch = "x86_64")]
#[path = "support/lines.rs"]
mod lines;

#[cfg(target_arch = "x86_64")]
mod probe {
    use super::lines::Lines;
    use std::arch::asm;

    /// Calls of the register block, each 128 pairs of k.
    const BLOCK_CALLS: u64 = 1 << 16;
    /// Pairs of k per call: the kernel's k block of 256.
    const PAIRS: usize = 128;
    /// Bytes of one pair of k across one strip: 16 columns × 2 bf16.
    const PAIR_BYTES: usize = 64;

    /// Floating-point operations of one thread's [`block`]: 24 `VDPBF16PS` per pair, each 16
    /// lanes × 2 pairs × 2 operations.
    pub const BLOCK_FLOPS: f64 = (BLOCK_CALLS * PAIRS as u64 * 24 * 64) as f64;

    /// Rounds of [`int8_dot`], each 24 `VPDPBUSD`.
    const INT8_ROUNDS: u64 = 1 << 22;

    /// Integer operations of [`int8_dot`]: 24 `VPDPBUSD` per round, each 16 lanes × 4 byte
    /// products × 2 operations.
    pub const INT8_DOT_OPS: f64 = (INT8_ROUNDS * 24 * 128) as f64;

    /// Seconds for [`INT8_ROUNDS`] rounds of 24 independent `VPDPBUSD` on register operands (as
    /// [`vla_kernels::measure_ceiling`] times `VDPBF16PS`).
    ///
    /// # Safety
    /// The CPU must have AVX-512F and AVX-512 VNNI.
    #[target_feature(enable = "avx512f,avx512vnni")]
    pub unsafe fn int8_dot() -> f64 {
        let start = std::time::Instant::now();
        // SAFETY: registers only; zmm0-23 accumulate, zmm24/25 are the operands.
        unsafe {
            asm!(
                "vpxord zmm24, zmm24, zmm24",
                "vpternlogd zmm25, zmm25, zmm25, 0xff",
                "2:",
                "vpdpbusd zmm0, zmm24, zmm25", "vpdpbusd zmm1, zmm24, zmm25",
                "vpdpbusd zmm2, zmm24, zmm25", "vpdpbusd zmm3, zmm24, zmm25",
                "vpdpbusd zmm4, zmm24, zmm25", "vpdpbusd zmm5, zmm24, zmm25",
                "vpdpbusd zmm6, zmm24, zmm25", "vpdpbusd zmm7, zmm24, zmm25",
                "vpdpbusd zmm8, zmm24, zmm25", "vpdpbusd zmm9, zmm24, zmm25",
                "vpdpbusd zmm10, zmm24, zmm25", "vpdpbusd zmm11, zmm24, zmm25",
                "vpdpbusd zmm12, zmm24, zmm25", "vpdpbusd zmm13, zmm24, zmm25",
                "vpdpbusd zmm14, zmm24, zmm25", "vpdpbusd zmm15, zmm24, zmm25",
                "vpdpbusd zmm16, zmm24, zmm25", "vpdpbusd zmm17, zmm24, zmm25",
                "vpdpbusd zmm18, zmm24, zmm25", "vpdpbusd zmm19, zmm24, zmm25",
                "vpdpbusd zmm20, zmm24, zmm25", "vpdpbusd zmm21, zmm24, zmm25",
                "vpdpbusd zmm22, zmm24, zmm25", "vpdpbusd zmm23, zmm24, zmm25",
                "dec rcx",
                "jnz 2b",
                inout("rcx") INT8_ROUNDS => _,
                clobber_abi("C"),
                options(nostack, nomem),
            )
        };
        start.elapsed().as_secs_f64()
    }

    /// [`BLOCK_CALLS`] calls of the 6 × 4 block over [`PAIRS`] pairs each, W's slice advancing
    /// through `w_bytes` from call to call.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and AVX-512 BF16.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn block(w_bytes: usize) {
        let slice = 4 * PAIRS * PAIR_BYTES;
        let slices = (w_bytes / slice).max(1);
        let w = Lines::new(slices * slice);
        // A: 6 rows of PAIRS pairs (4 bytes each), row stride lda.
        let lda = PAIRS * 4;
        let a = Lines::new(6 * lda);
        let mut c = Lines::new(24 * 64);
        for call in 0..BLOCK_CALLS {
            // Strip s of the slice at s · strip_stride, as the kernel's packed strips.
            let w_slice = w.at((call as usize % slices) * slice);
            let strip_stride = PAIRS * PAIR_BYTES;
            // SAFETY: per pair p < PAIRS the loads read W at p·64 + s·strip_stride (s < 4, 64
            // bytes) inside the slice, and A at r·lda + 4p (r < 6, 4 bytes) inside `a`; C's 24
            // vectors are the 1536 bytes of `c`.
            unsafe {
                asm!(
                    "vmovups zmm0, [{c}]", "vmovups zmm1, [{c} + 64]", "vmovups zmm2, [{c} + 128]",
                    "vmovups zmm3, [{c} + 192]", "vmovups zmm4, [{c} + 256]", "vmovups zmm5, [{c} + 320]",
                    "vmovups zmm6, [{c} + 384]", "vmovups zmm7, [{c} + 448]", "vmovups zmm8, [{c} + 512]",
                    "vmovups zmm9, [{c} + 576]", "vmovups zmm10, [{c} + 640]", "vmovups zmm11, [{c} + 704]",
                    "vmovups zmm12, [{c} + 768]", "vmovups zmm13, [{c} + 832]", "vmovups zmm14, [{c} + 896]",
                    "vmovups zmm15, [{c} + 960]", "vmovups zmm16, [{c} + 1024]", "vmovups zmm17, [{c} + 1088]",
                    "vmovups zmm18, [{c} + 1152]", "vmovups zmm19, [{c} + 1216]", "vmovups zmm20, [{c} + 1280]",
                    "vmovups zmm21, [{c} + 1344]", "vmovups zmm22, [{c} + 1408]", "vmovups zmm23, [{c} + 1472]",
                    "2:",
                    "vmovups zmm24, [rdi]",
                    "vmovups zmm25, [rdi + {ws}]",
                    "vmovups zmm26, [rdi + {ws}*2]",
                    "vmovups zmm27, [rdi + {ws3}]",
                    "vpbroadcastd zmm28, [rsi]",
                    "vdpbf16ps zmm0, zmm28, zmm24", "vdpbf16ps zmm1, zmm28, zmm25",
                    "vdpbf16ps zmm2, zmm28, zmm26", "vdpbf16ps zmm3, zmm28, zmm27",
                    "vpbroadcastd zmm29, [rsi + {lda}]",
                    "vdpbf16ps zmm4, zmm29, zmm24", "vdpbf16ps zmm5, zmm29, zmm25",
                    "vdpbf16ps zmm6, zmm29, zmm26", "vdpbf16ps zmm7, zmm29, zmm27",
                    "vpbroadcastd zmm28, [rsi + {lda}*2]",
                    "vdpbf16ps zmm8, zmm28, zmm24", "vdpbf16ps zmm9, zmm28, zmm25",
                    "vdpbf16ps zmm10, zmm28, zmm26", "vdpbf16ps zmm11, zmm28, zmm27",
                    "vpbroadcastd zmm29, [rsi + {lda3}]",
                    "vdpbf16ps zmm12, zmm29, zmm24", "vdpbf16ps zmm13, zmm29, zmm25",
                    "vdpbf16ps zmm14, zmm29, zmm26", "vdpbf16ps zmm15, zmm29, zmm27",
                    "vpbroadcastd zmm28, [rsi + {lda}*4]",
                    "vdpbf16ps zmm16, zmm28, zmm24", "vdpbf16ps zmm17, zmm28, zmm25",
                    "vdpbf16ps zmm18, zmm28, zmm26", "vdpbf16ps zmm19, zmm28, zmm27",
                    "vpbroadcastd zmm29, [rsi + {lda5}]",
                    "vdpbf16ps zmm20, zmm29, zmm24", "vdpbf16ps zmm21, zmm29, zmm25",
                    "vdpbf16ps zmm22, zmm29, zmm26", "vdpbf16ps zmm23, zmm29, zmm27",
                    "add rsi, 4",
                    "add rdi, 64",
                    "dec rcx",
                    "jnz 2b",
                    "vmovups [{c}], zmm0", "vmovups [{c} + 64], zmm1", "vmovups [{c} + 128], zmm2",
                    "vmovups [{c} + 192], zmm3", "vmovups [{c} + 256], zmm4", "vmovups [{c} + 320], zmm5",
                    "vmovups [{c} + 384], zmm6", "vmovups [{c} + 448], zmm7", "vmovups [{c} + 512], zmm8",
                    "vmovups [{c} + 576], zmm9", "vmovups [{c} + 640], zmm10", "vmovups [{c} + 704], zmm11",
                    "vmovups [{c} + 768], zmm12", "vmovups [{c} + 832], zmm13", "vmovups [{c} + 896], zmm14",
                    "vmovups [{c} + 960], zmm15", "vmovups [{c} + 1024], zmm16", "vmovups [{c} + 1088], zmm17",
                    "vmovups [{c} + 1152], zmm18", "vmovups [{c} + 1216], zmm19", "vmovups [{c} + 1280], zmm20",
                    "vmovups [{c} + 1344], zmm21", "vmovups [{c} + 1408], zmm22", "vmovups [{c} + 1472], zmm23",
                    inout("rsi") a.at(0) => _,
                    inout("rdi") w_slice => _,
                    inout("rcx") PAIRS => _,
                    c = in(reg) c.at_mut(0),
                    lda = in(reg) lda,
                    lda3 = in(reg) 3 * lda,
                    lda5 = in(reg) 5 * lda,
                    ws = in(reg) strip_stride,
                    ws3 = in(reg) 3 * strip_stride,
                    clobber_abi("C"),
                    options(nostack),
                )
            };
        }
    }
}
