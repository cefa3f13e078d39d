//! The router's metrics over real HTTP: a router and fake stage workers on real Zenoh sessions
//! on 127.0.0.1, the router's registry served by a `vla_telemetry::Exporter` on a port-0
//! listener, and every assertion read back from `GET /metrics` and `GET /readyz`, the way
//! Prometheus and a load balancer see them (notes/metrics-contract.md).

mod common;

use std::net::SocketAddr;
use std::time::Duration;

use common::*;
use vla_mesh_protocol::{ErrorCode, InferOutcome, InferRequest, Stage, WireTensor};
use vla_router::client;
use vla_telemetry::scrape::{get, Scraped};
use vla_telemetry::{Exporter, MetricsServer};

const HTTP: Duration = Duration::from_secs(10);

async fn serve_metrics(mesh: &Mesh) -> MetricsServer {
    let router = mesh.router();
    let loopback: SocketAddr = "127.0.0.1:0".parse().unwrap();
    within(
        "bind the metrics listener",
        10,
        Exporter::new()
            .with_registry(router.registry())
            .with_readiness(router.readiness())
            .serve(loopback),
    )
    .await
    .expect("metrics listener")
}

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

/// Sends every request at once; returns each answer's error code (`None` = ok), in order.
async fn ask_all(
    mesh: &Mesh,
    requests: Vec<(InferRequest, Vec<WireTensor>)>,
) -> Vec<Option<ErrorCode>> {
    let mut tasks = Vec::new();
    for (request, tensors) in requests {
        let robot = mesh.robot.clone();
        tasks.push(tokio::spawn(async move {
            client::infer(&robot, FLEET, &request, &tensors, Duration::from_secs(10)).await
        }));
    }
    let mut codes = Vec::new();
    for task in tasks {
        let (reply, _) = within("a reply", 15, task)
            .await
            .expect("task")
            .expect("a decodable reply");
        codes.push(match reply.result {
            InferOutcome::Ok { .. } => None,
            InferOutcome::Err(body) => Some(body.code),
        });
    }
    codes
}

fn ms(model: &str) -> [(&str, &str); 1] {
    [("model", model)]
}

