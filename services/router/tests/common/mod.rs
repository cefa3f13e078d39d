//! Test harness for the router's network tests: Zenoh sessions on 127.0.0.1 (peer mode,
//! multicast scouting off, explicit endpoints), fake stage workers, and request builders for the
//! golden `tiny_add_causal` model.
//!
//! A fake worker is a queryable on its stage key plus a liveliness token, like a real one, that
//! answers `StageBatchRequest`s with synthetic outputs of the right shapes:
//! vision fills `image_tokens` with the item's first pixel (m), llm fills `conditioning`
//! with 2·tokens[0] + 1, flow fills `actions` with conditioning[0] + proprio[0]. A request whose
//! images and proprio are all `c` therefore gets actions all equal to 3c + 1, so a test can tell
//! whether each robot got its own answer. Behaviours: a delay before answering, a whole-batch
//! error reply, refusing the first batches as `overloaded` (as a worker whose queue is full
//! does), per-item errors for chosen request ids, and vanishing (token and queryable dropped,
//! the query held unanswered) on the first batch.
#![allow(dead_code)]

use std::future::IntoFuture;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::watch;
use vla_mesh_protocol::messages::{pack_item_tensors, split_item_tensors};
use vla_mesh_protocol::{
    decode, encode, keys, BatchItem, ErrorBody, ErrorCode, InferRequest, ItemResult, Limits, Stage,
    StageBatchReply, StageBatchRequest, WireTensor, WorkerToken,
};
use vla_router::model::{FoundryVlaRules, ModelFamily, ModelSpec};
use vla_router::{RouterConfig, RouterHandle, ServedModel};
use zenoh::sample::SampleKind;
use zenoh::Session;

pub const FLEET: &str = "t";
pub const MODEL: &str = "tiny";

/// Bounds every await of the tests.
pub async fn within<F: IntoFuture>(what: &str, secs: u64, fut: F) -> F::Output {
    match tokio::time::timeout(Duration::from_secs(secs), fut).await {
        Ok(out) => out,
        Err(_) => panic!("timed out after {secs} s: {what}"),
    }
}

/// The golden folder, or `None` after a notice (a failure under CI=true).
pub fn golden_model_dir() -> Option<PathBuf> {
    let base = std::env::var_os("VLA_GOLDEN_DIR").map_or_else(
        || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden"),
        PathBuf::from,
    );
    let dir = base.join("tiny_add_causal");
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "golden fixtures missing at {} (set VLA_GOLDEN_DIR)",
        dir.display()
    );
    eprintln!(
        "notice: golden fixtures not found at {}; skipping",
        dir.display()
    );
    None
}

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a free port");
    listener.local_addr().expect("local addr").port()
}

fn base_config() -> zenoh::Config {
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", r#""peer""#).unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    // This crate's sessions carry no shared memory (only the vla-mesh binary turns it on, where
    // it is safe: services/cli/src/shared_memory.rs), but a workspace build compiles zenoh with
    // it, and zenoh's defaults would then use it between these test sessions.
    config
        .insert_json5("transport/shared_memory/enabled", "false")
        .unwrap();
    config
}

