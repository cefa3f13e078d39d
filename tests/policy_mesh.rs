//! A published Foundry-VLA policy served end to end across real processes on loopback: a router,
//! vision / llm / flow workers and the policy gateway (`vla-mesh gateway`), with robots on the
//! robot-side client library (`vla_robot::PolicyClient`) stepping through the golden adapter
//! trace's observations (32 calls, two episodes, replans at calls 8, 15, 22 and 8 again).
//!
//! What must hold:
//! - every action a robot executes equals, within 1e-6 (grippers exactly), the in-process
//!   `vla_policy::PolicySession` driven by the in-process model (`vla-runtime`) on the same
//!   observations and noise seeds, for the reference cadence and for a robot's own cadence, with
//!   JPEG, PNG and raw frames, while two robots replan at the same time;
//! - bad input (a corrupt or truncated image, an unknown or missing camera, a missing arm, a
//!   4-channel frame, a short window, a wrong model, bytes that are no frame) gets a typed
//!   `invalid_request` naming the problem, sent while another robot replans, without disturbing
//!   that robot's numbers or any process;
//! - a corrupt frame is refused at its own step by the client; unverified, the gateway refuses
//!   the replan, and the robot keeps its buffer and counter and replans on its next steps;
//! - behind the openpi endpoint (`vla_gateway::OpenpiBackend`), one infer with one executed step
//!   equals the reference's step at open_loop_steps 1, and a bad observation fails alone;
//! - `vla-mesh convert --model` converts the published folder's EMA checkpoint in place, and the
//!   gateway refuses folders that miss a file or disagree with the model, naming what is wrong.

mod common;
mod policy_fixture;

use std::path::Path;
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{client, free_port, golden_dir, router, scratch, wait_for_workers, worker, Proc, BIN};
use policy_fixture::{build, trace_calls, write_processor, PolicyFixture, TraceCall, MODEL_ID};
use vla_gateway::vla_openpi::{CameraImage as OpenpiImage, MappedObservation, PolicyBackend};
use vla_mesh_protocol::act::{ActOutcome, ActReply, ActRequest, ImageCodec};
use vla_mesh_protocol::{ErrorCode, WireTensor};
use vla_policy::{
    encode_jpeg, encode_png, ModelInputs, Observation, PolicyLayout, PolicyOptions, PolicySession,
    PosesAndGrippers,
};
use vla_robot::wire::{action_to_wire, state_to_wire};
use vla_robot::{
    CameraImage, ClientConfig, NoiseSeeds, PolicyClient, RobotError, RobotObservation,
};
use vla_runtime::models::foundry_vla::{FoundryVla, SampleInputs};
use vla_runtime::noise::gaussian_noise;

/// The workers' default sampler steps.
const FLOW_STEPS: usize = 8;

/// The in-process reference: a session plus the model, drawing seed `next_seed` per replan.
struct Reference {
    session: PolicySession,
    model: Arc<FoundryVla>,
    next_seed: u64,
    replans: usize,
}

impl Reference {
    fn new(
        policy: &PolicyFixture,
        options: PolicyOptions,
        model: Arc<FoundryVla>,
        first: u64,
    ) -> Self {
        let loaded = vla_gateway::load_policy(&policy.policy, &policy.processor, options).unwrap();
        Self {
            session: PolicySession::new(loaded.spec),
            model,
            next_seed: first,
            replans: 0,
        }
    }

    fn step(&mut self, obs: &Observation) -> vla_policy::StepOutput {
        let seed = self.next_seed;
        let model = Arc::clone(&self.model);
        let mut called = false;
        let out = self
            .session
            .step(obs, |inputs: ModelInputs| -> Result<Vec<f32>, String> {
                called = true;
                let mut ids: Vec<i64> = inputs.input_ids.iter().map(|&i| i64::from(i)).collect();
                ids.pop();
                let [n, _, h, w] = inputs.pixel_values.shape;
                let [t, a] = inputs.actions_shape;
                let sample = SampleInputs {
                    input_ids: ids,
                    pixel_values: inputs.pixel_values.data.clone(),
                    image_count: n,
                    image_height: h,
                    image_width: w,
                    proprio: inputs.proprioception.clone(),
                    actions: inputs.actions.clone(),
                    past_mask: inputs.past_mask.clone(),
                    noise: gaussian_noise(seed, t * a),
                };
                model
                    .generate(&[sample], FLOW_STEPS, None)
                    .map_err(|e| e.to_string())
            })
            .unwrap();
        if called {
            self.next_seed += 1;
            self.replans += 1;
        }
        out
    }
}

