//! Camera images: decoding, the preprocessing resize and the 224 center crop.
//!
//! What it owns: [`RgbImage`] (8-bit RGB, row-major HWC), decoding JPEG/PNG or raw RGB8 bytes
//! with size limits checked before allocation (and encoding them, for clients and tests), PIL-style crop boxes (zero fill outside the
//! image), `resize_and_crop_image` and `center_crop`. The resamplers live in `resample`, the
//! SmolVLM processor in `processor`.
//!
//! In: bytes from an observation. Out: the uint8 crops the VLM processor consumes.
//! Spec: foundry-vla.md §5.3 steps 1–2; golden README `policy_io` → `images.safetensors`
//! (steps 1 and 2, including the 341-wide quirk).
//!
//! Encoded grayscale, gray+alpha and RGBA images are converted to RGB at decode time. That is
//! exact with respect to the reference chain: LANCZOS works per channel, so resizing then
//! converting (what the reference does) equals converting then resizing. Raw buffers must be
//! 3-channel RGB8, as the sim sends them.

use std::io::Cursor;

use crate::error::{PolicyError, Result};
use crate::resample::pil_lanczos_resize;

/// Largest side accepted from a camera; far above any sim or robot camera.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// An 8-bit RGB image, rows top to bottom, pixels `[r, g, b]`.
#[derive(Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl std::fmt::Debug for RgbImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RgbImage({}x{})", self.width, self.height)
    }
}

impl RgbImage {
    /// Wraps an HWC RGB8 buffer; `what` names the image in errors.
    pub fn from_raw(
        what: &str,
        width: u32,
        height: u32,
        channels: u32,
        data: Vec<u8>,
    ) -> Result<Self> {
        check_dims(what, width as u64, height as u64)?;
        if channels != 3 {
            return Err(PolicyError::ImageChannels {
                what: what.into(),
                channels,
                expected: "3 (RGB8)".into(),
            });
        }
        let expected = width as u64 * height as u64 * 3;
        if data.len() as u64 != expected {
            return Err(PolicyError::ImageSize {
                what: what.into(),
                width,
                height,
                channels,
                expected,
                actual: data.len() as u64,
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// A black image.
    pub(crate) fn zeros(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0; width as usize * height as usize * 3],
        }
    }

    /// Builds an image from a trusted buffer whose length the caller computed.
    pub(crate) fn from_parts(width: u32, height: u32, data: Vec<u8>) -> Self {
        debug_assert_eq!(data.len(), width as usize * height as usize * 3);
        Self {
            width,
            height,
            data,
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// HWC bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.data
    }

    /// Consumes the image, returning its HWC bytes.
    pub fn into_bytes(self) -> Vec<u8> {
        self.data
    }

    /// Sum of all bytes (provenance checks in logs and tests).
    pub fn byte_sum(&self) -> u64 {
        self.data.iter().map(|&b| b as u64).sum()
    }
}

fn check_dims(what: &str, width: u64, height: u64) -> Result<()> {
    let limit = MAX_IMAGE_SIDE as u64;
    if width == 0 || height == 0 || width > limit || height > limit {
        return Err(PolicyError::ImageDimensions {
            what: what.into(),
            width,
            height,
            limit,
        });
    }
    Ok(())
}

/// How an observation image arrives (the `compression` field of the robot protocol).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ImageEncoding {
    /// Uncompressed HWC bytes with their declared geometry.
    Raw {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Channels per pixel; must be 3.
        channels: u32,
    },
    /// A JPEG or PNG file.
    Encoded,
}

/// Decodes observation bytes into an [`RgbImage`]; `what` names the camera in errors.
pub fn decode_image(what: &str, encoding: &ImageEncoding, bytes: &[u8]) -> Result<RgbImage> {
    match *encoding {
        ImageEncoding::Raw {
            width,
            height,
            channels,
        } => RgbImage::from_raw(what, width, height, channels, bytes.to_vec()),
        ImageEncoding::Encoded => decode_encoded(what, bytes),
    }
}

fn decode_encoded(what: &str, bytes: &[u8]) -> Result<RgbImage> {
    let decode_err = |e: &dyn std::fmt::Display| PolicyError::ImageDecode {
        what: what.into(),
        message: e.to_string(),
    };
    let format = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| decode_err(&e))?
        .format();
    let format = match format {
        Some(f @ (image::ImageFormat::Jpeg | image::ImageFormat::Png)) => f,
        Some(other) => {
            return Err(PolicyError::ImageFormat {
                what: what.into(),
                reason: format!("{other:?}, expected JPEG or PNG"),
            })
        }
        None => {
            return Err(PolicyError::ImageFormat {
                what: what.into(),
                reason: "not a JPEG or PNG file".into(),
            })
        }
    };
    // Header first, so an oversized image is refused before any pixel buffer exists.
    let (w, h) = image::ImageReader::with_format(Cursor::new(bytes), format)
        .into_dimensions()
        .map_err(|e| decode_err(&e))?;
    check_dims(what, w as u64, h as u64)?;
    let mut reader = image::ImageReader::with_format(Cursor::new(bytes), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| decode_err(&e))?;
    use image::DynamicImage as D;
    let rgb = match img {
        D::ImageRgb8(b) => b,
        D::ImageLuma8(_) | D::ImageLumaA8(_) | D::ImageRgba8(_) => img.to_rgb8(),
        other => {
            return Err(PolicyError::ImageFormat {
                what: what.into(),
                reason: format!(
                    "color type {:?}, expected 8-bit gray, gray+alpha, RGB or RGBA",
                    other.color()
                ),
            })
        }
    };
    let (width, height) = rgb.dimensions();
    Ok(RgbImage::from_parts(width, height, rgb.into_raw()))
}

/// Encodes an image as PNG (lossless), e.g. for a robot or a simulator that sends compressed
/// frames.
pub fn encode_png(img: &RgbImage) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    write_rgb8(
        image::codecs::png::PngEncoder::new(&mut out),
        img,
        "png encoder",
    )?;
    Ok(out)
}

