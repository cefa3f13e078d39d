//! openpi's own client against the whole mesh: a router, vision / llm / flow workers and the
//! policy gateway (`vla-mesh gateway --openpi-listen`) as processes on loopback, serving the
//! published tiny policy of `tests/policy_fixture`.
//!
//! What must hold:
//! - `openpi_client.websocket_client_policy.WebsocketClientPolicy` (PyPI openpi-client 0.1.2 in
//!   a virtual environment) connects unchanged, receives the metadata dict, and gets for every
//!   observation of a stream a dict whose `"actions"` is a finite float64 numpy array of the
//!   policy's shape (1 + future rows, the action fields' width);
//! - its observations use openpi's conventions end to end: flat `observation/...` keys, a nested
//!   dict, HWC and CHW uint8 images, one state vector sliced into arm poses and grippers;
//! - a raw WebSocket client on another connection, at the same time, sends frames that are no
//!   msgpack, text frames, observations with missing keys or the wrong dtype or shape: each gets
//!   an error text naming the problem, its connection stays usable, and the Python stream is
//!   not disturbed; the Python client itself sees a bad observation as `RuntimeError` and goes
//!   on.
//!
//! Needs the golden fixtures (for the policy folder) and python3 with venv and PyPI: without
//! them it prints a notice and passes, except under `CI=true`, where it fails.

mod common;
mod policy_fixture;
#[path = "../services/openpi/tests/support/raw_ws.rs"]
mod raw_ws;
#[path = "../services/openpi/tests/support/venv.rs"]
mod venv;

use std::net::SocketAddr;
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{client, free_port, golden_dir, router, scratch, wait_for_workers, worker, Proc, BIN};
use policy_fixture::{build, trace_calls, PolicyFixture, MODEL_ID};
use raw_ws::{msgpack, RawWs, Reply};
use serde_json::json;
use vla_policy::PosesAndGrippers;

/// The fixture's layout (policy_fixture's doc): 20-d actions, past 2, future 8.
const ACTION_DIM: usize = 20;
const FUTURE: usize = 8;
/// The trace's camera frames are 60 × 80.
const HEIGHT: usize = 60;
const WIDTH: usize = 80;
const STEPS: usize = 12;

const KEYMAP: &str = r#"
cameras:
  scene_right_0: { key: observation/scene_right }
  scene_left_0: { key: observation/scene_left }
  wrist_left_plus: { key: [wrist, left], layout: chw }
  wrist_right_minus: { key: [wrist, right], layout: chw }
state:
  robot__actual__poses__left::panda__xyz: { key: observation/state, slice: [0, 3] }
  robot__actual__poses__left::panda__rot_6d: { key: observation/state, slice: [3, 9] }
  robot__actual__grippers__left::panda_hand: { key: observation/state, slice: [9, 10] }
  robot__actual__poses__right::panda__xyz: { key: observation/state, slice: [10, 13] }
  robot__actual__poses__right::panda__rot_6d: { key: observation/state, slice: [13, 19] }
  robot__actual__grippers__right::panda_hand: { key: observation/state, slice: [19, 20] }
prompt: { key: prompt }
"#;

/// The openpi state vector of a measured state: per arm xyz, rot_6d (the first two rotation
/// rows), gripper, in the key map's order.
fn state_vector(actual: &PosesAndGrippers) -> Vec<f64> {
    let mut v = Vec::with_capacity(20);
    for (arm, hand) in [
        ("left::panda", "left::panda_hand"),
        ("right::panda", "right::panda_hand"),
    ] {
        let pose = &actual.poses[arm];
        v.extend(pose.translation);
        v.extend(pose.rotation[0]);
        v.extend(pose.rotation[1]);
        v.push(actual.grippers[hand]);
    }
    v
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
}

fn gateway_proc(
    fx: &PolicyFixture,
    port: u16,
    openpi: SocketAddr,
    keymap: &Path,
    logs: &Path,
) -> Proc {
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
        "--openpi-listen".into(),
        openpi.to_string(),
        "--openpi-keymap".into(),
        keymap.display().to_string(),
    ];
    Proc::start("gateway", &args, logs)
}

/// A valid observation packed by hand (as msgpack_numpy would), for readiness checks.
fn raw_observation(state: &[f64]) -> Vec<u8> {
    let hwc = msgpack::ndarray(
        "|u1",
        &[HEIGHT as u32, WIDTH as u32, 3],
        &[90; HEIGHT * WIDTH * 3],
    );
    let chw = msgpack::ndarray(
        "|u1",
        &[3, HEIGHT as u32, WIDTH as u32],
        &[160; HEIGHT * WIDTH * 3],
    );
    let state: Vec<u8> = state
        .iter()
        .flat_map(|&x| (x as f32).to_le_bytes())
        .collect();
    msgpack::dict(&[
        ("observation/scene_right", hwc.clone()),
        ("observation/scene_left", hwc),
        (
            "wrist",
            msgpack::dict(&[("left", chw.clone()), ("right", chw)]),
        ),
        ("observation/state", msgpack::ndarray("<f4", &[20], &state)),
        ("prompt", msgpack::str("put the red bell pepper in the bin")),
    ])
}

