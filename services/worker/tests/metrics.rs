//! The worker's metrics over real HTTP: a real vision worker on a real Zenoh session on
//! 127.0.0.1, its registry served by a `vla_telemetry::Exporter` on a port-0 listener, batches
//! sent as the router sends them, and every assertion read back from `GET /metrics` and
//! `GET /readyz` (notes/metrics-contract.md).

mod common;

use std::net::SocketAddr;
use std::time::Duration;

use common::*;
use vla_mesh_protocol::messages::tensor_names::IMAGES;
use vla_mesh_protocol::{decode, BatchItem, Limits, Stage, WireTensor, WorkerInfo};
use vla_runtime::models::foundry_vla::SampleInputs;
use vla_runtime::precision::{bf16_kernel, Precision};
use vla_telemetry::scrape::{get, Scraped};
use vla_telemetry::{Exporter, MetricsServer};
use vla_worker::metrics::kernel_label;
use vla_worker::WorkerMetrics;

const HTTP: Duration = Duration::from_secs(10);

async fn scrape(server: &MetricsServer) -> Scraped {
    let page = get(server.local_addr(), "/metrics", HTTP)
        .await
        .expect("GET /metrics");
    assert_eq!(page.status, 200, "{}", page.body);
    Scraped::parse(&page.body).expect("a text-format page")
}

async fn readyz(server: &MetricsServer) -> u16 {
    get(server.local_addr(), "/readyz", HTTP)
        .await
        .expect("GET /readyz")
        .status
}

fn images(sample: &SampleInputs) -> WireTensor {
    let shape = vec![
        sample.image_count,
        3,
        sample.image_height,
        sample.image_width,
    ];
    WireTensor::from_f32(IMAGES, shape, &sample.pixel_values).unwrap()
}

/// A metrics listener for `config`'s worker, started before the worker loads.
async fn listen(config: &vla_worker::WorkerConfig) -> (WorkerMetrics, MetricsServer) {
    let registry = vla_telemetry::registry();
    let metrics = WorkerMetrics::register(&registry, config).expect("register");
    let loopback: SocketAddr = "127.0.0.1:0".parse().unwrap();
    let server = within(
        "bind the metrics listener",
        Exporter::new()
            .with_registry(registry)
            .with_readiness(metrics.readiness())
            .serve(loopback),
    )
    .await
    .expect("metrics listener");
    (metrics, server)
}

