//! Prometheus metrics registries and the `/metrics`, `/healthz`, `/readyz` HTTP endpoint shared
//! by every vla-mesh process (DESIGN.md §4, "Observability and operations"; the metric catalog
//! of notes/metrics-contract.md).
//!
//! This crate owns the plumbing, not the catalog: the router and the workers declare their own
//! metric names next to the code that records them, and build them through the helpers here so
//! every histogram of time shares [`TIME_BUCKETS`] and every batch-size histogram
//! [`BATCH_BUCKETS`].
//!
//! - [`registry`] and [`tagged_registry`]: one [`prometheus::Registry`] per component. A process
//!   running one component (`vla-mesh serve ...`) uses a plain one; a process running several of
//!   the same kind (`vla-mesh up`: three workers) tags each with a constant `component` label, so
//!   their otherwise identical series (`vla_worker_ready`) stay distinct in one scrape.
//! - [`Exporter`] gathers every registry handed to it (families of the same name from different
//!   registries are merged into one family) plus the `process_*` collectors on Linux, and
//!   [`Exporter::serve`] binds the HTTP listener: a [`MetricsServer`] whose real address (port 0
//!   allowed) is [`MetricsServer::local_addr`] and is logged.
//! - [`Readiness`]: what `/readyz` answers, from a callback, a watch channel, or all of several.
//! - [`scrape`]: the client side (one blocking HTTP GET and a parser of the text format), for
//!   tests and tools that read a process's metrics the way Prometheus does.
//!
//! In: registries and a readiness signal. Out: HTTP answers. Nothing here touches Zenoh or
//! model math.

#![deny(missing_docs)]

mod buckets;
pub mod scrape;
mod server;

use std::collections::HashMap;

pub use buckets::{BATCH_BUCKETS, TIME_BUCKETS};
pub use prometheus;
pub use server::{Exporter, MetricsServer, Readiness};

use prometheus::{
    CounterVec, GaugeVec, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, IntGaugeVec, Opts,
    Registry,
};

/// Everything that can go wrong in telemetry.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TelemetryError {
    /// A metric could not be built or registered (a bad name, or the name taken twice).
    #[error("metric {name:?}: {message}")]
    Register {
        /// The metric's name.
        name: String,
        /// Prometheus's reason.
        message: String,
    },
    /// The component name given to [`tagged_registry`] is not a usable label value.
    #[error("component name {name:?}: {message}")]
    Component {
        /// The name.
        name: String,
        /// What is wrong with it.
        message: String,
    },
    /// The HTTP listener could not be bound.
    #[error("binding the metrics listener on {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: std::net::SocketAddr,
        /// The operating system's reason.
        #[source]
        source: std::io::Error,
    },
    /// The gathered metrics could not be encoded in the text format.
    #[error("encoding the metrics: {0}")]
    Encode(String),
    /// A scrape (the client side) failed: connection, HTTP or a size limit.
    #[error("scraping {target}: {message}")]
    Scrape {
        /// What was asked for (`ADDR/path`).
        target: String,
        /// Why it failed.
        message: String,
    },
}

/// A plain registry, for a process that runs one component.
pub fn registry() -> Registry {
    Registry::new()
}

/// A registry whose every series carries the constant label `component="<component>"`, for a
/// process that runs several components of one kind behind one listener.
pub fn tagged_registry(component: &str) -> Result<Registry, TelemetryError> {
    if component.is_empty() || component.len() > 128 {
        return Err(TelemetryError::Component {
            name: component.to_owned(),
            message: format!("must be 1..=128 bytes, got {}", component.len()),
        });
    }
    let labels = HashMap::from([("component".to_owned(), component.to_owned())]);
    Registry::new_custom(None, Some(labels)).map_err(|e| TelemetryError::Component {
        name: component.to_owned(),
        message: e.to_string(),
    })
}

fn registered<C>(
    registry: &Registry,
    name: &str,
    metric: prometheus::Result<C>,
) -> Result<C, TelemetryError>
where
    C: prometheus::core::Collector + Clone + 'static,
{
    let err = |e: prometheus::Error| TelemetryError::Register {
        name: name.to_owned(),
        message: e.to_string(),
    };
    let metric = metric.map_err(err)?;
    registry.register(Box::new(metric.clone())).map_err(err)?;
    Ok(metric)
}

/// Registers a counter family `name` with `labels`.
pub fn counter_vec(
    registry: &Registry,
    name: &str,
    help: &str,
    labels: &[&str],
) -> Result<IntCounterVec, TelemetryError> {
    registered(
        registry,
        name,
        IntCounterVec::new(Opts::new(name, help), labels),
    )
}

/// Registers a counter family `name` with `labels` whose values are not whole numbers, or grow
/// past what a `u64` holds in a process's life (floating-point operations).
pub fn float_counter_vec(
    registry: &Registry,
    name: &str,
    help: &str,
    labels: &[&str],
) -> Result<CounterVec, TelemetryError> {
    registered(
        registry,
        name,
        CounterVec::new(Opts::new(name, help), labels),
    )
}

/// Registers a gauge family `name` with `labels` whose values are not whole numbers.
pub fn float_gauge_vec(
    registry: &Registry,
    name: &str,
    help: &str,
    labels: &[&str],
) -> Result<GaugeVec, TelemetryError> {
    registered(registry, name, GaugeVec::new(Opts::new(name, help), labels))
}

/// Registers a gauge family `name` with `labels`.
pub fn gauge_vec(
    registry: &Registry,
    name: &str,
    help: &str,
    labels: &[&str],
) -> Result<IntGaugeVec, TelemetryError> {
    registered(
        registry,
        name,
        IntGaugeVec::new(Opts::new(name, help), labels),
    )
}

/// Registers an unlabelled gauge `name`.
pub fn gauge(registry: &Registry, name: &str, help: &str) -> Result<IntGauge, TelemetryError> {
    registered(registry, name, IntGauge::new(name, help))
}

/// Registers a histogram family `name` with `labels` and `buckets` (usually [`TIME_BUCKETS`] or
/// [`BATCH_BUCKETS`]).
pub fn histogram_vec(
    registry: &Registry,
    name: &str,
    help: &str,
    labels: &[&str],
    buckets: &[f64],
) -> Result<HistogramVec, TelemetryError> {
    let opts = HistogramOpts::new(name, help).buckets(buckets.to_vec());
    registered(registry, name, HistogramVec::new(opts, labels))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_name_registered_twice_in_one_registry_is_an_error_naming_it() {
        let r = registry();
        counter_vec(&r, "vla_test_total", "t", &["model"]).unwrap();
        match counter_vec(&r, "vla_test_total", "t", &["model"]) {
            Err(TelemetryError::Register { name, .. }) => assert_eq!(name, "vla_test_total"),
            other => panic!("expected a registration error, got {other:?}"),
        }
        let bad = gauge(&r, "not a name", "x").unwrap_err();
        assert!(bad.to_string().contains("not a name"), "{bad}");
    }

    #[test]
    fn tagged_registries_label_every_series_with_their_component() {
        let r = tagged_registry("vision").unwrap();
        let g = gauge(&r, "vla_test_ready", "t").unwrap();
        g.set(1);
        let families = r.gather();
        let labels = families[0].get_metric()[0].get_label();
        assert_eq!(labels.len(), 1);
        assert_eq!(
            (labels[0].name(), labels[0].value()),
            ("component", "vision")
        );
        assert!(tagged_registry("").is_err());
    }
}
