//! Foundry-VLA and VAT served side by side by one router, as separate OS processes on loopback:
//! the router (serving both model folders), Foundry-VLA's vision, llm and flow workers, and one
//! vat worker, all `vla-mesh` binaries; both model folders written by `vla-mesh init-model`.
//!
//! What must hold: robots interleaving requests for both models get, every time, exactly what
//! the in-process models give (`FoundryVla::generate`, and `VatModel::forward` followed by the
//! vat stage's un-normalisation) for the same inputs, whether the VAT task travels as an id or
//! as an instruction and the images as f32 or bf16; batches form for the vat stage too; and bad
//! VAT input (wrong camera count, wrong image size, task id out of range, unknown instruction, a
//! task named twice inconsistently, no task, another family's tensors) is answered
//! `invalid_request` naming the problem, while the good robots of both models keep succeeding
//! and every process stays up.

mod common;

use std::sync::Arc;
use std::time::Duration;

use common::*;
use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::{InferOutcome, WireTensor};
use vla_runtime::models::foundry_vla::FoundryVla;
use vla_runtime::models::vat::VatModel;

const FLOW_STEPS: usize = 8;
const FOUNDRY: &str = "tiny";
const VAT: &str = "vat_tiny";

struct Mesh {
    port: u16,
    router: Proc,
    workers: Vec<Proc>,
    foundry: Arc<FoundryVla>,
    vat: Arc<VatModel>,
    logs: Scratch,
}

impl Mesh {
    fn start(name: &str, router_flags: &[&str]) -> Mesh {
        let logs = scratch(name);
        let foundry_dir = tiny_model(&logs);
        let vat_dir = vat_tiny_model(&logs);
        let port = free_port();
        let router = router_models(&[&foundry_dir, &vat_dir], port, router_flags, &logs);
        let workers = vec![
            worker("vision", "vision-a", &foundry_dir, port, &logs),
            worker("llm", "llm-a", &foundry_dir, port, &logs),
            worker("flow", "flow-a", &foundry_dir, port, &logs),
            worker("vat", "vat-a", &vat_dir, port, &logs),
        ];
        let foundry = Arc::new(FoundryVla::load(&foundry_dir).unwrap());
        let vat = Arc::new(VatModel::load(&vat_dir).unwrap());
        Mesh {
            port,
            router,
            workers,
            foundry,
            vat,
            logs,
        }
    }

