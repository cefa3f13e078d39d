//! Unit tests of the key map: file validation and observation mapping.

use super::*;
use crate::value::NdArray;

const LIBERO: &str = r#"
cameras:
  scene: { key: observation/image }
  wrist: { key: observation/wrist_image, layout: hwc }
state:
  xyz: { key: observation/state, slice: [0, 3] }
  grip: { key: observation/state, slice: [3, 4] }
prompt: { key: prompt }
"#;

const ALOHA: &str = r#"
cameras:
  high: { key: [images, cam_high], layout: chw }
  low: { key: [images, cam_low] }
state:
  joints: { key: state }
prompt: { key: prompt, default: Do the task }
ignore_keys: [[images, cam_debug]]
"#;

/// An HWC image whose pixel (y, x) is `[y, x, seed]`.
fn hwc(h: usize, w: usize, seed: u8) -> NdArray {
    let mut px = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            px.extend([y as u8, x as u8, seed]);
        }
    }
    NdArray::from_u8("img", vec![h, w, 3], px).unwrap()
}

/// The same image as `hwc`, as `[3, H, W]` planes.
fn chw(h: usize, w: usize, seed: u8) -> NdArray {
    let mut planes = vec![0u8; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            planes[y * w + x] = y as u8;
            planes[h * w + y * w + x] = x as u8;
            planes[2 * h * w + y * w + x] = seed;
        }
    }
    NdArray::from_u8("img", vec![3, h, w], planes).unwrap()
}

fn libero_obs() -> Vec<(&'static str, Value)> {
    vec![
        ("observation/image", hwc(4, 5, 1).into()),
        ("observation/wrist_image", hwc(2, 3, 2).into()),
        (
            "observation/state",
            NdArray::from_f32("s", vec![4], &[0.5, -1.0, 2.0, 0.25])
                .unwrap()
                .into(),
        ),
        ("prompt", "pick up the cube".into()),
    ]
}

