//! Frame-level tests of the wire contract, part one: round trips of every message with tensors,
//! frames built by hand from the README's description, truncation at every prefix, magic and
//! version checks, and a seeded mutation fuzz that must never panic. Hostile frames that probe
//! each limit are in `hostile_frames.rs`.

mod common;

use common::*;
use vla_mesh_protocol::messages::{pack_item_tensors, split_item_tensors, tensor_names};
use vla_mesh_protocol::*;

#[test]
fn infer_request_round_trips_with_f32_bf16_i64_and_bool_tensors() {
    let (body, tensors) = foundry_request();
    let frame = encode(&body, &tensors).unwrap();
    assert_eq!(peek_kind(&frame).unwrap(), MessageKind::InferRequest);
    let (back, back_tensors) = decode::<InferRequest>(&frame, &Limits::default()).unwrap();
    assert_eq!(back, body);
    assert_eq!(back_tensors, tensors);

    let images = tensor::find(&back_tensors, "images").unwrap();
    assert_eq!(images.dtype, DType::Bf16);
    for (got, want) in images.to_f32().unwrap().iter().zip(ramp(96, 1.0)) {
        // bf16 keeps 8 significant bits: rounding moves a value by at most half an ulp, 2^-8 of
        // its binade's start, so at most 2^-8 relative.
        assert!(
            (got - want).abs() <= want.abs() * 2f32.powi(-8),
            "{got} vs {want}"
        );
    }
    let ids = tensor::find(&back_tensors, "input_ids").unwrap();
    assert_eq!(ids.to_i64().unwrap(), [1, 49190, 49190, 7, -1]);
    let proprio = tensor::find(&back_tensors, "proprio").unwrap();
    assert_eq!(proprio.shape, [3, 18]);
    assert_eq!(proprio.to_f32().unwrap(), ramp(54, 2.0));
}

#[test]
fn infer_reply_round_trips_on_success_and_on_error() {
    let timings = StageTimings {
        stages: vec![
            StageTiming {
                stage: "vision".into(),
                queue_ms: 0.5,
                compute_ms: 4.0,
                batch_size: 3,
            },
            StageTiming {
                stage: "llm".into(),
                queue_ms: 1.25,
                compute_ms: 30.0,
                batch_size: 3,
            },
        ],
        total_ms: 41.0,
    };
    let ok = InferReply::ok(7, "m", timings);
    let actions =
        WireTensor::from_f32(tensor_names::ACTIONS, vec![11, 20], &ramp(220, 1.5)).unwrap();
    let frame = encode(&ok, std::slice::from_ref(&actions)).unwrap();
    let (back, tensors) = decode::<InferReply>(&frame, &Limits::default()).unwrap();
    assert_eq!(back, ok);
    assert_eq!(tensors, [actions]);

    for code in ErrorCode::ALL {
        let err = InferReply::err(8, "m", ErrorBody::new(code, format!("because {code}")));
        let frame = encode(&err, &[]).unwrap();
        let (back, tensors) = decode::<InferReply>(&frame, &Limits::default()).unwrap();
        assert_eq!(back, err);
        assert!(tensors.is_empty());
    }
}

#[test]
fn stage_batch_request_and_reply_round_trip_with_per_item_tensors() {
    let mut item0 = BatchItem::new(10, "robot-a");
    item0.noise_seed = Some(3);
    let mut item2 = BatchItem::new(12, "robot-c");
    item2.task_id = Some(4);
    item2.instruction = Some("open the drawer".into());
    let request = StageBatchRequest {
        batch_id: 99,
        model: "m".into(),
        stage: Stage::Llm,
        items: vec![item0, BatchItem::new(11, "robot-b"), item2],
        budget_ms: 120,
    };
    let per_item = vec![
        vec![WireTensor::from_i64("input_ids", vec![3], &[1, 2, 3]).unwrap()],
        vec![WireTensor::from_i64("input_ids", vec![1], &[4]).unwrap()],
        vec![
            WireTensor::from_i64("input_ids", vec![2], &[5, 6]).unwrap(),
            WireTensor::from_f32("image_embeds", vec![1, 4], &[0.5, 1.0, 1.5, 2.0]).unwrap(),
        ],
    ];
    let frame = encode(&request, &pack_item_tensors(per_item.clone())).unwrap();
    let (back, tensors) = decode::<StageBatchRequest>(&frame, &Limits::default()).unwrap();
    assert_eq!(back, request);
    assert_eq!(
        split_item_tensors(tensors, back.items.len()).unwrap(),
        per_item
    );

    let reply = StageBatchReply {
        batch_id: 99,
        worker_id: "llm-0".into(),
        compute_ms: 12.5,
        items: vec![
            ItemResult {
                request_id: 10,
                error: None,
            },
            ItemResult {
                request_id: 11,
                error: Some(ErrorBody::new(
                    ErrorCode::InvalidRequest,
                    "input_ids has 1 token, fewer than the 64 image placeholders",
                )),
            },
            ItemResult {
                request_id: 12,
                error: None,
            },
        ],
    };
    let outputs = vec![
        vec![WireTensor::from_f32("cond", vec![1, 2], &[1.0, 2.0]).unwrap()],
        vec![],
        vec![WireTensor::from_f32("cond", vec![1, 2], &[3.0, 4.0]).unwrap()],
    ];
    let frame = encode(&reply, &pack_item_tensors(outputs.clone())).unwrap();
    let (back, tensors) = decode::<StageBatchReply>(&frame, &Limits::default()).unwrap();
    assert_eq!(back, reply);
    assert_eq!(split_item_tensors(tensors, 3).unwrap(), outputs);
}

