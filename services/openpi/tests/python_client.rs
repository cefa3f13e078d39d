//! The real openpi client (PyPI openpi-client 0.1.2, in a virtual environment) against this
//! crate's server and the probe backend, while a raw WebSocket client sends malformed frames on
//! another connection. Proves the wire format both ways (msgpack-numpy in, numpy arrays out),
//! metadata on connect, error surfacing as the client's `RuntimeError`, and isolation.
//!
//! Needs python3 with venv and PyPI; without them it prints a notice and passes, except under
//! `CI=true`, where it fails.

#[path = "support/probe.rs"]
mod probe;
#[path = "support/raw_ws.rs"]
mod raw_ws;
#[path = "support/venv.rs"]
mod venv;

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use probe::{Server, ACTION_DIM, HORIZON};
use raw_ws::{msgpack, RawWs, Reply};
use serde_json::json;
use vla_openpi::{encode, ServerConfig, Value};

const STEPS: usize = 20;
const WIDTH: usize = 10;

/// Sends malformed frames until told to stop; returns how many error replies it got.
fn spam_malformed(addr: std::net::SocketAddr, stop: Arc<AtomicBool>) -> usize {
    let mut ws = RawWs::connect(addr).expect("raw connect");
    assert!(
        matches!(ws.recv().unwrap(), Reply::Binary(_)),
        "metadata first"
    );
    // Each frame with a phrase its error must contain.
    let frames: Vec<(u8, Vec<u8>, &str)> = vec![
        (
            raw_ws::BINARY,
            b"\xde\xff\xffnot msgpack".to_vec(),
            "truncated",
        ),
        (
            raw_ws::TEXT,
            b"{\"observation/image\": []}".to_vec(),
            "text frames",
        ),
        (
            raw_ws::BINARY,
            encode(&Value::map([("observation/image", Value::from("a.png"))])).unwrap(),
            "expected a uint8 image",
        ),
        (raw_ws::BINARY, Vec::new(), "truncated"),
        // A float image, hand-packed as msgpack_numpy would: decodes, then fails the mapping.
        (
            raw_ws::BINARY,
            msgpack::dict(&[(
                "observation/image",
                msgpack::ndarray("<f4", &[1, 1, 3], &[0; 12]),
            )]),
            "dtype <f4",
        ),
    ];
    let mut errors = 0;
    while !stop.load(Ordering::Relaxed) || errors < frames.len() {
        let (op, payload, needle) = &frames[errors % frames.len()];
        ws.send(*op, payload).unwrap();
        match ws.recv().unwrap() {
            Reply::Text(t) => {
                assert!(t.starts_with("invalid_request: "), "{t}");
                assert!(t.contains(needle), "{needle}: {t}");
            }
            other => panic!("malformed frame answered with {other:?}"),
        }
        errors += 1;
        std::thread::sleep(Duration::from_millis(5));
    }
    errors
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openpi_client_streams_observations_while_a_raw_client_sends_garbage() {
    let tmp = Path::new(env!("CARGO_TARGET_TMPDIR"));
    let python = match tokio::task::spawn_blocking(move || venv::openpi_python(tmp))
        .await
        .unwrap()
    {
        Some(p) => p,
        None => return,
    };
    let server = Server::start(ServerConfig::default()).await;
    let addr = server.addr;
    let stop = Arc::new(AtomicBool::new(false));
    let spammer = {
        let stop = stop.clone();
        std::thread::spawn(move || spam_malformed(addr, stop))
    };
    let spec = json!({
        "host": "127.0.0.1",
        "port": addr.port(),
        "steps": STEPS,
        "seed": 3,
        "images_hwc": {"observation/image": [8, WIDTH]},
        "state": {"observation/state": [0.5, -0.25, 3.0]},
        "jitter": 0.1,
        "prompt_key": "prompt",
        "prompt": "pick up the cube",
        "check_error": true,
    });
    let dir = tmp.join(format!("openpi-python-client-{}", std::process::id()));
    let script_dir = dir.clone();
    let lines = tokio::task::spawn_blocking(move || {
        venv::run_stream(&python, &script_dir, &spec, Duration::from_secs(120))
    })
    .await
    .unwrap();
    stop.store(true, Ordering::Relaxed);
    let errors = spammer.join().expect("raw client");
    assert!(errors >= 5, "the raw client got {errors} error replies");

    assert_eq!(
        lines[0]["metadata"],
        json!({"policy": "probe", "action_horizon": HORIZON})
    );
    let steps: Vec<_> = lines.iter().filter(|l| l.get("step").is_some()).collect();
    assert_eq!(steps.len(), STEPS);
    for (i, s) in steps.iter().enumerate() {
        assert_eq!(s["type"], "ndarray");
        assert_eq!(s["shape"], json!([HORIZON, ACTION_DIM]));
        assert_eq!(s["dtype"], "float64");
        assert_eq!(s["finite"], true);
        assert_eq!(s["keys"], json!(["actions", "server_timing"]));
        let state: Vec<f64> =
            serde_json::from_value(s["state"]["observation/state"].clone()).unwrap();
        let rows: Vec<Vec<f64>> = serde_json::from_value(s["actions"].clone()).unwrap();
        for (t, row) in rows.iter().enumerate() {
            // The session counts this connection's calls; the sum is of the float32 state.
            assert_eq!(row[0], (i + 1) as f64, "step {i} row {t}");
            assert!(
                (row[1] - (state[0] + state[1])).abs() < 1e-6,
                "step {i}: {row:?}"
            );
            assert_eq!(row[2], (WIDTH + t) as f64);
        }
    }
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
    assert!(error.contains("not_a_mapped_key"), "{error}");
    let after = lines
        .iter()
        .find_map(|l| l.get("after_error"))
        .expect("after_error line");
    assert_eq!(after["shape"], json!([HORIZON, ACTION_DIM]));
    // The bad observation never reached the backend, and the session carried on.
    assert_eq!(after["actions"][0][0], json!((STEPS + 1) as f64));
    assert_eq!(lines.last().unwrap()["done"], true);
    server.shutdown().await;
    let _ = std::fs::remove_dir_all(&dir);
}
