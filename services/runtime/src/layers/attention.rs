//! Scaled dot-product attention over packed sequences.
//!
//! For each sequence and head: `softmax(q·kᵀ / √d + mask) · v`, with `q` `[lq, d]`, `k` and `v`
//! `[lk, d]`. Several sequences are packed back to back without padding ([`Segment`] says where
//! each one's queries and keys lie), and attention never crosses a segment, so a request batched
//! with others sees exactly what it sees alone.
//!
//! Causal masking aligns queries to the **end** of the keys: query `i` of `lq` sits at position
//! `lk − lq + i` and sees keys `0..=lk − lq + i`. With `lq == lk` that is the usual triangle;
//! with `lq == 1` it is the last token attending to everything, which is what the LLM's last
//! layer needs on the serving path.
//!
//! Inputs are strided row views (`[rows, stride]`, heads at `offset + h·d`), so the fused `qkv`
//! projection output is read in place. Scores, softmax and outputs are f32 in both precisions
//! (the softmax is the vectorised one of [`fastmath`]); what [`Products`] chooses is how the long
//! schedule's two products are computed: on faer in f32; as plain bf16 products on a bf16
//! kernel, as the reference's autocast computes them (Foundry-VLA's bf16 stages); or on AMX as
//! split-bf16 products that keep about 16 significand bits (the VAT's bf16 stage).
//!
//! Every sequence is one rayon task, with one of two schedules chosen by its own length (never
//! by what it is batched with, so batching leaves results bit-identical):
//! - **short sequences** (at most [`DIRECT_KEYS`] keys: the flow head's 15 tokens per request):
//!   each query row computed in place from the strided views into the sequence's rows of the
//!   output, with one row of scores on the stack. Per-head copies and a GEMM
//!   call per 15 × 15 product cost far more than the arithmetic there (they were a tenth of the
//!   flow head at batch 16). Up to 16 keys, on AVX-512, each head's keys are first transposed
//!   into a `[head_dim, 16]` block, so that a query's scores for all keys build up in one
//!   register instead of one horizontal sum per key ([`fastmath::ShortRows`]).
//! - **long sequences** (the LLM's prompt, the ViT): each head is a nested rayon task whose
//!   `q·kᵀ` and `p·v` run in blocks of 64 query positions, each block against only the keys it
//!   may see; one block's scores are the only thing materialised.

use std::marker::PhantomData;

use rayon::prelude::*;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use vla_kernels::{
    matmul_split_columns_on_this_thread, matmul_split_strided_on_this_thread, KernelKind, Rounding,
    SplitWeight,
};

use super::fastmath::{self, KeyRows, ShortKeys, ShortRows, SHORT_KEYS};
use crate::alloc::ScratchBuf;

/// Which keys a query may see.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionMask {
    /// Every key (ViT, bidirectional action heads).
    Bidirectional,
    /// Keys up to the query's own position (the LLM, causal action heads).
    Causal,
}

/// What the long schedule's two products (`q·kᵀ` and `p·v`) run on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Products {
    /// faer in f32.
    #[default]
    F32,
    /// The AMX tile unit, as split-bf16 products ([`vla_kernels::SplitWeight`]): each operand
    /// split into a bf16 head and a bf16 remainder, three bf16 products in one reduction with
    /// f32 accumulation, about 16 of f32's 24 significand bits. Each head's keys and values are
    /// packed once per layer. Against faer on one layer's attention (`cargo run --release -p
    /// vla-runtime --example attention_bench`): 1.3–1.4× as fast on the ViT's and on the
    /// LLM's, where the causal mask cuts the keys into 64-key chunks. Runs as
    /// [`Products::F32`] where AMX is missing.
    SplitBf16,
    /// Every operand (the queries, keys, softmax weights and values) rounded to bf16 once, one
    /// bf16 product with f32 accumulation on the given kernel: what torch's bf16 autocast does
    /// with attention's bf16 operands, for a third of the split products' work (see
    /// [`Products::bf16_on`]). One layer's attention on AMX (`attention_bench`, same runs):
    /// 3.6–3.75 ms against 5.6 split and 8.25 f32 on the ViT's, 2.6–2.7 against 4.5–4.6 split
    /// and 7.1 f32 on the LLM's.
    Bf16(KernelKind),
}

impl Products {
    /// The products for a stage whose Linear layers run on `kernel` (`None`: f32 precision):
    /// split bf16 where they run on AMX, f32 otherwise (on the AVX-512 BF16 kernel, three bf16
    /// dot products cost more than one f32 FMA chain).
    pub fn for_kernel(kernel: Option<KernelKind>) -> Self {
        match kernel {
            Some(KernelKind::Amx) => Products::SplitBf16,
            _ => Products::F32,
        }
    }

