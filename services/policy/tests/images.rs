//! `images.safetensors`: LANCZOS cover-resize and crop, the 224 center crop, and the SmolVLM2
//! processor (slow PIL LANCZOS / fast torch AA bicubic; nosplit and size224 variants) up to the
//! uint8 image before normalization, plus both normalization LUTs. Everything is compared bit
//! for bit, which the README says the restated resamplers achieve.
//! The bilinear 512→224 `vit_input_224.*` tensors belong to the model runtime and are not
//! checked here.

mod common;

use std::collections::BTreeMap;

use common::{policy_io_dir, Tensors};
use vla_policy::images::{
    center_crop, center_crop_cover_geometry, resize_and_crop_image, ResizeMethod, RgbImage,
};
use vla_policy::processor::{ProcessorVariant, SmolVlmImageConfig, SmolVlmImageProcessor};

struct Fixture {
    t: Tensors,
    meta: serde_json::Value,
}

fn fixture() -> Option<Fixture> {
    let dir = policy_io_dir()?;
    let meta =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    Some(Fixture {
        t: Tensors::open(&dir.join("images.safetensors")),
        meta,
    })
}

fn hwc(t: &Tensors, name: &str) -> RgbImage {
    let (shape, data) = t.u8(name);
    RgbImage::from_raw(
        name,
        shape[1] as u32,
        shape[0] as u32,
        shape[2] as u32,
        data,
    )
    .unwrap()
}

fn assert_same(what: &str, got: &[u8], want: &[u8]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let diffs: Vec<(usize, u8, u8)> = got
        .iter()
        .zip(want)
        .enumerate()
        .filter(|(_, (a, b))| a != b)
        .map(|(i, (a, b))| (i, *a, *b))
        .collect();
    let max = diffs
        .iter()
        .map(|(_, a, b)| a.abs_diff(*b))
        .max()
        .unwrap_or(0);
    assert!(
        diffs.is_empty(),
        "{what}: {} of {} differ (max {max}), first {:?}",
        diffs.len(),
        got.len(),
        &diffs[..diffs.len().min(5)]
    );
}

fn image_config(meta: &serde_json::Value) -> SmolVlmImageConfig {
    SmolVlmImageConfig::from_json_str(&meta["images"]["preprocessor_config_used"].to_string())
        .unwrap()
}

const RAW: [&str; 3] = ["img0_640x480", "img1_360x480", "img2_300x300"];

#[test]
fn cover_resize_and_crops_match_pil_bitwise() {
    let Some(fx) = fixture() else { return };
    for name in RAW {
        let raw = hwc(&fx.t, &format!("raw.{name}"));
        for (tw, th) in [(384u32, 384u32), (342, 256)] {
            let key = format!("{tw}x{th}");
            let m = &fx.meta["images"]["per_image"][name][&key];
            let ((nw, nh), boxx) = center_crop_cover_geometry(raw.width(), raw.height(), tw, th);
            assert_eq!(
                vec![nw as u64, nh as u64],
                serde_json::from_value::<Vec<u64>>(m["cover_size_wh_int_trunc"].clone()).unwrap()
            );
            assert_eq!(
                boxx.to_vec(),
                serde_json::from_value::<Vec<i64>>(m["pil_crop_box_ltrb"].clone()).unwrap(),
                "{name} {key}"
            );

            let resized = resize_and_crop_image(&raw, tw, th, ResizeMethod::CenterCrop).unwrap();
            assert_eq!((resized.width(), resized.height()), (tw, th));
            assert_eq!(
                resized.byte_sum(),
                m["resized_u8_sum"].as_u64().unwrap(),
                "{name} {key} resized sum"
            );
            if m["resized_stored"].as_bool().unwrap() {
                let (_, want) = fx.t.u8(&format!("resized_{key}.{name}"));
                assert_same(&format!("resized_{key}.{name}"), resized.as_bytes(), &want);
            }
            if m["black_pad_from_crop_box"].as_bool().unwrap() {
                let col0_max = (0..th as usize)
                    .flat_map(|y| resized.as_bytes()[y * tw as usize * 3..][..3].to_vec())
                    .max();
                assert_eq!(col0_max, Some(0), "{name} {key}: column 0 must be black");
            }
            let crop = center_crop(&resized, 224, 224);
            assert_eq!((crop.width(), crop.height()), (224, 224));
            assert_eq!(
                crop.byte_sum(),
                m["crop224_u8_sum"].as_u64().unwrap(),
                "{name} {key} crop sum"
            );
            if m["crop_stored"].as_bool().unwrap() {
                let (_, want) = fx.t.u8(&format!("crop224_{key}.{name}"));
                assert_same(&format!("crop224_{key}.{name}"), crop.as_bytes(), &want);
            }
        }
    }
}

