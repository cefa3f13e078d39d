//! `vla-mesh bench-mesh`: what the mesh costs and what batching buys, measured in one run.
//!
//! 1. Overhead: the same requests, one at a time, through the in-process pipeline and through
//!    the embedded mesh (router and three workers on their own Zenoh sessions over loopback);
//!    the difference of the p50 and p99 latencies is the mesh's overhead.
//! 2. Flow-stage batching: the action head's throughput at batch 8 and 32 as a ratio to batch 1,
//!    in process (the stage that gains most from batching across robots).
//! 3. Router saturation: many robots sending back to back; replies per second, and as a ratio
//!    to the in-process pipeline's sequential rate.
//!
//! With `--compare metrics` it measures only what recording metrics costs the router, with
//! `--compare shared-memory` what Zenoh shared memory between its sessions gains it: replies per
//! second through a saturated router with null workers, the setting off against on, in
//! alternating rounds of one run ([`throughput`]).

mod throughput;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use vla_mesh_protocol::InferOutcome;
use vla_runtime::models::foundry_vla::{FlowInput, FoundryVla};
use vla_runtime::noise::gaussian_noise;

use super::up::{embedded_model, folder_id, EmbeddedMesh, MeshSettings};
use crate::fleet::{robot_request, sample_inputs};
use crate::mesh_args::MeshArgs;

/// Arguments of `vla-mesh bench-mesh`.
#[derive(clap::Args)]
pub struct Args {
    /// Model folder (default: the embedded tiny model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Sequential requests for the overhead measurement.
    #[arg(long, default_value_t = 200)]
    requests: usize,
    /// Concurrent robots for the saturation measurement.
    #[arg(long, default_value_t = 64)]
    robots: usize,
    /// Seconds of the saturation measurement.
    #[arg(long, default_value_t = 5.0)]
    duration: f64,
    /// Router batch limit.
    #[arg(long, default_value_t = 32)]
    max_batch: usize,
    /// Router queue delay in milliseconds during the overhead run (0 adds no wait).
    #[arg(long, default_value_t = 0)]
    max_queue_delay_ms: u64,
    /// Measure only the router's throughput with this setting off vs on (null workers,
    /// `--robots` clients back to back, `--duration` seconds per round) and print the ratio:
    /// `metrics` (the router recording its metrics) or `shared-memory` (Zenoh shared memory
    /// between the sessions, which with `--model` of the 1.7B moves its real frames).
    #[arg(long, value_enum, value_name = "SETTING")]
    compare: Option<throughput::Compared>,
    /// Rounds per side of `--compare` (sides alternate; medians are compared).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    #[command(flatten)]
    mesh: MeshArgs,
}