/// Encodes an image as baseline JPEG of `quality` (1–100).
pub fn encode_jpeg(img: &RgbImage, quality: u8) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let encoder =
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality.clamp(1, 100));
    write_rgb8(encoder, img, "jpeg encoder")?;
    Ok(out)
}

/// Writes `img` through any of the image crate's encoders.
fn write_rgb8(encoder: impl image::ImageEncoder, img: &RgbImage, what: &str) -> Result<()> {
    encoder
        .write_image(
            &img.data,
            img.width,
            img.height,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| PolicyError::ImageFormat {
            what: what.into(),
            reason: e.to_string(),
        })
}

/// `image_resizing_method` of the preprocessing config (`ImageResizingMethod`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResizeMethod {
    /// Scale to cover the target, LANCZOS, center crop. The only method the spec documents.
    CenterCrop,
    /// Direct resize to the target (recognized, not implemented: no spec text or fixture).
    ResizeNoCrop,
    /// Scale to fit and letterbox (recognized, not implemented: no spec text or fixture).
    ResizeFit,
}

impl ResizeMethod {
    /// Parses the stored name case-insensitively (`CENTER_CROP` or `center_crop`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name.to_lowercase().as_str() {
            "center_crop" => Some(Self::CenterCrop),
            "resize_no_crop" => Some(Self::ResizeNoCrop),
            "resize_fit" => Some(Self::ResizeFit),
            _ => None,
        }
    }

    /// The lowercase value the policy uses.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::CenterCrop => "center_crop",
            Self::ResizeNoCrop => "resize_no_crop",
            Self::ResizeFit => "resize_fit",
        }
    }
}

/// PIL `Image.crop((left, top, right, bottom))`: the box may reach outside the image, where the
/// result is black. Requires `right > left` and `bottom > top`.
pub fn crop_box(img: &RgbImage, left: i64, top: i64, right: i64, bottom: i64) -> RgbImage {
    let out_w = (right - left).max(0) as u32;
    let out_h = (bottom - top).max(0) as u32;
    let mut out = RgbImage::zeros(out_w, out_h);
    let (iw, ih) = (img.width as i64, img.height as i64);
    let x0 = left.max(0);
    let x1 = right.min(iw);
    if x1 <= x0 {
        return out;
    }
    for oy in 0..out_h as i64 {
        let sy = top + oy;
        if sy < 0 || sy >= ih {
            continue;
        }
        let src = ((sy * iw + x0) * 3) as usize;
        let dst = ((oy * out_w as i64 + (x0 - left)) * 3) as usize;
        let n = ((x1 - x0) * 3) as usize;
        out.data[dst..dst + n].copy_from_slice(&img.data[src..src + n]);
    }
    out
}

/// The geometry `resize_and_crop_image` uses in center-crop mode: the int-truncated cover size
/// and the crop box (floor division, so a one-pixel shortfall starts the box at −1).
pub fn center_crop_cover_geometry(
    width: u32,
    height: u32,
    target_w: u32,
    target_h: u32,
) -> ((u32, u32), [i64; 4]) {
    let scale = (target_w as f64 / width as f64).max(target_h as f64 / height as f64);
    let new_w = (width as f64 * scale) as u32;
    let new_h = (height as f64 * scale) as u32;
    let left = (new_w as i64 - target_w as i64).div_euclid(2);
    let top = (new_h as i64 - target_h as i64).div_euclid(2);
    (
        (new_w, new_h),
        [left, top, left + target_w as i64, top + target_h as i64],
    )
}

