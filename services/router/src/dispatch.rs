//! Sending one batch to one replica, retrying it elsewhere, and fanning the reply out per item.
//!
//! DESIGN.md §3: the router "retries a batch whose worker vanished on another replica while the
//! deadline allows". In: a batch of [`Pending`] items and a [`Lease`] from
//! [`crate::batcher::run_batcher`]. Out: exactly one [`StageResult`] per item still waiting, sent
//! on the item's oneshot.
//!
//! One attempt encodes a [`StageBatchRequest`] (item tensors `"<i>/<name>"`, `budget_ms` = the
//! time left before the tightest deadline in the batch) and sends it with `session.get` on the
//! replica's stage key, with the query timeout set to the time left before the *latest* deadline
//! in the batch: items with earlier deadlines are answered by their own request's timer, and the
//! rest may still use the result. (A `Querier` would fix one timeout at declaration; each batch
//! has its own deadline, so a plain `get` per batch is used.) The attempt ends with the first of:
//! - the worker's reply: a [`StageBatchReply`] frame whose `batch_id` and item ids match;
//! - the replica's liveliness token being deleted ([`Lease::gone`]): the batch fails over at
//!   once instead of waiting for its timeout;
//! - the query finishing with no reply (the queryable went away);
//! - the latest deadline (every item has been answered `deadline_exceeded` by then);
//! - router shutdown.
//!
//! A worker that answers `overloaded` computed nothing: its own queue was full, usually with other
//! routers' batches. That replica rests ([`crate::replicas::ReplicaSet::refused`]) and the batch
//! goes back to the head of the stage queue without using up an attempt, to be sent wherever
//! there is room first; it waits there like any queued item, until its deadline. The robot sees
//! `overloaded` only from this router's own full queue, which is the back-pressure it can act on.
//!
//! Any other failed attempt (vanished, no reply, an error reply, an undecodable or mismatched
//! reply) is retried on a replica the batch has not tried, if one holds the whole batch, while
//! attempts remain (`max_attempts`) and some item's deadline has not passed. When only smaller
//! replicas remain, the items go back to the head of the stage queue to be re-batched. Otherwise
//! every item gets the failure's error: `unavailable` for a vanished or silent replica, the
//! worker's own code for an error reply, `internal` for a malformed reply. Per-item errors inside
//! a good reply are final for that item only (the worker's code) and never retried: the input
//! was the problem.
//!
//! An error reply (`query.reply_err`) may carry a `StageBatchReply` frame (its first item error is
//! taken as the batch's) or plain UTF-8 text (taken as an `internal` message).
//!
//! Metrics, per attempt: the batch size and an in-flight batch when it is sent; the time to the
//! worker's reply when one came (a good reply, an error reply or a malformed one); a refused
//! batch, or a failed attempt and a retry when the batch goes out again.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::watch;
use vla_mesh_protocol::messages::{item_tensor_name, split_item_tensors};
use vla_mesh_protocol::{
    decode, encode, ErrorBody, ErrorCode, Limits, ProtocolError, StageBatchReply,
    StageBatchRequest, StageTiming, WireTensor,
};
use zenoh::query::ConsolidationMode;
use zenoh::Session;

use crate::admission::Queued;
use crate::batcher::{answer_expired, unavailable, Pending, StageContext, StageDone, StageResult};
use crate::replicas::{Lease, ReplicaId, RetryOutcome};

/// Grace added to a batch query's Zenoh timeout beyond the latest deadline, so the router's own
/// deadline timer (which knows which items are still waiting) always fires first.
const QUERY_TIMEOUT_GRACE: Duration = Duration::from_millis(50);

/// What every dispatch needs: the session, limits, retry budget and batch ids.
pub(crate) struct Dispatcher {
    /// The router's Zenoh session.
    pub session: Session,
    /// Limits for decoding worker replies.
    pub limits: Limits,
    /// Most attempts per batch item.
    pub max_attempts: u32,
    next_batch_id: AtomicU64,
}

impl Dispatcher {
    /// A dispatcher on `session`.
    pub fn new(session: Session, limits: Limits, max_attempts: u32) -> Self {
        Dispatcher {
            session,
            limits,
            max_attempts: max_attempts.max(1),
            next_batch_id: AtomicU64::new(1),
        }
    }