    /// Plain bf16 products on `kernel` for a stage whose Linear layers run there (`None`, f32
    /// precision: f32 products); Foundry-VLA's stages use them. Switching from split products
    /// moved the golden sets' bf16 actions from 0.69/0.67/0.90 to 0.64/0.72/0.90 of the
    /// reference's own autocast drift (real geometry, tiny causal, tiny bidirectional; the bound
    /// is 2), within how far any change of summation order moves them (the biases added first
    /// took them to 0.81/0.86/0.90); and every kernel computes the same rounded products, where
    /// split ones need AMX. The VAT keeps split products: plain ones moved it from 0.53 to 1.11.
    pub fn bf16_on(kernel: Option<KernelKind>) -> Self {
        kernel.map_or(Products::F32, Products::Bf16)
    }

    /// These products where they can run for heads of width `head_dim`, else f32: split bf16
    /// needs AMX on this machine and a non-empty head, plain bf16 an available kernel.
    fn usable(self, head_dim: usize) -> Self {
        match self {
            Products::SplitBf16
                if head_dim > 0 && vla_kernels::best_kernel() == KernelKind::Amx =>
            {
                Products::SplitBf16
            }
            Products::Bf16(kind)
                if head_dim > 0 && vla_kernels::available_kernels().contains(&kind) =>
            {
                Products::Bf16(kind)
            }
            _ => Products::F32,
        }
    }
}

/// Rows of a row-major matrix with `stride` values per row, one tensor starting at `offset`.
#[derive(Clone, Copy, Debug)]
pub struct RowView<'a> {
    /// The whole matrix.
    pub data: &'a [f32],
    /// Values per row.
    pub stride: usize,
    /// Column where this tensor (head 0) starts.
    pub offset: usize,
}

impl<'a> RowView<'a> {
    /// Everything from column `col` of the tensor in row `r` on: that row's values first, then
    /// the rows after it, `stride` apart.
    fn starting_at(&self, r: usize, col: usize) -> &'a [f32] {
        &self.data[r * self.stride + self.offset + col..]
    }
}

/// Where one sequence's queries and keys sit in the packed rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Segment {
    /// First query row.
    pub q_start: usize,
    /// Number of queries.
    pub q_len: usize,
    /// First key/value row.
    pub k_start: usize,
    /// Number of keys.
    pub k_len: usize,
}

/// Longest sequence (in keys) run by the direct schedule.
pub const DIRECT_KEYS: usize = 64;
/// Widest head whose transposed keys (sequences of up to [`SHORT_KEYS`] keys) the direct
/// schedule holds on the stack.
const SHORT_HEAD_DIM: usize = 256;

/// Attention for every segment and head; returns `[Σ q_len, heads·head_dim]` in segment order.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: RowView,
    k: RowView,
    v: RowView,
    segments: &[Segment],
    heads: usize,
    head_dim: usize,
    mask: AttentionMask,
    products: Products,
) -> Vec<f32> {
    let total_q: usize = segments.iter().map(|s| s.q_len).sum();
    let mut out = vec![0.0; total_q * heads * head_dim];
    attention_into(q, k, v, segments, heads, head_dim, mask, products, &mut out);
    out
}

/// Like [`attention`], writing every value of `out` (`[Σ q_len, heads·head_dim]`).
#[allow(clippy::too_many_arguments)]
pub fn attention_into(
    q: RowView,
    k: RowView,
    v: RowView,
    segments: &[Segment],
    heads: usize,
    head_dim: usize,
    mask: AttentionMask,
    products: Products,
    out: &mut [f32],
) {
    let width = heads * head_dim;
    let scale = 1.0 / (head_dim as f32).sqrt();
    let products = products.usable(head_dim);
    debug_assert_eq!(
        out.len(),
        segments.iter().map(|s| s.q_len).sum::<usize>() * width
    );
    let mut blocks = Vec::with_capacity(segments.len());
    let mut rest = out;
    for seg in segments {
        let (block, tail) = rest.split_at_mut(seg.q_len * width);
        blocks.push((*seg, block));
        rest = tail;
    }
    // The schedule depends on the segment alone, so a request's result does not depend on what
    // it is batched with.
    blocks.into_par_iter().for_each(|(seg, block)| {
        if seg.k_len <= DIRECT_KEYS && k.stride == v.stride {
            direct_segment(q, k, v, seg, heads, head_dim, mask, scale, block);
        } else {
            let columns = HeadColumns::new(block, width);
            (0..heads).into_par_iter().for_each(|h| {
                let head = Head {
                    seg,
                    col: h * head_dim,
                    head_dim,
                    scale,
                    mask,
                };
                match products {
                    Products::F32 => head_attention(q, k, v, head, &columns),
                    Products::SplitBf16 => head_attention_bf16(
                        q,
                        k,
                        v,
                        head,
                        &columns,
                        (Rounding::Split, KernelKind::Amx),
                    ),
                    Products::Bf16(kind) => {
                        head_attention_bf16(q, k, v, head, &columns, (Rounding::Bf16, kind))
                    }
                }
            });
        }
    });
}

