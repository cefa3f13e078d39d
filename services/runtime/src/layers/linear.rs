//! Linear layers: `y = x · Wᵀ + b`, with the product done in f32 or by a bf16 kernel.
//!
//! Shapes: `x` is `[rows, in]`, `W` is `[out, in]` (PyTorch's `nn.Linear` layout, as stored in
//! the checkpoint), `b` is `[out]`, `y` is `[rows, out]`.
//!
//! - **f32** ([`Precision::F32`]): where the CPU has AVX-512F, `W` is packed once at load into
//!   a [`PackedF32`] and multiplied by [`vla_kernels::matmul_f32`] (one FMA chain per output
//!   element, k in order; about 1.2–1.4× faer's rate on the model's shapes and 2.5–10× at the
//!   flow head's few rows, `gemm_bench`); elsewhere faer reads `W` transposed in place through
//!   strides. Either way the weights are the loaded values, unrounded.
//! - **bf16** ([`Precision::Bf16`], spec foundry-vla.md §"Precision"): `W` is packed once at
//!   load into a [`PackedWeight`] (2 bytes per weight; bf16 checkpoints are packed straight from
//!   the mapping, f32 ones rounded to nearest even) and the product is
//!   `bf16(x) · bf16(W)ᵀ` with f32 accumulation ([`vla_kernels::matmul_bf16`]); the bias stays
//!   f32 and is packed with the weight, whose kernel starts every sum from it. The f32 weight is
//!   not kept.
//!
//! Both paths compute each output row independently of the other rows (see
//! [`matmul_transposed`]; the bf16 kernels block and thread over rows and columns but never
//! change one element's summation order with `m`), so batching never changes a result.

use std::ops::Range;
use std::sync::Arc;

use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use safetensors::Dtype;
use vla_kernels::{f32_kernel_available, matmul_bf16, matmul_f32, PackedF32, PackedWeight};

use crate::layers::fastmath;
use crate::precision::{KernelKind, Precision};
use crate::weights::Weights;
use crate::{Result, RuntimeError};

/// Below this many multiply-adds a product runs on the calling thread: splitting tiny products
/// over the rayon pool costs more than it saves.
const PARALLEL_MIN_FLOPS: usize = 1 << 20;

/// Outputs at least this large get their bias added in parallel.
const BIAS_PARALLEL_MIN: usize = 1 << 16;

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

/// How a Linear holds its weight.
#[derive(Clone, Debug)]
enum Weight {
    /// `[out, in]` as loaded (machines without AVX-512F).
    F32(Vec<f32>),
    /// Packed once for the AVX-512F f32 kernel; shared by clones of the model.
    F32Packed(Arc<PackedF32>),
    /// Packed once for a bf16 kernel; shared by clones of the model.
    Bf16(Arc<PackedWeight>),
}

impl Weight {
    /// A bf16 weight carrying the layer's bias, which its kernel adds.
    fn bf16(
        packed: PackedWeight,
        bias: Option<&[f32]>,
    ) -> std::result::Result<Self, vla_kernels::KernelError> {
        let packed = match bias {
            Some(bias) => packed.with_bias(bias)?,
            None => packed,
        };
        Ok(Weight::Bf16(Arc::new(packed)))
    }

    /// An f32 weight `[n × k]`, packed for the f32 kernel where it can run.
    fn f32(w: Vec<f32>, n: usize, k: usize) -> std::result::Result<Self, vla_kernels::KernelError> {
        if f32_kernel_available() && n > 0 && k > 0 {
            Ok(Weight::F32Packed(Arc::new(PackedF32::new(&w, n, k)?)))
        } else {
            Ok(Weight::F32(w))
        }
    }
}

/// A fully connected layer with optional bias.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Weight,
    bias: Option<Vec<f32>>,
    in_features: usize,
    out_features: usize,
}

impl Linear {
    /// Loads `weight` `[out, in]` (and `bias` `[out]` when `bias` is true) from `vb`, in the
    /// view's precision.
    pub fn load(vb: &Weights, in_features: usize, out_features: usize, bias: bool) -> Result<Self> {
        Self::load_shaped(
            vb,
            &[out_features, in_features],
            in_features,
            out_features,
            bias,
        )
    }