    fn batch_id(&self) -> u64 {
        self.next_batch_id.fetch_add(1, Ordering::Relaxed)
    }
}

/// Why one attempt failed.
#[derive(Debug)]
enum Failure {
    /// The replica's liveliness token was deleted while the batch was there.
    Vanished,
    /// The query ended without any reply.
    NoReply,
    /// The batch could not be sent.
    Send(String),
    /// The batch could not be encoded (a router bug; no replica would do better).
    Encode(String),
    /// The worker answered with an error for the whole batch.
    Worker(ErrorBody),
    /// The worker's reply did not decode or did not match the batch.
    BadReply(String),
    /// The latest deadline in the batch passed.
    Deadline,
    /// The router is shutting down.
    Shutdown,
}

impl Failure {
    /// Whether another replica might succeed.
    fn retryable(&self) -> bool {
        !matches!(
            self,
            Failure::Deadline | Failure::Shutdown | Failure::Encode(_)
        )
    }

    fn body(&self, ctx: &StageContext, worker: &str) -> ErrorBody {
        let stage = ctx.stage();
        match self {
            Failure::Vanished | Failure::NoReply => ErrorBody::new(
                ErrorCode::Unavailable,
                format!(
                    "{stage} worker {worker:?} went away while computing the batch and no other \
                     replica could take it"
                ),
            ),
            Failure::Send(msg) => ErrorBody::new(
                ErrorCode::Unavailable,
                format!("could not send the batch to {stage} worker {worker:?}: {msg}"),
            ),
            Failure::Worker(body) => ErrorBody::new(
                body.code,
                format!("{stage} worker {worker:?}: {}", body.message),
            ),
            Failure::Encode(msg) => ErrorBody::new(
                ErrorCode::Internal,
                format!("could not encode the {stage} batch: {msg}"),
            ),
            Failure::BadReply(msg) => ErrorBody::new(
                ErrorCode::Internal,
                format!("{stage} worker {worker:?} sent a bad reply: {msg}"),
            ),
            Failure::Deadline => ErrorBody::new(
                ErrorCode::DeadlineExceeded,
                format!("the deadline passed while the {stage} stage computed"),
            ),
            Failure::Shutdown => {
                ErrorBody::new(ErrorCode::Unavailable, "the router is shutting down")
            }
        }
    }
}

/// Drives one batch to completion: attempts, retries, and one answer per waiting item.
pub(crate) async fn run_batch(
    ctx: Arc<StageContext>,
    mut lease: Lease,
    mut batch: Vec<Queued<Pending>>,
    mut shutdown: watch::Receiver<bool>,
) {
    let stage = ctx.stage();
    let d = &ctx.dispatcher;
    let mut attempts = batch.iter().map(|q| q.item.attempts).max().unwrap_or(0);
    let mut tried = Vec::new();
    loop {
        if !keep_live(&mut batch, stage) {
            return;
        }
        attempts += 1;
        tried.push(lease.replica());
        ctx.metrics.batch_sent(batch.len());
        let sent_at = Instant::now();
        let result = attempt(&ctx, &mut lease, &mut batch, &mut shutdown).await;
        let replied = matches!(
            &result,
            Ok(_) | Err(Failure::Worker(_) | Failure::BadReply(_))
        );
        ctx.metrics.batch_ended(replied.then(|| sent_at.elapsed()));
        let failure = match result {
            Ok((reply, per_item)) => {
                lease.computed();
                ctx.queue.answered(sent_at.elapsed());
                deliver(&ctx, batch, reply, per_item, sent_at);
                return;
            }
            Err(failure) => failure,
        };
        let worker = lease.worker_id().to_owned();
        let refused =
            matches!(&failure, Failure::Worker(body) if body.code == ErrorCode::Overloaded);
        if refused {
            // Routine while several routers share a worker; warning each time would flood the log.
            tracing::debug!(
                model = %ctx.model, %stage, %worker, items = batch.len(),
                "worker refused the batch as overloaded; requeued"
            );
            ctx.metrics.batch_refused();
        } else {
            tracing::warn!(
                model = %ctx.model, %stage, %worker, items = batch.len(), attempt = attempts,
                failure = ?failure, "batch attempt failed"
            );
            ctx.metrics.batch_failed();
        }
        // Release the failed replica's load before choosing the next one.
        let replica = lease.replica();
        drop(lease);
        if !keep_live(&mut batch, stage) {
            return;
        }
        if refused {
            requeue_refused(&ctx, replica, batch, attempts - 1);
            return;
        }
        if !failure.retryable() || attempts >= d.max_attempts {
            fail_all(batch, failure.body(&ctx, &worker));
            return;
        }
        match ctx
            .replicas
            .retry_lease(&ctx.model, stage, &tried, batch.len())
        {
            RetryOutcome::Leased(next) => {
                ctx.metrics.batch_retried();
                lease = next;
            }
            RetryOutcome::TooBig => {
                ctx.metrics.batch_retried();
                for q in &mut batch {
                    q.item.attempts = attempts;
                }
                ctx.queue.requeue_front(batch);
                return;
            }
            RetryOutcome::NoneUntried => {
                fail_all(batch, failure.body(&ctx, &worker));
                return;
            }
            RetryOutcome::NoReplicas => {
                fail_all(batch, unavailable(&ctx.model, stage));
                return;
            }
        }
    }
}

