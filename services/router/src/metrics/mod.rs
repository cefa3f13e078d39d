//! The router's metric catalog: every name, description, label set and bucket set in one place,
//! and the handles the router records through.
//!
//! Implements the router half of notes/metrics-contract.md (DESIGN.md §4). In: events from the
//! request path (a reply sent, an item refused at a stage, a batch popped, sent, answered,
//! failed or retried, a replica up or down). Out: a [`prometheus::Registry`] that a
//! [`vla_telemetry::Exporter`] serves, and [`MetricsSnapshot`] copies for tests and logs.
//!
//! Every label value is known at start-up (the served models, their stages, the outcome codes),
//! so every series is created then, at zero, and resolved once into a plain handle: recording is
//! one atomic operation, with no label hashing on the request path. A request for a model this
//! router does not serve is counted under `model=""` rather than the name it asked for, so a
//! robot cannot grow the number of series.
//!
//! With `RouterConfig::record_metrics` off, [`ModelMetrics`] and [`StageMetrics`] record
//! nothing (the overhead benchmark's baseline); the replica gauges and `vla_router_ready` are
//! still kept, since they change only on liveliness events and mirror `/readyz`.

mod snapshot;

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use prometheus::{Histogram, IntCounter, IntGauge, Registry};
use vla_mesh_protocol::{ErrorCode, Stage};
use vla_telemetry::{counter_vec, gauge, gauge_vec, histogram_vec, BATCH_BUCKETS, TIME_BUCKETS};

pub use snapshot::{MetricsSnapshot, StageSnapshot};

use crate::RouterError;

/// `vla_router_requests_total{model, outcome}`: replies sent, by outcome.
pub const REQUESTS_TOTAL: &str = "vla_router_requests_total";
/// `vla_router_request_duration_seconds{model}`: arrival to reply.
pub const REQUEST_DURATION_SECONDS: &str = "vla_router_request_duration_seconds";
/// `vla_router_deadline_misses_total{model}`: requests answered `deadline_exceeded`.
pub const DEADLINE_MISSES_TOTAL: &str = "vla_router_deadline_misses_total";
/// `vla_router_robot_limit_refusals_total{model}`: requests answered `overloaded` because their
/// robot had `max_requests_per_robot` in flight already (beyond the contract; also counted in
/// [`REQUESTS_TOTAL`]).
pub const ROBOT_LIMIT_REFUSALS_TOTAL: &str = "vla_router_robot_limit_refusals_total";
/// `vla_router_stage_queue_seconds{model, stage}`: time in the stage queue until the batch left.
pub const STAGE_QUEUE_SECONDS: &str = "vla_router_stage_queue_seconds";
/// `vla_router_stage_compute_seconds{model, stage}`: batch sent to batch reply.
pub const STAGE_COMPUTE_SECONDS: &str = "vla_router_stage_compute_seconds";
/// `vla_router_stage_batch_size{model, stage}`: items per batch sent.
pub const STAGE_BATCH_SIZE: &str = "vla_router_stage_batch_size";
/// `vla_router_stage_queue_depth{model, stage}`: items waiting in the stage queue now.
pub const STAGE_QUEUE_DEPTH: &str = "vla_router_stage_queue_depth";
/// `vla_router_stage_inflight_batches{model, stage}`: batches sent and not yet answered.
pub const STAGE_INFLIGHT_BATCHES: &str = "vla_router_stage_inflight_batches";
/// `vla_router_stage_rejections_total{model, stage, reason}`: items a stage answered with an
/// error, by its code.
pub const STAGE_REJECTIONS_TOTAL: &str = "vla_router_stage_rejections_total";
/// `vla_router_stage_retries_total{model, stage}`: failed batches sent again.
pub const STAGE_RETRIES_TOTAL: &str = "vla_router_stage_retries_total";
/// `vla_router_stage_failed_attempts_total{model, stage}`: batch attempts that failed as a whole
/// (beyond the contract; the retries' cause).
pub const STAGE_FAILED_ATTEMPTS_TOTAL: &str = "vla_router_stage_failed_attempts_total";
/// `vla_router_stage_refused_batches_total{model, stage}`: batches a worker refused as
/// `overloaded` (its own queue full) and the router put back in its queue; saturation, not a
/// failure, so counted apart from the failed attempts.
pub const STAGE_REFUSED_BATCHES_TOTAL: &str = "vla_router_stage_refused_batches_total";
/// `vla_router_stage_live_replicas{model, stage}`: replicas seen through liveliness.
pub const STAGE_LIVE_REPLICAS: &str = "vla_router_stage_live_replicas";
/// `vla_router_ready`: 1 when every stage of every served model has a live replica.
pub const READY: &str = "vla_router_ready";

