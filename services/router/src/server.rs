//! The robot-facing side: the inference queryable and one responder per request.
//!
//! DESIGN.md §3: the router "validates each request, admits it against a bounded queue and the
//! request's deadline ... and answers every request exactly once: with actions or with a typed
//! error".
//!
//! In: Zenoh queries on `vla/<fleet>/infer/*` whose payload is an `InferRequest` frame. Out: one
//! `InferReply` frame per query, sent on the query's own key (`vla/<fleet>/infer/<model>`).
//!
//! Per query, on its own task:
//! 1. A permit from the router-wide request limit (`max_requests`); without one the query is
//!    answered `overloaded` before its payload is even decoded, so a flood costs no memory.
//! 2. On a blocking thread: decode the frame under the configured limits (`invalid_request`),
//!    look up the model named by the key (`unknown_model`), validate ([`crate::validation`]).
//! 3. Admission: the robot must have fewer than `max_requests_per_robot` requests in flight
//!    (`overloaded`, naming the robot; [`crate::robot_limit`]) and every stage of the model's
//!    pipeline must have a live replica (`unavailable`),
//!    then the request walks the pipeline: for each stage it moves that stage's input tensors into
//!    a [`Pending`] item, pushes it into the stage queue (a full queue answers `overloaded` at
//!    once) and awaits the item's result on a oneshot; outputs join the request's tensors for the
//!    next stage.
//!    Before each stage, a request whose time left is shorter than the fastest that stage and
//!    the later ones answered lately is answered `deadline_exceeded` at once.
//! 4. The walk races the request's deadline (arrival + `timeout_ms`, or the default): at the
//!    deadline the request is answered `deadline_exceeded` even if a batch holding it is still in
//!    flight. Dropping the walk closes the item's oneshot, which is how queues and batches learn
//!    nobody waits for it any more (it is then never computed, or its result is discarded).
//!
//! Exactly one reply per query is structural: the [`Responder`] owns the Zenoh `Query`, its only
//! public way out is [`Responder::send`], which consumes it, and if it is ever dropped unsent (a
//! panic, a cancelled task) its `Drop` answers `internal` synchronously. A query on a key that is
//! not a concrete `vla/<fleet>/infer/<model>` (a wildcard) has no key to reply on, so it gets the
//! `InferReply` frame through `reply_err` instead.
//!
//! Metrics (crate::metrics): the [`Responder`] counts every reply it sends (outcome, latency,
//! deadline misses) under the key's model, so no path can answer without being counted. An
//! item refused at a stage (a full or expired queue, no replica, a failed batch, a worker's
//! per-item error, or the request's deadline passing while it waited there) is counted once,
//! against that stage, by `walk` and `handle`.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch, OwnedSemaphorePermit, Semaphore};
use vla_mesh_protocol::keys::{self, InferKey};
use vla_mesh_protocol::{
    decode, encode, BatchItem, ErrorBody, ErrorCode, InferReply, InferRequest, Limits,
    ProtocolError, StageTiming, StageTimings, WireTensor,
};
use zenoh::bytes::ZBytes;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::{Query, Queryable};
use zenoh::Wait;

use crate::admission::Rejection;
use crate::batcher::{unavailable, Pending, StageDone, StageQueue};
use crate::dispatch::millis;
use crate::metrics::{ModelMetrics, RouterMetrics, StageMetrics};
use crate::model::{ModelSpec, StageSpec};
use crate::replicas::ReplicaSet;
use crate::robot_limit::RobotLimit;
use crate::validation::{validate, ValidRequest};
use crate::RouterError;

/// One served model: its spec and one queue per pipeline stage, in pipeline order.
pub(crate) struct ServedPipeline {
    /// The model.
    pub spec: ModelSpec,
    /// The stage queues, aligned with `spec.stages`.
    pub queues: Vec<Arc<StageQueue>>,
    /// The stages' metrics, aligned with `spec.stages`.
    pub stage_metrics: Vec<Arc<StageMetrics>>,
}

impl ServedPipeline {
    /// Counts an item refused with `code` at stage `index` of the pipeline (none when the
    /// request was not at a stage).
    fn rejected_at(&self, index: usize, code: ErrorCode) {
        if let Some(m) = self.stage_metrics.get(index) {
            m.rejected(code);
        }
    }
}

/// No stage yet, for the stage tracker of [`handle`].
const NO_STAGE: usize = usize::MAX;

