//! Blocking over rows and threading, shared by all kernels.
//!
//! Owns how one product `out[m×n] (+)= bf16(a)[m×k] · Wᵀ` is cut into work: row blocks of at most
//! `K::MC` rows whose activations are converted to a bf16 *panel* (the only copy of A ever made, one
//! block at a time), and the split of that work across rayon's threads. In: validated slices and a
//! [`PackedWeight`]. Out: `out` written. The kernels ([`Kernel`] implementations) own the panel layout
//! and the register/cache blocking inside a block.
//!
//! Threading follows the shape, with exactly one level of parallelism (kernels never call rayon):
//! - **many rows** (`m ≥ MIN_ROWS_PER_THREAD × threads`): each thread takes a contiguous range of rows,
//!   converts its own panels and sweeps all of W; rows are disjoint so each task owns its slice of `out`.
//! - **few rows** (the weight-heavy case: decode, flow head): the block's panel is converted once (split
//!   over row tiles when there are enough), then the 16-column strips of W are divided among the threads,
//!   so W streams from memory once in total.
//! - tiny products run on the calling thread; rayon's fork costs more than they do.

use crate::buffer::{give_back, take, Slot};
use crate::pack::{bf16_bits_rne, PackedWeight, Split};
use rayon::prelude::*;

/// One bf16 kernel: its activation panel layout and its block product.
pub(crate) trait Kernel {
    /// Largest row block converted into one panel.
    const MC: usize;

    /// The row count the register blocks tile without a remainder (AMX: a pair of 16-row tiles;
    /// AVX-512: one 6-row register block). Rows are split between threads and into blocks at
    /// multiples of it, and no finer: a coarser step would leave one thread more rows than the
    /// other (560 prompt rows at a step of 32 are 288 and 272).
    const ROW_STEP: usize;

    /// Bytes of panel needed for `rows` rows at reduction depth `k_pad`.
    fn panel_bytes(rows: usize, k_pad: usize) -> usize;

    /// Converts rows `r0..r1` of a block of `rows` rows (`a` starts at the block's first row, row stride
    /// `k`) into the panel, including any padding the layout keeps after the last row when `r1 == rows`.
    ///
    /// # Safety
    /// The kernel must be available (detection passed), `panel` must hold `panel_bytes(rows, k_pad)`
    /// bytes, 64-byte aligned, and no other thread may touch the panel bytes of rows `r0..r1` (callers
    /// split at multiples of 16 rows). `a.len() >= rows * k`.
    unsafe fn convert(
        a: &[f32],
        k: usize,
        k_pad: usize,
        rows: usize,
        r0: usize,
        r1: usize,
        panel: *mut u8,
    );

    /// Like [`Kernel::convert`] for the left operand of a split product ([`crate::SplitWeight`]):
    /// row `r` of `a` (its `split.k` values from `r · a_stride` on) becomes `[hi, lo, hi]`, each
    /// part `split.seg` long (zero past `split.k`), with `hi = bf16(x)` and `lo = bf16(x − hi)`;
    /// with one part, `[hi]`. The default stages the parts in f32 and converts them as a whole
    /// row; the x86 kernels write them straight from `a`.
    ///
    /// # Safety
    /// As [`Kernel::convert`] with `k_pad = split.depth()`, and `a.len() >= (rows − 1) ·
    /// a_stride + split.k`, `a_stride >= split.k`.
    unsafe fn convert_split(
        a: &[f32],
        a_stride: usize,
        split: Split,
        rows: usize,
        r0: usize,
        r1: usize,
        panel: *mut u8,
    ) {
        let (k, seg) = (split.k, split.seg);
        let k_pad = split.depth();
        let mut staged = vec![0.0f32; rows * k_pad];
        for r in r0..r1 {
            let parts = &mut staged[r * k_pad..(r + 1) * k_pad];
            for (i, &x) in a[r * a_stride..r * a_stride + k].iter().enumerate() {
                parts[i] = x;
                if split.parts == 3 {
                    let hi = f32::from_bits(u32::from(bf16_bits_rne(x)) << 16);
                    (parts[seg + i], parts[2 * seg + i]) = (x - hi, x);
                }
            }
        }
        // SAFETY: forwarded contract; `staged` holds `rows` rows of `k_pad` values.
        unsafe { Self::convert(&staged, k_pad, k_pad, rows, r0, r1, panel) }
    }

