//! The per-(model, stage) batching loop and the stage queue it drains.
//!
//! DESIGN.md §3: the router "forms batches per stage from many robots (max batch size, max queue
//! delay), pipelines stages (batch k in the LLM while batch k+1 is in vision)".
//!
//! In: [`Pending`] stage items pushed by the request tasks of [`crate::server`] through a
//! [`StageQueue`] (a mutex around the pure [`AdmissionQueue`] plus a wake-up). Out: batches,
//! each with a [`Lease`] on one replica, handed to [`crate::dispatch::run_batch`] on their own
//! task, so the loop goes straight back to forming the next batch while earlier ones compute
//! (several batches in flight per stage; the stages of a model run concurrently).
//!
//! One loop turn:
//! 1. nothing queued: sleep until a push wakes the loop;
//! 2. the stage has no live replica: every queued item is answered `unavailable` at once (a
//!    robot should fall back now rather than wait out its deadline for a worker that may not
//!    return; items of a batch already in flight are retried on a surviving replica instead);
//! 3. every replica is full: sleep until a batch completes or a replica appears;
//! 4. the best replica has room for `n = min(max_batch, room)` items: if fewer than `n` are
//!    queued and the oldest has waited less than `max_queue_delay`, wait for more (a push, a
//!    change, or the delay running out); otherwise take up to `n` items, oldest first, within the
//!    frame byte budget, and dispatch them.
//!
//! Waiting for more is what lets batches form across robots whose requests arrive at different
//! moments; it matters most for the flow stage, whose cost barely grows with the batch. Every
//! wake-up (push, lease release, replica change) goes through one [`Notify`] whose permit
//! survives until the loop next waits, so no event is lost between a check and the wait.
//!
//! Metrics: the queue-depth gauge is set after every change of the queue ([`StageQueue::with`]),
//! and each item's time in the queue is observed when its batch is popped.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch, Notify};
use vla_mesh_protocol::{BatchItem, ErrorBody, ErrorCode, Stage, StageTiming, WireTensor};

use crate::admission::{AdmissionQueue, BatchLimits, Queued, Rejection};
use crate::dispatch::{self, Dispatcher};
use crate::metrics::StageMetrics;
use crate::model::StageSpec;
use crate::replicas::{LeaseOutcome, ReplicaSet};

/// What a stage gives back for one item: its outputs and timing, or the error to answer with.
pub(crate) type StageResult = Result<StageDone, ErrorBody>;

/// One item's successful stage result.
#[derive(Debug)]
pub(crate) struct StageDone {
    /// The stage's outputs for the item, names without the item prefix.
    pub outputs: Vec<WireTensor>,
    /// Queue and compute time, and the batch size.
    pub timing: StageTiming,
}

/// One request's item waiting for a stage.
#[derive(Debug)]
pub(crate) struct Pending {
    /// The batch item metadata sent to the worker.
    pub item: BatchItem,
    /// The stage's input tensors for this item, names without the item prefix.
    pub inputs: Vec<WireTensor>,
    /// Where the item's result goes; closed once the request was answered (deadline).
    pub reply: oneshot::Sender<StageResult>,
    /// Batch attempts this item has been through already (a requeued retry keeps its count).
    pub attempts: u32,
}

impl Pending {
    /// Bytes this item adds to a batch frame.
    pub fn cost(&self) -> usize {
        self.inputs.iter().map(|t| t.data.len() + 64).sum::<usize>() + 128
    }

    /// Answers the item; a request that is no longer waiting is ignored.
    pub fn answer(self, result: StageResult) {
        let _ = self.reply.send(result);
    }
}

/// Batching settings of one stage.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BatchSettings {
    /// Most items per batch (also bounded by the chosen replica's free capacity).
    pub max_batch: usize,
    /// Longest a queued item waits for companions before a partial batch leaves.
    pub max_delay: Duration,
    /// Most tensor bytes per batch, so the batch frame stays under the frame limit.
    pub max_bytes: usize,
}

