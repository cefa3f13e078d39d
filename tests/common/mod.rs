//! Harness for the end-to-end tests: real `vla-mesh` processes on loopback, a robot-side Zenoh
//! client, and request builders whose results the in-process model can recompute.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::{keys, InferOutcome, InferReply, InferRequest, WireTensor, WorkerToken};
use vla_runtime::models::foundry_vla::init::demo_prompt;
use vla_runtime::models::foundry_vla::{FoundryVla, FoundryVlaConfig, SampleInputs};
use vla_runtime::noise::gaussian_noise;

#[path = "scratch.rs"]
mod scratch_dir;
// Each test binary uses its own subset of this harness.
#[allow(unused_imports)]
pub use scratch_dir::{scratch, Scratch};

/// The binary under test.
pub const BIN: &str = env!("CARGO_BIN_EXE_vla-mesh");

/// A tiny model folder written by `vla-mesh init-model` (the binary, not the library).
pub fn tiny_model(root: &Path) -> PathBuf {
    let dir = root.join("tiny");
    let status = Command::new(BIN)
        .args(["init-model", "--preset", "tiny", "--seed", "7", "--out"])
        .arg(&dir)
        .stdout(Stdio::null())
        .status()
        .expect("run init-model");
    assert!(status.success(), "init-model failed");
    dir
}

/// A port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A child process that is killed when dropped; its output goes to a log file.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    /// Starts `vla-mesh ARGS`.
    pub fn start(name: &str, args: &[String], logs: &Path) -> Proc {
        Proc::start_with_env(name, args, &[], logs)
    }

    /// [`Proc::start`] with `env` added to the inherited environment.
    pub fn start_with_env(name: &str, args: &[String], env: &[(&str, &Path)], logs: &Path) -> Proc {
        let mut command = Command::new(BIN);
        command.args(args).envs(env.iter().copied());
        Proc::spawn(name, command, logs)
    }

    /// Starts `WRAPPER... vla-mesh ARGS`: the binary run by another program (`setpriv`, say).
    pub fn start_under(wrapper: &[&str], name: &str, args: &[String], logs: &Path) -> Proc {
        let (program, wrapper_args) = wrapper.split_first().expect("a wrapper program");
        let mut command = Command::new(program);
        command.args(wrapper_args).arg(BIN).args(args);
        Proc::spawn(name, command, logs)
    }

    fn spawn(name: &str, mut command: Command, logs: &Path) -> Proc {
        let log = logs.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).unwrap();
        let child = command
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(file.try_clone().unwrap())
            .stderr(file)
            .spawn()
            .expect("spawn vla-mesh");
        Proc {
            name: name.to_owned(),
            child,
            log,
        }
    }

    /// Still running?
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// SIGKILL.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// The log so far (for failure messages).
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// A router process listening on `port`.
pub fn router(model: &Path, port: u16, extra: &[&str], logs: &Path) -> Proc {
    let mut args: Vec<String> = vec![
        "serve".into(),
        "router".into(),
        "--model".into(),
        model.display().to_string(),
    ];
    args.extend(["--listen".into(), format!("tcp/127.0.0.1:{port}")]);
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::start("router", &args, logs)
}

/// A stage worker process connecting to the router on `port`.
pub fn worker(stage: &str, id: &str, model: &Path, port: u16, logs: &Path) -> Proc {
    worker_with(stage, id, model, port, &[], logs)
}

/// [`worker`] with `extra` flags after the usual ones.
pub fn worker_with(
    stage: &str,
    id: &str,
    model: &Path,
    port: u16,
    extra: &[&str],
    logs: &Path,
) -> Proc {
    Proc::start(id, &worker_args(stage, id, model, port, extra), logs)
}

