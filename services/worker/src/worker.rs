//! The Zenoh side of a worker: its queryables, its liveliness token and the serving loop.
//!
//! [`start`] loads the stage on a blocking thread, then declares, in this order, the stage
//! queryable (its callback feeds `batch`'s bounded queue), the info queryable (answered from a
//! pre-encoded `WorkerInfo` frame) and the liveliness token, so that anyone who sees the token can
//! query at once. The serving loop takes a compute slot (there are `capacity`), then a queued
//! query, and computes it on a blocking thread with `process::answer`, which also sends the reply:
//! the `Query` is held until then, so each gets exactly one answer. Every
//! `ceiling_recheck`, a loop that finds the worker idle measures the arithmetic ceiling again
//! while it holds every slot.
//!
//! Stopping (a [`WorkerHandle::stop`], the end of [`WorkerHandle::serve_until`]'s future, or
//! dropping the handle) closes the queue, so queries still queued and any that arrive from then
//! on are answered `unavailable` at once; waits for computing batches to finish and reply; then
//! undeclares the liveliness token (its Delete tells the router this replica is gone) and only
//! then the queryables. Keeping the stage queryable until last means a query in flight during
//! shutdown gets an explicit `unavailable` rather than an empty reply set.
//!
//! Metrics ([`crate::metrics`]): once the token is declared, the stage's precision and kernel
//! are logged and exported and the worker turns ready; stopping turns it not ready before
//! anything else, so a load balancer stops sending first. Each computing batch holds an
//! in-flight mark for as long as its blocking task runs.

use std::future::Future;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, watch, Semaphore};
use tokio::task::JoinHandle;
use tokio::time::MissedTickBehavior;
use vla_mesh_protocol::{encode, keys, ErrorCode, WorkerInfo, WorkerToken};
use vla_runtime::precision::Precision;
use zenoh::key_expr::KeyExpr;
use zenoh::liveliness::LivelinessToken;
use zenoh::query::{Query, Queryable};
use zenoh::{Session, Wait};

use crate::batch::{self, Pending};
use crate::metrics::{kernel_label, WorkerMetrics};
use crate::process::{self, Answer, BatchContext};
use crate::stages::{weights_fingerprint, Stage};
use crate::{WorkerConfig, WorkerError};

/// A running worker. Dropping it stops the worker too, without waiting.
#[derive(Debug)]
pub struct WorkerHandle {
    token: WorkerToken,
    metrics: WorkerMetrics,
    stop: watch::Sender<bool>,
    task: JoinHandle<Result<(), WorkerError>>,
}

impl WorkerHandle {
    /// The worker's metrics: its registry and its readiness.
    pub fn metrics(&self) -> &WorkerMetrics {
        &self.metrics
    }

    /// What the worker announces: fleet, stage, model, worker id and max items per batch.
    pub fn token(&self) -> &WorkerToken {
        &self.token
    }

    /// The worker's id.
    pub fn worker_id(&self) -> &str {
        &self.token.worker_id
    }

    /// Stops the worker and waits until its queryables and token are undeclared.
    pub async fn stop(self) -> Result<(), WorkerError> {
        // A send error means the loop already ended; its result is in the task either way.
        let _ = self.stop.send(true);
        join(self.task).await
    }

    /// Serves until `shutdown` resolves, then stops; returns early if the worker fails.
    pub async fn serve_until(
        mut self,
        shutdown: impl Future<Output = ()>,
    ) -> Result<(), WorkerError> {
        tokio::select! {
            () = shutdown => self.stop().await,
            result = &mut self.task => flatten(result),
        }
    }
}

async fn join(task: JoinHandle<Result<(), WorkerError>>) -> Result<(), WorkerError> {
    flatten(task.await)
}

fn flatten(
    result: Result<Result<(), WorkerError>, tokio::task::JoinError>,
) -> Result<(), WorkerError> {
    result.map_err(|err| WorkerError::Internal(format!("the serving loop died: {err}")))?
}

