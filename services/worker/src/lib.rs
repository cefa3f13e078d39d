//! vla-mesh stage workers: one model stage (Foundry-VLA's vision, llm or flow, or the whole VAT
//! model as the single `vat` stage) served as a Zenoh queryable, runnable as its own process with
//! any number of replicas (DESIGN.md §3, "The mesh"; the stage contracts of notes/mesh.md and
//! [`stages`]).
//!
//! A worker loads only its own stage's weights from a model folder, declares
//!
//! - a queryable on [`keys::stage`] (`vla/<fleet>/stage/<stage>/<model>/<worker_id>`) that takes
//!   one `StageBatchRequest` frame per query and answers it exactly once;
//! - a queryable on [`keys::worker_info`] that answers any query with a `WorkerInfo` frame;
//! - a liveliness token [`WorkerToken`]
//!   (`vla/<fleet>/live/worker/<stage>/<model>/<worker_id>/<max_batch>`), declared after the
//!   stage queryable, so whoever sees the token can query at once;
//!
//! and serves until its shutdown future resolves. It never depends on the router; the router
//! discovers it from the token alone.
//!
//! # The reply contract (for the router)
//!
//! Every query on the stage key gets exactly one reply, on the worker's own stage key:
//!
//! 1. **`query.reply` with a `StageBatchReply` frame** whenever the request decoded as a
//!    `StageBatchRequest`. `batch_id` is the request's, `items` has one [`ItemResult`] per
//!    request item in the same order, and the frame carries `"<i>/<name>"` tensors for the items
//!    that succeeded only. An item fails alone (its `error` is set, its tensors are absent) when
//!    its tensors are missing, unexpected, misshapen, of a wrong dtype or not finite, or when the
//!    runtime rejects it. A failure of the whole batch puts the same [`ErrorBody`] on every item:
//!    - a batch for another stage, or with more items than `max_batch`, or whose tensor names
//!      are not `"<item index>/<name>"` for an item of the batch: `invalid_request`;
//!    - a batch for a model this worker has not loaded: `unknown_model`;
//!    - a batch that waited in the worker's queue longer than its `budget_ms`:
//!      `deadline_exceeded`, never computed (so a `budget_ms` of 0 is always exceeded);
//!    - a compute failure that is not the items' fault (a panic in the runtime): `internal`.
//!
//!    When a batch of several items fails in the runtime, the worker recomputes its items one by
//!    one, so only the items that fail alone get an error. Results do not depend on batch
//!    composition: each item's tensors are bitwise those of the in-process model.
//!    `compute_ms` is the worker's time for the whole batch (validation included).
//! 2. **`query.reply_err` whose payload is a `StageBatchReply` frame with `batch_id` 0,
//!    `compute_ms` 0 and exactly one item, `{request_id: 0, error: Some(ErrorBody)}`**, when the
//!    worker did not (or could not) look inside the request:
//!    - the payload is not a decodable `StageBatchRequest` frame (garbage, bad magic, another
//!      wire version, another message kind, a frame over the [`Limits`]): `invalid_request`;
//!    - the worker's own queue is full: `overloaded`, sent at once from Zenoh's callback;
//!    - the worker is shutting down and had not started the batch: `unavailable`.
//!
//!    So `reply_err` always means "nothing of this batch was computed; apply the code to every
//!    item", and the router may retry `overloaded` and `unavailable` on another replica.
//!
//! # Capacity, queue and batch size
//!
//! [`WorkerConfig::capacity`] is how many batches compute at once (default 1);
//! [`WorkerConfig::queue_depth`] how many more may wait in the worker's own bounded queue (default
//! 16) before new ones are answered `overloaded`; [`WorkerConfig::max_batch`] the most items one
//! batch may hold. The liveliness token's and `WorkerInfo`'s `capacity` field is, as the protocol
//! defines it, the most items per batch: that is `max_batch`, not `capacity`.
//!
//! A router keeps at most the token's capacity in items outstanding at a replica, which under
//! light batching is that many one-item batches. The default queue holds them all, so one router
//! never meets `overloaded` from a worker it has room on. (With a queue of 8 it did: after an LLM
//! replica died, its survivor answered the router's extra one-item batches `overloaded`.) A smaller
//! `capacity + queue_depth` than `max_batch` is allowed, and logged at start.
//!
//! # Modules
//!
//! - [`stages`]: the [`stages::Stage`] trait and its implementations (vision, llm, flow, vat);
//!   adding a stage is one file there plus one line in [`start`].
//! - `worker` owns the Zenoh side: the queryables, the liveliness token, the serving loop.
//! - `batch` is the bounded queue between Zenoh's callback and the serving loop.
//! - `process` turns one request frame into one reply frame (no Zenoh, no async).
//! - [`metrics`]: the worker's metric catalog (notes/metrics-contract.md) and its readiness
//!   (`/readyz`: the stage loaded and discoverable), built before loading so a metrics listener
//!   can run while a checkpoint is read ([`start_with_metrics`]).
//!
//! # Precision
//!
//! [`WorkerConfig::precision`] (`--precision f32|bf16`) picks the runtime's arithmetic: f32
//! throughout (Linear products on the packed AVX-512F kernel, or faer without AVX-512F), or
//! bf16 Linear products with f32 accumulation on the GEMM kernel `vla_runtime::precision` picks
//! for this CPU. The choice is logged at start, announced in
//! `WorkerInfo.kernel`, and exported as `vla_worker_kernel_info{stage, precision, kernel} 1`.
//!
//! At start the worker also measures the precision's arithmetic ceiling on its compute threads
//! (about 75 ms, before it is discoverable) and exports it, beside the FLOPs of every item it
//! answers ([`stages::Stage::item_flop`]): a dashboard divides one by the other for the share of
//! the CPU each stage gets, the number `vla-mesh bench` prints as "of CPU". A reading taken while
//! the host was busy is low, so the worker measures again every
//! [`WorkerConfig::ceiling_recheck`] at a moment it has nothing queued or computing, holding its
//! compute slots meanwhile (a batch arriving then waits those 75 ms), and exports the highest.
#![deny(missing_docs)]