#[test]
fn worker_info_round_trips() {
    let info = WorkerInfo {
        worker_id: "vision-1".into(),
        stage: Stage::Vision,
        model: "m".into(),
        capacity: 8,
        model_fingerprint: "sha256:0123".into(),
        kernel: "avx512_bf16".into(),
    };
    let frame = encode(&info, &[]).unwrap();
    assert_eq!(peek_kind(&frame).unwrap(), MessageKind::WorkerInfo);
    assert_eq!(
        decode::<WorkerInfo>(&frame, &Limits::default()).unwrap(),
        (info, vec![])
    );
}

#[test]
fn a_frame_built_by_hand_from_the_readme_decodes() {
    let mut payload = Vec::new();
    for v in [1.0f32, -0.5, 2.0, 0.25] {
        payload.extend_from_slice(&v.to_le_bytes());
    }
    // Padding between tensors is allowed; the next tensor starts at offset 24.
    payload.extend_from_slice(&[0; 8]);
    for v in [7i64, 8] {
        payload.extend_from_slice(&v.to_le_bytes());
    }
    let frame = request_frame(
        &[
            Entry {
                name: "proprio",
                dtype: "f32",
                shape: &[2, 2],
                offset: 0,
                nbytes: 16,
            },
            Entry {
                name: "input_ids",
                dtype: "i64",
                shape: &[2],
                offset: 24,
                nbytes: 16,
            },
        ],
        &payload,
    );
    let (body, tensors) = decode_request(&frame).unwrap();
    assert_eq!(body.request_id, 5);
    assert_eq!(body.timeout_ms, 200);
    assert_eq!(body.task_id, Some(3));
    assert_eq!(body.noise_seed, None);
    assert_eq!(tensors[0].to_f32().unwrap(), [1.0, -0.5, 2.0, 0.25]);
    assert_eq!(tensors[1].to_i64().unwrap(), [7, 8]);
}

#[test]
fn a_python_style_reply_with_f64_timings_and_unknown_fields_decodes() {
    // Python packs floats as float64 and may add fields a newer minor revision knows about.
    let mut mp = Mp::default();
    mp.map(4)
        .str("kind")
        .str("infer_reply")
        .str("extra")
        .arr(2)
        .uint(1)
        .str("x");
    mp.str("body")
        .map(3)
        .str("request_id")
        .uint(1)
        .str("model")
        .str("m");
    mp.str("result")
        .map(2)
        .str("status")
        .str("ok")
        .str("timings")
        .map(2);
    mp.str("stages").arr(1).map(3);
    mp.str("stage")
        .str("vat")
        .str("queue_ms")
        .f64(1.5)
        .str("compute_ms")
        .f64(9.0);
    mp.str("total_ms").f64(12.0);
    mp.str("tensors").arr(0);
    let frame = frame_of(&mp.0, &[]);
    let (reply, _) = decode::<InferReply>(&frame, &Limits::default()).unwrap();
    let InferOutcome::Ok { timings } = reply.result else {
        panic!("expected ok, got {:?}", reply.result);
    };
    assert_eq!(timings.total_ms, 12.0);
    assert_eq!(timings.stages[0].compute_ms, 9.0);
    assert_eq!(timings.stages[0].batch_size, 0);
}

// ---------------------------------------------------------------------------------------------
// Rejections.

#[test]
fn every_truncated_prefix_of_a_valid_frame_is_rejected_by_region() {
    let (body, tensors) = foundry_request();
    let frame = encode(&body, &tensors).unwrap();
    let header_len = u32::from_le_bytes([frame[6], frame[7], frame[8], frame[9]]) as usize;
    let header_end = PREFIX_LEN + header_len;
    for len in 0..frame.len() {
        let err = err_of(&frame[..len]);
        if len < PREFIX_LEN {
            assert_eq!(
                err,
                ProtocolError::Truncated {
                    needed: PREFIX_LEN,
                    available: len
                }
            );
        } else if len < header_end {
            assert_eq!(
                err,
                ProtocolError::HeaderBeyondFrame {
                    declared: header_len,
                    available: len - PREFIX_LEN
                }
            );
        } else {
            assert!(
                matches!(err, ProtocolError::TensorOutOfRange { .. }),
                "prefix {len}: {err:?}"
            );
        }
    }
    assert!(decode_request(&frame).is_ok());
}

