//! One VAT block: the vision stream, the action stream and the FiLM that couples the task to it
//! (spec §5, `blocks.{l}.*`).
//!
//! In: the block input `x_l = [a | v]`, held as two packed buffers — action tokens
//! `[B·A, D]` and visual tokens `[B·C·P, D]` — plus each sample's FiLM `(γ, β)`. Out: the same
//! two buffers, updated in place. In order:
//!
//! 1. `a_mod = a ⊙ (1 + γ) + β` (query path only; the residual keeps `a`);
//! 2. `â = LN(norm1_act)(a_mod)`, `v̂ = LN(norm1_non_act)(v)`;
//! 3. vision: `qkv_non_act(v̂)` rows `[q | k | v]`, softmax attention inside each camera only
//!    (one [`Segment`] per camera per sample), `proj_non_act`;
//! 4. action: `q_act(â)` against `kv_act(v̂)` rows `[k | v]`, every visual key of the sample's
//!    cameras, no action key (one segment per sample), `proj_act`;
//! 5. `x' = x + attn`; 6–7. `x'' = x' + mlp(LN(norm2)(x'))`, fc1 → erf GELU → fc2, per stream.
//!
//! FiLM is `Linear(4D→2D)(GELU(Linear(D→4D)(task_emb)))`, γ the first D channels. Because the
//! task id takes at most `num_task_embeddings` values, [`Film::fold`] evaluates it once for every
//! row of the task table and keeps only the `[tasks, 2D]` result; since every product here is
//! row-independent, the folded rows are bitwise the ones the MLP gives per request.

use crate::layers::attention::{attention, AttentionMask, Products, RowView, Segment};
use crate::layers::fastmath;
use crate::layers::{LayerNorm, Linear};
use crate::trace::{record, Trace};
use crate::weights::Weights;
use crate::Result;

use super::config::VatConfig;

/// fc1 → exact GELU → fc2 (`mlp_act`, `mlp_non_act`).
#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    fn load(vb: &Weights, d: usize, hidden: usize) -> Result<Self> {
        Ok(Mlp {
            fc1: Linear::load(&vb.pp("fc1"), d, hidden, true)?,
            fc2: Linear::load(&vb.pp("fc2"), hidden, d, true)?,
        })
    }

    fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut h = self.fc1.forward(x, rows);
        fastmath::gelu_erf(&mut h);
        self.fc2.forward(&h, rows)
    }
}

/// A block's FiLM: the MLP as checkpointed, or its values for every task id.
#[derive(Clone, Debug)]
pub(crate) enum Film {
    /// `film_modulator.0` (D→4D) and `film_modulator.2` (4D→2D).
    Mlp { fc1: Linear, fc2: Linear },
    /// `[tasks, 2D]`: row `t` is `[γ | β]` of task `t`.
    Table { rows: Vec<f32>, width: usize },
}

impl Film {
    fn load(vb: &Weights, d: usize) -> Result<Self> {
        Ok(Film::Mlp {
            fc1: Linear::load(&vb.pp("0"), d, 4 * d, true)?,
            fc2: Linear::load(&vb.pp("2"), 4 * d, 2 * d, true)?,
        })
    }

    fn mlp(fc1: &Linear, fc2: &Linear, task_emb: &[f32], rows: usize) -> Vec<f32> {
        let mut h = fc1.forward(task_emb, rows);
        fastmath::gelu_erf(&mut h);
        fc2.forward(&h, rows)
    }

    /// Replaces the MLP by its values on every row of `table` (`[tasks, D]`).
    pub(crate) fn fold(&mut self, table: &[f32], tasks: usize) {
        if let Film::Mlp { fc1, fc2 } = self {
            let rows = Film::mlp(fc1, fc2, table, tasks);
            let width = fc2.out_features();
            *self = Film::Table { rows, width };
        }
    }

