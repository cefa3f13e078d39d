//! The two image resamplers of the reference chain, restated bit for bit.
//!
//! What it owns: Pillow's 8-bit LANCZOS (`Image.resize(..., LANCZOS)`, used by
//! `resize_and_crop_image` and the slow SmolVLM processor) and torch's antialiased bicubic on
//! float32 (`F.resize(uint8, BICUBIC, antialias=True)`, used by the fast SmolVLM processor).
//! Both are separable: width first, then height, each axis skipped when its size is unchanged.
//!
//! In/out: [`RgbImage`] → [`RgbImage`]. Spec: foundry-vla.md §5.3; golden README `policy_io` →
//! "The resamplers, restated bit-exactly", which these functions follow:
//!
//! PIL LANCZOS: per axis scale = in/out, filterscale = max(scale, 1), support = 3·filterscale,
//! center = (i + 0.5)·scale, window [trunc(center − support + 0.5), trunc(center + support + 0.5))
//! clipped to the image, weight lanczos((j + xmin − center + 0.5)·(1/filterscale)) in double,
//! normalized by the sequential sum, quantized to `int(±0.5 + w·2^22)`; accumulation in i32 from
//! 2^21, output `clamp(acc >> 22, 0, 255)`; the horizontal result is stored as uint8.
//!
//! torch AA bicubic: f32 throughout; scale = f32(in)/f32(out), support = 2·scale (2 when
//! upsampling), center = f32(scale·(i + 0.5)), weight cubic with a = −0.5 at
//! f32((f32(j + xmin) − center + 0.5)·invscale), normalized by the sequential f32 sum;
//! accumulation `src[0]·w0` then fused multiply-adds; the intermediate between the two axes
//! stays f32; output clamp(0, 255) and round half to even. The FMA matters: plain mul+add moves
//! ±1 level on ~6e-5 of the values.

