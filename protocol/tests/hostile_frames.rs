//! Frame-level tests of the wire contract, part two: hostile frames. Each limit is probed with a
//! frame that declares far more than it holds, and must fail with the right typed error and
//! without an allocation of the declared size; mismatched tensor entries, wrong kinds, malformed
//! and deeply nested headers get their own typed errors.

mod common;

use common::*;
use vla_mesh_protocol::*;

// ---------------------------------------------------------------------------------------------
// Limits.

#[test]
fn oversize_frames_and_headers_are_rejected_before_parsing() {
    let (body, tensors) = foundry_request();
    let frame = encode(&body, &tensors).unwrap();
    let limits = Limits {
        max_frame_bytes: frame.len() - 1,
        ..Limits::default()
    };
    assert_eq!(
        decode::<InferRequest>(&frame, &limits).map(|_| ()),
        Err(ProtocolError::FrameTooLarge {
            size: frame.len(),
            limit: frame.len() - 1
        })
    );
    // A header length field of 4 GiB on a tiny frame: refused on the field alone.
    let mut huge = frame.clone();
    huge[6..10].copy_from_slice(&u32::MAX.to_le_bytes());
    let (result, largest) = largest_alloc_during(|| decode_request(&huge).map(|_| ()));
    assert_eq!(
        result,
        Err(ProtocolError::HeaderTooLarge {
            size: u32::MAX as usize,
            limit: 1 << 20
        })
    );
    assert!(largest < 4096, "allocated {largest} bytes");
    let header_len = u32::from_le_bytes([frame[6], frame[7], frame[8], frame[9]]) as usize;
    let limits = Limits {
        max_header_bytes: header_len - 1,
        ..Limits::default()
    };
    assert!(matches!(
        decode::<InferRequest>(&frame, &limits),
        Err(ProtocolError::HeaderTooLarge { .. })
    ));
}

#[test]
fn a_declared_two_to_the_forty_element_tensor_fails_fast() {
    let shape = [1u64 << 20, 1 << 20];
    let frame = request_frame(
        &[Entry {
            name: "images",
            dtype: "f32",
            shape: &shape,
            offset: 0,
            nbytes: 1 << 42,
        }],
        &[],
    );
    let (result, largest) = largest_alloc_during(|| decode_request(&frame).map(|_| ()));
    assert_eq!(
        result,
        Err(ProtocolError::TooManyElements {
            name: "images".into(),
            shape: shape.to_vec(),
            elements: 1 << 40,
            limit: 1 << 26
        })
    );
    assert!(largest < 64 * 1024, "allocated {largest} bytes");
    // With the element limit lifted, the byte range still has to be in the payload.
    let limits = Limits {
        max_tensor_elements: u64::MAX,
        ..Limits::default()
    };
    let (result, largest) =
        largest_alloc_during(|| decode::<InferRequest>(&frame, &limits).map(|_| ()));
    assert!(
        matches!(result, Err(ProtocolError::TensorOutOfRange { .. })),
        "{result:?}"
    );
    assert!(largest < 64 * 1024, "allocated {largest} bytes");
    // Shapes whose byte count overflows 64 bits are refused as such.
    let frame = request_frame(
        &[Entry {
            name: "x",
            dtype: "i64",
            shape: &[1 << 62, 4],
            offset: 0,
            nbytes: 0,
        }],
        &[],
    );
    let err = decode::<InferRequest>(&frame, &limits)
        .map(|_| ())
        .unwrap_err();
    assert!(
        matches!(err, ProtocolError::ShapeOverflow { .. }),
        "{err:?}"
    );
}

