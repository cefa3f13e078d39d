//! A simulated fleet: robots that ask a router for action chunks at a control-loop cadence.
//!
//! Each robot is one Zenoh client task that sends a replan request every `1/rate` seconds
//! (closed loop: a late reply delays the next request, as on a real robot) with realistic
//! tensors at the model's sizes: camera images, a SmolVLM2-style prompt with the right number of
//! `<image>` placeholders, normalised proprioception and past actions, and a per-request noise
//! seed. The request contents are a pure function of (robot, tick), so a test can recompute any
//! request and compare the mesh's reply with the in-process model's.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use anyhow::Result;
use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::{InferOutcome, InferRequest, WireTensor};
use vla_runtime::models::foundry_vla::init::demo_prompt;
use vla_runtime::models::foundry_vla::FoundryVlaConfig;

/// One synthetic request's tensors and ids.
pub struct RobotRequest {
    /// The message body.
    pub request: InferRequest,
    /// Its tensors.
    pub tensors: Vec<WireTensor>,
}

/// Smooth values in [−1, 1] that move with `phase`.
fn wave(len: usize, phase: f32, freq: f32) -> Vec<f32> {
    (0..len)
        .map(|i| (i as f32 * freq + phase).sin() * 0.9)
        .collect()
}

/// The request robot `robot` sends at tick `tick`.
pub fn robot_request(
    cfg: &FoundryVlaConfig,
    model: &str,
    robot: usize,
    tick: u64,
    timeout_ms: u32,
) -> Result<RobotRequest> {
    let (n, side) = (cfg.images_per_sample, cfg.vit.img_size);
    let phase = robot as f32 * 0.7 + tick as f32 * 0.05;
    let images = wave(n * 3 * side * side, phase, 0.013);
    let ids = demo_prompt(cfg, n, 6 + robot % 5, robot as u64);
    let proprio = wave(cfg.proprio_steps() * cfg.proprio_dim, phase, 0.3);
    let past = wave(cfg.past * cfg.action_dim, phase + 1.0, 0.2);
    let request = InferRequest {
        model: model.to_owned(),
        robot_id: format!("robot-{robot}"),
        request_id: (robot as u64) << 32 | tick,
        timeout_ms,
        noise_seed: Some((robot as u64) * 1_000_003 + tick),
        task_id: None,
        instruction: None,
    };
    let tensors = vec![
        WireTensor::from_f32(names::IMAGES, vec![n, 3, side, side], &images)?,
        WireTensor::from_i64(names::INPUT_IDS, vec![ids.len()], &ids)?,
        WireTensor::from_f32(
            names::PROPRIO,
            vec![cfg.proprio_steps(), cfg.proprio_dim],
            &proprio,
        )?,
        WireTensor::from_f32(names::PAST_ACTIONS, vec![cfg.past, cfg.action_dim], &past)?,
    ];
    Ok(RobotRequest { request, tensors })
}

/// How a fleet run is shaped.
#[derive(Clone, Debug)]
pub struct FleetPlan {
    /// Fleet name.
    pub fleet: String,
    /// Model id.
    pub model: String,
    /// Robots.
    pub robots: usize,
    /// Replans per second per robot.
    pub rate_hz: f64,
    /// How long to run.
    pub duration: Duration,
    /// Each request's deadline budget.
    pub timeout_ms: u32,
}

/// What a fleet run saw.
#[derive(Default, Debug)]
pub struct FleetReport {
    /// Successful replies' end-to-end latencies, in seconds.
    pub latencies: Vec<f64>,
    /// Failed requests by error code (or transport failure).
    pub errors: BTreeMap<String, usize>,
    /// Stage batch sizes reported in successful replies, per stage.
    pub batch_sizes: BTreeMap<String, BTreeMap<u32, usize>>,
    /// Wall time of the run.
    pub elapsed: Duration,
}

impl FleetReport {
    /// Requests that failed.
    pub fn failures(&self) -> usize {
        self.errors.values().sum()
    }

