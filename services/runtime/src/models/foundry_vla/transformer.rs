//! vla_foundry's native transformer (`models/transformer.py`), shared by the LLM and the head.
//!
//! A block is pre-norm: `x = x + out_proj(attn(rope(in_proj(attention_norm(x)))))`, then
//! `x = x + w3(silu(gate) ⊙ value)` with `gate, value = w12(ffn_norm(x))` (gate first). LayerNorms
//! have weight and bias; projections have no bias; `in_proj` is chunked into q, k, v thirds.
//! An optional `post_embed_norm` normalises the input embeddings. The block outputs are the
//! **pre-final-norm** residual stream: the Foundry backbone conditions on them and the head reads
//! its velocity from them, and `norm` is never applied on either path.
//!
//! Sequences are packed (`[Σ len, dim]`, no padding) and attention stays inside each sequence.
//! When the caller only needs the last `n` positions of each sequence from the final layer
//! ([`Taps::tail`]), that layer computes queries, the output projection and the MLP for those
//! rows alone; keys and values still cover the whole sequence.

use crate::alloc::ScratchBuf;
use crate::layers::attention::{attention_into, AttentionMask, Products, RowView, Segment};
use crate::layers::fastmath;
use crate::layers::rope::RopeTable;
use crate::layers::{LayerNorm, Linear, Rope};
use crate::precision::{KernelKind, Precision};
use crate::weights::Weights;
use crate::Result;

use super::config::TransformerConfig;

/// One pre-norm block.
#[derive(Clone, Debug)]
pub struct Block {
    pub(super) attention_norm: LayerNorm,
    pub(super) in_proj: Linear,
    pub(super) out_proj: Linear,
    pub(super) rope: Rope,
    pub(super) ffn_norm: LayerNorm,
    pub(super) w12: Linear,
    pub(super) w3: Linear,
}

impl Block {
    /// Loads `layers.{i}` from `vb` (already prefixed).
    pub fn load(vb: &Weights, cfg: &TransformerConfig) -> Result<Self> {
        let (d, f) = (cfg.dim, cfg.ffn_dim);
        let attn = vb.pp("attention");
        Ok(Block {
            attention_norm: LayerNorm::load(&vb.pp("attention_norm"), d, cfg.eps)?,
            in_proj: Linear::load(&attn.pp("in_proj"), d, 3 * d, false)?,
            out_proj: Linear::load(&attn.pp("out_proj"), d, d, false)?,
            rope: Rope::load(&attn.pp("pos_embed"), cfg.head_dim())?,
            ffn_norm: LayerNorm::load(&vb.pp("ffn_norm"), d, cfg.eps)?,
            w12: Linear::load(&vb.pp("feed_forward").pp("w12"), d, 2 * f, false)?,
            w3: Linear::load(&vb.pp("feed_forward").pp("w3"), f, d, false)?,
        })
    }
}

/// Which block outputs a forward pass returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Taps {
    /// Return outputs of layers `first_layer..n_layers`.
    pub first_layer: usize,
    /// `Some(n)`: only the last `n` rows of each sequence (and the final layer computes only
    /// those); `None`: every row.
    pub tail: Option<usize>,
}

/// What a forward pass produced.
#[derive(Debug, Default)]
pub struct TransformerOutput {
    /// Tapped layer outputs, ascending layer order; each is `[Σ rows, dim]` in sequence order.
    pub layers: Vec<Vec<f32>>,
    /// The post-embedding norm's output, when the model has one and `keep_post_embed` was set.
    pub post_embed: Option<Vec<f32>>,
}

/// The transformer stack.
#[derive(Clone, Debug)]
pub struct Transformer {
    pub(super) cfg: TransformerConfig,
    pub(super) post_embed_norm: Option<LayerNorm>,
    pub(super) layers: Vec<Block>,
}

impl Transformer {
    /// Loads `layers.*` (and `post_embed_norm` when configured) from `vb`.
    pub fn load(vb: &Weights, cfg: &TransformerConfig) -> Result<Self> {
        let post_embed_norm = if cfg.post_embed_norm {
            Some(LayerNorm::load(
                &vb.pp("post_embed_norm"),
                cfg.dim,
                cfg.eps,
            )?)
        } else {
            None
        };
        let layers = (0..cfg.layers)
            .map(|i| Block::load(&vb.pp(format!("layers.{i}")), cfg))
            .collect::<Result<_>>()?;
        Ok(Transformer {
            cfg: cfg.clone(),
            post_embed_norm,
            layers,
        })
    }

    /// The geometry.
    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    /// The precision the projections run in (that of the view it was loaded from).
    pub fn precision(&self) -> Precision {
        self.layers
            .first()
            .map_or(Precision::F32, |b| b.in_proj.precision())
    }

