//! The worker's metric catalog and its handles, and the worker's readiness.
//!
//! Implements the worker half of notes/metrics-contract.md (DESIGN.md §4). In: events from the
//! serving path (a query refused in Zenoh's callback, a batch started, answered or panicked,
//! the stage loaded with its precision and GEMM kernel, shutdown begun). Out: a
//! [`prometheus::Registry`] for a [`vla_telemetry::Exporter`], and a [`Readiness`] for
//! `/readyz` that turns true once the stage is loaded and discoverable and false when shutdown
//! begins.
//!
//! A worker serves one (model, stage), so every series is resolved once at registration and
//! recording is one atomic operation. [`WorkerMetrics`] is built before the stage loads, so a
//! metrics listener can answer `/readyz` 503 while a large checkpoint is still being read.

use std::sync::Arc;

use prometheus::{Counter, GaugeVec, Histogram, IntCounter, IntGauge, IntGaugeVec, Registry};
use tokio::sync::watch;
use vla_mesh_protocol::ErrorCode;
use vla_runtime::precision::{KernelKind, Precision};
use vla_runtime::Ceiling;
use vla_telemetry::{
    counter_vec, float_counter_vec, float_gauge_vec, gauge, gauge_vec, histogram_vec, Readiness,
    TIME_BUCKETS,
};

use crate::{WorkerConfig, WorkerError};

/// `vla_worker_batch_compute_seconds{model, stage}`: compute time of one batch in the worker.
pub const BATCH_COMPUTE_SECONDS: &str = "vla_worker_batch_compute_seconds";
/// `vla_worker_batches_total{model, stage, outcome}`: batches answered, `ok` or an error code.
pub const BATCHES_TOTAL: &str = "vla_worker_batches_total";
/// `vla_worker_items_total{model, stage}`: items of the batches processed (per-item errors
/// included; they are also in [`ITEM_ERRORS_TOTAL`]).
pub const ITEMS_TOTAL: &str = "vla_worker_items_total";
/// `vla_worker_item_errors_total{model, stage, reason}`: items of processed batches answered
/// with their own error (beyond the contract).
pub const ITEM_ERRORS_TOTAL: &str = "vla_worker_item_errors_total";
/// `vla_worker_inflight_batches{model, stage}`: batches being computed now.
pub const INFLIGHT_BATCHES: &str = "vla_worker_inflight_batches";
/// `vla_worker_kernel_info{stage, precision, kernel}` = 1: the arithmetic the stage runs in.
pub const KERNEL_INFO: &str = "vla_worker_kernel_info";
/// `vla_worker_flop_total{model, stage}`: floating-point operations of the items answered with a
/// result, counted from the model config ([`vla_runtime::Work`]; a multiply-add is two). Its rate
/// over the rate of [`BATCH_COMPUTE_SECONDS`]'s sum is the stage's arithmetic rate while it
/// computes.
pub const FLOP_TOTAL: &str = "vla_worker_flop_total";
/// `vla_worker_flop_per_second_ceiling{model, stage, instruction}`: the arithmetic ceiling of
/// the stage's precision on this CPU, measured on the compute threads
/// ([`vla_runtime::arithmetic_ceiling`]) at start and again when idle, the highest reading;
/// absent where there is none (no AVX-512). The arithmetic rate over it is the share of the CPU
/// a stage gets, as `vla-mesh bench` prints.
pub const FLOP_CEILING: &str = "vla_worker_flop_per_second_ceiling";
/// `vla_worker_ceiling_measurements_total{model, stage}`: measurements of the ceiling taken (at
/// start, then when idle every [`WorkerConfig::ceiling_recheck`]).
pub const CEILING_MEASUREMENTS_TOTAL: &str = "vla_worker_ceiling_measurements_total";
/// `vla_worker_ready`: 1 once the model is loaded and the worker discoverable.
pub const READY: &str = "vla_worker_ready";

/// The `kernel` label of the f32 path: `avx512f_f32` where its products run on the packed
/// AVX-512F kernel, `faer_f32` where they run on faer.
pub fn f32_kernel_label() -> &'static str {
    match vla_runtime::f32_kernel() {
        "avx512f" => "avx512f_f32",
        _ => "faer_f32",
    }
}

