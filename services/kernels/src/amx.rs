//! The AMX kernel: `TDPBF16PS` on 16×64-byte tiles (Sapphire Rapids and later).
//!
//! Owns the tile configuration, the tile-layout activation panel and the tile block product. In: an f32
//! row block and a [`PackedWeight`]. Out: f32 results in `out`. Tile instructions are written with
//! `asm!` because the AMX intrinsics are not stable; they need no `#[target_feature]` (the assembler
//! accepts them regardless), so safety rests on [`crate::detect`] having confirmed the CPU flags, XCR0
//! and the Linux tile permission before any of this runs.
//!
//! - **Tiles** (palette 1, all eight configured as 16 rows × 64 bytes): `tmm0..tmm3` accumulate a 32×32
//!   f32 block of `out` (2×2 register blocking), `tmm4`/`tmm5` hold two A tiles (16 rows × 32 bf16),
//!   `tmm6`/`tmm7` two B tiles (16 pairs × 16 columns, the packed layout). Each step along `k` loads 4
//!   tiles and issues 4 `TDPBF16PS`, so every loaded tile is used twice.
//! - **Panel**: A converted with `VCVTNE2PS2BF16` (see [`crate::avx512`]) straight into tile order: row
//!   tile `i`, k-tile `t` is 1 KiB at `(i·k_tiles + t)·1 KiB`, rows past `m` zero. Tile loads then
//!   read contiguous 64-byte lines with no cache-set conflicts, whatever `k` is.
//! - **Edges**: W is zero-padded to 16 columns and 32 `k`. C tiles fully inside `out` are loaded and
//!   stored in place (stride `n·4` bytes); edge tiles go through a 16×16 staging tile, of which only the
//!   valid rows and columns are copied in and back.
//! - **Cache blocking**: `k` in blocks of [`KC_TILES`] tiles (the two A tiles of a row pair, 32 KiB, stay
//!   in L1 while the B strips of the column block stream from L2), columns in blocks of [`NC_STRIPS`]
//!   strips (the B block, 512 KiB, stays in L2 across all row pairs of the panel). The first `k` block
//!   starts from zero tiles unless accumulating; later blocks reload the partial sums from `out`.

use crate::avx512::convert_chunks;
use crate::driver::Kernel;
use crate::pack::{PackedWeight, KTILE, STRIP};
use std::arch::asm;

/// k-tiles (32 deep) per cache block.
const KC_TILES: usize = 16;
/// Strips per column block.
const NC_STRIPS: usize = 32;
/// bf16 elements in one 16 × 64-byte tile.
const TILE_ELEMS: usize = 16 * KTILE;
/// Bytes per tile row: the stride of every panel and weight tile.
const TILE_ROW_BYTES: usize = 64;

/// The AMX kernel.
pub(crate) struct Amx;

impl Kernel for Amx {
    const MC: usize = 256;

    fn panel_bytes(rows: usize, k_pad: usize) -> usize {
        rows.next_multiple_of(16) * k_pad * 2
    }

