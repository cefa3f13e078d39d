//! The vla-mesh router: the robots' entry point, serving one fleet.
//!
//! DESIGN.md §3 ("The mesh") and mesh.md: robots send `InferRequest` frames as Zenoh `get` queries
//! on `vla/<fleet>/infer/<model>`; the router validates each one, admits it against bounded
//! per-stage queues and its deadline, batches each stage across robots, pipelines the stages,
//! balances batches over the worker replicas it discovers from liveliness tokens, retries a batch
//! whose worker failed or vanished on another replica while the deadline allows, and answers every
//! request exactly once with an `InferReply` frame: actions plus per-stage timings, or a typed
//! error (`invalid_request`, `unknown_model`, `overloaded`, `unavailable`, `deadline_exceeded`,
//! `internal`). It computes nothing itself and never opens model weights.
//!
//! One router serves any mix of model families side by side, each `--model` folder recognised
//! by its files ([`model::ModelSpec::from_dir`]) and every family going through the same
//! admission, batching, deadlines, replica choice and retries:
//! - **Foundry-VLA**: pipeline `[vision, llm, flow]`; the reply's `actions` `[T, A]` are
//!   normalised, in the space of the request's `past_actions` (the robot un-normalises).
//! - **VAT**: pipeline `[vat]` (the whole model in one stage); the request carries `images`
//!   `[cameras, 3, S, S]` plus a `task_id` or an `instruction`, and the reply's `actions`
//!   `[chunk, 7]` are **un-normalised** dataset-unit actions, what the authors' `VATModel`
//!   returns (gripper still ≈0 close / ≈1 open; the LIBERO client applies `−sign(2g − 1)`).
//!
//! The parts, in request order:
//! - [`validation`]: a decoded request → a [`validation::ValidRequest`], checked against the
//!   served model's [`model::ModelSpec`] (pipeline, stage inputs/outputs, geometry);
//! - [`admission`]: the pure bounded, deadline-aware queue in front of each stage;
//! - `batcher`: one loop per (model, stage): max batch size, max queue delay, replica room;
//! - [`replicas`]: liveliness discovery, least-outstanding-work choice, leases;
//! - `dispatch`: one batch to one replica, failover and retries, per-item fan-out;
//! - `server`: the queryable and the per-request responder (deadline timer, one reply);
//! - `robot_limit`: how many of one robot's requests are handled at once, so a runaway robot
//!   cannot fill the fleet's queues;
//! - [`metrics`]: the metric catalog (notes/metrics-contract.md) and its handles, registered in
//!   the router's own registry ([`RouterHandle::registry`]), with readiness
//!   ([`RouterHandle::readiness`]: a live replica for every stage of every served model) for
//!   `/readyz`;
//! - [`client`]: the robot side, for simulated fleets and tests.
//!
//! Entry points: [`run`] (serve until a shutdown future resolves) and [`start`] (serve in the
//! background and get a [`RouterHandle`], for in-process tests).
//!
//! Semantics chosen where the design leaves room:
//! - A request is admitted only if every stage of its pipeline has a live replica; otherwise it is
//!   answered `unavailable` at once.
//! - When the last replica of a stage vanishes, requests queued for that stage are answered
//!   `unavailable` at once rather than held in case a replica returns: a robot should fall back
//!   now, not after its deadline. Batches in flight on a vanished replica are retried on another
//!   one when there is one.
//! - A request whose time left is shorter than the fastest its remaining stages answered
//!   lately (the fastest of each stage's last 16 batches, summed) is answered
//!   `deadline_exceeded` before the next stage, rather than computed and then missed: the robot
//!   hears at once, and the workers spend nothing on it.
//! - A full queue answers `overloaded` immediately; that includes a later stage's queue, which can
//!   refuse a request that already passed earlier stages (each stage's queue is bounded on its
//!   own).
//! - A worker's own `overloaded` (its queue is full, typically with other routers' batches) is not
//!   passed on: the batch goes back to the head of the stage queue and that replica rests for a
//!   few milliseconds, doubling while it keeps refusing, until a batch there returns.
//! - Noise: a request with neither a `noise` tensor nor a `noise_seed` gets a fresh random seed;
//!   the flow stage's items always carry the seed. VAT draws no noise and gets none.
//! - VAT tasks: an `instruction` is resolved to its id by the router (exact match in the
//!   suite's table); the id travels in the batch item, and the vat worker checks it again.

