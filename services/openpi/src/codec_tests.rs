//! Unit tests of the msgpack-numpy codec: the real client's bytes, round trips, hostile frames.

use super::*;

/// `openpi_client.msgpack_numpy.packb` (openpi-client 0.1.2, msgpack 1.2.4, numpy 1.26.4) of
/// ```python
/// {"observation/image": np.arange(18, dtype=np.uint8).reshape(2, 3, 3),
///  "observation/state": np.array([0.5, -1.25], dtype=np.float32),
///  "gripper": np.float64(0.75), "count": np.int32(-3),
///  "prompt": "pick", "task": np.str_("go"), "nested": {"k": [1, 2.5, None, True]}}
/// ```
/// np.float64 and np.str_ subclass Python's float and str, so msgpack packs them natively;
/// np.int32 goes through `__npgeneric__`.
const PYTHON_FRAME: &str = "87b16f62736572766174696f6e2f696d61676584c40b5f5f6e6461727261795f5fc3c404\
64617461c412000102030405060708090a0b0c0d0e0f1011c4056474797065a37c7531c405736861706593020303b16f6273\
6572766174696f6e2f737461746584c40b5f5f6e6461727261795f5fc3c40464617461c4080000003f0000a0bfc405647479\
7065a33c6634c40573686170659102a767726970706572cb3fe8000000000000a5636f756e7483c40d5f5f6e7067656e6572\
69635f5fc3c40464617461fdc4056474797065a33c6934a670726f6d7074a47069636ba47461736ba2676fa66e6573746564\
81a16b9401cb4004000000000000c0c3";

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn limits() -> DecodeLimits {
    DecodeLimits::default()
}

#[test]
fn the_python_clients_frame_decodes_into_typed_arrays() {
    let v = decode(&hex(PYTHON_FRAME), &limits()).unwrap();
    let Some(Value::NdArray(img)) = v.get("observation/image") else {
        panic!("image not an array: {v:?}");
    };
    assert_eq!(img.dtype(), DType::U8);
    assert_eq!(img.shape(), &[2, 3, 3]);
    assert_eq!(img.data(), (0u8..18).collect::<Vec<_>>().as_slice());
    let Some(Value::NdArray(state)) = v.get("observation/state") else {
        panic!("state not an array");
    };
    assert_eq!(state.dtype(), DType::F32);
    assert_eq!(state.to_f64_vec("s").unwrap(), vec![0.5, -1.25]);
    assert_eq!(v.get("gripper"), Some(&Value::Float(0.75)));
    let Some(Value::NdArray(count)) = v.get("count") else {
        panic!("npgeneric not decoded");
    };
    assert_eq!(count.shape(), &[] as &[usize]);
    assert_eq!(count.to_f64_vec("c").unwrap(), vec![-3.0]);
    assert_eq!(v.get("prompt"), Some(&Value::Str("pick".into())));
    assert_eq!(v.get("task"), Some(&Value::Str("go".into())));
    assert_eq!(
        v.get("nested").and_then(|n| n.get("k")),
        Some(&Value::Array(vec![
            Value::Int(1),
            Value::Float(2.5),
            Value::Nil,
            Value::Bool(true)
        ]))
    );
}

#[test]
fn replies_use_the_byte_layout_the_python_client_reads() {
    // The same layout as the client's own packer: bin marker keys, str dtype, shape list.
    let a = NdArray::from_u8("x", vec![2, 3, 3], (0..18).collect()).unwrap();
    let bytes = encode(&Value::map([("observation/image", Value::NdArray(a))])).unwrap();
    let py = hex(PYTHON_FRAME);
    let image_entry = &py[1..1 + bytes.len() - 1];
    assert_eq!(&bytes[1..], image_entry);
    assert_eq!(bytes[0], 0x81);
}

#[test]
fn values_round_trip_through_encode_and_decode() {
    let arr =
        NdArray::from_f64("actions", vec![2, 3], &[1.0, -2.5, 3.25, 0.0, 1e-300, -7.0]).unwrap();
    let v = Value::Map(vec![
        (Value::Str("actions".into()), Value::NdArray(arr)),
        (Value::Str("i".into()), Value::Int(-40_000)),
        (Value::Str("big".into()), Value::UInt(u64::MAX)),
        (Value::Str("neg".into()), Value::Int(i64::MIN)),
        (Value::Str("f".into()), Value::Float(f64::MAX)),
        (Value::Str("b".into()), Value::Bin(vec![0, 255, 7])),
        (Value::Str("long".into()), Value::Str("é".repeat(40_000))),
        (
            Value::Str("list".into()),
            Value::Array((0..70_000).map(|i| Value::Int(i % 300 - 150)).collect()),
        ),
        (Value::Int(5), Value::Nil),
    ]);
    let limits = DecodeLimits {
        max_values: 200_000,
        ..DecodeLimits::default()
    };
    assert_eq!(decode(&encode(&v).unwrap(), &limits).unwrap(), v);
}