    fn percentile(&self, p: f64) -> f64 {
        let mut v = self.latencies.clone();
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            return f64::NAN;
        }
        let at = ((v.len() - 1) as f64 * p).round() as usize;
        v[at]
    }

    /// A human-readable summary.
    pub fn print(&self) {
        let ok = self.latencies.len();
        let secs = self.elapsed.as_secs_f64().max(1e-9);
        println!(
            "requests: {} ok, {} failed in {:.1} s ({:.1} replies/s)",
            ok,
            self.failures(),
            secs,
            ok as f64 / secs
        );
        if ok > 0 {
            println!(
                "latency ms: p50 {:.1}  p95 {:.1}  p99 {:.1}  max {:.1}",
                self.percentile(0.5) * 1e3,
                self.percentile(0.95) * 1e3,
                self.percentile(0.99) * 1e3,
                self.percentile(1.0) * 1e3
            );
        }
        for (stage, sizes) in &self.batch_sizes {
            let shown: Vec<String> = sizes
                .iter()
                .map(|(size, count)| format!("{size}×{count}"))
                .collect();
            println!("batch sizes seen by {stage}: {}", shown.join(" "));
        }
        for (code, count) in &self.errors {
            println!("errors {code}: {count}");
        }
    }
}

/// Runs the fleet on `session` until the plan's duration is over.
pub async fn run_fleet(
    session: &zenoh::Session,
    cfg: &FoundryVlaConfig,
    plan: &FleetPlan,
    progress: &indicatif::ProgressBar,
) -> Result<FleetReport> {
    let start = Instant::now();
    let end = start + plan.duration;
    let period = Duration::from_secs_f64(1.0 / plan.rate_hz.max(1e-3));
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..plan.robots {
        let (session, cfg, plan, progress) =
            (session.clone(), cfg.clone(), plan.clone(), progress.clone());
        tasks.spawn(async move {
            let mut report = FleetReport::default();
            let mut tick = 0u64;
            let mut next = Instant::now() + period.mul_f64(robot as f64 / plan.robots as f64);
            while next < end {
                tokio::time::sleep_until(next.into()).await;
                next += period;
                let Ok(req) = robot_request(&cfg, &plan.model, robot, tick, plan.timeout_ms) else {
                    *report.errors.entry("client_build".into()).or_default() += 1;
                    break;
                };
                tick += 1;
                let sent = Instant::now();
                let wait = Duration::from_millis(u64::from(plan.timeout_ms) + 2000);
                match vla_router::client::infer(
                    &session,
                    &plan.fleet,
                    &req.request,
                    &req.tensors,
                    wait,
                )
                .await
                {
                    Ok((reply, _)) => match reply.result {
                        InferOutcome::Ok { timings } => {
                            report.latencies.push(sent.elapsed().as_secs_f64());
                            for s in timings.stages {
                                *report
                                    .batch_sizes
                                    .entry(s.stage)
                                    .or_default()
                                    .entry(s.batch_size)
                                    .or_default() += 1;
                            }
                        }
                        InferOutcome::Err(e) => {
                            *report.errors.entry(e.code.as_str().to_owned()).or_default() += 1
                        }
                    },
                    Err(e) => {
                        tracing::debug!("robot {robot}: {e}");
                        *report.errors.entry("no_reply".into()).or_default() += 1;
                    }
                }
                progress.inc(1);
                if Instant::now() > next {
                    next = Instant::now();
                }
            }
            report
        });
    }
    let mut total = FleetReport::default();
    while let Some(done) = tasks.join_next().await {
        let r = done?;
        total.latencies.extend(r.latencies);
        for (k, v) in r.errors {
            *total.errors.entry(k).or_default() += v;
        }
        for (stage, sizes) in r.batch_sizes {
            let into = total.batch_sizes.entry(stage).or_default();
            for (size, count) in sizes {
                *into.entry(size).or_default() += count;
            }
        }
    }
    total.elapsed = start.elapsed();
    Ok(total)
}

/// The in-process model inputs of a fleet request (the same numbers the mesh computes with).
pub fn sample_inputs(
    cfg: &FoundryVlaConfig,
    req: &RobotRequest,
) -> Result<vla_runtime::models::foundry_vla::SampleInputs> {
    let find = |name: &str| {
        req.tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| anyhow::anyhow!("request has no `{name}`"))
    };
    let (t, a) = (cfg.horizon(), cfg.action_dim);
    let images = find(names::IMAGES)?;
    let past = find(names::PAST_ACTIONS)?.to_f32()?;
    let mut actions = vec![0.0; t * a];
    actions[..past.len()].copy_from_slice(&past);
    let seed = req.request.noise_seed.unwrap_or(0);
    Ok(vla_runtime::models::foundry_vla::SampleInputs {
        input_ids: find(names::INPUT_IDS)?.to_i64()?,
        pixel_values: images.to_f32()?,
        image_count: images.shape[0],
        image_height: images.shape[2],
        image_width: images.shape[3],
        proprio: find(names::PROPRIO)?.to_f32()?,
        actions,
        past_mask: (0..t).map(|i| i < cfg.past).collect(),
        noise: vla_runtime::noise::gaussian_noise(seed, t * a),
    })
}
