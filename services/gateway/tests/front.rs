//! The gateway's policy loading and window checks without a mesh: a published folder assembled
//! from the golden sets (the root tests' fixture builder), a front on a Zenoh session with no
//! peers. Everything here fails before a request would leave the process, except the last test,
//! which shows that no router is an `unavailable`, promptly.

#[path = "../../../tests/policy_fixture/mod.rs"]
mod policy_fixture;
#[path = "../../../tests/common/scratch.rs"]
mod scratch;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use policy_fixture::{build, trace_calls, write_processor, PolicyFixture, TraceCall};
use scratch::scratch;
use vla_gateway::{load_policy, ActWindow, FrontConfig, GatewayError, PolicyFront, WindowImage};
use vla_mesh_protocol::ErrorCode;
use vla_policy::{PolicyLayout, PolicyOptions};
use vla_robot::CameraImage;

fn golden() -> Option<PathBuf> {
    let dir = match std::env::var_os("VLA_GOLDEN_DIR") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden"),
    };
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

fn options() -> PolicyOptions {
    PolicyOptions::lbm_launch_defaults()
}

#[test]
fn a_complete_folder_loads_and_its_layout_matches_the_model() {
    let Some(golden) = golden() else { return };
    let root = scratch("loads");
    let fx = build(&golden, &root);
    let loaded = load_policy(&fx.policy, &fx.processor, options()).unwrap();
    assert_eq!(
        loaded.folder.checkpoint(),
        Some(fx.policy.join("checkpoints/ema_1.pt").as_path()),
        "ema.enabled picks the EMA checkpoint"
    );
    let layout = loaded.spec.layout();
    assert_eq!(layout.image_slots().len(), loaded.model.images_per_sample);
    assert_eq!((layout.action_dim(), layout.proprio_dim()), (20, 18));
}

#[test]
fn missing_or_disagreeing_files_are_named() {
    let Some(golden) = golden() else { return };
    let root = scratch("disagree");
    let fx = build(&golden, &root.join("a"));
    std::fs::remove_file(fx.policy.join("config_normalizer.yaml")).unwrap();
    let err = load_policy(&fx.policy, &fx.processor, options()).unwrap_err();
    assert!(matches!(err, GatewayError::Folder(_)), "{err}");
    assert!(err.to_string().contains("config_normalizer.yaml"), "{err}");

    let fx = build(&golden, &root.join("b"));
    write_processor(&golden.join("policy_io"), &fx.processor, 16);
    let err = load_policy(&fx.policy, &fx.processor, options()).unwrap_err();
    assert!(
        matches!(err, GatewayError::Mismatch { ref policy, ref model, .. } if policy == "16" && model == "4"),
        "{err}"
    );

    let fx = build(&golden, &root.join("c"));
    let text = std::fs::read_to_string(fx.processor.join("tokenizer.json"))
        .unwrap()
        .replace("\"id\":256", "\"id\":255")
        .replace("\"<image>\":256", "\"<image>\":255");
    std::fs::write(fx.processor.join("tokenizer.json"), text).unwrap();
    let err = load_policy(&fx.policy, &fx.processor, options()).unwrap_err();
    assert!(err.to_string().contains("`<image>` token id"), "{err}");

    let fx = build(&golden, &root.join("d"));
    std::fs::remove_file(fx.processor.join("preprocessor_config.json")).unwrap();
    let err = load_policy(&fx.policy, &fx.processor, options()).unwrap_err();
    assert!(
        err.to_string().contains("preprocessor_config.json"),
        "{err}"
    );
}

async fn offline_session() -> zenoh::Session {
    let mut config = zenoh::Config::default();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    config.insert_json5("listen/endpoints", "[]").unwrap();
    zenoh::open(config).await.unwrap()
}

fn window(layout: &PolicyLayout, prev: &TraceCall, now: &TraceCall) -> ActWindow {
    let images = layout
        .image_slots()
        .iter()
        .map(|slot| {
            let call = if slot.index == 0 { now } else { prev };
            let img = &call
                .images
                .iter()
                .find(|(c, _)| *c == slot.camera)
                .unwrap()
                .1;
            WindowImage {
                camera: slot.camera.clone(),
                frame: slot.index,
                image: CameraImage::Rgb(img.clone()),
                reset_frame: false,
            }
        })
        .collect();
    let current = layout
        .action_parts(&layout.read_action(&now.actual).unwrap())
        .unwrap();
    ActWindow {
        robot_id: "r".into(),
        instruction: now.instruction.clone(),
        images,
        states: vec![prev.actual.clone(), prev.actual.clone(), now.actual.clone()],
        past_actions: vec![current; layout.past()],
        past_mask: None,
        noise_seed: Some(1),
        timeout: Some(Duration::from_millis(300)),
    }
}

fn front(fx: &PolicyFixture, session: zenoh::Session) -> PolicyFront {
    let spec = load_policy(&fx.policy, &fx.processor, options())
        .unwrap()
        .spec;
    let mut config = FrontConfig::new("tiny-policy");
    config.router_margin = Duration::from_millis(300);
    PolicyFront::new(session, spec, config)
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_windows_are_invalid_requests_naming_the_field() {
    let Some(golden) = golden() else { return };
    let root = scratch("windows");
    let fx = build(&golden, &root);
    let front = front(&fx, offline_session().await);
    let calls = trace_calls(&golden);
    let layout = front.layout().clone();
    let good = window(&layout, &calls[0], &calls[1]);

    let mut cases: Vec<(&str, ActWindow)> = Vec::new();
    let mut w = good.clone();
    w.states.pop();
    cases.push(("states", w));
    let mut w = good.clone();
    w.past_actions.push(w.past_actions[0].clone());
    cases.push(("past_actions", w));
    let mut w = good.clone();
    w.past_mask = Some(vec![true]);
    cases.push(("past_mask", w));
    let mut w = good.clone();
    w.images[1].frame = -7;
    cases.push(("scene_left_0_t-7", w));
    let mut w = good.clone();
    let dup = w.images[0].clone();
    w.images[3] = dup;
    cases.push(("sent twice", w));
    let mut w = good.clone();
    w.images.pop();
    cases.push(("missing", w));
    let mut w = good.clone();
    w.states[2].poses.remove("left::panda");
    cases.push(("left::panda", w));
    let mut w = good.clone();
    w.past_actions[1].grippers.clear();
    cases.push(("past_actions[1]", w));
    let mut w = good.clone();
    w.images[4].image = CameraImage::Png(b"\x89PNG\r\n\x1a\n-not-really".to_vec());
    cases.push(("scene_right_0_t0", w));
    for (needle, w) in cases {
        let err = front.act(w).await.unwrap_err();
        assert_eq!(err.code(), ErrorCode::InvalidRequest, "{needle}: {err}");
        assert!(err.to_string().contains(needle), "`{err}` lacks `{needle}`");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn without_a_router_a_valid_window_is_unavailable_promptly() {
    let Some(golden) = golden() else { return };
    let root = scratch("no-router");
    let fx = build(&golden, &root);
    let front = front(&fx, offline_session().await);
    let calls = trace_calls(&golden);
    let w = window(&front.layout().clone(), &calls[0], &calls[1]);
    let started = Instant::now();
    let err = front.act(w).await.unwrap_err();
    assert!(
        matches!(err, GatewayError::RouterUnreachable { .. }),
        "{err}"
    );
    assert_eq!(err.code(), ErrorCode::Unavailable);
    assert!(
        started.elapsed() < Duration::from_secs(30),
        "{:?}",
        started.elapsed()
    );
}