#[test]
fn declared_tensor_counts_and_ranks_over_the_limits_fail_before_collecting() {
    // An array32 header claiming 2^32 - 1 tensor entries, with none present.
    let mut mp = Mp::default();
    mp.map(3).str("kind").str("infer_request").str("body");
    write_request_body(&mut mp);
    mp.str("tensors").0.push(0xdd);
    mp.0.extend_from_slice(&u32::MAX.to_be_bytes());
    let frame = frame_of(&mp.0, &[]);
    let (result, largest) = largest_alloc_during(|| decode_request(&frame).map(|_| ()));
    assert_eq!(
        result,
        Err(ProtocolError::TooManyTensors {
            count: u32::MAX as usize,
            limit: 256
        })
    );
    assert!(largest < 64 * 1024, "allocated {largest} bytes");

    // 257 real (empty) tensors: over the default 256.
    let names: Vec<String> = (0..257).map(|i| format!("t{i}")).collect();
    let entries: Vec<Entry<'_>> = names
        .iter()
        .map(|n| Entry {
            name: n,
            dtype: "u8",
            shape: &[0],
            offset: 0,
            nbytes: 0,
        })
        .collect();
    let frame = request_frame(&entries, &[]);
    assert_eq!(
        err_of(&frame),
        ProtocolError::TooManyTensors {
            count: 257,
            limit: 256
        }
    );
    assert!(decode_request(&request_frame(&entries[..256], &[])).is_ok());

    // A shape array claiming 2^31 dimensions.
    let mut mp = Mp::default();
    mp.map(3).str("kind").str("infer_request").str("body");
    write_request_body(&mut mp);
    mp.str("tensors")
        .arr(1)
        .map(5)
        .str("name")
        .str("x")
        .str("dtype")
        .str("f32");
    mp.str("shape").0.push(0xdd);
    mp.0.extend_from_slice(&(1u32 << 31).to_be_bytes());
    let frame = frame_of(&mp.0, &[]);
    let (result, largest) = largest_alloc_during(|| decode_request(&frame).map(|_| ()));
    assert_eq!(
        result,
        Err(ProtocolError::RankTooLarge {
            name: "x".into(),
            rank: 1 << 31,
            limit: 8
        })
    );
    assert!(largest < 64 * 1024, "allocated {largest} bytes");
    let shape = [1u64; 9];
    let frame = request_frame(
        &[Entry {
            name: "x",
            dtype: "f32",
            shape: &shape,
            offset: 0,
            nbytes: 4,
        }],
        &[0; 4],
    );
    assert_eq!(
        err_of(&frame),
        ProtocolError::RankTooLarge {
            name: "x".into(),
            rank: 9,
            limit: 8
        }
    );
}

#[test]
fn tensor_entries_that_disagree_with_shape_or_payload_are_rejected() {
    let payload = [0u8; 32];
    let one = |e: Entry<'_>, payload: &[u8]| err_of(&request_frame(&[e], payload));
    assert_eq!(
        one(
            Entry {
                name: "p",
                dtype: "f32",
                shape: &[2, 3],
                offset: 0,
                nbytes: 20
            },
            &payload[..20]
        ),
        ProtocolError::TensorByteLength {
            name: "p".into(),
            expected: 24,
            actual: 20
        }
    );
    assert_eq!(
        one(
            Entry {
                name: "p",
                dtype: "f32",
                shape: &[4],
                offset: 24,
                nbytes: 16
            },
            &payload
        ),
        ProtocolError::TensorOutOfRange {
            name: "p".into(),
            offset: 24,
            nbytes: 16,
            payload: 32
        }
    );
    assert_eq!(
        one(
            Entry {
                name: "p",
                dtype: "f32",
                shape: &[1],
                offset: u64::MAX,
                nbytes: 4
            },
            &payload
        ),
        ProtocolError::TensorOutOfRange {
            name: "p".into(),
            offset: u64::MAX,
            nbytes: 4,
            payload: 32
        }
    );
    assert_eq!(
        one(
            Entry {
                name: "p",
                dtype: "f64",
                shape: &[1],
                offset: 0,
                nbytes: 8
            },
            &payload[..8]
        ),
        ProtocolError::UnknownDType {
            name: "p".into(),
            dtype: "f64".into()
        }
    );
    assert_eq!(
        one(
            Entry {
                name: "p",
                dtype: "f32",
                shape: &[4],
                offset: 0,
                nbytes: 16
            },
            &payload[..20]
        ),
        ProtocolError::TrailingPayload { trailing: 4 }
    );
    let overlap = request_frame(
        &[
            Entry {
                name: "a",
                dtype: "f32",
                shape: &[4],
                offset: 0,
                nbytes: 16,
            },
            Entry {
                name: "b",
                dtype: "f32",
                shape: &[4],
                offset: 12,
                nbytes: 16,
            },
        ],
        &payload[..28],
    );
    assert_eq!(
        err_of(&overlap),
        ProtocolError::TensorOverlap {
            name: "b".into(),
            offset: 12,
            previous_end: 16
        }
    );
    let duplicate = request_frame(
        &[
            Entry {
                name: "a",
                dtype: "u8",
                shape: &[4],
                offset: 0,
                nbytes: 4,
            },
            Entry {
                name: "a",
                dtype: "u8",
                shape: &[4],
                offset: 4,
                nbytes: 4,
            },
        ],
        &payload[..8],
    );
    assert_eq!(
        err_of(&duplicate),
        ProtocolError::DuplicateTensor { name: "a".into() }
    );
}