/// The `kernel` label (and `WorkerInfo.kernel`) for a stage loaded in `precision` whose bf16
/// layers use `kernel`.
pub fn kernel_label(precision: Precision, kernel: Option<KernelKind>) -> &'static str {
    match (precision, kernel) {
        (Precision::F32, _) => f32_kernel_label(),
        (Precision::Bf16, Some(kind)) => kind.as_str(),
        (Precision::Bf16, None) => "unknown",
    }
}

/// The handles of one worker; cheap to clone (all clones record into the same series).
#[derive(Clone, Debug)]
pub struct WorkerMetrics {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    registry: Registry,
    model: String,
    stage: &'static str,
    compute: Histogram,
    /// `ok`, then one per [`ErrorCode::ALL`].
    batches: Vec<IntCounter>,
    items: IntCounter,
    /// One per [`ErrorCode::ALL`].
    item_errors: Vec<IntCounter>,
    inflight: IntGauge,
    flop: Counter,
    flop_ceiling: GaugeVec,
    ceiling_measurements: IntCounter,
    kernel_info: IntGaugeVec,
    ready: IntGauge,
    ready_tx: watch::Sender<bool>,
}

fn code_index(code: ErrorCode) -> usize {
    ErrorCode::ALL.iter().position(|c| *c == code).unwrap_or(0)
}

fn register_err(err: vla_telemetry::TelemetryError) -> WorkerError {
    WorkerError::Internal(format!("registering the worker's metrics: {err}"))
}

