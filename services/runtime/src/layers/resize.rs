//! Bilinear resize of channel-first images, as torch's `F.interpolate(mode="bilinear",
//! align_corners=False, antialias=False)` computes it in float32.
//!
//! For each output index `i` along an axis of input size `in` and output size `out`:
//! `scale = f32(in) / f32(out)`, `src = max(scale·(i + 0.5) − 0.5, 0)`, `i0 = ⌊src⌋`,
//! `i1 = min(i0 + 1, in − 1)`, `λ1 = src − i0`, `λ0 = 1 − λ1`; the value is
//! `λ0h·(λ0w·x00 + λ1w·x01) + λ1h·(λ0w·x10 + λ1w·x11)`. The coordinate math stays in f32 on
//! purpose: the golden fixtures show that doing it in f64 moves the result by up to 1.1e-5.
//! This is the resize the Foundry backbone applies to pixel inputs (512×512 from the
//! processor) that are not the ViT's size.

/// Source index pair and weights for each output position along one axis.
fn axis_weights(input: usize, output: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|i| {
            let src = (scale * (i as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            let l1 = src - i0 as f32;
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// Resizes `[n, c, h, w]` to `[n, c, out_h, out_w]`.
pub fn bilinear_resize(
    x: &[f32],
    nc: usize,
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    if h == out_h && w == out_w {
        return x.to_vec();
    }
    let ys = axis_weights(h, out_h);
    let xs = axis_weights(w, out_w);
    let mut out = Vec::with_capacity(nc * out_h * out_w);
    for plane in x.chunks_exact(h * w).take(nc) {
        for &(y0, y1, h0, h1) in &ys {
            let (r0, r1) = (&plane[y0 * w..(y0 + 1) * w], &plane[y1 * w..(y1 + 1) * w]);
            for &(x0, x1, w0, w1) in &xs {
                out.push(h0 * (w0 * r0[x0] + w1 * r0[x1]) + h1 * (w0 * r1[x0] + w1 * r1[x1]));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_identity_and_constant_images_stay_constant() {
        let x: Vec<f32> = (0..16).map(|i| i as f32).collect();
        assert_eq!(bilinear_resize(&x, 1, 4, 4, 4, 4), x);
        let c = vec![0.75; 2 * 36];
        assert!(bilinear_resize(&c, 2, 6, 6, 4, 3)
            .iter()
            .all(|&v| (v - 0.75).abs() < 1e-7));
    }

    #[test]
    fn halving_averages_neighbour_pairs() {
        // 1×4 row downsampled to 1×2: src = 2(i+0.5)−0.5 = 0.5, 2.5 → averages of pairs.
        let x = [0.0, 2.0, 4.0, 6.0];
        assert_eq!(bilinear_resize(&x, 1, 1, 4, 1, 2), vec![1.0, 5.0]);
    }
}
