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
//! - **Accumulators**: C tiles are loaded and stored where every tile row is a whole, 64-byte aligned
//!   line: on the development machine a `TILELOADD` whose rows straddle cache lines took ~16 ns
//!   instead of ~2.5 ns. C lives in a per-thread block of tiles (row tile `i`, strip `j` at
//!   `(i·strips + j)·1 KiB`) for one column block. Where `out` is aligned and a tile of it whole,
//!   the first k block of an accumulating product loads that tile straight from `out` and the last
//!   stores it straight back; only partial row tiles are copied in and out. Edges need no special
//!   case: W is zero-padded to 16 columns and 32 `k`, pad rows of the panel are zero, and the copy-out
//!   clips to `m × n`.
//! - **Cache blocking**: `k` in blocks of [`KC_TILES`] tiles (the whole depth for a single row pair,
//!   which reuses nothing), so the two A tiles of a row pair over one
//!   block (16 KiB) stay in L1 while the B strips of the column block stream from L2; columns in blocks
//!   of [`NC_STRIPS`] strips (B block 256 KiB, accumulators up to 1 MiB for [`Amx::MC`] rows, both
//!   L2-resident). The first `k` block starts from zeroed tiles, or from the bias (one 64-byte row
//!   loaded into all 16 rows of a tile with a zero stride), unless accumulating. With enough row
//!   pairs to reuse each block, the micro-kernels prefetch the next block's weights into L2 while
//!   they work on this one ([`PREFETCH_MIN_ROW_PAIRS`]). Tile operand loads
//!   do not overlap well with `TDPBF16PS` on the tiles they refill (tiles are not renamed), so the
//!   kernel reaches about 1–1.3 TFLOP/s per core on large shapes against ~3.1 for back-to-back
//!   `TDPBF16PS` alone; the rest goes to loads of A/B/C tiles from L1/L2.

use crate::avx512::{convert_chunks, convert_split_chunks};
use crate::buffer::{give_back, take, Slot};
use crate::driver::Kernel;
use crate::pack::{PackedWeight, Split, KTILE, STRIP};
use std::arch::asm;
use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};

/// k-tiles (32 deep) per cache block.
const KC_TILES: usize = 8;
/// Strips per column block.
const NC_STRIPS: usize = 32;
/// Fewest row pairs for which the kernel prefetches the next cache block's weights into L2.
/// With this many, a block's products take about as long as its weights take to arrive from
/// memory, and fetching them ahead overlaps the two: the flow head at batch 16 (two groups of
/// 120 rows, four pairs) ran in 757–778 ms against 833–860 without. With fewer the products
/// cannot cover the stream and the prefetches only compete with the tile loads for the same
/// weights: batch 4 (a team at 60 rows, two pairs) went from 370 to 430–510 ms.
const PREFETCH_MIN_ROW_PAIRS: usize = 4;
/// bf16 elements in one 16 × 64-byte tile.
const TILE_ELEMS: usize = 16 * KTILE;
/// Bytes per tile row: the stride of every panel and weight tile.
const TILE_ROW_BYTES: usize = 64;
/// Bytes in one tile.
const TILE_BYTES: usize = 1024;

/// The AMX kernel.
pub(crate) struct Amx;

