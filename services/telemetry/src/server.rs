//! The HTTP side: one listener per process serving `GET /metrics`, `/healthz` and `/readyz`.
//!
//! In: the registries of every component in the process and a [`Readiness`]. Out: HTTP/1.1
//! answers (notes/metrics-contract.md, "HTTP"):
//! - `/metrics`: Prometheus text format 0.0.4, every registry gathered at request time, plus the
//!   `process_*` collectors (Linux). Families of one name from several registries are merged
//!   into one family (a scrape must not repeat a `# TYPE` line); a series that two registries
//!   both export with the same labels is kept once, with a warning, because a duplicate series
//!   makes Prometheus refuse the whole scrape (tag such registries, see
//!   [`crate::tagged_registry`]).
//! - `/healthz`: 200 `ok` for as long as the server runs.
//! - `/readyz`: 200 `ready` or 503 `not ready`, as the readiness says at that moment.
//!
//! The server runs on the caller's tokio runtime; [`MetricsServer::shutdown`] (or dropping the
//! handle) stops it. The listener's real address is logged at bind time, so `:0` is usable.

use std::collections::{BTreeMap, HashSet};
use std::fmt;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use prometheus::proto::MetricFamily;
use prometheus::{Encoder, Registry, TextEncoder};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinHandle;

use crate::TelemetryError;

/// What `/readyz` answers: a callback, a watch channel, a constant, or all of several.
#[derive(Clone)]
pub struct Readiness(Kind);

#[derive(Clone)]
enum Kind {
    Always,
    Watch(watch::Receiver<bool>),
    Check(Arc<dyn Fn() -> bool + Send + Sync>),
    All(Vec<Readiness>),
}

impl Readiness {
    /// Always ready (a process with nothing to wait for).
    pub fn always() -> Self {
        Readiness(Kind::Always)
    }

    /// Ready while the watched value is true (a closed channel keeps its last value).
    pub fn from_watch(rx: watch::Receiver<bool>) -> Self {
        Readiness(Kind::Watch(rx))
    }

    /// Ready while `check` returns true; it is called on every `/readyz`, so it must be cheap.
    pub fn from_fn(check: impl Fn() -> bool + Send + Sync + 'static) -> Self {
        Readiness(Kind::Check(Arc::new(check)))
    }

    /// Ready when every part is (and when there are none).
    pub fn all(parts: impl IntoIterator<Item = Readiness>) -> Self {
        Readiness(Kind::All(parts.into_iter().collect()))
    }

    /// Whether the process is ready now.
    pub fn is_ready(&self) -> bool {
        match &self.0 {
            Kind::Always => true,
            Kind::Watch(rx) => *rx.borrow(),
            Kind::Check(check) => check(),
            Kind::All(parts) => parts.iter().all(Readiness::is_ready),
        }
    }
}

impl fmt::Debug for Readiness {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let kind = match &self.0 {
            Kind::Always => "always",
            Kind::Watch(_) => "watch",
            Kind::Check(_) => "callback",
            Kind::All(_) => "all",
        };
        f.debug_struct("Readiness")
            .field("kind", &kind)
            .field("ready", &self.is_ready())
            .finish()
    }
}

/// Every registry of one process and its readiness, ready to be served.
#[derive(Clone, Debug)]
pub struct Exporter {
    registries: Vec<Registry>,
    readiness: Readiness,
}

impl Default for Exporter {
    fn default() -> Self {
        Self::new()
    }
}

impl Exporter {
    /// An exporter with the process collectors (Linux) and no component yet; always ready until
    /// [`Exporter::with_readiness`] says otherwise.
    pub fn new() -> Self {
        Exporter {
            registries: vec![process_registry()],
            readiness: Readiness::always(),
        }
    }

    /// Adds a component's registry.
    pub fn with_registry(mut self, registry: Registry) -> Self {
        self.registries.push(registry);
        self
    }

    /// Sets what `/readyz` answers.
    pub fn with_readiness(mut self, readiness: Readiness) -> Self {
        self.readiness = readiness;
        self
    }

    /// The readiness `/readyz` answers from.
    pub fn readiness(&self) -> &Readiness {
        &self.readiness
    }

    /// Every registry gathered now, families of one name merged, sorted by name.
    pub fn gather(&self) -> Vec<MetricFamily> {
        let mut merged: BTreeMap<String, MetricFamily> = BTreeMap::new();
        let mut seen: HashSet<(String, Vec<(String, String)>)> = HashSet::new();
        for registry in &self.registries {
            for mut family in registry.gather() {
                let name = family.name().to_owned();
                let metrics = family.take_metric();
                let target = merged.entry(name.clone()).or_insert_with(|| {
                    let mut empty = family.clone();
                    empty.set_metric(Vec::new());
                    empty
                });
                if target.get_field_type() != family.get_field_type() {
                    tracing::warn!(metric = %name, "two registries export this name with different types; keeping the first");
                    continue;
                }
                for metric in metrics {
                    let labels: Vec<(String, String)> = metric
                        .get_label()
                        .iter()
                        .map(|l| (l.name().to_owned(), l.value().to_owned()))
                        .collect();
                    if seen.insert((name.clone(), labels)) {
                        target.mut_metric().push(metric);
                    } else {
                        tracing::warn!(metric = %name, "a series is exported twice with the same labels; keeping the first");
                    }
                }
            }
        }
        merged
            .into_values()
            .filter(|f| !f.get_metric().is_empty())
            .collect()
    }