/// Which keys query `i` of `lq` may see among `lk` (queries aligned to the end of the keys).
fn visible_keys(mask: AttentionMask, i: usize, lq: usize, lk: usize) -> usize {
    match mask {
        AttentionMask::Bidirectional => lk,
        AttentionMask::Causal => (lk + i + 1).saturating_sub(lq).min(lk),
    }
}

/// The short-sequence schedule: every head of one segment, rows written in place into `block`
/// (the segment's `[q_len, heads·head_dim]` output rows).
#[allow(clippy::too_many_arguments)]
fn direct_segment(
    q: RowView,
    k: RowView,
    v: RowView,
    seg: Segment,
    heads: usize,
    head_dim: usize,
    mask: AttentionMask,
    scale: f32,
    block: &mut [f32],
) {
    let width = heads * head_dim;
    let (k_at, v_at) = (seg.k_start * k.stride, seg.k_start * v.stride);
    let short = ShortRows::detect().filter(|_| {
        seg.k_len <= SHORT_KEYS && head_dim.is_multiple_of(16) && head_dim <= SHORT_HEAD_DIM
    });
    if let Some(short) = short {
        // Each head's keys are transposed once and serve all of its query rows.
        let mut transposed = [0.0f32; SHORT_HEAD_DIM * SHORT_KEYS];
        let kt = &mut transposed[..head_dim * SHORT_KEYS];
        for h in 0..heads {
            let col = h * head_dim;
            kt.fill(0.0);
            for j in 0..seg.k_len {
                let at = k_at + j * k.stride + k.offset + col;
                for (c, &x) in k.data[at..at + head_dim].iter().enumerate() {
                    kt[c * SHORT_KEYS + j] = x;
                }
            }
            for (i, out_row) in block.chunks_exact_mut(width).enumerate() {
                let q_at = (seg.q_start + i) * q.stride + q.offset + col;
                let keys = ShortKeys {
                    kt,
                    v: &v.data[v_at + v.offset + col..],
                    stride: v.stride,
                    visible: visible_keys(mask, i, seg.q_len, seg.k_len),
                };
                short.attend(
                    &mut out_row[col..col + head_dim],
                    &q.data[q_at..q_at + head_dim],
                    keys,
                    scale,
                );
            }
        }
        return;
    }
    let mut scores = [0.0f32; DIRECT_KEYS];
    for (i, out_row) in block.chunks_exact_mut(width).enumerate() {
        let visible = visible_keys(mask, i, seg.q_len, seg.k_len);
        let q_at = (seg.q_start + i) * q.stride + q.offset;
        for h in 0..heads {
            let col = h * head_dim;
            let keys = KeyRows {
                k: &k.data[k_at + k.offset + col..],
                v: &v.data[v_at + v.offset + col..],
                stride: k.stride,
                visible,
            };
            fastmath::attend_row(
                &mut out_row[col..col + head_dim],
                &q.data[q_at + col..q_at + col + head_dim],
                keys,
                scale,
                &mut scores,
            );
        }
    }
}

fn gather(view: RowView, start: usize, len: usize, col: usize, head_dim: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(len * head_dim);
    for r in start..start + len {
        let at = r * view.stride + view.offset + col;
        out.extend_from_slice(&view.data[at..at + head_dim]);
    }
    out
}

/// Query positions per block of the long-sequence schedule; also the keys per chunk of the split
/// products.
const QUERY_BLOCK: usize = 64;

/// One head of one long segment.
#[derive(Clone, Copy)]
struct Head {
    seg: Segment,
    /// First column of the head in the q, k and v views.
    col: usize,
    head_dim: usize,
    scale: f32,
    mask: AttentionMask,
}