/// The `model` label of requests for a model this router does not serve.
pub const UNSERVED_MODEL: &str = "";

/// `"ok"` then every error code: the `outcome` label values, in slot order.
fn outcome_index(error: Option<ErrorCode>) -> usize {
    match error {
        None => 0,
        Some(code) => 1 + code_index(code),
    }
}

fn code_index(code: ErrorCode) -> usize {
    ErrorCode::ALL.iter().position(|c| *c == code).unwrap_or(0)
}

/// The counters of one model's replies.
#[derive(Debug)]
pub struct ModelMetrics {
    record: bool,
    outcomes: Vec<IntCounter>,
    duration: Histogram,
    deadline_misses: IntCounter,
    robot_limit_refusals: IntCounter,
}

impl ModelMetrics {
    /// Counts one reply (`None` = ok) sent `elapsed` after the request arrived.
    pub fn reply(&self, error: Option<ErrorCode>, elapsed: Duration) {
        if !self.record {
            return;
        }
        if let Some(counter) = self.outcomes.get(outcome_index(error)) {
            counter.inc();
        }
        self.duration.observe(elapsed.as_secs_f64());
        if error == Some(ErrorCode::DeadlineExceeded) {
            self.deadline_misses.inc();
        }
    }

    /// A request was refused because its robot had its most requests in flight.
    pub fn robot_limit_refused(&self) {
        if self.record {
            self.robot_limit_refusals.inc();
        }
    }
}

/// The metrics of one (model, stage).
#[derive(Debug)]
pub struct StageMetrics {
    record: bool,
    queue_seconds: Histogram,
    compute_seconds: Histogram,
    batch_size: Histogram,
    queue_depth: IntGauge,
    inflight: IntGauge,
    rejections: Vec<IntCounter>,
    retries: IntCounter,
    failed_attempts: IntCounter,
    refused_batches: IntCounter,
    live_replicas: IntGauge,
}

impl StageMetrics {
    /// An item left the queue in a batch after waiting `waited`.
    pub fn dequeued(&self, waited: Duration) {
        if self.record {
            self.queue_seconds.observe(waited.as_secs_f64());
        }
    }

    /// The queue now holds `len` items.
    pub fn queue_depth(&self, len: usize) {
        if self.record {
            self.queue_depth.set(i64::try_from(len).unwrap_or(i64::MAX));
        }
    }

    /// A batch attempt of `items` items is being sent.
    pub fn batch_sent(&self, items: usize) {
        if self.record {
            self.batch_size.observe(items as f64);
            self.inflight.inc();
        }
    }

    /// The attempt begun by [`Self::batch_sent`] ended; `replied` is the time to the worker's
    /// reply when one came.
    pub fn batch_ended(&self, replied: Option<Duration>) {
        if !self.record {
            return;
        }
        self.inflight.dec();
        if let Some(took) = replied {
            self.compute_seconds.observe(took.as_secs_f64());
        }
    }

    /// A batch attempt failed as a whole.
    pub fn batch_failed(&self) {
        if self.record {
            self.failed_attempts.inc();
        }
    }

    /// A failed batch is sent again (to another replica, or back to the queue).
    pub fn batch_retried(&self) {
        if self.record {
            self.retries.inc();
        }
    }

    /// A worker refused a batch as overloaded; the batch went back to the queue.
    pub fn batch_refused(&self) {
        if self.record {
            self.refused_batches.inc();
        }
    }

