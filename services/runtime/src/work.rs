//! The arithmetic of a forward pass, counted from the config: its matrix products and the rest of
//! its floating-point operations (attention's scores and weighted sums).
//!
//! One count serves two readers: `vla-mesh bench` divides it by a run's time (GFLOP/s, the share
//! of the CPU's ceiling, roofline floors), and a stage worker adds it up per item it answers, so a
//! dashboard shows a stage's arithmetic rate in production (`vla_worker_flop_total`). Elementwise
//! steps (norms, activations, softmax) are left out: they are a few operations per value, a
//! rounding error beside the products, and what they cost is memory traffic, not arithmetic.
//!
//! The per-model counts live beside each model ([`crate::models::foundry_vla::work`],
//! [`crate::models::vat::work`]).

use crate::precision::Precision;

/// The products and other FLOPs of some forward work; a multiply-add counts as two operations.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Work {
    /// `(m, k, n, times)`: `times` products of an `m × k` activation by a `k × n` weight.
    gemms: Vec<(usize, usize, usize, usize)>,
    other_flops: f64,
}

impl Work {
    /// Adds `times` products `[m × k] · [k × n]` (empty ones are not recorded).
    pub fn gemm(&mut self, m: usize, k: usize, n: usize, times: usize) {
        if m > 0 && k > 0 && n > 0 && times > 0 {
            self.gemms.push((m, k, n, times));
        }
    }

    /// Adds FLOPs that are not weight products (attention's `Q·Kᵀ` and `P·V`).
    pub fn attention(&mut self, flops: f64) {
        self.other_flops += flops;
    }

    /// Adds everything in `other`.
    pub fn add(&mut self, other: &Work) {
        self.gemms.extend_from_slice(&other.gemms);
        self.other_flops += other.other_flops;
    }

    /// The FLOPs of the weight products.
    pub fn gemm_flops(&self) -> f64 {
        self.gemms
            .iter()
            .map(|&(m, k, n, t)| 2.0 * m as f64 * k as f64 * n as f64 * t as f64)
            .sum()
    }

    /// Every counted FLOP.
    pub fn flops(&self) -> f64 {
        self.gemm_flops() + self.other_flops
    }

    /// Bytes of weights the products read in `precision`, each weight once per product: the least
    /// memory traffic of the work (activations and caches aside).
    pub fn weight_bytes(&self, precision: Precision) -> f64 {
        let per_weight = match precision {
            Precision::F32 => 4.0,
            Precision::Bf16 => 2.0,
        };
        self.gemms
            .iter()
            .map(|&(_, k, n, t)| per_weight * k as f64 * n as f64 * t as f64)
            .sum()
    }

    /// The products, as `(m, k, n, times)` (the bench times a plain GEMM on exactly these).
    pub fn gemms(&self) -> &[(usize, usize, usize, usize)] {
        &self.gemms
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flops_and_weight_bytes_count_each_product_as_recorded() {
        let mut w = Work::default();
        w.gemm(3, 4, 5, 2);
        w.gemm(0, 4, 5, 9);
        w.attention(10.0);
        assert_eq!(w.gemms(), &[(3, 4, 5, 2)]);
        assert_eq!(w.gemm_flops(), 2.0 * 3.0 * 4.0 * 5.0 * 2.0);
        assert_eq!(w.flops(), 250.0);
        assert_eq!(w.weight_bytes(Precision::Bf16), 2.0 * 20.0 * 2.0);
        assert_eq!(w.weight_bytes(Precision::F32), 4.0 * 20.0 * 2.0);
        let mut sum = w.clone();
        sum.add(&w);
        assert_eq!(sum.flops(), 500.0);
    }
}