/// The arguments of [`worker_with`].
pub fn worker_args(stage: &str, id: &str, model: &Path, port: u16, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "serve".into(),
        stage.into(),
        "--model".into(),
        model.display().to_string(),
        "--worker-id".into(),
        id.into(),
        "--connect".into(),
        format!("tcp/127.0.0.1:{port}"),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

/// A robot-side client session connected to the router on `port`.
pub async fn client(port: u16) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    for (key, value) in [
        ("mode", "\"client\"".to_owned()),
        ("scouting/multicast/enabled", "false".to_owned()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
    ] {
        config.insert_json5(key, &value).unwrap();
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        match zenoh::open(config.clone()).await {
            Ok(session) => return session,
            Err(e) if Instant::now() < deadline => {
                eprintln!("client not connected yet: {e}");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("cannot connect to the router on {port}: {e}"),
        }
    }
}

/// Waits (bounded) until the live worker tokens of `fleet` include every `(stage, id)` given.
pub async fn wait_for_workers(session: &zenoh::Session, ids: &[&str], within: Duration) {
    let sub = session
        .liveliness()
        .declare_subscriber(keys::all_workers("default").unwrap())
        .history(true)
        .await
        .unwrap();
    let mut seen = std::collections::BTreeSet::new();
    let deadline = tokio::time::Instant::now() + within;
    while !ids.iter().all(|id| seen.contains(*id)) {
        let sample = tokio::time::timeout_at(deadline, sub.recv_async())
            .await
            .unwrap_or_else(|_| panic!("workers {ids:?} not all live; saw {seen:?}"))
            .unwrap();
        if let Ok(token) = WorkerToken::parse(sample.key_expr().as_str()) {
            match sample.kind() {
                zenoh::sample::SampleKind::Put => seen.insert(token.worker_id),
                zenoh::sample::SampleKind::Delete => seen.remove(&token.worker_id),
            };
        }
    }
}

/// One robot request and the inputs the in-process model needs to recompute it.
pub struct Probe {
    pub request: InferRequest,
    pub tensors: Vec<WireTensor>,
    pub sample: SampleInputs,
}

/// The request of robot `robot` at tick `tick`: inputs vary with both, noise from a seed.
pub fn probe(cfg: &FoundryVlaConfig, model: &str, robot: u64, tick: u64, timeout_ms: u32) -> Probe {
    let (n, side) = (cfg.images_per_sample, cfg.vit.img_size);
    let (t, a) = (cfg.horizon(), cfg.action_dim);
    let images = gaussian_noise(robot * 1000 + tick, n * 3 * side * side);
    let ids = demo_prompt(cfg, n, 3 + (robot as usize % 4), robot);
    let proprio = gaussian_noise(robot * 7 + tick + 1, cfg.proprio_steps() * cfg.proprio_dim);
    let past = gaussian_noise(robot * 13 + tick + 2, cfg.past * a);
    let seed = robot * 1_000_003 + tick;
    let request = InferRequest {
        model: model.to_owned(),
        robot_id: format!("robot-{robot}"),
        request_id: robot << 32 | tick,
        timeout_ms,
        noise_seed: Some(seed),
        task_id: None,
        instruction: None,
    };
    let tensors = vec![
        WireTensor::from_f32(names::IMAGES, vec![n, 3, side, side], &images).unwrap(),
        WireTensor::from_i64(names::INPUT_IDS, vec![ids.len()], &ids).unwrap(),
        WireTensor::from_f32(
            names::PROPRIO,
            vec![cfg.proprio_steps(), cfg.proprio_dim],
            &proprio,
        )
        .unwrap(),
        WireTensor::from_f32(names::PAST_ACTIONS, vec![cfg.past, a], &past).unwrap(),
    ];
    let mut actions = vec![0.0; t * a];
    actions[..cfg.past * a].copy_from_slice(&past);
    let sample = SampleInputs {
        input_ids: ids,
        pixel_values: images,
        image_count: n,
        image_height: side,
        image_width: side,
        proprio,
        actions,
        past_mask: (0..t).map(|i| i < cfg.past).collect(),
        noise: gaussian_noise(seed, t * a),
    };
    Probe {
        request,
        tensors,
        sample,
    }
}

/// Sends one request; returns the reply and the round-trip time.
pub async fn send(
    session: &zenoh::Session,
    probe: &Probe,
) -> (Result<(InferReply, Vec<WireTensor>), String>, Duration) {
    let start = Instant::now();
    let wait = Duration::from_millis(u64::from(probe.request.timeout_ms) + 3000);
    let result =
        vla_router::client::infer(session, "default", &probe.request, &probe.tensors, wait)
            .await
            .map_err(|e| e.to_string());
    (result, start.elapsed())
}

/// The actions of a successful reply, or the error code.
pub fn actions_or_code(reply: &(InferReply, Vec<WireTensor>)) -> Result<Vec<f32>, String> {
    match &reply.0.result {
        InferOutcome::Ok { .. } => {
            let t = reply
                .1
                .iter()
                .find(|t| t.name == names::ACTIONS)
                .ok_or("no actions tensor")?;
            t.to_f32().map_err(|e| e.to_string())
        }
        InferOutcome::Err(e) => Err(e.code.as_str().to_owned()),
    }
}

/// What the in-process model returns for a probe.
pub fn reference(model: &FoundryVla, probe: &Probe, flow_steps: usize) -> Vec<f32> {
    model
        .generate(std::slice::from_ref(&probe.sample), flow_steps, None)
        .unwrap()
}

/// Largest absolute difference.
pub fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

// ---- VAT and multi-model helpers (tests/vat_mesh.rs, tests/vat_convert.rs) ----

/// A router process serving every model folder in `models` (ids: the folders' names).
pub fn router_models(models: &[&Path], port: u16, extra: &[&str], logs: &Path) -> Proc {
    let mut args: Vec<String> = vec!["serve".into(), "router".into()];
    for model in models {
        args.extend(["--model".into(), model.display().to_string()]);
    }
    args.extend(["--listen".into(), format!("tcp/127.0.0.1:{port}")]);
    args.extend(extra.iter().map(|s| s.to_string()));
    Proc::start("router", &args, logs)
}

/// A VAT model folder (the golden vat_tiny geometry, seeded weights) written by
/// `vla-mesh init-model --preset vat-tiny` (the binary, not the library).
pub fn vat_tiny_model(root: &Path) -> PathBuf {
    let dir = root.join("vat_tiny");
    let status = Command::new(BIN)
        .args([
            "init-model",
            "--preset",
            "vat-tiny",
            "--seed",
            "11",
            "--out",
        ])
        .arg(&dir)
        .stdout(Stdio::null())
        .status()
        .expect("run init-model");
    assert!(status.success(), "init-model --preset vat-tiny failed");
    dir
}

/// The shared golden folder (`<repo>/../shared/golden`, or `VLA_GOLDEN_DIR`), or `None` with a
/// notice when it is absent outside CI; under `CI=true` a missing folder fails the test.
pub fn golden_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("VLA_GOLDEN_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/golden"),
        PathBuf::from,
    );
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "golden fixtures missing at {}",
        dir.display()
    );
    eprintln!(
        "notice: golden fixtures not found at {}; skipping",
        dir.display()
    );
    None
}