#[test]
fn bad_magic_and_other_versions_are_rejected() {
    let frame = encode(&foundry_request().0, &[]).unwrap();
    let mut bad = frame.clone();
    bad[0] = b'X';
    assert_eq!(err_of(&bad), ProtocolError::BadMagic { found: *b"XLAM" });
    let mut other = frame.clone();
    other[4..6].copy_from_slice(&2u16.to_le_bytes());
    let err = err_of(&other);
    assert_eq!(
        err,
        ProtocolError::UnsupportedVersion {
            got: 2,
            supported: WIRE_VERSION
        }
    );
    let text = err.to_string();
    assert!(text.contains('2') && text.contains('1'), "{text}");
    assert_eq!(peek_kind(&other), Err(err));
}

#[test]
fn header_length_beyond_the_frame_is_rejected() {
    let mut frame = encode(&foundry_request().0, &[]).unwrap();
    let available = frame.len() - PREFIX_LEN;
    frame[6..10].copy_from_slice(&(available as u32 + 1).to_le_bytes());
    assert_eq!(
        err_of(&frame),
        ProtocolError::HeaderBeyondFrame {
            declared: available + 1,
            available
        }
    );
}

// ---------------------------------------------------------------------------------------------
// Mutation fuzz.

struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn decode_any(frame: &[u8], limits: &Limits) -> bool {
    let results = [
        decode::<InferRequest>(frame, limits).is_ok(),
        decode::<InferReply>(frame, limits).is_ok(),
        decode::<StageBatchRequest>(frame, limits).is_ok(),
        decode::<StageBatchReply>(frame, limits).is_ok(),
        decode::<WorkerInfo>(frame, limits).is_ok(),
    ];
    let _ = peek_kind(frame);
    // A frame can hold one kind only, so at most one decoder may accept it.
    let accepted = results.iter().filter(|&&ok| ok).count();
    assert!(accepted <= 1, "{accepted} decoders accepted one frame");
    accepted == 1
}

#[test]
fn mutated_frames_never_panic() {
    let (body, tensors) = foundry_request();
    let reply = InferReply::ok(1, "m", StageTimings::default());
    let batch = StageBatchReply {
        batch_id: 1,
        worker_id: "w".into(),
        compute_ms: 1.0,
        items: vec![ItemResult {
            request_id: 1,
            error: Some(ErrorBody::new(ErrorCode::Internal, "x")),
        }],
    };
    let seeds = [
        encode(&body, &tensors).unwrap(),
        encode(&reply, &tensors[..1]).unwrap(),
        encode(&batch, &pack_item_tensors(vec![tensors[1..3].to_vec()])).unwrap(),
    ];
    let limits = Limits {
        max_tensor_elements: 1 << 20,
        ..Limits::default()
    };
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    let (mut accepted, mut rejected) = (0usize, 0usize);
    for round in 0..20_000 {
        let mut frame = seeds[round % seeds.len()].clone();
        let header_end =
            PREFIX_LEN + u32::from_le_bytes([frame[6], frame[7], frame[8], frame[9]]) as usize;
        let edits = 1 + rng.below(4);
        for _ in 0..edits {
            if frame.is_empty() {
                break;
            }
            // Half the edits land in the prefix or header, where the decoder's logic is; the
            // payload is most of the frame but only raw bytes.
            let len = frame.len();
            let at = if rng.below(2) == 0 {
                rng.below(header_end.min(len))
            } else {
                rng.below(len)
            };
            match rng.below(5) {
                0 => frame[at] ^= 1 << rng.below(8),
                1 => frame[at] = rng.next() as u8,
                2 => frame.truncate(at),
                3 => frame.insert(at, rng.next() as u8),
                _ => {
                    // Overwrite four bytes with an extreme length-like value.
                    if at + 4 <= len {
                        let v = [u32::MAX, 1 << 31, 0x7fff, 0][rng.below(4)];
                        frame[at..at + 4].copy_from_slice(&v.to_be_bytes());
                    }
                }
            }
        }
        if decode_any(&frame, &limits) {
            accepted += 1;
        } else {
            rejected += 1;
        }
    }
    eprintln!("mutation fuzz: {accepted} accepted, {rejected} rejected");
    // Both outcomes must occur, or the mutations are not exercising the decoder.
    assert!(
        accepted > 0 && rejected > 0,
        "accepted {accepted}, rejected {rejected}"
    );
}