    async fn ready(&self, session: &zenoh::Session) {
        wait_for_workers(
            session,
            &["vision-a", "llm-a", "flow-a", "vat-a"],
            Duration::from_secs(60),
        )
        .await;
        // The router discovers the same tokens; a good reply for each model proves it serves both.
        let foundry = probe(&self.foundry.config, FOUNDRY, 999, 0, 5000);
        let vat = vat_probe(self.vat.config(), VAT, 999, 0, 5000);
        for (what, request, tensors) in [
            ("foundry", &foundry.request, &foundry.tensors),
            ("vat", &vat.request, &vat.tensors),
        ] {
            for attempt in 0..100 {
                let (result, _) = send_request(session, request, tensors).await;
                if outcome_text(&result).0 == "ok" {
                    break;
                }
                assert!(
                    attempt < 99,
                    "router never served {what}: {:?}\n{}",
                    outcome_text(&result),
                    self.router.log_text()
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }

    fn all_alive(&mut self) -> bool {
        self.router.alive() && self.workers.iter_mut().all(Proc::alive)
    }
}

impl Drop for Mesh {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            std::fs::remove_dir_all(&self.logs).ok();
        }
    }
}

/// The batch size the reply's only stage reports (0 for an error reply).
fn vat_batch(result: &Result<(vla_mesh_protocol::InferReply, Vec<WireTensor>), String>) -> u32 {
    match result {
        Ok((reply, _)) => match &reply.result {
            InferOutcome::Ok { timings } => {
                assert_eq!(timings.stages.len(), 1, "VAT runs one stage: {timings:?}");
                assert_eq!(timings.stages[0].stage, "vat");
                timings.stages[0].batch_size
            }
            InferOutcome::Err(_) => 0,
        },
        Err(_) => 0,
    }
}

/// Robot `robot`'s loop: `ticks` requests alternating between the two models, each checked
/// against the in-process model. Returns the largest vat batch it was part of.
async fn robot_loop(
    session: zenoh::Session,
    foundry: Arc<FoundryVla>,
    vat: Arc<VatModel>,
    robot: u64,
    ticks: u64,
) -> u32 {
    let mut largest = 0;
    for tick in 0..ticks {
        if (robot + tick) % 2 == 0 {
            let p = probe(&foundry.config, FOUNDRY, robot, tick, 20_000);
            let (result, _) = send(&session, &p).await;
            let reply = result.unwrap_or_else(|e| panic!("robot {robot} tick {tick}: {e}"));
            assert_eq!(reply.0.request_id, p.request.request_id);
            let got = actions_or_code(&reply)
                .unwrap_or_else(|code| panic!("foundry robot {robot} tick {tick}: {code}"));
            let d = max_diff(&got, &reference(&foundry, &p, FLOW_STEPS));
            assert!(
                d <= 1e-6,
                "foundry robot {robot} tick {tick}: mesh differs from in-process by {d}"
            );
        } else {
            let p = vat_probe(vat.config(), VAT, robot, tick, 20_000);
            let (result, _) = send_request(&session, &p.request, &p.tensors).await;
            largest = largest.max(vat_batch(&result));
            let reply = result.unwrap_or_else(|e| panic!("vat robot {robot} tick {tick}: {e}"));
            assert_eq!(reply.0.request_id, p.request.request_id);
            let tensor = reply.1.iter().find(|t| t.name == names::ACTIONS);
            let cfg = vat.config();
            assert_eq!(
                tensor.map(|t| t.shape.clone()),
                Some(vec![cfg.chunk, cfg.head_out]),
                "{:?}",
                reply.0
            );
            let got = actions_or_code(&reply)
                .unwrap_or_else(|code| panic!("vat robot {robot} tick {tick}: {code}"));
            let d = max_diff(&got, &vat_reference(&vat, &p));
            assert!(
                d <= 1e-6,
                "vat robot {robot} tick {tick}: mesh differs from in-process by {d}"
            );
        }
    }
    largest
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn robots_interleaving_both_models_get_exactly_the_in_process_actions() {
    let mut mesh = Mesh::start(
        "vat-equal",
        &["--max-batch", "8", "--max-queue-delay-ms", "20"],
    );
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..10u64 {
        let (session, foundry, vat) = (
            session.clone(),
            Arc::clone(&mesh.foundry),
            Arc::clone(&mesh.vat),
        );
        tasks.spawn(robot_loop(session, foundry, vat, robot, 6));
    }
    let mut largest = 0;
    while let Some(done) = tasks.join_next().await {
        largest = largest.max(done.expect("robot task"));
    }
    assert!(
        largest > 1,
        "the vat stage never batched more than one request"
    );
    assert!(mesh.all_alive(), "a process exited");
}

/// The code and message of the reply to `request` + `tensors`.
async fn outcome(
    session: &zenoh::Session,
    request: &vla_mesh_protocol::InferRequest,
    tensors: &[WireTensor],
) -> (String, String) {
    outcome_text(&send_request(session, request, tensors).await.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_vat_input_gets_invalid_request_and_disturbs_nobody() {
    let mut mesh = Mesh::start("vat-bad", &[]);
    let session = client(mesh.port).await;
    mesh.ready(&session).await;

    // Good robots of both models keep going while the bad requests arrive.
    let mut good = tokio::task::JoinSet::new();
    for robot in 0..4u64 {
        let (session, foundry, vat) = (
            session.clone(),
            Arc::clone(&mesh.foundry),
            Arc::clone(&mesh.vat),
        );
        good.spawn(robot_loop(session, foundry, vat, robot, 8));
    }

    let cfg = mesh.vat.config().clone();
    let base = vat_probe(&cfg, VAT, 60, 0, 5000);
    let side = cfg.img_size;
    let mut cases: Vec<(&str, vla_mesh_protocol::InferRequest, Vec<WireTensor>, &str)> = Vec::new();

    let one_camera = WireTensor::from_f32(
        names::IMAGES,
        vec![1, 3, side, side],
        &vec![0.1; 3 * side * side],
    )
    .unwrap();
    cases.push((
        "one camera",
        base.request.clone(),
        vec![one_camera],
        "[2, 3, 224, 224]",
    ));
    let three = WireTensor::from_f32(
        names::IMAGES,
        vec![3, 3, side, side],
        &vec![0.1; 9 * side * side],
    )
    .unwrap();
    cases.push((
        "three cameras",
        base.request.clone(),
        vec![three],
        "[3, 3, 224, 224]",
    ));
    let small = WireTensor::from_f32(
        names::IMAGES,
        vec![2, 3, 112, 112],
        &vec![0.1; 6 * 112 * 112],
    )
    .unwrap();
    cases.push((
        "112 px",
        base.request.clone(),
        vec![small],
        "[2, 3, 112, 112]",
    ));

    let mut r = base.request.clone();
    r.task_id = Some(cfg.num_tasks as u32);
    cases.push(("task id out of range", r, base.tensors.clone(), "0..30"));
    let mut r = base.request.clone();
    r.task_id = None;
    r.instruction = Some("pick up the alphabet soup and place it in the basket".into());
    cases.push((
        "another suite's instruction",
        r,
        base.tensors.clone(),
        "suite `libero_spatial`",
    ));
    let mut r = base.request.clone();
    r.task_id = Some(1);
    r.instruction =
        Some("pick up the black bowl next to the ramekin and place it on the plate".into());
    cases.push((
        "id and instruction disagree",
        r,
        base.tensors.clone(),
        "(task 0)",
    ));
    let mut r = base.request.clone();
    r.task_id = None;
    cases.push(("no task", r, base.tensors.clone(), "neither"));

    let mut nan = base.pixels.clone();
    nan[5] = f32::NAN;
    let nan = WireTensor::from_f32(names::IMAGES, base.tensors[0].shape.clone(), &nan).unwrap();
    cases.push(("NaN pixel", base.request.clone(), vec![nan], "flat index 5"));
    // Another family's request on the VAT key, and a VAT request on the Foundry-VLA key.
    let foundry = probe(&mesh.foundry.config, FOUNDRY, 61, 0, 5000);
    let mut r = foundry.request.clone();
    r.model = VAT.into();
    cases.push((
        "a Foundry-VLA request for VAT",
        r,
        foundry.tensors.clone(),
        "only images",
    ));
    let mut r = base.request.clone();
    r.model = FOUNDRY.into();
    cases.push((
        "a VAT request for Foundry-VLA",
        r,
        vec![foundry.tensors[0].clone()],
        "input_ids",
    ));

    for (what, request, tensors, needle) in &cases {
        let (code, message) = outcome(&session, request, tensors).await;
        assert_eq!(code, "invalid_request", "{what}: {message}");
        assert!(
            message.contains(needle),
            "{what}: {message:?} lacks {needle:?}"
        );
    }

    while let Some(done) = good.join_next().await {
        done.expect("a good robot was disturbed");
    }
    // The same good VAT request still succeeds afterwards.
    let (code, message) = outcome(&session, &base.request, &base.tensors).await;
    assert_eq!(code, "ok", "{message}");
    assert!(mesh.all_alive(), "a process exited");
}
