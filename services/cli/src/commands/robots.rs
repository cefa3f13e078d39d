//! `vla-mesh robots`: drive a router with a simulated fleet and report what it saw.
//!
//! Exits 0 only when every request succeeded (and at least one did), 1 otherwise, so scripts
//! can rely on it. With no connection flags it reaches the local `vla-mesh up`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use vla_runtime::models::foundry_vla::FoundryVlaConfig;

use crate::fleet::{run_fleet, FleetPlan, FleetReport};
use crate::mesh_args::{MeshArgs, Role};

/// Arguments of `vla-mesh robots`.
#[derive(clap::Args)]
pub struct Args {
    /// Number of robots.
    #[arg(long, default_value_t = 8)]
    pub count: usize,
    /// Replans per second per robot.
    #[arg(long, default_value_t = 5.0)]
    pub rate: f64,
    /// Seconds to run.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Deadline budget of each request, in milliseconds.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u32,
    /// Model folder whose sizes the requests follow (default: the embedded model of `up`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Model id to ask for (default: the folder's name).
    #[arg(long)]
    pub model_id: Option<String>,
    #[command(flatten)]
    pub mesh: MeshArgs,
}

/// Runs the fleet against a router and prints the report.
pub fn run(args: Args) -> Result<ExitCode> {
    let dir = match &args.model {
        Some(dir) => dir.clone(),
        None => super::up::embedded_model()?,
    };
    let cfg =
        FoundryVlaConfig::from_dir(&dir).with_context(|| format!("reading {}", dir.display()))?;
    let model = args
        .model_id
        .clone()
        .unwrap_or_else(|| super::up::folder_id(&dir));
    let plan = FleetPlan {
        fleet: args.mesh.fleet.clone(),
        model,
        robots: args.count,
        rate_hz: args.rate,
        duration: Duration::from_secs_f64(args.duration.max(0.0)),
        timeout_ms: args.timeout_ms,
    };
    let report = super::serve::runtime()?.block_on(async {
        let session = args.mesh.open(Role::Client).await?;
        drive(&session, &cfg, &plan).await
    })?;
    Ok(exit_code(&report))
}

/// Runs a plan with a progress bar and prints the report.
pub async fn drive(
    session: &zenoh::Session,
    cfg: &FoundryVlaConfig,
    plan: &FleetPlan,
) -> Result<FleetReport> {
    let expected = (plan.robots as f64 * plan.rate_hz * plan.duration.as_secs_f64()).ceil() as u64;
    let bar = indicatif::ProgressBar::new(expected);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} replies")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("{} robots", plan.robots));
    let report = run_fleet(session, cfg, plan, &bar).await?;
    bar.finish_and_clear();
    report.print();
    Ok(report)
}

/// 0 when every request succeeded and at least one did; 1 otherwise.
pub fn exit_code(report: &FleetReport) -> ExitCode {
    if report.failures() == 0 && !report.latencies.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}