/// The robot's frames: camera 0 as JPEG, camera 1 as PNG (or all raw), and the observation the
/// in-process session sees (the same bytes, decoded).
fn observations(call: &TraceCall, mixed: bool) -> (RobotObservation, Observation) {
    let mut robot = RobotObservation {
        actual: call.actual.clone(),
        instruction: call.instruction.clone(),
        ..Default::default()
    };
    let mut local = Observation {
        actual: call.actual.clone(),
        language_instruction: call.instruction.clone(),
        ..Default::default()
    };
    for (i, (cam, img)) in call.images.iter().enumerate() {
        let frame = match (mixed, i) {
            (true, 0) => CameraImage::Jpeg(encode_jpeg(img, 90).unwrap()),
            (true, 1) => CameraImage::Png(encode_png(img).unwrap()),
            _ => CameraImage::Rgb(img.clone()),
        };
        local.images.insert(cam.clone(), frame.decode(cam).unwrap());
        robot.images.insert(cam.clone(), frame);
    }
    (robot, local)
}

/// Largest pose difference; grippers and arm names must match exactly.
fn action_diff(what: &str, got: &PosesAndGrippers, want: &PosesAndGrippers) -> f64 {
    assert_eq!(
        got.grippers, want.grippers,
        "{what}: grippers must be exact"
    );
    assert_eq!(
        got.poses.keys().collect::<Vec<_>>(),
        want.poses.keys().collect::<Vec<_>>(),
        "{what}: arms"
    );
    let mut worst = 0f64;
    for (name, w) in &want.poses {
        let g = &got.poses[name];
        let pairs = g
            .translation
            .iter()
            .zip(&w.translation)
            .chain(g.rotation.iter().flatten().zip(w.rotation.iter().flatten()));
        for (a, b) in pairs {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(worst <= 1e-6, "{what}: actions differ by {worst:e}");
    worst
}

const KEYMAP: &str = r#"
cameras:
  scene_right_0: { key: observation/scene_right_0 }
  scene_left_0: { key: observation/scene_left_0 }
  wrist_left_plus: { key: observation/wrist_left_plus }
  wrist_right_minus: { key: observation/wrist_right_minus }
state:
  "robot__actual__poses__left::panda__xyz": { key: observation/state, slice: [0, 3] }
  "robot__actual__poses__right::panda__xyz": { key: observation/state, slice: [3, 6] }
  "robot__actual__poses__left::panda__rot_6d": { key: observation/state, slice: [6, 12] }
  "robot__actual__poses__right::panda__rot_6d": { key: observation/state, slice: [12, 18] }
  "robot__actual__grippers__left::panda_hand": { key: observation/gripper, slice: [0, 1] }
  "robot__actual__grippers__right::panda_hand": { key: observation/gripper, slice: [1, 2] }
prompt: { key: prompt }
"#;

/// What the openpi endpoint hands the backend for a trace call, after the key map above.
fn openpi_observation(call: &TraceCall) -> MappedObservation {
    let mut obs = MappedObservation {
        prompt: Some(call.instruction.clone()),
        ..Default::default()
    };
    for (cam, img) in &call.images {
        obs.images.insert(
            cam.clone(),
            OpenpiImage {
                width: img.width(),
                height: img.height(),
                rgb: img.as_bytes().to_vec(),
            },
        );
    }
    for (robot, pose) in &call.actual.poses {
        obs.state.insert(
            format!("robot__actual__poses__{robot}__xyz"),
            pose.translation.to_vec(),
        );
        obs.state.insert(
            format!("robot__actual__poses__{robot}__rot_6d"),
            vla_policy::poses::matrix_to_rot6d(&pose.rotation).to_vec(),
        );
    }
    for (gripper, v) in &call.actual.grippers {
        obs.state
            .insert(format!("robot__actual__grippers__{gripper}"), vec![*v]);
    }
    obs
}

fn gateway_proc(fx: &PolicyFixture, port: u16, logs: &Path) -> Proc {
    let args: Vec<String> = vec![
        "gateway".into(),
        "--policy".into(),
        fx.policy.display().to_string(),
        "--processor".into(),
        fx.processor.display().to_string(),
        "--model-id".into(),
        MODEL_ID.into(),
        "--connect".into(),
        format!("tcp/127.0.0.1:{port}"),
    ];
    Proc::start("gateway", &args, logs)
}

/// A valid raw act request for the window (prev, now), built by hand as a non-Rust client would.
fn good_request(
    layout: &PolicyLayout,
    prev: &TraceCall,
    now: &TraceCall,
    id: u64,
) -> (ActRequest, Vec<WireTensor>) {
    let mut images = Vec::new();
    let mut tensors = Vec::new();
    for slot in layout.image_slots() {
        let call = if slot.index == 0 { now } else { prev };
        let img = &call
            .images
            .iter()
            .find(|(c, _)| *c == slot.camera)
            .unwrap()
            .1;
        let (entry, tensor) = CameraImage::Rgb(img.clone())
            .to_wire(&slot.camera, slot.index, false)
            .unwrap();
        images.push(entry);
        tensors.push(tensor);
    }
    let current = layout
        .action_parts(&layout.read_action(&now.actual).unwrap())
        .unwrap();
    let request = ActRequest {
        model: MODEL_ID.into(),
        robot_id: "robot-b".into(),
        request_id: id,
        timeout_ms: 10_000,
        noise_seed: Some(77),
        instruction: now.instruction.clone(),
        images,
        states: vec![
            state_to_wire(&prev.actual),
            state_to_wire(&prev.actual),
            state_to_wire(&now.actual),
        ],
        past_actions: vec![action_to_wire(&current, false); layout.past()],
        past_mask: Some(vec![true; layout.past()]),
    };
    (request, tensors)
}

fn replace_image(
    req: &mut ActRequest,
    tensors: &mut [WireTensor],
    slot: &str,
    encoding: ImageCodec,
    tensor: WireTensor,
) {
    let i = tensors.iter().position(|t| t.name == slot).unwrap();
    req.images[i].encoding = encoding;
    tensors[i] = WireTensor {
        name: slot.into(),
        ..tensor
    };
}

/// Robot B's bad inputs, each a typed `invalid_request` naming the problem; a good request first.
async fn bad_inputs(
    session: &zenoh::Session,
    layout: &PolicyLayout,
    prev: &TraceCall,
    now: &TraceCall,
) -> usize {
    let wait = Duration::from_secs(20);
    let (good, good_t) = good_request(layout, prev, now, 100);
    let reply = vla_robot::act(session, "default", &good, &good_t, wait)
        .await
        .unwrap();
    match &reply.result {
        ActOutcome::Ok { steps, .. } => assert_eq!(steps.len(), layout.action_timesteps()),
        ActOutcome::Err(e) => panic!("the unmodified request failed: {e}"),
    }
    let (h, w) = (
        now.images[0].1.height() as usize,
        now.images[0].1.width() as usize,
    );
    let mut cases: Vec<(&str, ActRequest, Vec<WireTensor>, &str)> = Vec::new();

    let (mut r, mut t) = (good.clone(), good_t.clone());
    let junk = WireTensor::from_u8("x", vec![6], vec![0xff, 0xd8, 0xff, 1, 2, 3]).unwrap();
    replace_image(&mut r, &mut t, "scene_left_0_t0", ImageCodec::Jpeg, junk);
    cases.push(("corrupt jpeg", r, t, "scene_left_0_t0"));

    let (mut r, mut t) = (good.clone(), good_t.clone());
    let png = encode_png(&now.images[1].1).unwrap();
    let cut = WireTensor::from_u8("x", vec![png.len() / 2], png[..png.len() / 2].to_vec()).unwrap();
    replace_image(&mut r, &mut t, "scene_left_0_t-1", ImageCodec::Png, cut);
    cases.push(("truncated png", r, t, "scene_left_0_t-1"));

    let (mut r, mut t) = (good.clone(), good_t.clone());
    r.images[0].camera = "kitchen_0".into();
    t[0].name = format!("kitchen_0_t{}", r.images[0].frame);
    cases.push(("unknown camera", r, t, "kitchen_0"));

    let (mut r, mut t) = (good.clone(), good_t.clone());
    let i = t
        .iter()
        .position(|x| x.name == "wrist_right_minus_t0")
        .unwrap();
    r.images.remove(i);
    t.remove(i);
    cases.push(("missing camera", r, t, "wrist_right_minus_t0"));

    let (mut r, t) = (good.clone(), good_t.clone());
    r.states[2].poses.retain(|p| p.name != "right::panda");
    cases.push(("missing arm", r, t, "right::panda"));

    let (mut r, mut t) = (good.clone(), good_t.clone());
    let four = WireTensor::from_u8("x", vec![h, w, 4], vec![7; h * w * 4]).unwrap();
    replace_image(
        &mut r,
        &mut t,
        "wrist_left_plus_t0",
        ImageCodec::RawRgb8,
        four,
    );
    cases.push(("4-channel frame", r, t, "4 channels"));

    let (mut r, t) = (good.clone(), good_t.clone());
    r.states.remove(0);
    cases.push(("short window", r, t, "states"));

    let (mut r, t) = (good.clone(), good_t.clone());
    r.model = "another-model".into();
    cases.push(("wrong model", r, t, "another-model"));

    let n = cases.len() + 1;
    let key = vla_mesh_protocol::keys::act("default", MODEL_ID).unwrap();
    for (what, r, t, needle) in cases {
        let frame = vla_mesh_protocol::encode(&r, &t).unwrap();
        let reply = vla_robot::act_bytes(session, &key, frame, wait)
            .await
            .unwrap();
        expect_invalid(what, &reply, needle);
    }
    let reply = vla_robot::act_bytes(session, &key, b"not a frame".to_vec(), wait)
        .await
        .unwrap();
    expect_invalid("garbage bytes", &reply, "magic");
    n
}

fn expect_invalid(what: &str, reply: &ActReply, needle: &str) {
    match &reply.result {
        ActOutcome::Err(e) => {
            assert_eq!(e.code, ErrorCode::InvalidRequest, "{what}: {e}");
            assert!(
                e.message.contains(needle),
                "{what}: `{}` lacks `{needle}`",
                e.message
            );
        }
        ActOutcome::Ok { .. } => panic!("{what}: accepted"),
    }
}

fn convert_in_place(fx: &PolicyFixture) {
    let out = Command::new(BIN)
        .args(["convert", "--model"])
        .arg(&fx.policy)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(fx.policy.join("model.safetensors").is_file());
    assert!(fx.policy.join("model.safetensors.source").is_file());
}

#[test]
fn robots_act_through_the_gateway_exactly_like_the_in_process_policy() {
    let Some(golden) = golden_dir() else { return };
    let logs = scratch("policy-mesh");
    let fx = build(&golden, &logs);
    convert_in_place(&fx);
    let calls = trace_calls(&golden);
    assert_eq!(calls.len(), 32);

    let port = free_port();
    let mut router = router(&fx.policy, port, &[], &logs);
    let mut workers = vec![
        worker("vision", "vision-p", &fx.policy, port, &logs),
        worker("llm", "llm-p", &fx.policy, port, &logs),
        worker("flow", "flow-p", &fx.policy, port, &logs),
    ];
    let mut gateway = gateway_proc(&fx, port, &logs);
    let model = Arc::new(FoundryVla::load(&fx.policy).unwrap());
    let reference_cadence = PolicyOptions::lbm_launch_defaults();
    let fast_cadence = PolicyOptions {
        open_loop_steps: 4,
        ..reference_cadence
    };
    let mut ref_a = Reference::new(&fx, reference_cadence, Arc::clone(&model), 500);
    let mut ref_c = Reference::new(&fx, fast_cadence, Arc::clone(&model), 9000);

    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let session = client(port).await;
        wait_for_workers(&session, &["vision-p", "llm-p", "flow-p"], Duration::from_secs(120)).await;
        let deadline = Instant::now() + Duration::from_secs(120);
        let info = loop {
            match vla_robot::fetch_info(&session, "default", MODEL_ID, Duration::from_secs(2)).await {
                Ok(info) => break info,
                Err(e) => {
                    assert!(gateway.alive(), "gateway exited:\n{}", gateway.log_text());
                    assert!(Instant::now() < deadline, "gateway never answered: {e}\n{}", gateway.log_text());
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            }
        };
        assert_eq!(info.action_fields.len(), 6);
        assert_eq!((info.past_timesteps, info.future_timesteps, info.open_loop_steps), (2, 8, 8));

        let config = |robot: &str, first: u64| ClientConfig {
            noise: NoiseSeeds::Sequence { first },
            ..ClientConfig::new(MODEL_ID, robot)
        };
        let mut a = PolicyClient::connect(session.clone(), config("robot-a", 500)).await.unwrap();
        let mut c = PolicyClient::connect(
            session.clone(),
            ClientConfig {
                options: Some(fast_cadence),
                ..config("robot-c", 9000)
            },
        )
        .await
        .unwrap();
        let layout = Arc::clone(a.layout());
        let (mut worst_a, mut worst_c, mut robot_replans) = (0f64, 0f64, 0);
        let mut bad_checked = 0;
        for (i, call) in calls.iter().enumerate() {
            if call.call_in_episode == 1 && i > 0 {
                a.reset();
                ref_a.session.reset();
            }
            let (obs_a, local_a) = observations(call, true);
            let (obs_c, local_c) = observations(call, false);
            let with_c = i < 12;
            let (out_a, out_c, bad) = tokio::join!(
                tokio::time::timeout(Duration::from_secs(60), a.step(&obs_a)),
                async {
                    if with_c {
                        Some(tokio::time::timeout(Duration::from_secs(60), c.step(&obs_c)).await)
                    } else {
                        None
                    }
                },
                async {
                    // Robot B's bad inputs arrive while robot A (and C) replan.
                    if i == 7 {
                        bad_inputs(&session, &layout, &calls[i - 1], call).await
                    } else {
                        0
                    }
                },
            );
            bad_checked += bad;
            let out_a = out_a.expect("robot a timed out").unwrap_or_else(|e| panic!("call {}: {e}", i + 1));
            let want_a = tokio::task::block_in_place(|| ref_a.step(&local_a));
            assert_eq!(out_a.replanned, want_a.replanned, "call {}: cadence", i + 1);
            robot_replans += usize::from(out_a.replanned);
            worst_a = worst_a.max(action_diff(&format!("robot a call {}", i + 1), &out_a.action, &want_a.action));
            if let Some(out_c) = out_c {
                let out_c = out_c.expect("robot c timed out").unwrap();
                let want_c = tokio::task::block_in_place(|| ref_c.step(&local_c));
                assert_eq!(out_c.replanned, want_c.replanned, "robot c call {}", i + 1);
                worst_c = worst_c.max(action_diff(&format!("robot c call {}", i + 1), &out_c.action, &want_c.action));
            }
        }
        assert_eq!((robot_replans, ref_a.replans), (4, 4), "replans at 8, 15, 22 and 8 again");
        assert_eq!(ref_c.replans, 3, "robot c replans at 4, 7 and 10");
        assert_eq!(bad_checked, 9);
        eprintln!("max |robot − in-process|: robot a {worst_a:e}, robot c {worst_c:e}");

        // A corrupt frame is refused at its own step, locally, and leaves no trace.
        let mut b = PolicyClient::connect(session.clone(), config("robot-b", 42)).await.unwrap();
        let corrupt = |call: &TraceCall| {
            let (mut obs, _) = observations(call, false);
            obs.images
                .insert("scene_left_0".into(), CameraImage::Jpeg(b"\xff\xd8\xffnope".to_vec()));
            obs
        };
        for call in &calls[..7] {
            assert!(!b.step(&observations(call, false).0).await.unwrap().replanned);
        }
        let err = b.step(&corrupt(&calls[7])).await.unwrap_err();
        assert!(matches!(&err, RobotError::Policy(_)), "{err}");
        assert_eq!(err.code(), ErrorCode::InvalidRequest);
        assert_eq!(b.state().open_loop_counter(), 7);
        assert!(b.step(&observations(&calls[8], false).0).await.unwrap().replanned);

        // Unverified, the gateway refuses the replan; the buffer and counter stay, and the robot
        // replans at every step until the corrupt frame has left the window (t0, then t−1).
        let mut d = PolicyClient::connect(
            session.clone(),
            ClientConfig {
                verify_frames: false,
                ..config("robot-d", 43)
            },
        )
        .await
        .unwrap();
        for call in &calls[..7] {
            assert!(!d.step(&observations(call, false).0).await.unwrap().replanned);
        }
        let buffer = d.state().action_buffer().to_vec();
        for (call, slot) in [(&calls[7], "scene_left_0_t0"), (&calls[8], "scene_left_0_t-1")] {
            let obs = if slot.ends_with("t0") { corrupt(call) } else { observations(call, false).0 };
            let err = d.step(&obs).await.unwrap_err();
            assert!(
                matches!(&err, RobotError::Gateway(e) if e.code == ErrorCode::InvalidRequest && e.message.contains(slot)),
                "{err}"
            );
            assert_eq!(d.state().open_loop_counter(), 7, "the failed replan left the counter");
            assert_eq!(d.state().action_buffer(), &buffer[..], "and the buffer");
        }
        let retry = d.step(&observations(&calls[9], false).0).await.unwrap();
        assert!(retry.replanned, "the replan succeeds once the frame is out of the window");
        assert_eq!(retry.open_loop_counter, 1);

        // openpi: with one executed step per infer, the backend's first row is the reference's
        // executed action at open_loop_steps 1; a bad observation fails alone.
        let one = PolicyOptions {
            open_loop_steps: 1,
            ..reference_cadence
        };
        let mut ref_o = Reference::new(&fx, one, Arc::clone(&model), 7000);
        let spec = vla_gateway::load_policy(&fx.policy, &fx.processor, one).unwrap().spec;
        let front = vla_gateway::PolicyFront::new(
            session.clone(),
            spec,
            vla_gateway::FrontConfig::new(MODEL_ID),
        );
        let keymap = vla_gateway::openpi::KeyMap::from_yaml_str(KEYMAP).unwrap();
        let backend = vla_gateway::OpenpiBackend::new(
            front,
            &keymap,
            vla_gateway::OpenpiConfig {
                executed_steps: 1,
                default_instruction: "Do the task".into(),
                first_seed: Some(7000),
            },
        )
        .unwrap();
        let mut openpi_session = backend.open_session();
        // Each connection is its own robot to the router (its per-robot share, its logs).
        let other = backend.open_session();
        assert_ne!(openpi_session.robot_id(), other.robot_id());
        let mut worst_o = 0f64;
        for (i, call) in calls[..4].iter().enumerate() {
            if i == 2 {
                let mut bad = openpi_observation(call);
                bad.images.remove("wrist_left_plus");
                let err = backend.infer(&mut openpi_session, bad).await.unwrap_err();
                assert_eq!(err.code, ErrorCode::InvalidRequest, "{err}");
                assert!(err.message.contains("wrist_left_plus_t0"), "{err}");
            }
            let chunk = backend
                .infer(&mut openpi_session, openpi_observation(call))
                .await
                .unwrap();
            assert_eq!((chunk.horizon(), chunk.action_dim()), (9, 20));
            let got = layout.executable(chunk.row(0).unwrap()).unwrap();
            let want = tokio::task::block_in_place(|| ref_o.step(&observations(call, false).1));
            assert!(want.replanned);
            worst_o = worst_o.max(action_diff(&format!("openpi call {}", i + 1), &got, &want.action));
        }
        eprintln!("max |openpi − in-process|: {worst_o:e}");
    });
    assert!(router.alive(), "router died:\n{}", router.log_text());
    assert!(gateway.alive(), "gateway died:\n{}", gateway.log_text());
    for w in &mut workers {
        assert!(w.alive(), "{} died:\n{}", w.name, w.log_text());
    }
}

fn gateway_load_error(fx: &PolicyFixture) -> String {
    let out = Command::new(BIN)
        .args(["gateway", "--policy"])
        .arg(&fx.policy)
        .arg("--processor")
        .arg(&fx.processor)
        .args(["--connect", "tcp/127.0.0.1:9"])
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn the_gateway_names_what_a_policy_or_processor_folder_lacks() {
    let Some(golden) = golden_dir() else { return };
    let root = scratch("policy-load-errors");
    let fx = build(&golden, &root);
    std::fs::remove_file(fx.policy.join("stats.json")).unwrap();
    std::fs::remove_file(fx.policy.join("config_model.yaml")).unwrap();
    let msg = gateway_load_error(&fx);
    assert!(
        msg.contains("stats.json") && msg.contains("config_model.yaml"),
        "{msg}"
    );

    let fx = build(&golden, &root.join("no-tokenizer"));
    std::fs::remove_file(fx.processor.join("tokenizer.json")).unwrap();
    let msg = gateway_load_error(&fx);
    assert!(msg.contains("tokenizer.json"), "{msg}");

    let fx = build(&golden, &root.join("wrong-tokens"));
    write_processor(&golden.join("policy_io"), &fx.processor, 5);
    let msg = gateway_load_error(&fx);
    assert!(
        msg.contains("image tokens per image") && msg.contains('5'),
        "{msg}"
    );
}
