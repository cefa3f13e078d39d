//! The SmolVLM2 image processor on the 224 crops: resize, square to the encoder size, rescale
//! and normalize into `pixel_values` `[N, 3, H, W]` f32.
//!
//! What it owns: [`SmolVlmImageConfig`] (from the processor folder's `preprocessor_config.json`,
//! with the checkpoint's `processor_kwargs` applied on top) and [`SmolVlmImageProcessor`], in its
//! two variants: slow (`SmolVLMImageProcessor`, PIL LANCZOS) and fast
//! (`SmolVLMImageProcessorFast`, torch antialiased bicubic, chosen by `use_hf_fast_tokenizer`).
//! The bilinear 512→224 resize that follows is the model runtime's job, not this module's.
//!
//! In: [`RgbImage`]s in model order (timestep-major, then camera). Out: [`PixelValues`].
//! Spec: foundry-vla.md §5.3 step 3; golden README `policy_io` → `images.safetensors` step 3.
//!
//! Chain per image: `size` resize (longest edge 2048 by default: the 224 crop is upsampled),
//! uint8 round trip, then either a square resize to `max_image_size` (splitting off) or the
//! encoder-multiple resize of image splitting, which for images that end up no larger than
//! `max_image_size` is a single tile. Multi-tile splitting is refused with a typed error.
//! The rescale/normalize step is a per-channel lookup table built with each variant's exact
//! float formula:
//! - slow: `(f32(f64(u) · rescale_factor) − f32(mean)) / f32(std)`
//! - fast (fused): `(f32(u) − f32(mean)·f32(1/rescale_factor)) / (f32(std)·f32(1/rescale_factor))`

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::config::read_limited;
use crate::error::{PolicyError, Result};
use crate::images::RgbImage;
use crate::resample::{pil_lanczos_resize, torch_aa_bicubic_resize};

/// transformers' `MAX_IMAGE_SIZE` cap of the SmolVLM processors.
const MAX_IMAGE_SIZE: u32 = 4096;

/// Which HF image processor class the checkpoint's settings select.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcessorVariant {
    /// `SmolVLMImageProcessor`: PIL LANCZOS.
    Slow,
    /// `SmolVLMImageProcessorFast`: torchvision bicubic with antialias (LANCZOS is replaced).
    Fast,
}

/// The `size` setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SizeSpec {
    /// Scale so the longest edge equals this, keeping the aspect ratio (even short side).
    LongestEdge(u32),
    /// Resize to exactly this height and width.
    Exact {
        /// Output height.
        height: u32,
        /// Output width.
        width: u32,
    },
}

/// The SmolVLM image processor settings that affect pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct SmolVlmImageConfig {
    /// Apply the `size` resize.
    pub do_resize: bool,
    /// First resize target.
    pub size: SizeSpec,
    /// Encoder tile size (`max_image_size.longest_edge`).
    pub max_image_size: u32,
    /// Split into encoder tiles (single-tile results only).
    pub do_image_splitting: bool,
    /// Multiply by `rescale_factor`.
    pub do_rescale: bool,
    /// Usually 1/255.
    pub rescale_factor: f64,
    /// Subtract mean, divide by std.
    pub do_normalize: bool,
    /// Per-channel mean.
    pub image_mean: [f64; 3],
    /// Per-channel std.
    pub image_std: [f64; 3],
    /// PIL resample code: 1 = LANCZOS, 3 = BICUBIC.
    pub resample: u32,
}

#[derive(Deserialize)]
struct RawConfig {
    #[serde(default = "yes")]
    do_resize: bool,
    size: serde_json::Value,
    max_image_size: serde_json::Value,
    #[serde(default = "yes")]
    do_image_splitting: bool,
    #[serde(default = "yes")]
    do_rescale: bool,
    rescale_factor: f64,
    #[serde(default = "yes")]
    do_normalize: bool,
    image_mean: Vec<f64>,
    image_std: Vec<f64>,
    resample: u32,
}

fn yes() -> bool {
    true
}

fn invalid(field: &str, value: &serde_json::Value, reason: &str) -> PolicyError {
    PolicyError::InvalidConfigValue {
        file: "preprocessor_config.json".into(),
        field: field.into(),
        value: value.to_string(),
        reason: reason.into(),
    }
}