#![deny(missing_docs)]

pub mod admission;
mod batcher;
pub mod client;
mod dispatch;
pub mod metrics;
pub mod model;
pub mod replicas;
mod robot_limit;
mod server;
pub mod validation;

use std::collections::HashMap;
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{watch, Notify, Semaphore};
use tokio::task::JoinSet;
use vla_mesh_protocol::{keys, ErrorBody, ErrorCode, Limits, ProtocolError, Stage};
use zenoh::Session;

use crate::batcher::{BatchSettings, StageContext, StageQueue};
use crate::dispatch::Dispatcher;
use crate::metrics::{MetricsSnapshot, RouterMetrics};
use crate::model::ModelSpec;
use crate::replicas::ReplicaSet;
use crate::robot_limit::RobotLimit;
use crate::server::{ServedPipeline, Shared};

/// One model to serve: the id robots use and the model folder its config is read from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServedModel {
    /// The model id (`vla/<fleet>/infer/<id>`); must be a valid key chunk.
    pub id: String,
    /// The model folder (only its configuration files are read).
    pub dir: PathBuf,
}

/// Everything the router is configured with.
#[derive(Debug, Clone, PartialEq)]
pub struct RouterConfig {
    /// The fleet served (default `"default"`).
    pub fleet: String,
    /// This router's id, announced in its liveliness token (default `router-<random>`).
    pub router_id: String,
    /// The models served.
    pub models: Vec<ServedModel>,
    /// Most items per stage batch (default 8); a replica's capacity can lower it.
    pub max_batch: usize,
    /// Longest a queued item waits for companions before a partial batch leaves (default 5 ms).
    pub max_queue_delay: Duration,
    /// Items each stage queue holds before answering `overloaded` (default 64).
    pub queue_capacity: usize,
    /// Frame limits for requests and worker replies.
    pub limits: Limits,
    /// Deadline budget for requests whose `timeout_ms` is 0 (default 1 s).
    pub default_timeout: Duration,
    /// Most attempts per batch, first send included (default 3).
    pub max_attempts: u32,
    /// Most requests being handled at once, queued or not (default 1024); beyond it a request is
    /// answered `overloaded` before its payload is decoded.
    pub max_requests: usize,
    /// Most requests of one robot id being handled at once (default
    /// [`DEFAULT_MAX_REQUESTS_PER_ROBOT`]); beyond it that robot's request is answered
    /// `overloaded`, and other robots keep their share of the queues.
    pub max_requests_per_robot: usize,
    /// Whether requests and batches are recorded in the metrics (default true). Off only to
    /// measure what recording costs; replica gauges and readiness are kept either way.
    pub record_metrics: bool,
}

/// [`RouterConfig::max_requests_per_robot`]'s default. A robot that waits for each plan has one
/// request in flight, two when it asks for the next chunk while executing the last; four leaves
/// room for that.
pub const DEFAULT_MAX_REQUESTS_PER_ROBOT: usize = 4;

impl RouterConfig {
    /// The defaults, serving `models`.
    pub fn new(models: Vec<ServedModel>) -> Self {
        RouterConfig {
            fleet: "default".to_owned(),
            router_id: format!("router-{:08x}", rand::random::<u32>()),
            models,
            max_batch: 8,
            max_queue_delay: Duration::from_millis(5),
            queue_capacity: 64,
            limits: Limits::default(),
            default_timeout: Duration::from_secs(1),
            max_attempts: 3,
            max_requests: 1024,
            max_requests_per_robot: DEFAULT_MAX_REQUESTS_PER_ROBOT,
            record_metrics: true,
        }
    }

    fn check(&self) -> Result<(), RouterError> {
        keys::validate_chunk("fleet", &self.fleet)?;
        keys::validate_chunk("router id", &self.router_id)?;
        let positive = [
            ("max_batch", self.max_batch),
            ("queue_capacity", self.queue_capacity),
            ("max_requests", self.max_requests),
            ("max_requests_per_robot", self.max_requests_per_robot),
            ("max_attempts", self.max_attempts as usize),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(RouterError::InvalidConfig {
                    field,
                    message: "must be at least 1, got 0".to_owned(),
                });
            }
        }
        if self.default_timeout.is_zero() {
            return Err(RouterError::InvalidConfig {
                field: "default_timeout",
                message: "must be positive".to_owned(),
            });
        }
        if self.models.is_empty() {
            return Err(RouterError::NoModels);
        }
        Ok(())
    }
}