    /// The bf16 kernel of the projections (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.layers.first().and_then(|b| b.in_proj.kernel())
    }

    /// Bytes held by the projection weights.
    pub fn weight_bytes(&self) -> usize {
        self.layers
            .iter()
            .map(|b| b.in_proj.bytes() + b.out_proj.bytes() + b.w12.bytes() + b.w3.bytes())
            .sum()
    }

    /// Runs packed sequences `x` (`[Σ seq_lens, dim]`) through every block.
    pub fn forward(
        &self,
        x: Vec<f32>,
        seq_lens: &[usize],
        taps: Taps,
        keep_post_embed: bool,
    ) -> TransformerOutput {
        self.forward_in(x, seq_lens, taps, keep_post_embed, &mut Scratch::default())
    }

    /// [`forward`](Self::forward) with its intermediates in `scratch`, which a caller running
    /// many passes of the same shapes (the flow head's sampler steps) keeps from one to the next.
    pub fn forward_in(
        &self,
        x: Vec<f32>,
        seq_lens: &[usize],
        taps: Taps,
        keep_post_embed: bool,
        scratch: &mut Scratch,
    ) -> TransformerOutput {
        let stack = Stack {
            dim: self.cfg.dim,
            layers: self.layers.len(),
            post_embed_norm: self.post_embed_norm.as_ref(),
        };
        stack.run(
            x,
            seq_lens,
            taps,
            keep_post_embed,
            scratch,
            |i, x, rows, scratch| self.block_forward(&self.layers[i], x, rows, scratch),
        )
    }

    /// One block; queries (and the rows returned) are those of `rows.segments`. Intermediates
    /// live in `scratch`, reused from layer to layer (see [`Scratch`]).
    fn block_forward(
        &self,
        block: &Block,
        x: &[f32],
        rows: &LayerRows,
        scratch: &mut Scratch,
    ) -> Vec<f32> {
        let (d, f) = (self.cfg.dim, self.cfg.ffn_dim);
        let n_rows = rows.positions.len();
        block
            .attention_norm
            .forward_into(x, scratch.normed.sized(n_rows * d));
        block.in_proj.forward_into(
            scratch.normed.get(n_rows * d),
            n_rows,
            scratch.qkv.sized(n_rows * 3 * d),
        );
        let n = rows.q_rows * d;
        let products = Products::bf16_on(block.in_proj.kernel());
        attend(
            &self.cfg,
            &block.rope,
            self.cfg.heads,
            rows,
            products,
            scratch,
        );
        // Residual: the query rows of x, in segment order, plus the projection, written into
        // the next layer's input (the buffer the layer before last returned).
        let mut y = query_rows(x, rows, d, std::mem::take(&mut scratch.spare));
        block.out_proj.forward_add_into(
            scratch.attn.get(n),
            rows.q_rows,
            scratch.proj.sized(n),
            &mut y,
        );
        let q_rows = rows.q_rows;
        block.ffn_norm.forward_into(&y, scratch.normed.sized(n));
        block.w12.forward_into(
            scratch.normed.get(n),
            q_rows,
            scratch.fused.sized(q_rows * 2 * f),
        );
        fastmath::swiglu_into(
            scratch.fused.get(q_rows * 2 * f),
            f,
            scratch.gated.sized(q_rows * f),
        );
        block.w3.forward_add_into(
            scratch.gated.get(q_rows * f),
            q_rows,
            scratch.proj.sized(n),
            &mut y,
        );
        y
    }
}

/// The layer loop every stack shares: the post-embedding norm, each block in turn, the taps.
pub(super) struct Stack<'a> {
    pub(super) dim: usize,
    pub(super) layers: usize,
    pub(super) post_embed_norm: Option<&'a LayerNorm>,
}

impl Stack<'_> {
    /// Runs `block(layer, input, rows, scratch)` for every layer; the last one computes only the
    /// tail rows when the taps ask for them.
    pub(super) fn run(
        &self,
        mut x: Vec<f32>,
        seq_lens: &[usize],
        taps: Taps,
        keep_post_embed: bool,
        scratch: &mut Scratch,
        mut block: impl FnMut(usize, &[f32], &LayerRows, &mut Scratch) -> Vec<f32>,
    ) -> TransformerOutput {
        let d = self.dim;
        let mut out = TransformerOutput::default();
        if let Some(norm) = self.post_embed_norm {
            x = norm.forward(&x);
            if keep_post_embed {
                out.post_embed = Some(x.clone());
            }
        }
        let every_row = LayerRows::new(seq_lens, None);
        for i in 0..self.layers {
            let last = i + 1 == self.layers;
            match taps.tail {
                Some(n) if last => {
                    out.layers
                        .push(block(i, &x, &LayerRows::new(seq_lens, Some(n)), scratch));
                    return out;
                }
                _ => {
                    let y = block(i, &x, &every_row, scratch);
                    scratch.spare = std::mem::replace(&mut x, y);
                }
            }
            if i >= taps.first_layer {
                out.layers.push(match taps.tail {
                    Some(n) => tail_rows(&x, seq_lens, n, d),
                    None => x.clone(),
                });
            }
        }
        out
    }
}