    /// Like [`load`](Self::load) for a weight stored with another shape of the same
    /// `out × in` values (a convolution's `[out, c, p, p]`).
    pub(crate) fn load_shaped(
        vb: &Weights,
        shape: &[usize],
        in_features: usize,
        out_features: usize,
        bias: bool,
    ) -> Result<Self> {
        let bias = if bias {
            Some(vb.get("bias", &[out_features])?)
        } else {
            None
        };
        let weight = match vb.precision() {
            Precision::F32 => {
                let w = vb.get("weight", shape)?;
                Weight::f32(w, out_features, in_features).map_err(|source| {
                    RuntimeError::Kernel {
                        key: vb.key("weight"),
                        source,
                    }
                })?
            }
            Precision::Bf16 => {
                let kind = vb.kernel()?;
                let key = vb.key("weight");
                let kernel_err = |source| RuntimeError::Kernel {
                    key: key.clone(),
                    source,
                };
                let packed = if vb.dtype("weight")? == Dtype::BF16 {
                    vb.with_bf16("weight", shape, |w| {
                        PackedWeight::from_bf16(w, out_features, in_features, kind)
                    })?
                } else {
                    let w = vb.get("weight", shape)?;
                    PackedWeight::from_f32(&w, out_features, in_features, kind)
                };
                packed
                    .and_then(|packed| Weight::bf16(packed, bias.as_deref()))
                    .map_err(kernel_err)?
            }
        };
        Ok(Linear {
            weight,
            bias,
            in_features,
            out_features,
        })
    }

    /// Builds an f32 layer from values (for tests and random initialisation).
    pub fn from_parts(
        weight: Vec<f32>,
        bias: Option<Vec<f32>>,
        in_features: usize,
        out_features: usize,
    ) -> Self {
        assert_eq!(weight.len(), in_features * out_features, "weight size");
        let weight = Weight::f32(weight, out_features, in_features)
            .unwrap_or_else(|e| panic!("Linear({in_features}→{out_features}): {e}"));
        Linear {
            weight,
            bias,
            in_features,
            out_features,
        }
    }

    /// The same layer in bf16 for `kind`: the f32 weight rounded to nearest even and packed.
    /// A layer already in bf16 is re-tagged for `kind` without repacking.
    pub fn into_bf16(self, kind: KernelKind) -> Result<Self> {
        let kernel_err = |source| RuntimeError::Kernel {
            key: format!("Linear({}→{})", self.in_features, self.out_features),
            source,
        };
        let (n, k) = (self.out_features, self.in_features);
        let packed = match &self.weight {
            Weight::F32(w) => PackedWeight::from_f32(w, n, k, kind),
            Weight::F32Packed(p) => PackedWeight::from_f32(&p.to_f32(), n, k, kind),
            Weight::Bf16(p) => PackedWeight::from_bf16(&p.to_bf16(), n, k, kind),
        };
        let weight = packed
            .and_then(|packed| Weight::bf16(packed, self.bias.as_deref()))
            .map_err(kernel_err)?;
        Ok(Linear { weight, ..self })
    }