fn at(stage: &str) -> [(&str, &str); 2] {
    [("model", "tiny"), ("stage", stage)]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn batches_items_kernel_and_readiness_are_exported_exactly() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let sample =
        SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).unwrap()[0].clone();
    let (server_session, client) = session_pair().await;
    let mut config = config("metrics-w", Stage::Vision, &dir);
    config.model_id = "tiny".into();
    let (metrics, server) = listen(&config).await;

    // Before the model is loaded: alive, not ready.
    assert_eq!(
        get(server.local_addr(), "/healthz", HTTP)
            .await
            .unwrap()
            .status,
        200
    );
    assert_eq!(readyz(&server).await, 503);
    assert_eq!(
        scrape(&server).await.value("vla_worker_ready", &[]),
        Some(0.0)
    );

    let worker = spawn_worker_with(&server_session, &client, config, Some(metrics.clone())).await;
    within("the worker is ready", metrics.wait_for_readiness(true)).await;
    assert_eq!(readyz(&server).await, 200);
    let key = stage_key(&worker);

    // Two good items, then one good and one misshapen, then a frame that does not decode.
    let good = |id| (BatchItem::new(id, "r"), vec![images(&sample)]);
    let (reply, _) = query(
        &client,
        &key,
        request(1, "tiny", Stage::Vision, vec![good(1), good(2)]),
    )
    .await
    .reply();
    assert!(reply.items.iter().all(|i| i.error.is_none()));
    let bad = WireTensor::from_f32(IMAGES, vec![1, 3, 4], &[0.0; 12]).unwrap();
    let mixed = vec![good(3), (BatchItem::new(4, "r"), vec![bad])];
    let (reply, _) = query(&client, &key, request(2, "tiny", Stage::Vision, mixed))
        .await
        .reply();
    assert!(reply.items[0].error.is_none() && reply.items[1].error.is_some());
    let refused = query(&client, &key, b"not a frame".to_vec())
        .await
        .refused();
    assert_eq!(refused.code.as_str(), "invalid_request");

    let s = scrape(&server).await;
    let batches = |outcome: &str| {
        s.value(
            "vla_worker_batches_total",
            &[("model", "tiny"), ("stage", "vision"), ("outcome", outcome)],
        )
    };
    assert_eq!(batches("ok"), Some(2.0));
    assert_eq!(batches("invalid_request"), Some(1.0));
    assert_eq!(batches("overloaded"), Some(0.0));
    assert_eq!(s.value("vla_worker_items_total", &at("vision")), Some(4.0));
    assert_eq!(
        s.value(
            "vla_worker_item_errors_total",
            &[
                ("model", "tiny"),
                ("stage", "vision"),
                ("reason", "invalid_request")
            ]
        ),
        Some(1.0)
    );
    assert_eq!(
        s.value("vla_worker_batch_compute_seconds_count", &at("vision")),
        Some(2.0)
    );
    assert!(
        s.value("vla_worker_batch_compute_seconds_sum", &at("vision"))
            .unwrap()
            > 0.0
    );
    assert_eq!(
        s.value("vla_worker_inflight_batches", &at("vision")),
        Some(0.0)
    );
    assert_eq!(
        s.value(
            "vla_worker_kernel_info",
            &[
                ("stage", "vision"),
                ("precision", "f32"),
                ("kernel", kernel_label(Precision::F32, None))
            ]
        ),
        Some(1.0)
    );
    assert_eq!(s.matching("vla_worker_kernel_info", &[]).count(), 1);
    assert_eq!(s.value("vla_worker_ready", &[]), Some(1.0));
    if cfg!(target_os = "linux") {
        assert!(s.value("process_cpu_seconds_total", &[]).is_some());
    }

    // Stopping: not ready any more, while the listener still answers.
    worker.stop().await.expect("clean stop");
    assert_eq!(readyz(&server).await, 503);
    assert_eq!(
        scrape(&server).await.value("vla_worker_ready", &[]),
        Some(0.0)
    );
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_bf16_worker_exports_and_announces_the_kernel_it_computes_with() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let sample =
        SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).unwrap()[0].clone();
    let (server_session, client) = session_pair().await;
    let mut config = config("metrics-bf16", Stage::Vision, &dir);
    config.model_id = "tiny".into();
    config.worker_id = "vision-bf16".into();
    config.precision = Precision::Bf16;
    let (metrics, server) = listen(&config).await;
    let worker = spawn_worker_with(&server_session, &client, config, Some(metrics.clone())).await;
    within("the worker is ready", metrics.wait_for_readiness(true)).await;
    let kernel = kernel_label(Precision::Bf16, Some(bf16_kernel().expect("a bf16 kernel")));
    assert_ne!(kernel, kernel_label(Precision::F32, None));

    let item = (BatchItem::new(7, "r"), vec![images(&sample)]);
    let (reply, _) = query(
        &client,
        &stage_key(&worker),
        request(1, "tiny", Stage::Vision, vec![item]),
    )
    .await
    .reply();
    assert!(reply.items[0].error.is_none(), "{reply:?}");

    let s = scrape(&server).await;
    assert_eq!(
        s.value(
            "vla_worker_kernel_info",
            &[
                ("stage", "vision"),
                ("precision", "bf16"),
                ("kernel", kernel)
            ]
        ),
        Some(1.0)
    );
    assert_eq!(
        s.sum("vla_worker_kernel_info", &[("precision", "f32")]),
        0.0
    );
    assert_eq!(s.value("vla_worker_items_total", &at("vision")), Some(1.0));

    let replies = within(
        "worker info",
        client.get(info_key(&worker)).timeout(TIMEOUT),
    )
    .await
    .unwrap();
    let reply = within("worker info reply", replies.recv_async())
        .await
        .unwrap();
    let bytes = reply.result().expect("info ok").payload().to_bytes();
    let (info, _) = decode::<WorkerInfo>(&bytes, &Limits::default()).unwrap();
    assert_eq!(info.kernel, kernel);

    worker.stop().await.expect("clean stop");
    server.shutdown().await;
}