/// Puts a batch that `replica` refused as overloaded back at the head of the queue, its items
/// keeping `attempts`, and rests the replica; the batcher is woken when the rest is over, as
/// nothing else may happen at that replica meanwhile.
fn requeue_refused(
    ctx: &StageContext,
    replica: ReplicaId,
    mut batch: Vec<Queued<Pending>>,
    attempts: u32,
) {
    if let Some(rest) = ctx.replicas.refused(&ctx.model, ctx.stage(), replica) {
        let wake = Arc::clone(&ctx.wake);
        tokio::spawn(async move {
            tokio::time::sleep(rest).await;
            wake.notify_one();
        });
    }
    for q in &mut batch {
        q.item.attempts = attempts;
    }
    ctx.queue.requeue_front(batch);
}

/// Drops items nobody waits for and answers those past their deadline; false when none is left.
fn keep_live(batch: &mut Vec<Queued<Pending>>, stage: vla_mesh_protocol::Stage) -> bool {
    let now = Instant::now();
    let mut kept = Vec::with_capacity(batch.len());
    for q in batch.drain(..) {
        if q.item.reply.is_closed() {
            continue;
        }
        if q.deadline <= now {
            answer_expired(q, stage);
            continue;
        }
        kept.push(q);
    }
    *batch = kept;
    !batch.is_empty()
}

fn fail_all(batch: Vec<Queued<Pending>>, body: ErrorBody) {
    for q in batch {
        q.item.answer(Err(body.clone()));
    }
}

/// One attempt on `lease`'s replica.
async fn attempt(
    ctx: &StageContext,
    lease: &mut Lease,
    batch: &mut [Queued<Pending>],
    shutdown: &mut watch::Receiver<bool>,
) -> Result<(StageBatchReply, Vec<Vec<WireTensor>>), Failure> {
    let d = &ctx.dispatcher;
    let now = Instant::now();
    let (Some(earliest), Some(latest)) = (
        batch.iter().map(|q| q.deadline).min(),
        batch.iter().map(|q| q.deadline).max(),
    ) else {
        return Err(Failure::Deadline);
    };
    let budget_ms = earliest.saturating_duration_since(now).as_millis();
    let request = StageBatchRequest {
        batch_id: d.batch_id(),
        model: ctx.model.clone(),
        stage: ctx.stage(),
        items: batch.iter().map(|q| q.item.item.clone()).collect(),
        budget_ms: u32::try_from(budget_ms).unwrap_or(u32::MAX),
    };
    let frame = encode_batch(&request, batch).map_err(|e| Failure::Encode(e.to_string()))?;
    let timeout = latest.saturating_duration_since(now) + QUERY_TIMEOUT_GRACE;
    let replies = d
        .session
        .get(lease.stage_key())
        .payload(frame)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(|e| Failure::Send(e.to_string()))?;
    let reply = tokio::select! {
        reply = replies.recv_async() => reply.map_err(|_| Failure::NoReply)?,
        _ = lease.gone() => return Err(Failure::Vanished),
        _ = tokio::time::sleep_until(latest.into()) => return Err(Failure::Deadline),
        _ = shutdown.wait_for(|s| *s) => return Err(Failure::Shutdown),
    };
    match reply.result() {
        Ok(sample) => parse_reply(&sample.payload().to_bytes(), &request, &d.limits),
        Err(err) => {
            let bytes = err.payload().to_bytes();
            Err(Failure::Worker(error_reply_body(&bytes, &d.limits)))
        }
    }
}

