//! The L1 regression head: an MLP-ResNet from action tokens to one action per step (spec §6,
//! `L1RegressionActionHead` in `prismatic/models/action_heads.py`, keys `model.*`).
//!
//! In: the last block's action tokens `[B, chunk·action_dim, D]`, read as
//! `[B·chunk, action_dim·D]` (tokens are step-major, so step `s` is the concatenation of tokens
//! `s·action_dim … s·action_dim + action_dim − 1`: a plain reshape). Out: normalised actions
//! `[B·chunk, out]`.
//!
//! `h = ReLU(fc1(LN(layer_norm1)(x)))`; for each residual block `h ← h + ReLU(ffn.1(LN(ffn.0)(h)))`;
//! `y = fc2(LN(layer_norm2)(h))`. Every LayerNorm here has the head's own eps (1e-5), not the
//! backbone's 1e-6; the golden tight check is what catches that.

use crate::layers::{LayerNorm, Linear};
use crate::trace::{record, Trace};
use crate::weights::Weights;
use crate::Result;

use super::config::VatConfig;

/// `model.*` of the action-head checkpoint.
#[derive(Clone, Debug)]
pub struct L1RegressionHead {
    layer_norm1: LayerNorm,
    fc1: Linear,
    resblocks: Vec<(LayerNorm, Linear)>,
    layer_norm2: LayerNorm,
    fc2: Linear,
    out: usize,
    hidden: usize,
}

impl L1RegressionHead {
    /// Loads from the view under `model`.
    pub fn load(vb: &Weights, cfg: &VatConfig) -> Result<Self> {
        let (inp, hidden, eps) = (cfg.head_in(), cfg.head_hidden, cfg.head_eps);
        let resblocks = (0..cfg.head_resblocks)
            .map(|j| {
                let ffn = vb.pp(format!("mlp_resnet_blocks.{j}")).pp("ffn");
                Ok((
                    LayerNorm::load(&ffn.pp("0"), hidden, eps)?,
                    Linear::load(&ffn.pp("1"), hidden, hidden, true)?,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(L1RegressionHead {
            layer_norm1: LayerNorm::load(&vb.pp("layer_norm1"), inp, eps)?,
            fc1: Linear::load(&vb.pp("fc1"), inp, hidden, true)?,
            resblocks,
            layer_norm2: LayerNorm::load(&vb.pp("layer_norm2"), hidden, eps)?,
            fc2: Linear::load(&vb.pp("fc2"), hidden, cfg.head_out, true)?,
            out: cfg.head_out,
            hidden,
        })
    }

    /// `[rows, action_dim·D] → [rows, out]`, rows = `B·chunk`. The trace shapes use `batch`.
    pub fn forward(&self, x: &[f32], batch: usize, mut trace: Option<&mut Trace>) -> Vec<f32> {
        let width = self.layer_norm1.dim();
        let rows = x.len() / width.max(1);
        let chunk = rows / batch.max(1);
        record(&mut trace, |t| {
            t.set(
                "head_input_rearranged",
                vec![batch, chunk, width],
                x.to_vec(),
            )
        });
        let normed = self.layer_norm1.forward(x);
        record(&mut trace, |t| {
            t.set("head_ln1_out", vec![batch, chunk, width], normed.clone())
        });
        let mut h = self.fc1.forward(&normed, rows);
        relu(&mut h);
        record(&mut trace, |t| {
            t.set(
                "head_fc1_relu_out",
                vec![batch, chunk, self.hidden],
                h.clone(),
            )
        });
        for (norm, linear) in &self.resblocks {
            let mut r = linear.forward(&norm.forward(&h), rows);
            relu(&mut r);
            for (a, b) in h.iter_mut().zip(&r) {
                *a += b;
            }
            record(&mut trace, |t| {
                t.push("head_resblock_outputs", &[batch, chunk, self.hidden], &h)
            });
        }
        let normed = self.layer_norm2.forward(&h);
        record(&mut trace, |t| {
            t.set(
                "head_ln2_out",
                vec![batch, chunk, self.hidden],
                normed.clone(),
            )
        });
        let y = self.fc2.forward(&normed, rows);
        record(&mut trace, |t| {
            t.set(
                "normalized_actions",
                vec![batch, chunk, self.out],
                y.clone(),
            )
        });
        y
    }
}

fn relu(x: &mut [f32]) {
    // `max(0)` would turn NaN into 0; torch's ReLU lets it through, and so does this.
    for v in x {
        if *v < 0.0 {
            *v = 0.0;
        }
    }
}