fn parse_size(v: &serde_json::Value) -> Result<SizeSpec> {
    let get = |k: &str| {
        v.get(k)
            .and_then(serde_json::Value::as_u64)
            .filter(|&n| n > 0 && n <= MAX_IMAGE_SIZE as u64)
    };
    if let Some(n) = get("longest_edge") {
        return Ok(SizeSpec::LongestEdge(n as u32));
    }
    match (get("height"), get("width")) {
        (Some(h), Some(w)) => Ok(SizeSpec::Exact {
            height: h as u32,
            width: w as u32,
        }),
        _ => Err(invalid(
            "size",
            v,
            "expected {longest_edge} or {height, width}, each 1..=4096",
        )),
    }
}

fn parse_edge(v: &serde_json::Value) -> Result<u32> {
    v.get("longest_edge")
        .and_then(serde_json::Value::as_u64)
        .filter(|&n| n > 0 && n <= MAX_IMAGE_SIZE as u64)
        .map(|n| n as u32)
        .ok_or_else(|| invalid("max_image_size", v, "expected {longest_edge: 1..=4096}"))
}

fn triple(field: &str, v: &[f64]) -> Result<[f64; 3]> {
    match v {
        [a, b, c] => Ok([*a, *b, *c]),
        [a] => Ok([*a; 3]),
        _ => Err(invalid(
            field,
            &serde_json::json!(v),
            "expected 1 or 3 values",
        )),
    }
}

impl SmolVlmImageConfig {
    /// Parses `preprocessor_config.json` text.
    pub fn from_json_str(text: &str) -> Result<Self> {
        let raw: RawConfig = serde_json::from_str(text).map_err(|e| PolicyError::Config {
            file: "preprocessor_config.json".into(),
            message: e.to_string(),
        })?;
        Ok(Self {
            do_resize: raw.do_resize,
            size: parse_size(&raw.size)?,
            max_image_size: parse_edge(&raw.max_image_size)?,
            do_image_splitting: raw.do_image_splitting,
            do_rescale: raw.do_rescale,
            rescale_factor: raw.rescale_factor,
            do_normalize: raw.do_normalize,
            image_mean: triple("image_mean", &raw.image_mean)?,
            image_std: triple("image_std", &raw.image_std)?,
            resample: raw.resample,
        })
    }

    /// Reads `<dir>/preprocessor_config.json`.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let path = dir.join("preprocessor_config.json");
        if !path.exists() {
            return Err(PolicyError::MissingProcessorFile {
                dir: dir.to_path_buf(),
                file: "preprocessor_config.json".into(),
            });
        }
        Self::from_json_str(&read_limited(&path, 1 << 20)?)
    }

    /// Applies the checkpoint's `processor_kwargs`, which override the processor call. Keys
    /// that would change pixels in ways this crate does not implement are refused.
    pub fn with_kwargs(mut self, kwargs: &BTreeMap<String, serde_json::Value>) -> Result<Self> {
        let kw_err =
            |k: &str, v: &serde_json::Value, reason: &str| PolicyError::InvalidConfigValue {
                file: "processor_kwargs".into(),
                field: k.into(),
                value: v.to_string(),
                reason: reason.into(),
            };
        let flag = |k: &str, v: &serde_json::Value| {
            v.as_bool()
                .ok_or_else(|| kw_err(k, v, "expected a boolean"))
        };
        for (k, v) in kwargs {
            match k.as_str() {
                "do_image_splitting" => self.do_image_splitting = flag(k, v)?,
                "do_resize" => self.do_resize = flag(k, v)?,
                "do_rescale" => self.do_rescale = flag(k, v)?,
                "do_normalize" => self.do_normalize = flag(k, v)?,
                "size" => self.size = parse_size(v)?,
                "max_image_size" => self.max_image_size = parse_edge(v)?,
                "rescale_factor" => {
                    self.rescale_factor = v
                        .as_f64()
                        .ok_or_else(|| kw_err(k, v, "expected a number"))?
                }
                _ => {
                    return Err(PolicyError::UnsupportedImageOption {
                        option: format!("processor_kwargs.{k}={v}"),
                        reason: "not a SmolVLM image setting this crate reproduces".into(),
                    })
                }
            }
        }
        Ok(self)
    }
}

/// `pixel_values` of one sample: `[N, 3, H, W]` row-major f32.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelValues {
    /// Shape `[N, 3, H, W]`.
    pub shape: [usize; 4],
    /// The values.
    pub data: Vec<f32>,
}