impl Kernel for Amx {
    const MC: usize = 512;
    const ROW_STEP: usize = 32;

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
        for r in r0..r1 {
            // SAFETY: row r < rows is inside `a`; its k_tiles chunks of 32 lie inside row tile r/16 of
            // the panel, which holds rows.next_multiple_of(16) rows; the caller guarantees AVX-512 BF16.
            unsafe {
                convert_chunks(
                    a.as_ptr().add(r * k),
                    k,
                    k_tiles,
                    panel.add(panel_row(r, k_tiles)),
                    TILE_ELEMS,
                )
            };
        }
        if r1 == rows {
            // SAFETY: the panel holds the last row tile; forwarded contract.
            unsafe { zero_pad_rows(panel, rows, k_tiles) };
        }
    }

    unsafe fn convert_split(
        a: &[f32],
        a_stride: usize,
        split: Split,
        rows: usize,
        r0: usize,
        r1: usize,
        panel: *mut u8,
    ) {
        let panel = panel.cast::<u16>();
        let seg_tiles = split.seg / KTILE;
        let k_tiles = split.parts * seg_tiles;
        for r in r0..r1 {
            // SAFETY: as in `convert`, with k_tiles = parts·seg_tiles.
            unsafe {
                convert_split_chunks(
                    a.as_ptr().add(r * a_stride),
                    split,
                    panel.add(panel_row(r, k_tiles)),
                    TILE_ELEMS,
                )
            };
        }
        if r1 == rows {
            // SAFETY: as in `convert`.
            unsafe { zero_pad_rows(panel, rows, k_tiles) };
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

/// Offset of panel row `r`'s first k-tile (row tile `r / 16`, row `r % 16` of it).
fn panel_row(r: usize, k_tiles: usize) -> usize {
    (r / 16) * k_tiles * TILE_ELEMS + (r % 16) * KTILE
}

/// Zeroes the panel rows from `rows` to the end of the last row tile.
///
/// Pad rows only feed pad rows of C, which are never copied out; zeroing them keeps stale bytes
/// of the reused buffer out of the tiles all the same.
///
/// # Safety
/// `panel` holds `rows.next_multiple_of(16)` rows of `k_tiles` tiles in this kernel's layout.
unsafe fn zero_pad_rows(panel: *mut u16, rows: usize, k_tiles: usize) {
    for r in rows..rows.next_multiple_of(16) {
        for t in 0..k_tiles {
            // SAFETY: row r is inside the last row tile of the panel.
            unsafe {
                panel
                    .add(panel_row(r, k_tiles) + t * TILE_ELEMS)
                    .write_bytes(0, KTILE)
            };
        }
    }
}

/// The 64-byte tile configuration loaded by `LDTILECFG` (Intel SDM vol. 2, "LDTILECFG").
#[repr(C, align(64))]
pub(crate) struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    /// Palette 1 with tiles 0..8 all 16 rows × 64 bytes.
    pub(crate) fn full_tiles() -> Self {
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
    let k_tiles = w.k_pad() / KTILE;
    let row_tiles = rows.div_ceil(16);
    let wbase = w.data().as_ptr();
    let mut accum = take(Slot::Accum, row_tiles * NC_STRIPS * TILE_BYTES);
    let acc = accum.as_mut_ptr().cast::<f32>();
    let cfg = TileConfig::full_tiles();
    // SAFETY: `cfg` is a valid palette-1 configuration, 64-byte aligned, alive for the instruction.
    unsafe {
        asm!("ldtilecfg [{c}]", c = in(reg) &cfg as *const TileConfig, options(nostack, preserves_flags, readonly))
    };

    // One row pair (m ≤ 32: the flow head at batch 1, the LLM's last-token layer) reads every B
    // tile exactly once: there is no reuse for k blocking to keep in cache, so each strip pair
    // runs over the whole depth with C in its tiles. B then streams sequentially (a pair of
    // strips is one contiguous run) instead of jumping to another strip every 8 KiB, and C is
    // loaded and stored once instead of once per k block.
    let kc_tiles = if row_tiles <= 2 { k_tiles } else { KC_TILES };
    // C lives in the per-thread accumulator, whose tiles are contiguous 1 KiB runs, and the last
    // k block stores each finished tile straight into `out` where its rows are whole, aligned
    // lines (n a multiple of 16, `out` 64-byte aligned: the runtime's scratch buffers are);
    // only partial row tiles are copied out. Keeping C in `out` itself for every k block was
    // ~10% slower at the LLM's depths (k = 2048 and 5632, one core, `gemm_bench`): its rows
    // are n·4 bytes apart, a multiple of 4 KiB for every wide layer, so each C tile's 16 rows
    // fall into one L1 set and every reload of C misses.
    let n = w.n();
    let whole_lines = n.is_multiple_of(STRIP) && (out as usize).is_multiple_of(64);
    let final_in_out_tiles = match (whole_lines, rows.is_multiple_of(16)) {
        (false, _) => 0,
        (true, true) => row_tiles,
        (true, false) => (rows / 16) & !1,
    };
    let row_pairs = row_tiles.div_ceil(2);
    let prefetching = row_pairs >= PREFETCH_MIN_ROW_PAIRS;
    // A product that does not accumulate starts its C tiles from the weight's bias (each tile's
    // 16 rows loaded from the same 64 bytes), or from zero without one.
    let bias = if accumulate { None } else { w.bias() };
    for nb in (s0..s1).step_by(NC_STRIPS) {
        let ne = (nb + NC_STRIPS).min(s1);
        let block = CTiles::accumulator(acc, ne - nb);
        let in_out = CTiles::in_out(out, n, nb);
        if accumulate {
            // Whole tiles of `out` are loaded into the C tiles straight from it (below); only
            // the rows past them are copied into the accumulator first.
            // SAFETY: rows < rows and the columns of strips nb..ne (clipped to n) belong to this call.
            unsafe { block.load_from(out, n, 16 * final_in_out_tiles, rows, nb) };
        }
        for kb in (0..k_tiles).step_by(kc_tiles) {
            let kcount = kc_tiles.min(k_tiles - kb);
            let load = accumulate || kb > 0;
            let last_k_block = kb + kcount == k_tiles;
            // The cache block after this one: the next k block of these strips, or the first of
            // the next column block. Row pair `pair` prefetches its share of that block's k tiles
            // for the strips it is working on, so the whole block is requested once, spread evenly.
            let (next_nb, next_kb) = if kb + kcount < k_tiles {
                (nb, kb + kcount)
            } else {
                (nb + NC_STRIPS, 0)
            };
            let next_ne = (next_nb + NC_STRIPS).min(s1);
            let next_kcount = kc_tiles.min(k_tiles.saturating_sub(next_kb));
            for (pair, ti) in (0..row_tiles).step_by(2).enumerate() {
                let (pf_t0, pf_t1) = (
                    pair * next_kcount / row_pairs,
                    (pair + 1) * next_kcount / row_pairs,
                );
                let two_rows = ti + 1 < row_tiles;
                let whole = ti < final_in_out_tiles;
                let source = if accumulate && kb == 0 && whole {
                    &in_out
                } else {
                    &block
                };
                let target = if last_k_block && whole {
                    &in_out
                } else {
                    &block
                };
                // Successive whole 2 × 2 blocks of a row pair hand over in their last k step:
                // each C tile is stored as soon as its last product is issued and the next
                // block's tile loaded in its place, while the other three still compute. Issued
                // after all four products instead, the stores wait for the last of them and the
                // next block's first product for the loads: 5–8% slower at 288 rows on one core
                // (`gemm_bench`, 2048 × 6144 and 5632 × 2048).
                let mut preloaded = false;
                for sj in (nb..ne).step_by(2) {
                    let two_cols = sj + 1 < ne;
                    let hand_over = two_rows && sj + 3 < ne;
                    let next_source = |tiles: &CTiles| {
                        [
                            tiles.tile(ti, sj + 2 - nb),
                            tiles.tile(ti, sj + 3 - nb),
                            tiles.tile(ti + 1, sj + 2 - nb),
                            tiles.tile(ti + 1, sj + 3 - nb),
                        ]
                    };
                    // The second tile of a pair may lie past the data when that tile is absent; such
                    // pointers are formed with wrapping_add and never dereferenced.
                    let a0 = panel.wrapping_add((ti * k_tiles + kb) * TILE_ELEMS);
                    let b0 = wbase.wrapping_add((sj * k_tiles + kb) * TILE_ELEMS);
                    let next_strip = sj - nb + next_nb;
                    let prefetch_from = |strip: usize| {
                        if prefetching && strip < next_ne && pf_t1 > pf_t0 {
                            wbase
                                .wrapping_add((strip * k_tiles + next_kb + pf_t0) * TILE_ELEMS)
                                .cast::<u8>()
                        } else {
                            std::ptr::null()
                        }
                    };
                    let ops = Micro {
                        bias: bias
                            .map_or(std::ptr::null(), |b| b.as_ptr().wrapping_add(sj * STRIP)),
                        prefetch: [prefetch_from(next_strip), prefetch_from(next_strip + 1)],
                        prefetch_lines: (pf_t1 - pf_t0) * TILE_BYTES / TILE_ROW_BYTES,
                        a0,
                        a1: a0.wrapping_add(k_tiles * TILE_ELEMS),
                        b0,
                        b1: b0.wrapping_add(k_tiles * TILE_ELEMS),
                        c: [
                            source.tile(ti, sj - nb),
                            source.tile(ti, sj + 1 - nb),
                            source.tile(ti + 1, sj - nb),
                            source.tile(ti + 1, sj + 1 - nb),
                        ],
                        c_stride: source.stride,
                        store: [
                            target.tile(ti, sj - nb),
                            target.tile(ti, sj + 1 - nb),
                            target.tile(ti + 1, sj - nb),
                            target.tile(ti + 1, sj + 1 - nb),
                        ],
                        store_stride: target.stride,
                        k_tiles: kcount,
                        load,
                        preloaded,
                        next: hand_over.then(|| NextBlock {
                            c: next_source(source),
                            c_stride: source.stride,
                        }),
                    };
                    preloaded = hand_over;
                    // SAFETY: the A and B tiles of k-tiles kb..kb+kcount exist for every tile the shape
                    // flags enable, and so do the C and store tiles (in the accumulator: 1 KiB each,
                    // 64-byte aligned; or in `out`: whole tiles of rows below
                    // `16 · final_in_out_tiles`, inside this call's strips). The prefetch runs are
                    // k-tiles of strips below `s1`, inside the packed weight; the bias holds 16
                    // values for every strip of the weight.
                    unsafe {
                        match (two_rows, two_cols) {
                            (true, true) => micro::<true, true>(&ops),
                            (true, false) => micro::<true, false>(&ops),
                            (false, true) => micro::<false, true>(&ops),
                            (false, false) => micro::<false, false>(&ops),
                        }
                    }
                }
            }
        }
        // SAFETY: as for `load_from`; rows below `16 · final_in_out_tiles` are already in `out`.
        unsafe { block.store_to(out, n, 16 * final_in_out_tiles, rows, nb) };
    }
    // SAFETY: releases the tile state configured above; no tile is used after this.
    unsafe { asm!("tilerelease", options(nostack, preserves_flags, nomem)) };
    give_back(Slot::Accum, accum);
}

/// Where the C tiles of one column block live: tile (row tile i, strip j) starts at
/// `base + i·tile_row + j·tile_col` floats, its rows `stride` bytes apart. Either the accumulator
/// (tile `(i·strips + j)·1 KiB`, rows 64 bytes apart) or `out` itself (rows `n·4` bytes apart).
/// Tile loads and stores hit whole, aligned cache lines in both.
struct CTiles {
    base: *mut f32,
    tile_row: usize,
    tile_col: usize,
    stride: usize,
    /// Strips held (the accumulator's width; unused for `out`).
    strips: usize,
}

impl CTiles {
    /// The per-thread accumulator holding `strips` strips.
    fn accumulator(acc: *mut f32, strips: usize) -> Self {
        CTiles {
            base: acc,
            tile_row: strips * 256,
            tile_col: 256,
            stride: TILE_ROW_BYTES,
            strips,
        }
    }

    /// `out` (row stride `n` floats) from strip `s0` on.
    fn in_out(out: *mut f32, n: usize, s0: usize) -> Self {
        CTiles {
            base: out.wrapping_add(s0 * STRIP),
            tile_row: 16 * n,
            tile_col: STRIP,
            stride: n * 4,
            strips: 0,
        }
    }

    /// Start of tile (i, j); may point past the block for tiles the shape flags disable.
    fn tile(&self, i: usize, j: usize) -> *mut f32 {
        self.base
            .wrapping_add(i * self.tile_row + j * self.tile_col)
    }

    /// Copies the valid part of `out` (rows `from_row..rows`, strips `s0..s0+strips`) into the
    /// tiles of an accumulator.
    ///
    /// # Safety
    /// `out` valid for `rows` rows of `n` floats; the accumulator holds `row_tiles × strips` tiles.
    /// AVX-512F must be available (AMX detection requires AVX-512 BF16): the 64-byte row copies
    /// then compile to one ZMM load and store each instead of four SSE pairs, which showed as a
    /// tenth of a bf16 replan's kernel time.
    #[target_feature(enable = "avx512f")]
    unsafe fn load_from(&self, out: *const f32, n: usize, from_row: usize, rows: usize, s0: usize) {
        for r in from_row..rows {
            for j in 0..self.strips {
                let col0 = (s0 + j) * STRIP;
                let (src, dst) = (
                    out.wrapping_add(r * n + col0),
                    self.tile(r / 16, j).wrapping_add((r % 16) * 16),
                );
                // SAFETY: row r, columns col0..col0+width are inside `out`; the tile row is inside tile
                // (r/16, j) of the accumulator. A constant length lets full strips copy inline.
                unsafe {
                    match n - col0 {
                        w if w >= STRIP => std::ptr::copy_nonoverlapping(src, dst, STRIP),
                        w => std::ptr::copy_nonoverlapping(src, dst, w),
                    }
                }
            }
        }
    }

    /// Copies the tiles' valid part of rows `from_row..rows` back to `out`.
    ///
    /// # Safety
    /// As [`CTiles::load_from`], with `out` writable.
    #[target_feature(enable = "avx512f")]
    unsafe fn store_to(&self, out: *mut f32, n: usize, from_row: usize, rows: usize, s0: usize) {
        for r in from_row..rows {
            for j in 0..self.strips {
                let col0 = (s0 + j) * STRIP;
                let (src, dst) = (
                    self.tile(r / 16, j).wrapping_add((r % 16) * 16),
                    out.wrapping_add(r * n + col0),
                );
                // SAFETY: as in `load_from`, in the other direction.
                unsafe {
                    match n - col0 {
                        w if w >= STRIP => std::ptr::copy_nonoverlapping(src, dst, STRIP),
                        w => std::ptr::copy_nonoverlapping(src, dst, w),
                    }
                }
            }
        }
    }
}

/// A and B operands of one register block.
struct Micro {
    /// The bias of the block's first strip, the next strips' following it (null: none), from
    /// which the C tiles start where they do not load.
    bias: *const f32,
    a0: *const u16,
    a1: *const u16,
    b0: *const u16,
    b1: *const u16,
    /// Accumulator tiles C00, C01, C10, C11.
    c: [*mut f32; 4],
    /// Bytes between rows of the C tiles.
    c_stride: usize,
    /// Where the four tiles are stored at the end: `c` itself, or the same tiles of `out` when
    /// this is the last k block (see [`compute_block`]).
    store: [*mut f32; 4],
    /// Bytes between rows of the stored tiles.
    store_stride: usize,
    k_tiles: usize,
    load: bool,
    /// The C tiles already hold this block's starting values (the previous block loaded them).
    preloaded: bool,
    /// The next whole 2 × 2 block of the same row pair, whose C tiles this block loads (or zeroes,
    /// when `load` is false) as it stores its own in its last k step.
    next: Option<NextBlock>,
    /// Starts of two runs of weight lines, from the next cache block, to pull into L2 over the
    /// k steps (null: none).
    prefetch: [*const u8; 2],
    /// Lines in each run.
    prefetch_lines: usize,
}

/// Where the next block's C tiles start (see [`Micro::next`]).
struct NextBlock {
    c: [*mut f32; 4],
    c_stride: usize,
}

/// `C[2×2 tiles] (+)= A[2 row tiles] · B[2 strips]` over `k_tiles` k-tiles; `ROWS2`/`COLS2` switch off
/// the second row tile / strip at the edges. With [`Micro::next`] (whole blocks only) the last k
/// step stores each C tile right after its last product and loads the next block's in its place.
///
/// # Safety
/// Tiles configured by [`TileConfig::full_tiles`]; every enabled A/B tile readable as `k_tiles`
/// consecutive 1 KiB tiles; every enabled C pointer (and every `next` one) valid for 16 rows of 64
/// bytes `c_stride` apart, every enabled store pointer for 16 rows of 64 bytes `store_stride`
/// apart; every non-null prefetch run inside one allocation for `prefetch_lines` lines of 64
/// bytes; a non-null `bias` readable for 16 floats per enabled strip (and for the next block's
/// two strips with `next`); `next` only with `ROWS2 && COLS2`, and `preloaded` only right after
/// a block that had this one as its `next`.
#[inline(always)]
unsafe fn micro<const ROWS2: bool, const COLS2: bool>(k: &Micro) {
    let row = TILE_ROW_BYTES;
    let (c, cs) = (&k.c, k.c_stride);
    let (st, ss) = (&k.store, k.store_stride);
    let lines = k.prefetch_lines;
    let per_step = lines.div_ceil(k.k_tiles.max(1));
    let prefetch_step = |t: usize| {
        for run in k.prefetch.into_iter().filter(|p| !p.is_null()) {
            for line in (t * per_step).min(lines)..((t + 1) * per_step).min(lines) {
                // SAFETY: the run holds `lines` lines (contract above).
                unsafe { _mm_prefetch::<_MM_HINT_T1>(run.add(line * TILE_ROW_BYTES).cast()) };
            }
        }
    };
    debug_assert!(k.next.is_none() || (ROWS2 && COLS2));
    // SAFETY: the contract above covers every tile access; tile registers are not Rust state.
    unsafe {
        match (k.preloaded, k.load) {
            (true, _) => {}
            (false, true) => {
                tile_load!("0", c[0], cs);
                if COLS2 {
                    tile_load!("1", c[1], cs);
                }
                if ROWS2 {
                    tile_load!("2", c[2], cs);
                    if COLS2 {
                        tile_load!("3", c[3], cs);
                    }
                }
            }
            (false, false) if k.bias.is_null() => {
                tile_zero!("0");
                tile_zero!("1");
                tile_zero!("2");
                tile_zero!("3");
            }
            (false, false) => {
                tile_load!("0", k.bias, 0usize);
                if COLS2 {
                    tile_load!("1", k.bias.add(STRIP), 0usize);
                }
                if ROWS2 {
                    tile_load!("2", k.bias, 0usize);
                    if COLS2 {
                        tile_load!("3", k.bias.add(STRIP), 0usize);
                    }
                }
            }
        }
        let plain_steps = k.k_tiles - usize::from(k.next.is_some());
        for t in 0..plain_steps {
            let off = t * TILE_ELEMS;
            prefetch_step(t);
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
        if let Some(next) = &k.next {
            let (t, (nc, ns)) = (k.k_tiles - 1, (&next.c, next.c_stride));
            let off = t * TILE_ELEMS;
            prefetch_step(t);
            // The next block's strips are the two after this block's.
            let next_bias = |i: usize| k.bias.wrapping_add((2 + i % 2) * STRIP);
            macro_rules! hand_over {
                ($tile:literal, $i:expr) => {
                    tile_store!($tile, st[$i], ss);
                    if k.load {
                        tile_load!($tile, nc[$i], ns);
                    } else if k.bias.is_null() {
                        tile_zero!($tile);
                    } else {
                        tile_load!($tile, next_bias($i), 0usize);
                    }
                };
            }
            tile_load!("4", k.a0.add(off), row);
            tile_load!("6", k.b0.add(off), row);
            tile_dp!("0", "4", "6");
            hand_over!("0", 0);
            tile_load!("7", k.b1.add(off), row);
            tile_dp!("1", "4", "7");
            hand_over!("1", 1);
            tile_load!("5", k.a1.add(off), row);
            tile_dp!("2", "5", "6");
            hand_over!("2", 2);
            tile_dp!("3", "5", "7");
            hand_over!("3", 3);
            return;
        }
        tile_store!("0", st[0], ss);
        if COLS2 {
            tile_store!("1", st[1], ss);
        }
        if ROWS2 {
            tile_store!("2", st[2], ss);
            if COLS2 {
                tile_store!("3", st[3], ss);
            }
        }
    }
}