/// Connects once the endpoint listens and the mesh answers a real observation; returns the
/// connection (metadata read) ready for more frames.
fn wait_until_serving(addr: SocketAddr, state: &[f64], gateway: &mut Proc) -> RawWs {
    let deadline = Instant::now() + Duration::from_secs(180);
    let mut last = String::new();
    loop {
        assert!(gateway.alive(), "gateway exited:\n{}", gateway.log_text());
        assert!(
            Instant::now() < deadline,
            "openpi endpoint never served ({last}):\n{}",
            gateway.log_text()
        );
        let mut ws = match RawWs::connect(addr) {
            Ok(ws) => ws,
            Err(e) => {
                last = e.to_string();
                std::thread::sleep(Duration::from_millis(200));
                continue;
            }
        };
        assert!(
            matches!(ws.recv().unwrap(), Reply::Binary(_)),
            "metadata first"
        );
        loop {
            ws.send_binary(&raw_observation(state)).unwrap();
            match ws.recv().unwrap() {
                Reply::Binary(_) => return ws,
                // The router may not have discovered every worker yet.
                Reply::Text(t) if t.starts_with("unavailable") => {
                    assert!(
                        Instant::now() < deadline,
                        "the mesh never served the gateway ({t}):\n{}",
                        gateway.log_text()
                    );
                    std::thread::sleep(Duration::from_millis(200));
                }
                other => panic!("readiness observation answered with {other:?}"),
            }
        }
    }
}