mod batch;
pub mod metrics;
mod process;
pub mod stages;
mod worker;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[cfg(doc)]
use vla_mesh_protocol::{keys, ItemResult};
use vla_mesh_protocol::{ErrorBody, ErrorCode, Limits, ProtocolError, Stage, WorkerToken};
use vla_runtime::precision::Precision;
use vla_runtime::RuntimeError;

pub use metrics::WorkerMetrics;
pub use worker::WorkerHandle;

/// Default fleet name.
pub const DEFAULT_FLEET: &str = "default";
/// Default number of batches computing at once.
pub const DEFAULT_CAPACITY: u32 = 1;
/// Default most items per batch.
pub const DEFAULT_MAX_BATCH: usize = 16;
/// Default number of batches waiting in the worker's queue: as many as one router can have
/// outstanding here (see "Capacity, queue and batch size" above).
pub const DEFAULT_QUEUE_DEPTH: usize = DEFAULT_MAX_BATCH;
/// Default flow-matching sampler steps (flow stage).
pub const DEFAULT_FLOW_STEPS: usize = 8;
/// Default interval between an idle worker's measurements of its arithmetic ceiling.
pub const DEFAULT_CEILING_RECHECK: Duration = Duration::from_secs(60);

/// Everything one worker needs; build with [`WorkerConfig::new`] and override fields.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerConfig {
    /// Fleet whose keys the worker serves (default [`DEFAULT_FLEET`]).
    pub fleet: String,
    /// The stage this worker runs.
    pub stage: Stage,
    /// Model folder: Foundry-VLA's `config.yaml`, `vlm_config_model.yaml`, `model.safetensors`,
    /// or VAT's `config.json`, `model.safetensors`, `dataset_statistics.json` and optional
    /// `eval_config.yaml`.
    pub model_dir: PathBuf,
    /// Model id in key expressions (default: the model folder's file name).
    pub model_id: String,
    /// This replica's id (default `<stage>-<pid>-<random hex>`).
    pub worker_id: String,
    /// Batches computing at once (default [`DEFAULT_CAPACITY`]).
    pub capacity: u32,
    /// Batches waiting beyond those computing before new ones are refused `overloaded`
    /// (default [`DEFAULT_QUEUE_DEPTH`]).
    pub queue_depth: usize,
    /// Most items in one batch; bigger batches are refused `invalid_request` (default
    /// [`DEFAULT_MAX_BATCH`]). Announced as the token's capacity.
    pub max_batch: usize,
    /// Sampler steps of the flow stage (default [`DEFAULT_FLOW_STEPS`]); other stages ignore it.
    pub flow_steps: usize,
    /// Frame limits applied when decoding requests.
    pub limits: Limits,
    /// The arithmetic the stage computes in (default f32, the golden fixtures' chain).
    pub precision: Precision,
    /// How often the worker measures its arithmetic ceiling again, when it has nothing queued or
    /// computing (default [`DEFAULT_CEILING_RECHECK`]). The exported ceiling is the highest
    /// reading: one taken while the host was busy (other workers loading beside this one at
    /// start) reads low, and a share of the CPU over it reads above 100%.
    pub ceiling_recheck: Duration,
}