fn with(mut entries: Vec<(&'static str, Value)>, key: &'static str, v: Option<Value>) -> Value {
    entries.retain(|(k, _)| *k != key);
    if let Some(v) = v {
        entries.push((key, v));
    }
    Value::map(entries)
}

fn map(yaml: &str, obs: Value) -> Result<MappedObservation> {
    KeyMap::from_yaml_str(yaml).unwrap().map(obs)
}

#[test]
fn a_libero_style_observation_maps_to_cameras_state_and_prompt() {
    let m = map(LIBERO, Value::map(libero_obs())).unwrap();
    let scene = &m.images["scene"];
    assert_eq!((scene.width, scene.height), (5, 4));
    assert_eq!(scene.rgb, hwc(4, 5, 1).into_data());
    assert_eq!((m.images["wrist"].width, m.images["wrist"].height), (3, 2));
    assert_eq!(m.state["xyz"], vec![0.5, -1.0, 2.0]);
    assert_eq!(m.state["grip"], vec![0.25]);
    assert_eq!(m.prompt.as_deref(), Some("pick up the cube"));
}

#[test]
fn nested_chw_images_are_converted_to_hwc() {
    let obs = Value::map([
        (
            "images",
            Value::map([
                ("cam_high", Value::from(chw(3, 4, 9))),
                ("cam_low", chw(2, 2, 7).into()),
                ("cam_debug", Value::Nil),
            ]),
        ),
        ("state", Value::from(vec![0.1, 0.2])),
    ]);
    let m = map(ALOHA, obs).unwrap();
    assert_eq!(m.images["high"].rgb, hwc(3, 4, 9).into_data());
    assert_eq!((m.images["high"].width, m.images["high"].height), (4, 3));
    // auto layout: last dimension 2, first 3 → planes.
    assert_eq!(m.images["low"].rgb, hwc(2, 2, 7).into_data());
    assert_eq!(m.state["joints"], vec![0.1, 0.2]);
    assert_eq!(m.prompt.as_deref(), Some("Do the task"));
}

#[test]
fn missing_keys_are_named_with_what_is_there() {
    let err = map(LIBERO, with(libero_obs(), "observation/wrist_image", None)).unwrap_err();
    match err {
        OpenpiError::MissingKey {
            key,
            needed_for,
            available,
        } => {
            assert_eq!(key, "observation/wrist_image");
            assert_eq!(needed_for, "camera wrist");
            assert!(available.contains(&"observation/image".to_string()));
        }
        other => panic!("{other:?}"),
    }
    let nested = Value::map([
        (
            "images",
            Value::map([("cam_high", Value::from(chw(2, 2, 0)))]),
        ),
        ("state", Value::from(vec![0.0])),
    ]);
    let err = map(ALOHA, nested).unwrap_err();
    assert!(
        matches!(&err, OpenpiError::MissingKey { key, available, .. }
            if key == "images/cam_low" && available == &vec!["cam_high".to_string()]),
        "{err:?}"
    );
}

#[test]
fn unknown_keys_are_refused_unless_ignored() {
    let obs = || with(libero_obs(), "observation/extra", Some(Value::Int(1)));
    match map(LIBERO, obs()).unwrap_err() {
        OpenpiError::UnknownKeys { keys } => assert_eq!(keys, vec!["observation/extra"]),
        other => panic!("{other:?}"),
    }
    let ignoring = format!("{LIBERO}ignore_keys: [observation/extra]\n");
    assert!(map(&ignoring, obs()).is_ok());
    let lax = format!("{LIBERO}extra_keys: ignore\n");
    assert!(map(&lax, obs()).is_ok());
    // Nested: an unmapped camera inside a mapped dict is named by its path.
    let nested = Value::map([
        (
            "images",
            Value::map([
                ("cam_high", Value::from(chw(2, 2, 0))),
                ("cam_low", chw(2, 2, 0).into()),
                ("cam_left", chw(2, 2, 0).into()),
            ]),
        ),
        ("state", Value::from(vec![0.0])),
    ]);
    match map(ALOHA, nested).unwrap_err() {
        OpenpiError::UnknownKeys { keys } => assert_eq!(keys, vec!["images/cam_left"]),
        other => panic!("{other:?}"),
    }
}

#[test]
fn images_of_the_wrong_dtype_or_shape_are_typed_errors() {
    let float_img = NdArray::from_f32("x", vec![2, 2, 3], &[0.5; 12]).unwrap();
    let cases: Vec<(Value, &str)> = vec![
        (float_img.into(), "dtype <f4"),
        (
            NdArray::from_u8("x", vec![4, 4], vec![0; 16])
                .unwrap()
                .into(),
            "3 dimensions",
        ),
        (
            NdArray::from_u8("x", vec![2, 2, 4], vec![0; 16])
                .unwrap()
                .into(),
            "last dimension",
        ),
        (
            NdArray::from_u8("x", vec![0, 2, 3], vec![]).unwrap().into(),
            "no pixels",
        ),
        ("a path".into(), "a str"),
    ];
    for (img, needle) in cases {
        let err = map(LIBERO, with(libero_obs(), "observation/image", Some(img))).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("observation/image"), "{msg}");
        assert!(msg.contains(needle), "{needle}: {msg}");
        assert!(matches!(
            err,
            OpenpiError::WrongType { .. } | OpenpiError::ImageShape { .. }
        ));
    }
    // An explicit chw layout with a non-RGB first dimension.
    let yaml = "cameras:\n  c: { key: im, layout: chw }\n";
    let obs = Value::map([("im", Value::from(hwc(4, 4, 0)))]);
    assert!(matches!(
        map(yaml, obs),
        Err(OpenpiError::ImageShape { .. })
    ));
}

#[test]
fn state_accepts_lists_scalars_and_numpy_scalars() {
    let yaml = "state:\n  a: { key: a }\n  b: { key: b }\n  c: { key: c }\n";
    let obs = Value::map([
        ("a", Value::from(vec![Value::Int(1), Value::Float(2.5)])),
        ("b", Value::Float(0.75)),
        (
            "c",
            NdArray::new("c", DType::I32, vec![], (-3i32).to_le_bytes().to_vec())
                .unwrap()
                .into(),
        ),
    ]);
    let m = map(yaml, obs).unwrap();
    assert_eq!(m.state["a"], vec![1.0, 2.5]);
    assert_eq!(m.state["b"], vec![0.75]);
    assert_eq!(m.state["c"], vec![-3.0]);
    assert_eq!(m.prompt, None);
}

#[test]
fn bad_state_values_are_typed_errors() {
    let state = |v: Value| map(LIBERO, with(libero_obs(), "observation/state", Some(v)));
    match state(Value::from(vec![0.0, 1.0, 2.0])).unwrap_err() {
        OpenpiError::SliceOutOfRange {
            field, end, len, ..
        } => assert_eq!((field.as_str(), end, len), ("grip", 4, 3)),
        other => panic!("{other:?}"),
    }
    match state(Value::from(vec![0.0, f64::NAN, 2.0, 3.0])).unwrap_err() {
        OpenpiError::NonFinite { index, .. } => assert_eq!(index, 1),
        other => panic!("{other:?}"),
    }
    let two_d = NdArray::from_f64("s", vec![2, 2], &[0.0; 4]).unwrap();
    assert!(matches!(
        state(two_d.into()),
        Err(OpenpiError::WrongType { .. })
    ));
    assert!(matches!(
        state(Value::from(vec![Value::Str("x".into())])),
        Err(OpenpiError::WrongType { .. })
    ));
    let text = NdArray::new("s", DType::Unicode(1), vec![1], vec![b'a', 0, 0, 0]).unwrap();
    assert!(matches!(
        state(text.into()),
        Err(OpenpiError::WrongType { .. })
    ));
}

