//! `vla-mesh serve vision|llm|flow|vat|router`: one mesh process.
//!
//! A stage worker loads only its own stage's weights and serves batches on its own key until
//! SIGINT or SIGTERM; the router serves robots for every `--model` it is given. Any number of
//! each may run, on any machines that reach each other through Zenoh. Foundry-VLA runs as the
//! three stages vision → llm → flow; VAT runs whole in the one `vat` stage, and the same router
//! serves both families side by side (the family is read from each `--model` folder). A worker
//! given a published Foundry-VLA folder (`checkpoints/`, no `model.safetensors`) converts its
//! checkpoint on first use ([`super::convert::servable_model_dir`]).
//!
//! `--metrics-listen HOST:PORT` on any of them serves that process's metrics, `/healthz` and
//! `/readyz` over HTTP (notes/metrics-contract.md); a worker's listener starts before its weights
//! load, so `/readyz` answers 503 until the stage serves. `--precision bf16` runs a worker's
//! products in bf16 on the GEMM kernel picked for this CPU (logged, and exported as
//! `vla_worker_kernel_info`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use vla_mesh_protocol::Stage;
use vla_router::{RouterConfig, ServedModel};
use vla_runtime::precision::Precision;
use vla_telemetry::Exporter;
use vla_worker::{WorkerConfig, WorkerMetrics};

use crate::mesh_args::{MeshArgs, MetricsArgs, Role};

/// Arguments of `vla-mesh serve`.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    what: Serve,
}

#[derive(clap::Subcommand)]
enum Serve {
    /// The vision stage: images → image tokens.
    Vision(WorkerArgs),
    /// The LLM stage: prompt + image tokens → action-token conditioning.
    Llm(WorkerArgs),
    /// The flow stage: conditioning + proprioception + past actions → action chunk.
    Flow(WorkerArgs),
    /// The whole VAT model as one stage: camera images + task → un-normalised action chunk.
    Vat(WorkerArgs),
    /// The router: the robots' entry point.
    Router(RouterArgs),
}

/// Flags of a stage worker.
#[derive(clap::Args)]
pub struct WorkerArgs {
    /// Model folder: Foundry-VLA (config.yaml, vlm_config_model.yaml, and model.safetensors or
    /// the published checkpoints/, converted on first use) or VAT (config.json,
    /// model.safetensors, dataset_statistics.json, optional eval_config.yaml).
    #[arg(long)]
    pub model: PathBuf,
    /// Model id in key expressions (default: the folder's name).
    #[arg(long)]
    pub model_id: Option<String>,
    /// This replica's id (default: stage, pid and a random suffix).
    #[arg(long)]
    pub worker_id: Option<String>,
    /// Batches computing at once.
    #[arg(long, default_value_t = vla_worker::DEFAULT_CAPACITY)]
    pub capacity: u32,
    /// Batches that may wait in the worker's queue before new ones are refused as overloaded.
    #[arg(long, default_value_t = vla_worker::DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
    /// Most requests in one batch.
    #[arg(long, default_value_t = vla_worker::DEFAULT_MAX_BATCH)]
    pub max_batch: usize,
    /// Flow-matching steps (flow stage only).
    #[arg(long, default_value_t = vla_worker::DEFAULT_FLOW_STEPS)]
    pub flow_steps: usize,
    /// Compute precision: f32 (exact, the golden chain) or bf16 (bf16 products, f32 accumulation,
    /// on the best GEMM kernel this CPU runs, or the one VLA_BF16_KERNEL names).
    #[arg(long, default_value = "f32", value_parser = parse_precision)]
    pub precision: Precision,
    #[command(flatten)]
    pub mesh: MeshArgs,
    #[command(flatten)]
    pub metrics: MetricsArgs,
}

fn parse_precision(text: &str) -> Result<Precision, String> {
    text.parse()
        .map_err(|e: vla_runtime::RuntimeError| e.to_string())
}

impl WorkerArgs {
    /// The worker config these flags describe.
    pub fn config(&self, stage: Stage) -> WorkerConfig {
        let mut config = WorkerConfig::new(stage, &self.model);
        config.fleet = self.mesh.fleet.clone();
        if let Some(id) = &self.model_id {
            config.model_id = id.clone();
        }
        if let Some(id) = &self.worker_id {
            config.worker_id = id.clone();
        }
        config.capacity = self.capacity;
        config.queue_depth = self.queue_depth;
        config.max_batch = self.max_batch;
        config.flow_steps = self.flow_steps;
        config.precision = self.precision;
        config
    }
}