/// Everything that can go wrong in the router: at start-up (the first group) and per request
/// (the second group, each mapped to a wire [`ErrorCode`] by [`RouterError::code`]).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RouterError {
    /// No model was configured.
    #[error("no models to serve: configure at least one")]
    NoModels,
    /// Two served models share an id.
    #[error("model id {id:?} is configured twice")]
    DuplicateModel {
        /// The id.
        id: String,
    },
    /// A model folder's configuration could not be read.
    #[error("model {id:?} at {}: {source}", dir.display())]
    ModelConfig {
        /// The model id.
        id: String,
        /// The folder.
        dir: PathBuf,
        /// The runtime's reason (boxed: it is large, and this error is rare).
        #[source]
        source: Box<vla_runtime::RuntimeError>,
    },
    /// A model folder is of a family the router cannot serve.
    #[error("model {id:?} at {}: cannot serve it: {reason}", dir.display())]
    UnsupportedModel {
        /// The model id.
        id: String,
        /// The folder.
        dir: PathBuf,
        /// Why.
        reason: &'static str,
    },
    /// A configuration value is out of range.
    #[error("router config `{field}`: {message}")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A fleet, router or model id is not a valid key chunk.
    #[error("{0}")]
    Key(ProtocolError),
    /// Zenoh refused a declaration.
    #[error("zenoh: could not {action}: {message}")]
    Zenoh {
        /// What was being declared.
        action: &'static str,
        /// Zenoh's reason.
        message: String,
    },

    /// A request frame did not decode (bad magic, version, kind, limits, layout).
    #[error("malformed request frame: {0}")]
    Frame(ProtocolError),
    /// A request tensor is missing, misshapen, of the wrong dtype or holds bad values.
    #[error("tensor {tensor:?}: expected {expected}, got {actual}")]
    InvalidTensor {
        /// The tensor name.
        tensor: String,
        /// What the model expects.
        expected: String,
        /// What the request had.
        actual: String,
    },
    /// A request field (or the query's key) is wrong.
    #[error("{field}: expected {expected}, got {actual:?}")]
    InvalidField {
        /// The field.
        field: &'static str,
        /// What is expected.
        expected: String,
        /// What was given.
        actual: String,
    },
    /// The body's `model` differs from the key's.
    #[error("the request body names model {body:?} but was sent on the key of model {key:?}")]
    ModelMismatch {
        /// The model of the key.
        key: String,
        /// The model of the body.
        body: String,
    },
    /// The key names a model this router does not serve.
    #[error("unknown model {model:?}; this router serves: {served}")]
    UnknownModel {
        /// The model asked for.
        model: String,
        /// The models served, comma-separated.
        served: String,
    },
    /// A bounded queue or limit is full.
    #[error("{what} is full ({limit} requests); back off and retry later")]
    Overloaded {
        /// Which queue or limit.
        what: String,
        /// Its size.
        limit: usize,
    },
    /// The deadline passed before the actions were ready.
    #[error("the deadline ({timeout_ms} ms after arrival) passed before the actions were ready")]
    DeadlineExceeded {
        /// The request's budget.
        timeout_ms: u64,
    },
    /// The time left before the deadline is shorter than the fastest the remaining stages
    /// answered lately, so the request is refused before they compute for it.
    #[error(
        "the deadline leaves {left_ms} ms, and the stages from {stage} on answered no faster \
         than {needed_ms} ms lately; refused before computing"
    )]
    DeadlineUnreachable {
        /// The first stage the request has not been through.
        stage: Stage,
        /// Time left before the deadline.
        left_ms: u64,
        /// The sum of those stages' fastest recent answers.
        needed_ms: u64,
    },
    /// The router is stopping.
    #[error("the router is shutting down")]
    ShuttingDown,
    /// A bug or unexpected failure inside the router.
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<ProtocolError> for RouterError {
    fn from(err: ProtocolError) -> Self {
        RouterError::Key(err)
    }
}

impl RouterError {
    /// The wire error code a robot sees for this error.
    pub fn code(&self) -> ErrorCode {
        match self {
            RouterError::Frame(_)
            | RouterError::InvalidTensor { .. }
            | RouterError::InvalidField { .. }
            | RouterError::ModelMismatch { .. } => ErrorCode::InvalidRequest,
            RouterError::UnknownModel { .. } => ErrorCode::UnknownModel,
            RouterError::Overloaded { .. } => ErrorCode::Overloaded,
            RouterError::ShuttingDown => ErrorCode::Unavailable,
            RouterError::DeadlineExceeded { .. } | RouterError::DeadlineUnreachable { .. } => {
                ErrorCode::DeadlineExceeded
            }
            _ => ErrorCode::Internal,
        }
    }

