//! `vla-mesh up`: the embedded default mesh in one command.
//!
//! Starts a router and one worker of each stage (each on its own Zenoh session, connected over
//! loopback exactly as separate processes would be) on a built-in tiny model written by
//! init-model's `tiny` preset, listening on 127.0.0.1 only with multicast scouting off. It prints
//! where to send requests. With `--robots N` it also runs a simulated fleet for `--duration`
//! seconds (after one untimed warm-up request), prints the fleet's report and exits with its
//! status; otherwise it serves until Ctrl-C.
//!
//! With `--metrics-listen HOST:PORT` one HTTP listener serves every component's metrics (the
//! router's registry, and one registry per worker tagged `component="<stage>"` so the three
//! workers' `vla_worker_ready` stay apart), `/healthz`, and `/readyz` (ready once the router is
//! and every worker has loaded).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use vla_mesh_protocol::{keys, Stage};
use vla_router::{RouterConfig, ServedModel};
use vla_runtime::models::foundry_vla::init::{write_model, Preset};
use vla_runtime::models::foundry_vla::FoundryVlaConfig;
use vla_runtime::weights::StoreAs;
use vla_telemetry::{Exporter, MetricsServer, Readiness};
use vla_worker::{WorkerConfig, WorkerMetrics};

use crate::fleet::{robot_request, FleetPlan};
use crate::mesh_args::{MeshArgs, MetricsArgs, Role};

/// Arguments of `vla-mesh up`.
#[derive(clap::Args)]
pub struct Args {
    /// Model folder to serve, with its weights or a published checkpoint converted on first use
    /// (default: the built-in tiny model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Also run this many simulated robots, then exit with the fleet's status.
    #[arg(long)]
    robots: Option<usize>,
    /// Replans per second per simulated robot.
    #[arg(long, default_value_t = 5.0)]
    rate: f64,
    /// Seconds the simulated fleet runs.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Most requests per stage batch.
    #[arg(long, default_value_t = 8)]
    max_batch: usize,
    /// Longest a request waits for its batch to fill, in milliseconds.
    #[arg(long, default_value_t = 5)]
    max_queue_delay_ms: u64,
    #[command(flatten)]
    mesh: MeshArgs,
    #[command(flatten)]
    metrics: MetricsArgs,
}

/// The folder name, as a model id.
pub fn folder_id(dir: &Path) -> String {
    dir.file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("model")
        .to_owned()
}

/// The built-in model's folder, written on first use (seed 0; the same on every machine).
pub fn embedded_model() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join("vla-mesh").join("tiny");
    if FoundryVlaConfig::from_dir(&dir).is_ok() && dir.join("model.safetensors").is_file() {
        return Ok(dir);
    }
    let staging = dir.with_extension(format!("partial-{}", std::process::id()));
    write_model(Preset::Tiny, 0, &staging, StoreAs::F32, &|_| {})
        .context("writing the embedded tiny model")?;
    match std::fs::rename(&staging, &dir) {
        Ok(()) => Ok(dir),
        // Another process won the race and wrote the same files.
        Err(_) if dir.join("model.safetensors").is_file() => {
            std::fs::remove_dir_all(&staging).ok();
            Ok(dir)
        }
        Err(e) => Err(anyhow!("installing {}: {e}", dir.display())),
    }
}

/// How an embedded mesh is set up, beyond its Zenoh flags.
#[derive(Clone, Debug)]
pub struct MeshSettings {
    /// The router's batch limit.
    pub max_batch: usize,
    /// The router's queue delay.
    pub max_queue_delay: Duration,
    /// Where one listener serves every component's metrics (none when `None`).
    pub metrics_listen: Option<SocketAddr>,
}

/// A running embedded mesh: router and one worker per stage, each on its own session.
pub struct EmbeddedMesh {
    /// The router.
    pub router: vla_router::RouterHandle,
    /// The workers.
    pub workers: Vec<vla_worker::WorkerHandle>,
    /// Where the router listens.
    pub endpoints: Vec<String>,
    /// The metrics listener serving every component, when one was asked for.
    pub metrics: Option<MetricsServer>,
}

