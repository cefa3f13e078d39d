//! The router over real Zenoh sessions on 127.0.0.1, with fake stage workers (tests/common).
//!
//! Every await is bounded; tests wait on liveliness and batch-arrival events, never on fixed
//! sleeps (the only sleeps are the fake workers' configured compute delays).

mod common;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use vla_mesh_protocol::{
    encode, keys, ErrorCode, InferOutcome, InferReply, InferRequest, Limits, Stage, WireTensor,
};
use vla_router::client;
use zenoh::query::ConsolidationMode;

type Answer = (InferReply, Vec<WireTensor>);

async fn ask(mesh: &Mesh, request: &InferRequest, tensors: &[WireTensor]) -> Answer {
    within(
        "the router's reply",
        15,
        client::infer(
            &mesh.robot,
            FLEET,
            request,
            tensors,
            Duration::from_secs(10),
        ),
    )
    .await
    .expect("a decodable reply")
}

/// Sends many requests at once and returns the answers in request order.
async fn ask_all(mesh: &Mesh, requests: Vec<(InferRequest, Vec<WireTensor>)>) -> Vec<Answer> {
    let mut tasks = Vec::new();
    for (request, tensors) in requests {
        let robot = mesh.robot.clone();
        tasks.push(tokio::spawn(async move {
            client::infer(&robot, FLEET, &request, &tensors, Duration::from_secs(10)).await
        }));
    }
    let mut out = Vec::new();
    for task in tasks {
        let answer = within("a concurrent reply", 15, task).await.expect("task");
        out.push(answer.expect("a decodable reply"));
    }
    out
}

fn code(answer: &Answer) -> Option<ErrorCode> {
    match &answer.0.result {
        InferOutcome::Ok { .. } => None,
        InferOutcome::Err(body) => Some(body.code),
    }
}

fn message(answer: &Answer) -> String {
    match &answer.0.result {
        InferOutcome::Ok { .. } => String::new(),
        InferOutcome::Err(body) => body.message.clone(),
    }
}