impl Head {
    /// The query blocks: `(i0, i1, keys)` for queries `i0..i1`, which see at most the first
    /// `keys` keys.
    ///
    /// Blocks are cut at fixed key positions (queries sit at the end of the keys), so a query's
    /// block has the same keys whether the segment holds every query (the traced path) or only
    /// the last few (the serving path's last layer). Under a causal mask each block sees only
    /// the keys its last query may see, so the upper triangle (half of a prompt's scores) is
    /// never computed.
    fn blocks(&self) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let (lq, lk) = (self.seg.q_len, self.seg.k_len);
        let first_position = lk.saturating_sub(lq);
        let mut i0 = 0;
        std::iter::from_fn(move || {
            if i0 >= lq {
                return None;
            }
            let block_end = ((first_position + i0) / QUERY_BLOCK + 1) * QUERY_BLOCK;
            let i1 = (block_end - first_position).min(lq);
            let block = (i0, i1, visible_keys(self.mask, i1 - 1, lq, lk));
            i0 = i1;
            Some(block)
        })
    }

    /// Softmax of each row of `scores` (rows `stride` apart, from query `i0`) over the keys its
    /// query sees among the first `keys`, left unnormalised: returns each row's sum, by which
    /// the row's output is divided instead of dividing its hundreds of weights.
    fn softmax(
        &self,
        scores: &mut [f32],
        stride: usize,
        keys: usize,
        i0: usize,
        sums: &mut Vec<f32>,
    ) {
        let (lq, lk) = (self.seg.q_len, self.seg.k_len);
        sums.clear();
        sums.extend(scores.chunks_exact_mut(stride).enumerate().map(|(r, row)| {
            fastmath::softmax_weights_prefix(
                &mut row[..keys],
                visible_keys(self.mask, i0 + r, lq, lk),
            )
        }));
    }
}

/// One long segment's output rows (`[q_len, width]`), written by its heads in parallel: each
/// head only its own columns.
///
/// Each head divides its rows by their softmax sums as it stores them here, straight from the
/// block it just computed: gathering whole heads first and copying them into place afterwards
/// cost a pass over the output, on one thread for the LLM's single prompt (the copy was 8% of
/// an LLM layer's attention in `attention_bench`).
struct HeadColumns<'a> {
    rows: *mut f32,
    len: usize,
    width: usize,
    /// The rows stay borrowed for as long as the heads may write them.
    _rows: PhantomData<&'a mut [f32]>,
}

// SAFETY: the pointer is only written through `store_row`, whose callers (one task per head)
// write disjoint columns of the rows, borrowed mutably for the lifetime of `HeadColumns`.
unsafe impl Send for HeadColumns<'_> {}
// SAFETY: see `Send`.
unsafe impl Sync for HeadColumns<'_> {}

impl<'a> HeadColumns<'a> {
    fn new(rows: &'a mut [f32], width: usize) -> Self {
        HeadColumns {
            rows: rows.as_mut_ptr(),
            len: rows.len(),
            width,
            _rows: PhantomData,
        }
    }

    /// The head's columns of rows `i0..i1`, whose queries see no key: zero.
    ///
    /// # Safety
    /// As [`HeadColumns::store_normalised`].
    unsafe fn store_zeros(&self, i0: usize, i1: usize, col: usize, head_dim: usize) {
        for i in i0..i1 {
            // SAFETY: forwarded contract.
            unsafe { self.store_row(i, col, head_dim, |out| out.fill(0.0)) };
        }
    }

    /// Row `i`, columns `col..col + head_dim`, handed to `write`.
    ///
    /// # Safety
    /// As [`HeadColumns::store_normalised`].
    unsafe fn store_row(
        &self,
        i: usize,
        col: usize,
        head_dim: usize,
        write: impl FnOnce(&mut [f32]),
    ) {
        let at = i * self.width + col;
        // A violated segment layout would write outside the rows: refuse it outright.
        assert!(at + head_dim <= self.len && col + head_dim <= self.width);
        // SAFETY: inside the segment's rows (checked above); these columns belong to the
        // calling head alone (the caller's contract).
        write(unsafe { std::slice::from_raw_parts_mut(self.rows.add(at), head_dim) });
    }

    /// Row `i0 + r`, columns `col..col + head_dim` ← `block` row `r` divided by `sums[r]`; a
    /// row that sees no key has zero weights and stays zero.
    ///
    /// # Safety
    /// During the parallel region over the segment's heads, no other task touches columns
    /// `col..col + head_dim` (each head owns its own).
    unsafe fn store_normalised(
        &self,
        i0: usize,
        col: usize,
        head_dim: usize,
        block: &[f32],
        sums: &[f32],
    ) {
        let rows = block.len() / head_dim;
        if rows == 0 {
            return;
        }
        let first = i0 * self.width + col;
        // A violated segment layout would write outside the rows: refuse it outright.
        assert!(
            first + (rows - 1) * self.width + head_dim <= self.len
                && col + head_dim <= self.width
                && sums.len() >= rows
        );
        // SAFETY: every row's columns lie inside the segment's rows (checked above) and belong
        // to the calling head alone (the caller's contract).
        unsafe {
            fastmath::rows_divided_into(self.rows.add(first), self.width, block, head_dim, sums)
        };
    }
}