impl WorkerConfig {
    /// A config with every default: fleet `default`, model id from the folder name, a fresh
    /// worker id, capacity 1, queue depth 16, max batch 16, 8 flow steps, default limits.
    pub fn new(stage: Stage, model_dir: impl Into<PathBuf>) -> Self {
        let model_dir = model_dir.into();
        WorkerConfig {
            fleet: DEFAULT_FLEET.to_owned(),
            stage,
            model_id: default_model_id(&model_dir),
            worker_id: default_worker_id(stage),
            model_dir,
            capacity: DEFAULT_CAPACITY,
            queue_depth: DEFAULT_QUEUE_DEPTH,
            max_batch: DEFAULT_MAX_BATCH,
            flow_steps: DEFAULT_FLOW_STEPS,
            limits: Limits::default(),
            precision: Precision::F32,
            ceiling_recheck: DEFAULT_CEILING_RECHECK,
        }
    }

    /// The liveliness token this config announces (validates fleet, model id and worker id).
    pub fn token(&self) -> Result<WorkerToken, WorkerError> {
        let max_batch = u32::try_from(self.max_batch).map_err(|_| WorkerError::InvalidConfig {
            field: "max_batch",
            message: format!("{} does not fit in a u32", self.max_batch),
        })?;
        Ok(WorkerToken::new(
            &self.fleet,
            self.stage,
            &self.model_id,
            &self.worker_id,
            max_batch,
        )?)
    }

    /// Checks the numeric settings and the key chunks before anything is loaded or declared.
    pub fn validate(&self) -> Result<(), WorkerError> {
        let positive = |field: &'static str, value: usize| {
            if value == 0 {
                Err(WorkerError::InvalidConfig {
                    field,
                    message: "must be at least 1, got 0".into(),
                })
            } else {
                Ok(())
            }
        };
        positive("capacity", self.capacity as usize)?;
        positive("queue_depth", self.queue_depth)?;
        positive("max_batch", self.max_batch)?;
        if self.stage == Stage::Flow {
            positive("flow_steps", self.flow_steps)?;
        }
        if self.ceiling_recheck.is_zero() {
            return Err(WorkerError::InvalidConfig {
                field: "ceiling_recheck",
                message: "must be longer than zero".into(),
            });
        }
        self.token()?;
        Ok(())
    }
}

/// The model folder's file name, the default model id ("model" when the path has none).
fn default_model_id(dir: &Path) -> String {
    dir.file_name()
        .map(|name| name.to_string_lossy().into_owned())
        .unwrap_or_else(|| "model".to_owned())
}

/// `<stage>-<pid>-<8 hex digits>`: unique across restarts and hosts without coordination.
fn default_worker_id(stage: Stage) -> String {
    format!(
        "{stage}-{}-{:08x}",
        std::process::id(),
        rand::random::<u32>()
    )
}

