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

use rayon::prelude::*;

use crate::layers::fastmath;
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

    /// The cos/sin table of positions `0..positions`, for [`Rope::apply`].
    pub fn table(&self, positions: usize) -> RopeTable {
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(positions * half);
        let mut sin = Vec::with_capacity(positions * half);
        for p in 0..positions {
            for &f in &self.inv_freq {
                let theta = p as f32 * f;
                cos.push(libm::cosf(theta));
                sin.push(libm::sinf(theta));
            }
        }
        RopeTable {
            inv_freq: self.inv_freq.clone(),
            positions,
            cos,
            sin,
        }
    }

    /// Rotates, in place, `heads` head vectors at each column offset of `offsets` per row of `x`
    /// (row stride `stride`), row `r` being at position `positions[r]`. `table` is one made by
    /// [`Rope::table`] of a rope with the same frequencies ([`RopeTable::serves`]) covering every
    /// position, so a stack of layers shares one. Rows are split over the rayon pool.
    pub fn apply(
        &self,
        table: &RopeTable,
        x: &mut [f32],
        stride: usize,
        offsets: &[usize],
        heads: usize,
        positions: &[usize],
    ) {
        assert!(
            table.serves(self),
            "rope table built from other frequencies"
        );
        let half = self.inv_freq.len();
        let head_dim = 2 * half;
        x.par_chunks_exact_mut(stride)
            .zip(positions.par_iter())
            .with_min_len(ROWS_PER_TASK)
            .for_each(|(row, &pos)| {
                assert!(
                    pos < table.positions,
                    "position {pos} outside the rope table"
                );
                let cos = &table.cos[pos * half..(pos + 1) * half];
                let sin = &table.sin[pos * half..(pos + 1) * half];
                for &offset in offsets {
                    for h in 0..heads {
                        let base = offset + h * head_dim;
                        let (lo, hi) = row[base..base + head_dim].split_at_mut(half);
                        // Compiled for AVX-512 where the CPU has it: baseline-compiled (SSE),
                        // the rotation was 1.7% of a bf16 LLM pass.
                        fastmath::rotate_halves(lo, hi, cos, sin);
                    }
                }
            });
    }
}

/// Rows per rayon task when rotating: a row is only a few thousand multiply-adds.
const ROWS_PER_TASK: usize = 16;

/// Precomputed `cos θ`, `sin θ` of positions `0..positions` for one set of frequencies.
///
/// The angles are the same in every layer of a stack (the checkpoint saves one identical
/// `inv_freq` per layer), so a forward pass computes them once instead of once per row, per
/// layer and per tensor; values are bit-identical to computing them in place.
#[derive(Clone, Debug)]
pub struct RopeTable {
    inv_freq: Vec<f32>,
    positions: usize,
    cos: Vec<f32>,
    sin: Vec<f32>,
}

impl RopeTable {
    /// Positions the table holds angles for (`0..len()`).
    pub fn len(&self) -> usize {
        self.positions
    }

    /// Whether the table holds no position.
    pub fn is_empty(&self) -> bool {
        self.positions == 0
    }

    /// Whether the table was built from `rope`'s frequencies (bit for bit).
    pub fn serves(&self, rope: &Rope) -> bool {
        self.inv_freq.len() == rope.inv_freq.len()
            && self
                .inv_freq
                .iter()
                .zip(&rope.inv_freq)
                .all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_zero_is_identity_and_rotation_preserves_norms() {
        let rope = Rope::with_base(4, 10000.0);
        let mut x = vec![1.0, 2.0, 3.0, 4.0];
        rope.apply(&rope.table(1), &mut x, 4, &[0], 1, &[0]);
        assert_eq!(x, vec![1.0, 2.0, 3.0, 4.0]);
        rope.apply(&rope.table(6), &mut x, 4, &[0], 1, &[5]);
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
            rope.apply(&rope.table(pq + 1), &mut q, 8, &[0], 1, &[pq]);
            rope.apply(&rope.table(pk + 1), &mut k, 8, &[0], 1, &[pk]);
            q.iter().zip(&k).map(|(a, b)| a * b).sum::<f32>()
        };
        assert!((dot_at(7, 3) - dot_at(14, 10)).abs() < 1e-4);
    }

    #[test]
    fn a_shared_table_rotates_exactly_like_angles_computed_per_row() {
        let rope = Rope::with_base(8, 10000.0);
        let (heads, width) = (2, 16);
        let stride = 3 * width;
        let positions = [0, 3, 1, 7, 7, 2];
        let x: Vec<f32> = (0..positions.len() * stride)
            .map(|i| (i % 13) as f32 * 0.25 - 1.5)
            .collect();
        // The definition, one row and one head at a time.
        let mut want = x.clone();
        for (r, &p) in positions.iter().enumerate() {
            for offset in [0, width] {
                for h in 0..heads {
                    let base = r * stride + offset + h * 8;
                    for j in 0..4 {
                        let theta = p as f32 * rope.inv_freq[j];
                        let (c, s) = (libm::cosf(theta), libm::sinf(theta));
                        let (a, b) = (want[base + j], want[base + 4 + j]);
                        want[base + j] = a * c - b * s;
                        want[base + 4 + j] = b * c + a * s;
                    }
                }
            }
        }
        let table = rope.table(8);
        let mut got = x.clone();
        rope.apply(&table, &mut got, stride, &[0, width], heads, &positions);
        assert_eq!(got, want, "q and k rotated, v untouched");
        assert!(table.serves(&rope));
        assert!(!table.serves(&Rope::with_base(8, 500.0)));
    }
}