use crate::images::RgbImage;

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Per-axis filter taps: for output `i`, taps `k[i*ksize .. i*ksize + count]` start at `start`.
struct Taps<W> {
    ksize: usize,
    start: Vec<usize>,
    count: Vec<usize>,
    weights: Vec<W>,
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

fn lanczos3(x: f64) -> f64 {
    if (-3.0..3.0).contains(&x) {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for a full-image box.
fn pil_taps(in_size: usize, out_size: usize) -> Taps<i32> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 3.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let ss = 1.0 / filterscale;
    let mut start = Vec::with_capacity(out_size);
    let mut count = Vec::with_capacity(out_size);
    let mut weights = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin).min(ksize);
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(n) {
            let w = lanczos3(((x + xmin) as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        let row = &mut weights[xx * ksize..xx * ksize + ksize];
        for (x, out) in row.iter_mut().enumerate().take(n) {
            let w = if ww != 0.0 { k[x] / ww } else { k[x] };
            let scaled = w * (1u32 << PRECISION_BITS) as f64;
            *out = if w < 0.0 {
                (-0.5 + scaled) as i32
            } else {
                (0.5 + scaled) as i32
            };
        }
        start.push(xmin);
        count.push(n);
    }
    Taps {
        ksize,
        start,
        count,
        weights,
    }
}

#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Pillow `Image.resize((new_w, new_h), Image.LANCZOS)` on an RGB image.
pub fn pil_lanczos_resize(img: &RgbImage, new_w: u32, new_h: u32) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (nw, nh) = (new_w as usize, new_h as usize);
    if (w, h) == (nw, nh) {
        return img.clone();
    }
    if nw == 0 || nh == 0 {
        return RgbImage::from_parts(new_w, new_h, Vec::new());
    }
    let src = img.as_bytes();
    // Horizontal pass over every source row (Pillow limits it to the rows the vertical pass
    // reads; the values of those rows are the same).
    let horiz: Vec<u8> = if nw != w {
        let taps = pil_taps(w, nw);
        let mut out = vec![0u8; h * nw * 3];
        for y in 0..h {
            let row = &src[y * w * 3..(y + 1) * w * 3];
            for xx in 0..nw {
                let k = &taps.weights[xx * taps.ksize..];
                let x0 = taps.start[xx];
                let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
                for (j, &kj) in k.iter().enumerate().take(taps.count[xx]) {
                    let p = &row[(x0 + j) * 3..(x0 + j) * 3 + 3];
                    acc[0] += p[0] as i32 * kj;
                    acc[1] += p[1] as i32 * kj;
                    acc[2] += p[2] as i32 * kj;
                }
                let o = &mut out[(y * nw + xx) * 3..(y * nw + xx) * 3 + 3];
                o[0] = clip8(acc[0]);
                o[1] = clip8(acc[1]);
                o[2] = clip8(acc[2]);
            }
        }
        out
    } else {
        src.to_vec()
    };
    if nh == h {
        return RgbImage::from_parts(new_w, new_h, horiz);
    }
    let taps = pil_taps(h, nh);
    let mut out = vec![0u8; nh * nw * 3];
    let stride = nw * 3;
    // Integer sums are exact, so accumulating tap-major over a whole row is the same as
    // Pillow's per-pixel loop, and vectorizes.
    let mut acc = vec![0i32; stride];
    for yy in 0..nh {
        let k = &taps.weights[yy * taps.ksize..];
        let y0 = taps.start[yy];
        acc.fill(1i32 << (PRECISION_BITS - 1));
        for (j, &kj) in k.iter().enumerate().take(taps.count[yy]) {
            let row = &horiz[(y0 + j) * stride..(y0 + j + 1) * stride];
            for (a, &p) in acc.iter_mut().zip(row) {
                *a += p as i32 * kj;
            }
        }
        for (o, &a) in out[yy * stride..(yy + 1) * stride].iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    RgbImage::from_parts(new_w, new_h, out)
}

fn cubic(x: f32) -> f32 {
    const A: f32 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
    } else {
        0.0
    }
}

/// torch `_compute_weights_aa` with the bicubic filter, for `align_corners=False` and no scale.
fn torch_aa_taps(in_size: usize, out_size: usize) -> Taps<f32> {
    let scale = in_size as f32 / out_size as f32;
    let support: f32 = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let ksize = support.ceil() as usize * 2 + 1;
    let invscale: f32 = if scale >= 1.0 {
        (1.0 / scale as f64) as f32
    } else {
        1.0
    };
    let mut start = Vec::with_capacity(out_size);
    let mut count = Vec::with_capacity(out_size);
    let mut weights = vec![0f32; out_size * ksize];
    for i in 0..out_size {
        let center = (scale as f64 * (i as f64 + 0.5)) as f32;
        let xmin = (((center - support) as f64 + 0.5) as i64).max(0);
        let xmax = (((center + support) as f64 + 0.5) as i64).min(in_size as i64);
        let n = (xmax - xmin).clamp(0, ksize as i64) as usize;
        let row = &mut weights[i * ksize..(i + 1) * ksize];
        let mut total = 0f32;
        for (j, wj) in row.iter_mut().enumerate().take(n) {
            let arg = (((j as i64 + xmin) as f32 - center) as f64 + 0.5) * invscale as f64;
            let w = cubic(arg as f32);
            *wj = w;
            total += w;
        }
        if total != 0.0 {
            for wj in row.iter_mut().take(n) {
                *wj /= total;
            }
        }
        start.push(xmin as usize);
        count.push(n);
    }
    Taps {
        ksize,
        start,
        count,
        weights,
    }
}

/// One axis of the torch AA kernel over a `[outer, len, inner]` f32 array, resampling `len`.
fn torch_aa_axis(src: &[f32], outer: usize, len: usize, inner: usize, out_len: usize) -> Vec<f32> {
    let taps = torch_aa_taps(len, out_len);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports FMA, checked just above.
        return unsafe { torch_aa_axis_fma(src, outer, len, inner, out_len, &taps) };
    }
    torch_aa_axis_with(src, outer, len, inner, out_len, &taps)
}

/// The same loop compiled with hardware FMA; `mul_add` is exact either way, this is only faster
/// than the software `fmaf` of the baseline target.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
unsafe fn torch_aa_axis_fma(
    src: &[f32],
    outer: usize,
    len: usize,
    inner: usize,
    out_len: usize,
    taps: &Taps<f32>,
) -> Vec<f32> {
    torch_aa_axis_with(src, outer, len, inner, out_len, taps)
}

#[inline(always)]
fn torch_aa_axis_with(
    src: &[f32],
    outer: usize,
    len: usize,
    inner: usize,
    out_len: usize,
    taps: &Taps<f32>,
) -> Vec<f32> {
    let mut out = vec![0f32; outer * out_len * inner];
    for o in 0..outer {
        let plane = &src[o * len * inner..(o + 1) * len * inner];
        for i in 0..out_len {
            let w = &taps.weights[i * taps.ksize..];
            let x0 = taps.start[i];
            let n = taps.count[i];
            let dst = &mut out[(o * out_len + i) * inner..(o * out_len + i + 1) * inner];
            if n == 0 {
                continue;
            }
            // Tap-major over a contiguous run: each element still sees src[0]·w0 then FMAs in
            // tap order, exactly like torch's per-element loop.
            let first = &plane[x0 * inner..(x0 + 1) * inner];
            for (d, &s0) in dst.iter_mut().zip(first) {
                *d = s0 * w[0];
            }
            for (j, &wj) in w.iter().enumerate().take(n).skip(1) {
                let row = &plane[(x0 + j) * inner..(x0 + j + 1) * inner];
                for (d, &sj) in dst.iter_mut().zip(row) {
                    *d = sj.mul_add(wj, *d);
                }
            }
        }
    }
    out
}

/// torchvision `F.resize(uint8 image, [new_h, new_w], BICUBIC, antialias=True)` on CPU.
pub fn torch_aa_bicubic_resize(img: &RgbImage, new_w: u32, new_h: u32) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (nw, nh) = (new_w as usize, new_h as usize);
    if (w, h) == (nw, nh) {
        return img.clone();
    }
    if nw == 0 || nh == 0 {
        return RgbImage::from_parts(new_w, new_h, Vec::new());
    }
    let mut buf: Vec<f32> = img.as_bytes().iter().map(|&b| b as f32).collect();
    // HWC: width is the middle axis with the 3 channels inside it.
    if nw != w {
        buf = torch_aa_axis(&buf, h, w, 3, nw);
    }
    if nh != h {
        buf = torch_aa_axis(&buf, 1, h, nw * 3, nh);
    }
    let data = buf
        .iter()
        .map(|&v| v.clamp(0.0, 255.0).round_ties_even() as u8)
        .collect();
    RgbImage::from_parts(new_w, new_h, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(w: u32, h: u32, v: u8) -> RgbImage {
        RgbImage::from_parts(w, h, vec![v; (w * h * 3) as usize])
    }

    #[test]
    fn constant_images_stay_constant() {
        for (w, h, nw, nh) in [(10, 7, 31, 5), (64, 48, 17, 90), (3, 3, 3, 9)] {
            let img = flat(w, h, 173);
            assert!(pil_lanczos_resize(&img, nw, nh)
                .as_bytes()
                .iter()
                .all(|&v| v == 173));
            assert!(torch_aa_bicubic_resize(&img, nw, nh)
                .as_bytes()
                .iter()
                .all(|&v| v == 173));
        }
    }

    #[test]
    fn pil_taps_sum_to_one_in_fixed_point() {
        let taps = pil_taps(640, 512);
        for i in 0..512 {
            let s: i32 = taps.weights[i * taps.ksize..][..taps.count[i]].iter().sum();
            assert!((s - (1 << PRECISION_BITS)).abs() <= 8, "row {i}: {s}");
        }
    }
}