/// Encodes the batch frame, moving each item's tensors in under `"<i>/<name>"` and back out, so
/// large image tensors are copied once (into the frame) rather than cloned first.
fn encode_batch(
    request: &StageBatchRequest,
    batch: &mut [Queued<Pending>],
) -> Result<Vec<u8>, ProtocolError> {
    let mut flat = Vec::new();
    let mut counts = Vec::with_capacity(batch.len());
    for (i, q) in batch.iter_mut().enumerate() {
        counts.push(q.item.inputs.len());
        for mut tensor in q.item.inputs.drain(..) {
            tensor.name = item_tensor_name(i, &tensor.name);
            flat.push(tensor);
        }
    }
    let frame = encode(request, &flat);
    let mut flat = flat.into_iter();
    for (q, count) in batch.iter_mut().zip(counts) {
        for mut tensor in flat.by_ref().take(count) {
            if let Some((_, base)) = tensor.name.split_once('/') {
                tensor.name = base.to_owned();
            }
            q.item.inputs.push(tensor);
        }
    }
    frame
}

/// Decodes and checks a worker's reply against the request it answers.
fn parse_reply(
    bytes: &[u8],
    request: &StageBatchRequest,
    limits: &Limits,
) -> Result<(StageBatchReply, Vec<Vec<WireTensor>>), Failure> {
    let (reply, tensors) =
        decode::<StageBatchReply>(bytes, limits).map_err(|e| Failure::BadReply(e.to_string()))?;
    if reply.batch_id != request.batch_id {
        return Err(Failure::BadReply(format!(
            "batch_id {} answers batch {}",
            reply.batch_id, request.batch_id
        )));
    }
    let ids_match = reply.items.len() == request.items.len()
        && reply
            .items
            .iter()
            .zip(&request.items)
            .all(|(r, q)| r.request_id == q.request_id);
    if !ids_match {
        return Err(Failure::BadReply(format!(
            "{} item results do not match the {} items sent, in order",
            reply.items.len(),
            request.items.len()
        )));
    }
    let per_item = split_item_tensors(tensors, request.items.len())
        .map_err(|e| Failure::BadReply(e.to_string()))?;
    Ok((reply, per_item))
}

/// The whole-batch error in an error reply's payload.
fn error_reply_body(bytes: &[u8], limits: &Limits) -> ErrorBody {
    if let Ok((reply, _)) = decode::<StageBatchReply>(bytes, limits) {
        if let Some(body) = reply.items.into_iter().find_map(|i| i.error) {
            return body;
        }
        return ErrorBody::new(ErrorCode::Internal, "error reply without an item error");
    }
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(512)]).into_owned();
    ErrorBody::new(ErrorCode::Internal, text)
}

/// Sends each item its result from a good reply.
fn deliver(
    ctx: &StageContext,
    batch: Vec<Queued<Pending>>,
    reply: StageBatchReply,
    per_item: Vec<Vec<WireTensor>>,
    sent_at: Instant,
) {
    let stage = ctx.stage();
    let size = u32::try_from(batch.len()).unwrap_or(u32::MAX);
    for ((q, result), tensors) in batch.into_iter().zip(reply.items).zip(per_item) {
        let timing = StageTiming {
            stage: stage.as_str().to_owned(),
            queue_ms: millis(sent_at.saturating_duration_since(q.enqueued)),
            compute_ms: reply.compute_ms,
            batch_size: size,
        };
        let outcome: StageResult = match result.error {
            Some(body) => Err(ErrorBody::new(
                body.code,
                format!("{stage} worker {:?}: {}", reply.worker_id, body.message),
            )),
            None => ctx
                .spec
                .check_outputs(tensors)
                .map(|outputs| StageDone { outputs, timing })
                .map_err(|msg| {
                    ErrorBody::new(
                        ErrorCode::Internal,
                        format!("worker {:?}: {msg}", reply.worker_id),
                    )
                }),
        };
        q.item.answer(outcome);
    }
}