/// Loads the stage, declares its queryables and token, and returns a handle to stop it.
///
/// Returns once the worker is discoverable. The stage's weights are loaded on a blocking thread.
/// Its metrics go to a registry of its own ([`WorkerHandle::metrics`]).
pub async fn start(
    session: zenoh::Session,
    config: WorkerConfig,
) -> Result<WorkerHandle, WorkerError> {
    let metrics = WorkerMetrics::register(&vla_telemetry::registry(), &config)?;
    start_with_metrics(session, config, metrics).await
}

/// [`start`], recording into `metrics` (built beforehand with [`WorkerMetrics::register`], so
/// its registry and readiness can be served while the stage loads).
pub async fn start_with_metrics(
    session: zenoh::Session,
    config: WorkerConfig,
    metrics: WorkerMetrics,
) -> Result<WorkerHandle, WorkerError> {
    config.validate()?;
    match config.stage {
        Stage::Vision => worker::start::<stages::vision::Vision>(session, config, metrics).await,
        Stage::Llm => worker::start::<stages::llm::Llm>(session, config, metrics).await,
        Stage::Flow => worker::start::<stages::flow::Flow>(session, config, metrics).await,
        Stage::Vat => worker::start::<stages::vat::Vat>(session, config, metrics).await,
    }
}

/// Runs one worker until `shutdown` resolves, then undeclares its queryables and token.
///
/// On shutdown, batches still queued (and any arriving from then on) are answered
/// `unavailable`, batches computing are finished and answered, then the liveliness token is
/// undeclared, and the queryables last.
pub async fn run(
    session: zenoh::Session,
    config: WorkerConfig,
    shutdown: impl Future<Output = ()>,
) -> Result<(), WorkerError> {
    let handle = start(session, config).await?;
    handle.serve_until(shutdown).await
}

/// [`run`], recording into `metrics`.
pub async fn run_with_metrics(
    session: zenoh::Session,
    config: WorkerConfig,
    metrics: WorkerMetrics,
    shutdown: impl Future<Output = ()>,
) -> Result<(), WorkerError> {
    let handle = start_with_metrics(session, config, metrics).await?;
    handle.serve_until(shutdown).await
}

