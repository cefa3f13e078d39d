//! The metrics endpoint over a real socket: a port-0 listener, real HTTP GETs.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::sync::watch;
use vla_telemetry::scrape::{get, Scraped};
use vla_telemetry::{counter_vec, histogram_vec, registry, Exporter, Readiness, TIME_BUCKETS};

const WAIT: Duration = Duration::from_secs(10);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_health_and_readiness_answer_over_http_on_a_port_zero_listener() {
    let r = registry();
    let c = counter_vec(&r, "vla_test_requests_total", "t", &["outcome"]).unwrap();
    let h = histogram_vec(&r, "vla_test_seconds", "t", &["model"], &TIME_BUCKETS).unwrap();
    c.with_label_values(&["ok"]).inc_by(4);
    h.with_label_values(&["m"]).observe(0.003);
    let (ready, rx) = watch::channel(false);
    let loopback: SocketAddr = "127.0.0.1:0".parse().unwrap();
    let server = Exporter::new()
        .with_registry(r)
        .with_readiness(Readiness::from_watch(rx))
        .serve(loopback)
        .await
        .unwrap();
    let addr = server.local_addr();
    assert_ne!(addr.port(), 0);
    assert_eq!(server.url(), format!("http://{addr}/metrics"));

    let page = get(addr, "/metrics", WAIT).await.unwrap();
    assert_eq!(page.status, 200);
    let s = Scraped::parse(&page.body).unwrap();
    assert_eq!(
        s.value("vla_test_requests_total", &[("outcome", "ok")]),
        Some(4.0)
    );
    assert_eq!(
        s.value("vla_test_seconds_count", &[("model", "m")]),
        Some(1.0)
    );
    assert_eq!(
        s.value(
            "vla_test_seconds_bucket",
            &[("model", "m"), ("le", "0.0025")]
        ),
        Some(0.0)
    );
    assert_eq!(
        s.value(
            "vla_test_seconds_bucket",
            &[("model", "m"), ("le", "0.005")]
        ),
        Some(1.0)
    );
    if cfg!(target_os = "linux") {
        assert!(
            s.value("process_resident_memory_bytes", &[]).unwrap_or(0.0) > 0.0,
            "{}",
            page.body
        );
    }

    let health = get(addr, "/healthz", WAIT).await.unwrap();
    assert_eq!((health.status, health.body.as_str()), (200, "ok\n"));
    assert_eq!(get(addr, "/readyz", WAIT).await.unwrap().status, 503);
    ready.send_replace(true);
    assert_eq!(get(addr, "/readyz", WAIT).await.unwrap().status, 200);
    assert_eq!(get(addr, "/nope", WAIT).await.unwrap().status, 404);

    server.shutdown().await;
    assert!(
        get(addr, "/healthz", Duration::from_secs(2)).await.is_err(),
        "the listener is closed after shutdown"
    );
}

#[tokio::test]
async fn a_taken_port_is_a_bind_error_naming_the_address() {
    let first = Exporter::new()
        .serve("127.0.0.1:0".parse().unwrap())
        .await
        .unwrap();
    let taken = first.local_addr();
    let err = Exporter::new().serve(taken).await.unwrap_err();
    assert!(err.to_string().contains(&taken.to_string()), "{err}");
    first.shutdown().await;
}
