//! Discovery: a worker's liveliness token carries what the router needs, a late subscriber with
//! history still sees it, the info queryable describes the worker, and shutdown sends the Delete.

mod common;

use common::*;
use vla_mesh_protocol::{decode, keys, Limits, Stage, WorkerInfo, WorkerToken};
use zenoh::sample::SampleKind;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn token_announces_the_worker_and_vanishes_on_shutdown() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let (server, client) = session_pair().await;
    let fleet = "live-test";
    let mut config = config(fleet, Stage::Flow, &dir);
    config.worker_id = "flow-a".into();
    config.model_id = "tiny".into();
    config.max_batch = 6;
    config.capacity = 2;
    let worker = spawn_worker(&server, &client, config).await;

    // Subscribed only now: the token must come from history.
    let selector = keys::all_workers(fleet).unwrap();
    let late = within(
        "declare a late liveliness subscriber",
        client
            .liveliness()
            .declare_subscriber(&selector)
            .history(true),
    )
    .await
    .unwrap();
    let sample = within("the token from history", late.recv_async())
        .await
        .unwrap();
    assert_eq!(sample.kind(), SampleKind::Put);
    let token = WorkerToken::parse(sample.key_expr().as_str()).unwrap();
    assert_eq!(
        token,
        WorkerToken {
            fleet: fleet.into(),
            stage: Stage::Flow,
            model: "tiny".into(),
            worker_id: "flow-a".into(),
            capacity: 6,
        }
    );

    let info_key = keys::worker_info(fleet, Stage::Flow, "tiny", "flow-a").unwrap();
    let replies = within("worker info query", client.get(&info_key).timeout(TIMEOUT))
        .await
        .unwrap();
    let reply = within("worker info reply", replies.recv_async())
        .await
        .unwrap();
    let bytes = reply
        .result()
        .expect("info reply is ok")
        .payload()
        .to_bytes();
    let (info, tensors) = decode::<WorkerInfo>(&bytes, &Limits::default()).unwrap();
    assert!(tensors.is_empty());
    assert_eq!(
        (info.worker_id.as_str(), info.stage, info.model.as_str()),
        ("flow-a", Stage::Flow, "tiny")
    );
    assert_eq!(info.capacity, 6);
    assert!(
        info.model_fingerprint.starts_with("fnv1a64-sampled:") && info.model_fingerprint.len() > 20,
        "{}",
        info.model_fingerprint
    );
    assert!(!info.kernel.is_empty());

    worker.stop().await.expect("clean stop");
    loop {
        let sample = within("the token's Delete", late.recv_async())
            .await
            .unwrap();
        if sample.kind() == SampleKind::Delete {
            assert_eq!(sample.key_expr().as_str(), token.key().unwrap());
            break;
        }
    }
    within("close the client", client.close()).await.unwrap();
    within("close the server", server.close()).await.unwrap();
}