fn at(stage: &str) -> [(&str, &str); 2] {
    [("model", MODEL), ("stage", stage)]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn replies_batches_rejections_and_readiness_are_exported_exactly() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| c.max_queue_delay = Duration::from_millis(20)).await;
    let server = serve_metrics(&mesh).await;

    // No worker yet: not ready, every series present at zero.
    assert_eq!(readyz(&server).await, 503);
    let s = scrape(&server).await;
    assert_eq!(s.value("vla_router_ready", &[]), Some(0.0));
    for stage in ["vision", "llm", "flow"] {
        assert_eq!(
            s.value("vla_router_stage_live_replicas", &at(stage)),
            Some(0.0)
        );
    }
    assert_eq!(
        s.value(
            "vla_router_requests_total",
            &[("model", MODEL), ("outcome", "ok")]
        ),
        Some(0.0)
    );
    let health = get(server.local_addr(), "/healthz", HTTP).await.unwrap();
    assert_eq!(health.status, 200);

    // A request with no vision replica is refused at the vision stage.
    let codes = ask_all(&mesh, vec![request(&mesh.rules, 100, 0.1, 5000)]).await;
    assert_eq!(codes, [Some(ErrorCode::Unavailable)]);

    let [v, l, f] = mesh.pipeline().await;
    assert_eq!(readyz(&server).await, 200);

    const N: u64 = 6;
    let mut requests: Vec<_> = (1..=N)
        .map(|i| request(&mesh.rules, i, i as f32 * 0.1, 5000))
        .collect();
    let (bad, mut tensors) = request(&mesh.rules, 99, 0.5, 5000);
    tensors[0] =
        WireTensor::from_f32("images", vec![7, 3, 8, 8], &vec![0.0; 7 * 3 * 8 * 8]).unwrap();
    requests.push((bad, tensors));
    let codes = ask_all(&mesh, requests).await;
    assert_eq!(codes[..N as usize], [None; N as usize]);
    assert_eq!(codes[N as usize], Some(ErrorCode::InvalidRequest));

    let s = scrape(&server).await;
    let outcome = |o: &str| {
        s.value(
            "vla_router_requests_total",
            &[("model", MODEL), ("outcome", o)],
        )
    };
    assert_eq!(outcome("ok"), Some(N as f64));
    assert_eq!(outcome("invalid_request"), Some(1.0));
    assert_eq!(outcome("unavailable"), Some(1.0));
    assert_eq!(outcome("overloaded"), Some(0.0));
    assert_eq!(
        s.value("vla_router_request_duration_seconds_count", &ms(MODEL)),
        Some(N as f64 + 2.0)
    );
    assert_eq!(
        s.value("vla_router_deadline_misses_total", &ms(MODEL)),
        Some(0.0)
    );
    assert_eq!(s.value("vla_router_ready", &[]), Some(1.0));
    for stage in ["vision", "llm", "flow"] {
        let labels = at(stage);
        assert_eq!(
            s.value("vla_router_stage_live_replicas", &labels),
            Some(1.0)
        );
        // Every good request's item left each stage queue once, in batches of N items in all.
        assert_eq!(
            s.value("vla_router_stage_queue_seconds_count", &labels),
            Some(N as f64),
            "{stage}"
        );
        assert_eq!(
            s.value("vla_router_stage_batch_size_sum", &labels),
            Some(N as f64),
            "{stage}"
        );
        let batches = s
            .value("vla_router_stage_batch_size_count", &labels)
            .unwrap();
        assert!(batches >= 1.0 && batches <= N as f64, "{stage}: {batches}");
        assert_eq!(
            s.value("vla_router_stage_compute_seconds_count", &labels),
            Some(batches),
            "{stage}: one reply per batch"
        );
        assert_eq!(
            s.value("vla_router_stage_inflight_batches", &labels),
            Some(0.0)
        );
        assert_eq!(s.value("vla_router_stage_queue_depth", &labels), Some(0.0));
        assert_eq!(
            s.value("vla_router_stage_retries_total", &labels),
            Some(0.0)
        );
    }
    let sizes: usize = f.batch_sizes().iter().sum();
    assert_eq!(sizes, N as usize, "the fake flow worker saw the same items");
    let rejected = |stage: &str, reason: &str| {
        s.value(
            "vla_router_stage_rejections_total",
            &[("model", MODEL), ("stage", stage), ("reason", reason)],
        )
    };
    assert_eq!(rejected("vision", "unavailable"), Some(1.0));
    assert_eq!(rejected("flow", "unavailable"), Some(0.0));
    // The bad request never reached a stage: validation refused it.
    assert_eq!(rejected("vision", "invalid_request"), Some(0.0));
    // The snapshot API reads the same handles.
    let snap = mesh.router().metrics();
    assert_eq!(snap.replies("ok"), N);
    assert_eq!(snap.stage(Stage::Flow).items, N);

    // The last flow replica leaves: not ready any more, and the gauges say why.
    f.stop().await;
    within(
        "the router sees the flow worker go",
        10,
        mesh.router().wait_for_readiness(false),
    )
    .await;
    assert_eq!(readyz(&server).await, 503);
    let s = scrape(&server).await;
    assert_eq!(s.value("vla_router_ready", &[]), Some(0.0));
    assert_eq!(
        s.value("vla_router_stage_live_replicas", &at("flow")),
        Some(0.0)
    );
    assert_eq!(
        s.value("vla_router_stage_live_replicas", &at("vision")),
        Some(1.0)
    );

    server.shutdown().await;
    for w in [v, l] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_deadline_passing_at_the_flow_stage_is_a_miss_and_a_flow_rejection() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |_| {}).await;
    let server = serve_metrics(&mesh).await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let slow = Behaviour {
        delay: Duration::from_millis(1500),
        ..Behaviour::default()
    };
    let f = mesh.worker(Stage::Flow, "f0", slow, 1).await;
    let codes = ask_all(&mesh, vec![request(&mesh.rules, 1, 0.3, 300)]).await;
    assert_eq!(codes, [Some(ErrorCode::DeadlineExceeded)]);
    let s = scrape(&server).await;
    assert_eq!(
        s.value("vla_router_deadline_misses_total", &ms(MODEL)),
        Some(1.0)
    );
    assert_eq!(
        s.value(
            "vla_router_requests_total",
            &[("model", MODEL), ("outcome", "deadline_exceeded")]
        ),
        Some(1.0)
    );
    assert_eq!(
        s.value(
            "vla_router_stage_rejections_total",
            &[
                ("model", MODEL),
                ("stage", "flow"),
                ("reason", "deadline_exceeded")
            ]
        ),
        Some(1.0)
    );
    assert_eq!(
        s.sum(
            "vla_router_stage_rejections_total",
            &[("model", MODEL), ("stage", "vision")]
        ),
        0.0
    );
    server.shutdown().await;
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn with_recording_off_requests_are_served_and_not_counted_but_readiness_is_kept() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| c.record_metrics = false).await;
    let server = serve_metrics(&mesh).await;
    let workers = mesh.pipeline().await;
    let codes = ask_all(
        &mesh,
        (1..=3)
            .map(|i| request(&mesh.rules, i, 0.2, 5000))
            .collect(),
    )
    .await;
    assert_eq!(codes, [None, None, None]);
    let s = scrape(&server).await;
    assert_eq!(
        s.value(
            "vla_router_requests_total",
            &[("model", MODEL), ("outcome", "ok")]
        ),
        Some(0.0)
    );
    assert_eq!(
        s.value("vla_router_stage_batch_size_count", &at("flow")),
        Some(0.0)
    );
    assert_eq!(
        s.value("vla_router_stage_live_replicas", &at("flow")),
        Some(1.0)
    );
    assert_eq!(s.value("vla_router_ready", &[]), Some(1.0));
    assert_eq!(readyz(&server).await, 200);
    server.shutdown().await;
    for w in workers {
        w.stop().await;
    }
    mesh.stop().await;
}
