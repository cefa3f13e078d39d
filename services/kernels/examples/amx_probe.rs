//! Ceilings of the AMX tile unit on this core, for reasoning about the AMX kernel.
//!
//! Run: `cargo run --release -p vla-kernels --example amx_probe`
//!
//! Times the kernel's 2 × 2 register block (four C tiles, two A and two B tiles, four
//! `TDPBF16PS` per k step) in a tight single-thread loop under conditions the real kernel meets:
//! no operand loads at all, A and B from L1, B streaming from L2, both from L2, and the four C
//! tiles stored and reloaded every `c` k steps (the kernel's k blocks switch C every 8). Every
//! line prints TFLOP/s and its ratio to the first (no loads), measured in the same run.
//!
//! The buffers are filled with a byte pattern: memory that is allocated zeroed and never written
//! maps every page to the kernel's single zero page, which turns each "L2 stream" into L1 hits
//! (a first version of this probe measured nearly no cost for L2 operands that way).

#[cfg(target_arch = "x86_64")]
fn main() {
    use std::time::Instant;
    use vla_kernels::{available_kernels, detection_report, KernelKind};

    // Detection also asks Linux for the tile-data permission; without it tile ops raise SIGILL.
    if !available_kernels().contains(&KernelKind::Amx) {
        println!("AMX is not available here:\n{}", detection_report());
        return;
    }
    let steps: u64 = 1 << 21;
    let cases = [
        ("no operand loads", 0, 0, 0),
        ("A, B from L1 (16 KiB each)", 16, 16, 0),
        ("A from L1, B streaming from L2 (256 KiB)", 16, 256, 0),
        ("A and B streaming from L2 (176 + 256 KiB)", 176, 256, 0),
        (
            "A L1, B L2, C stored and reloaded every 8 steps",
            16,
            256,
            8,
        ),
        ("A L1, B L2, C every 16 steps", 16, 256, 16),
        (
            "A, B L2, C every 88 steps (full depth, k = 2816)",
            176,
            256,
            88,
        ),
    ];
    let mut first = None;
    for (name, a_kib, b_kib, c_every) in cases {
        // Best of three runs.
        let secs = (0..3)
            .map(|_| {
                let start = Instant::now();
                // SAFETY: AMX detection passed (above), and `probe` configures the tiles itself.
                unsafe { probe::run(a_kib << 10, b_kib << 10, c_every, steps) };
                start.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min);
        // 4 TDPBF16PS per step, each 16 × 16 × 32 multiply-adds.
        let tflops = (steps * 4 * 2 * 16 * 16 * 32) as f64 / secs / 1e12;
        let base = *first.get_or_insert(tflops);
        println!(
            "{name:>50}: {tflops:5.2} TFLOP/s  ({:.2} of no loads)",
            tflops / base
        );
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("amx_probe: AMX exists only on x86_64");
}

#[cfg(target_arch = "x86_64")]
#[path = "support/lines.rs"]
mod lines;

#[cfg(target_arch = "x86_64")]
mod probe {
    use super::lines::Lines;
    use std::arch::asm;

    /// Palette 1, tiles 0..8 all 16 rows × 64 bytes (the kernel's configuration).
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    /// `steps` k steps of the 2 × 2 block; A and B cycle through `a_bytes` / `b_bytes` (2 KiB
    /// per step each; 0: the same tiles, never reloaded), C switched every `c_every` steps.
    ///
    /// # Safety
    /// AMX must be usable by this thread (detection passed, permission granted).
    pub unsafe fn run(a_bytes: usize, b_bytes: usize, c_every: u64, steps: u64) {
        let mut cfg = TileConfig([0; 64]);
        cfg.0[0] = 1;
        for t in 0..8 {
            cfg.0[16 + 2 * t] = 64;
            cfg.0[48 + t] = 16;
        }
        let (a, b) = (Lines::new(a_bytes), Lines::new(b_bytes));
        let mut c = Lines::new(480 << 10);
        let (a_steps, b_steps) = ((a_bytes / 2048).max(1), (b_bytes / 2048).max(1));
        let stride = 64usize;
        // SAFETY (whole block): the configuration is valid and aligned; every tile load reads 16
        // rows of 64 bytes inside its buffer (offsets stay below the buffer's length), every
        // store writes inside `c`; the tile state is released at the end.
        unsafe {
            asm!("ldtilecfg [{c}]", c = in(reg) cfg.0.as_ptr(), options(nostack));
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "tilezero tmm4",
                "tilezero tmm5",
                "tilezero tmm6",
                "tilezero tmm7",
                options(nostack)
            );
            for i in 0..steps {
                if c_every > 0 && i % c_every == 0 {
                    let block = c.at_mut(((i / c_every) as usize * 4096) % (480 << 10));
                    asm!("tilestored [{p} + {s}*1], tmm0", "tilestored [{p} + {s}*1 + 1024], tmm1",
                         "tilestored [{p} + {s}*1 + 2048], tmm2", "tilestored [{p} + {s}*1 + 3072], tmm3",
                         "tileloadd tmm0, [{p} + {s}*1]", "tileloadd tmm1, [{p} + {s}*1 + 1024]",
                         "tileloadd tmm2, [{p} + {s}*1 + 2048]", "tileloadd tmm3, [{p} + {s}*1 + 3072]",
                         p = in(reg) block, s = in(reg) stride, options(nostack));
                }
                if a_bytes == 0 {
                    asm!(
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        options(nostack)
                    );
                } else {
                    let pa = a.at((i as usize % a_steps) * 2048);
                    let pb = b.at((i as usize % b_steps) * 2048);
                    asm!("tileloadd tmm4, [{a} + {s}*1]", "tileloadd tmm6, [{b} + {s}*1]",
                         "tdpbf16ps tmm0, tmm4, tmm6",
                         "tileloadd tmm7, [{b} + {s}*1 + 1024]", "tdpbf16ps tmm1, tmm4, tmm7",
                         "tileloadd tmm5, [{a} + {s}*1 + 1024]",
                         "tdpbf16ps tmm2, tmm5, tmm6", "tdpbf16ps tmm3, tmm5, tmm7",
                         a = in(reg) pa, b = in(reg) pb, s = in(reg) stride, options(nostack));
                }
            }
            asm!("tilerelease", options(nostack));
        }
    }
}