/// Everything declared on the session, undeclared in order on stop.
struct Declared {
    stage: Queryable<()>,
    info: Queryable<()>,
    token: LivelinessToken,
    /// Dropping the last handle of a zenoh session closes it, undeclaring everything above: the
    /// worker holds one for as long as it serves.
    _session: Session,
}

/// Loads stage `S` and declares it on `session`, recording into `metrics`; see the module docs.
pub(crate) async fn start<S: Stage>(
    session: Session,
    config: WorkerConfig,
    metrics: WorkerMetrics,
) -> Result<WorkerHandle, WorkerError> {
    let token = config.token()?;
    let stage_key = token.stage_key()?;
    let info_key = keys::worker_info(
        &config.fleet,
        config.stage,
        &config.model_id,
        &config.worker_id,
    )?;
    let live_key = token.key()?;
    let reply_key = key_expr(&stage_key)?;
    let info_reply_key = key_expr(&info_key)?;

    let load_config = config.clone();
    let (stage, fingerprint, ceiling) = tokio::task::spawn_blocking(move || {
        let stage = S::load(&load_config)?;
        let path = S::weights_file(&load_config);
        let fingerprint = weights_fingerprint(&path).unwrap_or_else(|err| {
            tracing::warn!(path = %path.display(), error = %err, "no weights fingerprint");
            "unknown".to_owned()
        });
        // About 75 ms of every compute thread, once, so that a dashboard can show the share
        // of the CPU the stage gets; measured before the queryable exists, so nothing waits.
        let threads = vla_runtime::compute_threads();
        let ceiling = vla_runtime::arithmetic_ceiling(stage.precision(), threads)
            .inspect_err(|err| {
                tracing::info!(stage = %S::KIND, error = %err, "no arithmetic ceiling to export");
            })
            .ok();
        Ok::<_, WorkerError>((stage, fingerprint, ceiling))
    })
    .await
    .map_err(|err| WorkerError::Internal(format!("loading the {} stage died: {err}", S::KIND)))??;

    let precision = stage.precision();
    let kernel = kernel_label(precision, stage.kernel());
    tracing::info!(
        stage = %S::KIND,
        %precision,
        kernel,
        detection = %vla_runtime::precision::kernel_report(),
        ceiling_gflops = ceiling.map(|c| c.gflops),
        threads = ceiling.map(|c| c.threads),
        "compute kernel"
    );
    tracing::info!(
        stage = %S::KIND,
        model = %config.model_id,
        worker = %config.worker_id,
        key = %stage_key,
        token = %live_key,
        capacity = config.capacity,
        queue_depth = config.queue_depth,
        max_batch = config.max_batch,
        weights = %fingerprint,
        "serving {}",
        stage.describe()
    );

    if config.capacity as usize + config.queue_depth < config.max_batch {
        tracing::warn!(
            stage = %S::KIND,
            capacity = config.capacity,
            queue_depth = config.queue_depth,
            max_batch = config.max_batch,
            "a router may send up to max_batch one-item batches here; those beyond capacity + \
             queue_depth will be answered overloaded"
        );
    }
    let worker_id = config.worker_id.clone();
    let overloaded = process::error_frame(
        &worker_id,
        WorkerError::Overloaded {
            worker_id: worker_id.clone(),
            capacity: config.capacity,
            queue_depth: config.queue_depth,
        }
        .to_body(),
    );
    let closed = process::error_frame(
        &worker_id,
        WorkerError::ShuttingDown {
            worker_id: worker_id.clone(),
        }
        .to_body(),
    );
    let info_frame = encode(
        &WorkerInfo {
            worker_id: worker_id.clone(),
            stage: S::KIND,
            model: config.model_id.clone(),
            capacity: token.capacity,
            model_fingerprint: fingerprint,
            kernel: kernel.to_owned(),
        },
        &[],
    )?;

    let (admission, queue) = batch::queue(
        config.queue_depth,
        overloaded,
        closed.clone(),
        metrics.clone(),
    );
    let stage_queryable = session
        .declare_queryable(stage_key)
        .callback(move |query| admission.admit(query))
        .await
        .map_err(|err| WorkerError::zenoh("declaring the stage queryable", err))?;
    let info_queryable = session
        .declare_queryable(info_key)
        .callback(move |query| answer_info(&query, &info_reply_key, &info_frame))
        .await
        .map_err(|err| WorkerError::zenoh("declaring the info queryable", err))?;
    let live_token = session
        .liveliness()
        .declare_token(live_key)
        .await
        .map_err(|err| WorkerError::zenoh("declaring the liveliness token", err))?;

    let ctx = Arc::new(BatchContext {
        stage,
        model_id: config.model_id.clone(),
        worker_id,
        max_batch: config.max_batch,
        limits: config.limits.clone(),
        metrics: metrics.clone(),
    });
    let declared = Declared {
        stage: stage_queryable,
        info: info_queryable,
        token: live_token,
        _session: session,
    };
    let (stop_tx, stop_rx) = watch::channel(false);
    let loop_ = ServeLoop {
        ctx,
        reply_key,
        capacity: config.capacity,
        closed,
        precision,
        ceiling_recheck: config.ceiling_recheck,
    };
    let task = tokio::spawn(loop_.run(queue, declared, stop_rx));
    metrics.serving(precision, kernel, ceiling.as_ref());
    Ok(WorkerHandle {
        token,
        metrics,
        stop: stop_tx,
        task,
    })
}