    /// `[B, 2D]` `(γ | β)` per sample, from the task ids and their embedding rows `[B, D]`.
    fn params(&self, task_ids: &[u32], task_emb: &[f32]) -> Vec<f32> {
        match self {
            Film::Mlp { fc1, fc2 } => Film::mlp(fc1, fc2, task_emb, task_ids.len()),
            Film::Table { rows, width } => task_ids
                .iter()
                .flat_map(|&t| {
                    let at = t as usize * width;
                    rows[at..at + width].iter().copied()
                })
                .collect(),
        }
    }
}

/// The two token streams of a packed batch.
#[derive(Clone, Debug)]
pub(crate) struct Streams {
    /// Samples.
    pub batch: usize,
    /// `[B·A, D]`.
    pub act: Vec<f32>,
    /// `[B·C·P, D]`.
    pub vis: Vec<f32>,
}

/// `[B, A + V, D]` from the per-sample action `[A, D]` and visual `[V, D]` parts.
pub(crate) fn join(act: &[f32], vis: &[f32], batch: usize) -> Vec<f32> {
    let (pa, pv) = (act.len() / batch.max(1), vis.len() / batch.max(1));
    let mut out = Vec::with_capacity(act.len() + vis.len());
    for b in 0..batch {
        out.extend_from_slice(&act[b * pa..(b + 1) * pa]);
        out.extend_from_slice(&vis[b * pv..(b + 1) * pv]);
    }
    out
}

/// One block's weights.
#[derive(Clone, Debug)]
pub(crate) struct VatBlock {
    norm1_act: LayerNorm,
    norm1_non_act: LayerNorm,
    qkv_non_act: Linear,
    q_act: Linear,
    kv_act: Linear,
    proj_non_act: Linear,
    proj_act: Linear,
    norm2_act: LayerNorm,
    norm2_non_act: LayerNorm,
    mlp_non_act: Mlp,
    mlp_act: Mlp,
    pub(crate) film: Film,
}

impl VatBlock {
    /// Loads `blocks.{l}.*` (the view is already under that prefix).
    pub(crate) fn load(vb: &Weights, cfg: &VatConfig) -> Result<Self> {
        let (d, eps) = (cfg.dim, cfg.eps);
        let attn = vb.pp("attn");
        Ok(VatBlock {
            norm1_act: LayerNorm::load(&vb.pp("norm1_act"), d, eps)?,
            norm1_non_act: LayerNorm::load(&vb.pp("norm1_non_act"), d, eps)?,
            qkv_non_act: Linear::load(&attn.pp("qkv_non_act"), d, 3 * d, true)?,
            q_act: Linear::load(&attn.pp("q_act"), d, d, true)?,
            kv_act: Linear::load(&attn.pp("kv_act"), d, 2 * d, true)?,
            proj_non_act: Linear::load(&attn.pp("proj_non_act"), d, d, true)?,
            proj_act: Linear::load(&attn.pp("proj_act"), d, d, true)?,
            norm2_act: LayerNorm::load(&vb.pp("norm2_act"), d, eps)?,
            norm2_non_act: LayerNorm::load(&vb.pp("norm2_non_act"), d, eps)?,
            mlp_non_act: Mlp::load(&vb.pp("mlp_non_act"), d, cfg.mlp_hidden)?,
            mlp_act: Mlp::load(&vb.pp("mlp_act"), d, cfg.mlp_hidden)?,
            film: Film::load(&vb.pp("film_modulator"), d)?,
        })
    }

