//! One batch: a request frame in, exactly one answer frame out.
//!
//! This is the reply contract of the crate docs made code, with no Zenoh and no async, so it
//! runs on a blocking thread next to the compute. [`answer`] decodes the frame, applies the
//! batch-level checks (stage, model, `max_batch`, deadline, tensor names), validates every item
//! with [`Stage::validate`], computes the valid ones with [`compute_isolated`] and encodes one
//! `StageBatchReply` with per-item results. A frame that does not decode becomes an
//! [`Answer::ReplyErr`] carrying [`error_frame`]; everything after decoding is an
//! [`Answer::Reply`], with a batch-level failure repeated on every item.
//!
//! Each answer is counted once in the worker's metrics: an undecodable frame as a batch refused
//! `invalid_request`; otherwise the batch's compute time, its outcome (`ok`, or the code of a
//! batch-level failure) and, for a processed batch, its items, per-item error codes and the
//! arithmetic of the items answered with a result ([`Stage::item_flop`]).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use vla_mesh_protocol::messages::{pack_item_tensors, split_item_tensors};
use vla_mesh_protocol::{
    decode, encode, ErrorBody, ErrorCode, ItemResult, Limits, StageBatchReply, StageBatchRequest,
    WireTensor,
};

use crate::metrics::WorkerMetrics;
use crate::stages::{compute_isolated, ItemTensors, Stage};
use crate::WorkerError;

/// What a batch needs besides its frame; shared by every batch of one worker.
pub(crate) struct BatchContext<S> {
    /// The loaded stage.
    pub stage: S,
    /// The model id this worker serves.
    pub model_id: String,
    /// This worker's id, written into every reply.
    pub worker_id: String,
    /// Most items per batch.
    pub max_batch: usize,
    /// Frame limits for decoding.
    pub limits: Limits,
    /// Where batch outcomes and compute times are recorded.
    pub metrics: WorkerMetrics,
}

/// The one answer to one query.
#[derive(Debug)]
pub(crate) enum Answer {
    /// Send with `query.reply`: a `StageBatchReply` frame with per-item results.
    Reply(Vec<u8>),
    /// Send with `query.reply_err`: an [`error_frame`]; nothing of the batch was computed.
    ReplyErr(Vec<u8>),
}

/// One item's outcome: its output tensors, or why it has none.
type ItemOutcome = Result<Vec<WireTensor>, ErrorBody>;

/// Answers one request frame that arrived at `arrived`.
pub(crate) fn answer<S: Stage>(ctx: &BatchContext<S>, frame: &[u8], arrived: Instant) -> Answer {
    let (request, tensors) = match decode::<StageBatchRequest>(frame, &ctx.limits) {
        Ok(decoded) => decoded,
        Err(err) => {
            let err = WorkerError::Frame(err);
            tracing::warn!(worker = %ctx.worker_id, error = %err, "undecodable stage request");
            ctx.metrics.batch_refused(err.code());
            return Answer::ReplyErr(error_frame(&ctx.worker_id, err.to_body()));
        }
    };
    let started = Instant::now();
    let mut whole: Option<ErrorCode> = None;
    let outcomes = match run_batch(ctx, &request, tensors, arrived) {
        Ok(outcomes) => outcomes,
        Err(err) => {
            whole = Some(err.code());
            tracing::warn!(
                worker = %ctx.worker_id,
                batch = request.batch_id,
                error = %err,
                "batch refused"
            );
            let body = err.to_body();
            request.items.iter().map(|_| Err(body.clone())).collect()
        }
    };
    let seconds = started.elapsed().as_secs_f64();
    let compute_ms = (seconds * 1e3) as f32;
    let failed = outcomes.iter().filter(|o| o.is_err()).count();
    let item_codes: Vec<ErrorCode> = match whole {
        Some(_) => Vec::new(),
        None => outcomes
            .iter()
            .filter_map(|o| o.as_ref().err().map(|b| b.code))
            .collect(),
    };
    tracing::debug!(
        worker = %ctx.worker_id,
        batch = request.batch_id,
        items = outcomes.len(),
        failed,
        compute_ms,
        "batch answered"
    );
    let mut items = Vec::with_capacity(outcomes.len());
    let mut per_item = Vec::with_capacity(outcomes.len());
    for (item, outcome) in request.items.iter().zip(outcomes) {
        let (error, tensors) = match outcome {
            Ok(tensors) => (None, tensors),
            Err(body) => (Some(body), Vec::new()),
        };
        items.push(ItemResult {
            request_id: item.request_id,
            error,
        });
        per_item.push(tensors);
    }
    let reply = StageBatchReply {
        batch_id: request.batch_id,
        worker_id: ctx.worker_id.clone(),
        compute_ms,
        items,
    };
    let items = reply.items.len();
    match encode(&reply, &pack_item_tensors(per_item)) {
        Ok(bytes) => {
            ctx.metrics
                .batch_computed(seconds, items, whole, item_codes);
            Answer::Reply(bytes)
        }
        Err(err) => {
            ctx.metrics
                .batch_computed(seconds, items, Some(ErrorCode::Internal), []);
            let err = WorkerError::Internal(format!(
                "could not encode the reply to batch {}: {err}",
                request.batch_id
            ));
            tracing::error!(worker = %ctx.worker_id, error = %err, "reply not encoded");
            Answer::ReplyErr(error_frame(&ctx.worker_id, err.to_body()))
        }
    }
}

