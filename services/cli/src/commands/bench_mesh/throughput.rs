//! `bench-mesh --compare metrics|shared-memory`: what recording metrics costs a saturated
//! router, or what Zenoh shared memory between its sessions gains it.
//!
//! The router is the only real component: its stage workers are null workers that answer every
//! batch at once with zero tensors of the shapes the router checks (from the model folder's
//! [`ModelSpec`]), so the run is bound by the router (validation, admission, batching, dispatch,
//! replies) and by moving the frames, not by model math. `robots` clients send back to back,
//! each re-sending one pre-encoded request frame, for `duration` per round. Rounds alternate the
//! compared setting off and on, each on a fresh router and fresh sessions, so slow drift of a
//! shared machine falls on both sides alike; the report is each side's median replies per
//! second and their ratio (DESIGN.md §6: a ratio measured in the same run, never a bare time).
//!
//! - `metrics`: `RouterConfig::record_metrics` off and on, shared memory on both sides.
//! - `shared-memory`: every session's shared memory ([`crate::shared_memory`]) off and on,
//!   metrics on both sides. With the 1.7B model's folder, each request moves its 4.8 MB of
//!   images from the client to the router and on to the vision worker.
//!
//! The router's registry is served on a loopback port-0 listener and scraped over HTTP at the
//! end of every round with recording on: `vla_router_requests_total{outcome="ok"}` must equal
//! the replies the clients counted, so that side really recorded every request.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use vla_mesh_protocol::messages::pack_item_tensors;
use vla_mesh_protocol::{
    decode, encode, keys, DType, InferOutcome, ItemResult, Limits, StageBatchReply,
    StageBatchRequest, WireTensor, WorkerToken,
};
use vla_router::model::{ModelSpec, StageSpec};
use vla_router::{RouterConfig, ServedModel};
use vla_runtime::models::foundry_vla::FoundryVlaConfig;
use vla_telemetry::scrape::{get, Scraped};
use vla_telemetry::Exporter;
use zenoh::key_expr::KeyExpr;
use zenoh::Wait;

use crate::fleet::robot_request;
use crate::mesh_args::{MeshArgs, Role};
use crate::shared_memory;

/// The setting whose two values the rounds alternate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Compared {
    /// The router recording its metrics.
    Metrics,
    /// Zenoh shared memory between the sessions.
    SharedMemory,
}

impl Compared {
    fn name(self) -> &'static str {
        match self {
            Compared::Metrics => "metrics",
            Compared::SharedMemory => "shared memory",
        }
    }
}

/// How the run is shaped.
pub struct Plan {
    /// What the two sides differ in.
    pub compared: Compared,
    /// Clients sending back to back.
    pub robots: usize,
    /// Length of one round.
    pub duration: Duration,
    /// Rounds per side (recording off, recording on).
    pub rounds: usize,
    /// The router's batch limit, also the null workers' announced capacity.
    pub max_batch: usize,
    /// The router's queue delay.
    pub max_queue_delay: Duration,
}

/// Replies per second of every round, per side.
pub struct Report {
    /// Rounds with the compared setting off.
    pub off: Vec<f64>,
    /// Rounds with it on.
    pub on: Vec<f64>,
}