/// Everything that can go wrong in a worker: at start-up, or with one batch or item.
///
/// [`WorkerError::code`] maps each to the wire [`ErrorCode`] once, at the reply edge.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WorkerError {
    /// A setting is out of range.
    #[error("worker config `{field}`: {message}")]
    InvalidConfig {
        /// The setting.
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A key chunk (fleet, model id, worker id) is invalid, or a frame could not be encoded.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// The stage could not be loaded from the model folder.
    #[error("loading the {stage} stage from {dir}: {source}")]
    Load {
        /// The stage.
        stage: Stage,
        /// The model folder.
        dir: PathBuf,
        /// The runtime's reason.
        #[source]
        source: RuntimeError,
    },
    /// A Zenoh operation failed.
    #[error("zenoh: {action} failed: {message}")]
    Zenoh {
        /// What was attempted, for example "declare the stage queryable".
        action: &'static str,
        /// Zenoh's reason.
        message: String,
    },
    /// No implementation serves this stage yet.
    #[error("stage {stage} is not served by this build of vla-worker")]
    UnsupportedStage {
        /// The stage asked for.
        stage: Stage,
    },
    /// The request frame did not decode as a `StageBatchRequest`.
    #[error("request frame rejected: {0}")]
    Frame(ProtocolError),
    /// The batch is for another stage.
    #[error("batch {batch_id} is for stage {got}, but this worker runs {expected}")]
    WrongStage {
        /// The request's batch id.
        batch_id: u64,
        /// The worker's stage.
        expected: Stage,
        /// The request's stage.
        got: Stage,
    },
    /// The batch is for a model this worker has not loaded.
    #[error("batch {batch_id} is for model {got:?}, but this worker serves {expected:?}")]
    WrongModel {
        /// The request's batch id.
        batch_id: u64,
        /// The worker's model id.
        expected: String,
        /// The request's model.
        got: String,
    },
    /// The batch holds more items than `max_batch`.
    #[error("batch {batch_id} has {items} items, over this worker's max_batch of {limit}")]
    BatchTooLarge {
        /// The request's batch id.
        batch_id: u64,
        /// Items in the batch.
        items: usize,
        /// The worker's limit.
        limit: usize,
    },
    /// A batch tensor name does not belong to an item of the batch.
    #[error("batch {batch_id}: {source}")]
    ItemTensorNames {
        /// The request's batch id.
        batch_id: u64,
        /// Which name and why.
        #[source]
        source: ProtocolError,
    },
    /// An item's tensor is misshapen, of a wrong dtype, not finite, or missing.
    #[error("item {item}: tensor {name:?}: {message}")]
    InvalidTensor {
        /// Index of the item in the batch.
        item: usize,
        /// The tensor's name within the item.
        name: String,
        /// What is wrong with it, with the expected and the actual value.
        message: String,
    },
    /// An item carries a tensor the stage does not take (a typo would otherwise be ignored).
    #[error("item {item}: unexpected tensor {name:?} (the {stage} stage takes {accepted})")]
    UnexpectedTensor {
        /// Index of the item in the batch.
        item: usize,
        /// The tensor's name within the item.
        name: String,
        /// The stage.
        stage: Stage,
        /// The names the stage takes.
        accepted: &'static str,
    },
    /// An item's field (not a tensor) is missing or wrong, e.g. a VAT task id out of range or
    /// an unknown instruction.
    #[error("item {item}: {field}: {message}")]
    InvalidField {
        /// Index of the item in the batch.
        item: usize,
        /// The `BatchItem` field.
        field: &'static str,
        /// What is wrong with it, with the value given and the range accepted.
        message: String,
    },
    /// The runtime refused or failed a computation.
    #[error("{stage} compute{}: {source}", item.map(|i| format!(" of item {i}")).unwrap_or_default())]
    Compute {
        /// The stage.
        stage: Stage,
        /// The item, when it was computed alone.
        item: Option<usize>,
        /// The runtime's reason.
        #[source]
        source: RuntimeError,
    },
    /// The batch waited longer than its budget before it could start.
    #[error("batch {batch_id} waited {waited_ms} ms in the worker queue, over its budget of {budget_ms} ms")]
    DeadlineExceeded {
        /// The request's batch id.
        batch_id: u64,
        /// Milliseconds between arrival and the start of compute.
        waited_ms: u64,
        /// The request's `budget_ms`.
        budget_ms: u32,
    },
    /// The worker's queue is full.
    #[error("worker {worker_id} is overloaded: {capacity} batch(es) computing and its queue of {queue_depth} is full")]
    Overloaded {
        /// The worker.
        worker_id: String,
        /// Batches computing at once.
        capacity: u32,
        /// Queue depth.
        queue_depth: usize,
    },
    /// The worker is shutting down and did not start the batch.
    #[error("worker {worker_id} is shutting down")]
    ShuttingDown {
        /// The worker.
        worker_id: String,
    },
    /// A bug: an invariant of this crate or the runtime did not hold.
    #[error("internal error: {0}")]
    Internal(String),
}

impl WorkerError {
    /// The wire error code for this failure.
    pub fn code(&self) -> ErrorCode {
        match self {
            WorkerError::Frame(_)
            | WorkerError::WrongStage { .. }
            | WorkerError::BatchTooLarge { .. }
            | WorkerError::ItemTensorNames { .. }
            | WorkerError::InvalidTensor { .. }
            | WorkerError::InvalidField { .. }
            | WorkerError::UnexpectedTensor { .. } => ErrorCode::InvalidRequest,
            WorkerError::Compute {
                source: RuntimeError::InvalidInput { .. },
                ..
            } => ErrorCode::InvalidRequest,
            WorkerError::WrongModel { .. } => ErrorCode::UnknownModel,
            WorkerError::DeadlineExceeded { .. } => ErrorCode::DeadlineExceeded,
            WorkerError::Overloaded { .. } => ErrorCode::Overloaded,
            WorkerError::ShuttingDown { .. } => ErrorCode::Unavailable,
            WorkerError::InvalidConfig { .. }
            | WorkerError::Protocol(_)
            | WorkerError::Load { .. }
            | WorkerError::Zenoh { .. }
            | WorkerError::UnsupportedStage { .. }
            | WorkerError::Compute { .. }
            | WorkerError::Internal(_) => ErrorCode::Internal,
        }
    }

