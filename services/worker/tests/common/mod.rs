//! Shared helpers for the worker's network tests: the golden folder, loopback Zenoh sessions,
//! workers run in-process, and queries whose every await is bounded by a timeout.

#![allow(dead_code)]

use std::future::IntoFuture;
use std::path::PathBuf;
use std::time::Duration;

use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use vla_mesh_protocol::{
    decode, encode, keys, BatchItem, ErrorBody, Limits, Stage, StageBatchReply, StageBatchRequest,
    WireTensor, WorkerToken,
};
use vla_worker::{WorkerConfig, WorkerError};
use zenoh::sample::SampleKind;
use zenoh::Session;

/// Upper bound on any single await of a test.
pub const TIMEOUT: Duration = Duration::from_secs(60);

/// The golden fixture folder `name`, or `None` (with a notice) when it is absent outside CI.
/// Under CI (`CI=true`) a missing fixture is a failure, never a skip.
pub fn golden_dir(name: &str) -> Option<PathBuf> {
    let root = std::env::var_os("VLA_GOLDEN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden")
        });
    let dir = root.join(name);
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("golden fixture {} is missing under CI", dir.display());
    }
    eprintln!(
        "notice: golden fixture {} not found; skipping",
        dir.display()
    );
    None
}

/// Awaits `fut`, failing the test with `what` if it takes longer than [`TIMEOUT`].
pub async fn within<T>(what: &str, fut: impl IntoFuture<Output = T>) -> T {
    match tokio::time::timeout(TIMEOUT, fut).await {
        Ok(value) => value,
        Err(_) => panic!("timed out after {TIMEOUT:?}: {what}"),
    }
}

/// A free TCP port on 127.0.0.1 (Zenoh without its unstable API cannot report the port it
/// picked for `:0`, so the test picks one).
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().expect("local addr").port()
}

fn base_config() -> zenoh::Config {
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", r#""peer""#).expect("mode");
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .expect("multicast off");
    // This crate's sessions carry no shared memory (only the vla-mesh binary turns it on, where
    // it is safe: services/cli/src/shared_memory.rs), but a workspace build compiles zenoh with
    // it, and zenoh's defaults would then use it between these test sessions.
    config
        .insert_json5("transport/shared_memory/enabled", "false")
        .expect("shared memory off");
    config
}

/// Two peers on loopback: the first listens (the workers' side), the second connects to it
/// (the router's or robot's side).
pub async fn session_pair() -> (Session, Session) {
    let port = free_port();
    let mut server = base_config();
    server
        .insert_json5("listen/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .expect("listen");
    let server = within("open the worker session", zenoh::open(server))
        .await
        .expect("open the worker session");
    let mut client = base_config();
    client
        .insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#)
        .expect("listen");
    client
        .insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .expect("connect");
    let client = within("open the client session", zenoh::open(client))
        .await
        .expect("open the client session");
    (server, client)
}

/// A worker running `vla_worker::run` in a task, stopped through its shutdown future.
pub struct Running {
    pub token: WorkerToken,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<(), WorkerError>>,
}

impl Running {
    /// Resolves the shutdown future and waits for `run` to return.
    pub async fn stop(mut self) -> Result<(), WorkerError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        within("worker shutdown", &mut self.task)
            .await
            .expect("worker task")
    }
}

/// Starts `config` on `server` and returns once `client` sees its liveliness token, so the
/// worker is queryable from the client.
pub async fn spawn_worker(server: &Session, client: &Session, config: WorkerConfig) -> Running {
    spawn_worker_with(server, client, config, None).await
}

/// [`spawn_worker`], recording into `metrics` when given.
pub async fn spawn_worker_with(
    server: &Session,
    client: &Session,
    config: WorkerConfig,
    metrics: Option<vla_worker::WorkerMetrics>,
) -> Running {
    let token = config.token().expect("token");
    let key = token.key().expect("token key");
    let watch = within(
        "declare a liveliness subscriber",
        client.liveliness().declare_subscriber(&key).history(true),
    )
    .await
    .expect("liveliness subscriber");
    let (stop, stopped) = oneshot::channel::<()>();
    let shutdown = async move {
        let _ = stopped.await;
    };
    let task = match metrics {
        Some(metrics) => tokio::spawn(vla_worker::run_with_metrics(
            server.clone(),
            config,
            metrics,
            shutdown,
        )),
        None => tokio::spawn(vla_worker::run(server.clone(), config, shutdown)),
    };
    loop {
        let sample = within("the worker's liveliness token", watch.recv_async())
            .await
            .expect("liveliness stream");
        if sample.kind() == SampleKind::Put && sample.key_expr().as_str() == key {
            break;
        }
    }
    Running {
        token,
        stop: Some(stop),
        task,
    }
}