/// What every request task shares.
pub(crate) struct Shared {
    /// Served models by id.
    pub models: HashMap<String, Arc<ServedPipeline>>,
    /// All replicas.
    pub replicas: Arc<ReplicaSet>,
    /// Every metric handle.
    pub metrics: Arc<RouterMetrics>,
    /// Frame limits for requests.
    pub limits: Limits,
    /// Budget for requests with `timeout_ms` 0.
    pub default_timeout: Duration,
    /// One permit per request being handled.
    pub requests: Arc<Semaphore>,
    /// The number of permits `requests` started with.
    pub max_requests: usize,
    /// Each robot's share of `requests`.
    pub robots: Arc<RobotLimit>,
    /// Turns true at shutdown.
    pub shutdown: watch::Receiver<bool>,
}

/// The result of a request's walk through its pipeline: per-stage timings and the result tensor.
type Outcome = Result<(Vec<StageTiming>, WireTensor), ErrorBody>;

/// Receives queries until shutdown, starting one task per query.
pub(crate) async fn serve(queryable: Queryable<FifoChannelHandler<Query>>, shared: Arc<Shared>) {
    let mut shutdown = shared.shutdown.clone();
    loop {
        let query = tokio::select! {
            query = queryable.recv_async() => match query {
                Ok(query) => query,
                Err(_) => break,
            },
            _ = shutdown.wait_for(|s| *s) => break,
        };
        let responder = Responder::new(query, Instant::now(), &shared.metrics);
        match Arc::clone(&shared.requests).try_acquire_owned() {
            Ok(permit) => {
                tokio::spawn(handle(Arc::clone(&shared), responder, permit));
            }
            Err(_) => {
                let err = RouterError::Overloaded {
                    what: "the router's request limit".to_owned(),
                    limit: shared.max_requests,
                };
                responder.send(0, Err(err.body())).await;
            }
        }
    }
}

impl Shared {
    fn served_list(&self) -> String {
        let mut ids: Vec<&str> = self.models.keys().map(String::as_str).collect();
        ids.sort_unstable();
        ids.join(", ")
    }
}

/// Handles one query from decoding to its reply.
async fn handle(shared: Arc<Shared>, responder: Responder, _permit: OwnedSemaphorePermit) {
    let Some(key) = responder.key.clone() else {
        let err = RouterError::InvalidField {
            field: "key expression",
            expected: "a concrete vla/<fleet>/infer/<model> key".to_owned(),
            actual: responder.query_key(),
        };
        responder.send(0, Err(err.body())).await;
        return;
    };
    let payload = responder.payload();
    let pipeline = shared.models.get(&key.model).cloned();
    let limits = shared.limits.clone();
    let default_timeout = shared.default_timeout;
    let served = shared.served_list();
    let checked_pipeline = pipeline.clone();
    let checked = tokio::task::spawn_blocking(move || {
        check(
            payload,
            &limits,
            checked_pipeline.as_deref(),
            &key.model,
            &served,
            default_timeout,
        )
    })
    .await;
    let (request_id, result) = match checked {
        Ok(checked) => checked,
        Err(join) => (
            0,
            Err(RouterError::Internal(format!(
                "request validation failed: {join}"
            ))),
        ),
    };
    let (valid, pipeline) = match (result, pipeline) {
        (Ok(valid), Some(pipeline)) => (valid, pipeline),
        (Err(err), _) => {
            responder.send(request_id, Err(err.body())).await;
            return;
        }
        (Ok(_), None) => {
            let err = RouterError::Internal("validated a request for an unserved model".into());
            responder.send(request_id, Err(err.body())).await;
            return;
        }
    };
    // Held until the reply is sent, so a robot's place is free once it has its answer.
    let _robot_slot = match shared.robots.enter(&valid.robot_id) {
        Ok(slot) => slot,
        Err(_) => {
            shared
                .metrics
                .model(&pipeline.spec.id)
                .robot_limit_refused();
            let err = RouterError::Overloaded {
                what: format!("the share of robot {:?}", valid.robot_id),
                limit: shared.robots.limit(),
            };
            responder.send(request_id, Err(err.body())).await;
            return;
        }
    };
    let timeout = valid.timeout;
    let deadline = responder.arrival + timeout;
    let mut shutdown = shared.shutdown.clone();
    // Which stage the walk is at, so a deadline that cancels it is counted against that stage.
    let at_stage = AtomicUsize::new(NO_STAGE);
    let outcome = tokio::select! {
        biased;
        outcome = walk(&shared, &pipeline, valid, deadline, &at_stage) => outcome,
        _ = tokio::time::sleep_until(deadline.into()) => {
            pipeline.rejected_at(at_stage.load(Ordering::Relaxed), ErrorCode::DeadlineExceeded);
            Err(RouterError::DeadlineExceeded {
                timeout_ms: u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX),
            }.body())
        }
        _ = shutdown.wait_for(|s| *s) => Err(RouterError::ShuttingDown.body()),
    };
    responder.send(request_id, outcome).await;
}