    /// The error as it goes on the wire.
    pub fn body(&self) -> ErrorBody {
        ErrorBody::new(self.code(), self.to_string())
    }
}

fn zenoh_err(action: &'static str) -> impl FnOnce(zenoh::Error) -> RouterError {
    move |err| RouterError::Zenoh {
        action,
        message: err.to_string(),
    }
}

/// A running router; stop it with [`RouterHandle::shutdown`] (dropping it stops it too).
pub struct RouterHandle {
    shutdown: watch::Sender<bool>,
    tasks: JoinSet<()>,
    shared: Arc<Shared>,
    _token: zenoh::liveliness::LivelinessToken,
}

impl RouterHandle {
    /// Live replicas of (model, stage) the router knows of.
    pub fn replica_count(&self, model: &str, stage: Stage) -> usize {
        self.shared.replicas.count(model, stage)
    }

    /// Resolves once the router knows at least `n` live replicas of (model, stage); returns
    /// immediately for a (model, stage) it does not serve. Callers bound it with a timeout.
    pub async fn wait_for_replicas(&self, model: &str, stage: Stage, n: usize) {
        if let Some(mut count) = self.shared.replicas.watch_count(model, stage) {
            let _ = count.wait_for(|c| *c >= n).await;
        }
    }

    /// A copy of the router's counters (zeros while `record_metrics` is off).
    pub fn metrics(&self) -> MetricsSnapshot {
        self.shared.metrics.snapshot()
    }

    /// The registry holding the router's metrics, to hand to a [`vla_telemetry::Exporter`].
    pub fn registry(&self) -> prometheus::Registry {
        self.shared.metrics.registry().clone()
    }

    /// Ready while every stage of every served model has a live replica (`/readyz`).
    pub fn readiness(&self) -> vla_telemetry::Readiness {
        vla_telemetry::Readiness::from_watch(self.shared.replicas.watch_ready())
    }

    /// Whether every stage of every served model has a live replica now.
    pub fn is_ready(&self) -> bool {
        self.shared.replicas.is_ready()
    }

    /// Resolves once readiness equals `ready`; callers bound it with a timeout.
    pub async fn wait_for_readiness(&self, ready: bool) {
        let mut rx = self.shared.replicas.watch_ready();
        let _ = rx.wait_for(|r| *r == ready).await;
    }

    /// Stops taking queries, answers every request still being handled (`unavailable`), and
    /// waits up to two seconds for those answers to go out.
    pub async fn shutdown(mut self) -> Result<(), RouterError> {
        self.shutdown.send_replace(true);
        while self.tasks.join_next().await.is_some() {}
        let all = u32::try_from(self.shared.max_requests).unwrap_or(u32::MAX);
        let drained = tokio::time::timeout(
            Duration::from_secs(2),
            self.shared.requests.acquire_many(all),
        )
        .await;
        if drained.is_err() {
            tracing::warn!("some requests were still being answered at shutdown");
        }
        Ok(())
    }
}

impl Drop for RouterHandle {
    fn drop(&mut self) {
        self.shutdown.send_replace(true);
    }
}