/// The handle to one stage's queue: request tasks push into it, the batcher drains it. Every
/// change goes through [`StageQueue::with`], which keeps the queue-depth gauge current.
pub(crate) struct StageQueue {
    queue: Mutex<AdmissionQueue<Pending>>,
    wake: Arc<Notify>,
    metrics: Arc<StageMetrics>,
    /// The round trips (batch sent to reply) of the stage's last answered batches, oldest first.
    recent_answers: Mutex<VecDeque<Duration>>,
}

/// Answered batches [`StageQueue::fastest_recent`] looks back over: enough that one fast batch
/// lingers for a while, few enough that a slower replacement model shows within seconds.
const RECENT_ANSWERS: usize = 16;

impl StageQueue {
    /// A queue of `capacity` items woken through `wake`, its depth reported to `metrics`.
    pub fn new(capacity: usize, wake: Arc<Notify>, metrics: Arc<StageMetrics>) -> Self {
        StageQueue {
            queue: Mutex::new(AdmissionQueue::new(capacity)),
            wake,
            metrics,
            recent_answers: Mutex::new(VecDeque::with_capacity(RECENT_ANSWERS)),
        }
    }

    fn lock(&self) -> MutexGuard<'_, AdmissionQueue<Pending>> {
        self.queue.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Runs `f` on the locked queue, then records its depth.
    pub fn with<R>(&self, f: impl FnOnce(&mut AdmissionQueue<Pending>) -> R) -> R {
        let mut queue = self.lock();
        let out = f(&mut queue);
        self.metrics.queue_depth(queue.len());
        out
    }

    /// Admits `item` (due at `deadline`) or refuses it at once, saying why. A refused item is
    /// dropped here: its request task holds the other end of its oneshot and answers itself.
    pub fn push(&self, item: Pending, deadline: Instant) -> Result<(), Rejection> {
        let result = self.with(|q| {
            q.push(item, deadline, Instant::now())
                .map_err(|rejected| rejected.reason)
        });
        if result.is_ok() {
            self.wake.notify_one();
        }
        result
    }

    /// A batch of this stage was answered `took` after it was sent.
    pub fn answered(&self, took: Duration) {
        let mut recent = self
            .recent_answers
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        if recent.len() == RECENT_ANSWERS {
            recent.pop_front();
        }
        recent.push_back(took);
    }

    /// The fastest of the stage's last answered batches (none before the first): as far as the
    /// router has seen lately, no item sent to the stage now is answered sooner. The fastest, not
    /// a typical time, so that a request is refused for it only when it truly cannot make it.
    pub fn fastest_recent(&self) -> Option<Duration> {
        let recent = self
            .recent_answers
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        recent.iter().min().copied()
    }

    /// Puts already-admitted items back at the head (a failed batch that no single replica
    /// could retry whole).
    pub fn requeue_front(&self, items: Vec<Queued<Pending>>) {
        self.with(|q| q.requeue_front(items));
        self.wake.notify_one();
    }
}

/// Everything one stage's batcher and its dispatch tasks share.
pub(crate) struct StageContext {
    /// The model id.
    pub model: String,
    /// The stage's spec (inputs, outputs, noise).
    pub spec: StageSpec,
    /// The queue.
    pub queue: Arc<StageQueue>,
    /// The wake-up shared with the queue and the replica set.
    pub wake: Arc<Notify>,
    /// All replicas.
    pub replicas: Arc<ReplicaSet>,
    /// Sends batches.
    pub dispatcher: Arc<Dispatcher>,
    /// Batch limits.
    pub settings: BatchSettings,
    /// This (model, stage)'s metrics.
    pub metrics: Arc<StageMetrics>,
}

impl StageContext {
    /// The stage.
    pub fn stage(&self) -> Stage {
        self.spec.stage
    }
}