/// A worker config for a test fleet.
pub fn config(fleet: &str, stage: Stage, dir: &std::path::Path) -> WorkerConfig {
    let mut config = WorkerConfig::new(stage, dir);
    config.fleet = fleet.to_owned();
    config
}

/// The one answer to a stage query.
#[derive(Debug)]
pub enum Answer {
    /// `query.reply`: a decoded StageBatchReply.
    Reply(StageBatchReply, Vec<WireTensor>),
    /// `query.reply_err`: the single error of the crate's error frame.
    Refused(ErrorBody),
}

impl Answer {
    /// The reply, or panics.
    pub fn reply(self) -> (StageBatchReply, Vec<WireTensor>) {
        match self {
            Answer::Reply(reply, tensors) => (reply, tensors),
            Answer::Refused(err) => panic!("refused: {err}"),
        }
    }

    /// The refusal, or panics.
    pub fn refused(self) -> ErrorBody {
        match self {
            Answer::Refused(err) => err,
            Answer::Reply(reply, _) => panic!("expected a refusal, got {reply:?}"),
        }
    }
}

/// Sends `payload` to a worker's stage key and checks that exactly one reply comes back.
pub async fn query(client: &Session, key: &str, payload: Vec<u8>) -> Answer {
    let replies = within(
        "send a stage query",
        client.get(key).payload(payload).timeout(TIMEOUT),
    )
    .await
    .expect("get");
    let mut answers = Vec::new();
    while let Ok(reply) = within("a stage reply", replies.recv_async()).await {
        answers.push(decode_answer(&reply));
    }
    assert_eq!(answers.len(), 1, "exactly one reply per query: {answers:?}");
    answers.pop().expect("one answer")
}

/// Decodes one Zenoh reply under the crate's reply contract.
pub fn decode_answer(reply: &zenoh::query::Reply) -> Answer {
    match reply.result() {
        Ok(sample) => {
            let bytes = sample.payload().to_bytes();
            let (reply, tensors) = decode::<StageBatchReply>(&bytes, &Limits::default())
                .expect("reply decodes as StageBatchReply");
            Answer::Reply(reply, tensors)
        }
        Err(err) => {
            let bytes = err.payload().to_bytes();
            let (reply, tensors) = decode::<StageBatchReply>(&bytes, &Limits::default())
                .expect("reply_err payload decodes as StageBatchReply");
            assert_eq!(reply.batch_id, 0, "an error frame has batch id 0");
            assert!(tensors.is_empty());
            assert_eq!(reply.items.len(), 1, "an error frame has one item");
            let error = reply.items[0].error.clone().expect("its item has an error");
            Answer::Refused(error)
        }
    }
}

/// A StageBatchRequest frame; item `i`'s tensors are renamed `"<i>/<name>"`.
pub fn request(
    batch_id: u64,
    model: &str,
    stage: Stage,
    items: Vec<(BatchItem, Vec<WireTensor>)>,
) -> Vec<u8> {
    let (items, tensors): (Vec<BatchItem>, Vec<Vec<WireTensor>>) = items.into_iter().unzip();
    let request = StageBatchRequest {
        batch_id,
        model: model.to_owned(),
        stage,
        items,
        budget_ms: 60_000,
    };
    encode(
        &request,
        &vla_mesh_protocol::messages::pack_item_tensors(tensors),
    )
    .expect("encode request")
}

/// Item `index`'s tensors of a reply, prefix stripped.
pub fn item_tensors(tensors: &[WireTensor], index: usize) -> Vec<WireTensor> {
    let prefix = format!("{index}/");
    tensors
        .iter()
        .filter_map(|t| {
            t.name.strip_prefix(&prefix).map(|name| WireTensor {
                name: name.to_owned(),
                ..t.clone()
            })
        })
        .collect()
}

/// The tensor `name` of item `index`.
pub fn item_tensor(tensors: &[WireTensor], index: usize, name: &str) -> WireTensor {
    item_tensors(tensors, index)
        .into_iter()
        .find(|t| t.name == name)
        .unwrap_or_else(|| panic!("reply has no tensor {index}/{name}"))
}

/// The stage key of a running worker.
pub fn stage_key(worker: &Running) -> String {
    worker.token.stage_key().expect("stage key")
}

/// The info key of a running worker.
pub fn info_key(worker: &Running) -> String {
    let t = &worker.token;
    keys::worker_info(&t.fleet, t.stage, &t.model, &t.worker_id).expect("info key")
}

/// Bitwise equality of two f32 slices, naming the first difference.
pub fn assert_bitwise(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    if let Some(i) = got
        .iter()
        .zip(want)
        .position(|(g, w)| g.to_bits() != w.to_bits())
    {
        panic!(
            "{what}: element {i} is {} but should be {}",
            got[i], want[i]
        );
    }
}
