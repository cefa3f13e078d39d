//! Backpressure and shutdown: with one batch computing and a queue of one, a burst of batches is
//! answered `overloaded` at once instead of waiting, every query still gets exactly one answer,
//! and the worker serves normally afterwards; the default queue holds as many one-item batches
//! as one router may send; on shutdown a computing batch is finished and a
//! queued one is answered `unavailable`, and none is left without an answer.

mod common;

use std::time::{Duration, Instant};

use common::*;
use vla_mesh_protocol::messages::tensor_names::{CONDITIONING, PAST_ACTIONS, PROPRIO};
use vla_mesh_protocol::{BatchItem, ErrorCode, Stage, WireTensor};
use vla_runtime::models::foundry_vla::FoundryVlaConfig;

fn flow_item(cfg: &FoundryVlaConfig, id: u64) -> (BatchItem, Vec<WireTensor>) {
    let wave = |n: usize, phase: f32| -> Vec<f32> {
        (0..n)
            .map(|i| (i as f32 * 0.37 + phase).sin() * 0.5)
            .collect()
    };
    let (past, a, p) = (cfg.past, cfg.action_dim, cfg.proprio_dim);
    let mut item = BatchItem::new(id, "r");
    item.noise_seed = Some(id);
    let tensors = vec![
        WireTensor::from_f32(
            CONDITIONING,
            vec![cfg.cond_dim()],
            &wave(cfg.cond_dim(), 0.1),
        )
        .unwrap(),
        WireTensor::from_f32(PROPRIO, vec![past + 1, p], &wave((past + 1) * p, 0.2)).unwrap(),
        WireTensor::from_f32(PAST_ACTIONS, vec![past, a], &wave(past * a, 0.3)).unwrap(),
    ];
    (item, tensors)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_full_queue_answers_overloaded_at_once() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let cfg = FoundryVlaConfig::from_dir(&dir).unwrap();
    let (server, client) = session_pair().await;
    let mut config = config("overload", Stage::Flow, &dir);
    config.capacity = 1;
    config.queue_depth = 1;
    config.max_batch = 8;
    // Many sampler steps make one batch slow enough that a burst overtakes it.
    config.flow_steps = 250;
    let worker = spawn_worker(&server, &client, config).await;
    let key = stage_key(&worker);
    let model = worker.token.model.clone();
    let frame = |batch: u64| {
        let items = (0..8).map(|i| flow_item(&cfg, batch * 10 + i)).collect();
        request(batch, &model, Stage::Flow, items)
    };

    let started = Instant::now();
    let solo = query(&client, &key, frame(1)).await.reply().0;
    let solo_time = started.elapsed();
    assert!(solo.items.iter().all(|i| i.error.is_none()), "{solo:?}");

    let burst = 12u64;
    let mut tasks = tokio::task::JoinSet::new();
    for batch in 0..burst {
        let (client, key, frame) = (client.clone(), key.clone(), frame(100 + batch));
        tasks.spawn(async move {
            let sent = Instant::now();
            let answer = query(&client, &key, frame).await;
            (answer, sent.elapsed())
        });
    }
    let (mut ok, mut overloaded) = (Vec::new(), Vec::new());
    while let Some(joined) = within("a burst reply", tasks.join_next()).await {
        match joined.expect("query task") {
            (Answer::Reply(reply, _), took) => {
                assert!(reply.items.iter().all(|i| i.error.is_none()), "{reply:?}");
                ok.push(took);
            }
            (Answer::Refused(err), took) => {
                assert_eq!(err.code, ErrorCode::Overloaded, "{err}");
                assert!(err.message.contains("queue of 1 is full"), "{err}");
                overloaded.push(took);
            }
        }
    }
    assert_eq!(ok.len() + overloaded.len(), burst as usize);
    assert!(
        !ok.is_empty(),
        "at least the first batch of the burst is computed"
    );
    assert!(
        overloaded.len() >= burst as usize - 4,
        "{} of {burst} overloaded (one batch takes {solo_time:?})",
        overloaded.len()
    );
    let slowest_refusal = overloaded.iter().max().copied().unwrap_or_default();
    let slowest_ok = ok.iter().max().copied().unwrap_or_default();
    assert!(
        slowest_refusal < slowest_ok && slowest_refusal < solo_time.max(Duration::from_millis(50)),
        "refusals must not wait for compute: slowest refusal {slowest_refusal:?}, slowest \
         success {slowest_ok:?}, one batch {solo_time:?}"
    );

    let after = query(&client, &key, frame(2)).await.reply().0;
    assert!(after.items.iter().all(|i| i.error.is_none()));
    worker.stop().await.expect("clean stop");
    within("close the client", client.close()).await.unwrap();
    within("close the server", server.close()).await.unwrap();
}

