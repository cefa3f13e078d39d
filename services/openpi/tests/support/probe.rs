//! The in-test backend shared by vla-openpi's socket tests: replies encode which session and
//! which observation produced them, and two prompts trigger a backend error or a slow call.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use vla_mesh_protocol::ErrorCode;
use vla_openpi::{
    serve_with_config, ActionChunk, BackendError, KeyMap, MappedObservation, PolicyBackend,
    ServerConfig, Value,
};

/// Rows per chunk.
pub const HORIZON: usize = 4;
/// Values per row.
pub const ACTION_DIM: usize = 3;

/// The key map the probe is served with.
pub const KEYMAP: &str = r#"
cameras:
  scene: { key: observation/image }
state:
  arm: { key: observation/state, slice: [0, 2] }
prompt: { key: prompt, default: Do the task }
"#;

/// Row t of a reply is `[calls in this session, sum of the arm state, image width + t]`, so a
/// test can tell which session and which observation produced it.
pub struct Probe;

impl PolicyBackend for Probe {
    type Session = u64;

    fn metadata(&self) -> Value {
        Value::map([
            ("policy", Value::from("probe")),
            ("action_horizon", Value::from(HORIZON)),
        ])
    }

    fn open_session(&self) -> u64 {
        0
    }

    async fn infer(
        &self,
        calls: &mut u64,
        obs: MappedObservation,
    ) -> Result<ActionChunk, BackendError> {
        *calls += 1;
        match obs.prompt.as_deref() {
            Some("fail") => {
                return Err(BackendError::new(
                    ErrorCode::Unavailable,
                    "no live flow worker",
                ))
            }
            Some("slow") => tokio::time::sleep(Duration::from_millis(200)).await,
            _ => {}
        }
        let arm: f64 = obs.state["arm"].iter().sum();
        let width = f64::from(obs.images["scene"].width);
        let rows: Vec<Vec<f64>> = (0..HORIZON)
            .map(|t| vec![*calls as f64, arm, width + t as f64])
            .collect();
        ActionChunk::from_rows(&rows)
            .map_err(|e| BackendError::new(ErrorCode::Internal, e.to_string()))
    }
}

/// A probe server on 127.0.0.1:0 in this runtime.
pub struct Server {
    /// Where it listens.
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<vla_openpi::Result<()>>,
}

impl Server {
    /// Starts serving.
    pub async fn start(config: ServerConfig) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(serve_with_config(
            listener,
            Arc::new(Probe),
            KeyMap::from_yaml_str(KEYMAP).unwrap(),
            config,
            async move {
                let _ = stopped.await;
            },
        ));
        Self {
            addr,
            stop: Some(stop),
            task,
        }
    }

    /// Stops it and checks `serve` returned Ok.
    pub async fn shutdown(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let done = tokio::time::timeout(Duration::from_secs(10), &mut self.task).await;
        assert!(
            matches!(done, Ok(Ok(Ok(())))),
            "serve did not return Ok: {done:?}"
        );
    }
}