    /// An item was answered with `code` at this stage.
    pub fn rejected(&self, code: ErrorCode) {
        if self.record {
            if let Some(counter) = self.rejections.get(code_index(code)) {
                counter.inc();
            }
        }
    }

    /// The live replica gauge, handed to the replica set.
    pub(crate) fn live_replicas(&self) -> IntGauge {
        self.live_replicas.clone()
    }
}

/// Every handle of one router, built and registered at start-up.
#[derive(Debug)]
pub struct RouterMetrics {
    registry: Registry,
    models: HashMap<String, Arc<ModelMetrics>>,
    unserved: Arc<ModelMetrics>,
    stages: Vec<(String, Stage, Arc<StageMetrics>)>,
    ready: IntGauge,
}

fn register_err(err: vla_telemetry::TelemetryError) -> RouterError {
    RouterError::Internal(format!("registering the router's metrics: {err}"))
}

impl RouterMetrics {
    /// Registers the catalog in a fresh registry, with one series set per served model and per
    /// (model, stage) in `stages`.
    pub fn new(stages: &[(String, Stage)], record: bool) -> Result<RouterMetrics, RouterError> {
        let registry = vla_telemetry::registry();
        let r = &registry;
        let requests = counter_vec(
            r,
            REQUESTS_TOTAL,
            "Replies sent, by outcome.",
            &["model", "outcome"],
        )
        .map_err(register_err)?;
        let duration = histogram_vec(
            r,
            REQUEST_DURATION_SECONDS,
            "Time from a request's arrival to its reply.",
            &["model"],
            &TIME_BUCKETS,
        )
        .map_err(register_err)?;
        let misses = counter_vec(
            r,
            DEADLINE_MISSES_TOTAL,
            "Requests answered deadline_exceeded.",
            &["model"],
        )
        .map_err(register_err)?;
        let robot_limit = counter_vec(
            r,
            ROBOT_LIMIT_REFUSALS_TOTAL,
            "Requests answered overloaded because their robot had its most requests in flight.",
            &["model"],
        )
        .map_err(register_err)?;
        let queue_seconds = histogram_vec(
            r,
            STAGE_QUEUE_SECONDS,
            "Time an item waited in the stage queue until its batch left.",
            &["model", "stage"],
            &TIME_BUCKETS,
        )
        .map_err(register_err)?;
        let compute_seconds = histogram_vec(
            r,
            STAGE_COMPUTE_SECONDS,
            "Time from a batch sent to its reply, as the router sees it.",
            &["model", "stage"],
            &TIME_BUCKETS,
        )
        .map_err(register_err)?;
        let batch_size = histogram_vec(
            r,
            STAGE_BATCH_SIZE,
            "Items per batch sent (a retry counts again).",
            &["model", "stage"],
            &BATCH_BUCKETS,
        )
        .map_err(register_err)?;
        let queue_depth = gauge_vec(
            r,
            STAGE_QUEUE_DEPTH,
            "Items waiting in the stage queue now.",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let inflight = gauge_vec(
            r,
            STAGE_INFLIGHT_BATCHES,
            "Batches sent and not yet answered.",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let rejections = counter_vec(
            r,
            STAGE_REJECTIONS_TOTAL,
            "Items a stage answered with an error, by its code.",
            &["model", "stage", "reason"],
        )
        .map_err(register_err)?;
        let retries = counter_vec(
            r,
            STAGE_RETRIES_TOTAL,
            "Failed batches sent again.",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let failed = counter_vec(
            r,
            STAGE_FAILED_ATTEMPTS_TOTAL,
            "Batch attempts that failed as a whole (vanished, silent, error or bad reply).",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let refused = counter_vec(
            r,
            STAGE_REFUSED_BATCHES_TOTAL,
            "Batches a worker refused as overloaded (its queue was full), put back in the queue.",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let live = gauge_vec(
            r,
            STAGE_LIVE_REPLICAS,
            "Replicas the router sees through liveliness.",
            &["model", "stage"],
        )
        .map_err(register_err)?;
        let ready = gauge(
            r,
            READY,
            "1 when every stage of every served model has a live replica (as /readyz).",
        )
        .map_err(register_err)?;

        let model_metrics = |model: &str| {
            let outcomes = std::iter::once("ok")
                .chain(ErrorCode::ALL.iter().map(|c| c.as_str()))
                .map(|outcome| requests.with_label_values(&[model, outcome]))
                .collect();
            Arc::new(ModelMetrics {
                record,
                outcomes,
                duration: duration.with_label_values(&[model]),
                deadline_misses: misses.with_label_values(&[model]),
                robot_limit_refusals: robot_limit.with_label_values(&[model]),
            })
        };
        let mut models = HashMap::new();
        let mut per_stage = Vec::with_capacity(stages.len());
        for (model, stage) in stages {
            models
                .entry(model.clone())
                .or_insert_with(|| model_metrics(model));
            let l = [model.as_str(), stage.as_str()];
            let metrics = StageMetrics {
                record,
                queue_seconds: queue_seconds.with_label_values(&l),
                compute_seconds: compute_seconds.with_label_values(&l),
                batch_size: batch_size.with_label_values(&l),
                queue_depth: queue_depth.with_label_values(&l),
                inflight: inflight.with_label_values(&l),
                rejections: ErrorCode::ALL
                    .iter()
                    .map(|c| rejections.with_label_values(&[model, stage.as_str(), c.as_str()]))
                    .collect(),
                retries: retries.with_label_values(&l),
                failed_attempts: failed.with_label_values(&l),
                refused_batches: refused.with_label_values(&l),
                live_replicas: live.with_label_values(&l),
            };
            per_stage.push((model.clone(), *stage, Arc::new(metrics)));
        }
        Ok(RouterMetrics {
            unserved: model_metrics(UNSERVED_MODEL),
            registry,
            models,
            stages: per_stage,
            ready,
        })
    }

    /// The registry to serve.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// The reply counters of `model` (the shared unserved-model set for any other name).
    pub fn model(&self, model: &str) -> Arc<ModelMetrics> {
        Arc::clone(self.models.get(model).unwrap_or(&self.unserved))
    }

    /// The metrics of (model, stage), if it is served.
    pub fn stage(&self, model: &str, stage: Stage) -> Option<Arc<StageMetrics>> {
        self.stages
            .iter()
            .find(|(m, s, _)| m == model && *s == stage)
            .map(|(_, _, metrics)| Arc::clone(metrics))
    }

    /// The `vla_router_ready` gauge, handed to the replica set.
    pub(crate) fn ready_gauge(&self) -> IntGauge {
        self.ready.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn served() -> Vec<(String, Stage)> {
        vec![("m".to_owned(), Stage::Llm), ("m".to_owned(), Stage::Flow)]
    }

    #[test]
    fn every_series_exists_at_zero_from_the_start() {
        let m = RouterMetrics::new(&served(), true).unwrap();
        let families = m.registry().gather();
        let count = |name: &str| {
            families
                .iter()
                .find(|f| f.name() == name)
                .map_or(0, |f| f.get_metric().len())
        };
        // ok + six codes, for the served model and for unserved names.
        assert_eq!(count(REQUESTS_TOTAL), 2 * 7);
        assert_eq!(count(STAGE_REJECTIONS_TOTAL), 2 * 6);
        assert_eq!(count(STAGE_LIVE_REPLICAS), 2);
        assert_eq!(count(READY), 1);
        assert!(m.stage("m", Stage::Vision).is_none());
    }

    #[test]
    fn recording_off_leaves_every_counter_at_zero() {
        let m = RouterMetrics::new(&served(), false).unwrap();
        m.model("m").reply(None, Duration::from_millis(3));
        let flow = m.stage("m", Stage::Flow).unwrap();
        flow.batch_sent(4);
        flow.rejected(ErrorCode::Overloaded);
        let s = m.snapshot();
        assert_eq!(s.replies("ok"), 0);
        assert_eq!(s.stage(Stage::Flow), StageSnapshot::default());
    }
}