/// A session listening on `port`.
pub async fn listening_session(port: u16) -> Session {
    let mut config = base_config();
    config
        .insert_json5("listen/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .unwrap();
    within("open the listening session", 10, zenoh::open(config))
        .await
        .expect("open session")
}

/// A session connecting to `port`, listening nowhere.
pub async fn connecting_session(port: u16) -> Session {
    let mut config = base_config();
    config.insert_json5("listen/endpoints", "[]").unwrap();
    config
        .insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .unwrap();
    within("open a connecting session", 10, zenoh::open(config))
        .await
        .expect("open session")
}

/// The model's geometry, from the golden config.
pub fn rules(dir: &std::path::Path) -> FoundryVlaRules {
    let spec = ModelSpec::from_dir(MODEL, dir).expect("tiny model config");
    match spec.family {
        ModelFamily::FoundryVla(rules) => rules,
        other => panic!("expected a Foundry-VLA folder, got {other:?}"),
    }
}

/// A test mesh: a router (listening) and a robot session connected to it.
pub struct Mesh {
    pub port: u16,
    pub dir: PathBuf,
    pub rules: FoundryVlaRules,
    pub router: Option<RouterHandle>,
    pub robot: Session,
}

impl Mesh {
    /// Starts a router configured by `tune` and a robot that has seen the router's token.
    pub async fn start(dir: PathBuf, tune: impl FnOnce(&mut RouterConfig)) -> Mesh {
        let port = free_port();
        let session = listening_session(port).await;
        let mut config = RouterConfig::new(vec![ServedModel {
            id: MODEL.into(),
            dir: dir.clone(),
        }]);
        config.fleet = FLEET.into();
        config.router_id = "r0".into();
        tune(&mut config);
        let router = within("start the router", 10, vla_router::start(session, config))
            .await
            .expect("router starts");
        let robot = connecting_session(port).await;
        wait_for_token(&robot, &keys::all_routers(FLEET).unwrap()).await;
        Mesh {
            port,
            rules: rules(&dir),
            dir,
            router: Some(router),
            robot,
        }
    }

    pub fn router(&self) -> &RouterHandle {
        self.router.as_ref().expect("router running")
    }

    /// Starts a fake worker and waits until the router knows `expect` replicas of its stage.
    pub async fn worker(
        &self,
        stage: Stage,
        id: &str,
        behaviour: Behaviour,
        expect: usize,
    ) -> FakeWorker {
        let worker = FakeWorker::start(self.port, stage, id, self.rules.clone(), behaviour).await;
        within(
            "the router sees the worker",
            10,
            self.router().wait_for_replicas(MODEL, stage, expect),
        )
        .await;
        worker
    }

    /// One plain worker per stage.
    pub async fn pipeline(&self) -> [FakeWorker; 3] {
        self.pipeline_where(Stage::Vision, "v0", Behaviour::default())
            .await
    }

    /// One worker per stage, in stage order: `stage`'s is `id` and behaves as `behaviour`, the
    /// others are plain.
    pub async fn pipeline_where(
        &self,
        stage: Stage,
        id: &str,
        behaviour: Behaviour,
    ) -> [FakeWorker; 3] {
        let mut workers = Vec::with_capacity(3);
        for (s, plain_id) in [
            (Stage::Vision, "v0"),
            (Stage::Llm, "l0"),
            (Stage::Flow, "f0"),
        ] {
            workers.push(if s == stage {
                self.worker(s, id, behaviour.clone(), 1).await
            } else {
                self.worker(s, plain_id, Behaviour::default(), 1).await
            });
        }
        workers
            .try_into()
            .unwrap_or_else(|_| unreachable!("three stages"))
    }

    pub async fn stop(mut self) {
        if let Some(router) = self.router.take() {
            within("router shutdown", 10, router.shutdown())
                .await
                .expect("clean shutdown");
        }
    }
}

/// Waits until a liveliness token matching `selector` is alive, as seen from `session`.
pub async fn wait_for_token(session: &Session, selector: &str) {
    let subscriber = within(
        "declare a liveliness subscriber",
        10,
        session
            .liveliness()
            .declare_subscriber(selector)
            .history(true),
    )
    .await
    .expect("liveliness subscriber");
    loop {
        let sample = within("a liveliness token", 10, subscriber.recv_async())
            .await
            .expect("liveliness sample");
        if sample.kind() == SampleKind::Put {
            return;
        }
    }
}

/// How a fake worker behaves.
#[derive(Clone, Default)]
pub struct Behaviour {
    /// Sleep this long before answering each batch.
    pub delay: Duration,
    /// Answer every batch with a whole-batch error reply.
    pub fail: bool,
    /// Refuse this many batches first, with the `overloaded` error frame of a worker whose queue
    /// is full (`usize::MAX`: every batch).
    pub overloaded: usize,
    /// Answer these request ids with a per-item `invalid_request`.
    pub item_errors: Vec<u64>,
    /// Vanish on the first batch, if this flag (shared between workers) is still unset; the
    /// worker that vanishes sets it.
    pub vanish: Option<Arc<AtomicBool>>,
    /// Announced capacity (default 8).
    pub capacity: Option<u32>,
}

/// One batch a fake worker received.
#[derive(Debug, Clone)]
pub struct Received {
    pub items: Vec<BatchItem>,
    pub budget_ms: u32,
}

/// A fake stage worker running on its own session.
pub struct FakeWorker {
    pub worker_id: String,
    pub received: Arc<Mutex<Vec<Received>>>,
    arrived: Arc<watch::Sender<usize>>,
    vanished: Arc<watch::Sender<bool>>,
    stop: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl FakeWorker {
    pub async fn start(
        port: u16,
        stage: Stage,
        worker_id: &str,
        rules: FoundryVlaRules,
        behaviour: Behaviour,
    ) -> FakeWorker {
        let session = connecting_session(port).await;
        let token = WorkerToken::new(
            FLEET,
            stage,
            MODEL,
            worker_id,
            behaviour.capacity.unwrap_or(8),
        )
        .unwrap();
        let queryable = within(
            "declare the worker queryable",
            10,
            session.declare_queryable(token.stage_key().unwrap()),
        )
        .await
        .expect("queryable");
        let live = within(
            "declare the worker token",
            10,
            session.liveliness().declare_token(token.key().unwrap()),
        )
        .await
        .expect("token");
        let received = Arc::new(Mutex::new(Vec::new()));
        let arrived = Arc::new(watch::Sender::new(0usize));
        let vanished = Arc::new(watch::Sender::new(false));
        let (stop, mut stopped) = watch::channel(false);
        let state = (
            Arc::clone(&received),
            Arc::clone(&arrived),
            Arc::clone(&vanished),
        );
        let id = worker_id.to_owned();
        let task = tokio::spawn(async move {
            let (received, arrived, vanished) = state;
            let mut live = Some(live);
            let mut queryable = Some(queryable);
            let mut refusals_left = behaviour.overloaded;
            loop {
                let query = {
                    let Some(q) = queryable.as_ref() else { break };
                    tokio::select! {
                        query = q.recv_async() => match query { Ok(query) => query, Err(_) => break },
                        _ = stopped.wait_for(|s| *s) => break,
                    }
                };
                let bytes = query
                    .payload()
                    .map(|p| p.to_bytes().into_owned())
                    .unwrap_or_default();
                let Ok((request, tensors)) =
                    decode::<StageBatchRequest>(&bytes, &Limits::default())
                else {
                    let _ = query.reply_err("cannot decode the batch").await;
                    continue;
                };
                received.lock().unwrap().push(Received {
                    items: request.items.clone(),
                    budget_ms: request.budget_ms,
                });
                arrived.send_modify(|n| *n += 1);
                if let Some(flag) = &behaviour.vanish {
                    if !flag.swap(true, Ordering::SeqCst) {
                        // Drop the token and the queryable but keep the query unanswered, so
                        // only the liveliness Delete can tell the router to fail over.
                        drop(live.take());
                        drop(queryable.take());
                        vanished.send_replace(true);
                        let _ = stopped.wait_for(|s| *s).await;
                        drop(query);
                        break;
                    }
                }
                // A full queue refuses at once, before any compute time.
                if refusals_left > 0 {
                    refusals_left -= 1;
                    let _ = query.reply_err(overloaded_frame(&id)).await;
                    continue;
                }
                if !behaviour.delay.is_zero() {
                    tokio::time::sleep(behaviour.delay).await;
                }
                if behaviour.fail {
                    let _ = query.reply_err("synthetic whole-batch failure").await;
                    continue;
                }
                let frame = answer(stage, &id, &rules, &behaviour, request, tensors);
                let _ = query.reply(query.key_expr().clone(), frame).await;
            }
            drop(session);
        });
        FakeWorker {
            worker_id: worker_id.to_owned(),
            received,
            arrived,
            vanished,
            stop,
            task,
        }
    }

    /// Waits until `n` batches have arrived.
    pub async fn wait_batches(&self, n: usize) {
        let mut rx = self.arrived.subscribe();
        let _ = within(
            "batches arrive at the fake worker",
            10,
            rx.wait_for(|c| *c >= n),
        )
        .await;
    }

    /// Whether this worker vanished.
    pub fn has_vanished(&self) -> bool {
        *self.vanished.borrow()
    }

    /// Sizes of the batches received so far.
    pub fn batch_sizes(&self) -> Vec<usize> {
        self.received
            .lock()
            .unwrap()
            .iter()
            .map(|r| r.items.len())
            .collect()
    }

    /// Every item received so far.
    pub fn items(&self) -> Vec<BatchItem> {
        self.received
            .lock()
            .unwrap()
            .iter()
            .flat_map(|r| r.items.clone())
            .collect()
    }

    pub async fn stop(self) {
        self.stop.send_replace(true);
        let _ = within("fake worker stops", 10, self.task).await;
    }
}

/// What a worker whose queue is full answers: an error frame (batch id 0, nothing computed).
fn overloaded_frame(worker_id: &str) -> Vec<u8> {
    let reply = StageBatchReply {
        batch_id: 0,
        worker_id: worker_id.to_owned(),
        compute_ms: 0.0,
        items: vec![ItemResult {
            request_id: 0,
            error: Some(ErrorBody::new(
                ErrorCode::Overloaded,
                "synthetic full queue",
            )),
        }],
    };
    encode(&reply, &[]).unwrap()
}

fn first(t: Option<&WireTensor>) -> f32 {
    t.and_then(|t| t.to_f32().ok())
        .and_then(|v| v.first().copied())
        .unwrap_or(0.0)
}

fn answer(
    stage: Stage,
    worker_id: &str,
    r: &FoundryVlaRules,
    behaviour: &Behaviour,
    request: StageBatchRequest,
    tensors: Vec<WireTensor>,
) -> Vec<u8> {
    let n = request.items.len();
    let per_item = split_item_tensors(tensors, n).unwrap_or_else(|_| vec![Vec::new(); n]);
    let mut results = Vec::with_capacity(n);
    let mut outputs = Vec::with_capacity(n);
    for (item, inputs) in request.items.iter().zip(per_item) {
        if behaviour.item_errors.contains(&item.request_id) {
            results.push(ItemResult {
                request_id: item.request_id,
                error: Some(ErrorBody::new(
                    ErrorCode::InvalidRequest,
                    "synthetic item error",
                )),
            });
            outputs.push(Vec::new());
            continue;
        }
        let get = |name: &str| inputs.iter().find(|t| t.name == name);
        let out = match stage {
            Stage::Vision => {
                let m = first(get("images"));
                let rows = r.images * r.tokens_per_image;
                WireTensor::from_f32(
                    "image_tokens",
                    vec![rows, r.llm_dim],
                    &vec![m; rows * r.llm_dim],
                )
            }
            Stage::Llm => {
                let c = 2.0 * first(get("image_tokens")) + 1.0;
                WireTensor::from_f32("conditioning", vec![r.cond_dim], &vec![c; r.cond_dim])
            }
            _ => {
                let a = first(get("conditioning")) + first(get("proprio"));
                WireTensor::from_f32(
                    "actions",
                    vec![r.horizon, r.action_dim],
                    &vec![a; r.horizon * r.action_dim],
                )
            }
        };
        results.push(ItemResult {
            request_id: item.request_id,
            error: None,
        });
        outputs.push(vec![out.unwrap()]);
    }
    let reply = StageBatchReply {
        batch_id: request.batch_id,
        worker_id: worker_id.to_owned(),
        compute_ms: 1.5,
        items: results,
    };
    encode(&reply, &pack_item_tensors(outputs)).unwrap()
}

/// A valid request for the tiny model whose images and proprio are all `fill`.
pub fn request(
    r: &FoundryVlaRules,
    request_id: u64,
    fill: f32,
    timeout_ms: u32,
) -> (InferRequest, Vec<WireTensor>) {
    let mut ids = vec![1i64, 17, 42];
    for _ in 0..r.images {
        ids.push(257);
        ids.extend(std::iter::repeat_n(r.image_token_id, r.tokens_per_image));
        ids.push(257);
    }
    ids.extend([5, 6, 7, 259, 11]);
    let side = r.img_size;
    let tensors = vec![
        WireTensor::from_f32(
            "images",
            vec![r.images, 3, side, side],
            &vec![fill; r.images * 3 * side * side],
        )
        .unwrap(),
        WireTensor::from_i64("input_ids", vec![ids.len()], &ids).unwrap(),
        WireTensor::from_f32(
            "proprio",
            vec![r.past + 1, r.proprio_dim],
            &vec![fill; (r.past + 1) * r.proprio_dim],
        )
        .unwrap(),
        WireTensor::from_f32(
            "past_actions",
            vec![r.past, r.action_dim],
            &vec![0.0; r.past * r.action_dim],
        )
        .unwrap(),
    ];
    let request = InferRequest {
        model: MODEL.into(),
        robot_id: format!("robot-{request_id}"),
        request_id,
        timeout_ms,
        noise_seed: None,
        task_id: None,
        instruction: None,
    };
    (request, tensors)
}