fn processor(fx: &Fixture, variant: &str) -> SmolVlmImageProcessor {
    let m = &fx.meta["images"]["processor"][variant];
    let kwargs: BTreeMap<String, serde_json::Value> =
        serde_json::from_value(m["processor_kwargs"].clone()).unwrap();
    let cfg = image_config(&fx.meta).with_kwargs(&kwargs).unwrap();
    let v = if variant.starts_with("slow") {
        ProcessorVariant::Slow
    } else {
        ProcessorVariant::Fast
    };
    SmolVlmImageProcessor::new(cfg, v).unwrap()
}

fn chw(img: &RgbImage) -> Vec<u8> {
    (0..3)
        .flat_map(|c| {
            img.as_bytes()
                .iter()
                .skip(c)
                .step_by(3)
                .copied()
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn smolvlm_processors_match_before_normalization() {
    let Some(fx) = fixture() else { return };
    let crop = hwc(&fx.t, "crop224_384x384.img0_640x480");
    for variant in [
        "slow_nosplit",
        "fast_nosplit",
        "slow_size224",
        "fast_size224",
    ] {
        let p = processor(&fx, variant);
        let out = p.resize_to_encoder(&crop).unwrap();
        assert_eq!((out.width(), out.height()), (512, 512), "{variant}");
        let (_, want) = fx.t.u8(&format!("proc.{variant}.resized_u8_chw"));
        assert_same(variant, &chw(&out), &want);
    }
}

#[test]
fn normalization_luts_match_both_formulas() {
    let Some(fx) = fixture() else { return };
    for (variant, key) in [
        ("slow_nosplit", "proc.lut_slow_f32"),
        ("fast_nosplit", "proc.lut_fast_f32"),
    ] {
        let p = processor(&fx, variant);
        let (_, want) = fx.t.f32(key);
        let got: Vec<f32> = p.lut().iter().flatten().copied().collect();
        let bad = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(bad, 0, "{key}");
    }
}

#[test]
fn pixel_values_sums_match_the_reference() {
    let Some(fx) = fixture() else { return };
    let crop = hwc(&fx.t, "crop224_384x384.img0_640x480");
    for variant in [
        "slow_nosplit",
        "fast_nosplit",
        "slow_size224",
        "fast_size224",
    ] {
        let p = processor(&fx, variant);
        let pv = p.process(std::slice::from_ref(&crop)).unwrap();
        assert_eq!(pv.shape, [1, 3, 512, 512]);
        let sum: f64 = pv.data.iter().map(|&v| v as f64).sum();
        let want = fx.meta["images"]["processor"][variant]["pixel_values_f64_sum"]
            .as_f64()
            .unwrap();
        assert!(
            (sum - want).abs() < 1e-6 * want.abs(),
            "{variant}: {sum} vs {want}"
        );
    }
}

#[test]
fn default_splitting_of_a_2048_image_is_refused() {
    let Some(fx) = fixture() else { return };
    let crop = hwc(&fx.t, "crop224_384x384.img0_640x480");
    let p = SmolVlmImageProcessor::new(image_config(&fx.meta), ProcessorVariant::Fast).unwrap();
    let err = p.process(&[crop]).unwrap_err();
    assert!(err.to_string().contains("do_image_splitting"), "{err}");
}

fn synthetic(w: u32, h: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 7 % 256) as u8,
            (y * 3 % 256) as u8,
            ((x ^ y) % 256) as u8,
        ])
    })
}

fn encode(img: &image::DynamicImage, fmt: image::ImageFormat) -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, fmt).unwrap();
    buf.into_inner()
}

fn fast_nosplit(meta: &serde_json::Value) -> SmolVlmImageProcessor {
    let kw: BTreeMap<String, serde_json::Value> =
        [("do_image_splitting".to_string(), serde_json::json!(false))].into();
    SmolVlmImageProcessor::new(
        image_config(meta).with_kwargs(&kw).unwrap(),
        ProcessorVariant::Fast,
    )
    .unwrap()
}

#[test]
fn many_sizes_and_aspect_ratios_give_model_sized_tensors() {
    use vla_policy::images::{decode_image, ImageEncoding};
    let Some(fx) = fixture() else { return };
    let proc = fast_nosplit(&fx.meta);
    for (w, h) in [
        (640u32, 480u32),
        (480, 640),
        (80, 60),
        (100, 37),
        (37, 100),
        (1, 1),
        (342, 256),
        (2000, 300),
    ] {
        for fmt in [image::ImageFormat::Png, image::ImageFormat::Jpeg] {
            let bytes = encode(&image::DynamicImage::ImageRgb8(synthetic(w, h)), fmt);
            let img = decode_image("cam", &ImageEncoding::Encoded, &bytes).unwrap();
            assert_eq!((img.width(), img.height()), (w, h));
            let resized = resize_and_crop_image(&img, 342, 256, ResizeMethod::CenterCrop).unwrap();
            assert_eq!((resized.width(), resized.height()), (342, 256), "{w}x{h}");
            let crop = center_crop(&resized, 224, 224);
            assert_eq!((crop.width(), crop.height()), (224, 224));
            let pv = proc.process(&[crop.clone(), crop]).unwrap();
            assert_eq!(pv.shape, [2, 3, 512, 512], "{w}x{h}");
            assert!(
                pv.data.iter().all(|v| (-1.0..=1.0).contains(v)),
                "{w}x{h}: values outside [-1, 1]"
            );
            if w * h > 1 {
                assert!(
                    pv.data.iter().any(|&v| v != pv.data[0]),
                    "{w}x{h}: image lost its content"
                );
            }
        }
    }
    // Raw RGB8 takes the same path.
    let raw = synthetic(80, 60).into_raw();
    let img = decode_image(
        "cam",
        &ImageEncoding::Raw {
            width: 80,
            height: 60,
            channels: 3,
        },
        &raw,
    )
    .unwrap();
    assert_eq!(img.as_bytes(), &raw[..]);
}