#[test]
fn wrong_and_unknown_kinds_are_rejected() {
    let reply = InferReply::err(1, "m", ErrorBody::new(ErrorCode::Overloaded, "full"));
    let frame = encode(&reply, &[]).unwrap();
    assert_eq!(
        err_of(&frame),
        ProtocolError::WrongKind {
            expected: MessageKind::InferRequest,
            got: MessageKind::InferReply
        }
    );
    let mut mp = Mp::default();
    mp.map(3).str("kind").str("infer_requests").str("body");
    write_request_body(&mut mp);
    mp.str("tensors").arr(0);
    let frame = frame_of(&mp.0, &[]);
    assert_eq!(
        err_of(&frame),
        ProtocolError::UnknownKind("infer_requests".into())
    );
    assert_eq!(
        peek_kind(&frame),
        Err(ProtocolError::UnknownKind("infer_requests".into()))
    );
}

#[test]
fn malformed_headers_are_rejected_with_a_typed_error() {
    // Missing body.
    let mut mp = Mp::default();
    mp.map(2)
        .str("kind")
        .str("infer_request")
        .str("tensors")
        .arr(0);
    assert!(
        matches!(err_of(&frame_of(&mp.0, &[])), ProtocolError::MalformedHeader(m) if m.contains("body"))
    );
    // Body of the wrong shape: request_id is a string.
    let mut mp = Mp::default();
    mp.map(3)
        .str("kind")
        .str("infer_request")
        .str("body")
        .map(4);
    mp.str("model")
        .str("m")
        .str("robot_id")
        .str("r")
        .str("request_id")
        .str("x");
    mp.str("timeout_ms").uint(1).str("tensors").arr(0);
    assert!(matches!(
        err_of(&frame_of(&mp.0, &[])),
        ProtocolError::MalformedHeader(_)
    ));
    // Not a map at all.
    assert!(matches!(
        err_of(&frame_of(&[0x93, 1, 2, 3], &[])),
        ProtocolError::MalformedHeader(_)
    ));
    // Empty header.
    assert!(matches!(
        err_of(&frame_of(&[], &[])),
        ProtocolError::MalformedHeader(_)
    ));
    // Trailing bytes inside the declared header.
    let good = encode(&foundry_request().0, &[]).unwrap();
    let mut header = good[PREFIX_LEN..].to_vec();
    header.push(0xc0);
    assert_eq!(
        err_of(&frame_of(&header, &[])),
        ProtocolError::TrailingHeaderBytes { trailing: 1 }
    );
}

#[test]
fn deeply_nested_headers_fail_without_exhausting_the_stack() {
    // 500k nested single-element arrays in an unknown field, run on a small stack.
    let mut mp = Mp::default();
    mp.map(4).str("kind").str("infer_request").str("junk");
    mp.0.extend(std::iter::repeat_n(0x91u8, 500_000));
    mp.nil();
    mp.str("body");
    write_request_body(&mut mp);
    mp.str("tensors").arr(0);
    let frame = frame_of(&mp.0, &[]);
    let result = std::thread::Builder::new()
        .stack_size(256 * 1024)
        .spawn(move || decode_request(&frame).map(|_| ()))
        .unwrap()
        .join()
        .unwrap();
    assert!(
        matches!(&result, Err(ProtocolError::MalformedHeader(m)) if m.contains("depth")),
        "{result:?}"
    );
}