/// Which rows one layer reads and computes.
pub(super) struct LayerRows {
    /// Position of every input row in its sequence.
    pub(super) positions: Vec<usize>,
    /// Each sequence's queries (all rows, or its tail) over all its keys.
    pub(super) segments: Vec<Segment>,
    /// Query rows in all.
    pub(super) q_rows: usize,
}

impl LayerRows {
    fn new(seq_lens: &[usize], tail: Option<usize>) -> Self {
        let segments = segments(seq_lens, tail);
        LayerRows {
            positions: seq_lens.iter().flat_map(|&len| 0..len).collect(),
            q_rows: segments.iter().map(|s| s.q_len).sum(),
            segments,
        }
    }
}

/// Rotary embedding and attention for `heads` heads over the `[rows, 3·heads·head_dim]` q/k/v
/// projection in `scratch.qkv`, written to `scratch.attn` (`[q_rows, heads·head_dim]`).
pub(super) fn attend(
    cfg: &TransformerConfig,
    rope: &Rope,
    heads: usize,
    rows: &LayerRows,
    products: Products,
    scratch: &mut Scratch,
) {
    let width = heads * cfg.head_dim();
    let n_rows = rows.positions.len();
    let qkv = scratch.qkv.sized(n_rows * 3 * width);
    // The scratch may come from a pass over shorter sequences: reuse its angles only when
    // they reach this pass's last position.
    let needed = rows.positions.iter().max().map_or(0, |&p| p + 1);
    let rope_table = match scratch.rope.take() {
        Some(table) if table.serves(rope) && table.len() >= needed => table,
        _ => rope.table(needed),
    };
    rope.apply(
        &rope_table,
        qkv,
        3 * width,
        &[0, width],
        heads,
        &rows.positions,
    );
    scratch.rope = Some(rope_table);
    let qkv = scratch.qkv.get(n_rows * 3 * width);
    let view = |offset| RowView {
        data: qkv,
        stride: 3 * width,
        offset,
    };
    let mask = if cfg.causal {
        AttentionMask::Causal
    } else {
        AttentionMask::Bidirectional
    };
    attention_into(
        view(0),
        view(width),
        view(2 * width),
        &rows.segments,
        heads,
        cfg.head_dim(),
        mask,
        products,
        scratch.attn.sized(rows.q_rows * width),
    );
}

/// The query rows of `x` (`[rows, d]`), in segment order, copied into `into` (reused storage).
pub(super) fn query_rows(x: &[f32], rows: &LayerRows, d: usize, mut into: Vec<f32>) -> Vec<f32> {
    into.clear();
    into.reserve(rows.q_rows * d);
    for s in &rows.segments {
        into.extend_from_slice(&x[s.q_start * d..(s.q_start + s.q_len) * d]);
    }
    into
}

/// A forward pass's intermediates, kept from one layer to the next: every layer of a stack has
/// the same shapes, so after the first one nothing is allocated or zero-filled again (at
/// 560 rows the fused MLP alone is 25 MB, which glibc would otherwise clear on every layer),
/// and the rotary angles are computed once. Kept across passes of the same shapes
/// ([`Transformer::forward_in`]), not even the first layer allocates: the flow head's sampler
/// runs on one thread per group of requests, and glibc's per-thread arenas handed each step's
/// freed buffers back to the kernel, to be faulted in and cleared again the next step.
#[derive(Debug, Default)]
pub struct Scratch {
    pub(super) normed: ScratchBuf,
    pub(super) qkv: ScratchBuf,
    pub(super) attn: ScratchBuf,
    pub(super) proj: ScratchBuf,
    pub(super) fused: ScratchBuf,
    pub(super) gated: ScratchBuf,
    /// The buffer the next block writes its output into (the one before last's input).
    pub(super) spare: Vec<f32>,
    /// The rotary angles, shared by every layer with the same frequencies.
    pub(super) rope: Option<RopeTable>,
}

/// Full-sequence segments, or the last `tail` queries of each sequence over all its keys.
fn segments(seq_lens: &[usize], tail: Option<usize>) -> Vec<Segment> {
    let mut start = 0;
    seq_lens
        .iter()
        .map(|&len| {
            let q_len = tail.map_or(len, |n| n.min(len));
            let seg = Segment {
                q_start: start + len - q_len,
                q_len,
                k_start: start,
                k_len: len,
            };
            start += len;
            seg
        })
        .collect()
}

/// The last `n` rows of each packed sequence.
pub(crate) fn tail_rows(x: &[f32], seq_lens: &[usize], n: usize, d: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(seq_lens.len() * n * d);
    let mut start = 0;
    for &len in seq_lens {
        let from = start + len - n.min(len);
        out.extend_from_slice(&x[from * d..(start + len) * d]);
        start += len;
    }
    out
}