/// Starts the router on an open session and returns once it serves.
///
/// Reads every model's configuration, subscribes to worker liveliness (with history), starts one
/// batcher per (model, stage), declares the inference queryable on `vla/<fleet>/infer/*` and
/// finally the router's liveliness token, so a peer that sees the token can send requests.
pub async fn start(session: Session, config: RouterConfig) -> Result<RouterHandle, RouterError> {
    config.check()?;
    let mut specs: Vec<ModelSpec> = Vec::with_capacity(config.models.len());
    for served in &config.models {
        keys::validate_chunk("model", &served.id)?;
        if specs.iter().any(|s| s.id == served.id) {
            return Err(RouterError::DuplicateModel {
                id: served.id.clone(),
            });
        }
        specs.push(ModelSpec::from_dir(&served.id, &served.dir)?);
    }

    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let mut wakes = Vec::new();
    for spec in &specs {
        for stage in &spec.stages {
            wakes.push((spec.id.clone(), stage.stage, Arc::new(Notify::new())));
        }
    }
    let served: Vec<(String, Stage)> = wakes.iter().map(|(m, s, _)| (m.clone(), *s)).collect();
    let metrics = Arc::new(RouterMetrics::new(&served, config.record_metrics)?);
    let replicas = Arc::new(ReplicaSet::new(
        &config.fleet,
        wakes.iter().map(|(m, s, w)| (m.clone(), *s, Arc::clone(w))),
    ));
    let stage_metrics = |model: &str, stage: Stage| {
        metrics.stage(model, stage).ok_or_else(|| {
            RouterError::Internal(format!("no metrics for the {stage} stage of {model:?}"))
        })
    };
    for (model, stage) in &served {
        replicas.track_live(model, *stage, stage_metrics(model, *stage)?.live_replicas());
    }
    replicas.track_ready(metrics.ready_gauge());
    let dispatcher = Arc::new(Dispatcher::new(
        session.clone(),
        config.limits.clone(),
        config.max_attempts,
    ));
    let settings = BatchSettings {
        max_batch: config.max_batch,
        max_delay: config.max_queue_delay,
        max_bytes: config
            .limits
            .max_frame_bytes
            .saturating_sub(config.limits.max_header_bytes + vla_mesh_protocol::PREFIX_LEN),
    };

    let mut tasks = JoinSet::new();
    let subscriber = session
        .liveliness()
        .declare_subscriber(keys::all_workers(&config.fleet)?)
        .history(true)
        .await
        .map_err(zenoh_err("subscribe to worker liveliness"))?;
    tasks.spawn(replicas::watch_workers(
        subscriber,
        Arc::clone(&replicas),
        shutdown_rx.clone(),
    ));

    let mut wakes = wakes.into_iter();
    let mut models = HashMap::new();
    for spec in specs {
        let mut queues = Vec::with_capacity(spec.stages.len());
        let mut per_stage = Vec::with_capacity(spec.stages.len());
        for stage in &spec.stages {
            let Some((_, _, wake)) = wakes.next() else {
                return Err(RouterError::Internal("stage wake-ups out of step".into()));
            };
            let m = stage_metrics(&spec.id, stage.stage)?;
            let queue = Arc::new(StageQueue::new(
                config.queue_capacity,
                Arc::clone(&wake),
                Arc::clone(&m),
            ));
            let ctx = Arc::new(StageContext {
                model: spec.id.clone(),
                spec: stage.clone(),
                queue: Arc::clone(&queue),
                wake,
                replicas: Arc::clone(&replicas),
                dispatcher: Arc::clone(&dispatcher),
                settings,
                metrics: Arc::clone(&m),
            });
            tasks.spawn(batcher::run_batcher(ctx, shutdown_rx.clone()));
            queues.push(queue);
            per_stage.push(m);
        }
        let pipeline = ServedPipeline {
            spec,
            queues,
            stage_metrics: per_stage,
        };
        models.insert(pipeline.spec.id.clone(), Arc::new(pipeline));
    }

    let shared = Arc::new(Shared {
        models,
        replicas,
        metrics,
        limits: config.limits.clone(),
        default_timeout: config.default_timeout,
        requests: Arc::new(Semaphore::new(config.max_requests)),
        max_requests: config.max_requests,
        robots: RobotLimit::new(config.max_requests_per_robot),
        shutdown: shutdown_rx,
    });
    let queryable = session
        .declare_queryable(keys::infer_all(&config.fleet)?)
        .await
        .map_err(zenoh_err("declare the inference queryable"))?;
    tasks.spawn(server::serve(queryable, Arc::clone(&shared)));
    let token = session
        .liveliness()
        .declare_token(keys::router_liveliness(&config.fleet, &config.router_id)?)
        .await
        .map_err(zenoh_err("declare the router's liveliness token"))?;
    tracing::info!(
        fleet = %config.fleet, router = %config.router_id,
        models = ?config.models.iter().map(|m| m.id.as_str()).collect::<Vec<_>>(),
        "router serving"
    );
    Ok(RouterHandle {
        shutdown: shutdown_tx,
        tasks,
        shared,
        _token: token,
    })
}

/// Serves until `shutdown` resolves, then stops cleanly.
pub async fn run(
    session: Session,
    config: RouterConfig,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RouterError> {
    let handle = start(session, config).await?;
    shutdown.await;
    handle.shutdown().await
}