impl Report {
    /// Prints every round and the ratio of the medians.
    pub fn print(&self, plan: &Plan) {
        let show = |v: &[f64]| {
            v.iter()
                .map(|r| format!("{r:.1}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let (off, on) = (median(&self.off), median(&self.on));
        let name = plan.compared.name();
        println!(
            "router throughput, {name} off vs on ({} robots, null workers, {} rounds of {:.1} s each side, max batch {}):",
            plan.robots,
            plan.rounds,
            plan.duration.as_secs_f64(),
            plan.max_batch
        );
        println!(
            "  {name} off: {off:.1} replies/s (rounds: {})",
            show(&self.off)
        );
        println!(
            "  {name} on:  {on:.1} replies/s (rounds: {})",
            show(&self.on)
        );
        println!(
            "  on/off ratio: {:.3} ({:+.1}% throughput with {name} on)",
            on / off,
            (on / off - 1.0) * 100.0
        );
    }
}

fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// Runs every round, alternating off and on.
pub async fn run(
    dir: &std::path::Path,
    id: &str,
    cfg: &FoundryVlaConfig,
    mesh: &MeshArgs,
    plan: &Plan,
) -> Result<Report> {
    let spec = ModelSpec::from_dir(id, dir).context("reading the model's pipeline")?;
    let frames: Vec<Vec<u8>> = (0..plan.robots)
        .map(|robot| {
            let r = robot_request(cfg, id, robot, 0, 10_000)?;
            Ok(encode(&r.request, &r.tensors)?)
        })
        .collect::<Result<_>>()?;
    let frames = Arc::new(frames);
    let mut report = Report {
        off: Vec::new(),
        on: Vec::new(),
    };
    for round in 0..plan.rounds * 2 {
        let on = round % 2 == 1;
        let rate = one_round(&spec, dir, mesh, plan, &frames, on).await?;
        tracing::info!(
            round,
            compared = plan.compared.name(),
            on,
            rate,
            "round done"
        );
        if on {
            report.on.push(rate);
        } else {
            report.off.push(rate);
        }
    }
    Ok(report)
}

/// One round on a fresh router, with the compared setting `on` or off: replies per second.
async fn one_round(
    spec: &ModelSpec,
    dir: &std::path::Path,
    mesh: &MeshArgs,
    plan: &Plan,
    frames: &Arc<Vec<Vec<u8>>>,
    on: bool,
) -> Result<f64> {
    let record = on || plan.compared != Compared::Metrics;
    let shared = on || plan.compared != Compared::SharedMemory;
    let open = |args: &MeshArgs, role: Role| {
        let config = args.zenoh_config(role);
        async move {
            let mut config = config?;
            if !shared {
                shared_memory::turn_off(&mut config)?;
            }
            zenoh::open(config)
                .await
                .map_err(|e| anyhow!("opening a zenoh session: {e}"))
        }
    };
    // A free loopback port per round, so rounds never wait on each other's sockets.
    let own = if mesh.listen.is_empty() {
        mesh.listening_on(vec!["tcp/127.0.0.1:0".to_owned()])
    } else {
        mesh.clone()
    };
    let endpoints = own.listen_endpoints(Role::Hub)?;
    let session = open(&own.listening_on(endpoints.clone()), Role::Hub).await?;
    let mut config = RouterConfig::new(vec![ServedModel {
        id: spec.id.clone(),
        dir: dir.to_owned(),
    }]);
    config.fleet = mesh.fleet.clone();
    config.max_batch = plan.max_batch;
    config.max_queue_delay = plan.max_queue_delay;
    config.queue_capacity = plan.robots.max(64);
    config.default_timeout = Duration::from_secs(10);
    config.record_metrics = record;
    let router = vla_router::start(session, config).await?;
    let exporter = if record {
        let loopback: SocketAddr = SocketAddr::from(([127, 0, 0, 1], 0));
        Some(
            Exporter::new()
                .with_registry(router.registry())
                .serve(loopback)
                .await?,
        )
    } else {
        None
    };
    let member = MeshArgs {
        connect: endpoints.clone(),
        listen: vec![],
        ..mesh.clone()
    };
    let mut workers = Vec::new();
    for stage in &spec.stages {
        let session = open(&member, Role::Member).await?;
        workers
            .push(NullWorker::start(session, &mesh.fleet, &spec.id, stage, plan.max_batch).await?);
        tokio::time::timeout(
            Duration::from_secs(30),
            router.wait_for_replicas(&spec.id, stage.stage, 1),
        )
        .await
        .map_err(|_| anyhow!("the null {} worker did not appear", stage.stage))?;
    }
    let client = open(&member, Role::Client).await?;
    let key = keys::infer(&mesh.fleet, &spec.id)?;
    let wait = Duration::from_secs(10);
    // One warm-up request, so the round measures a connected mesh.
    let warm = vla_router::client::infer_bytes(&client, &key, frames[0].clone(), wait).await?;
    if !matches!(warm.0.result, InferOutcome::Ok { .. }) {
        bail!("warm-up request failed: {:?}", warm.0.result);
    }

    let end = Instant::now() + plan.duration;
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..plan.robots {
        let (client, key, frames) = (client.clone(), key.clone(), Arc::clone(frames));
        tasks.spawn(async move {
            let (mut ok, mut failed) = (0u64, 0u64);
            while Instant::now() < end {
                let frame = frames[robot].clone();
                match vla_router::client::infer_bytes(&client, &key, frame, wait).await {
                    Ok((reply, _)) if matches!(reply.result, InferOutcome::Ok { .. }) => ok += 1,
                    _ => failed += 1,
                }
            }
            (ok, failed)
        });
    }
    let start = Instant::now();
    let (mut ok, mut failed) = (0u64, 0u64);
    while let Some(done) = tasks.join_next().await {
        let (o, f) = done?;
        ok += o;
        failed += f;
    }
    let rate = ok as f64 / start.elapsed().as_secs_f64();
    if failed > 0 {
        tracing::warn!(
            failed,
            compared = plan.compared.name(),
            on,
            "some requests failed during the round"
        );
    }
    if let Some(server) = exporter {
        let page = get(server.local_addr(), "/metrics", wait).await?;
        let scraped = Scraped::parse(&page.body)?;
        let counted = scraped
            .value(
                "vla_router_requests_total",
                &[("model", spec.id.as_str()), ("outcome", "ok")],
            )
            .unwrap_or(0.0);
        if counted as u64 != ok + 1 {
            bail!(
                "the router recorded {counted} ok replies, the clients counted {} (warm-up included)",
                ok + 1
            );
        }
        server.shutdown().await;
    }
    drop(workers);
    router.shutdown().await?;
    Ok(rate)
}

/// A stage worker that computes nothing: every batch is answered at once, in Zenoh's callback,
/// with zero tensors of the shapes the router expects.
struct NullWorker {
    _token: zenoh::liveliness::LivelinessToken,
    _queryable: zenoh::query::Queryable<()>,
    _session: zenoh::Session,
}

impl NullWorker {
    async fn start(
        session: zenoh::Session,
        fleet: &str,
        model: &str,
        stage: &StageSpec,
        capacity: usize,
    ) -> Result<NullWorker> {
        let worker_id = format!("null-{}-{:08x}", stage.stage, rand::random::<u32>());
        let capacity = u32::try_from(capacity).context("max batch")?;
        let token = WorkerToken::new(fleet, stage.stage, model, &worker_id, capacity)?;
        let stage_key = token.stage_key()?;
        let mut outputs = Vec::new();
        for out in &stage.outputs {
            if out.dtype != DType::F32 {
                bail!(
                    "the null worker makes f32 outputs only; {} is {:?}",
                    out.name,
                    out.dtype
                );
            }
            let len = out.shape.iter().product();
            outputs.push(WireTensor::from_f32(
                out.name,
                out.shape.clone(),
                &vec![0.0; len],
            )?);
        }
        let reply_key = KeyExpr::try_from(stage_key.clone()).map_err(|e| anyhow!("{e}"))?;
        let queryable = session
            .declare_queryable(stage_key)
            .callback(move |query| {
                let payload = query.payload().map(|p| p.to_bytes()).unwrap_or_default();
                match null_reply(&payload, &worker_id, &outputs) {
                    Ok(frame) => {
                        let _ = query.reply(reply_key.clone(), frame).wait();
                    }
                    Err(err) => {
                        let _ = query.reply_err(err.to_string()).wait();
                    }
                }
            })
            .await
            .map_err(|e| anyhow!("declaring a null worker's queryable: {e}"))?;
        let live = session
            .liveliness()
            .declare_token(token.key()?)
            .await
            .map_err(|e| anyhow!("declaring a null worker's token: {e}"))?;
        Ok(NullWorker {
            _token: live,
            _queryable: queryable,
            _session: session,
        })
    }
}

fn null_reply(payload: &[u8], worker_id: &str, outputs: &[WireTensor]) -> Result<Vec<u8>> {
    let (request, _) = decode::<StageBatchRequest>(payload, &Limits::default())?;
    let per_item = request.items.iter().map(|_| outputs.to_vec()).collect();
    let reply = StageBatchReply {
        batch_id: request.batch_id,
        worker_id: worker_id.to_owned(),
        compute_ms: 0.0,
        items: request
            .items
            .iter()
            .map(|i| ItemResult {
                request_id: i.request_id,
                error: None,
            })
            .collect(),
    };
    Ok(encode(&reply, &pack_item_tensors(per_item))?)
}