/// The batch-level checks, then validation and compute; `Err` fails every item alike.
fn run_batch<S: Stage>(
    ctx: &BatchContext<S>,
    request: &StageBatchRequest,
    tensors: Vec<WireTensor>,
    arrived: Instant,
) -> Result<Vec<ItemOutcome>, WorkerError> {
    let batch_id = request.batch_id;
    if request.stage != S::KIND {
        return Err(WorkerError::WrongStage {
            batch_id,
            expected: S::KIND,
            got: request.stage,
        });
    }
    if request.model != ctx.model_id {
        return Err(WorkerError::WrongModel {
            batch_id,
            expected: ctx.model_id.clone(),
            got: request.model.clone(),
        });
    }
    let n = request.items.len();
    if n > ctx.max_batch {
        return Err(WorkerError::BatchTooLarge {
            batch_id,
            items: n,
            limit: ctx.max_batch,
        });
    }
    let waited = arrived.elapsed();
    if waited > Duration::from_millis(u64::from(request.budget_ms)) {
        return Err(WorkerError::DeadlineExceeded {
            batch_id,
            waited_ms: u64::try_from(waited.as_millis()).unwrap_or(u64::MAX),
            budget_ms: request.budget_ms,
        });
    }
    let per_item = split_item_tensors(tensors, n)
        .map_err(|source| WorkerError::ItemTensorNames { batch_id, source })?;

    let mut outcomes: Vec<Option<ItemOutcome>> = Vec::with_capacity(n);
    let mut valid = Vec::with_capacity(n);
    let mut valid_at = Vec::with_capacity(n);
    for (index, (item, tensors)) in request.items.iter().zip(per_item).enumerate() {
        match ctx.stage.validate(item, ItemTensors::new(index, tensors)) {
            Ok(input) => {
                valid.push(input);
                valid_at.push(index);
                outcomes.push(None);
            }
            Err(err) => {
                tracing::debug!(batch = batch_id, item = index, error = %err, "item refused");
                outcomes.push(Some(Err(err.to_body())));
            }
        }
    }
    if !valid.is_empty() {
        // The runtime does not panic on input it validated, but a bug must cost one batch, not
        // the worker: the stage is immutable, so it is still sound after an unwind.
        let computed = catch_unwind(AssertUnwindSafe(|| compute_isolated(&ctx.stage, &valid)))
            .unwrap_or_else(|_| {
                valid
                    .iter()
                    .map(|_| {
                        Err(WorkerError::Internal(format!(
                            "the {} stage panicked while computing batch {batch_id}",
                            S::KIND
                        )))
                    })
                    .collect()
            });
        let mut flop = 0.0;
        for ((at, input), result) in valid_at.into_iter().zip(&valid).zip(computed) {
            if result.is_ok() {
                flop += ctx.stage.item_flop(input);
            }
            // Every compute error here is one item's (a failed batch is recomputed item by item),
            // but compute_isolated numbers items among the valid ones: name the batch slot.
            let result = result.map_err(|err| match err {
                WorkerError::Compute { stage, source, .. } => WorkerError::Compute {
                    stage,
                    item: Some(at),
                    source,
                },
                other => other,
            });
            if let Some(slot) = outcomes.get_mut(at) {
                *slot = Some(result.map_err(|err| err.to_body()));
            }
        }
        ctx.metrics.computed_flop(flop);
    }
    outcomes
        .into_iter()
        .map(|o| o.ok_or_else(|| WorkerError::Internal("an item was left without a result".into())))
        .collect()
}

/// The `reply_err` payload: a `StageBatchReply` frame with batch id 0, compute 0 and one item
/// `{request_id: 0, error: Some(body)}`.
///
/// Encoding so small a message cannot fail in practice; if it ever did, the payload falls back
/// to the error's text in UTF-8 so the asker still learns something.
pub(crate) fn error_frame(worker_id: &str, body: ErrorBody) -> Vec<u8> {
    let reply = StageBatchReply {
        batch_id: 0,
        worker_id: worker_id.to_owned(),
        compute_ms: 0.0,
        items: vec![ItemResult {
            request_id: 0,
            error: Some(body.clone()),
        }],
    };
    encode(&reply, &[]).unwrap_or_else(|err| {
        tracing::error!(error = %err, "could not encode an error frame");
        body.to_string().into_bytes()
    })
}
