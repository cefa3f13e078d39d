//! Hostile and mistaken requests: each gets one typed answer, per item where the request could be
//! read, and the worker keeps serving good batches afterwards.

mod common;

use common::*;
use vla_mesh_protocol::messages::tensor_names::{IMAGES, IMAGE_TOKENS};
use vla_mesh_protocol::{encode, BatchItem, ErrorCode, Stage, StageBatchRequest, WireTensor};
use vla_mesh_protocol::{messages::pack_item_tensors, WorkerInfo};
use vla_runtime::models::foundry_vla::{FoundryVla, ImageBatch, SampleInputs};

fn images(sample: &SampleInputs) -> WireTensor {
    let shape = vec![
        sample.image_count,
        3,
        sample.image_height,
        sample.image_width,
    ];
    WireTensor::from_f32(IMAGES, shape, &sample.pixel_values).unwrap()
}

fn assert_all_failed(answer: Answer, code: ErrorCode, needle: &str, items: usize) {
    let (reply, tensors) = answer.reply();
    assert_eq!(reply.items.len(), items);
    assert!(tensors.is_empty(), "a failed batch carries no tensors");
    for item in &reply.items {
        let err = item.error.as_ref().expect("every item failed");
        assert_eq!(err.code, code, "{err}");
        assert!(
            err.message.contains(needle),
            "{:?} lacks {needle:?}",
            err.message
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_bad_request_gets_a_typed_answer_and_the_worker_keeps_serving() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let model = FoundryVla::load(&dir).unwrap();
    let sample =
        SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).unwrap()[0].clone();
    let want_tokens = model
        .vision
        .forward(
            &[ImageBatch {
                pixels: &sample.pixel_values,
                count: sample.image_count,
                height: sample.image_height,
                width: sample.image_width,
            }],
            None,
        )
        .unwrap();

    let (server, client) = session_pair().await;
    let mut config = config("bad-input", Stage::Vision, &dir);
    config.max_batch = 2;
    let worker = spawn_worker(&server, &client, config).await;
    let key = stage_key(&worker);
    let model_id = worker.token.model.clone();
    let good = |id: u64| (BatchItem::new(id, "r"), vec![images(&sample)]);

    // Frames that cannot be read at all: reply_err with invalid_request.
    let refused = query(&client, &key, b"definitely not a frame".to_vec())
        .await
        .refused();
    assert_eq!(refused.code, ErrorCode::InvalidRequest);
    assert!(refused.message.contains("magic"), "{refused}");
    let refused = query(&client, &key, Vec::new()).await.refused();
    assert_eq!(refused.code, ErrorCode::InvalidRequest);

    let mut future_version = request(1, &model_id, Stage::Vision, vec![good(1)]);
    future_version[4..6].copy_from_slice(&2u16.to_le_bytes());
    let refused = query(&client, &key, future_version).await.refused();
    assert_eq!(refused.code, ErrorCode::InvalidRequest);
    assert!(refused.message.contains("version 2"), "{refused}");

    let info = WorkerInfo {
        worker_id: "x".into(),
        stage: Stage::Vision,
        model: model_id.clone(),
        capacity: 1,
        model_fingerprint: "f".into(),
        kernel: "k".into(),
    };
    let refused = query(&client, &key, encode(&info, &[]).unwrap())
        .await
        .refused();
    assert_eq!(refused.code, ErrorCode::InvalidRequest);
    assert!(refused.message.contains("wrong message kind"), "{refused}");

    // Readable requests the worker must not compute: every item carries the error.
    let answer = query(
        &client,
        &key,
        request(2, &model_id, Stage::Llm, vec![good(1)]),
    )
    .await;
    assert_all_failed(answer, ErrorCode::InvalidRequest, "stage llm", 1);
    let answer = query(
        &client,
        &key,
        request(3, "other-model", Stage::Vision, vec![good(1)]),
    )
    .await;
    assert_all_failed(answer, ErrorCode::UnknownModel, "other-model", 1);
    let oversize = request(4, &model_id, Stage::Vision, vec![good(1), good(2), good(3)]);
    assert_all_failed(
        query(&client, &key, oversize).await,
        ErrorCode::InvalidRequest,
        "max_batch of 2",
        3,
    );
    let late = StageBatchRequest {
        batch_id: 5,
        model: model_id.clone(),
        stage: Stage::Vision,
        items: vec![BatchItem::new(1, "r")],
        budget_ms: 0,
    };
    let frame = encode(&late, &pack_item_tensors(vec![vec![images(&sample)]])).unwrap();
    assert_all_failed(
        query(&client, &key, frame).await,
        ErrorCode::DeadlineExceeded,
        "budget of 0 ms",
        1,
    );
    let mut stray = images(&sample);
    stray.name = "7/images".into();
    let frame = encode(
        &StageBatchRequest {
            batch_id: 6,
            model: model_id.clone(),
            stage: Stage::Vision,
            items: vec![BatchItem::new(1, "r")],
            budget_ms: 60_000,
        },
        &[stray],
    )
    .unwrap();
    assert_all_failed(
        query(&client, &key, frame).await,
        ErrorCode::InvalidRequest,
        "7/images",
        1,
    );

    // Bad items fail alone; their neighbours succeed with the model's exact numbers.
    let mut nan = sample.pixel_values.clone();
    nan[123] = f32::NAN;
    let nan_images = WireTensor::from_f32(IMAGES, images(&sample).shape, &nan).unwrap();
    let mixed = request(
        7,
        &model_id,
        Stage::Vision,
        vec![(BatchItem::new(11, "r"), vec![nan_images]), good(12)],
    );
    let (reply, tensors) = query(&client, &key, mixed).await.reply();
    assert_eq!(reply.batch_id, 7);
    assert_eq!(reply.items[0].request_id, 11);
    let err = reply.items[0].error.as_ref().expect("the NaN item fails");
    assert_eq!(err.code, ErrorCode::InvalidRequest);
    assert!(
        err.message.contains("\"images\"") && err.message.contains("element 123"),
        "{err}"
    );
    assert!(item_tensors(&tensors, 0).is_empty());
    assert!(reply.items[1].error.is_none(), "{:?}", reply.items[1]);
    let tokens = item_tensor(&tensors, 1, IMAGE_TOKENS);
    assert_bitwise(
        &tokens.to_f32().unwrap(),
        &want_tokens,
        "good neighbour of a NaN item",
    );

    let small = WireTensor::from_f32(IMAGES, vec![2, 3, 4, 4], &[0.0; 96]).unwrap();
    let extra = WireTensor::from_f32("imagez", vec![1], &[0.0]).unwrap();
    let mixed = request(
        8,
        &model_id,
        Stage::Vision,
        vec![
            (BatchItem::new(21, "r"), vec![small]),
            (BatchItem::new(22, "r"), vec![images(&sample), extra]),
        ],
    );
    let (reply, _) = query(&client, &key, mixed).await.reply();
    let first = reply.items[0]
        .error
        .as_ref()
        .expect("wrong image count fails");
    assert!(
        first.message.contains("expected shape [8, 3, H, W]"),
        "{first}"
    );
    let second = reply.items[1]
        .error
        .as_ref()
        .expect("an unexpected tensor fails");
    assert!(
        second.message.contains("unexpected tensor \"imagez\""),
        "{second}"
    );
    let missing = request(
        9,
        &model_id,
        Stage::Vision,
        vec![(BatchItem::new(31, "r"), vec![])],
    );
    let (reply, _) = query(&client, &key, missing).await.reply();
    let err = reply.items[0]
        .error
        .as_ref()
        .expect("a missing tensor fails");
    assert_eq!(err.message, "item 0: tensor \"images\": missing");

    // Still serving.
    let (reply, tensors) = query(
        &client,
        &key,
        request(10, &model_id, Stage::Vision, vec![good(41)]),
    )
    .await
    .reply();
    assert!(reply.items[0].error.is_none());
    assert_eq!(reply.worker_id, worker.token.worker_id);
    assert_bitwise(
        &item_tensor(&tensors, 0, IMAGE_TOKENS).to_f32().unwrap(),
        &want_tokens,
        "good batch after the bad ones",
    );

    worker.stop().await.expect("clean stop");
    within("close the client", client.close()).await.unwrap();
    within("close the server", server.close()).await.unwrap();
}