fn percentile(values: &[f64], p: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(((v.len().max(1) - 1) as f64 * p).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

/// Runs the three measurements and prints them.
pub fn run(args: Args) -> Result<ExitCode> {
    let dir = match &args.model {
        Some(dir) => dir.clone(),
        None => embedded_model()?,
    };
    let id = folder_id(&dir);
    if let Some(compared) = args.compare {
        let cfg = vla_runtime::models::foundry_vla::FoundryVlaConfig::from_dir(&dir)
            .with_context(|| format!("reading {}", dir.display()))?;
        let plan = throughput::Plan {
            compared,
            robots: args.robots.max(1),
            duration: Duration::from_secs_f64(args.duration.max(0.1)),
            rounds: args.rounds.max(1),
            max_batch: args.max_batch,
            max_queue_delay: Duration::from_millis(args.max_queue_delay_ms),
        };
        let report = super::serve::runtime()?
            .block_on(throughput::run(&dir, &id, &cfg, &args.mesh, &plan))?;
        report.print(&plan);
        return Ok(ExitCode::SUCCESS);
    }
    let model = FoundryVla::load(&dir).with_context(|| format!("loading {}", dir.display()))?;
    let cfg = model.config.clone();
    let requests: Vec<_> = (0..args.requests)
        .map(|i| robot_request(&cfg, &id, i % 16, i as u64, 10_000))
        .collect::<Result<_>>()?;

    // 1a. In process.
    let mut local = Vec::with_capacity(requests.len());
    for req in &requests {
        let sample = sample_inputs(&cfg, req)?;
        let start = Instant::now();
        model.generate(std::slice::from_ref(&sample), 8, None)?;
        local.push(start.elapsed().as_secs_f64());
    }

    // 2. Flow batching, in process.
    let (t, a, cd) = (cfg.horizon(), cfg.action_dim, cfg.cond_dim());
    let cond = gaussian_noise(1, cd);
    let proprio = vec![0.1; cfg.proprio_steps() * cfg.proprio_dim];
    let actions = vec![0.0; t * a];
    let mask: Vec<bool> = (0..t).map(|i| i < cfg.past).collect();
    let noise = gaussian_noise(2, t * a);
    let mut flow_rate = Vec::new();
    for batch in [1usize, 8, 32] {
        let inputs: Vec<FlowInput> = (0..batch)
            .map(|_| FlowInput {
                conditioning: &cond,
                proprio: &proprio,
                actions: &actions,
                past_mask: &mask,
                noise: &noise,
            })
            .collect();
        let rounds = (64 / batch).max(2);
        let start = Instant::now();
        for _ in 0..rounds {
            model.head.sample(&inputs, 8, None)?;
        }
        flow_rate.push((
            batch,
            (rounds * batch) as f64 / start.elapsed().as_secs_f64(),
        ));
    }

    let (mesh_lat, saturation) = super::serve::runtime()?.block_on(async {
        let settings = MeshSettings {
            max_batch: args.max_batch,
            max_queue_delay: Duration::from_millis(args.max_queue_delay_ms),
            metrics_listen: None,
        };
        let mesh = EmbeddedMesh::start(&dir, &id, &args.mesh, &settings).await?;
        let session = mesh.client(&args.mesh).await?;
        // 1b. Through the mesh, one at a time (after one warm-up request).
        let wait = Duration::from_secs(30);
        let fleet = args.mesh.fleet.clone();
        vla_router::client::infer(
            &session,
            &fleet,
            &requests[0].request,
            &requests[0].tensors,
            wait,
        )
        .await?;
        let mut lat = Vec::with_capacity(requests.len());
        for req in &requests {
            let start = Instant::now();
            let (reply, _) =
                vla_router::client::infer(&session, &fleet, &req.request, &req.tensors, wait)
                    .await?;
            anyhow::ensure!(
                matches!(reply.result, InferOutcome::Ok { .. }),
                "mesh request failed: {:?}",
                reply.result
            );
            lat.push(start.elapsed().as_secs_f64());
        }
        // 3. Saturation: robots send back to back.
        let end = Instant::now() + Duration::from_secs_f64(args.duration);
        let mut tasks = tokio::task::JoinSet::new();
        for robot in 0..args.robots {
            let (session, fleet, cfg, id) =
                (session.clone(), fleet.clone(), cfg.clone(), id.clone());
            tasks.spawn(async move {
                let mut ok = 0usize;
                let mut tick = 0;
                while Instant::now() < end {
                    let Ok(req) = robot_request(&cfg, &id, robot, tick, 10_000) else {
                        break;
                    };
                    tick += 1;
                    if let Ok((reply, _)) = vla_router::client::infer(
                        &session,
                        &fleet,
                        &req.request,
                        &req.tensors,
                        wait,
                    )
                    .await
                    {
                        ok += usize::from(matches!(reply.result, InferOutcome::Ok { .. }));
                    }
                }
                ok
            });
        }
        let start = Instant::now();
        let mut ok = 0;
        while let Some(done) = tasks.join_next().await {
            ok += done?;
        }
        let rate = ok as f64 / start.elapsed().as_secs_f64();
        mesh.stop().await?;
        Ok::<_, anyhow::Error>((lat, rate))
    })?;

    let ms = |s: f64| s * 1e3;
    println!(
        "vla-mesh bench-mesh: model `{id}`, {} sequential requests, queue delay {} ms",
        requests.len(),
        args.max_queue_delay_ms
    );
    println!(
        "latency p50 / p99 ms: in-process {:.2} / {:.2}, mesh {:.2} / {:.2}, overhead {:.2} / {:.2}",
        ms(percentile(&local, 0.5)),
        ms(percentile(&local, 0.99)),
        ms(percentile(&mesh_lat, 0.5)),
        ms(percentile(&mesh_lat, 0.99)),
        ms(percentile(&mesh_lat, 0.5) - percentile(&local, 0.5)),
        ms(percentile(&mesh_lat, 0.99) - percentile(&local, 0.99)),
    );
    let base = flow_rate[0].1;
    let shown: Vec<String> = flow_rate
        .iter()
        .map(|(b, r)| format!("batch {b}: {r:.1} req/s ({:.2}x)", r / base))
        .collect();
    println!("flow stage throughput: {}", shown.join(", "));
    let sequential = 1.0 / percentile(&local, 0.5);
    println!(
        "router at saturation ({} robots): {saturation:.1} replies/s = {:.2}x the in-process sequential rate ({sequential:.1}/s)",
        args.robots,
        saturation / sequential
    );
    Ok(ExitCode::SUCCESS)
}