    /// `out[r][16·s0 .. min(16·s1, n)] (+)= panel[r] · W[strips s0..s1]ᵀ` for `r < rows`, where `out`
    /// points at the block's first row, row stride `w.n()`. Accumulates into `out` when `accumulate`.
    ///
    /// # Safety
    /// The kernel must be available, `panel` must hold the converted block, `out` must be valid for
    /// reads and writes of `rows` rows of `w.n()` floats, and no other thread may touch the columns of
    /// strips `s0..s1` in those rows during the call. `s0 < s1 <= w.strips()`.
    unsafe fn compute(
        w: &PackedWeight,
        panel: *const u8,
        rows: usize,
        out: *mut f32,
        s0: usize,
        s1: usize,
        accumulate: bool,
    );
}

/// Below this many multiply-adds a product runs on the calling thread.
const SERIAL_MACS: usize = 1 << 18;
/// Each thread needs at least this many rows before splitting over rows beats splitting over W.
const MIN_ROWS_PER_THREAD: usize = 128;
/// Fewest strips given to one thread when splitting over W.
const MIN_STRIPS_PER_TASK: usize = 2;

/// `out` as a pointer that may cross to rayon's threads.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the pointer is only dereferenced by tasks that write disjoint column ranges (strips) of rows
// the calling thread borrowed mutably for the whole parallel region, which outlives the tasks.
unsafe impl Send for OutPtr {}
// SAFETY: see `Send`; shared copies never write overlapping elements.
unsafe impl Sync for OutPtr {}

/// Runs the product with kernel `K`. `a.len() == m·k`, `out.len() == m·n`, `m >= 1` (checked by the
/// caller).
///
/// # Safety
/// `K` must be available on this machine (detection passed).
pub(crate) unsafe fn run<K: Kernel>(
    a: &[f32],
    m: usize,
    w: &PackedWeight,
    out: &mut [f32],
    accumulate: bool,
) {
    let (n, k) = (w.n(), w.k());
    let threads = rayon::current_num_threads().max(1);
    let macs = m.saturating_mul(n).saturating_mul(k);
    if threads == 1 || macs < SERIAL_MACS {
        // SAFETY: forwarded contract; this thread owns all of `out`.
        unsafe { rows_serial::<K>(a, m, w, out, accumulate) };
    } else if m >= MIN_ROWS_PER_THREAD * threads {
        let rows_per_task = m.div_ceil(threads).next_multiple_of(K::ROW_STEP);
        out.par_chunks_mut(rows_per_task * n)
            .zip(a.par_chunks(rows_per_task * k))
            .for_each(|(out, a)| {
                // SAFETY: forwarded contract; each task owns its chunk of rows of `out`.
                unsafe { rows_serial::<K>(a, a.len() / k, w, out, accumulate) };
            });
    } else {
        for (out, a) in out.chunks_mut(K::MC * n).zip(a.chunks(K::MC * k)) {
            // SAFETY: forwarded contract; this thread owns the block of `out` for the whole call.
            unsafe { block_split_strips::<K>(a, a.len() / k, w, out, accumulate, threads) };
        }
    }
}

/// Every row block in turn on this thread, each over all strips.
///
/// # Safety
/// As [`run`], and the caller owns `out` exclusively.
unsafe fn rows_serial<K: Kernel>(
    a: &[f32],
    m: usize,
    w: &PackedWeight,
    out: &mut [f32],
    accumulate: bool,
) {
    let (k, k_pad) = (w.k(), w.k_pad());
    // SAFETY: forwarded contract; `convert` gets whole row blocks of `a` and a panel sized for them.
    unsafe {
        blocks_serial::<K>(m, w, w.strips(), out, accumulate, |r0, rows, panel| {
            K::convert(&a[r0 * k..], k, k_pad, rows, 0, rows, panel)
        })
    }
}

/// [`run`] for a split product (`a` holds `m` rows of `split.k` values, `a_stride` apart; `w`
/// packed with [`Split`] parts), on this thread, over the first `strips` strips of `w` (the
/// columns past them are left untouched).
///
/// # Safety
/// As [`run`], with `0 < strips <= w.strips()`, `a_stride >= split.k` and
/// `a.len() >= (m − 1) · a_stride + split.k`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn run_split<K: Kernel>(
    a: &[f32],
    a_stride: usize,
    m: usize,
    split: Split,
    w: &PackedWeight,
    strips: usize,
    out: &mut [f32],
    accumulate: bool,
) {
    // SAFETY: forwarded contract; the panel of `w.k_pad() = split.depth()` holds every part,
    // and each block's rows lie in `a` from its first row on.
    unsafe {
        blocks_serial::<K>(m, w, strips, out, accumulate, |r0, rows, panel| {
            K::convert_split(&a[r0 * a_stride..], a_stride, split, rows, 0, rows, panel)
        })
    }
}