#[test]
fn every_scalar_width_decodes() {
    // fixint, uint8..64, int8..64, float32, negative fixint.
    let cases: &[(&[u8], Value)] = &[
        (&[0x05], Value::Int(5)),
        (&[0xcc, 0xff], Value::Int(255)),
        (&[0xcd, 0x01, 0x00], Value::Int(256)),
        (&[0xce, 0, 1, 0, 0], Value::Int(65_536)),
        (&[0xcf, 0x80, 0, 0, 0, 0, 0, 0, 0], Value::UInt(1 << 63)),
        (&[0xd0, 0x80], Value::Int(-128)),
        (&[0xd1, 0x80, 0x00], Value::Int(-32_768)),
        (&[0xd2, 0xff, 0xff, 0xff, 0xfe], Value::Int(-2)),
        (
            &[0xd3, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff],
            Value::Int(-1),
        ),
        (&[0xca, 0x3f, 0xc0, 0, 0], Value::Float(1.5)),
        (&[0xe0], Value::Int(-32)),
        (&[0xc4, 0x02, 9, 8], Value::Bin(vec![9, 8])),
        (&[0xd9, 0x01, b'a'], Value::Str("a".into())),
    ];
    for (bytes, want) in cases {
        assert_eq!(&decode(bytes, &limits()).unwrap(), want, "{bytes:02x?}");
    }
}

#[test]
fn truncated_frames_are_typed_errors_at_every_cut() {
    let full = hex(PYTHON_FRAME);
    for cut in 0..full.len() {
        match decode(&full[..cut], &limits()) {
            Err(OpenpiError::Truncated { .. }) => {}
            other => panic!("cut at {cut}: {other:?}"),
        }
    }
}

#[test]
fn declared_lengths_beyond_the_frame_are_refused_before_allocating() {
    // bin32, str32, array32 and map32 each declaring 4 GiB - 1 in a 5-byte frame.
    for marker in [0xc6u8, 0xdb, 0xdd, 0xdf] {
        let frame = [marker, 0xff, 0xff, 0xff, 0xff];
        let err = decode(&frame, &limits()).unwrap_err();
        assert!(
            matches!(err, OpenpiError::Truncated { remaining: 0, .. }),
            "{marker:#x}: {err:?}"
        );
    }
}

#[test]
fn the_value_budget_and_depth_limit_hold() {
    let small = DecodeLimits {
        max_values: 10,
        ..DecodeLimits::default()
    };
    let mut frame = vec![0xdc, 0x00, 0x14];
    frame.extend(std::iter::repeat_n(0x01, 20));
    assert!(matches!(
        decode(&frame, &small),
        Err(OpenpiError::TooManyValues { limit: 10 })
    ));
    let deep = vec![0x91; 100];
    assert!(matches!(
        decode(&deep, &limits()),
        Err(OpenpiError::TooDeep { limit: 32 })
    ));
    // Exactly at the depth limit still decodes.
    let mut ok = vec![0x91; 31];
    ok.push(0x90);
    assert!(decode(&ok, &limits()).is_ok());
}

#[test]
fn reserved_and_extension_markers_are_refused() {
    for frame in [&[0xc1u8][..], &[0xd4, 0x01, 0x00], &[0xc7, 0x00, 0x05]] {
        assert!(
            matches!(
                decode(frame, &limits()),
                Err(OpenpiError::UnsupportedMarker { .. })
            ),
            "{frame:02x?}"
        );
    }
}

#[test]
fn trailing_bytes_and_bad_utf8_are_refused() {
    assert!(matches!(
        decode(&[0xc0, 0xc0], &limits()),
        Err(OpenpiError::TrailingBytes {
            offset: 1,
            remaining: 1
        })
    ));
    assert!(matches!(
        decode(&[0xa2, 0xff, 0xfe], &limits()),
        Err(OpenpiError::InvalidText { .. })
    ));
}

/// A `__ndarray__` map with the given fields (bin keys, as the Python packer writes them).
fn ndarray_frame(fields: &[(&str, Value)]) -> Vec<u8> {
    let mut entries = vec![(Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true))];
    entries.extend(
        fields
            .iter()
            .map(|(k, v)| (Value::Bin(k.as_bytes().to_vec()), v.clone())),
    );
    encode(&Value::map([("img", Value::Map(entries))])).unwrap()
}