    /// The layer cut down to the output features `outputs` (concatenated in order) and the input
    /// features `inputs`, in the same precision and for the same kernel; values are copied
    /// exactly. This is how a team of threads divides a product between its members
    /// (`crate::team`): whole output features to one member, or a share of the reduction to
    /// each, whose partial results the team then adds. The bias stays with the share that
    /// starts at input 0, so shares of the inputs add up to the whole layer.
    pub fn select(&self, outputs: &[Range<usize>], inputs: Range<usize>) -> Result<Self> {
        let (n, k) = (self.out_features, self.in_features);
        let bad = outputs.iter().chain([&inputs]).any(|r| r.start > r.end)
            || outputs.iter().any(|r| r.end > n)
            || inputs.end > k;
        if bad {
            return Err(RuntimeError::config(
                format!("Linear({k}→{n})"),
                format!("cannot select outputs {outputs:?} and inputs {inputs:?}"),
            ));
        }
        let n_sel: usize = outputs.iter().map(|r| r.len()).sum();
        let k_sel = inputs.len();
        fn pick<T: Copy>(
            w: &[T],
            k: usize,
            outputs: &[Range<usize>],
            inputs: &Range<usize>,
        ) -> Vec<T> {
            outputs
                .iter()
                .flat_map(|rows| rows.clone())
                .flat_map(|row| {
                    w[row * k + inputs.start..row * k + inputs.end]
                        .iter()
                        .copied()
                })
                .collect()
        }
        let kernel_err = |source| RuntimeError::Kernel {
            key: format!("Linear({k}→{n}) selection"),
            source,
        };
        let bias: Option<Vec<f32>> = self.bias.as_ref().filter(|_| inputs.start == 0).map(|b| {
            outputs
                .iter()
                .flat_map(|r| b[r.clone()].iter().copied())
                .collect()
        });
        let weight = match &self.weight {
            Weight::F32(w) => Weight::f32(pick(w, k, outputs, &inputs), n_sel, k_sel),
            Weight::F32Packed(p) => {
                Weight::f32(pick(&p.to_f32(), k, outputs, &inputs), n_sel, k_sel)
            }
            Weight::Bf16(p) => PackedWeight::from_bf16(
                &pick(&p.to_bf16(), k, outputs, &inputs),
                n_sel,
                k_sel,
                p.kind(),
            )
            .and_then(|p| Weight::bf16(p, bias.as_deref())),
        }
        .map_err(kernel_err)?;
        Ok(Linear {
            weight,
            bias,
            in_features: k_sel,
            out_features: n_sel,
        })
    }

    /// Input width.
    pub fn in_features(&self) -> usize {
        self.in_features
    }

    /// Output width.
    pub fn out_features(&self) -> usize {
        self.out_features
    }

    /// The precision the product runs in.
    pub fn precision(&self) -> Precision {
        match self.weight {
            Weight::F32(_) | Weight::F32Packed(_) => Precision::F32,
            Weight::Bf16(_) => Precision::Bf16,
        }
    }