#[test]
fn extreme_aspect_ratios_are_refused_before_allocating() {
    let img = RgbImage::from_raw("cam", 3000, 40, 3, vec![7; 3000 * 40 * 3]).unwrap();
    // Cover scale 6.4 would make a 19200-pixel-wide intermediate.
    let err = resize_and_crop_image(&img, 342, 256, ResizeMethod::CenterCrop).unwrap_err();
    assert!(
        matches!(err, vla_policy::PolicyError::ImageDimensions { .. }),
        "{err}"
    );
}

#[test]
fn corrupt_truncated_and_odd_images_are_typed_errors() {
    use vla_policy::images::{decode_image, ImageEncoding};
    use vla_policy::PolicyError as E;
    let png = encode(
        &image::DynamicImage::ImageRgb8(synthetic(64, 48)),
        image::ImageFormat::Png,
    );
    let jpg = encode(
        &image::DynamicImage::ImageRgb8(synthetic(64, 48)),
        image::ImageFormat::Jpeg,
    );
    let enc = ImageEncoding::Encoded;

    assert!(matches!(
        decode_image("c", &enc, b"definitely not an image"),
        Err(E::ImageFormat { .. })
    ));
    assert!(matches!(
        decode_image("c", &enc, &[]),
        Err(E::ImageFormat { .. })
    ));
    assert!(matches!(
        decode_image("c", &enc, &png[..png.len() / 2]),
        Err(E::ImageDecode { .. })
    ));
    assert!(matches!(
        decode_image("c", &enc, &png[..40]),
        Err(E::ImageDecode { .. })
    ));
    assert!(matches!(
        decode_image("c", &enc, &jpg[..20]),
        Err(E::ImageDecode { .. })
    ));
    let mut flipped = png.clone();
    for b in flipped[60..200].iter_mut() {
        *b ^= 0x5a;
    }
    assert!(matches!(
        decode_image("c", &enc, &flipped),
        Err(E::ImageDecode { .. })
    ));

    // Oversized images are refused from the header, before decoding pixels.
    let wide = encode(
        &image::DynamicImage::ImageRgb8(synthetic(9000, 1)),
        image::ImageFormat::Png,
    );
    assert!(matches!(
        decode_image("c", &enc, &wide),
        Err(E::ImageDimensions { width: 9000, .. })
    ));

    // 16-bit PNGs are not camera RGB8.
    let deep = image::DynamicImage::ImageRgb16(image::ImageBuffer::from_pixel(
        8,
        8,
        image::Rgb([1000u16, 2, 3]),
    ));
    let err = decode_image("c", &enc, &encode(&deep, image::ImageFormat::Png)).unwrap_err();
    assert!(matches!(err, E::ImageFormat { .. }), "{err}");

    // Gray and RGBA convert to RGB.
    let gray =
        image::DynamicImage::ImageLuma8(image::GrayImage::from_pixel(5, 4, image::Luma([77])));
    let img = decode_image("c", &enc, &encode(&gray, image::ImageFormat::Png)).unwrap();
    assert!(img.as_bytes().iter().all(|&b| b == 77) && img.as_bytes().len() == 60);
    let rgba = image::DynamicImage::ImageRgba8(image::RgbaImage::from_pixel(
        3,
        2,
        image::Rgba([1, 2, 3, 0]),
    ));
    let img = decode_image("c", &enc, &encode(&rgba, image::ImageFormat::Png)).unwrap();
    assert_eq!(&img.as_bytes()[..3], &[1, 2, 3]);

    let raw = |w, h, c, n: usize| {
        decode_image(
            "c",
            &ImageEncoding::Raw {
                width: w,
                height: h,
                channels: c,
            },
            &vec![0u8; n],
        )
    };
    assert!(matches!(
        raw(4, 4, 3, 47),
        Err(E::ImageSize {
            expected: 48,
            actual: 47,
            ..
        })
    ));
    assert!(matches!(
        raw(4, 4, 1, 16),
        Err(E::ImageChannels { channels: 1, .. })
    ));
    assert!(matches!(
        raw(4, 4, 4, 64),
        Err(E::ImageChannels { channels: 4, .. })
    ));
    assert!(matches!(raw(0, 4, 3, 0), Err(E::ImageDimensions { .. })));
    assert!(matches!(
        raw(9000, 1, 3, 27000),
        Err(E::ImageDimensions { .. })
    ));
}
