//! LayerNorm over the last dimension: `y = (x − mean(x)) / sqrt(var(x) + eps) · γ + β`.
//!
//! Shapes: `x` is `[rows, dim]`; `γ`, `β` are `[dim]`. The variance is the biased one (divide by
//! `dim`), as torch computes it. Mean and variance are accumulated in f64 with two passes: one
//! rounding per row instead of one per element keeps the result at the reference's noise floor
//! for any width. `eps` always comes from the config (`ln_eps`, `norm_eps`): the golden fixtures
//! show that the ViT's 1e-6 versus the LLM's 1e-5 matters.
//!
//! A norm loaded for a bf16 model computes the same two passes in f32 over 16 lanes (see
//! [`fastmath::layer_norm_row`]), as the reference's autocast keeps LayerNorm in f32: the
//! scalar f64 loop was a few percent of a bf16 replan, and its extra precision sits far below
//! the bf16 rounding of the products that read the result.

use rayon::prelude::*;

use super::fastmath;
use crate::precision::Precision;
use crate::weights::Weights;
use crate::Result;

/// A LayerNorm with weight and bias.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f64,
    precision: Precision,
}

impl LayerNorm {
    /// Loads `weight` and `bias` `[dim]` from `vb`, for the view's precision.
    pub fn load(vb: &Weights, dim: usize, eps: f64) -> Result<Self> {
        Ok(LayerNorm {
            weight: vb.get("weight", &[dim])?,
            bias: vb.get("bias", &[dim])?,
            eps,
            precision: vb.precision(),
        })
    }

    /// Builds an f32-path norm from values.
    pub fn from_parts(weight: Vec<f32>, bias: Vec<f32>, eps: f64) -> Self {
        assert_eq!(weight.len(), bias.len(), "weight and bias widths");
        LayerNorm {
            weight,
            bias,
            eps,
            precision: Precision::F32,
        }
    }

    /// The same norm computed as for a model of `precision`.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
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
        if self.precision == Precision::Bf16 {
            let eps = self.eps as f32;
            out.par_chunks_exact_mut(dim)
                .zip(x.par_chunks_exact(dim))
                .for_each(|(out_row, row)| {
                    fastmath::layer_norm_row(out_row, row, &self.weight, &self.bias, eps)
                });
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
    fn the_bf16_path_norm_matches_the_f64_one_to_f32_rounding() {
        let dim = 1000;
        let weight: Vec<f32> = (0..dim).map(|i| 0.5 + (i % 7) as f32 * 0.1).collect();
        let bias: Vec<f32> = (0..dim).map(|i| (i % 5) as f32 * 0.01 - 0.02).collect();
        // Rows with a large mean and a small spread stress the two-pass variance.
        let x: Vec<f32> = (0..3 * dim)
            .map(|i| 40.0 * (i / dim) as f32 + ((i * 37) % 101) as f32 * 0.013)
            .collect();
        let exact = LayerNorm::from_parts(weight.clone(), bias.clone(), 1e-5);
        let fast = exact.clone().with_precision(Precision::Bf16);
        let (want, got) = (exact.forward(&x), fast.forward(&x));
        let worst = want
            .iter()
            .zip(&got)
            .map(|(w, g)| (w - g).abs() / (1.0 + w.abs()))
            .fold(0.0f32, f32::max);
        // f32's mean of rows near 80 with a spread near 0.4 is off by ~80·2⁻²⁴ per rounding,
        // ~1e-5 of the spread: the f32 floor torch's own f32 LayerNorm has; bf16 is 4e-3.
        assert!(worst < 5e-5, "worst relative difference {worst}");
        assert_ne!(want, got, "the bf16 path takes its own code");
    }

    #[test]
    fn eps_changes_the_result_for_small_variance_rows() {
        let x = [0.001, -0.001, 0.002, -0.002];
        let a = LayerNorm::from_parts(vec![1.0; 4], vec![0.0; 4], 1e-6).forward(&x);
        let b = LayerNorm::from_parts(vec![1.0; 4], vec![0.0; 4], 1e-5).forward(&x);
        assert!((a[0] - b[0]).abs() > 1e-3);
    }
}