    /// The text-format page `/metrics` serves.
    pub fn render(&self) -> Result<String, TelemetryError> {
        let families = self.gather();
        let mut out = Vec::new();
        TextEncoder::new()
            .encode(&families, &mut out)
            .map_err(|e| TelemetryError::Encode(e.to_string()))?;
        String::from_utf8(out).map_err(|e| TelemetryError::Encode(e.to_string()))
    }

    /// Binds `addr` (port 0 picks a free port) and serves on the current tokio runtime.
    pub async fn serve(self, addr: SocketAddr) -> Result<MetricsServer, TelemetryError> {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| TelemetryError::Bind { addr, source })?;
        let local = listener
            .local_addr()
            .map_err(|source| TelemetryError::Bind { addr, source })?;
        let app = axum::Router::new()
            .route("/metrics", get(metrics))
            .route("/healthz", get(healthz))
            .route("/readyz", get(readyz))
            .with_state(Arc::new(self));
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(async move {
            let served = axum::serve(listener, app)
                .with_graceful_shutdown(async move {
                    let _ = stopped.await;
                })
                .await;
            if let Err(err) = served {
                tracing::error!(%err, "the metrics server stopped");
            }
        });
        tracing::info!(addr = %local, "metrics on http://{local}/metrics (also /healthz, /readyz)");
        Ok(MetricsServer {
            addr: local,
            stop: Some(stop),
            task: Some(task),
        })
    }
}

/// The process collectors in a registry of their own (empty off Linux).
fn process_registry() -> Registry {
    let registry = Registry::new();
    #[cfg(target_os = "linux")]
    {
        let collector = prometheus::process_collector::ProcessCollector::for_self();
        if let Err(err) = registry.register(Box::new(collector)) {
            tracing::warn!(%err, "no process_* metrics");
        }
    }
    registry
}

async fn metrics(State(exporter): State<Arc<Exporter>>) -> Response {
    match exporter.render() {
        Ok(body) => (
            StatusCode::OK,
            [(header::CONTENT_TYPE, prometheus::TEXT_FORMAT)],
            body,
        )
            .into_response(),
        Err(err) => {
            tracing::error!(%err, "could not render /metrics");
            (StatusCode::INTERNAL_SERVER_ERROR, err.to_string()).into_response()
        }
    }
}

async fn healthz() -> &'static str {
    "ok\n"
}

async fn readyz(State(exporter): State<Arc<Exporter>>) -> (StatusCode, &'static str) {
    if exporter.readiness.is_ready() {
        (StatusCode::OK, "ready\n")
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "not ready\n")
    }
}

/// A running metrics listener; stops on [`MetricsServer::shutdown`] or when dropped.
#[derive(Debug)]
pub struct MetricsServer {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<()>>,
}

impl MetricsServer {
    /// The address the listener is bound to (the real port when `:0` was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://ADDR/metrics`.
    pub fn url(&self) -> String {
        format!("http://{}/metrics", self.addr)
    }

    /// Stops accepting, lets requests in progress finish (two seconds at most), and returns.
    pub async fn shutdown(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(mut task) = self.task.take() {
            if tokio::time::timeout(Duration::from_secs(2), &mut task)
                .await
                .is_err()
            {
                task.abort();
            }
        }
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{counter_vec, gauge, tagged_registry};

    #[test]
    fn families_of_one_name_merge_and_duplicate_series_are_kept_once() {
        let a = Registry::new();
        let b = Registry::new();
        let ca = counter_vec(&a, "vla_x_total", "x", &["stage"]).unwrap();
        let cb = counter_vec(&b, "vla_x_total", "x", &["stage"]).unwrap();
        ca.with_label_values(&["vision"]).inc_by(2);
        cb.with_label_values(&["llm"]).inc_by(3);
        gauge(&a, "vla_y", "y").unwrap().set(1);
        gauge(&b, "vla_y", "y").unwrap().set(5);
        let text = Exporter::new()
            .with_registry(a)
            .with_registry(b)
            .render()
            .unwrap();
        assert_eq!(
            text.matches("# TYPE vla_x_total counter").count(),
            1,
            "{text}"
        );
        assert!(text.contains("vla_x_total{stage=\"vision\"} 2"), "{text}");
        assert!(text.contains("vla_x_total{stage=\"llm\"} 3"), "{text}");
        assert!(text.contains("\nvla_y 1\n"), "{text}");
        assert!(!text.contains("vla_y 5"), "{text}");
    }

    #[test]
    fn tagged_registries_keep_same_named_gauges_apart() {
        let a = tagged_registry("vision").unwrap();
        let b = tagged_registry("llm").unwrap();
        gauge(&a, "vla_y", "y").unwrap().set(1);
        gauge(&b, "vla_y", "y").unwrap().set(0);
        let text = Exporter::new()
            .with_registry(a)
            .with_registry(b)
            .render()
            .unwrap();
        assert!(text.contains("vla_y{component=\"vision\"} 1"), "{text}");
        assert!(text.contains("vla_y{component=\"llm\"} 0"), "{text}");
    }

    #[test]
    fn readiness_combines_its_parts() {
        let (tx, rx) = watch::channel(false);
        let flag = Arc::new(std::sync::atomic::AtomicBool::new(true));
        let f2 = Arc::clone(&flag);
        let all = Readiness::all([
            Readiness::from_watch(rx),
            Readiness::from_fn(move || f2.load(std::sync::atomic::Ordering::Relaxed)),
        ]);
        assert!(!all.is_ready());
        tx.send_replace(true);
        assert!(all.is_ready());
        flag.store(false, std::sync::atomic::Ordering::Relaxed);
        assert!(!all.is_ready());
        assert!(Readiness::all([]).is_ready());
    }
}