    /// The error as it goes on the wire.
    pub fn to_body(&self) -> ErrorBody {
        ErrorBody::new(self.code(), self.to_string())
    }

    pub(crate) fn zenoh(action: &'static str, err: impl std::fmt::Display) -> Self {
        WorkerError::Zenoh {
            action,
            message: err.to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_the_cli_contract() {
        let config = WorkerConfig::new(Stage::Flow, "/models/foundry-1.7b");
        assert_eq!(config.fleet, "default");
        assert_eq!(config.model_id, "foundry-1.7b");
        assert_eq!((config.capacity, config.queue_depth), (1, 16));
        assert_eq!((config.max_batch, config.flow_steps), (16, 8));
        let prefix = format!("flow-{}-", std::process::id());
        assert!(
            config.worker_id.starts_with(&prefix),
            "{}",
            config.worker_id
        );
        assert_eq!(config.worker_id.len(), prefix.len() + 8);
        config.validate().unwrap();
        let other = WorkerConfig::new(Stage::Flow, "/models/foundry-1.7b");
        assert_ne!(config.worker_id, other.worker_id);
    }

    #[test]
    fn token_announces_max_batch_as_capacity() {
        let mut config = WorkerConfig::new(Stage::Llm, "m");
        config.max_batch = 12;
        config.capacity = 3;
        let token = config.token().unwrap();
        assert_eq!(token.capacity, 12);
        assert_eq!(token.stage, Stage::Llm);
        assert_eq!(token.model, "m");
    }

    #[test]
    fn zero_settings_and_bad_ids_are_rejected_before_start() {
        let fields = [
            "capacity",
            "queue_depth",
            "max_batch",
            "flow_steps",
            "ceiling_recheck",
        ];
        for field in fields {
            let mut config = WorkerConfig::new(Stage::Flow, "m");
            match field {
                "capacity" => config.capacity = 0,
                "queue_depth" => config.queue_depth = 0,
                "max_batch" => config.max_batch = 0,
                "flow_steps" => config.flow_steps = 0,
                _ => config.ceiling_recheck = Duration::ZERO,
            }
            match config.validate() {
                Err(WorkerError::InvalidConfig { field: got, .. }) => assert_eq!(got, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        let mut config = WorkerConfig::new(Stage::Vision, "m");
        config.flow_steps = 0;
        config
            .validate()
            .expect("flow_steps is a flow-stage setting");
        config.model_id = "a/b".into();
        assert!(matches!(
            config.validate(),
            Err(WorkerError::Protocol(ProtocolError::InvalidKeyChunk {
                what: "model",
                ..
            }))
        ));
    }

    #[test]
    fn error_codes_tell_back_off_from_fix_the_client() {
        let overloaded = WorkerError::Overloaded {
            worker_id: "w".into(),
            capacity: 1,
            queue_depth: 8,
        };
        assert_eq!(overloaded.code(), ErrorCode::Overloaded);
        assert!(overloaded.to_string().contains("queue of 8"));
        let input = WorkerError::Compute {
            stage: Stage::Llm,
            item: Some(2),
            source: RuntimeError::InvalidInput {
                name: "input_ids".into(),
                message: "bad".into(),
            },
        };
        assert_eq!(input.code(), ErrorCode::InvalidRequest);
        assert!(input.to_string().starts_with("llm compute of item 2: "));
        let model = WorkerError::WrongModel {
            batch_id: 4,
            expected: "a".into(),
            got: "b".into(),
        };
        assert_eq!(model.to_body().code, ErrorCode::UnknownModel);
    }
}