    unsafe fn convert(
        a: &[f32],
        k: usize,
        k_pad: usize,
        rows: usize,
        r0: usize,
        r1: usize,
        panel: *mut u8,
    ) {
        let panel = panel.cast::<u16>();
        let k_tiles = k_pad / KTILE;
        let row_start = |r: usize| (r / 16) * k_tiles * TILE_ELEMS + (r % 16) * KTILE;
        for r in r0..r1 {
            // SAFETY: row r < rows is inside `a`; its k_tiles chunks of 32 lie inside row tile r/16 of
            // the panel, which holds rows.next_multiple_of(16) rows; the caller guarantees AVX-512 BF16.
            unsafe {
                convert_chunks(
                    a.as_ptr().add(r * k),
                    k,
                    k_tiles,
                    panel.add(row_start(r)),
                    TILE_ELEMS,
                )
            };
        }
        if r1 == rows {
            // Pad rows only feed pad rows of C, which are never copied out; zeroing them keeps stale
            // bytes of the reused buffer out of the tiles all the same.
            for r in rows..rows.next_multiple_of(16) {
                for t in 0..k_tiles {
                    // SAFETY: row r is inside the last row tile of the panel.
                    unsafe {
                        panel
                            .add(row_start(r) + t * TILE_ELEMS)
                            .write_bytes(0, KTILE)
                    };
                }
            }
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

/// The 64-byte tile configuration loaded by `LDTILECFG` (Intel SDM vol. 2, "LDTILECFG").
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    /// Palette 1 with tiles 0..8 all 16 rows × 64 bytes.
    fn full_tiles() -> Self {
        let mut cfg = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        for t in 0..8 {
            cfg.colsb[t] = TILE_ROW_BYTES as u16;
            cfg.rows[t] = 16;
        }
        cfg
    }
}

/// Staging for C tiles that overhang `out` (16 × 16 f32 each).
#[repr(C, align(64))]
struct Staging([[f32; 256]; 4]);

/// Where a C tile is loaded from and stored to.
#[derive(Clone, Copy)]
struct CTile {
    ptr: *mut f32,
    /// Row stride in bytes.
    stride: usize,
}

macro_rules! tile_load {
    ($t:literal, $ptr:expr, $stride:expr) => {
        asm!(concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"), p = in(reg) $ptr, s = in(reg) $stride,
             options(nostack, preserves_flags, readonly))
    };
}
macro_rules! tile_store {
    ($t:literal, $ptr:expr, $stride:expr) => {
        asm!(concat!("tilestored [{p} + {s}*1], tmm", $t), p = in(reg) $ptr, s = in(reg) $stride,
             options(nostack, preserves_flags))
    };
}
macro_rules! tile_zero {
    ($t:literal) => {
        asm!(
            concat!("tilezero tmm", $t),
            options(nostack, preserves_flags, nomem)
        )
    };
}
macro_rules! tile_dp {
    ($c:literal, $a:literal, $b:literal) => {
        asm!(
            concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b),
            options(nostack, preserves_flags, nomem)
        )
    };
}

/// # Safety
/// As [`Kernel::compute`], with `panel` in this kernel's tile layout; AMX must be usable on this thread
/// (detection passed, which includes the Linux permission).
unsafe fn compute_block(
    w: &PackedWeight,
    panel: *const u16,
    rows: usize,
    out: *mut f32,
    s0: usize,
    s1: usize,
    accumulate: bool,
) {
    let n = w.n();
    let k_tiles = w.k_pad() / KTILE;
    let row_tiles = rows.div_ceil(16);
    let wbase = w.data().as_ptr();
    let cfg = TileConfig::full_tiles();
    let mut staging = Staging([[0.0; 256]; 4]);
    // SAFETY: `cfg` is a valid palette-1 configuration, 64-byte aligned, alive for the instruction.
    unsafe {
        asm!("ldtilecfg [{c}]", c = in(reg) &cfg as *const TileConfig, options(nostack, preserves_flags, readonly))
    };

    for nb in (s0..s1).step_by(NC_STRIPS) {
        let ne = (nb + NC_STRIPS).min(s1);
        for kb in (0..k_tiles).step_by(KC_TILES) {
            let kcount = KC_TILES.min(k_tiles - kb);
            let load = accumulate || kb > 0;
            for ti in (0..row_tiles).step_by(2) {
                let two_rows = ti + 1 < row_tiles;
                for sj in (nb..ne).step_by(2) {
                    let two_cols = sj + 1 < ne;
                    // Pointers to the second tile of a pair may lie past the data when that tile is
                    // absent; they are formed with wrapping_add and never dereferenced then.
                    let a0 = panel.wrapping_add((ti * k_tiles + kb) * TILE_ELEMS);
                    let a1 = a0.wrapping_add(k_tiles * TILE_ELEMS);
                    let b0 = wbase.wrapping_add((sj * k_tiles + kb) * TILE_ELEMS);
                    let b1 = b0.wrapping_add(k_tiles * TILE_ELEMS);
                    let mut c = [CTile {
                        ptr: std::ptr::null_mut(),
                        stride: 0,
                    }; 4];
                    let mut edge = [None::<(usize, usize, usize, usize)>; 4];
                    for (idx, (dr, dc)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate()
                    {
                        if (dr == 1 && !two_rows) || (dc == 1 && !two_cols) {
                            continue;
                        }
                        let row0 = (ti + dr) * 16;
                        let col0 = (sj + dc) * STRIP;
                        let (vr, vc) = ((rows - row0).min(16), (n - col0).min(STRIP));
                        if vr == 16 && vc == STRIP {
                            c[idx] = CTile {
                                ptr: out.wrapping_add(row0 * n + col0),
                                stride: n * 4,
                            };
                        } else {
                            let tile = &mut staging.0[idx];
                            if load {
                                for r in 0..vr {
                                    // SAFETY: rows row0..row0+vr and columns col0..col0+vc are inside
                                    // `out`'s block and this task's strips.
                                    let src = unsafe {
                                        std::slice::from_raw_parts(
                                            out.add((row0 + r) * n + col0),
                                            vc,
                                        )
                                    };
                                    tile[r * 16..r * 16 + vc].copy_from_slice(src);
                                }
                            }
                            c[idx] = CTile {
                                ptr: tile.as_mut_ptr(),
                                stride: 64,
                            };
                            edge[idx] = Some((row0, col0, vr, vc));
                        }
                    }
                    let ops = Micro {
                        a0,
                        a1,
                        b0,
                        b1,
                        k_tiles: kcount,
                        load,
                    };
                    // SAFETY: the A and B tiles of k-tiles kb..kb+kcount exist for every tile the shape
                    // flags enable; C pointers address 16 full rows of 64 bytes (in `out` or staging).
                    unsafe {
                        match (two_rows, two_cols) {
                            (true, true) => micro::<true, true>(&ops, &c),
                            (true, false) => micro::<true, false>(&ops, &c),
                            (false, true) => micro::<false, true>(&ops, &c),
                            (false, false) => micro::<false, false>(&ops, &c),
                        }
                    }
                    for (idx, e) in edge.iter().enumerate() {
                        if let Some((row0, col0, vr, vc)) = *e {
                            for r in 0..vr {
                                // SAFETY: as for the copy-in above.
                                let dst = unsafe {
                                    std::slice::from_raw_parts_mut(
                                        out.add((row0 + r) * n + col0),
                                        vc,
                                    )
                                };
                                dst.copy_from_slice(&staging.0[idx][r * 16..r * 16 + vc]);
                            }
                        }
                    }
                }
            }
        }
    }
    // SAFETY: releases the tile state configured above; no tile is used after this.
    unsafe { asm!("tilerelease", options(nostack, preserves_flags, nomem)) };
}

/// A and B operands of one register block.
struct Micro {
    a0: *const u16,
    a1: *const u16,
    b0: *const u16,
    b1: *const u16,
    k_tiles: usize,
    load: bool,
}

/// `C[2×2 tiles] (+)= A[2 row tiles] · B[2 strips]` over `k_tiles` k-tiles; `ROWS2`/`COLS2` switch off
/// the second row tile / strip at the edges.
///
/// # Safety
/// Tiles configured by [`TileConfig::full_tiles`]; every enabled A/B tile readable as `k_tiles`
/// consecutive 1 KiB tiles; every enabled C pointer valid for 16 rows of 64 bytes at its stride.
#[inline(always)]
unsafe fn micro<const ROWS2: bool, const COLS2: bool>(k: &Micro, c: &[CTile; 4]) {
    let row = TILE_ROW_BYTES;
    // SAFETY: the contract above covers every tile access; tile registers are not Rust state.
    unsafe {
        if k.load {
            tile_load!("0", c[0].ptr, c[0].stride);
            if COLS2 {
                tile_load!("1", c[1].ptr, c[1].stride);
            }
            if ROWS2 {
                tile_load!("2", c[2].ptr, c[2].stride);
                if COLS2 {
                    tile_load!("3", c[3].ptr, c[3].stride);
                }
            }
        } else {
            tile_zero!("0");
            tile_zero!("1");
            tile_zero!("2");
            tile_zero!("3");
        }
        for t in 0..k.k_tiles {
            let off = t * TILE_ELEMS;
            tile_load!("4", k.a0.add(off), row);
            tile_load!("6", k.b0.add(off), row);
            tile_dp!("0", "4", "6");
            if COLS2 {
                tile_load!("7", k.b1.add(off), row);
                tile_dp!("1", "4", "7");
            }
            if ROWS2 {
                tile_load!("5", k.a1.add(off), row);
                tile_dp!("2", "5", "6");
                if COLS2 {
                    tile_dp!("3", "5", "7");
                }
            }
        }
        tile_store!("0", c[0].ptr, c[0].stride);
        if COLS2 {
            tile_store!("1", c[1].ptr, c[1].stride);
        }
        if ROWS2 {
            tile_store!("2", c[2].ptr, c[2].stride);
            if COLS2 {
                tile_store!("3", c[3].ptr, c[3].stride);
            }
        }
    }
}