/// The SmolVLM image processor of one checkpoint.
#[derive(Debug, Clone)]
pub struct SmolVlmImageProcessor {
    config: SmolVlmImageConfig,
    variant: ProcessorVariant,
    lut: [[f32; 256]; 3],
}

impl SmolVlmImageProcessor {
    /// Builds the processor; fails for resample modes the variant cannot reproduce.
    pub fn new(config: SmolVlmImageConfig, variant: ProcessorVariant) -> Result<Self> {
        let ok = match variant {
            ProcessorVariant::Slow => config.resample == 1,
            // The fast class swaps LANCZOS for BICUBIC; BICUBIC stays BICUBIC.
            ProcessorVariant::Fast => config.resample == 1 || config.resample == 3,
        };
        if !ok {
            return Err(PolicyError::UnsupportedImageOption {
                option: format!("resample={}", config.resample),
                reason: format!("only LANCZOS (1) is reproduced for the {variant:?} processor (and BICUBIC (3) for Fast)"),
            });
        }
        let lut = build_lut(&config, variant);
        Ok(Self {
            config,
            variant,
            lut,
        })
    }

    /// The settings in use.
    pub fn config(&self) -> &SmolVlmImageConfig {
        &self.config
    }

    /// Slow or fast.
    pub fn variant(&self) -> ProcessorVariant {
        self.variant
    }

    /// The per-channel uint8 → pixel value table.
    pub fn lut(&self) -> &[[f32; 256]; 3] {
        &self.lut
    }

    fn resize(&self, img: &RgbImage, w: u32, h: u32) -> RgbImage {
        match self.variant {
            ProcessorVariant::Slow => pil_lanczos_resize(img, w, h),
            ProcessorVariant::Fast => torch_aa_bicubic_resize(img, w, h),
        }
    }

    /// The sizes the chain produces for a `width`×`height` input: (after `size`, final), each as
    /// (width, height). Fails when splitting would make several tiles.
    pub fn plan(&self, width: u32, height: u32) -> Result<((u32, u32), (u32, u32))> {
        let c = &self.config;
        let first = if c.do_resize {
            let (h, w) = match c.size {
                SizeSpec::LongestEdge(n) => resize_output_size(height, width, n),
                SizeSpec::Exact { height, width } => (height, width),
            };
            (w, h)
        } else {
            (width, height)
        };
        let m = c.max_image_size;
        let last = if c.do_image_splitting {
            let (h, w) = vision_encoder_size(first.1, first.0, m);
            if h > m || w > m {
                return Err(PolicyError::UnsupportedImageOption {
                    option: "do_image_splitting=true".into(),
                    reason: format!(
                        "a {width}x{height} image becomes {w}x{h}, i.e. several {m}px tiles; only single-tile \
                         images are supported (set processor_kwargs do_image_splitting: false)"
                    ),
                });
            }
            (w, h)
        } else {
            (m, m)
        };
        Ok((first, last))
    }

    /// The uint8 image right before rescale/normalize (`do_rescale=False, do_normalize=False`).
    pub fn resize_to_encoder(&self, img: &RgbImage) -> Result<RgbImage> {
        let ((w1, h1), (w2, h2)) = self.plan(img.width(), img.height())?;
        let first = self.resize(img, w1, h1);
        Ok(self.resize(&first, w2, h2))
    }

    /// Processes the images of one sample into `pixel_values` `[N, 3, H, W]`.
    pub fn process(&self, images: &[RgbImage]) -> Result<PixelValues> {
        let mut data = Vec::new();
        let mut hw = None;
        for img in images {
            let out = self.resize_to_encoder(img)?;
            let (w, h) = (out.width() as usize, out.height() as usize);
            match hw {
                None => hw = Some((h, w)),
                Some(prev) if prev != (h, w) => {
                    return Err(PolicyError::ShapeMismatch {
                        what: "processed image size".into(),
                        expected: prev.0 * prev.1,
                        actual: h * w,
                    })
                }
                Some(_) => {}
            }
            data.reserve(3 * h * w);
            let bytes = out.as_bytes();
            for (c, lut) in self.lut.iter().enumerate() {
                data.extend(bytes.iter().skip(c).step_by(3).map(|&u| lut[u as usize]));
            }
        }
        let (h, w) = hw.unwrap_or((0, 0));
        Ok(PixelValues {
            shape: [images.len(), 3, h, w],
            data,
        })
    }
}