/// Sends malformed frames on `ws` until told to stop (at least one round); returns how many
/// error replies named the problem.
fn spam_malformed(mut ws: RawWs, state: Vec<f64>, stop: Arc<AtomicBool>) -> usize {
    let good = raw_observation(&state);
    let float_image = msgpack::ndarray(
        "<f4",
        &[HEIGHT as u32, WIDTH as u32, 3],
        &vec![0; HEIGHT * WIDTH * 12],
    );
    let gray = msgpack::ndarray(
        "|u1",
        &[HEIGHT as u32, WIDTH as u32],
        &vec![0; HEIGHT * WIDTH],
    );
    let with_scene = |img: Vec<u8>| {
        // Replace the first camera of a good observation by re-packing it.
        let chw = msgpack::ndarray("|u1", &[3, 2, 2], &[0; 12]);
        msgpack::dict(&[
            ("observation/scene_right", img),
            ("observation/scene_left", chw.clone()),
            (
                "wrist",
                msgpack::dict(&[("left", chw.clone()), ("right", chw)]),
            ),
            (
                "observation/state",
                msgpack::ndarray("<f4", &[20], &[0; 80]),
            ),
            ("prompt", msgpack::str("go")),
        ])
    };
    let no_state = msgpack::dict(&[("prompt", msgpack::str("go"))]);
    let frames: Vec<(u8, Vec<u8>, &str)> = vec![
        (raw_ws::BINARY, b"\xc1 is not msgpack".to_vec(), "marker"),
        (
            raw_ws::TEXT,
            b"{\"prompt\": \"go\"}".to_vec(),
            "text frames",
        ),
        (raw_ws::BINARY, good[..good.len() / 2].to_vec(), "truncated"),
        (raw_ws::BINARY, no_state, "is missing"),
        (raw_ws::BINARY, with_scene(float_image), "uint8"),
        (raw_ws::BINARY, with_scene(gray), "3 dimensions"),
        (
            raw_ws::BINARY,
            msgpack::dict(&[("unknown", msgpack::str("x"))]),
            "unknown",
        ),
    ];
    let mut named = 0;
    while !stop.load(Ordering::Relaxed) || named < frames.len() {
        let (op, payload, needle) = &frames[named % frames.len()];
        ws.send(*op, payload).unwrap();
        match ws.recv().unwrap() {
            Reply::Text(t) => {
                assert!(t.starts_with("invalid_request: "), "{t}");
                assert!(t.contains(needle), "{needle}: {t}");
            }
            other => panic!("malformed frame answered with {other:?}"),
        }
        named += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    // The connection survived all of it.
    ws.send_binary(&good).unwrap();
    assert!(
        matches!(ws.recv().unwrap(), Reply::Binary(_)),
        "good frame after garbage"
    );
    named
}

#[test]
fn openpi_clients_get_action_chunks_from_the_mesh_while_garbage_disturbs_nobody() {
    let Some(golden) = golden_dir() else { return };
    let Some(python) = venv::openpi_python(Path::new(env!("CARGO_TARGET_TMPDIR"))) else {
        return;
    };
    let logs = scratch("openpi-client");
    let fx = build(&golden, &logs);
    convert_in_place(&fx);
    let keymap = logs.join("openpi_keymap.yaml");
    std::fs::write(&keymap, KEYMAP).unwrap();
    let state = state_vector(&trace_calls(&golden)[0].actual);

    let port = free_port();
    let openpi: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
    let mut router = router(&fx.policy, port, &[], &logs);
    let mut workers = vec![
        worker("vision", "vision-o", &fx.policy, port, &logs),
        worker("llm", "llm-o", &fx.policy, port, &logs),
        worker("flow", "flow-o", &fx.policy, port, &logs),
    ];
    let mut gateway = gateway_proc(&fx, port, openpi, &keymap, &logs);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let session = client(port).await;
        wait_for_workers(
            &session,
            &["vision-o", "llm-o", "flow-o"],
            Duration::from_secs(120),
        )
        .await;
    });
    let raw = wait_until_serving(openpi, &state, &mut gateway);

    let stop = Arc::new(AtomicBool::new(false));
    let spammer = {
        let (stop, state) = (Arc::clone(&stop), state.clone());
        std::thread::spawn(move || spam_malformed(raw, state, stop))
    };
    let spec = json!({
        "host": "127.0.0.1",
        "port": openpi.port(),
        "steps": STEPS,
        "seed": 5,
        "images_hwc": [["observation/scene_right", [HEIGHT, WIDTH]],
                       ["observation/scene_left", [HEIGHT, WIDTH]]],
        "images_chw": [[["wrist", "left"], [HEIGHT, WIDTH]], [["wrist", "right"], [HEIGHT, WIDTH]]],
        "state": {"observation/state": state},
        "jitter": 0.002,
        "prompt_key": "prompt",
        "prompt": "put the red bell pepper in the bin",
        "check_error": true,
    });
    let lines = venv::run_stream(&python, &logs, &spec, Duration::from_secs(300));
    stop.store(true, Ordering::Relaxed);
    let named = spammer.join().expect("raw client");
    assert!(named >= 7, "the raw client got {named} named errors");

    let meta = &lines[0]["metadata"];
    assert_eq!(meta["model"], MODEL_ID, "{meta}");
    assert_eq!(meta["action_horizon"], json!(1 + FUTURE), "{meta}");
    assert_eq!(meta["action_dim"], json!(ACTION_DIM), "{meta}");
    let steps: Vec<_> = lines.iter().filter(|l| l.get("step").is_some()).collect();
    assert_eq!(steps.len(), STEPS);
    let mut differ = false;
    for (i, s) in steps.iter().enumerate() {
        assert_eq!(s["type"], "ndarray", "step {i}");
        assert_eq!(s["dtype"], "float64", "step {i}");
        assert_eq!(s["shape"], json!([1 + FUTURE, ACTION_DIM]), "step {i}");
        assert_eq!(s["finite"], true, "step {i}: {}", s["actions"]);
        assert!(s["keys"].as_array().unwrap().contains(&json!("actions")));
        differ |= i > 0 && s["actions"] != steps[i - 1]["actions"];
    }
    // Each infer is a replan on a new observation, so chunks are not all the same.
    assert!(differ, "every chunk was identical");
    let error = lines
        .iter()
        .find_map(|l| l.get("error"))
        .expect("error line");
    let error = error
        .as_str()
        .expect("the bad observation raised RuntimeError");
    assert!(
        error.starts_with("Error in inference server:\ninvalid_request: "),
        "{error}"
    );
    let after = lines
        .iter()
        .find_map(|l| l.get("after_error"))
        .expect("after_error line");
    assert_eq!(after["shape"], json!([1 + FUTURE, ACTION_DIM]));
    assert_eq!(after["finite"], true);
    assert_eq!(lines.last().unwrap()["done"], true);
    let mean = |key: &str| {
        let v: Vec<f64> = steps.iter().filter_map(|s| s[key].as_f64()).collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    eprintln!(
        "openpi client: {STEPS} chunks of [{}, {ACTION_DIM}], {:.1} ms mean round trip ({:.1} ms \
         in the backend); the raw client got {named} named errors meanwhile",
        1 + FUTURE,
        mean("ms"),
        mean("server_infer_ms")
    );

    assert!(router.alive(), "router died:\n{}", router.log_text());
    assert!(gateway.alive(), "gateway died:\n{}", gateway.log_text());
    for w in &mut workers {
        assert!(w.alive(), "{} died:\n{}", w.name, w.log_text());
    }
    drop((router, workers, gateway));
    std::fs::remove_dir_all(&logs).ok();
}
