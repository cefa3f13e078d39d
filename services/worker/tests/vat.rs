//! The vat stage worker over real Zenoh sessions, on shared/golden/vat_tiny.
//!
//! Parity: the golden batch (task ids 3 and 7) sent as one stage batch, and each sample alone,
//! comes back as exactly `VatModel::unnormalize(VatModel::forward(..))` rounded to f32 (bitwise),
//! and within the golden README's tolerance of the authors' own un-normalised actions. A task
//! given by instruction gives the same actions as its id. Bad items (camera count, image size,
//! task id out of range, unknown instruction, id and instruction disagreeing, no task at all)
//! each fail alone with `invalid_request` naming the problem, while their neighbours succeed.

mod common;

use common::*;
use vla_mesh_protocol::messages::tensor_names::{ACTIONS, IMAGES};
use vla_mesh_protocol::{BatchItem, ErrorCode, Stage, WireTensor};
use vla_runtime::models::vat::{TaskTable, VatInput, VatModel};
use vla_runtime::weights::WeightFile;

struct Golden {
    /// Per sample `[2 · 3 · 224 · 224]`.
    pixels: Vec<Vec<f32>>,
    task_ids: Vec<u32>,
    /// The authors' un-normalised actions, per sample `[4 · 7]`.
    unnormalized: Vec<Vec<f64>>,
}