    /// The bf16 kernel the product runs on (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        match &self.weight {
            Weight::F32(_) | Weight::F32Packed(_) => None,
            Weight::Bf16(p) => Some(p.kind()),
        }
    }

    /// The bias still to be added after the product: a bf16 kernel starts from it itself.
    fn bias_after_product(&self) -> Option<&[f32]> {
        match self.weight {
            Weight::Bf16(_) => None,
            Weight::F32(_) | Weight::F32Packed(_) => self.bias.as_deref(),
        }
    }

    /// Bytes held by the weight and bias (a bf16 weight holds its own copy of the bias).
    pub fn bytes(&self) -> usize {
        let weight = match &self.weight {
            Weight::F32(w) => w.len() * 4,
            Weight::F32Packed(p) => p.bytes(),
            Weight::Bf16(p) => p.bytes(),
        };
        weight + self.bias.as_ref().map_or(0, |b| b.len() * 4)
    }

    /// `[rows, in] → [rows, out]`.
    pub fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut out = vec![0.0; rows * self.out_features];
        self.forward_into(x, rows, &mut out);
        out
    }

    /// Like [`forward`](Self::forward), writing into `out` (`[rows, out]`). `x` must hold
    /// `rows × in` values and `out` `rows × out`: callers size both from the same `rows`.
    pub fn forward_into(&self, x: &[f32], rows: usize, out: &mut [f32]) {
        self.product(x, rows, out);
        self.finish_rows(out, None);
    }

    /// `residual += x · Wᵀ + b`, the product and its bias first (as the reference adds a
    /// layer's output to its residual stream: accumulating the product onto the residual inside
    /// the kernel rounded at the residual's magnitude and moved the f32 LLM's layer outputs from
    /// 0.11 to 0.19 of the golden tolerance). `product` (`[rows, out]`) receives `x · Wᵀ` (plus
    /// the bias, on a bf16 kernel); the bias, if still to add, and the residual are then added in
    /// one pass over the rows, split over the pool.
    pub fn forward_add_into(
        &self,
        x: &[f32],
        rows: usize,
        product: &mut [f32],
        residual: &mut [f32],
    ) {
        self.product(x, rows, product);
        // Compiled for AVX-512 where the CPU has it: baseline-compiled (four lanes, SSE), this
        // pass and the bias pass in `finish_rows` took 9.7% of a bf16 ViT pass, 6–7% now.
        let bias = self.bias_after_product();
        let add = |(res, prod): (&mut [f32], &[f32])| match bias {
            Some(bias) => fastmath::add_biased_row(res, prod, bias),
            None => fastmath::add_row(res, prod),
        };
        let width = self.out_features;
        if residual.len() >= BIAS_PARALLEL_MIN {
            residual
                .par_chunks_exact_mut(width)
                .zip(product.par_chunks_exact(width))
                .for_each(add);
        } else {
            residual
                .chunks_exact_mut(width)
                .zip(product.chunks_exact(width))
                .for_each(add);
        }
    }

    /// Like [`forward_into`](Self::forward_into), then `activation` on every output row in the
    /// same pass as the bias, while the row is still in cache (the ViT's 25 MB MLP hidden layer
    /// took two passes).
    pub fn forward_activated_into(
        &self,
        x: &[f32],
        rows: usize,
        out: &mut [f32],
        activation: fn(&mut [f32]),
    ) {
        self.product(x, rows, out);
        self.finish_rows(out, Some(activation));
    }

    /// `out = x · Wᵀ` on this layer's kernel.
    fn product(&self, x: &[f32], rows: usize, out: &mut [f32]) {
        let result = match &self.weight {
            Weight::F32(w) => {
                matmul_transposed(x, rows, self.in_features, w, self.out_features, out, false);
                Ok(())
            }
            Weight::F32Packed(packed) => matmul_f32(x, rows, packed, out, false),
            Weight::Bf16(packed) => matmul_bf16(x, rows, packed, out, false),
        };
        if let Err(e) = result {
            // Only a violated length contract (a bug in the caller, which the faer path's views
            // would assert on) or an unavailable kernel (ruled out when the weight was packed)
            // gets here: make it loud in debug builds and poison the output in release ones
            // rather than hand back stale values.
            debug_assert!(false, "Linear({rows}×{}): {e}", self.in_features);
            out.fill(f32::NAN);
        }
    }

    /// Adds the bias to every row of `out` where the product did not, then applies `activation`
    /// to it.
    fn finish_rows(&self, out: &mut [f32], activation: Option<fn(&mut [f32])>) {
        let bias = self.bias_after_product();
        if bias.is_none() && activation.is_none() {
            return;
        }
        let finish = |row: &mut [f32]| {
            if let Some(bias) = bias {
                fastmath::add_row(row, bias);
            }
            if let Some(activation) = activation {
                activation(row);
            }
        };
        // Each row independently of the others: splitting rows over the pool changes no
        // result. Large outputs (the ViT's 2048 × 3072) took 5% of a bf16 vision pass on one
        // thread.
        if out.len() >= BIAS_PARALLEL_MIN {
            out.par_chunks_exact_mut(self.out_features).for_each(finish);
        } else {
            out.chunks_exact_mut(self.out_features).for_each(finish);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::fastmath;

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
    fn residual_and_activated_forms_equal_the_plain_product_plus_the_extra_step() {
        let (rows, inp, out) = (37, 70, 45);
        let x: Vec<f32> = (0..rows * inp)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0)
            .collect();
        let w: Vec<f32> = (0..out * inp)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0)
            .collect();
        let b: Vec<f32> = (0..out).map(|i| i as f32 * 0.1 - 2.0).collect();
        let residual: Vec<f32> = (0..rows * out).map(|i| (i % 13) as f32 - 6.0).collect();
        let f32_layer = Linear::from_parts(w, Some(b), inp, out);
        let mut layers = vec![f32_layer.clone()];
        for kind in crate::precision::available_kernels() {
            layers.push(f32_layer.clone().into_bf16(kind).unwrap());
        }
        for layer in layers {
            let plain = layer.forward(&x, rows);
            let mut added = residual.clone();
            let mut product = vec![0.0; rows * out];
            layer.forward_add_into(&x, rows, &mut product, &mut added);
            let want: Vec<f32> = residual.iter().zip(&plain).map(|(r, p)| r + p).collect();
            assert_eq!(added, want, "{:?}", layer.kernel());
            let mut activated = vec![0.0; rows * out];
            layer.forward_activated_into(&x, rows, &mut activated, fastmath::gelu_tanh_chunk);
            let mut want = plain.clone();
            fastmath::gelu_tanh(&mut want);
            assert_eq!(activated, want, "{:?}", layer.kernel());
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

    fn bf16_round(x: f32) -> f64 {
        half::bf16::from_f32(x).to_f32() as f64
    }

    fn sample(len: usize, mul: usize, modulo: usize, scale: f32) -> Vec<f32> {
        (0..len)
            .map(|i| ((i * mul % modulo) as f32 - (modulo / 2) as f32) / scale)
            .collect()
    }

    #[test]
    fn bf16_layers_multiply_rounded_operands_and_add_the_bias_in_f32_on_every_kernel() {
        let (rows, inp, out) = (37, 130, 45);
        let x = sample(rows * inp, 104729, 997, 300.0);
        let w = sample(out * inp, 7919, 1000, 450.0);
        let b: Vec<f32> = (0..out).map(|i| i as f32 * 0.37 - 3.0).collect();
        for kind in crate::precision::available_kernels() {
            let layer = Linear::from_parts(w.clone(), Some(b.clone()), inp, out)
                .into_bf16(kind)
                .unwrap();
            assert_eq!(
                (layer.precision(), layer.kernel()),
                (Precision::Bf16, Some(kind))
            );
            let got = layer.forward(&x, rows);
            for r in 0..rows {
                for o in 0..out {
                    let (mut dot, mut bound) = (0.0f64, 0.0f64);
                    for i in 0..inp {
                        let p = bf16_round(x[r * inp + i]) * bf16_round(w[o * inp + i]);
                        dot += p;
                        bound += p.abs();
                    }
                    let want = dot + b[o] as f64;
                    let g = got[r * out + o] as f64;
                    assert!(
                        (g - want).abs() <= 1e-5 * (bound + b[o].abs() as f64) + 1e-30,
                        "{kind}: row {r} col {o}: {g} vs {want}"
                    );
                }
            }
            // The bf16 result is not the f32 one: the rounding is really there.
            let exact = Linear::from_parts(w.clone(), Some(b.clone()), inp, out).forward(&x, rows);
            assert_ne!(got, exact, "{kind}");
        }
    }

    #[test]
    fn a_selection_computes_exactly_its_outputs_and_split_inputs_sum_to_the_whole() {
        let (rows, inp, out) = (19, 100, 45);
        let x = sample(rows * inp, 104729, 997, 300.0);
        let w = sample(out * inp, 7919, 1000, 450.0);
        let b: Vec<f32> = (0..out).map(|i| i as f32 * 0.25 - 4.0).collect();
        let f32_layer = Linear::from_parts(w, Some(b), inp, out);
        let mut layers = vec![f32_layer.clone()];
        for kind in crate::precision::available_kernels() {
            layers.push(f32_layer.clone().into_bf16(kind).unwrap());
        }
        let outputs = [3..10, 30..45, 0..2];
        for layer in &layers {
            let full = layer.forward(&x, rows);
            let picked = layer.select(&outputs, 0..inp).unwrap();
            assert_eq!(
                (picked.in_features(), picked.out_features(), picked.kernel()),
                (inp, 24, layer.kernel())
            );
            let got = picked.forward(&x, rows);
            let want: Vec<f32> = full
                .chunks_exact(out)
                .flat_map(|row| outputs.iter().flat_map(|r| row[r.clone()].iter().copied()))
                .collect();
            assert_eq!(
                got,
                want,
                "{:?}: whole outputs are computed as before",
                layer.kernel()
            );

            // Two shares of the inputs (the bias with the first) add up to the whole product.
            let width = 0..out;
            let every_output = std::slice::from_ref(&width);
            let first = layer.select(every_output, 0..37).unwrap();
            let second = layer.select(every_output, 37..inp).unwrap();
            let x_first: Vec<f32> = x.chunks_exact(inp).flat_map(|r| r[..37].to_vec()).collect();
            let x_second: Vec<f32> = x.chunks_exact(inp).flat_map(|r| r[37..].to_vec()).collect();
            let sum: Vec<f32> = first
                .forward(&x_first, rows)
                .iter()
                .zip(second.forward(&x_second, rows))
                .map(|(a, b)| a + b)
                .collect();
            for (s, f) in sum.iter().zip(&full) {
                assert!((s - f).abs() <= 1e-4 * (1.0 + f.abs()), "{s} vs {f}");
            }
        }
        assert!(f32_layer.select(&[0..4, 40..46], 0..inp).is_err());
        assert!(f32_layer.select(&[0..4, 5..6], 90..101).is_err());
    }

    #[test]
    fn bf16_rows_are_bitwise_independent_of_the_batch_on_every_kernel_and_thread_split() {
        // 4 threads: 600 rows take the kernels' split over rows, 17 rows their split over
        // output columns, 1-3 rows the single-thread path.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap();
        let (inp, out) = (256, 160);
        let x = sample(600 * inp, 104729, 997, 600.0);
        let w = sample(out * inp, 7919, 1000, 700.0);
        for kind in crate::precision::available_kernels() {
            let layer = Linear::from_parts(w.clone(), None, inp, out)
                .into_bf16(kind)
                .unwrap();
            pool.install(|| {
                let all = layer.forward(&x, 600);
                for m in [1, 2, 3, 17] {
                    assert_eq!(
                        layer.forward(&x[..m * inp], m),
                        all[..m * out],
                        "{kind}: m = {m}"
                    );
                }
                for r in [0, 31, 299, 300, 599] {
                    assert_eq!(
                        layer.forward(&x[r * inp..(r + 1) * inp], 1),
                        all[r * out..(r + 1) * out],
                        "{kind}: row {r} alone"
                    );
                }
            });
        }
    }

    #[test]
    fn bf16_loads_from_bf16_and_f32_files_pack_the_same_weight() {
        use crate::weights::{write_safetensors, NamedTensor, StoreAs, WeightFile};
        let dir = std::env::temp_dir().join(format!("vla-linear-bf16-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (inp, out, rows) = (70, 33, 5);
        let w = sample(out * inp, 7919, 1000, 450.0);
        // A bias that bf16 storage does not change, so both files hold the same layer.
        let b: Vec<f32> = (0..out).map(|i| i as f32 * 0.25 - 4.0).collect();
        let x = sample(rows * inp, 104729, 997, 300.0);
        let mut results = Vec::new();
        for store in [StoreAs::F32, StoreAs::Bf16] {
            let path = dir.join(format!("{store:?}.safetensors"));
            let tensors = vec![
                NamedTensor::f32("fc.weight", vec![out, inp], w.clone()),
                NamedTensor::f32("fc.bias", vec![out], b.clone()),
            ];
            write_safetensors(&path, &tensors, store).unwrap();
            let file = WeightFile::open(&path).unwrap();
            let root = file
                .weights_with(Precision::Bf16)
                .unwrap()
                .with_kernel(KernelKind::Portable)
                .unwrap();
            let layer = Linear::load(&root.pp("fc"), inp, out, true).unwrap();
            assert_eq!(layer.kernel(), Some(KernelKind::Portable));
            results.push(layer.forward(&x, rows));
            let f32_layer =
                Linear::load(&file.weights().unwrap().pp("fc"), inp, out, true).unwrap();
            assert_eq!(f32_layer.precision(), Precision::F32);
        }
        assert_eq!(results[0], results[1]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
