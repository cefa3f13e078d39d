//! Parity of the mesh's three stage workers with the in-process model, over real Zenoh sessions.
//!
//! Vision, llm and flow workers run in-process on one listening session; a second session sends
//! each a real StageBatchRequest, chaining one stage's outputs into the next, exactly as the
//! router does. The final actions must equal `FoundryVla::generate` on the same inputs bitwise,
//! for an item alone and for the same item in a batch with two different neighbours.

mod common;

use common::*;
use vla_mesh_protocol::messages::tensor_names::*;
use vla_mesh_protocol::{BatchItem, Stage, WireTensor};
use vla_runtime::models::foundry_vla::{FoundryVla, SampleInputs};
use vla_runtime::noise::gaussian_noise;

/// One mesh request: the sample as a robot would send it, plus how its noise travels.
struct Case {
    sample: SampleInputs,
    /// `Some(seed)`: no noise tensor, the flow worker draws it; `None`: the noise tensor is sent.
    seed: Option<u64>,
    /// Whether to send `past_mask` (its absence means all past actions are valid).
    send_mask: bool,
}

fn item(index: u64) -> BatchItem {
    BatchItem::new(100 + index, format!("robot-{index}"))
}

/// Runs `cases` through the three workers as one batch per stage; returns each item's actions.
async fn through_mesh(
    client: &zenoh::Session,
    keys: &[String; 3],
    model: &str,
    model_ref: &FoundryVla,
    cases: &[Case],
    batch_id: u64,
) -> Vec<Vec<f32>> {
    let cfg = &model_ref.config;
    let vision_items = cases
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let s = &c.sample;
            let shape = vec![s.image_count, 3, s.image_height, s.image_width];
            let images = WireTensor::from_f32(IMAGES, shape, &s.pixel_values).unwrap();
            (item(i as u64), vec![images])
        })
        .collect();
    let frame = request(batch_id, model, Stage::Vision, vision_items);
    let (reply, tensors) = query(client, &keys[0], frame).await.reply();
    assert_eq!(reply.batch_id, batch_id);
    assert!(reply.items.iter().all(|i| i.error.is_none()), "{reply:?}");

    let llm_items = cases
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let ids = &c.sample.input_ids;
            let ids = WireTensor::from_i64(INPUT_IDS, vec![ids.len()], ids).unwrap();
            let tokens = item_tensor(&tensors, i, IMAGE_TOKENS);
            (item(i as u64), vec![ids, tokens])
        })
        .collect();
    let frame = request(batch_id, model, Stage::Llm, llm_items);
    let (reply, tensors) = query(client, &keys[1], frame).await.reply();
    assert!(reply.items.iter().all(|i| i.error.is_none()), "{reply:?}");

    let (past, a, p) = (cfg.past, cfg.action_dim, cfg.proprio_dim);
    let flow_items = cases
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let s = &c.sample;
            let mut tensors = vec![
                item_tensor(&tensors, i, CONDITIONING),
                WireTensor::from_f32(PROPRIO, vec![past + 1, p], &s.proprio).unwrap(),
                WireTensor::from_f32(PAST_ACTIONS, vec![past, a], &s.actions[..past * a]).unwrap(),
            ];
            if c.send_mask {
                let mask = &s.past_mask[..past];
                tensors.push(WireTensor::from_bool(PAST_MASK, vec![past], mask).unwrap());
            }
            let mut batch_item = item(i as u64);
            match c.seed {
                Some(seed) => batch_item.noise_seed = Some(seed),
                None => tensors
                    .push(WireTensor::from_f32(NOISE, vec![cfg.horizon(), a], &s.noise).unwrap()),
            }
            (batch_item, tensors)
        })
        .collect();
    let frame = request(batch_id, model, Stage::Flow, flow_items);
    let (reply, tensors) = query(client, &keys[2], frame).await.reply();
    assert_eq!(reply.items.len(), cases.len());
    for (i, result) in reply.items.iter().enumerate() {
        assert_eq!(result.request_id, 100 + i as u64);
        assert!(result.error.is_none(), "{result:?}");
    }
    (0..cases.len())
        .map(|i| {
            let actions = item_tensor(&tensors, i, ACTIONS);
            assert_eq!(actions.shape, vec![cfg.horizon(), a]);
            actions.to_f32().unwrap()
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn three_stage_workers_reproduce_the_in_process_model_bitwise() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let model = FoundryVla::load(&dir).expect("model loads");
    let samples =
        SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).expect("golden inputs");
    let golden = samples[0].clone();
    let cfg = model.config.clone();
    let (t, a) = (cfg.horizon(), cfg.action_dim);

    // Two more requests that differ from the golden one in every input the mesh carries.
    let mut other = golden.clone();
    for (i, v) in other.pixel_values.iter_mut().enumerate() {
        *v = (-0.8 * *v + 0.1 * ((i % 7) as f32 - 3.0) / 3.0).clamp(-1.0, 1.0);
    }
    other.proprio.reverse();
    other.past_mask = vec![false; t];
    other.noise = gaussian_noise(99, t * a);
    let seed = 4242;
    let mut seeded = golden.clone();
    seeded.pixel_values.rotate_left(1000);
    for v in &mut seeded.actions {
        *v *= 0.5;
    }
    seeded.noise = gaussian_noise(seed, t * a);

    let expected: Vec<Vec<f32>> = [&golden, &other, &seeded]
        .iter()
        .map(|s| {
            model
                .generate(std::slice::from_ref(s), 8, None)
                .expect("generate")
        })
        .collect();
    assert_ne!(expected[0], expected[1]);
    assert_ne!(expected[0], expected[2]);

    let (server, client) = session_pair().await;
    let fleet = "pipeline";
    let mut workers = Vec::new();
    for stage in [Stage::Vision, Stage::Llm, Stage::Flow] {
        let mut config = config(fleet, stage, &dir);
        config.max_batch = 4;
        workers.push(spawn_worker(&server, &client, config).await);
    }
    let keys = [
        stage_key(&workers[0]),
        stage_key(&workers[1]),
        stage_key(&workers[2]),
    ];
    let model_id = workers[0].token.model.clone();
    assert_eq!(model_id, "tiny_add_causal");

    let alone = through_mesh(
        &client,
        &keys,
        &model_id,
        &model,
        &[Case {
            sample: golden.clone(),
            seed: None,
            send_mask: true,
        }],
        1,
    )
    .await;
    assert_bitwise(&alone[0], &expected[0], "golden item alone");

    let cases = [
        Case {
            sample: golden,
            seed: None,
            send_mask: false,
        },
        Case {
            sample: other,
            seed: None,
            send_mask: true,
        },
        Case {
            sample: seeded,
            seed: Some(seed),
            send_mask: true,
        },
    ];
    let batched = through_mesh(&client, &keys, &model_id, &model, &cases, 2).await;
    for (i, (got, want)) in batched.iter().zip(&expected).enumerate() {
        assert_bitwise(got, want, &format!("item {i} in a batch of 3"));
    }

    for worker in workers {
        worker.stop().await.expect("clean stop");
    }
    within("close the client", client.close()).await.unwrap();
    within("close the server", server.close()).await.unwrap();
}
