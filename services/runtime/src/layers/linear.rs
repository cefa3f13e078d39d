//! Linear layers: `y = x · Wᵀ + b`, with the product done by faer.
//!
//! Shapes: `x` is `[rows, in]`, `W` is `[out, in]` (PyTorch's `nn.Linear` layout, as stored in
//! the checkpoint), `b` is `[out]`, `y` is `[rows, out]`. faer reads `W` transposed in place
//! through strides, so weights are used exactly as loaded.

use faer::{Accum, MatMut, MatRef, Par};

use crate::weights::Weights;
use crate::Result;

/// Below this many multiply-adds a product runs on the calling thread: splitting tiny products
/// over the rayon pool costs more than it saves.
const PARALLEL_MIN_FLOPS: usize = 1 << 20;

/// `out[m×n] (+)= a[m×k] · b[n×k]ᵀ`, all row-major.
///
/// Each output row is bitwise independent of the other rows, which is what makes batching
/// invisible in the results: faer's blocked kernel computes a row the same way whatever `m` is
/// (checked for m ≥ 2), but it sends a single row down a matrix-vector path with another
/// summation order. A lone row is therefore computed as the first of two.
pub fn matmul_transposed(
    a: &[f32],
    m: usize,
    k: usize,
    b: &[f32],
    n: usize,
    out: &mut [f32],
    accumulate: bool,
) {
    debug_assert_eq!(a.len(), m * k);
    debug_assert_eq!(b.len(), n * k);
    debug_assert_eq!(out.len(), m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            out.fill(0.0);
        }
        return;
    }
    if m == 1 {
        let mut a2 = Vec::with_capacity(2 * k);
        a2.extend_from_slice(a);
        a2.extend_from_slice(a);
        let mut out2 = vec![0.0; 2 * n];
        matmul_transposed(&a2, 2, k, b, n, &mut out2, false);
        if accumulate {
            for (o, v) in out.iter_mut().zip(&out2[..n]) {
                *o += v;
            }
        } else {
            out.copy_from_slice(&out2[..n]);
        }
        return;
    }
    let par = if m * n * k >= PARALLEL_MIN_FLOPS {
        Par::rayon(0)
    } else {
        Par::Seq
    };
    let lhs = MatRef::from_row_major_slice(a, m, k);
    let rhs = MatRef::from_row_major_slice(b, n, k).transpose();
    let dst = MatMut::from_row_major_slice_mut(out, m, n);
    let accum = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    faer::linalg::matmul::matmul(dst, accum, lhs, rhs, 1.0f32, par);
}

/// A fully connected layer with optional bias.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    in_features: usize,
    out_features: usize,
}

impl Linear {
    /// Loads `weight` `[out, in]` (and `bias` `[out]` when `bias` is true) from `vb`.
    pub fn load(vb: &Weights, in_features: usize, out_features: usize, bias: bool) -> Result<Self> {
        let weight = vb.get("weight", &[out_features, in_features])?;
        let bias = if bias {
            Some(vb.get("bias", &[out_features])?)
        } else {
            None
        };
        Ok(Linear {
            weight,
            bias,
            in_features,
            out_features,
        })
    }

    /// Builds a layer from values (for tests and random initialisation).
    pub fn from_parts(
        weight: Vec<f32>,
        bias: Option<Vec<f32>>,
        in_features: usize,
        out_features: usize,
    ) -> Self {
        assert_eq!(weight.len(), in_features * out_features, "weight size");
        Linear {
            weight,
            bias,
            in_features,
            out_features,
        }
    }

    /// Input width.
    pub fn in_features(&self) -> usize {
        self.in_features
    }

    /// Output width.
    pub fn out_features(&self) -> usize {
        self.out_features
    }

    /// `[rows, in] → [rows, out]`.
    pub fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut out = vec![0.0; rows * self.out_features];
        self.forward_into(x, rows, &mut out);
        out
    }

    /// Like [`forward`](Self::forward), writing into `out` (`[rows, out]`).
    pub fn forward_into(&self, x: &[f32], rows: usize, out: &mut [f32]) {
        matmul_transposed(
            x,
            rows,
            self.in_features,
            &self.weight,
            self.out_features,
            out,
            false,
        );
        if let Some(bias) = &self.bias {
            for row in out.chunks_exact_mut(self.out_features) {
                for (y, b) in row.iter_mut().zip(bias) {
                    *y += b;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, one dot product at a time, in f64.
    fn slow_linear(
        x: &[f32],
        rows: usize,
        w: &[f32],
        b: &[f32],
        inp: usize,
        out: usize,
    ) -> Vec<f32> {
        let mut y = vec![0.0; rows * out];
        for r in 0..rows {
            for o in 0..out {
                let mut acc = b[o] as f64;
                for i in 0..inp {
                    acc += x[r * inp + i] as f64 * w[o * inp + i] as f64;
                }
                y[r * out + o] = acc as f32;
            }
        }
        y
    }

    #[test]
    fn matches_the_definition_on_odd_shapes_small_and_large() {
        for &(rows, inp, out) in &[(1, 1, 1), (3, 5, 7), (17, 33, 9), (130, 257, 129)] {
            let x: Vec<f32> = (0..rows * inp)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0)
                .collect();
            let w: Vec<f32> = (0..out * inp)
                .map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0)
                .collect();
            let b: Vec<f32> = (0..out).map(|i| i as f32 * 0.1).collect();
            let layer = Linear::from_parts(w.clone(), Some(b.clone()), inp, out);
            let fast = layer.forward(&x, rows);
            let slow = slow_linear(&x, rows, &w, &b, inp, out);
            for (f, s) in fast.iter().zip(&slow) {
                assert!(
                    (f - s).abs() <= 1e-4 * (1.0 + s.abs()),
                    "{f} vs {s} at {rows}x{inp}x{out}"
                );
            }
        }
    }

    #[test]
    fn each_row_is_bitwise_independent_of_the_rows_around_it() {
        let (k, n) = (96, 40);
        let a: Vec<f32> = (0..50 * k)
            .map(|i| ((i * 104729 % 997) as f32 - 498.0) / 600.0)
            .collect();
        let b: Vec<f32> = (0..n * k)
            .map(|i| ((i * 7919 % 1000) as f32 - 500.0) / 700.0)
            .collect();
        let mut all = vec![0.0; 50 * n];
        matmul_transposed(&a, 50, k, &b, n, &mut all, false);
        for m in [1, 2, 3, 17] {
            let mut part = vec![0.0; m * n];
            matmul_transposed(&a[..m * k], m, k, &b, n, &mut part, false);
            assert_eq!(part, all[..m * n], "m = {m}");
        }
    }

    #[test]
    fn zero_width_input_gives_the_bias() {
        let layer = Linear::from_parts(vec![], Some(vec![1.5, -2.0]), 0, 2);
        assert_eq!(layer.forward(&[], 2), vec![1.5, -2.0, 1.5, -2.0]);
    }
}