/// Per-thread buffers of the long schedule, reused from head to head and layer to layer: a
/// fresh zero-filled set per head was 3–4% of a layer's attention (`memset`). They hold one
/// query block's scores and outputs (`64 × keys` and `64 × head_dim` values: 140 KiB for the
/// LLM's 560-token prompt) for as long as the thread lives.
#[derive(Default)]
struct HeadScratch {
    scores: ScratchBuf,
    block: ScratchBuf,
    queries: Vec<f32>,
    sums: Vec<f32>,
}

thread_local! {
    static HEAD_SCRATCH: std::cell::RefCell<HeadScratch> = std::cell::RefCell::default();
}

/// Runs `f` with this thread's [`HeadScratch`]. Nothing inside a head's work calls into rayon,
/// so the buffers are never lent twice; a fresh set covers the case all the same.
fn with_head_scratch<R>(f: impl FnOnce(&mut HeadScratch) -> R) -> R {
    HEAD_SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut scratch) => f(&mut scratch),
        Err(_) => f(&mut HeadScratch::default()),
    })
}

/// One head of one long segment on faer, in f32. [`rows_times`] computes each row independently
/// of the others: a row's products have the same shapes on the traced and the serving path and
/// its result depends on its position alone (batching changes nothing either). The products run
/// on this task's thread: the heads are already spread over the pool.
fn head_attention(q: RowView, k: RowView, v: RowView, head: Head, out: &HeadColumns<'_>) {
    let Head {
        seg, col, head_dim, ..
    } = head;
    let qh = gather(q, seg.q_start, seg.q_len, col, head_dim);
    let kh = gather(k, seg.k_start, seg.k_len, col, head_dim);
    let vh = gather(v, seg.k_start, seg.k_len, col, head_dim);
    with_head_scratch(|scratch| {
        for (i0, i1, keys) in head.blocks() {
            if keys == 0 {
                // SAFETY: this head's own columns (see `HeadColumns`).
                unsafe { out.store_zeros(i0, i1, col, head_dim) };
                continue;
            }
            let rows = i1 - i0;
            let scores = scratch.scores.sized(rows * keys);
            let key_rows = MatRef::from_row_major_slice(&kh[..keys * head_dim], keys, head_dim);
            rows_times(
                &qh[i0 * head_dim..i1 * head_dim],
                rows,
                key_rows.transpose(),
                head.scale,
                scores,
            );
            head.softmax(scores, keys, keys, i0, &mut scratch.sums);
            let values = MatRef::from_row_major_slice(&vh[..keys * head_dim], keys, head_dim);
            let block = scratch.block.sized(rows * head_dim);
            rows_times(scores, rows, values, 1.0, block);
            // SAFETY: this head's own columns (see `HeadColumns`).
            unsafe { out.store_normalised(i0, col, head_dim, block, &scratch.sums) };
        }
    })
}