/// A router keeps at most the token's capacity (`max_batch`) in items outstanding at a replica:
/// under light batching, that many one-item batches at once. The default queue holds them all.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_default_queue_holds_every_batch_one_router_may_have_outstanding() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let cfg = FoundryVlaConfig::from_dir(&dir).unwrap();
    let (server, client) = session_pair().await;
    let mut config = config("router-sized", Stage::Flow, &dir);
    // Slow enough that the whole burst arrives while the first batch computes.
    config.flow_steps = 250;
    let most = config.max_batch;
    let worker = spawn_worker(&server, &client, config).await;
    assert_eq!(worker.token.capacity as usize, most);
    let key = stage_key(&worker);
    let model = worker.token.model.clone();
    let mut tasks = tokio::task::JoinSet::new();
    for batch in 0..most as u64 {
        let frame = request(batch, &model, Stage::Flow, vec![flow_item(&cfg, batch)]);
        let (client, key) = (client.clone(), key.clone());
        tasks.spawn(async move { query(&client, &key, frame).await });
    }
    let mut refused = Vec::new();
    while let Some(joined) = within("a reply", tasks.join_next()).await {
        match joined.expect("query task") {
            Answer::Reply(reply, _) => {
                assert!(reply.items.iter().all(|i| i.error.is_none()), "{reply:?}")
            }
            Answer::Refused(err) => refused.push(err.message),
        }
    }
    assert!(
        refused.is_empty(),
        "{} of {most} one-item batches refused: {refused:?}",
        refused.len()
    );
    worker.stop().await.expect("clean stop");
    within("close the client", client.close()).await.unwrap();
    within("close the server", server.close()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn shutdown_answers_every_accepted_batch() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let cfg = FoundryVlaConfig::from_dir(&dir).unwrap();
    let (server, client) = session_pair().await;
    let mut config = config("shutdown", Stage::Flow, &dir);
    config.capacity = 1;
    config.queue_depth = 1;
    config.flow_steps = 999;
    let worker = spawn_worker(&server, &client, config).await;
    let key = stage_key(&worker);
    let model = worker.token.model.clone();
    let frame = |batch: u64| {
        let items = (0..8).map(|i| flow_item(&cfg, batch * 10 + i)).collect();
        request(batch, &model, Stage::Flow, items)
    };

    // Sent one after the other (a `get` resolves once the query is out), so the worker sees
    // batch 1 first, on an empty queue: it is accepted for sure.
    let mut pending = tokio::task::JoinSet::new();
    for batch in 1..=6u64 {
        let replies = within(
            "send a batch",
            client.get(&key).payload(frame(batch)).timeout(TIMEOUT),
        )
        .await
        .unwrap();
        pending.spawn(async move {
            let mut answers = Vec::new();
            while let Ok(reply) = within("a batch answer", replies.recv_async()).await {
                answers.push(decode_answer(&reply));
            }
            (batch, answers)
        });
    }
    // At most two of the six fit (one computing, one queued), so some answer comes at once; Zenoh
    // delivers in order, so batch 1 has reached the worker by then.
    let mut done = vec![within("the first answer", pending.join_next())
        .await
        .expect("six batches")
        .unwrap()];
    worker.stop().await.expect("clean stop");
    while let Some(joined) = within("answers after shutdown", pending.join_next()).await {
        done.push(joined.unwrap());
    }
    assert_eq!(done.len(), 6);

    let (mut computed, mut overloaded) = (0, 0);
    for (batch, mut answers) in done {
        assert_eq!(
            answers.len(),
            1,
            "batch {batch}: exactly one answer: {answers:?}"
        );
        match answers.pop().unwrap() {
            Answer::Reply(reply, tensors) => {
                assert!(reply.items.iter().all(|i| i.error.is_none()), "{reply:?}");
                assert_eq!(
                    tensors.len(),
                    8,
                    "a finished batch carries every item's actions"
                );
                computed += 1;
            }
            Answer::Refused(err) if err.code == ErrorCode::Overloaded => {
                assert_ne!(batch, 1, "the first batch met an empty queue");
                overloaded += 1;
            }
            Answer::Refused(err) => {
                // Still queued at shutdown, or arrived after it began.
                assert_eq!(err.code, ErrorCode::Unavailable, "{err}");
                assert!(err.message.contains("shutting down"), "{err}");
            }
        }
    }
    assert!(computed <= 1, "{computed} batches computed with capacity 1");
    assert!(overloaded >= 1, "the burst overflowed the queue");
    within("close the client", client.close()).await.unwrap();
    within("close the server", server.close()).await.unwrap();
}