/// Decodes, looks up and validates one request; returns its id (0 when unknown) and the result.
fn check(
    payload: Option<ZBytes>,
    limits: &Limits,
    pipeline: Option<&ServedPipeline>,
    key_model: &str,
    served: &str,
    default_timeout: Duration,
) -> (u64, Result<ValidRequest, RouterError>) {
    let Some(payload) = payload else {
        return (
            0,
            Err(RouterError::Frame(ProtocolError::Truncated {
                needed: 10,
                available: 0,
            })),
        );
    };
    if payload.len() > limits.max_frame_bytes {
        let err = ProtocolError::FrameTooLarge {
            size: payload.len(),
            limit: limits.max_frame_bytes,
        };
        return (0, Err(RouterError::Frame(err)));
    }
    let bytes = payload.to_bytes();
    let (request, tensors) = match decode::<InferRequest>(&bytes, limits) {
        Ok(decoded) => decoded,
        Err(err) => return (0, Err(RouterError::Frame(err))),
    };
    let request_id = request.request_id;
    let Some(pipeline) = pipeline else {
        let err = RouterError::UnknownModel {
            model: key_model.to_owned(),
            served: served.to_owned(),
        };
        return (request_id, Err(err));
    };
    let result = validate(
        request,
        tensors,
        &pipeline.spec,
        default_timeout,
        rand::random,
    );
    (request_id, result)
}

/// Walks a valid request through its model's pipeline, stage by stage, counting a refusal
/// against the stage that gave it; `at_stage` tracks the stage being waited on.
async fn walk(
    shared: &Shared,
    pipeline: &ServedPipeline,
    valid: ValidRequest,
    deadline: Instant,
    at_stage: &AtomicUsize,
) -> Outcome {
    let model = &pipeline.spec.id;
    let timeout_ms = u64::try_from(valid.timeout.as_millis()).unwrap_or(u64::MAX);
    if let Some((index, spec)) = pipeline
        .spec
        .stages
        .iter()
        .enumerate()
        .find(|(_, s)| shared.replicas.count(model, s.stage) == 0)
    {
        pipeline.rejected_at(index, ErrorCode::Unavailable);
        return Err(unavailable(model, spec.stage));
    }
    let ValidRequest {
        request_id,
        robot_id,
        noise_seed,
        task_id,
        instruction,
        tensors: mut bag,
        ..
    } = valid;
    let mut timings = Vec::with_capacity(pipeline.spec.stages.len());
    for (index, (spec, queue)) in pipeline
        .spec
        .stages
        .iter()
        .zip(&pipeline.queues)
        .enumerate()
    {
        at_stage.store(index, Ordering::Relaxed);
        if let Some(err) = deadline_unreachable(pipeline, index, deadline) {
            pipeline.rejected_at(index, ErrorCode::DeadlineExceeded);
            return Err(err.body());
        }
        let item = BatchItem {
            request_id,
            robot_id: robot_id.clone(),
            noise_seed: spec.draws_noise.then_some(noise_seed),
            task_id,
            instruction: instruction.clone(),
        };
        let step = through_stage(model, spec, queue, item, &mut bag, deadline, timeout_ms).await;
        let done = match step {
            Ok(done) => done,
            Err(body) => {
                pipeline.rejected_at(index, body.code);
                return Err(body);
            }
        };
        timings.push(done.timing);
        bag.extend(done.outputs);
    }
    at_stage.store(NO_STAGE, Ordering::Relaxed);
    let name = pipeline.spec.result_tensor();
    match take(&mut bag, name) {
        Some(result) => Ok((timings, result)),
        None => Err(RouterError::Internal(format!("the pipeline produced no {name:?}")).body()),
    }
}

/// Refuses a request at stage `from` when the time left before its deadline is shorter than
/// the fastest that stage and those after it answered lately (stages not yet answered count
/// nothing): it cannot be served in time, so none of them should compute for it.
fn deadline_unreachable(
    pipeline: &ServedPipeline,
    from: usize,
    deadline: Instant,
) -> Option<RouterError> {
    let needed: Duration = pipeline.queues[from..]
        .iter()
        .filter_map(|q| q.fastest_recent())
        .sum();
    let left = deadline.saturating_duration_since(Instant::now());
    let ms = |d: Duration| u64::try_from(d.as_millis()).unwrap_or(u64::MAX);
    (left < needed).then(|| RouterError::DeadlineUnreachable {
        stage: pipeline.spec.stages[from].stage,
        left_ms: ms(left),
        needed_ms: ms(needed),
    })
}