/// A duration in milliseconds, as the wire's f32.
pub(crate) fn millis(d: Duration) -> f32 {
    (d.as_secs_f64() * 1000.0) as f32
}

#[cfg(test)]
mod tests {
    use tokio::sync::oneshot;
    use vla_mesh_protocol::{BatchItem, ItemResult, Stage};

    use super::*;

    fn pending(id: u64, value: f32) -> (Queued<Pending>, oneshot::Receiver<StageResult>) {
        let (tx, rx) = oneshot::channel();
        let now = Instant::now();
        let item = Pending {
            item: BatchItem::new(id, format!("r{id}")),
            inputs: vec![WireTensor::from_f32("proprio", vec![2], &[value, value]).unwrap()],
            reply: tx,
            attempts: 0,
        };
        let q = Queued {
            item,
            enqueued: now,
            deadline: now + Duration::from_secs(1),
        };
        (q, rx)
    }

    #[test]
    fn batch_frames_carry_indexed_item_tensors_and_items_keep_theirs() {
        let (a, _ra) = pending(1, 1.0);
        let (b, _rb) = pending(2, 2.0);
        let mut batch = vec![a, b];
        let request = StageBatchRequest {
            batch_id: 9,
            model: "m".into(),
            stage: Stage::Flow,
            items: batch.iter().map(|q| q.item.item.clone()).collect(),
            budget_ms: 100,
        };
        let frame = encode_batch(&request, &mut batch).unwrap();
        let (back, tensors) = decode::<StageBatchRequest>(&frame, &Limits::default()).unwrap();
        assert_eq!(back, request);
        let names: Vec<&str> = tensors.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["0/proprio", "1/proprio"]);
        assert_eq!(tensors[1].to_f32().unwrap(), [2.0, 2.0]);
        assert_eq!(batch[0].item.inputs[0].name, "proprio");
        assert_eq!(batch[1].item.inputs[0].to_f32().unwrap(), [2.0, 2.0]);
    }

    fn request() -> StageBatchRequest {
        StageBatchRequest {
            batch_id: 4,
            model: "m".into(),
            stage: Stage::Flow,
            items: vec![BatchItem::new(1, "a"), BatchItem::new(2, "b")],
            budget_ms: 10,
        }
    }

    fn reply(batch_id: u64, ids: &[u64]) -> StageBatchReply {
        StageBatchReply {
            batch_id,
            worker_id: "w".into(),
            compute_ms: 1.0,
            items: ids
                .iter()
                .map(|&request_id| ItemResult {
                    request_id,
                    error: None,
                })
                .collect(),
        }
    }

    #[test]
    fn replies_for_another_batch_or_other_items_are_refused() {
        let limits = Limits::default();
        let t = WireTensor::from_f32("1/actions", vec![1], &[0.5]).unwrap();
        let good = encode(&reply(4, &[1, 2]), std::slice::from_ref(&t)).unwrap();
        let (_, per_item) = parse_reply(&good, &request(), &limits).unwrap();
        assert!(per_item[0].is_empty());
        assert_eq!(per_item[1][0].name, "actions");
        for bad in [reply(5, &[1, 2]), reply(4, &[2, 1]), reply(4, &[1])] {
            let frame = encode(&bad, &[]).unwrap();
            assert!(matches!(
                parse_reply(&frame, &request(), &limits),
                Err(Failure::BadReply(_))
            ));
        }
        assert!(matches!(
            parse_reply(b"garbage", &request(), &limits),
            Err(Failure::BadReply(_))
        ));
    }

    #[test]
    fn error_replies_yield_the_workers_code_or_an_internal_text() {
        let limits = Limits::default();
        let mut r = reply(4, &[1]);
        r.items[0].error = Some(ErrorBody::new(ErrorCode::Overloaded, "queue full"));
        let frame = encode(&r, &[]).unwrap();
        assert_eq!(
            error_reply_body(&frame, &limits).code,
            ErrorCode::Overloaded
        );
        let text = error_reply_body(b"cannot decode", &limits);
        assert_eq!(text.code, ErrorCode::Internal);
        assert_eq!(text.message, "cannot decode");
    }
}