#[test]
fn prompts_come_from_str_bytes_or_numpy_text_and_defaults_fill_gaps() {
    let prompt = |v: Option<Value>| map(LIBERO, with(libero_obs(), "prompt", v));
    assert!(matches!(
        prompt(None),
        Err(OpenpiError::MissingKey { ref key, .. }) if key == "prompt"
    ));
    assert_eq!(
        prompt(Some(Value::Bin(b"open".to_vec())))
            .unwrap()
            .prompt
            .as_deref(),
        Some("open")
    );
    let text: Vec<u8> = "stack\0"
        .chars()
        .flat_map(|c| (c as u32).to_le_bytes())
        .collect();
    let arr = NdArray::new("p", DType::Unicode(6), vec![], text).unwrap();
    assert_eq!(
        prompt(Some(arr.into())).unwrap().prompt.as_deref(),
        Some("stack")
    );
    assert!(matches!(
        prompt(Some(Value::Int(3))),
        Err(OpenpiError::WrongType { .. })
    ));
    let with_default = LIBERO.replace("{ key: prompt }", "{ key: prompt, default: fold }");
    for v in [None, Some(Value::Nil)] {
        let m = map(&with_default, with(libero_obs(), "prompt", v)).unwrap();
        assert_eq!(m.prompt.as_deref(), Some("fold"));
    }
}

#[test]
fn the_top_level_must_be_a_dict() {
    assert!(matches!(
        map(LIBERO, Value::from(vec![1.0])),
        Err(OpenpiError::NotADict { .. })
    ));
}

#[test]
fn bad_key_map_files_are_refused_with_the_setting_named() {
    let parse_errors = [
        "cameras:\n  c: { key: im, layot: hwc }\n",
        "cameras:\n  c: { key: im, layout: hwcc }\n",
        "camera:\n  c: { key: im }\n",
        "state:\n  s: { key: 3 }\n",
        "state:\n  s: { key: a, slice: [1] }\n",
        "extra_keys: maybe\nstate:\n  s: { key: a }\n",
    ];
    for yaml in parse_errors {
        assert!(
            matches!(
                KeyMap::from_yaml_str(yaml),
                Err(OpenpiError::ConfigParse { .. })
            ),
            "{yaml}"
        );
    }
    let invalid = [
        ("{}", "cameras, state"),
        ("state:\n  s: { key: a, slice: [3, 3] }\n", "state.s.slice"),
        ("state:\n  s: { key: [] }\n", "state.s.key"),
        ("state:\n  s: { key: '' }\n", "state.s.key"),
        ("state:\n  s: { key: a }\nignore_keys: [a]\n", "ignore_keys"),
        (
            "cameras:\n  c: { key: im }\n  d: { key: im }\n",
            "cameras.c.key",
        ),
        (
            "cameras:\n  c: { key: [images, a] }\nstate:\n  s: { key: images }\n",
            "cameras.c.key",
        ),
    ];
    for (yaml, field) in invalid {
        match KeyMap::from_yaml_str(yaml) {
            Err(OpenpiError::ConfigInvalid { field: f, .. }) => assert_eq!(f, field, "{yaml}"),
            other => panic!("{yaml}: {other:?}"),
        }
    }
}

#[test]
fn key_maps_load_from_files_and_report_what_they_produce() {
    let dir = std::env::temp_dir().join(format!("vla-openpi-keymap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("keymap.yaml");
    std::fs::write(&path, LIBERO).unwrap();
    let km = KeyMap::from_file(&path).unwrap();
    assert_eq!(
        km.camera_names().collect::<Vec<_>>(),
        vec!["scene", "wrist"]
    );
    assert_eq!(
        km.state_fields().collect::<Vec<_>>(),
        vec![("grip", Some(1)), ("xyz", Some(3))]
    );
    assert!(km.has_prompt());
    let missing = KeyMap::from_file(&dir.join("absent.yaml")).unwrap_err();
    assert!(matches!(missing, OpenpiError::ConfigRead { .. }));
    assert!(missing.to_string().contains("absent.yaml"));
    std::fs::remove_dir_all(&dir).unwrap();
}
