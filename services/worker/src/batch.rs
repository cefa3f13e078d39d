//! The worker's own bounded queue, between Zenoh's callback and the serving loop.
//!
//! Zenoh calls [`Admission::admit`] on its own thread for every query on the stage key. The
//! query goes at once into a bounded queue of `queue_depth` slots, stamped with its arrival time
//! (the batch's `budget_ms` is measured from it); when the queue is full it is answered
//! `overloaded` right there, and after shutdown began, `unavailable`, both with the crate's
//! `reply_err` error frame. Nothing in the callback blocks or decodes, so Zenoh's thread is never
//! held up by a busy worker (its own default FIFO would block when full). The serving loop pulls
//! from the queue only when a compute slot is free, so the queue holds batches waiting, not
//! batches computing.
//!
//! Every refusal here is counted as a batch answered `overloaded` or `unavailable`.

use std::time::Instant;

use tokio::sync::mpsc::{self, error::TrySendError};
use vla_mesh_protocol::ErrorCode;
use zenoh::query::Query;
use zenoh::Wait;

use crate::metrics::WorkerMetrics;

/// A query waiting for a compute slot. Holding it keeps the query open: Zenoh sends the final
/// response only when the last clone of a `Query` is dropped.
pub(crate) struct Pending {
    /// The query, answered exactly once by whoever takes it.
    pub query: Query,
    /// When Zenoh handed it over.
    pub arrived: Instant,
}

/// The callback's end of the queue.
pub(crate) struct Admission {
    tx: mpsc::Sender<Pending>,
    overloaded: Vec<u8>,
    closed: Vec<u8>,
    metrics: WorkerMetrics,
}

/// A queue of `depth` slots (at least 1). `overloaded` and `closed` are the pre-encoded
/// `reply_err` frames for a full queue and for a worker shutting down; refusals are counted in
/// `metrics`.
pub(crate) fn queue(
    depth: usize,
    overloaded: Vec<u8>,
    closed: Vec<u8>,
    metrics: WorkerMetrics,
) -> (Admission, mpsc::Receiver<Pending>) {
    // tokio's channel panics on 0; WorkerConfig::validate refuses 0 before we get here.
    let (tx, rx) = mpsc::channel(depth.max(1));
    (
        Admission {
            tx,
            overloaded,
            closed,
            metrics,
        },
        rx,
    )
}

impl Admission {
    /// Queues `query`, or answers it at once when the queue is full or closed.
    pub fn admit(&self, query: Query) {
        let pending = Pending {
            query,
            arrived: Instant::now(),
        };
        match self.tx.try_send(pending) {
            Ok(()) => {}
            Err(TrySendError::Full(pending)) => {
                tracing::debug!("queue full: answering overloaded");
                self.metrics.batch_refused(ErrorCode::Overloaded);
                refuse(&pending.query, &self.overloaded);
            }
            Err(TrySendError::Closed(pending)) => {
                self.metrics.batch_refused(ErrorCode::Unavailable);
                refuse(&pending.query, &self.closed);
            }
        }
    }
}

/// Answers `query` with `reply_err(frame)`.
pub(crate) fn refuse(query: &Query, frame: &[u8]) {
    if let Err(err) = query.reply_err(frame.to_vec()).wait() {
        tracing::warn!(error = %err, "could not send an error reply");
    }
}

/// Closes the queue and answers everything still in it with `frame` (`unavailable`).
pub(crate) fn refuse_remaining(
    rx: &mut mpsc::Receiver<Pending>,
    frame: &[u8],
    metrics: &WorkerMetrics,
) {
    rx.close();
    while let Ok(pending) = rx.try_recv() {
        metrics.batch_refused(ErrorCode::Unavailable);
        refuse(&pending.query, frame);
    }
}
