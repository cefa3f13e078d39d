//! The worker's metrics over real HTTP: a real vision worker on a real Zenoh session on
//! 127.0.0.1, its registry served by a `vla_telemetry::Exporter` on a port-0 listener, batches
//! sent as the router sends them, and every assertion read back from `GET /metrics` and
//! `GET /readyz` (notes/metrics-contract.md).

mod common;

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use common::*;
use vla_mesh_protocol::messages::tensor_names::IMAGES;
use vla_mesh_protocol::{decode, BatchItem, Limits, Stage, WireTensor, WorkerInfo};
use vla_runtime::models::foundry_vla::SampleInputs;
use vla_runtime::precision::{arithmetic_ceiling, bf16_kernel, Precision};
use vla_runtime::weights::WeightFile;
use vla_telemetry::scrape::{get, Scraped};
use vla_telemetry::{Exporter, MetricsServer};
use vla_worker::metrics::{kernel_label, CEILING_MEASUREMENTS_TOTAL, FLOP_CEILING, FLOP_TOTAL};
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

/// The FLOPs of the vision stage on `images` images, counted from the checkpoint's own tensor
/// shapes rather than the config: every ViT Linear and the patch convolution on each patch, the
/// projector on each shuffled token, and attention's scores and weighted sums per head.
fn vision_flop_from_checkpoint(dir: &Path, images: usize) -> f64 {
    let file = WeightFile::open(&dir.join("model.safetensors")).unwrap();
    let w = file.weights().unwrap();
    let vit = "vision_language_backbone._model.vit.";
    let shape = |name: &str| w.shape(name).unwrap();
    let pos = shape(&format!("{vit}patch_embedding.position_embedding"));
    let (patches, dim) = (pos[1], pos[2]);
    let rows = (images * patches) as f64;
    let conv: usize = shape(&format!("{vit}patch_embedding.conv.weight"))
        .iter()
        .product();
    let mut flop = 2.0 * rows * conv as f64;
    let mut layers = 0;
    for key in w.keys() {
        let Some(rest) = key.strip_prefix(&format!("{vit}blocks.")) else {
            continue;
        };
        if rest.ends_with("attn.qkv_proj.weight") {
            layers += 1;
        }
        if rest.ends_with("_proj.weight")
            || rest.ends_with(".fc1.weight")
            || rest.ends_with(".fc2.weight")
        {
            flop += 2.0 * rows * shape(&key).iter().product::<usize>() as f64;
        }
    }
    let proj = shape("vision_language_backbone._model.projection.proj.weight");
    // Pixel shuffle stacks proj[1] / dim patches into one token.
    let tokens = rows * dim as f64 / proj[1] as f64;
    flop += 2.0 * tokens * (proj[0] * proj[1]) as f64;
    assert!(layers > 0, "no ViT blocks under {vit}");
    flop + 4.0 * (images * patches * patches * dim * layers) as f64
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
    // The three items answered with tokens count; the misshapen one and the bad frame do not.
    let flop = s
        .value(FLOP_TOTAL, &at("vision"))
        .expect("the FLOP counter");
    let want = 3.0 * vision_flop_from_checkpoint(&dir, sample.image_count);
    assert!(
        (flop - want).abs() <= 1e-9 * want,
        "{FLOP_TOTAL} {flop}, the checkpoint's shapes give {want}"
    );
    // The ceiling of the f32 products, where this CPU has the instruction it is measured on.
    let ceiling = s.value(
        FLOP_CEILING,
        &[
            ("model", "tiny"),
            ("stage", "vision"),
            ("instruction", "VFMADD231PS"),
        ],
    );
    match arithmetic_ceiling(Precision::F32, 1) {
        Ok(_) => assert!(
            ceiling.is_some_and(|c| c.is_finite() && c > 1e9),
            "{FLOP_CEILING}: {ceiling:?}"
        ),
        Err(_) => assert_eq!(s.matching(FLOP_CEILING, &[]).count(), 0),
    }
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

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_idle_worker_measures_its_ceiling_again_and_keeps_serving() {
    let Some(dir) = golden_dir("tiny_add_causal") else {
        return;
    };
    let sample =
        SampleInputs::read_batch(&dir.join("inputs.safetensors"), None).unwrap()[0].clone();
    let (server_session, client) = session_pair().await;
    let mut config = config("metrics-recheck", Stage::Vision, &dir);
    config.model_id = "tiny".into();
    config.ceiling_recheck = Duration::from_millis(150);
    let (metrics, server) = listen(&config).await;
    let worker = spawn_worker_with(&server_session, &client, config, Some(metrics.clone())).await;
    within("the worker is ready", metrics.wait_for_readiness(true)).await;
    let measurements = |s: &Scraped| {
        s.value(CEILING_MEASUREMENTS_TOTAL, &at("vision"))
            .expect("the measurement counter")
    };
    let has_ceiling = arithmetic_ceiling(Precision::F32, 1).is_ok();
    let at_start = measurements(&scrape(&server).await);
    assert_eq!(at_start, if has_ceiling { 1.0 } else { 0.0 });

    // Idle: a measurement every 150 ms, each about 75 ms.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let idle = measurements(&scrape(&server).await);
    if has_ceiling {
        assert!(idle >= 3.0, "{idle} measurements after 1.2 s idle");
    } else {
        assert_eq!(idle, 0.0);
    }

    // Batches sent while it keeps measuring are all answered, with tokens.
    for id in 1..=4 {
        let item = (BatchItem::new(id, "r"), vec![images(&sample)]);
        let (reply, _) = query(
            &client,
            &stage_key(&worker),
            request(id, "tiny", Stage::Vision, vec![item]),
        )
        .await
        .reply();
        assert!(reply.items[0].error.is_none(), "{reply:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let s = scrape(&server).await;
    assert_eq!(s.value("vla_worker_items_total", &at("vision")), Some(4.0));
    assert_eq!(
        s.value("vla_worker_inflight_batches", &at("vision")),
        Some(0.0)
    );
    worker.stop().await.expect("clean stop");
    server.shutdown().await;
}
