//! Rotary position embedding, rotate-half (NeoX) form.
//!
//! For a head vector `x` of width `d` at position `p`, with `inv_freq[j]` for `j < d/2`:
//! `θ_j = f32(p) · inv_freq[j]`, and
//! `x'[j] = x[j]·cos θ_j − x[j + d/2]·sin θ_j`,
//! `x'[j + d/2] = x[j + d/2]·cos θ_j + x[j]·sin θ_j`.
//! That is `x·cos + rotate_half(x)·sin` with the cos/sin table repeated over both halves, as
//! vla_foundry computes it. The `inv_freq` values are read from the checkpoint's saved buffer
//! (`attention.pos_embed.inv_freq`) and angles are formed in f32, which keeps the port at the
//! reference's floor.

use crate::weights::Weights;
use crate::Result;

/// Rotary embedding for one attention layer.
#[derive(Clone, Debug)]
pub struct Rope {
    inv_freq: Vec<f32>,
}

impl Rope {
    /// Loads `inv_freq` `[head_dim / 2]` from `vb`.
    pub fn load(vb: &Weights, head_dim: usize) -> Result<Self> {
        Ok(Rope {
            inv_freq: vb.get("inv_freq", &[head_dim / 2])?,
        })
    }

    /// The standard table `base^(−2j/d)`, for freshly initialised models.
    pub fn with_base(head_dim: usize, base: f32) -> Self {
        let half = head_dim / 2;
        let inv_freq = (0..half)
            .map(|j| 1.0 / base.powf((2 * j) as f32 / head_dim as f32))
            .collect();
        Rope { inv_freq }
    }

    /// The frequencies, for writing checkpoints.
    pub fn inv_freq(&self) -> &[f32] {
        &self.inv_freq
    }

    /// Rotates, in place, `heads` head vectors per row of `x` (row stride `stride`, head 0 at
    /// column `offset`), row `r` being at position `positions[r]`.
    pub fn apply(
        &self,
        x: &mut [f32],
        stride: usize,
        offset: usize,
        heads: usize,
        positions: &[usize],
    ) {
        let half = self.inv_freq.len();
        let head_dim = 2 * half;
        let mut cos = vec![0.0f32; half];
        let mut sin = vec![0.0f32; half];
        for (r, &pos) in positions.iter().enumerate() {
            for j in 0..half {
                let theta = pos as f32 * self.inv_freq[j];
                cos[j] = libm::cosf(theta);
                sin[j] = libm::sinf(theta);
            }
            let row = &mut x[r * stride..(r + 1) * stride];
            for h in 0..heads {
                let base = offset + h * head_dim;
                for j in 0..half {
                    let a = row[base + j];
                    let b = row[base + half + j];
                    row[base + j] = a * cos[j] - b * sin[j];
                    row[base + half + j] = b * cos[j] + a * sin[j];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_zero_is_identity_and_rotation_preserves_norms() {
        let rope = Rope::with_base(4, 10000.0);
        let mut x = vec![1.0, 2.0, 3.0, 4.0];
        rope.apply(&mut x, 4, 0, 1, &[0]);
        assert_eq!(x, vec![1.0, 2.0, 3.0, 4.0]);
        rope.apply(&mut x, 4, 0, 1, &[5]);
        let norm = |v: &[f32]| v.iter().map(|a| a * a).sum::<f32>();
        assert!((norm(&x) - 30.0).abs() < 1e-4);
        // Rotate-half pairs element j with j + d/2, not with its neighbour.
        let theta = 5.0f32; // inv_freq[0] = 1
        assert!((x[0] - (1.0 * theta.cos() - 3.0 * theta.sin())).abs() < 1e-6);
    }

    #[test]
    fn relative_positions_give_the_same_dot_product() {
        let rope = Rope::with_base(8, 10000.0);
        let q0: Vec<f32> = (0..8).map(|i| i as f32 * 0.3 - 1.0).collect();
        let k0: Vec<f32> = (0..8).map(|i| 1.0 - i as f32 * 0.2).collect();
        let dot_at = |pq, pk| {
            let (mut q, mut k) = (q0.clone(), k0.clone());
            rope.apply(&mut q, 8, 0, 1, &[pq]);
            rope.apply(&mut k, 8, 0, 1, &[pk]);
            q.iter().zip(&k).map(|(a, b)| a * b).sum::<f32>()
        };
        assert!((dot_at(7, 3) - dot_at(14, 10)).abs() < 1e-4);
    }
}