/// One VAT robot request and what the in-process model needs to recompute it.
pub struct VatProbe {
    pub request: InferRequest,
    pub tensors: Vec<WireTensor>,
    /// The pixels as the worker sees them (bf16-rounded when sent as bf16).
    pub pixels: Vec<f32>,
    /// The task the request names (by id or by instruction).
    pub task_id: u32,
}

/// The VAT request of robot `robot` at tick `tick`: images vary with both; the task is sent as
/// an id on even ticks and as its libero_spatial instruction on odd ones; odd robots send bf16.
pub fn vat_probe(
    cfg: &vla_runtime::models::vat::VatConfig,
    model: &str,
    robot: u64,
    tick: u64,
    timeout_ms: u32,
) -> VatProbe {
    let (c, side) = (cfg.cameras, cfg.img_size);
    let shape = vec![c, 3, side, side];
    let values = gaussian_noise(robot * 7919 + tick * 31 + 5, c * 3 * side * side);
    let images = if robot % 2 == 1 {
        WireTensor::from_f32_as_bf16(names::IMAGES, shape, &values).unwrap()
    } else {
        WireTensor::from_f32(names::IMAGES, shape, &values).unwrap()
    };
    let pixels = images.to_f32().unwrap();
    let table = vla_runtime::models::vat::TaskTable::for_suite("libero_spatial").unwrap();
    let task_id = ((robot + tick) % table.len() as u64) as u32;
    let (id, instruction) = if tick % 2 == 0 {
        (Some(task_id), None)
    } else {
        (None, Some(table.instruction(task_id).unwrap().to_owned()))
    };
    let request = InferRequest {
        model: model.to_owned(),
        robot_id: format!("vat-robot-{robot}"),
        request_id: (1 << 62) | robot << 32 | tick,
        timeout_ms,
        noise_seed: None,
        task_id: id,
        instruction,
    };
    VatProbe {
        request,
        tensors: vec![images],
        pixels,
        task_id,
    }
}

/// What the vat stage answers for a probe: the in-process forward, un-normalised, as f32.
pub fn vat_reference(model: &vla_runtime::models::vat::VatModel, probe: &VatProbe) -> Vec<f32> {
    let cfg = model.config();
    let input = vla_runtime::models::vat::VatInput {
        pixels: &probe.pixels,
        cameras: cfg.cameras,
        height: cfg.img_size,
        width: cfg.img_size,
        task_id: probe.task_id,
    };
    let normalized = model.forward(&[input], None).unwrap();
    model
        .unnormalize(&normalized)
        .unwrap()
        .iter()
        .map(|&v| v as f32)
        .collect()
}

/// Sends any request; returns the reply (or the transport failure) and the round-trip time.
pub async fn send_request(
    session: &zenoh::Session,
    request: &InferRequest,
    tensors: &[WireTensor],
) -> (Result<(InferReply, Vec<WireTensor>), String>, Duration) {
    let start = Instant::now();
    let wait = Duration::from_millis(u64::from(request.timeout_ms) + 3000);
    let result = vla_router::client::infer(session, "default", request, tensors, wait)
        .await
        .map_err(|e| e.to_string());
    (result, start.elapsed())
}

/// The error code and message of a reply, or `"ok"` / the transport failure.
pub fn outcome_text(result: &Result<(InferReply, Vec<WireTensor>), String>) -> (String, String) {
    match result {
        Ok((reply, _)) => match &reply.result {
            InferOutcome::Ok { .. } => ("ok".into(), String::new()),
            InferOutcome::Err(e) => (e.code.as_str().to_owned(), e.message.clone()),
        },
        Err(e) => ("transport".into(), e.clone()),
    }
}
