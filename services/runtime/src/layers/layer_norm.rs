//! LayerNorm over the last dimension: `y = (x − mean(x)) / sqrt(var(x) + eps) · γ + β`.
//!
//! Shapes: `x` is `[rows, dim]`; `γ`, `β` are `[dim]`. The variance is the biased one (divide by
//! `dim`), as torch computes it. Mean and variance are accumulated in f64 with two passes: one
//! rounding per row instead of one per element keeps the result at the reference's noise floor
//! for any width. `eps` always comes from the config (`ln_eps`, `norm_eps`): the golden fixtures
//! show that the ViT's 1e-6 versus the LLM's 1e-5 matters.

use rayon::prelude::*;

use crate::weights::Weights;
use crate::Result;

/// A LayerNorm with weight and bias.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f64,
}

impl LayerNorm {
    /// Loads `weight` and `bias` `[dim]` from `vb`.
    pub fn load(vb: &Weights, dim: usize, eps: f64) -> Result<Self> {
        Ok(LayerNorm {
            weight: vb.get("weight", &[dim])?,
            bias: vb.get("bias", &[dim])?,
            eps,
        })
    }

    /// Builds a norm from values.
    pub fn from_parts(weight: Vec<f32>, bias: Vec<f32>, eps: f64) -> Self {
        assert_eq!(weight.len(), bias.len(), "weight and bias widths");
        LayerNorm { weight, bias, eps }
    }

    /// Normalised width.
    pub fn dim(&self) -> usize {
        self.weight.len()
    }

    /// `[rows, dim] → [rows, dim]`.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; x.len()];
        self.forward_into(x, &mut out);
        out
    }

    /// Like [`forward`](Self::forward), writing into `out`.
    pub fn forward_into(&self, x: &[f32], out: &mut [f32]) {
        let dim = self.dim();
        if dim == 0 {
            return;
        }
        out.par_chunks_exact_mut(dim)
            .zip(x.par_chunks_exact(dim))
            .for_each(|(out_row, row)| {
                let mean = row.iter().map(|&v| v as f64).sum::<f64>() / dim as f64;
                let var = row
                    .iter()
                    .map(|&v| {
                        let d = v as f64 - mean;
                        d * d
                    })
                    .sum::<f64>()
                    / dim as f64;
                let inv = 1.0 / (var + self.eps).sqrt();
                for (i, (y, &v)) in out_row.iter_mut().zip(row).enumerate() {
                    let normed = ((v as f64 - mean) * inv) as f32;
                    *y = normed * self.weight[i] + self.bias[i];
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalises_each_row_then_applies_gain_and_bias() {
        let norm = LayerNorm::from_parts(vec![2.0, 2.0, 2.0, 2.0], vec![1.0, 1.0, 1.0, 1.0], 0.0);
        let y = norm.forward(&[1.0, 2.0, 3.0, 4.0, 5.0, 5.0, 5.0, 5.0]);
        // Row 1: mean 2.5, var 1.25 → (x − 2.5)/√1.25.
        let s = 1.25f64.sqrt();
        let expected = [-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s];
        for (got, want) in y[..4].iter().zip(expected) {
            assert!((*got as f64 - (want * 2.0 + 1.0)).abs() < 1e-6);
        }
        // A constant row with eps 0 would divide by zero; with eps it maps to the bias.
        let norm = LayerNorm::from_parts(vec![1.0; 4], vec![0.25; 4], 1e-5);
        assert_eq!(norm.forward(&[5.0; 4]), vec![0.25; 4]);
    }

    #[test]
    fn eps_changes_the_result_for_small_variance_rows() {
        let x = [0.001, -0.001, 0.002, -0.002];
        let a = LayerNorm::from_parts(vec![1.0; 4], vec![0.0; 4], 1e-6).forward(&x);
        let b = LayerNorm::from_parts(vec![1.0; 4], vec![0.0; 4], 1e-5).forward(&x);
        assert!((a[0] - b[0]).abs() > 1e-3);
    }
}
