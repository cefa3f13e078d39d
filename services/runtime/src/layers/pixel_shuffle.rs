//! Pixel shuffle (space-to-depth) of ViT patch tokens, any factor.
//!
//! Input: `[n, g·g, d]` tokens on a `g×g` grid, row-major. Output: `[n, (g/f)², d·f²]`. Output
//! token `(i, j)` concatenates the `f²` patch vectors at `(f·i + a, f·j + b)` for `a` (major)
//! and `b` (minor) in `0..f`, which is the order vla_foundry's ModalityProjector produces
//! (shared/spec/foundry-vla.md §1.3). Factor 1 is the identity.

use crate::{Result, RuntimeError};

/// Space-to-depth by `factor` on each image's square token grid.
pub fn pixel_shuffle(tokens: &[f32], n: usize, dim: usize, factor: usize) -> Result<Vec<f32>> {
    let per_image = tokens.len() / (n * dim).max(1);
    let grid = (per_image as f64).sqrt().round() as usize;
    if grid * grid != per_image || per_image * n * dim != tokens.len() {
        return Err(RuntimeError::input(
            "vit_output",
            format!("pixel shuffle needs a square token grid, got {per_image} tokens per image"),
        ));
    }
    if factor == 0 || !grid.is_multiple_of(factor) {
        return Err(RuntimeError::config(
            "vit.projector_pixel_shuffle_factor",
            format!("factor {factor} does not divide the {grid}×{grid} patch grid"),
        ));
    }
    if factor == 1 {
        return Ok(tokens.to_vec());
    }
    let out_grid = grid / factor;
    let mut out = Vec::with_capacity(tokens.len());
    for img in 0..n {
        let base = img * per_image;
        for i in 0..out_grid {
            for j in 0..out_grid {
                for a in 0..factor {
                    for b in 0..factor {
                        let t = base + (factor * i + a) * grid + factor * j + b;
                        out.extend_from_slice(&tokens[t * dim..(t + 1) * dim]);
                    }
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn factor_two_concatenates_row_offset_major() {
        // 4×4 grid of 1-d tokens valued by their index.
        let tokens: Vec<f32> = (0..16).map(|i| i as f32).collect();
        let out = pixel_shuffle(&tokens, 1, 1, 2).unwrap();
        assert_eq!(&out[..4], &[0.0, 1.0, 4.0, 5.0]);
        assert_eq!(&out[4..8], &[2.0, 3.0, 6.0, 7.0]);
        assert_eq!(&out[8..12], &[8.0, 9.0, 12.0, 13.0]);
    }

    #[test]
    fn rejects_grids_the_factor_does_not_divide() {
        let tokens = vec![0.0; 9];
        assert!(matches!(
            pixel_shuffle(&tokens, 1, 1, 2),
            Err(RuntimeError::Config { .. })
        ));
        assert!(pixel_shuffle(&[0.0; 8], 1, 1, 2).is_err());
        assert_eq!(pixel_shuffle(&tokens, 1, 1, 1).unwrap(), tokens);
    }
}