#[test]
fn inconsistent_ndarray_maps_name_the_key_and_field() {
    let good_shape = Value::Array(vec![Value::Int(2), Value::Int(2)]);
    let cases: Vec<(Vec<(&str, Value)>, &str)> = vec![
        (
            vec![("dtype", "|u1".into()), ("shape", good_shape.clone())],
            "data",
        ),
        (
            vec![
                ("data", Value::Bin(vec![0; 4])),
                ("shape", good_shape.clone()),
            ],
            "dtype",
        ),
        (
            vec![("data", Value::Bin(vec![0; 4])), ("dtype", "|u1".into())],
            "shape",
        ),
        (
            vec![
                ("data", Value::Str("abcd".into())),
                ("dtype", "|u1".into()),
                ("shape", good_shape.clone()),
            ],
            "data",
        ),
        (
            vec![
                ("data", Value::Bin(vec![0; 4])),
                ("dtype", "|u1".into()),
                ("shape", Value::Array(vec![Value::Int(-1), Value::Int(-4)])),
            ],
            "shape",
        ),
        (
            vec![
                ("data", Value::Bin(vec![0; 4])),
                ("dtype", Value::Int(3)),
                ("shape", good_shape.clone()),
            ],
            "dtype",
        ),
    ];
    for (fields, field) in cases {
        match decode(&ndarray_frame(&fields), &limits()) {
            Err(OpenpiError::NumpyField { what, field: f, .. }) => {
                assert_eq!(what, "img");
                assert_eq!(f, field);
            }
            other => panic!("{field}: {other:?}"),
        }
    }
}

#[test]
fn ndarray_bytes_must_match_dtype_and_shape() {
    let frame = ndarray_frame(&[
        ("data", Value::Bin(vec![0; 15])),
        ("dtype", "<f4".into()),
        ("shape", Value::Array(vec![Value::Int(2), Value::Int(2)])),
    ]);
    match decode(&frame, &limits()) {
        Err(OpenpiError::ArrayBytes {
            what,
            expected,
            actual,
            ..
        }) => assert_eq!((what.as_str(), expected, actual), ("img", 16, 15)),
        other => panic!("{other:?}"),
    }
    let overflow = ndarray_frame(&[
        ("data", Value::Bin(vec![])),
        ("dtype", "<f8".into()),
        (
            "shape",
            Value::Array(vec![Value::UInt(u64::MAX), Value::Int(4)]),
        ),
    ]);
    assert!(matches!(
        decode(&overflow, &limits()),
        Err(OpenpiError::ShapeOverflow { .. })
    ));
    let too_many_dims = ndarray_frame(&[
        ("data", Value::Bin(vec![0])),
        ("dtype", "|u1".into()),
        ("shape", Value::Array(vec![Value::Int(1); 17])),
    ]);
    assert!(matches!(
        decode(&too_many_dims, &limits()),
        Err(OpenpiError::NumpyField { field: "shape", .. })
    ));
}

#[test]
fn npgeneric_scalars_become_0d_arrays_with_range_checks() {
    let frame = |data: Value, dtype: &str| {
        encode(&Value::map([(
            "s",
            Value::Map(vec![
                (Value::Bin(b"__npgeneric__".to_vec()), Value::Bool(true)),
                (Value::Bin(b"data".to_vec()), data),
                (Value::Bin(b"dtype".to_vec()), dtype.into()),
            ]),
        )]))
        .unwrap()
    };
    let get = |bytes: Vec<u8>| match decode(&bytes, &limits()).unwrap().get("s") {
        Some(Value::NdArray(a)) => a.clone(),
        other => panic!("{other:?}"),
    };
    assert_eq!(
        get(frame(Value::Float(0.25), "<f4"))
            .to_f64_vec("s")
            .unwrap(),
        vec![0.25]
    );
    assert_eq!(
        get(frame(Value::Int(200), "|u1")).to_f64_vec("s").unwrap(),
        vec![200.0]
    );
    assert_eq!(get(frame(Value::Bool(true), "|b1")).data(), &[1]);
    assert_eq!(
        get(frame(Value::Str("hi".into()), "<U2"))
            .to_text("s")
            .unwrap(),
        "hi"
    );
    for (data, dtype) in [
        (Value::Int(300), "|u1"),
        (Value::Int(-1), "<u4"),
        (Value::Str("x".into()), "<f8"),
        (Value::Str("abc".into()), "<U2"),
    ] {
        assert!(
            matches!(
                decode(&frame(data.clone(), dtype), &limits()),
                Err(OpenpiError::NumpyField { field: "data", .. })
            ),
            "{data:?} as {dtype}"
        );
    }
}

#[test]
fn arbitrary_byte_strings_never_panic() {
    // A cheap deterministic fuzz: every mutation of the real frame either decodes or errors.
    let base = hex(PYTHON_FRAME);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let (mut ok, mut refused) = (0, 0);
    for _ in 0..20_000 {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let mut f = base.clone();
        let n = (state % 4 + 1) as usize;
        for j in 0..n {
            let pos = ((state >> (8 * j)) as usize) % f.len();
            f[pos] = (state >> (16 + j)) as u8;
        }
        match decode(&f, &limits()) {
            Ok(_) => ok += 1,
            Err(_) => refused += 1,
        }
    }
    // Mutations inside array data still decode; mutations of markers and lengths do not.
    assert!(ok > 0 && refused > 0, "ok {ok}, refused {refused}");
}