    /// Runs the block on `s` in place. `task_emb` is `[B, D]`; ids must be in range.
    pub(crate) fn forward(
        &self,
        s: &mut Streams,
        task_ids: &[u32],
        task_emb: &[f32],
        cfg: &VatConfig,
        mut trace: Option<&mut Trace>,
    ) {
        let (d, b) = (cfg.dim, s.batch);
        let (na, nv, p) = (cfg.action_tokens(), cfg.visual_tokens(), cfg.patches());
        let (act_rows, vis_rows) = (b * na, b * nv);
        let film = self.film.params(task_ids, task_emb);
        let mut a_mod = s.act.clone();
        for (sample, params) in a_mod.chunks_exact_mut(na * d).zip(film.chunks_exact(2 * d)) {
            let (gamma, beta) = params.split_at(d);
            for row in sample.chunks_exact_mut(d) {
                for ((x, g), be) in row.iter_mut().zip(gamma).zip(beta) {
                    *x = *x * (1.0 + g) + be;
                }
            }
        }
        record(&mut trace, |t| {
            let half = |second: bool| -> Vec<f32> {
                film.chunks_exact(2 * d)
                    .flat_map(|r| if second { &r[d..] } else { &r[..d] })
                    .copied()
                    .collect()
            };
            t.push("film_gamma", &[b, 1, d], &half(false));
            t.push("film_beta", &[b, 1, d], &half(true));
            t.push("act_modulated", &[b, na, d], &a_mod);
        });
        let a_hat = self.norm1_act.forward(&a_mod);
        let v_hat = self.norm1_non_act.forward(&s.vis);
        record(&mut trace, |t| {
            t.push("norm1_act_out", &[b, na, d], &a_hat);
            t.push("norm1_vis_out", &[b, nv, d], &v_hat);
        });
        let heads = cfg.heads;
        let hd = cfg.head_dim();

        let qkv = self.qkv_non_act.forward(&v_hat, vis_rows);
        let cameras: Vec<Segment> = (0..b * cfg.cameras)
            .map(|i| Segment {
                q_start: i * p,
                q_len: p,
                k_start: i * p,
                k_len: p,
            })
            .collect();
        let vis_attn = attention(
            view(&qkv, 3 * d, 0),
            view(&qkv, 3 * d, d),
            view(&qkv, 3 * d, 2 * d),
            &cameras,
            heads,
            hd,
            AttentionMask::Bidirectional,
            Products::for_kernel(self.qkv_non_act.kernel()),
        );
        let vis_attn = self.proj_non_act.forward(&vis_attn, vis_rows);

        let q = self.q_act.forward(&a_hat, act_rows);
        let kv = self.kv_act.forward(&v_hat, vis_rows);
        let samples: Vec<Segment> = (0..b)
            .map(|i| Segment {
                q_start: i * na,
                q_len: na,
                k_start: i * nv,
                k_len: nv,
            })
            .collect();
        let act_attn = attention(
            view(&q, d, 0),
            view(&kv, 2 * d, 0),
            view(&kv, 2 * d, d),
            &samples,
            heads,
            hd,
            AttentionMask::Bidirectional,
            Products::for_kernel(self.q_act.kernel()),
        );
        let act_attn = self.proj_act.forward(&act_attn, act_rows);
        record(&mut trace, |t| {
            t.push("attn_out", &[b, na + nv, d], &join(&act_attn, &vis_attn, b))
        });
        add(&mut s.act, &act_attn);
        add(&mut s.vis, &vis_attn);

        let a_norm = self.norm2_act.forward(&s.act);
        let v_norm = self.norm2_non_act.forward(&s.vis);
        let a_mlp = self.mlp_act.forward(&a_norm, act_rows);
        let v_mlp = self.mlp_non_act.forward(&v_norm, vis_rows);
        record(&mut trace, |t| {
            t.push("norm2_act_out", &[b, na, d], &a_norm);
            t.push("norm2_vis_out", &[b, nv, d], &v_norm);
            t.push("mlp_act_out", &[b, na, d], &a_mlp);
            t.push("mlp_vis_out", &[b, nv, d], &v_mlp);
        });
        add(&mut s.act, &a_mlp);
        add(&mut s.vis, &v_mlp);
        record(&mut trace, |t| {
            t.push("block_outputs", &[b, na + nv, d], &join(&s.act, &s.vis, b))
        });
    }
}

fn view(data: &[f32], stride: usize, offset: usize) -> RowView<'_> {
    RowView {
        data,
        stride,
        offset,
    }
}

fn add(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}