/// Flags of the router.
#[derive(clap::Args)]
pub struct RouterArgs {
    /// A model to serve, as DIR or ID=DIR (repeatable; Foundry-VLA and VAT folders may be mixed).
    /// The id defaults to the folder's name.
    #[arg(long = "model", required = true)]
    pub models: Vec<String>,
    /// Most requests per stage batch.
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Longest a request waits in a stage queue for its batch to fill, in milliseconds.
    #[arg(long, default_value_t = 5)]
    pub max_queue_delay_ms: u64,
    /// Requests each stage queue holds before new ones are refused as overloaded.
    #[arg(long, default_value_t = 64)]
    pub queue_capacity: usize,
    /// Most requests of one robot (by its robot_id) handled at once; beyond it that robot is
    /// answered overloaded, so one runaway robot cannot fill the queues every robot shares.
    #[arg(long, default_value_t = vla_router::DEFAULT_MAX_REQUESTS_PER_ROBOT)]
    pub max_requests_per_robot: usize,
    /// Deadline of requests that carry none, in milliseconds.
    #[arg(long, default_value_t = 10_000)]
    pub default_timeout_ms: u64,
    /// Largest request frame accepted, in bytes; bigger ones are refused before decoding.
    #[arg(long, default_value_t = vla_mesh_protocol::Limits::default().max_frame_bytes)]
    pub max_frame_bytes: usize,
    #[command(flatten)]
    pub mesh: MeshArgs,
    #[command(flatten)]
    pub metrics: MetricsArgs,
}

impl RouterArgs {
    /// The router config these flags describe.
    pub fn config(&self) -> Result<RouterConfig> {
        let models = self
            .models
            .iter()
            .map(|m| parse_model(m))
            .collect::<Result<Vec<_>>>()?;
        let mut config = RouterConfig::new(models);
        config.fleet = self.mesh.fleet.clone();
        config.max_batch = self.max_batch;
        config.max_queue_delay = Duration::from_millis(self.max_queue_delay_ms);
        config.queue_capacity = self.queue_capacity;
        config.max_requests_per_robot = self.max_requests_per_robot;
        config.default_timeout = Duration::from_millis(self.default_timeout_ms);
        config.limits.max_frame_bytes = self.max_frame_bytes;
        Ok(config)
    }
}

/// `DIR` or `ID=DIR`.
pub fn parse_model(spec: &str) -> Result<ServedModel> {
    let (id, dir) = match spec.split_once('=') {
        Some((id, dir)) => (id.to_owned(), PathBuf::from(dir)),
        None => {
            let dir = PathBuf::from(spec);
            let id = dir
                .file_name()
                .and_then(|n| n.to_str())
                .ok_or_else(|| anyhow!("cannot take a model id from `{spec}`; use ID=DIR"))?
                .to_owned();
            (id, dir)
        }
    };
    if !dir.is_dir() {
        bail!("model folder {} does not exist", dir.display());
    }
    Ok(ServedModel { id, dir })
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

/// A tokio runtime for a mesh process.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Runs one mesh process.
pub fn run(args: Args) -> Result<ExitCode> {
    runtime()?.block_on(async move {
        match args.what {
            Serve::Router(r) => serve_router(r).await?,
            Serve::Vision(w) => serve_worker(Stage::Vision, w).await?,
            Serve::Llm(w) => serve_worker(Stage::Llm, w).await?,
            Serve::Flow(w) => serve_worker(Stage::Flow, w).await?,
            Serve::Vat(w) => serve_worker(Stage::Vat, w).await?,
        }
        Ok(ExitCode::SUCCESS)
    })
}

async fn serve_router(args: RouterArgs) -> Result<()> {
    let config = args.config()?;
    let listen = args.mesh.listen_endpoints(Role::Hub)?;
    let session = args
        .mesh
        .listening_on(listen.clone())
        .open(Role::Hub)
        .await?;
    println!("router listening on {}", listen.join(" "));
    let router = vla_router::start(session, config).await?;
    let exporter = Exporter::new()
        .with_registry(router.registry())
        .with_readiness(router.readiness());
    let metrics = args.metrics.serve(exporter).await?;
    shutdown_signal().await;
    router.shutdown().await?;
    if let Some(metrics) = metrics {
        metrics.shutdown().await;
    }
    Ok(())
}

async fn serve_worker(stage: Stage, args: WorkerArgs) -> Result<()> {
    let mut config = args.config(stage);
    let registry = vla_telemetry::registry();
    let worker_metrics = WorkerMetrics::register(&registry, &config)?;
    let exporter = Exporter::new()
        .with_registry(registry)
        .with_readiness(worker_metrics.readiness());
    let metrics = args.metrics.serve(exporter).await?;
    // After the metrics listener, so that /readyz answers 503 through a first-use conversion;
    // the model id stays the one named on the command line, not the cache folder's.
    let dir = config.model_dir.clone();
    config.model_dir =
        tokio::task::spawn_blocking(move || super::convert::servable_model_dir(&dir))
            .await
            .context("preparing the model folder died")??;
    let session = args.mesh.open(Role::Member).await?;
    let served = vla_worker::run_with_metrics(session, config, worker_metrics, shutdown_signal());
    let result = served.await;
    if let Some(metrics) = metrics {
        metrics.shutdown().await;
    }
    Ok(result?)
}