/// One head of one long segment on a bf16 kernel, its operands rounded as `rounding` says
/// ([`Products`], [`vla_kernels::SplitWeight`]).
///
/// Each head's keys and values are packed once per layer, as the weights of the `q·kᵀ` and
/// `p·v` products. The keys are one weight; a query block multiplies the prefix of them it may
/// see ([`matmul_split_columns_on_this_thread`]), so its queries are converted once. The values
/// are one weight under a bidirectional mask and chunks of [`QUERY_BLOCK`] keys under a causal
/// one, which a block sums over the chunks it sees. The scale is applied to the queries before
/// the product. Every row is computed by the same sequence of products whatever rows it shares
/// them with (the kernel's rows are independent and its summation order does not depend on
/// their number), which keeps the traced and serving paths and batching bit-identical as on
/// faer.
fn head_attention_bf16(
    q: RowView,
    k: RowView,
    v: RowView,
    head: Head,
    out: &HeadColumns<'_>,
    (rounding, kind): (Rounding, KernelKind),
) {
    let Head {
        seg, col, head_dim, ..
    } = head;
    let (d, lk) = (head_dim, seg.k_len);
    let all_keys = SplitWeight::from_rows(
        k.starting_at(seg.k_start, col),
        k.stride,
        lk,
        d,
        rounding,
        kind,
    )
    .expect(SPLIT_SHAPES);
    let chunk = match head.mask {
        AttentionMask::Bidirectional => lk,
        AttentionMask::Causal => QUERY_BLOCK,
    };
    let value_chunks: Vec<SplitWeight> = (0..lk.div_ceil(chunk))
        .map(|c| {
            let len = chunk.min(lk - c * chunk);
            let values = v.starting_at(seg.k_start + c * chunk, col);
            SplitWeight::from_k_major_rows(values, v.stride, d, len, rounding, kind)
                .expect(SPLIT_SHAPES)
        })
        .collect();
    with_head_scratch(|scratch| {
        let HeadScratch {
            scores,
            block,
            queries,
            sums,
        } = scratch;
        for (i0, i1, keys) in head.blocks() {
            if keys == 0 {
                // SAFETY: this head's own columns (see `HeadColumns`).
                unsafe { out.store_zeros(i0, i1, col, d) };
                continue;
            }
            let rows = i1 - i0;
            queries.resize(rows * d, 0.0);
            let first = (seg.q_start + i0) * q.stride + q.offset + col;
            fastmath::scaled_rows_into(queries, d, &q.data[first..], q.stride, head.scale);
            // Scores keep a row stride of all the keys; a block fills the prefix it sees. Both
            // buffers start on a cache line, so that the kernel stores its finished tiles
            // straight into them (and loads the block's back when summing over value chunks);
            // every value a block reads is written first.
            let scores = scores.sized(rows * lk);
            matmul_split_columns_on_this_thread(queries, rows, &all_keys, keys, scores)
                .expect(SPLIT_SHAPES);
            head.softmax(scores, lk, keys, i0, sums);
            let visible = &value_chunks[..keys.div_ceil(chunk)];
            // The last chunk may reach past the keys this block sees, when its queries do not
            // sit at the end of the keys (more queries than keys): those weights are zero.
            let read_to = (visible.len() * chunk).min(lk);
            if read_to > keys {
                for row in scores.chunks_exact_mut(lk) {
                    row[keys..read_to].fill(0.0);
                }
            }
            let block = block.sized(rows * d);
            for (c, value_chunk) in visible.iter().enumerate() {
                // The chunk's weights are columns of the scores, read in place.
                let first = c * chunk;
                let weights = &scores[first..(rows - 1) * lk + first + value_chunk.k()];
                matmul_split_strided_on_this_thread(weights, lk, rows, value_chunk, block, c > 0)
                    .expect(SPLIT_SHAPES);
            }
            // SAFETY: this head's own columns (see `HeadColumns`).
            unsafe { out.store_normalised(i0, col, d, block, sums) };
        }
    })
}

/// Why the split products cannot fail: [`Products::usable`] lets them run only on a kernel that
/// runs here and on non-empty heads, a chunk's keys and the head width are far inside the
/// kernels' limits, and every operand is sized from the same `rows`, chunk length and head width.
const SPLIT_SHAPES: &str = "split attention operands are sized by construction";

