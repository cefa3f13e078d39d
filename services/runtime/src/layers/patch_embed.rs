//! Patch embedding: a convolution with stride equal to its kernel, done as one matrix product.
//!
//! Input: images `[n, c, h, w]` (channel-first, as the processor emits them); `h` and `w` are
//! multiples of the patch size `p`. Every `p×p` patch becomes one row of `c·p·p` values in the
//! `(channel, y, x)` order of a Conv2d weight `[dim, c, p, p]`, so the convolution is
//! `rows · Wᵀ + b`: `[n · (h/p)·(w/p), dim]`, patches row-major over the grid. No padding
//! ("valid"), which is what a stride-equals-kernel Conv2d does on divisible sizes. The product
//! is a [`Linear`], so it runs in the weight view's precision like every other projection.

use super::linear::Linear;
use crate::weights::Weights;
use crate::Result;

/// Conv2d(c → dim, kernel = stride = p) with bias.
#[derive(Clone, Debug)]
pub struct PatchEmbed {
    proj: Linear,
    channels: usize,
    patch: usize,
}

impl PatchEmbed {
    /// Loads `weight` `[dim, c, p, p]` and `bias` `[dim]` from `vb`, in the view's precision
    /// (the convolution is one of the products torch's autocast runs in bf16).
    pub fn load(vb: &Weights, channels: usize, patch: usize, dim: usize) -> Result<Self> {
        let shape = [dim, channels, patch, patch];
        Ok(PatchEmbed {
            proj: Linear::load_shaped(vb, &shape, channels * patch * patch, dim, true)?,
            channels,
            patch,
        })
    }

    /// The precision of the product.
    pub fn precision(&self) -> crate::precision::Precision {
        self.proj.precision()
    }

    /// The bf16 kernel of the product (`None` in f32).
    pub fn kernel(&self) -> Option<crate::precision::KernelKind> {
        self.proj.kernel()
    }

    /// Bytes held by the weight and bias.
    pub fn bytes(&self) -> usize {
        self.proj.bytes()
    }

    /// `[n, c, h, w] → [n·(h/p)·(w/p), dim]`. `h` and `w` must be multiples of `p`.
    pub fn forward(&self, images: &[f32], n: usize, h: usize, w: usize) -> Vec<f32> {
        let rows = im2col(images, n, self.channels, h, w, self.patch);
        let patches = n * (h / self.patch) * (w / self.patch);
        self.proj.forward(&rows, patches)
    }
}

/// Rearranges `[n, c, h, w]` into one row per `p×p` patch, `(c, y, x)` within a row.
pub fn im2col(images: &[f32], n: usize, c: usize, h: usize, w: usize, p: usize) -> Vec<f32> {
    let (gh, gw) = (h / p, w / p);
    let mut out = Vec::with_capacity(n * gh * gw * c * p * p);
    for img in 0..n {
        for gy in 0..gh {
            for gx in 0..gw {
                for ch in 0..c {
                    let plane = (img * c + ch) * h * w;
                    for ky in 0..p {
                        let at = plane + (gy * p + ky) * w + gx * p;
                        out.extend_from_slice(&images[at..at + p]);
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn im2col_orders_patches_row_major_and_values_channel_then_y_then_x() {
        // One 2-channel 4×4 image, patch 2: value = ch·100 + y·10 + x.
        let mut img = vec![0.0; 2 * 16];
        for ch in 0..2 {
            for y in 0..4 {
                for x in 0..4 {
                    img[ch * 16 + y * 4 + x] = (ch * 100 + y * 10 + x) as f32;
                }
            }
        }
        let rows = im2col(&img, 1, 2, 4, 4, 2);
        assert_eq!(rows.len(), 4 * 8);
        // Patch (0, 1): x in 2..4, y in 0..2.
        assert_eq!(
            &rows[8..16],
            &[2.0, 3.0, 12.0, 13.0, 102.0, 103.0, 112.0, 113.0]
        );
        // Patch (1, 0): y in 2..4.
        assert_eq!(&rows[16..20], &[20.0, 21.0, 30.0, 31.0]);
    }
}