fn build_lut(c: &SmolVlmImageConfig, variant: ProcessorVariant) -> [[f32; 256]; 3] {
    let mut lut = [[0f32; 256]; 3];
    for (ch, table) in lut.iter_mut().enumerate() {
        let (mean, std) = (c.image_mean[ch] as f32, c.image_std[ch] as f32);
        for (u, v) in table.iter_mut().enumerate() {
            *v = match variant {
                ProcessorVariant::Slow => {
                    let x = if c.do_rescale {
                        (u as f64 * c.rescale_factor) as f32
                    } else {
                        u as f32
                    };
                    if c.do_normalize {
                        (x - mean) / std
                    } else {
                        x
                    }
                }
                ProcessorVariant::Fast => {
                    let inv = (1.0 / c.rescale_factor) as f32;
                    match (c.do_rescale, c.do_normalize) {
                        (true, true) => (u as f32 - mean * inv) / (std * inv),
                        (true, false) => u as f32 * c.rescale_factor as f32,
                        (false, true) => (u as f32 - mean) / std,
                        (false, false) => u as f32,
                    }
                }
            };
        }
    }
    lut
}

/// `get_resize_output_image_size`: longest edge to `max_len` keeping the aspect ratio (short
/// side made even), then capped at 4096. Returns (height, width).
pub fn resize_output_size(height: u32, width: u32, max_len: u32) -> (u32, u32) {
    let (mut h, mut w) = (height as f64, width as f64);
    let aspect = w / h;
    if w >= h {
        w = max_len as f64;
        h = (w / aspect).trunc();
        if h as u64 % 2 != 0 {
            h += 1.0;
        }
    } else {
        h = max_len as f64;
        w = (h * aspect).trunc();
        if w as u64 % 2 != 0 {
            w += 1.0;
        }
    }
    h = h.max(1.0);
    w = w.max(1.0);
    let aspect = w / h;
    let cap = MAX_IMAGE_SIZE as f64;
    if w >= h && w > cap {
        w = cap;
        h = (w / aspect).trunc();
    } else if h > w && h > cap {
        h = cap;
        w = (h * aspect).trunc();
    }
    (h.max(1.0) as u32, w.max(1.0) as u32)
}

/// `resize_for_vision_encoder`: both sides up to multiples of the tile size. Returns (h, w).
pub fn vision_encoder_size(height: u32, width: u32, tile: u32) -> (u32, u32) {
    let (h, w, t) = (height as f64, width as f64, tile as f64);
    let aspect = w / h;
    if w >= h {
        let w2 = (w / t).ceil() * t;
        let h2 = ((w2 / aspect).trunc() / t).ceil() * t;
        (h2 as u32, w2 as u32)
    } else {
        let h2 = (h / t).ceil() * t;
        let w2 = ((h2 * aspect).trunc() / t).ceil() * t;
        (h2 as u32, w2 as u32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_sizes_follow_the_hf_formulas() {
        assert_eq!(resize_output_size(224, 224, 2048), (2048, 2048));
        assert_eq!(resize_output_size(60, 80, 2048), (1536, 2048));
        assert_eq!(resize_output_size(481, 100, 2048), (2048, 426));
        assert_eq!(vision_encoder_size(224, 224, 512), (512, 512));
        assert_eq!(vision_encoder_size(2048, 2048, 512), (2048, 2048));
    }

    #[test]
    fn unknown_kwargs_are_refused() {
        let text = r#"{"size": {"longest_edge": 2048}, "max_image_size": {"longest_edge": 512}, "rescale_factor": 0.00392156862745098, "image_mean": [0.5,0.5,0.5], "image_std": [0.5,0.5,0.5], "resample": 1}"#;
        let cfg = SmolVlmImageConfig::from_json_str(text).unwrap();
        let kw: BTreeMap<String, serde_json::Value> =
            [("do_pan_and_scan".to_string(), serde_json::json!(true))].into();
        assert!(matches!(
            cfg.clone().with_kwargs(&kw),
            Err(PolicyError::UnsupportedImageOption { .. })
        ));
        let kw: BTreeMap<String, serde_json::Value> =
            [("do_image_splitting".to_string(), serde_json::json!(false))].into();
        assert!(!cfg.with_kwargs(&kw).unwrap().do_image_splitting);
    }
}
