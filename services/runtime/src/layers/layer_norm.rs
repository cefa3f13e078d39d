//! LayerNorm over the last dimension: `y = (x − mean(x)) / sqrt(var(x) + eps) · γ + β`.
//!
//! Shapes: `x` is `[rows, dim]`; `γ`, `β` are `[dim]`. The variance is the biased one (divide by
//! `dim`), as torch computes it, from two passes in f32 over 16 lanes (mean, then the squares of
//! `x − mean`; see [`fastmath::layer_norm_row`]), as torch's own f32 LayerNorm does; the
//! reference's autocast keeps LayerNorm in f32 too. `eps` always comes from the config
//! (`ln_eps`, `norm_eps`): the golden fixtures show that the ViT's 1e-6 versus the LLM's 1e-5
//! matters.

use rayon::prelude::*;

use super::fastmath;
use crate::weights::Weights;
use crate::Result;

/// A LayerNorm with weight and bias.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f32,
}

impl LayerNorm {
    /// Loads `weight` and `bias` `[dim]` from `vb`.
    pub fn load(vb: &Weights, dim: usize, eps: f64) -> Result<Self> {
        Ok(LayerNorm {
            weight: vb.get("weight", &[dim])?,
            bias: vb.get("bias", &[dim])?,
            eps: eps as f32,
        })
    }

    /// Builds a norm from values.
    pub fn from_parts(weight: Vec<f32>, bias: Vec<f32>, eps: f64) -> Self {
        assert_eq!(weight.len(), bias.len(), "weight and bias widths");
        LayerNorm {
            weight,
            bias,
            eps: eps as f32,
        }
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
                fastmath::layer_norm_row(out_row, row, &self.weight, &self.bias, self.eps)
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

    /// The definition in f64.
    fn reference(x: &[f32], weight: &[f32], bias: &[f32], eps: f64) -> Vec<f32> {
        let dim = weight.len();
        x.chunks_exact(dim)
            .flat_map(|row| {
                let mean = row.iter().map(|&v| v as f64).sum::<f64>() / dim as f64;
                let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
                let inv = 1.0 / (var + eps).sqrt();
                row.iter()
                    .enumerate()
                    .map(move |(i, &v)| {
                        ((v as f64 - mean) * inv * weight[i] as f64 + bias[i] as f64) as f32
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    #[test]
    fn matches_the_f64_definition_to_f32_rounding() {
        let dim = 1000;
        let weight: Vec<f32> = (0..dim).map(|i| 0.5 + (i % 7) as f32 * 0.1).collect();
        let bias: Vec<f32> = (0..dim).map(|i| (i % 5) as f32 * 0.01 - 0.02).collect();
        // Rows with a large mean and a small spread stress the two-pass variance.
        let x: Vec<f32> = (0..3 * dim)
            .map(|i| 40.0 * (i / dim) as f32 + ((i * 37) % 101) as f32 * 0.013)
            .collect();
        let got = LayerNorm::from_parts(weight.clone(), bias.clone(), 1e-5).forward(&x);
        let want = reference(&x, &weight, &bias, 1e-5);
        let worst = want
            .iter()
            .zip(&got)
            .map(|(w, g)| (w - g).abs() / (1.0 + w.abs()))
            .fold(0.0f32, f32::max);
        // f32's mean of rows near 80 with a spread near 0.4 is off by ~80·2⁻²⁴ per rounding,
        // ~1e-5 of the spread: the f32 floor torch's own f32 LayerNorm has.
        assert!(worst < 5e-5, "worst relative difference {worst}");
    }

    #[test]
    fn eps_changes_the_result_for_small_variance_rows() {
        let x = [0.001, -0.001, 0.002, -0.002];
        let a = LayerNorm::from_parts(vec![1.0; 4], vec![0.0; 4], 1e-6).forward(&x);
        let b = LayerNorm::from_parts(vec![1.0; 4], vec![0.0; 4], 1e-5).forward(&x);
        assert!((a[0] - b[0]).abs() > 1e-3);
    }
}
