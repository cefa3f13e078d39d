//! Ceilings of this core's AVX-512 units, for reasoning about the AVX-512 BF16 kernel on machines
//! without AMX (the AMX tile unit has `amx_probe`).
//!
//! Run: `cargo run --release -p vla-kernels --example avx512_probe`
//!
//! Every case is a tight loop in assembly, so that no accumulator is spilled (the compiler spills
//! an array of 24 `__m512` accumulators written with intrinsics, and the loop then measures the
//! stack):
//! - `VDPBF16PS` into 24 independent accumulators with register operands: the core's bf16 ceiling.
//!   `VFMADD231PS` the same way: its f32 ceiling (the packed f32 kernel's).
//! - The bf16 kernel's 6 × 4 register block as the kernel runs it: per pair of k, four 64-byte
//!   loads of W (one per 16-column strip) and six 32-bit broadcasts of A feed 24 `VDPBF16PS`. The 24
//!   accumulators are loaded before and stored after every 128 pairs, one of the kernel's k blocks.
//!   W comes from L1 (one 32 KiB slice, reused) or streams from L2 (a new slice each call, over
//!   512 KiB); A stays in L1.
//! - The ceiling and the block on both cores at once, one thread each: whether the cores keep their
//!   rate when both are busy (shared units, a shared clock or a busy host show up here).
//!
//! Each line prints GFLOP/s per core and its ratio to the first line, measured in the same run.
//! Compare the kernel's own single-thread rate: `RAYON_NUM_THREADS=1 gemm_bench`.

#[cfg(target_arch = "x86_64")]
fn main() {
    use std::time::Instant;

    if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")) {
        println!("avx512_probe: this CPU lacks AVX-512F or AVX-512 BF16");
        return;
    }
    let cases = [
        ("VDPBF16PS, registers only", probe::Case::DotPeak, 1),
        ("VFMADD231PS (f32), registers only", probe::Case::FmaPeak, 1),
        (
            "6 x 4 block, A and W from L1",
            probe::Case::Block { w_bytes: 32 << 10 },
            1,
        ),
        (
            "6 x 4 block, W streaming from L2 (512 KiB)",
            probe::Case::Block { w_bytes: 512 << 10 },
            1,
        ),
        (
            "VDPBF16PS, registers only, both cores",
            probe::Case::DotPeak,
            2,
        ),
        (
            "6 x 4 block, A and W from L1, both cores",
            probe::Case::Block { w_bytes: 32 << 10 },
            2,
        ),
    ];
    let mut first = None;
    for (name, case, threads) in cases {
        // Best of three runs; with two threads, a run lasts until both are done.
        let secs = (0..3)
            .map(|_| {
                let start = Instant::now();
                std::thread::scope(|scope| {
                    for _ in 0..threads {
                        // SAFETY: AVX-512F and AVX-512 BF16 were detected above.
                        scope.spawn(move || unsafe { probe::run(case) });
                    }
                });
                start.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min);
        let gflops = case.flops() / secs / 1e9;
        let base = *first.get_or_insert(gflops);
        println!(
            "{name:>46}: {gflops:6.1} GFLOP/s per core  ({:.2} of the first line)",
            gflops / base
        );
    }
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

    /// Loop iterations of the register-only cases (24 instructions each).
    const PEAK_ITERATIONS: u64 = 1 << 24;
    /// Calls of the register block, each 128 pairs of k.
    const BLOCK_CALLS: u64 = 1 << 16;
    /// Pairs of k per call: the kernel's k block of 256.
    const PAIRS: usize = 128;
    /// Bytes of one pair of k across one strip: 16 columns × 2 bf16.
    const PAIR_BYTES: usize = 64;

    #[derive(Clone, Copy)]
    pub enum Case {
        DotPeak,
        FmaPeak,
        /// The register block with W cycling through `w_bytes` (whole 32 KiB slices).
        Block {
            w_bytes: usize,
        },
    }

    impl Case {
        /// Floating-point operations of one thread's run.
        pub fn flops(self) -> f64 {
            match self {
                // 24 instructions × 16 lanes × 2 pairs × 2 operations (bf16); × 1 pair (f32).
                Case::DotPeak => (PEAK_ITERATIONS * 24 * 64) as f64,
                Case::FmaPeak => (PEAK_ITERATIONS * 24 * 32) as f64,
                Case::Block { .. } => (BLOCK_CALLS * PAIRS as u64 * 24 * 64) as f64,
            }
        }
    }

    /// 24 independent `INSN zmm_i, zmm30, zmm31` per iteration, accumulators zeroed first.
    macro_rules! peak {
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
                // bf16 1.0 in both halves of every lane (as f32: 1.0039).
                one = in(reg) 0x3f80_3f80u32,
                inout("rcx") PEAK_ITERATIONS => _,
                clobber_abi("C"),
                options(nostack, nomem),
            )
        };
    }

    /// Runs one thread's share of `case`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and AVX-512 BF16.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn run(case: Case) {
        // SAFETY: forwarded.
        unsafe {
            match case {
                Case::DotPeak => peak!("vdpbf16ps"),
                Case::FmaPeak => peak!("vfmadd231ps"),
                Case::Block { w_bytes } => block(w_bytes),
            }
        }
    }

    /// [`BLOCK_CALLS`] calls of the 6 × 4 block over [`PAIRS`] pairs each, W's slice advancing
    /// through `w_bytes` from call to call.
    ///
    /// # Safety
    /// As [`run`].
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn block(w_bytes: usize) {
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