impl EmbeddedMesh {
    /// Starts the mesh for model `model` in `dir` and waits until the router sees every stage.
    pub async fn start(
        dir: &Path,
        model: &str,
        mesh: &MeshArgs,
        settings: &MeshSettings,
    ) -> Result<EmbeddedMesh> {
        let endpoints = mesh.listen_endpoints(Role::Hub)?;
        let router_session = mesh.listening_on(endpoints.clone()).open(Role::Hub).await?;
        let mut router_config = RouterConfig::new(vec![ServedModel {
            id: model.to_owned(),
            dir: dir.to_owned(),
        }]);
        router_config.fleet = mesh.fleet.clone();
        router_config.max_batch = settings.max_batch;
        router_config.max_queue_delay = settings.max_queue_delay;
        let router = vla_router::start(router_session, router_config).await?;
        let member = MeshArgs {
            connect: endpoints.clone(),
            listen: vec![],
            ..mesh.clone()
        };
        let stages = [Stage::Vision, Stage::Llm, Stage::Flow];
        let mut exporter = Exporter::new().with_registry(router.registry());
        let mut readiness = vec![router.readiness()];
        let mut planned = Vec::new();
        for stage in stages {
            let mut config = WorkerConfig::new(stage, dir);
            config.fleet = mesh.fleet.clone();
            config.model_id = model.to_owned();
            let registry = vla_telemetry::tagged_registry(stage.as_str())?;
            let metrics = WorkerMetrics::register(&registry, &config)?;
            exporter = exporter.with_registry(registry);
            readiness.push(metrics.readiness());
            planned.push((config, metrics));
        }
        let listener = MetricsArgs {
            metrics_listen: settings.metrics_listen,
        };
        let metrics = listener
            .serve(exporter.with_readiness(Readiness::all(readiness)))
            .await?;
        let mut workers = Vec::new();
        for (config, worker_metrics) in planned {
            let session = member.open(Role::Member).await?;
            workers.push(vla_worker::start_with_metrics(session, config, worker_metrics).await?);
        }
        for stage in [Stage::Vision, Stage::Llm, Stage::Flow] {
            tokio::time::timeout(
                Duration::from_secs(30),
                router.wait_for_replicas(model, stage, 1),
            )
            .await
            .map_err(|_| anyhow!("the {} worker did not appear within 30 s", stage.as_str()))?;
        }
        Ok(EmbeddedMesh {
            router,
            workers,
            endpoints,
            metrics,
        })
    }

    /// A client session connected to the router.
    pub async fn client(&self, mesh: &MeshArgs) -> Result<zenoh::Session> {
        MeshArgs {
            connect: self.endpoints.clone(),
            listen: vec![],
            ..mesh.clone()
        }
        .open(Role::Client)
        .await
    }

    /// Stops the workers, then the router, then the metrics listener.
    pub async fn stop(self) -> Result<()> {
        for worker in self.workers {
            worker.stop().await?;
        }
        self.router.shutdown().await?;
        if let Some(metrics) = self.metrics {
            metrics.shutdown().await;
        }
        Ok(())
    }
}

/// Sends one request through every stage and waits for its reply, whatever it says; returns
/// how long that took. The first messages between two sessions on this machine lock each
/// other's shared-memory pools (about 2 ms per MiB here, see [`crate::shared_memory`]), a
/// one-time cost of starting a mesh that the fleet's report should not count as serving time.
async fn warm_up(
    session: &zenoh::Session,
    fleet: &str,
    cfg: &FoundryVlaConfig,
    model: &str,
) -> Result<Duration> {
    let probe = robot_request(cfg, model, 0, 0, 30_000)?;
    let start = Instant::now();
    vla_router::client::infer(
        session,
        fleet,
        &probe.request,
        &probe.tensors,
        Duration::from_secs(35),
    )
    .await
    .context("the warm-up request")?;
    Ok(start.elapsed())
}

/// Runs the embedded mesh.
pub fn run(args: Args) -> Result<ExitCode> {
    // The id is the named folder's, also when its weights were converted into a cache folder.
    let (dir, model) = match &args.model {
        Some(dir) => (super::convert::servable_model_dir(dir)?, folder_id(dir)),
        None => {
            let dir = embedded_model()?;
            let id = folder_id(&dir);
            (dir, id)
        }
    };
    let cfg =
        FoundryVlaConfig::from_dir(&dir).with_context(|| format!("reading {}", dir.display()))?;
    super::serve::runtime()?.block_on(async move {
        let settings = MeshSettings {
            max_batch: args.max_batch,
            max_queue_delay: Duration::from_millis(args.max_queue_delay_ms),
            metrics_listen: args.metrics.metrics_listen,
        };
        let mesh = EmbeddedMesh::start(&dir, &model, &args.mesh, &settings).await?;
        let endpoints = mesh.endpoints.clone();
        println!("vla-mesh up: serving model `{model}` from {}", dir.display());
        println!("  router endpoint: {}", endpoints.join(" "));
        println!("  send requests to: {}", keys::infer(&args.mesh.fleet, &model)?);
        match &mesh.metrics {
            Some(server) => println!(
                "  metrics: {} (also /healthz, /readyz on http://{})",
                server.url(),
                server.local_addr()
            ),
            None => println!("  metrics: off (--metrics-listen HOST:PORT serves them)"),
        }
        let code = match args.robots {
            Some(robots) => {
                let session = mesh.client(&args.mesh).await?;
                let took = warm_up(&session, &args.mesh.fleet, &cfg, &model).await?;
                println!(
                    "  warm-up: one untimed request through every stage, {:.0} ms",
                    took.as_secs_f64() * 1e3
                );
                let plan = FleetPlan {
                    fleet: args.mesh.fleet.clone(),
                    model: model.clone(),
                    robots,
                    rate_hz: args.rate,
                    duration: Duration::from_secs_f64(args.duration.max(0.0)),
                    timeout_ms: 2000,
                };
                let report = super::robots::drive(&session, &cfg, &plan).await?;
                super::robots::exit_code(&report)
            }
            None => {
                println!("  try: vla-mesh robots --count 8 --rate 5 --duration 10   (Ctrl-C stops the mesh)");
                super::serve::shutdown_signal().await;
                ExitCode::SUCCESS
            }
        };
        mesh.stop().await?;
        Ok(code)
    })
}