/// One stage of the walk: moves the stage's inputs out of `bag` into a queued item and awaits
/// its result.
async fn through_stage(
    model: &str,
    spec: &StageSpec,
    queue: &StageQueue,
    item: BatchItem,
    bag: &mut Vec<WireTensor>,
    deadline: Instant,
    timeout_ms: u64,
) -> Result<StageDone, ErrorBody> {
    let mut inputs = Vec::with_capacity(spec.inputs.len());
    for input in &spec.inputs {
        match take(bag, input.name) {
            Some(tensor) => inputs.push(tensor),
            None if input.required => {
                let msg = format!("no {:?} tensor for the {} stage", input.name, spec.stage);
                return Err(RouterError::Internal(msg).body());
            }
            None => {}
        }
    }
    let (tx, rx) = oneshot::channel();
    let pending = Pending {
        item,
        inputs,
        reply: tx,
        attempts: 0,
    };
    if let Err(reason) = queue.push(pending, deadline) {
        let err = match reason {
            Rejection::Full { capacity } => RouterError::Overloaded {
                what: format!("the {} queue of model {model:?}", spec.stage),
                limit: capacity,
            },
            Rejection::Expired => RouterError::DeadlineExceeded { timeout_ms },
        };
        return Err(err.body());
    }
    match rx.await {
        Ok(result) => result,
        // The item was dropped unanswered: past its deadline, or the router is stopping.
        Err(_) if Instant::now() >= deadline => {
            Err(RouterError::DeadlineExceeded { timeout_ms }.body())
        }
        Err(_) => Err(RouterError::ShuttingDown.body()),
    }
}

fn take(tensors: &mut Vec<WireTensor>, name: &str) -> Option<WireTensor> {
    let pos = tensors.iter().position(|t| t.name == name)?;
    Some(tensors.swap_remove(pos))
}

/// Owns one query until its single reply is sent.
pub(crate) struct Responder {
    query: Option<Query>,
    key: Option<InferKey>,
    arrival: Instant,
    metrics: Arc<ModelMetrics>,
}

impl Responder {
    fn new(query: Query, arrival: Instant, metrics: &RouterMetrics) -> Self {
        let key = keys::parse_infer(query.key_expr().as_str()).ok();
        let metrics = metrics.model(key.as_ref().map_or("", |k| k.model.as_str()));
        Responder {
            query: Some(query),
            key,
            arrival,
            metrics,
        }
    }

    fn query_key(&self) -> String {
        self.query
            .as_ref()
            .map_or_else(String::new, |q| q.key_expr().as_str().to_owned())
    }

    fn payload(&self) -> Option<ZBytes> {
        self.query.as_ref().and_then(|q| q.payload().cloned())
    }

    fn model(&self) -> String {
        self.key
            .as_ref()
            .map_or_else(String::new, |k| k.model.clone())
    }

    /// Builds the reply frame and where to send it, counting the outcome.
    fn frame(&self, request_id: u64, outcome: Outcome) -> Vec<u8> {
        let model = self.model();
        let elapsed = self.arrival.elapsed();
        let code = outcome.as_ref().err().map(|b| b.code);
        self.metrics.reply(code, elapsed);
        let (reply, tensors) = match outcome {
            Ok((stages, result)) => {
                let timings = StageTimings {
                    stages,
                    total_ms: millis(elapsed),
                };
                (
                    InferReply::ok(request_id, model.clone(), timings),
                    vec![result],
                )
            }
            Err(body) => (InferReply::err(request_id, model.clone(), body), Vec::new()),
        };
        match encode(&reply, &tensors) {
            Ok(frame) => frame,
            Err(err) => {
                let body = ErrorBody::new(
                    ErrorCode::Internal,
                    format!("could not encode the reply: {err}"),
                );
                encode(&InferReply::err(request_id, model, body), &[]).unwrap_or_default()
            }
        }
    }

    /// Sends the one reply.
    pub(crate) async fn send(mut self, request_id: u64, outcome: Outcome) {
        let frame = self.frame(request_id, outcome);
        let Some(query) = self.query.take() else {
            return;
        };
        let sent = if self.key.is_some() {
            query.reply(query.key_expr().clone(), frame).await
        } else {
            query.reply_err(frame).await
        };
        if let Err(err) = sent {
            tracing::warn!(request_id, %err, "could not send the reply");
        }
    }
}

impl Drop for Responder {
    fn drop(&mut self) {
        let Some(query) = self.query.take() else {
            return;
        };
        let body = ErrorBody::new(
            ErrorCode::Internal,
            "the router dropped the request without answering it",
        );
        let frame = self.frame(0, Err(body));
        let sent = if self.key.is_some() {
            query.reply(query.key_expr().clone(), frame).wait()
        } else {
            query.reply_err(frame).wait()
        };
        if let Err(err) = sent {
            tracing::warn!(%err, "could not send the fallback reply");
        }
    }
}
