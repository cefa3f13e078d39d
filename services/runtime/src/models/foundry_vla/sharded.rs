//! The action head's transformer split across a team of threads (`crate::team`).
//!
//! Each member owns a contiguous range of attention heads and of MLP hidden units, and the slices
//! of the block's four projections that go with them (Megatron-LM's split): its rows of `in_proj`
//! (q, k and v of its heads) and of `w12` (gate and value of its units), and its columns of
//! `out_proj` and `w3`, which turn its heads' and units' outputs into a partial sum over the
//! model width. A block is then
//!
//! ```text
//! every member:   n = attention_norm(x); q,k,v = in_proj_m(n); a = attn(rope(q, k), v)
//!                 p_m = out_proj_m(a)                      → sync
//!                 y = x + Σ_m p_m; n = ffn_norm(y); g = swiglu(w12_m(n))
//!                 p'_m = w3_m(g)                           → sync
//!                 x = y + Σ_m p'_m
//! ```
//!
//! Every member keeps its own copy of the residual stream and sums the partials in member order,
//! so the copies stay identical without a broadcast, and the norms, the sums and the sampler
//! around the transformer (a few per cent of the work) simply run on every member. Each weight
//! byte is read by one member only; the partial sums are the only data that crosses threads.
//!
//! Only the action head is split. The LLM's prefill (560 rows, each thread already reading the
//! weights for 280 of them) measured slower as a team: 1.30–1.33 s against 1.13–1.28 s for its
//! bf16 stage, the partial sums of 560 rows crossing between the cores twice per layer.
//!
//! Results differ from the unsplit [`Transformer`] only in the order the reduction of
//! `out_proj` and `w3` is summed (per member, then across members), and they do not depend on
//! the batch: every request's rows go through the same products and the same sums.

use std::ops::Range;
use std::sync::Mutex;

use crate::alloc::ScratchBuf;
use crate::layers::attention::Products;
use crate::layers::{fastmath, LayerNorm, Linear, Rope};
use crate::precision::{KernelKind, Precision};
use crate::team::{balanced_ranges, lock, Member};
use crate::Result;

use super::config::TransformerConfig;
use super::transformer::{
    attend, query_rows, Block, LayerRows, Scratch, Stack, Taps, Transformer, TransformerOutput,
};

/// One member's slices of one block.
#[derive(Clone, Debug)]
struct Shard {
    /// Attention heads of this member.
    heads: usize,
    /// MLP hidden units of this member.
    hidden: usize,
    in_proj: Linear,
    out_proj: Linear,
    w12: Linear,
    w3: Linear,
}

/// A block: the norms and rotary embedding every member runs, and one shard per member.
#[derive(Clone, Debug)]
struct ShardedBlock {
    attention_norm: LayerNorm,
    rope: Rope,
    ffn_norm: LayerNorm,
    shards: Vec<Shard>,
}

/// The transformer stack with every block split into `members` shards.
#[derive(Clone, Debug)]
pub struct ShardedTransformer {
    cfg: TransformerConfig,
    post_embed_norm: Option<LayerNorm>,
    layers: Vec<ShardedBlock>,
    members: usize,
}

impl ShardedTransformer {
    /// Splits `t` into `members` shards per block (fewer for models with fewer heads), moving its
    /// weights: the split model holds the same bytes as the whole one.
    pub fn new(t: Transformer, members: usize) -> Result<Self> {
        let cfg = t.cfg.clone();
        // At most one member per head and per 32 hidden units: no shard is ever empty.
        let members = members.clamp(1, cfg.heads.min(cfg.ffn_dim.div_ceil(32)).max(1));
        let (d, hd) = (cfg.dim, cfg.head_dim());
        let heads = balanced_ranges(cfg.heads, members, 1);
        // Hidden units in multiples of 32: the bf16 kernels pad the reduction to 32.
        let hidden = balanced_ranges(cfg.ffn_dim, members, 32);
        let model_width = 0..d;
        let every_output = std::slice::from_ref(&model_width);
        let layers = t
            .layers
            .into_iter()
            .map(|block| {
                let shards = heads
                    .iter()
                    .zip(&hidden)
                    .map(|(h, f)| {
                        let cols = h.start * hd..h.end * hd;
                        let (ff, fd) = (cfg.ffn_dim, f.clone());
                        Ok(Shard {
                            heads: h.len(),
                            hidden: f.len(),
                            in_proj: block.in_proj.select(
                                &[
                                    cols.clone(),
                                    d + cols.start..d + cols.end,
                                    2 * d + cols.start..2 * d + cols.end,
                                ],
                                0..d,
                            )?,
                            out_proj: block.out_proj.select(every_output, cols)?,
                            w12: block
                                .w12
                                .select(&[fd.clone(), ff + fd.start..ff + fd.end], 0..d)?,
                            w3: block.w3.select(every_output, fd)?,
                        })
                    })
                    .collect::<Result<_>>()?;
                // The whole projections are dropped here, block by block: the split model never
                // holds more than one block's weights twice.
                let Block {
                    attention_norm,
                    rope,
                    ffn_norm,
                    ..
                } = block;
                Ok(ShardedBlock {
                    attention_norm,
                    rope,
                    ffn_norm,
                    shards,
                })
            })
            .collect::<Result<_>>()?;
        Ok(ShardedTransformer {
            cfg,
            post_embed_norm: t.post_embed_norm,
            layers,
            members,
        })
    }