fn key_expr(key: &str) -> Result<KeyExpr<'static>, WorkerError> {
    KeyExpr::try_from(key.to_owned())
        .map_err(|err| WorkerError::zenoh("parsing a key expression", err))
}

fn answer_info(query: &Query, key: &KeyExpr<'static>, frame: &[u8]) {
    if let Err(err) = query.reply(key.clone(), frame.to_vec()).wait() {
        tracing::warn!(error = %err, "could not answer a worker info query");
    }
}

/// What the serving loop does next while it holds a compute slot.
enum Next {
    Batch(Pending),
    Recheck,
    Stop,
}

struct ServeLoop<S> {
    ctx: Arc<BatchContext<S>>,
    reply_key: KeyExpr<'static>,
    capacity: u32,
    closed: Vec<u8>,
    precision: Precision,
    ceiling_recheck: Duration,
}

impl<S: Stage> ServeLoop<S> {
    async fn run(
        self,
        mut queue: mpsc::Receiver<Pending>,
        declared: Declared,
        mut stop: watch::Receiver<bool>,
    ) -> Result<(), WorkerError> {
        let slots = Arc::new(Semaphore::new(self.capacity as usize));
        // Workers started together would measure together and read each other's load: a
        // random phase keeps their measurements apart.
        let phase = 0.5 + rand::random::<f64>();
        let first = tokio::time::Instant::now() + self.ceiling_recheck.mul_f64(phase);
        let mut recheck = tokio::time::interval_at(first, self.ceiling_recheck);
        recheck.set_missed_tick_behavior(MissedTickBehavior::Delay);
        loop {
            // A dropped handle (Err) stops the worker like an explicit stop.
            let slot = tokio::select! {
                biased;
                _ = stop.wait_for(|stopped| *stopped) => break,
                slot = slots.clone().acquire_owned() => slot,
            };
            let Ok(slot) = slot else { break };
            let next = tokio::select! {
                biased;
                _ = stop.wait_for(|stopped| *stopped) => Next::Stop,
                pending = queue.recv() => pending.map_or(Next::Stop, Next::Batch),
                _ = recheck.tick() => Next::Recheck,
            };
            let pending = match next {
                Next::Batch(pending) => pending,
                Next::Recheck => {
                    self.recheck_ceiling(&slots, &queue).await;
                    continue;
                }
                Next::Stop => break,
            };
            let ctx = Arc::clone(&self.ctx);
            let key = self.reply_key.clone();
            tokio::spawn(async move {
                let computing = ctx.metrics.computing();
                let Pending { query, arrived } = pending;
                let computed =
                    tokio::task::spawn_blocking(move || {
                        let frame = query.payload().map(|p| p.to_bytes()).unwrap_or_default();
                        let answer = catch_unwind(AssertUnwindSafe(|| {
                            process::answer(&ctx, &frame, arrived)
                        }))
                        .unwrap_or_else(|_| {
                            let err = WorkerError::Internal("the batch handler panicked".into());
                            ctx.metrics.batch_refused(err.code());
                            Answer::ReplyErr(process::error_frame(&ctx.worker_id, err.to_body()))
                        });
                        drop(frame);
                        // The gauge falls before the reply leaves: a client that scrapes the
                        // metrics once it holds its answer must not still see its batch.
                        drop(computing);
                        send(&query, &key, answer);
                    })
                    .await;
                if let Err(err) = computed {
                    tracing::error!(error = %err, "a batch task died before answering");
                }
                drop(slot);
            });
        }
        self.shut_down(queue, declared, &slots).await
    }

