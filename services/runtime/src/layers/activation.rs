//! Elementwise activations.
//!
//! - GELU, tanh form (the Foundry ViT): `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`.
//! - GELU, exact form (VAT): `0.5·x·(1 + erf(x/√2))`.
//! - SiLU: `x·σ(x)`; SwiGLU combines it as `silu(gate) ⊙ value`, where the gate is the **first**
//!   half of the fused `w12` output (vla_foundry's chunk order).
//!
//! Transcendentals come from `libm` (pure Rust) rather than the system's `expf`/`tanhf`: right
//! after faer's AVX-512 products, glibc's SSE-encoded routines pay a state-transition penalty
//! that made them about 100× slower here, and attention and GELU sit between products.

use rayon::prelude::*;

/// Elementwise work is split over the rayon pool in chunks of this many values: the MLP
/// activations of a 1.7B replan are tens of millions of transcendentals.
const CHUNK: usize = 1 << 14;

fn par_map(x: &mut [f32], f: impl Fn(f32) -> f32 + Sync) {
    x.par_chunks_mut(CHUNK).for_each(|chunk| {
        for v in chunk {
            *v = f(*v);
        }
    });
}

/// GELU with the tanh approximation, in place.
pub fn gelu_tanh(x: &mut [f32]) {
    const SQRT_2_OVER_PI: f32 = 0.797_884_6;
    par_map(x, |u| {
        0.5 * u * (1.0 + libm::tanhf(SQRT_2_OVER_PI * (u + 0.044715 * u * u * u)))
    });
}

/// GELU with the exact error function, in place.
pub fn gelu_erf(x: &mut [f32]) {
    par_map(x, |u| {
        0.5 * u * (1.0 + libm::erff(u * std::f32::consts::FRAC_1_SQRT_2))
    });
}

/// `x · sigmoid(x)`.
pub fn silu(x: f32) -> f32 {
    x / (1.0 + libm::expf(-x))
}

/// SwiGLU on a fused `[rows, 2·hidden]` matrix: returns `[rows, hidden]` with
/// `silu(gate) ⊙ value`, gate = first half of each row.
pub fn swiglu(fused: &[f32], hidden: usize) -> Vec<f32> {
    let mut out = vec![0.0; fused.len() / 2];
    swiglu_into(fused, hidden, &mut out);
    out
}

/// Like [`swiglu`], writing into `out` (`[rows, hidden]`).
pub fn swiglu_into(fused: &[f32], hidden: usize, out: &mut [f32]) {
    if hidden == 0 {
        return;
    }
    out.par_chunks_mut(hidden)
        .zip(fused.par_chunks_exact(2 * hidden))
        .for_each(|(out_row, row)| {
            let (gate, value) = row.split_at(hidden);
            for ((o, &g), &v) in out_row.iter_mut().zip(gate).zip(value) {
                *o = silu(g) * v;
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gelu_forms_agree_at_known_points_and_differ_slightly_elsewhere() {
        let mut t = [0.0f32, 1.0, -1.0, 3.0];
        let mut e = t;
        gelu_tanh(&mut t);
        gelu_erf(&mut e);
        assert_eq!(t[0], 0.0);
        assert!((e[1] - 0.841_344_7).abs() < 1e-6, "erf GELU(1) = {}", e[1]);
        assert!((t[1] - 0.841_192).abs() < 1e-5, "tanh GELU(1) = {}", t[1]);
        assert!(
            (t[1] - e[1]).abs() > 1e-5,
            "the two forms must be distinguishable"
        );
        assert!((e[2] + 0.158_655_3).abs() < 1e-6);
    }

    #[test]
    fn swiglu_gates_with_the_first_half() {
        let fused = [2.0, 0.0, 10.0, 20.0];
        let y = swiglu(&fused, 2);
        assert!((y[0] - silu(2.0) * 10.0).abs() < 1e-6);
        assert_eq!(y[1], 0.0, "silu(0) gates the second value to zero");
    }
}