    /// Members a forward pass needs.
    pub fn members(&self) -> usize {
        self.members
    }

    /// The precision the projections run in.
    pub fn precision(&self) -> Precision {
        self.first_shard()
            .map_or(Precision::F32, |s| s.in_proj.precision())
    }

    /// The bf16 kernel of the projections (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.first_shard().and_then(|s| s.in_proj.kernel())
    }

    fn first_shard(&self) -> Option<&Shard> {
        self.layers.first().and_then(|b| b.shards.first())
    }

    /// Bytes held by the projection weights of all shards.
    pub fn weight_bytes(&self) -> usize {
        self.layers
            .iter()
            .flat_map(|b| &b.shards)
            .map(|s| s.in_proj.bytes() + s.out_proj.bytes() + s.w12.bytes() + s.w3.bytes())
            .sum()
    }

    /// [`Transformer::forward_in`] for the shards of `share`: every member of a team passes the
    /// same `x`, `seq_lens` and `taps`, its own `scratch`, and the team's shared `partials`, and
    /// each gets the whole result; a thread that runs [`Share::All`] alone computes every shard
    /// itself, with the same products and sums, so its results are the team's bit for bit.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_in(
        &self,
        share: Share,
        partials: &Partials,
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
            |i, x, rows, scratch| {
                self.block_forward(&share, partials, &self.layers[i], x, rows, scratch)
            },
        )
    }

    fn block_forward(
        &self,
        share: &Share,
        partials: &Partials,
        layer: &ShardedBlock,
        x: &[f32],
        rows: &LayerRows,
        scratch: &mut Scratch,
    ) -> Vec<f32> {
        let d = self.cfg.dim;
        let (n_rows, q_rows) = (rows.positions.len(), rows.q_rows);
        let n = q_rows * d;
        let shards = share.shards(self.members);
        layer
            .attention_norm
            .forward_into(x, scratch.normed.sized(n_rows * d));
        for s in shards.clone() {
            let shard = &layer.shards[s];
            let width = shard.heads * self.cfg.head_dim();
            shard.in_proj.forward_into(
                scratch.normed.get(n_rows * d),
                n_rows,
                scratch.qkv.sized(n_rows * 3 * width),
            );
            let products = Products::bf16_on(shard.in_proj.kernel());
            attend(&self.cfg, &layer.rope, shard.heads, rows, products, scratch);
            shard.out_proj.forward_into(
                scratch.attn.get(q_rows * width),
                q_rows,
                lock(&partials.attention[s]).sized(n),
            );
        }
        share.sync();
        let mut y = query_rows(x, rows, d, std::mem::take(&mut scratch.spare));
        partials.add_all(&partials.attention, &mut y);

        layer.ffn_norm.forward_into(&y, scratch.normed.sized(n));
        for s in shards {
            let shard = &layer.shards[s];
            let f = shard.hidden;
            shard.w12.forward_into(
                scratch.normed.get(n),
                q_rows,
                scratch.fused.sized(q_rows * 2 * f),
            );
            fastmath::swiglu_into(
                scratch.fused.get(q_rows * 2 * f),
                f,
                scratch.gated.sized(q_rows * f),
            );
            shard.w3.forward_into(
                scratch.gated.get(q_rows * f),
                q_rows,
                lock(&partials.mlp[s]).sized(n),
            );
        }
        share.sync();
        partials.add_all(&partials.mlp, &mut y);
        y
    }
}

/// Which shards a thread computes.
#[derive(Clone, Copy)]
pub(crate) enum Share<'a> {
    /// One shard, this member's, in a team of one member per shard.
    Member(&'a Member<'a>),
    /// All of them, on this thread alone.
    All,
}

impl Share<'_> {
    fn shards(&self, total: usize) -> Range<usize> {
        match self {
            Share::Member(m) => m.index()..m.index() + 1,
            Share::All => 0..total,
        }
    }

    fn sync(&self) {
        if let Share::Member(m) = self {
            m.sync();
        }
    }
}

/// The shards' partial sums of one block, one buffer per shard for the attention output and one
/// for the MLP: a member writes only its own shard's, and reads the others' after a sync. Two
/// sets let a member run ahead into the MLP while another is still summing the attention
/// partials.
pub(crate) struct Partials {
    attention: Vec<Mutex<ScratchBuf>>,
    mlp: Vec<Mutex<ScratchBuf>>,
}

impl Partials {
    /// Buffers for `shards` shards.
    pub(crate) fn new(shards: usize) -> Self {
        let buffers = || (0..shards).map(|_| Mutex::default()).collect();
        Partials {
            attention: buffers(),
            mlp: buffers(),
        }
    }

    /// `y += p` for every shard's `p` of `set`, in shard order (the same sums on every member).
    fn add_all(&self, set: &[Mutex<ScratchBuf>], y: &mut [f32]) {
        let len = y.len();
        for partial in set {
            fastmath::add_row(y, lock(partial).get(len));
        }
    }
}