    /// Measures the arithmetic ceiling again if the worker is idle: this loop holds one compute
    /// slot, so holding all the others too means no batch is computing, and none starts until the
    /// measurement is done (one arriving meanwhile waits in the queue).
    async fn recheck_ceiling(&self, slots: &Semaphore, queue: &mpsc::Receiver<Pending>) {
        let Ok(others) = slots.try_acquire_many(self.capacity - 1) else {
            return;
        };
        if !queue.is_empty() {
            return;
        }
        let precision = self.precision;
        let measured = tokio::task::spawn_blocking(move || {
            vla_runtime::arithmetic_ceiling(precision, vla_runtime::compute_threads())
        })
        .await;
        drop(others);
        match measured {
            Ok(Ok(ceiling)) => {
                tracing::debug!(gflops = ceiling.gflops, "arithmetic ceiling measured again");
                self.ctx.metrics.ceiling_measured(&ceiling);
            }
            Ok(Err(err)) => tracing::debug!(error = %err, "no arithmetic ceiling"),
            Err(err) => tracing::warn!(error = %err, "the ceiling measurement died"),
        }
    }

    async fn shut_down(
        &self,
        mut queue: mpsc::Receiver<Pending>,
        declared: Declared,
        slots: &Semaphore,
    ) -> Result<(), WorkerError> {
        let worker = &self.ctx.worker_id;
        self.ctx.metrics.stopping();
        let refused_before = self.ctx.metrics.refused_so_far(ErrorCode::Unavailable);
        // From here on the callback answers new arrivals `unavailable` itself, so every query
        // that reaches this worker is answered even while it drains.
        batch::refuse_remaining(&mut queue, &self.closed, &self.ctx.metrics);
        // Every slot back means every computing batch has replied.
        let drained = slots.acquire_many(self.capacity).await;
        drop(drained);
        let mut first_error = None;
        if let Err(err) = declared.token.undeclare().await {
            first_error.get_or_insert(WorkerError::zenoh("undeclaring the liveliness token", err));
        }
        if let Err(err) = declared.stage.undeclare().await {
            first_error.get_or_insert(WorkerError::zenoh("undeclaring the stage queryable", err));
        }
        if let Err(err) = declared.info.undeclare().await {
            first_error.get_or_insert(WorkerError::zenoh("undeclaring the info queryable", err));
        }
        // Those still queued and those that arrived during the drain.
        let refused = self.ctx.metrics.refused_so_far(ErrorCode::Unavailable) - refused_before;
        tracing::info!(worker = %worker, refused, "stopped");
        first_error.map_or(Ok(()), Err)
    }
}

fn send(query: &Query, key: &KeyExpr<'static>, answer: Answer) {
    let sent = match answer {
        Answer::Reply(bytes) => query.reply(key.clone(), bytes).wait(),
        Answer::ReplyErr(bytes) => query.reply_err(bytes).wait(),
    };
    if let Err(err) = sent {
        tracing::warn!(error = %err, "could not send a batch reply");
    }
}