fn golden(dir: &std::path::Path) -> Golden {
    let file = WeightFile::open(&dir.join("inputs.safetensors")).unwrap();
    let w = file.weights().unwrap();
    let (shape, pixels) = w.get_any("pixel_values").unwrap();
    let (_, ids) = w.get_i64("task_id").unwrap();
    let per = pixels.len() / shape[0];
    let bytes = std::fs::read(dir.join("intermediates.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let view = st.tensor("actions_unnormalized").unwrap();
    let unnorm: Vec<f64> = view
        .data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let per_actions = unnorm.len() / shape[0];
    Golden {
        pixels: pixels.chunks(per).map(<[f32]>::to_vec).collect(),
        task_ids: ids.iter().map(|&t| t as u32).collect(),
        unnormalized: unnorm.chunks(per_actions).map(<[f64]>::to_vec).collect(),
    }
}

/// What the in-process model answers for one sample, as the stage puts it on the wire.
fn in_process(model: &VatModel, pixels: &[f32], task_id: u32) -> Vec<f32> {
    let c = model.config();
    let input = VatInput {
        pixels,
        cameras: c.cameras,
        height: c.img_size,
        width: c.img_size,
        task_id,
    };
    let normalized = model.forward(&[input], None).unwrap();
    model
        .unnormalize(&normalized)
        .unwrap()
        .iter()
        .map(|&v| v as f32)
        .collect()
}

fn images(pixels: &[f32], shape: Vec<usize>) -> WireTensor {
    WireTensor::from_f32(IMAGES, shape, pixels).unwrap()
}

fn with_task(id: u64, task_id: Option<u32>, instruction: Option<&str>) -> BatchItem {
    let mut item = BatchItem::new(id, format!("robot-{id}"));
    item.task_id = task_id;
    item.instruction = instruction.map(str::to_owned);
    item
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn vat_worker_matches_the_in_process_model_alone_and_batched() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let g = golden(&dir);
    let model = VatModel::load(&dir).unwrap();
    let c = model.config().clone();
    let shape = vec![c.cameras, 3, c.img_size, c.img_size];
    let (server, client) = session_pair().await;
    let worker = spawn_worker(&server, &client, config("vat-parity", Stage::Vat, &dir)).await;
    let key = stage_key(&worker);
    let model_id = worker.token.model.clone();

    let batch: Vec<_> = (0..2)
        .map(|i| {
            (
                with_task(i as u64, Some(g.task_ids[i]), None),
                vec![images(&g.pixels[i], shape.clone())],
            )
        })
        .collect();
    let (reply, tensors) = query(&client, &key, request(1, &model_id, Stage::Vat, batch))
        .await
        .reply();
    assert!(reply.items.iter().all(|i| i.error.is_none()), "{reply:?}");
    for i in 0..2 {
        let got = item_tensor(&tensors, i, ACTIONS);
        assert_eq!(got.shape, [c.chunk, c.head_out]);
        let got = got.to_f32().unwrap();
        let want = in_process(&model, &g.pixels[i], g.task_ids[i]);
        assert_bitwise(&got, &want, &format!("sample {i} in a batch of 2"));
        for (k, (&x, &y)) in got.iter().zip(&g.unnormalized[i]).enumerate() {
            let tol = 5e-5 + 1e-5 * y.abs();
            assert!(
                (f64::from(x) - y).abs() <= tol,
                "sample {i} action {k}: {x} vs the authors' {y}"
            );
        }
    }

    // Alone, and by instruction instead of id: the same numbers.
    let table = TaskTable::for_suite("libero_spatial").unwrap();
    let instruction = table.instruction(g.task_ids[1]).unwrap();
    let alone = vec![(
        with_task(7, None, Some(instruction)),
        vec![images(&g.pixels[1], shape.clone())],
    )];
    let (reply, tensors) = query(&client, &key, request(2, &model_id, Stage::Vat, alone))
        .await
        .reply();
    assert!(reply.items[0].error.is_none(), "{reply:?}");
    let got = item_tensor(&tensors, 0, ACTIONS).to_f32().unwrap();
    assert_bitwise(
        &got,
        &in_process(&model, &g.pixels[1], g.task_ids[1]),
        "sample 1 alone, by instruction",
    );
    worker.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_vat_items_fail_alone_with_invalid_request() {
    let Some(dir) = golden_dir("vat_tiny") else {
        return;
    };
    let g = golden(&dir);
    let model = VatModel::load(&dir).unwrap();
    let c = model.config().clone();
    let (cams, side) = (c.cameras, c.img_size);
    let (server, client) = session_pair().await;
    let worker = spawn_worker(&server, &client, config("vat-bad", Stage::Vat, &dir)).await;
    let key = stage_key(&worker);
    let model_id = worker.token.model.clone();
    let good_pixels = &g.pixels[0];
    let good = || images(good_pixels, vec![cams, 3, side, side]);
    let one_camera = images(&good_pixels[..3 * side * side], vec![1, 3, side, side]);
    let small = images(&vec![0.1; cams * 3 * 112 * 112], vec![cams, 3, 112, 112]);
    let other = table_instruction("libero_goal", 0);

    let cases: Vec<(BatchItem, WireTensor, &str)> = vec![
        (
            with_task(1, Some(3), None),
            one_camera,
            "expected shape [2, 3, 224, 224]",
        ),
        (with_task(2, Some(3), None), small, "[2, 3, 112, 112]"),
        (
            with_task(3, Some(30), None),
            good(),
            "30 is out of range 0..30",
        ),
        (
            with_task(4, None, Some(&other)),
            good(),
            "unknown instruction",
        ),
        (
            with_task(5, Some(2), Some(&table_instruction("libero_spatial", 5))),
            good(),
            "names task 5, but the request's task_id is 2",
        ),
        (
            with_task(6, None, None),
            good(),
            "needs a task_id or an instruction",
        ),
    ];
    for (bad, tensor, needle) in cases {
        let items = vec![
            (with_task(100, Some(3), None), vec![good()]),
            (bad.clone(), vec![tensor]),
            (with_task(101, Some(7), None), vec![good()]),
        ];
        let (reply, tensors) = query(&client, &key, request(9, &model_id, Stage::Vat, items))
            .await
            .reply();
        let err = reply.items[1].error.as_ref().expect("the bad item failed");
        assert_eq!(err.code, ErrorCode::InvalidRequest, "{err}");
        assert!(
            err.message.contains(needle),
            "{:?} lacks {needle:?}",
            err.message
        );
        for (index, task) in [(0, 3), (2, 7)] {
            assert!(reply.items[index].error.is_none(), "{reply:?}");
            let got = item_tensor(&tensors, index, ACTIONS).to_f32().unwrap();
            assert_bitwise(
                &got,
                &in_process(&model, good_pixels, task),
                "a good neighbour",
            );
        }
    }
    worker.stop().await.unwrap();
}

fn table_instruction(suite: &str, id: u32) -> String {
    TaskTable::for_suite(suite)
        .unwrap()
        .instruction(id)
        .unwrap()
        .to_owned()
}