/// `out[m × n] = alpha · a[m × k] · b[k × n]` on this thread, every row computed the same way
/// whatever `m` is: faer's blocked kernel does that for m ≥ 2 but sends a lone row down a
/// matrix-vector path with another summation order, so a lone row is computed as the first of
/// two.
fn rows_times(a: &[f32], m: usize, b: MatRef<'_, f32>, alpha: f32, out: &mut [f32]) {
    let (k, n) = (b.nrows(), b.ncols());
    if m == 1 {
        let twice: Vec<f32> = a.iter().chain(a).copied().collect();
        let mut out2 = vec![0.0; 2 * n];
        rows_times(&twice, 2, b, alpha, &mut out2);
        out.copy_from_slice(&out2[..n]);
        return;
    }
    matmul(
        MatMut::from_row_major_slice_mut(out, m, n),
        Accum::Replace,
        MatRef::from_row_major_slice(a, m, k),
        b,
        alpha,
        Par::Seq,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, in f64, one query at a time.
    fn slow(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        lq: usize,
        lk: usize,
        d: usize,
        causal: bool,
    ) -> Vec<f32> {
        let mut out = vec![0.0; lq * d];
        for i in 0..lq {
            let visible = if causal {
                (lk + i + 1).saturating_sub(lq)
            } else {
                lk
            };
            let scores: Vec<f64> = (0..visible)
                .map(|j| {
                    (0..d)
                        .map(|c| q[i * d + c] as f64 * k[j * d + c] as f64)
                        .sum::<f64>()
                        / (d as f64).sqrt()
                })
                .collect();
            let max = scores.iter().cloned().fold(f64::MIN, f64::max);
            let exps: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
            let sum: f64 = exps.iter().sum();
            for c in 0..d {
                out[i * d + c] = (0..visible)
                    .map(|j| exps[j] / sum * v[j * d + c] as f64)
                    .sum::<f64>() as f32;
            }
        }
        out
    }

    fn plain(x: &[f32], d: usize) -> RowView<'_> {
        RowView {
            data: x,
            stride: d,
            offset: 0,
        }
    }

    fn data(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 31 + seed * 17) % 29) as f32 - 14.0) / 7.0)
            .collect()
    }

    /// Every kind of products that can run here: f32 always, plain bf16 on every available
    /// kernel, split bf16 where AMX runs (a machine without it says so).
    fn every_products() -> Vec<Products> {
        let mut all = vec![Products::F32];
        all.extend(
            vla_kernels::available_kernels()
                .into_iter()
                .map(Products::Bf16),
        );
        match Products::SplitBf16.usable(1) {
            Products::F32 => {
                println!("no AMX here: split-bf16 attention falls back to f32 and is not compared")
            }
            split => all.push(split),
        }
        all
    }

    #[test]
    fn matches_the_definition_for_both_masks_schedules_products_and_query_subsets() {
        // Up to SHORT_KEYS keys (head width a multiple of 16, on AVX-512) take the
        // transposed-key rows, other sequences up to DIRECT_KEYS the direct schedule's rows,
        // longer ones the per-head products in query blocks (150 keys: three blocks and a
        // partial key chunk; 600 keys at the LLM's head width: ten).
        for products in every_products() {
            // Split bf16 keeps ~16 significand bits: it misses the definition by ~1e-5 here,
            // plain bf16 products (no `lo` parts) by ~3e-3; at least 1e-4, which tells them
            // from f32.
            let mut worst = 0.0f32;
            for (lk, d) in [
                (7, 4),
                (15, 64),
                (SHORT_KEYS, 16),
                (9, 6),
                (DIRECT_KEYS, 8),
                (DIRECT_KEYS + 9, 8),
                (150, 8),
                (600, 128),
            ] {
                let k = data(lk * d, 1);
                let v = data(lk * d, 2);
                let tolerance = match products {
                    Products::F32 => 1e-5,
                    Products::SplitBf16 => 1e-4,
                    Products::Bf16(_) => 2e-2,
                };
                // More queries than keys (the first 20 see none) only on the long schedule.
                let extra: &[(usize, bool)] = if lk > DIRECT_KEYS {
                    &[(lk + 20, true)]
                } else {
                    &[]
                };
                for &(lq, causal) in [(lk, true), (lk, false), (1, true), (3, true)]
                    .iter()
                    .chain(extra)
                {
                    let q = data(lq * d, 3);
                    let mask = if causal {
                        AttentionMask::Causal
                    } else {
                        AttentionMask::Bidirectional
                    };
                    let seg = Segment {
                        q_start: 0,
                        q_len: lq,
                        k_start: 0,
                        k_len: lk,
                    };
                    let (q, k, v) = (plain(&q, d), plain(&k, d), plain(&v, d));
                    let got = attention(q, k, v, &[seg], 1, d, mask, products);
                    let want = slow(q.data, k.data, v.data, lq, lk, d, causal);
                    for (g, w) in got.iter().zip(&want) {
                        worst = worst.max((g - w).abs());
                        assert!(
                            (g - w).abs() < tolerance,
                            "{products:?} lk={lk} lq={lq} causal={causal}: {g} vs {w}"
                        );
                    }
                }
            }
            println!("{products:?}: worst |error| {worst:e}");
            if matches!(products, Products::Bf16(_)) {
                assert!(worst > 1e-4, "{products:?} rounded nothing: {worst:e}");
            }
        }
    }

    #[test]
    fn heads_fill_exactly_their_own_columns_of_a_reused_output() {
        // Three heads of a long causal segment whose first 20 queries see no key, written into
        // an output that still holds the previous layer's values (NaN here): every head's
        // columns must equal that head computed alone, and the keyless rows must be zero.
        let (heads, d, lk, lq) = (3, 16, 150, 170);
        let width = heads * d;
        let (q, k, v) = (
            data(lq * width, 5),
            data(lk * width, 6),
            data(lk * width, 7),
        );
        let view = |x: &[f32], h: usize| -> Vec<f32> {
            x.chunks_exact(width)
                .flat_map(|row| row[h * d..(h + 1) * d].iter().copied())
                .collect()
        };
        let seg = Segment {
            q_start: 0,
            q_len: lq,
            k_start: 0,
            k_len: lk,
        };
        for products in every_products() {
            for mask in [AttentionMask::Causal, AttentionMask::Bidirectional] {
                let mut out = vec![f32::NAN; lq * width];
                let rows = |x| RowView {
                    data: x,
                    stride: width,
                    offset: 0,
                };
                attention_into(
                    rows(&q),
                    rows(&k),
                    rows(&v),
                    &[seg],
                    heads,
                    d,
                    mask,
                    products,
                    &mut out,
                );
                for h in 0..heads {
                    let (qh, kh, vh) = (view(&q, h), view(&k, h), view(&v, h));
                    let alone = attention(
                        plain(&qh, d),
                        plain(&kh, d),
                        plain(&vh, d),
                        &[seg],
                        1,
                        d,
                        mask,
                        products,
                    );
                    let got = view(&out, h);
                    assert_eq!(
                        got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                        alone.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                        "{products:?} {mask:?} head {h}"
                    );
                    if mask == AttentionMask::Causal {
                        assert!(
                            got[..20 * d].iter().all(|&x| x == 0.0),
                            "{products:?} head {h}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_last_queries_alone_equal_the_same_rows_of_the_whole_sequence_bit_for_bit() {
        // The serving path's last layer asks for the last few queries only; the query blocks are
        // cut at the same key positions either way, so those rows must not change at all.
        let d = 64;
        let noise = |n: usize, seed: u64| -> Vec<f32> {
            (0..n as u64)
                .map(|i| {
                    let h = (i + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seed;
                    ((h >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
                })
                .collect()
        };
        for (lk, products) in [DIRECT_KEYS + 9, 150, 600]
            .into_iter()
            .flat_map(|lk| every_products().into_iter().map(move |p| (lk, p)))
        {
            let (k, v, q) = (noise(lk * d, 1), noise(lk * d, 2), noise(lk * d, 3));
            for mask in [AttentionMask::Causal, AttentionMask::Bidirectional] {
                let whole = Segment {
                    q_start: 0,
                    q_len: lk,
                    k_start: 0,
                    k_len: lk,
                };
                let all = attention(
                    plain(&q, d),
                    plain(&k, d),
                    plain(&v, d),
                    &[whole],
                    1,
                    d,
                    mask,
                    products,
                );
                for tail in [1, 2, 20, 64, lk - 1] {
                    let seg = Segment {
                        q_start: lk - tail,
                        q_len: tail,
                        ..whole
                    };
                    let (q, k, v) = (plain(&q, d), plain(&k, d), plain(&v, d));
                    let got = attention(q, k, v, &[seg], 1, d, mask, products);
                    assert_eq!(
                        got,
                        all[(lk - tail) * d..],
                        "{products:?} lk={lk} tail={tail} {mask:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn packed_segments_do_not_see_each_other() {
        // Sequences of 3 (direct schedule), 70 and 150 keys (query blocks), two heads, fused
        // qkv rows of width 3·2·d.
        let (d, heads) = (8, 2);
        let width = heads * d;
        let lens = [3, 70, 150];
        let rows: usize = lens.iter().sum();
        let qkv = data(rows * 3 * width, 5);
        let view = |offset| RowView {
            data: &qkv,
            stride: 3 * width,
            offset,
        };
        let segs: Vec<Segment> = lens
            .iter()
            .scan(0, |start, &len| {
                let seg = Segment {
                    q_start: *start,
                    q_len: len,
                    k_start: *start,
                    k_len: len,
                };
                *start += len;
                Some(seg)
            })
            .collect();
        for products in every_products() {
            let (q, k, v) = (view(0), view(width), view(2 * width));
            let packed = attention(q, k, v, &segs, heads, d, AttentionMask::Causal, products);
            for &seg in &segs {
                let alone_rows =
                    &qkv[seg.q_start * 3 * width..(seg.q_start + seg.q_len) * 3 * width];
                let v = |offset| RowView {
                    data: alone_rows,
                    stride: 3 * width,
                    offset,
                };
                let one = Segment {
                    q_start: 0,
                    q_len: seg.q_len,
                    k_start: 0,
                    k_len: seg.k_len,
                };
                let mask = AttentionMask::Causal;
                let alone = attention(
                    v(0),
                    v(width),
                    v(2 * width),
                    &[one],
                    heads,
                    d,
                    mask,
                    products,
                );
                assert_eq!(
                    &packed[seg.q_start * width..(seg.q_start + seg.q_len) * width],
                    &alone[..],
                    "{products:?} {seg:?}"
                );
            }
        }
    }
}