/// `resize_and_crop_image(image, target_size=(W, H), resize_method)`.
pub fn resize_and_crop_image(
    img: &RgbImage,
    target_w: u32,
    target_h: u32,
    method: ResizeMethod,
) -> Result<RgbImage> {
    match method {
        ResizeMethod::CenterCrop => {
            let ((new_w, new_h), [l, t, r, b]) =
                center_crop_cover_geometry(img.width, img.height, target_w, target_h);
            // A cover side can truncate to 0 only for absurd aspect ratios; refuse it.
            check_dims(
                "resize_and_crop_image cover size",
                new_w as u64,
                new_h as u64,
            )?;
            let resized = pil_lanczos_resize(img, new_w, new_h);
            Ok(crop_box(&resized, l, t, r, b))
        }
        other => Err(PolicyError::UnsupportedImageOption {
            option: format!("image_resizing_method={}", other.as_str()),
            reason: "the spec documents only center_crop and no fixture pins the others".into(),
        }),
    }
}

/// `center_crop(img, target_h, target_w)` of the inference utils: crops to at most the target,
/// centered with floor division.
pub fn center_crop(img: &RgbImage, target_h: u32, target_w: u32) -> RgbImage {
    let crop_w = target_w.min(img.width) as i64;
    let crop_h = target_h.min(img.height) as i64;
    let left = ((img.width as i64 - crop_w) / 2).max(0);
    let top = ((img.height as i64 - crop_h) / 2).max(0);
    crop_box(img, left, top, left + crop_w, top + crop_h)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: u32, h: u32) -> RgbImage {
        let data = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        RgbImage::from_raw("ramp", w, h, 3, data).unwrap()
    }

    #[test]
    fn cover_geometry_reproduces_the_341_quirk() {
        let (size, boxx) = center_crop_cover_geometry(300, 300, 342, 256);
        assert_eq!(size, (341, 341));
        assert_eq!(boxx, [-1, 42, 341, 298]);
        let out = crop_box(&ramp(341, 341), -1, 42, 341, 298);
        assert_eq!((out.width(), out.height()), (342, 256));
        assert!((0..256).all(|y| out.as_bytes()[(y * 342 * 3) as usize..][..3] == [0, 0, 0]));
    }

    #[test]
    fn raw_buffers_are_checked() {
        assert!(matches!(
            RgbImage::from_raw("c", 4, 4, 3, vec![0; 47]),
            Err(PolicyError::ImageSize { .. })
        ));
        assert!(matches!(
            RgbImage::from_raw("c", 4, 4, 4, vec![0; 64]),
            Err(PolicyError::ImageChannels { .. })
        ));
        assert!(matches!(
            RgbImage::from_raw("c", 0, 4, 3, vec![]),
            Err(PolicyError::ImageDimensions { .. })
        ));
    }

    #[test]
    fn center_crop_keeps_small_images() {
        let img = ramp(100, 50);
        let out = center_crop(&img, 224, 224);
        assert_eq!((out.width(), out.height()), (100, 50));
        assert_eq!(out, img);
    }

    #[test]
    fn methods_parse_by_name_in_any_case() {
        assert_eq!(
            ResizeMethod::from_name("CENTER_CROP"),
            Some(ResizeMethod::CenterCrop)
        );
        assert_eq!(
            ResizeMethod::from_name("resize_fit"),
            Some(ResizeMethod::ResizeFit)
        );
        assert_eq!(ResizeMethod::from_name("bogus"), None);
        let err = resize_and_crop_image(&ramp(8, 8), 4, 4, ResizeMethod::ResizeNoCrop).unwrap_err();
        assert!(matches!(err, PolicyError::UnsupportedImageOption { .. }));
    }

    #[test]
    fn png_round_trips_exactly_and_jpeg_decodes_to_the_same_size() {
        let img = ramp(17, 9);
        let png = encode_png(&img).unwrap();
        assert_eq!(
            decode_image("p", &ImageEncoding::Encoded, &png).unwrap(),
            img
        );
        let jpeg = encode_jpeg(&img, 95).unwrap();
        let back = decode_image("j", &ImageEncoding::Encoded, &jpeg).unwrap();
        assert_eq!((back.width(), back.height()), (17, 9));
        let truncated = &png[..png.len() / 2];
        assert!(decode_image("t", &ImageEncoding::Encoded, truncated).is_err());
    }
}