impl WorkerMetrics {
    /// Registers the catalog for `config`'s (model, stage) in `registry`, not ready yet.
    pub fn register(registry: &Registry, config: &WorkerConfig) -> Result<Self, WorkerError> {
        let (model, stage) = (config.model_id.as_str(), config.stage.as_str());
        let l = [model, stage];
        let compute = histogram_vec(
            registry,
            BATCH_COMPUTE_SECONDS,
            "Compute time of one batch inside the worker (validation included).",
            &["model", "stage"],
            &TIME_BUCKETS,
        )
        .map_err(register_err)?;
        let batches = counter_vec(
            registry,
            BATCHES_TOTAL,
            "Batches answered, by outcome (ok or the batch's error code).",
            &["model", "stage", "outcome"],
        )
        .map_err(register_err)?;
        let items = counter_vec(
            registry,
            ITEMS_TOTAL,
            "Items of the batches processed.",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let item_errors = counter_vec(
            registry,
            ITEM_ERRORS_TOTAL,
            "Items of processed batches answered with their own error, by its code.",
            &["model", "stage", "reason"],
        )
        .map_err(register_err)?;
        let inflight = gauge_vec(
            registry,
            INFLIGHT_BATCHES,
            "Batches being computed now.",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let flop = float_counter_vec(
            registry,
            FLOP_TOTAL,
            "Floating-point operations of the items answered with a result (a multiply-add is two).",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let flop_ceiling = float_gauge_vec(
            registry,
            FLOP_CEILING,
            "FLOP/s of the precision's instruction alone on the compute threads, the highest \
             measurement (at start, then when idle).",
            &["model", "stage", "instruction"],
        )
        .map_err(register_err)?;
        let ceiling_measurements = counter_vec(
            registry,
            CEILING_MEASUREMENTS_TOTAL,
            "Measurements of the arithmetic ceiling taken (at start, then when idle).",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let kernel_info = gauge_vec(
            registry,
            KERNEL_INFO,
            "1 for the precision and GEMM kernel the stage computes with.",
            &["stage", "precision", "kernel"],
        )
        .map_err(register_err)?;
        let ready = gauge(registry, READY, "1 once the model is loaded (as /readyz).")
            .map_err(register_err)?;
        let outcomes = std::iter::once("ok").chain(ErrorCode::ALL.iter().map(|c| c.as_str()));
        Ok(WorkerMetrics {
            inner: Arc::new(Inner {
                registry: registry.clone(),
                model: model.to_owned(),
                stage: config.stage.as_str(),
                compute: compute.with_label_values(&l),
                batches: outcomes
                    .map(|o| batches.with_label_values(&[model, stage, o]))
                    .collect(),
                items: items.with_label_values(&l),
                item_errors: ErrorCode::ALL
                    .iter()
                    .map(|c| item_errors.with_label_values(&[model, stage, c.as_str()]))
                    .collect(),
                inflight: inflight.with_label_values(&l),
                flop: flop.with_label_values(&l),
                flop_ceiling,
                ceiling_measurements: ceiling_measurements.with_label_values(&l),
                kernel_info,
                ready,
                ready_tx: watch::Sender::new(false),
            }),
        })
    }

    /// The registry the handles live in.
    pub fn registry(&self) -> &Registry {
        &self.inner.registry
    }

    /// Ready once the stage is loaded and discoverable, until shutdown begins (`/readyz`).
    pub fn readiness(&self) -> Readiness {
        Readiness::from_watch(self.inner.ready_tx.subscribe())
    }

    /// Whether the worker is ready now.
    pub fn is_ready(&self) -> bool {
        *self.inner.ready_tx.borrow()
    }

    /// Resolves once readiness equals `ready`; callers bound it with a timeout.
    pub async fn wait_for_readiness(&self, ready: bool) {
        let mut rx = self.inner.ready_tx.subscribe();
        let _ = rx.wait_for(|r| *r == ready).await;
    }

    /// The stage is loaded in `precision` with GEMM kernel `kernel`, its precision's ceiling here
    /// is `ceiling` (if the CPU has one), and it is being served.
    pub(crate) fn serving(&self, precision: Precision, kernel: &str, ceiling: Option<&Ceiling>) {
        let inner = &self.inner;
        inner
            .kernel_info
            .with_label_values(&[inner.stage, precision.as_str(), kernel])
            .set(1);
        if let Some(c) = ceiling {
            self.ceiling_measured(c);
        }
        self.set_ready(true);
    }

    /// A measurement of the arithmetic ceiling: the gauge keeps the highest so far, since a
    /// measurement that shares the cores with other work only ever reads low.
    pub(crate) fn ceiling_measured(&self, ceiling: &Ceiling) {
        let inner = &self.inner;
        let gauge = inner.flop_ceiling.with_label_values(&[
            &inner.model,
            inner.stage,
            ceiling.unit.instruction(),
        ]);
        let rate = ceiling.gflops * 1e9;
        if rate > gauge.get() {
            gauge.set(rate);
        }
        inner.ceiling_measurements.inc();
    }

    /// Shutdown began: not ready any more.
    pub(crate) fn stopping(&self) {
        self.set_ready(false);
    }

    fn set_ready(&self, ready: bool) {
        self.inner.ready.set(i64::from(ready));
        self.inner.ready_tx.send_replace(ready);
    }

    /// A batch starts computing; the guard marks its end.
    pub(crate) fn computing(&self) -> InflightGuard {
        self.inner.inflight.inc();
        InflightGuard(self.inner.inflight.clone())
    }

    /// A batch answered without being processed (refused in the callback, undecodable, failed
    /// as a whole, or panicked), with `code`.
    pub(crate) fn batch_refused(&self, code: ErrorCode) {
        if let Some(c) = self.inner.batches.get(1 + code_index(code)) {
            c.inc();
        }
    }

    /// Batches answered `code` without being processed, so far.
    pub(crate) fn refused_so_far(&self, code: ErrorCode) -> u64 {
        self.inner
            .batches
            .get(1 + code_index(code))
            .map_or(0, IntCounter::get)
    }

    /// Items of a batch were answered with results whose arithmetic was `flop` operations.
    pub(crate) fn computed_flop(&self, flop: f64) {
        if flop > 0.0 {
            self.inner.flop.inc_by(flop);
        }
    }

    /// A batch went through compute in `seconds`; `item_errors` are the codes of the items
    /// that failed alone, `whole` the batch-level error if the batch failed as a whole.
    pub(crate) fn batch_computed(
        &self,
        seconds: f64,
        items: usize,
        whole: Option<ErrorCode>,
        item_errors: impl IntoIterator<Item = ErrorCode>,
    ) {
        self.inner.compute.observe(seconds);
        if let Some(code) = whole {
            self.batch_refused(code);
            return;
        }
        if let Some(ok) = self.inner.batches.first() {
            ok.inc();
        }
        self.inner.items.inc_by(items as u64);
        for code in item_errors {
            if let Some(c) = self.inner.item_errors.get(code_index(code)) {
                c.inc();
            }
        }
    }
}

/// Decrements the in-flight gauge when dropped, whatever path the batch took.
pub(crate) struct InflightGuard(IntGauge);

impl Drop for InflightGuard {
    fn drop(&mut self) {
        self.0.dec();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vla_mesh_protocol::Stage;

    #[test]
    fn labels_name_the_f32_path_and_the_bf16_kernel() {
        assert_eq!(
            kernel_label(Precision::F32, None),
            format!("{}_f32", vla_runtime::f32_kernel())
        );
        assert_eq!(
            kernel_label(Precision::Bf16, Some(KernelKind::Portable)),
            "portable"
        );
        assert_eq!(
            kernel_label(Precision::Bf16, Some(KernelKind::Avx512Bf16)),
            "avx512_bf16"
        );
    }

    #[test]
    fn batches_count_by_outcome_and_readiness_follows_serving_and_stopping() {
        let registry = Registry::new();
        let config = WorkerConfig::new(Stage::Flow, "/m/tiny");
        let m = WorkerMetrics::register(&registry, &config).unwrap();
        assert!(!m.is_ready() && !m.readiness().is_ready());
        let ceiling = Ceiling {
            unit: vla_runtime::precision::Unit::F32Fma,
            threads: 2,
            gflops: 250.0,
        };
        m.serving(Precision::F32, f32_kernel_label(), Some(&ceiling));
        assert!(m.readiness().is_ready());
        let measured = m
            .inner
            .flop_ceiling
            .with_label_values(&["tiny", "flow", "VFMADD231PS"])
            .get();
        assert_eq!(measured, 250e9);
        // A later, lower reading (a busy host) leaves the highest; a higher one replaces it.
        let busy = Ceiling {
            gflops: 120.0,
            ..ceiling
        };
        m.ceiling_measured(&busy);
        let gauge = || {
            m.inner
                .flop_ceiling
                .with_label_values(&["tiny", "flow", "VFMADD231PS"])
                .get()
        };
        assert_eq!(gauge(), 250e9);
        m.ceiling_measured(&Ceiling {
            gflops: 300.0,
            ..ceiling
        });
        assert_eq!(gauge(), 300e9);
        assert_eq!(m.inner.ceiling_measurements.get(), 3);
        m.computed_flop(1.5e12);
        m.computed_flop(0.0);
        m.computed_flop(2.5e12);
        assert_eq!(m.inner.flop.get(), 4e12);
        {
            let _g = m.computing();
            assert_eq!(m.inner.inflight.get(), 1);
        }
        assert_eq!(m.inner.inflight.get(), 0);
        m.batch_computed(0.01, 3, None, [ErrorCode::InvalidRequest]);
        m.batch_computed(0.02, 2, Some(ErrorCode::DeadlineExceeded), []);
        m.batch_refused(ErrorCode::Overloaded);
        assert_eq!(m.inner.compute.get_sample_count(), 2);
        assert_eq!(m.inner.items.get(), 3);
        assert_eq!(m.inner.batches[0].get(), 1);
        let idx = |c| 1 + code_index(c);
        assert_eq!(m.inner.batches[idx(ErrorCode::DeadlineExceeded)].get(), 1);
        assert_eq!(m.inner.batches[idx(ErrorCode::Overloaded)].get(), 1);
        assert_eq!(
            m.inner.item_errors[code_index(ErrorCode::InvalidRequest)].get(),
            1
        );
        m.stopping();
        assert!(!m.is_ready());
        assert_eq!(m.inner.ready.get(), 0);
        // A second worker's catalog cannot share the registry: its names are taken.
        assert!(WorkerMetrics::register(&registry, &config).is_err());
    }
}