/// The `m` rows in blocks, in turn: each converted by `convert(first_row, rows, panel)` into a
/// panel for `w`, then multiplied over strips `0..strips`.
///
/// # Safety
/// As [`run`]; `convert` must fill the panel as [`Kernel::convert`] does, the caller owns
/// `out` exclusively, and `0 < strips <= w.strips()`.
unsafe fn blocks_serial<K: Kernel>(
    m: usize,
    w: &PackedWeight,
    strips: usize,
    out: &mut [f32],
    accumulate: bool,
    convert: impl Fn(usize, usize, *mut u8),
) {
    let n = w.n();
    let block_rows = even_blocks(m, K::MC, K::ROW_STEP);
    let mut panel = take(Slot::Panel, K::panel_bytes(block_rows, w.k_pad()));
    for (b, out) in out.chunks_mut(block_rows * n).enumerate() {
        let rows = out.len() / n;
        convert(b * block_rows, rows, panel.as_mut_ptr());
        // SAFETY: the panel holds panel_bytes(block_rows ≥ rows) bytes from the aligned cache,
        // converted above; this thread owns every strip of this block of `out`.
        unsafe {
            K::compute(
                w,
                panel.as_ptr(),
                rows,
                out.as_mut_ptr(),
                0,
                strips,
                accumulate,
            )
        };
    }
    give_back(Slot::Panel, panel);
}

/// Rows per block when `m` rows are cut into as few blocks of at most `mc` rows as possible,
/// all about the same size (whole multiples of `step`, but the last): 560 rows in blocks of at
/// most 512 are two of 288 and 272, not 512 and a 48-row block that reuses each weight tile
/// only three times.
fn even_blocks(m: usize, mc: usize, step: usize) -> usize {
    let blocks = m.div_ceil(mc).max(1);
    m.div_ceil(blocks).next_multiple_of(step).min(mc)
}

/// One row block: panel converted once (in parallel when large), strips split across threads.
///
/// # Safety
/// As [`run`], and the caller owns `out` (this block's rows) exclusively.
unsafe fn block_split_strips<K: Kernel>(
    a: &[f32],
    rows: usize,
    w: &PackedWeight,
    out: &mut [f32],
    accumulate: bool,
    threads: usize,
) {
    let (k, k_pad) = (w.k(), w.k_pad());
    let mut panel = take(Slot::Panel, K::panel_bytes(rows, k_pad));
    let panel_ptr = PanelPtr(panel.as_mut_ptr());
    let row_tiles = rows.div_ceil(16);
    let convert_tasks = threads.min(row_tiles);
    if convert_tasks > 1 {
        let tiles_per_task = row_tiles.div_ceil(convert_tasks);
        (0..convert_tasks).into_par_iter().for_each(|t| {
            let r0 = (t * tiles_per_task * 16).min(rows);
            let r1 = ((t + 1) * tiles_per_task * 16).min(rows);
            if r0 < r1 {
                // SAFETY: each task converts a disjoint range of whole 16-row tiles of the panel.
                unsafe { K::convert(a, k, k_pad, rows, r0, r1, panel_ptr.get()) };
            }
        });
    } else {
        // SAFETY: the panel is large enough and owned by this thread.
        unsafe { K::convert(a, k, k_pad, rows, 0, rows, panel.as_mut_ptr()) };
    }

    let strips = w.strips();
    let tasks = threads.min(strips.div_ceil(MIN_STRIPS_PER_TASK)).max(1);
    let per_task = strips.div_ceil(tasks);
    let out_ptr = OutPtr(out.as_mut_ptr());
    let panel_ro = PanelPtr(panel.as_mut_ptr());
    (0..tasks).into_par_iter().for_each(|t| {
        let s0 = t * per_task;
        let s1 = ((t + 1) * per_task).min(strips);
        if s0 < s1 {
            // SAFETY: the panel is fully converted and only read from here on; tasks write disjoint
            // strips (columns 16·s0 .. 16·s1) of the rows of `out`, which this call borrows mutably.
            unsafe { K::compute(w, panel_ro.get(), rows, out_ptr.get(), s0, s1, accumulate) };
        }
    });
    give_back(Slot::Panel, panel);
}

/// The panel as a pointer that may cross to rayon's threads.
#[derive(Clone, Copy)]
struct PanelPtr(*mut u8);
impl PanelPtr {
    fn get(self) -> *mut u8 {
        self.0
    }
}
impl OutPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}
// SAFETY: conversion tasks write disjoint row tiles; compute tasks only read, after conversion finished.
unsafe impl Send for PanelPtr {}
// SAFETY: see `Send`.
unsafe impl Sync for PanelPtr {}