/// Answers an item whose deadline passed while it was queued.
pub(crate) fn answer_expired(entry: Queued<Pending>, stage: Stage) {
    let body = ErrorBody::new(
        ErrorCode::DeadlineExceeded,
        format!("the deadline passed while the request waited for the {stage} stage"),
    );
    entry.item.answer(Err(body));
}

/// Runs one stage's batching loop until `shutdown` turns true.
pub(crate) async fn run_batcher(ctx: Arc<StageContext>, mut shutdown: watch::Receiver<bool>) {
    let stage = ctx.stage();
    loop {
        // A dropped sender means the router is gone as surely as an explicit shutdown.
        if *shutdown.borrow() || shutdown.has_changed().is_err() {
            break;
        }
        let now = Instant::now();
        let (expired, len, oldest) = ctx.queue.with(|queue| {
            let expired = queue.sweep_expired(now);
            (expired, queue.len(), queue.oldest_enqueued())
        });
        for entry in expired {
            answer_expired(entry, stage);
        }
        let Some(oldest) = oldest.filter(|_| len > 0) else {
            wait(&ctx.wake, &mut shutdown, None).await;
            continue;
        };
        let room = match ctx.replicas.room(&ctx.model, stage) {
            None => {
                fail_queued_unavailable(&ctx);
                continue;
            }
            Some(0) => {
                wait(&ctx.wake, &mut shutdown, None).await;
                continue;
            }
            Some(room) => room,
        };
        let target = room.min(ctx.settings.max_batch).max(1);
        let ready_at = oldest + ctx.settings.max_delay;
        if len < target && now < ready_at {
            wait(&ctx.wake, &mut shutdown, Some(ready_at)).await;
            continue;
        }
        let mut lease = match ctx.replicas.try_lease(&ctx.model, stage, target) {
            LeaseOutcome::Leased(lease) => lease,
            // Room vanished between the look and the lease (a retry took it, or the replica
            // went away): look again.
            LeaseOutcome::AllBusy | LeaseOutcome::NoReplicas => continue,
        };
        let limits = BatchLimits {
            max_items: lease.items(),
            max_bytes: ctx.settings.max_bytes,
        };
        let popped_at = Instant::now();
        let popped = ctx.queue.with(|queue| {
            queue.pop_batch(limits, popped_at, |p| !p.reply.is_closed(), Pending::cost)
        });
        for entry in popped.expired {
            answer_expired(entry, stage);
        }
        if popped.batch.is_empty() {
            continue;
        }
        for entry in &popped.batch {
            ctx.metrics
                .dequeued(popped_at.saturating_duration_since(entry.enqueued));
        }
        lease.shrink_to(popped.batch.len());
        let ctx2 = Arc::clone(&ctx);
        let shutdown2 = shutdown.clone();
        tokio::spawn(dispatch::run_batch(ctx2, lease, popped.batch, shutdown2));
    }
}

/// Answers every queued item `unavailable`: the stage has no live replica.
fn fail_queued_unavailable(ctx: &StageContext) {
    let drained = ctx.queue.with(|queue| queue.drain());
    if drained.is_empty() {
        return;
    }
    tracing::warn!(
        model = %ctx.model, stage = %ctx.stage(), requests = drained.len(),
        "no live replica: answering queued requests unavailable"
    );
    for entry in drained {
        entry.item.answer(Err(unavailable(&ctx.model, ctx.stage())));
    }
}

/// The error for "no live replica of this stage".
pub(crate) fn unavailable(model: &str, stage: Stage) -> ErrorBody {
    ErrorBody::new(
        ErrorCode::Unavailable,
        format!("no live {stage} worker for model {model:?}"),
    )
}

/// Waits for a wake-up, shutdown, or `until`.
async fn wait(wake: &Notify, shutdown: &mut watch::Receiver<bool>, until: Option<Instant>) {
    let sleep = async {
        match until {
            Some(t) => tokio::time::sleep_until(t.into()).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = wake.notified() => {}
        _ = shutdown.wait_for(|s| *s) => {}
        _ = sleep => {}
    }
}