/// Checks a successful answer carries actions all equal to `3·fill + 1` (see tests/common).
fn assert_actions(answer: &Answer, rules: &vla_router::model::FoundryVlaRules, fill: f32) {
    let InferOutcome::Ok { timings } = &answer.0.result else {
        panic!("expected actions, got {:?}", answer.0.result)
    };
    let stages: Vec<&str> = timings.stages.iter().map(|s| s.stage.as_str()).collect();
    assert_eq!(stages, ["vision", "llm", "flow"]);
    assert!(timings
        .stages
        .iter()
        .all(|s| s.batch_size >= 1 && s.compute_ms == 1.5));
    assert!(timings.total_ms > 0.0);
    let actions = answer
        .1
        .iter()
        .find(|t| t.name == "actions")
        .expect("actions tensor");
    assert_eq!(actions.shape, [rules.horizon, rules.action_dim]);
    let expected = 3.0 * fill + 1.0;
    let values = actions.to_f32().unwrap();
    assert!(
        values.iter().all(|&v| (v - expected).abs() < 1e-5),
        "request {} got actions of another request (expected {expected}, got {})",
        answer.0.request_id,
        values[0]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_robots_share_batches_and_each_gets_its_own_actions() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| c.max_queue_delay = Duration::from_millis(40)).await;
    let [vision, llm, flow] = mesh.pipeline().await;
    let requests: Vec<_> = (1..=6)
        .map(|i| request(&mesh.rules, i, i as f32 * 0.1, 5000))
        .collect();
    let answers = ask_all(&mesh, requests).await;
    for (i, answer) in answers.iter().enumerate() {
        assert_eq!(answer.0.request_id, i as u64 + 1);
        assert_actions(answer, &mesh.rules, (i + 1) as f32 * 0.1);
    }
    for worker in [&vision, &llm, &flow] {
        let sizes = worker.batch_sizes();
        assert_eq!(
            sizes.iter().sum::<usize>(),
            6,
            "{}: {sizes:?}",
            worker.worker_id
        );
        assert!(
            sizes.iter().any(|&s| s > 1),
            "{} never saw a batch of more than one: {sizes:?}",
            worker.worker_id
        );
    }
    // Requests without a seed got a fresh one for the flow stage only.
    assert!(flow.items().iter().all(|i| i.noise_seed.is_some()));
    assert!(vision.items().iter().all(|i| i.noise_seed.is_none()));
    let m = mesh.router().metrics();
    assert_eq!(m.replies("ok"), 6);
    assert_eq!(m.stage(Stage::Flow).items, 6);
    for w in [vision, llm, flow] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_robots_noise_seed_reaches_the_flow_worker() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |_| {}).await;
    let [v, l, flow] = mesh.pipeline().await;
    let (mut req, tensors) = request(&mesh.rules, 3, 0.5, 5000);
    req.noise_seed = Some(777);
    assert_actions(&ask(&mesh, &req, &tensors).await, &mesh.rules, 0.5);
    assert_eq!(flow.items()[0].noise_seed, Some(777));
    for w in [v, l, flow] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn least_outstanding_work_spreads_batches_over_two_replicas() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| {
        c.max_batch = 2;
        c.max_queue_delay = Duration::from_millis(30);
    })
    .await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let slow = Behaviour {
        delay: Duration::from_millis(400),
        ..Behaviour::default()
    };
    let a = mesh.worker(Stage::Flow, "fa", slow.clone(), 1).await;
    let b = mesh.worker(Stage::Flow, "fb", slow, 2).await;
    let started = Instant::now();
    let requests: Vec<_> = (1..=4)
        .map(|i| request(&mesh.rules, i, 0.2, 5000))
        .collect();
    let answers = ask_all(&mesh, requests).await;
    for answer in &answers {
        assert_actions(answer, &mesh.rules, 0.2);
    }
    let (on_a, on_b) = (a.items().len(), b.items().len());
    assert_eq!(on_a + on_b, 4);
    assert!(
        on_a > 0 && on_b > 0,
        "all flow work went to one replica: a={on_a}, b={on_b}"
    );
    // Both replicas computed at the same time: well under two sequential 400 ms batches each.
    assert!(
        started.elapsed() < Duration::from_millis(1500),
        "{:?}",
        started.elapsed()
    );
    for w in [v, l, a, b] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_replica_vanishing_mid_batch_fails_over_and_every_request_is_answered_once() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| c.max_queue_delay = Duration::from_millis(30)).await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let flag = Arc::new(AtomicBool::new(false));
    let vanishing = Behaviour {
        vanish: Some(Arc::clone(&flag)),
        ..Behaviour::default()
    };
    let a = mesh.worker(Stage::Flow, "fa", vanishing.clone(), 1).await;
    let b = mesh.worker(Stage::Flow, "fb", vanishing, 2).await;
    let started = Instant::now();
    let key = keys::infer(FLEET, MODEL).unwrap();
    let mut tasks = Vec::new();
    for i in 1..=3u64 {
        let (req, tensors) = request(&mesh.rules, i, i as f32, 8000);
        let frame = encode(&req, &tensors).unwrap();
        let robot = mesh.robot.clone();
        let key = key.clone();
        // Collect every reply until the query closes, to count them.
        tasks.push(tokio::spawn(async move {
            let replies = robot
                .get(&key)
                .payload(frame)
                .consolidation(ConsolidationMode::None)
                .timeout(Duration::from_secs(10))
                .await
                .unwrap();
            let mut all = Vec::new();
            while let Ok(reply) = replies.recv_async().await {
                all.push(reply);
            }
            all
        }));
    }
    for (i, task) in tasks.into_iter().enumerate() {
        let replies = within("replies after failover", 15, task).await.unwrap();
        assert_eq!(
            replies.len(),
            1,
            "request {} got {} replies",
            i + 1,
            replies.len()
        );
        let sample = replies[0].result().expect("an ok reply");
        let answer = vla_mesh_protocol::decode::<InferReply>(
            &sample.payload().to_bytes(),
            &Limits::default(),
        )
        .unwrap();
        assert_actions(&answer, &mesh.rules, (i + 1) as f32);
    }
    // The vanished worker still holds its query: only the liveliness Delete could have failed
    // the batch over, and it did so long before the 8 s deadline.
    assert!(
        started.elapsed() < Duration::from_secs(4),
        "{:?}",
        started.elapsed()
    );
    assert!(
        a.has_vanished() != b.has_vanished(),
        "exactly one flow worker vanished"
    );
    assert_eq!(mesh.router().replica_count(MODEL, Stage::Flow), 1);
    let m = mesh.router().metrics();
    assert!(m.stage(Stage::Flow).retries >= 1, "{m:?}");
    for w in [v, l, a, b] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_slow_worker_yields_deadline_exceeded_at_the_deadline_not_later() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |_| {}).await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let slow = Behaviour {
        delay: Duration::from_secs(3),
        ..Behaviour::default()
    };
    let f = mesh.worker(Stage::Flow, "f0", slow, 1).await;
    let (req, tensors) = request(&mesh.rules, 11, 0.3, 300);
    let started = Instant::now();
    let answer = ask(&mesh, &req, &tensors).await;
    let elapsed = started.elapsed();
    assert_eq!(
        code(&answer),
        Some(ErrorCode::DeadlineExceeded),
        "{}",
        message(&answer)
    );
    assert_eq!(answer.0.request_id, 11);
    assert!(
        elapsed >= Duration::from_millis(290) && elapsed < Duration::from_millis(900),
        "answered after {elapsed:?} for a 300 ms deadline"
    );
    assert_eq!(f.batch_sizes(), [1], "the batch did reach the slow worker");
    let budget = f.received.lock().unwrap()[0].budget_ms;
    assert!(
        budget > 0 && budget <= 300,
        "flow budget_ms {budget} for a 300 ms deadline"
    );
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn requests_whose_deadline_passes_while_queued_are_never_dispatched() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    // Batches wait up to 300 ms for company, far past the first request's 20 ms budget.
    let mesh = Mesh::start(dir, |c| c.max_queue_delay = Duration::from_millis(300)).await;
    let [v, l, f] = mesh.pipeline().await;
    let (req, tensors) = request(&mesh.rules, 1, 0.1, 20);
    let started = Instant::now();
    let answer = ask(&mesh, &req, &tensors).await;
    assert_eq!(code(&answer), Some(ErrorCode::DeadlineExceeded));
    assert!(
        started.elapsed() < Duration::from_millis(250),
        "{:?}",
        started.elapsed()
    );
    let (req, tensors) = request(&mesh.rules, 2, 0.4, 5000);
    assert_actions(&ask(&mesh, &req, &tensors).await, &mesh.rules, 0.4);
    let ids: Vec<u64> = v.items().iter().map(|i| i.request_id).collect();
    assert_eq!(ids, [2], "the expired request reached the vision worker");
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_full_queue_answers_overloaded_at_once() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| {
        c.queue_capacity = 1;
        c.max_batch = 1;
        c.max_queue_delay = Duration::ZERO;
    })
    .await;
    let slow = Behaviour {
        delay: Duration::from_millis(800),
        capacity: Some(1),
        ..Behaviour::default()
    };
    let v = mesh.worker(Stage::Vision, "v0", slow, 1).await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let f = mesh
        .worker(Stage::Flow, "f0", Behaviour::default(), 1)
        .await;
    // The first request occupies the only vision replica...
    let first = {
        let robot = mesh.robot.clone();
        let (req, tensors) = request(&mesh.rules, 1, 0.1, 8000);
        tokio::spawn(async move {
            client::infer(&robot, FLEET, &req, &tensors, Duration::from_secs(10)).await
        })
    };
    v.wait_batches(1).await;
    // ...so of five more, one fits the queue and four are refused straight away.
    let started = Instant::now();
    let mut tasks = Vec::new();
    for i in 2..=6 {
        let robot = mesh.robot.clone();
        let (req, tensors) = request(&mesh.rules, i, 0.1, 8000);
        tasks.push(tokio::spawn(async move {
            let answer =
                client::infer(&robot, FLEET, &req, &tensors, Duration::from_secs(10)).await;
            (answer, Instant::now())
        }));
    }
    let mut overloaded = 0;
    let mut ok = 0;
    for task in tasks {
        let (answer, at) = within("a reply", 15, task).await.unwrap();
        let answer = answer.unwrap();
        match code(&answer) {
            Some(ErrorCode::Overloaded) => {
                overloaded += 1;
                assert!(
                    at - started < Duration::from_millis(400),
                    "overloaded after {:?}",
                    at - started
                );
                assert!(
                    message(&answer).contains("is full (1 requests)"),
                    "{}",
                    message(&answer)
                );
            }
            None => ok += 1,
            other => panic!("unexpected {other:?}: {}", message(&answer)),
        }
    }
    assert_eq!((overloaded, ok), (4, 1));
    let first = within("the first reply", 15, first).await.unwrap().unwrap();
    assert_actions(&first, &mesh.rules, 0.1);
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn unknown_models_and_malformed_frames_get_typed_errors() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| {
        c.limits = Limits {
            max_frame_bytes: 512 * 1024,
            ..Limits::default()
        };
    })
    .await;
    let [v, l, f] = mesh.pipeline().await;
    let key = keys::infer(FLEET, MODEL).unwrap();
    let raw = |payload: Vec<u8>| {
        let robot = mesh.robot.clone();
        let key = key.clone();
        async move {
            within(
                "a reply to a raw frame",
                15,
                client::infer_bytes(&robot, &key, payload, Duration::from_secs(10)),
            )
            .await
            .expect("a decodable reply")
        }
    };
    // Unknown model: answered with the request's id.
    let (mut req, tensors) = request(&mesh.rules, 5, 0.1, 5000);
    req.model = "no-such-model".into();
    let answer = ask(&mesh, &req, &tensors).await;
    assert_eq!(code(&answer), Some(ErrorCode::UnknownModel));
    assert_eq!(answer.0.request_id, 5);
    assert!(message(&answer).contains("tiny"), "{}", message(&answer));

    let (req, tensors) = request(&mesh.rules, 6, 0.1, 5000);
    let good = encode(&req, &tensors).unwrap();
    let mut wrong_version = good.clone();
    wrong_version[4] = 9;
    let wrong_kind = encode(
        &InferReply::err(
            6,
            MODEL,
            vla_mesh_protocol::ErrorBody::new(ErrorCode::Internal, "x"),
        ),
        &[],
    )
    .unwrap();
    let big = WireTensor::from_f32(
        "images",
        vec![8, 3, 112, 112],
        &vec![0.0; 8 * 3 * 112 * 112],
    )
    .unwrap();
    let mut big_tensors = tensors.clone();
    big_tensors[0] = big;
    let oversize = encode(&req, &big_tensors).unwrap();
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (b"not a frame at all".to_vec(), "magic"),
        (Vec::new(), "shorter"),
        (wrong_version, "version 9"),
        (wrong_kind, "wrong message kind"),
        (oversize, "over the limit"),
    ];
    for (payload, needle) in cases {
        let answer = raw(payload).await;
        assert_eq!(
            code(&answer),
            Some(ErrorCode::InvalidRequest),
            "{needle}: {}",
            message(&answer)
        );
        assert_eq!(answer.0.request_id, 0);
        assert!(
            message(&answer).contains(needle),
            "{:?} lacks {needle:?}",
            message(&answer)
        );
    }
    // NaN in an input: invalid, with the tensor named and the request id echoed.
    let (req, mut tensors) = request(&mesh.rules, 7, 0.1, 5000);
    let mut proprio = tensors[2].to_f32().unwrap();
    proprio[4] = f32::NAN;
    tensors[2] = WireTensor::from_f32("proprio", tensors[2].shape.clone(), &proprio).unwrap();
    let answer = ask(&mesh, &req, &tensors).await;
    assert_eq!(code(&answer), Some(ErrorCode::InvalidRequest));
    assert_eq!(answer.0.request_id, 7);
    assert!(
        message(&answer).contains("\"proprio\"") && message(&answer).contains("NaN"),
        "{}",
        message(&answer)
    );
    assert!(v.items().is_empty(), "no bad request reached a worker");
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_requests_do_not_disturb_concurrent_good_ones() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| c.max_queue_delay = Duration::from_millis(20)).await;
    let [v, l, f] = mesh.pipeline().await;
    let mut requests = Vec::new();
    for i in 1..=8u64 {
        let (req, mut tensors) = request(&mesh.rules, i, i as f32 * 0.05, 5000);
        if i % 2 == 0 {
            // Wrong number of images.
            tensors[0] =
                WireTensor::from_f32("images", vec![7, 3, 56, 56], &vec![0.0; 7 * 3 * 56 * 56])
                    .unwrap();
        }
        requests.push((req, tensors));
    }
    let answers = ask_all(&mesh, requests).await;
    for (i, answer) in answers.iter().enumerate() {
        let id = i as u64 + 1;
        assert_eq!(answer.0.request_id, id);
        if id % 2 == 0 {
            assert_eq!(code(answer), Some(ErrorCode::InvalidRequest));
            assert!(
                message(answer).contains("\"images\""),
                "{}",
                message(answer)
            );
        } else {
            assert_actions(answer, &mesh.rules, id as f32 * 0.05);
        }
    }
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_workers_item_error_reaches_only_its_robot() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| c.max_queue_delay = Duration::from_millis(40)).await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let picky = Behaviour {
        item_errors: vec![2],
        ..Behaviour::default()
    };
    let l = mesh.worker(Stage::Llm, "l0", picky, 1).await;
    let f = mesh
        .worker(Stage::Flow, "f0", Behaviour::default(), 1)
        .await;
    let requests: Vec<_> = (1..=3)
        .map(|i| request(&mesh.rules, i, 0.3, 5000))
        .collect();
    let answers = ask_all(&mesh, requests).await;
    assert_actions(&answers[0], &mesh.rules, 0.3);
    assert_actions(&answers[2], &mesh.rules, 0.3);
    assert_eq!(code(&answers[1]), Some(ErrorCode::InvalidRequest));
    assert!(
        message(&answers[1]).contains("synthetic item error")
            && message(&answers[1]).contains("l0")
    );
    assert!(f.items().iter().all(|i| i.request_id != 2));
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_failing_replica_is_retried_on_another_then_reported_with_its_code() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |_| {}).await;
    let failing = Behaviour {
        fail: true,
        ..Behaviour::default()
    };
    let v = mesh
        .worker(Stage::Vision, "v-bad", failing.clone(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let f = mesh
        .worker(Stage::Flow, "f0", Behaviour::default(), 1)
        .await;
    // With one failing vision replica the request fails with the worker's message...
    let (req, tensors) = request(&mesh.rules, 1, 0.2, 5000);
    let answer = ask(&mesh, &req, &tensors).await;
    assert_eq!(code(&answer), Some(ErrorCode::Internal));
    assert!(
        message(&answer).contains("synthetic whole-batch failure"),
        "{}",
        message(&answer)
    );
    // ...and with a healthy second replica, every request succeeds whichever is tried first.
    let good = mesh
        .worker(Stage::Vision, "v-good", Behaviour::default(), 2)
        .await;
    let requests: Vec<_> = (2..=5)
        .map(|i| request(&mesh.rules, i, 0.2, 5000))
        .collect();
    for answer in ask_all(&mesh, requests).await {
        assert_actions(&answer, &mesh.rules, 0.2);
    }
    for w in [v, good, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn batches_a_worker_refuses_as_overloaded_wait_for_it_and_are_served() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |_| {}).await;
    // The only LLM replica's queue is full (another router's batches, say) for three batches.
    let busy = Behaviour {
        overloaded: 3,
        ..Behaviour::default()
    };
    let [v, l, f] = mesh.pipeline_where(Stage::Llm, "l-busy", busy).await;
    let requests: Vec<_> = (1..=4)
        .map(|i| request(&mesh.rules, i, 0.1 * i as f32, 5000))
        .collect();
    for (i, answer) in ask_all(&mesh, requests).await.iter().enumerate() {
        assert_actions(answer, &mesh.rules, 0.1 * (i + 1) as f32);
    }
    let batches = l.batch_sizes();
    assert!(
        batches.len() > 3,
        "the refusals happened and a batch was computed after them: {batches:?}"
    );
    let served: usize = batches[3..].iter().sum();
    assert_eq!(
        served, 4,
        "every request computed once after the refusals: {batches:?}"
    );
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_that_keeps_refusing_is_rested_and_the_request_ends_at_its_deadline() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |_| {}).await;
    let full = Behaviour {
        overloaded: usize::MAX,
        ..Behaviour::default()
    };
    let [v, l, f] = mesh.pipeline_where(Stage::Llm, "l-full", full).await;
    let deadline = Duration::from_millis(1500);
    let (req, tensors) = request(&mesh.rules, 1, 0.2, deadline.as_millis() as u32);
    let start = Instant::now();
    let answer = ask(&mesh, &req, &tensors).await;
    let waited = start.elapsed();
    assert_eq!(
        code(&answer),
        Some(ErrorCode::DeadlineExceeded),
        "{:?}",
        answer.0
    );
    assert!(
        waited >= deadline - Duration::from_millis(100)
            && waited < deadline + Duration::from_secs(1),
        "answered after {waited:?}, deadline {deadline:?}"
    );
    // Rests of 5, 10, 20, ... 320 ms between refusals: about ten tries in 1.5 s, where
    // re-sending at once would make hundreds.
    let tries = l.batch_sizes().len();
    assert!(
        (2..=16).contains(&tries),
        "{tries} tries at the refusing worker"
    );
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stage_without_replicas_means_unavailable_at_once() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |_| {}).await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let (req, tensors) = request(&mesh.rules, 9, 0.2, 5000);
    let started = Instant::now();
    let answer = ask(&mesh, &req, &tensors).await;
    assert_eq!(code(&answer), Some(ErrorCode::Unavailable));
    assert!(message(&answer).contains("flow"), "{}", message(&answer));
    assert!(started.elapsed() < Duration::from_millis(500));
    assert!(v.items().is_empty());
    for w in [v, l] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_last_replica_vanishing_answers_its_requests_unavailable_at_once() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mesh = Mesh::start(dir, |c| {
        c.max_batch = 1;
        c.max_queue_delay = Duration::ZERO;
    })
    .await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let vanishing = Behaviour {
        vanish: Some(Arc::new(AtomicBool::new(false))),
        capacity: Some(1),
        ..Behaviour::default()
    };
    let f = mesh.worker(Stage::Flow, "f0", vanishing, 1).await;
    let started = Instant::now();
    let requests: Vec<_> = (1..=3)
        .map(|i| request(&mesh.rules, i, 0.1, 8000))
        .collect();
    let answers = ask_all(&mesh, requests).await;
    for answer in &answers {
        assert_eq!(
            code(answer),
            Some(ErrorCode::Unavailable),
            "{}",
            message(answer)
        );
        assert!(message(answer).contains("flow"), "{}", message(answer));
    }
    // Nobody waited for the 8 s deadline.
    assert!(
        started.elapsed() < Duration::from_secs(4),
        "{:?}",
        started.elapsed()
    );
    assert!(f.has_vanished());
    assert_eq!(
        f.batch_sizes(),
        [1],
        "only the first batch reached the worker"
    );
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn shutdown_answers_requests_still_in_flight() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    let mut mesh = Mesh::start(dir, |_| {}).await;
    let v = mesh
        .worker(Stage::Vision, "v0", Behaviour::default(), 1)
        .await;
    let l = mesh.worker(Stage::Llm, "l0", Behaviour::default(), 1).await;
    let slow = Behaviour {
        delay: Duration::from_secs(2),
        ..Behaviour::default()
    };
    let f = mesh.worker(Stage::Flow, "f0", slow, 1).await;
    let pending = {
        let robot = mesh.robot.clone();
        let (req, tensors) = request(&mesh.rules, 4, 0.1, 8000);
        tokio::spawn(async move {
            client::infer(&robot, FLEET, &req, &tensors, Duration::from_secs(10)).await
        })
    };
    f.wait_batches(1).await;
    let started = Instant::now();
    let router = mesh.router.take().expect("router");
    within("router shutdown", 10, router.shutdown())
        .await
        .unwrap();
    let answer = within("the in-flight reply", 10, pending)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(code(&answer), Some(ErrorCode::Unavailable));
    assert!(
        message(&answer).contains("shutting down"),
        "{}",
        message(&answer)
    );
    assert!(
        started.elapsed() < Duration::from_secs(1),
        "{:?}",
        started.elapsed()
    );
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_robot_beyond_its_share_is_refused_at_once_and_other_robots_are_served() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    const SHARE: usize = 2;
    const FLOW_DELAY: Duration = Duration::from_secs(2);
    let mesh = Mesh::start(dir, |c| c.max_requests_per_robot = SHARE).await;
    let slow = Behaviour {
        delay: FLOW_DELAY,
        ..Behaviour::default()
    };
    let [v, l, f] = mesh.pipeline_where(Stage::Flow, "f0", slow).await;

    // A runaway robot sends 6 requests at once while a calm one sends 1.
    let as_robot = |id: u64, fill: f32, robot: &str| {
        let (mut request, tensors) = request(&mesh.rules, id, fill, 10_000);
        request.robot_id = robot.to_owned();
        (request, tensors)
    };
    let mut sent = tokio::task::JoinSet::new();
    let mut send = |(request, tensors): (InferRequest, Vec<WireTensor>)| {
        let robot = mesh.robot.clone();
        sent.spawn(async move {
            let started = Instant::now();
            let answer =
                client::infer(&robot, FLEET, &request, &tensors, Duration::from_secs(10)).await;
            (
                request,
                answer.expect("a decodable reply"),
                started.elapsed(),
            )
        });
    };
    for i in 0..6u64 {
        send(as_robot(100 + i, 0.1 * i as f32, "runaway"));
    }
    send(as_robot(200, 0.9, "calm"));
    let (mut served, mut refused) = (Vec::new(), 0);
    while let Some(done) = within("every reply", 20, sent.join_next()).await {
        let (request, answer, elapsed) = done.unwrap();
        match code(&answer) {
            None => {
                let fill = if request.robot_id == "calm" {
                    0.9
                } else {
                    0.1 * (request.request_id - 100) as f32
                };
                assert_actions(&answer, &mesh.rules, fill);
                served.push(request.robot_id);
            }
            Some(ErrorCode::Overloaded) => {
                assert_eq!(request.robot_id, "runaway", "{}", message(&answer));
                assert!(
                    message(&answer).contains("\"runaway\""),
                    "the refusal does not name the robot: {}",
                    message(&answer)
                );
                assert!(
                    elapsed < FLOW_DELAY,
                    "a refusal waited {elapsed:?}, as long as a computed request"
                );
                refused += 1;
            }
            Some(other) => panic!("unexpected {other:?}: {}", message(&answer)),
        }
    }
    served.sort();
    assert_eq!(served, ["calm", "runaway", "runaway"]);
    assert_eq!(refused, 6 - SHARE);

    // Answered requests free the robot's places.
    let (request, tensors) = as_robot(300, 0.5, "runaway");
    let again = ask(&mesh, &request, &tensors).await;
    assert_actions(&again, &mesh.rules, 0.5);
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_deadline_shorter_than_the_pipelines_fastest_recent_answer_is_refused_before_computing() {
    let Some(dir) = golden_model_dir() else {
        return;
    };
    const FLOW_DELAY: Duration = Duration::from_millis(600);
    let mesh = Mesh::start(dir, |_| {}).await;
    let slow = Behaviour {
        delay: FLOW_DELAY,
        ..Behaviour::default()
    };
    let [v, l, f] = mesh.pipeline_where(Stage::Flow, "f0", slow).await;

    // Before any answer the router knows nothing, and a short budget is tried (and missed).
    let (req, tensors) = request(&mesh.rules, 1, 0.1, 300);
    assert_eq!(
        code(&ask(&mesh, &req, &tensors).await),
        Some(ErrorCode::DeadlineExceeded)
    );
    let (req, tensors) = request(&mesh.rules, 2, 0.2, 5000);
    assert_actions(&ask(&mesh, &req, &tensors).await, &mesh.rules, 0.2);
    assert_eq!(v.items().len(), 2);

    // Now the pipeline's fastest answer is known to take the flow stage's 600 ms, so a 300 ms
    // budget cannot be met: refused at once, and no worker sees it.
    let (req, tensors) = request(&mesh.rules, 3, 0.3, 300);
    let started = Instant::now();
    let answer = ask(&mesh, &req, &tensors).await;
    let elapsed = started.elapsed();
    assert_eq!(code(&answer), Some(ErrorCode::DeadlineExceeded));
    assert!(
        message(&answer).contains("refused before computing"),
        "{}",
        message(&answer)
    );
    assert!(
        elapsed < Duration::from_millis(250),
        "refused after {elapsed:?}, not at once"
    );
    let seen: Vec<u64> = v.items().iter().map(|i| i.request_id).collect();
    assert_eq!(seen, [1, 2], "the hopeless request reached a worker");

    // A budget the pipeline can meet is still served.
    let (req, tensors) = request(&mesh.rules, 4, 0.4, 5000);
    assert_actions(&ask(&mesh, &req, &tensors).await, &mesh.rules, 0.4);
    for w in [v, l, f] {
        w.stop().await;
    }
    mesh.stop().await;
}
