//! The openpi WebSocket server: accepts connections, speaks openpi's framing, drives a
//! [`PolicyBackend`].
//!
//! What it owns: the accept loop ([`serve`], [`serve_with_config`]), one task per connection
//! (handshake, metadata, frame loop, one backend session), the reply and error frames, and the
//! bounds that protect the process ([`ServerConfig`]: message size, connection count, handshake
//! time). It does not own decoding (`codec`), key mapping (`mapping`) or inference (the backend).
//!
//! Per connection, in the order openpi-client 0.1.2 expects:
//! 1. WebSocket handshake (refused with HTTP 503 beyond [`ServerConfig::max_connections`]);
//! 2. one binary frame: `msgpack(backend.metadata())`;
//! 3. for each binary frame: decode → map → `backend.infer` → one binary frame
//!    `{"actions": float64 [horizon, action_dim], "server_timing": {"infer_ms": f}}`.
//!
//! Errors. openpi's reference server sends a text frame with a traceback and closes the
//! connection; the client turns any text reply into `RuntimeError("Error in inference
//! server:\n" + text)`. Here an error reply is a text frame `"<code>: <message>"` (code from
//! `OpenpiError::code`, e.g. `invalid_request`), and the connection **stays open**: the client
//! raises for that one call, and the robot's next call works, with its session intact. A text
//! frame from the client is answered the same way. A frame above the size limit cannot be
//! skipped safely, so it gets the error text and a close with code 1009. Nothing a client sends
//! can panic the task or reach another connection: each connection owns its session and its
//! task, and the only shared state is the backend and the read-only key map.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};
use tokio::task::JoinSet;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::http::StatusCode;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::{Error as WsError, Message};
use tokio_tungstenite::WebSocketStream;
use tracing::{debug, info, warn};

use crate::backend::PolicyBackend;
use crate::codec::{decode, encode, DecodeLimits};
use crate::error::{OpenpiError, Result};
use crate::mapping::KeyMap;
use crate::value::{NdArray, Value};

/// Bounds of one server.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerConfig {
    /// Largest message (and frame) accepted, in bytes; bigger ones close that connection.
    pub max_message_bytes: usize,
    /// Most simultaneous connections; more are refused at the handshake with HTTP 503.
    pub max_connections: usize,
    /// Time a new connection gets to complete the WebSocket handshake.
    pub handshake_timeout: Duration,
    /// Time open connections get to finish their current request on shutdown.
    pub shutdown_grace: Duration,
    /// Bounds on each decoded frame.
    pub decode_limits: DecodeLimits,
}

impl Default for ServerConfig {
    /// 64 MiB messages (a dozen uncompressed 640×480 cameras fit), 256 robots, 10 s handshakes,
    /// 5 s shutdown grace.
    fn default() -> Self {
        Self {
            max_message_bytes: 64 << 20,
            max_connections: 256,
            handshake_timeout: Duration::from_secs(10),
            shutdown_grace: Duration::from_secs(5),
            decode_limits: DecodeLimits::default(),
        }
    }
}

/// Serves openpi clients on `listener` with default bounds until `shutdown` completes.
pub async fn serve<B: PolicyBackend>(
    listener: TcpListener,
    backend: Arc<B>,
    mapping: KeyMap,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<()> {
    serve_with_config(
        listener,
        backend,
        mapping,
        ServerConfig::default(),
        shutdown,
    )
    .await
}

/// Serves openpi clients on `listener` until `shutdown` completes, then closes every
/// connection (going-away) after at most [`ServerConfig::shutdown_grace`].
///
/// Accept errors (for example running out of file descriptors) are logged and retried after a
/// short pause rather than ending the server. Returns an error only if the configuration is
/// unusable.
pub async fn serve_with_config<B: PolicyBackend>(
    listener: TcpListener,
    backend: Arc<B>,
    mapping: KeyMap,
    config: ServerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<()> {
    if config.max_connections == 0 || config.max_message_bytes == 0 {
        return Err(OpenpiError::ConfigInvalid {
            field: "max_connections, max_message_bytes".into(),
            value: format!("{}, {}", config.max_connections, config.max_message_bytes),
            reason: "both must be at least 1".into(),
        });
    }
    let local = listener.local_addr().ok();
    info!(addr = ?local, "openpi endpoint listening");
    let shared = Arc::new(Shared {
        backend,
        mapping,
        config,
    });
    let slots = Arc::new(Semaphore::new(shared.config.max_connections));
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut tasks = JoinSet::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, peer)) => {
                    let permit = slots.clone().try_acquire_owned().ok();
                    tasks.spawn(connection(stream, peer, shared.clone(), permit, stop_rx.clone()));
                }
                Err(e) => {
                    warn!(error = %e, "openpi endpoint: accept failed; retrying");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
            Some(joined) = tasks.join_next(), if !tasks.is_empty() => {
                if let Err(e) = joined {
                    warn!(error = %e, "openpi connection task ended abnormally");
                }
            }
        }
    }
    info!(addr = ?local, open = tasks.len(), "openpi endpoint shutting down");
    // Receivers may all be gone already; that is fine.
    let _ = stop_tx.send(true);
    let grace = shared.config.shutdown_grace;
    if tokio::time::timeout(grace, async { while tasks.join_next().await.is_some() {} })
        .await
        .is_err()
    {
        warn!(
            open = tasks.len(),
            "openpi connections still busy after the grace period; aborting them"
        );
        tasks.abort_all();
        while tasks.join_next().await.is_some() {}
    }
    Ok(())
}

struct Shared<B> {
    backend: Arc<B>,
    mapping: KeyMap,
    config: ServerConfig,
}

/// The text of an error reply: `"<code>: <message>"`.
fn error_text(e: &OpenpiError) -> String {
    match e {
        // A backend error already renders as `<code>: <message>`.
        OpenpiError::Backend(b) => b.to_string(),
        other => format!("{}: {other}", other.code()),
    }
}

async fn connection<B: PolicyBackend>(
    stream: TcpStream,
    peer: SocketAddr,
    shared: Arc<Shared<B>>,
    permit: Option<OwnedSemaphorePermit>,
    mut stop: watch::Receiver<bool>,
) {
    let _ = stream.set_nodelay(true);
    let limit = shared.config.max_connections;
    let admitted = permit.is_some();
    let callback =
        move |_req: &Request, resp: Response| -> std::result::Result<Response, ErrorResponse> {
            if admitted {
                return Ok(resp);
            }
            let mut refusal = ErrorResponse::new(Some(format!(
                "overloaded: the openpi endpoint serves at most {limit} connections"
            )));
            *refusal.status_mut() = StatusCode::SERVICE_UNAVAILABLE;
            Err(refusal)
        };
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(shared.config.max_message_bytes))
        .max_frame_size(Some(shared.config.max_message_bytes));
    let handshake =
        tokio_tungstenite::accept_hdr_async_with_config(stream, callback, Some(ws_config));
    let mut ws = match tokio::time::timeout(shared.config.handshake_timeout, handshake).await {
        Ok(Ok(ws)) => ws,
        Ok(Err(e)) => {
            debug!(%peer, error = %e, admitted, "openpi handshake failed");
            return;
        }
        Err(_) => {
            debug!(%peer, "openpi handshake timed out");
            return;
        }
    };
    info!(%peer, "openpi client connected");
    let metadata = match encode(&shared.backend.metadata()) {
        Ok(bytes) => bytes,
        Err(e) => {
            warn!(%peer, error = %e, "openpi metadata does not encode");
            let _ = ws.send(Message::text(error_text(&e))).await;
            let _ = ws.close(None).await;
            return;
        }
    };
    if ws.send(Message::binary(metadata)).await.is_err() {
        return;
    }
    let mut session = shared.backend.open_session();
    let mut served = 0u64;
    let reason = loop {
        let msg = tokio::select! {
            _ = stop.changed() => {
                let _ = ws.close(Some(CloseFrame {
                    code: CloseCode::Away,
                    reason: "server shutting down".into(),
                })).await;
                break "shutdown";
            }
            msg = ws.next() => msg,
        };
        let reply = match msg {
            None => break "closed",
            Some(Ok(Message::Binary(bytes))) => match infer(&shared, &mut session, &bytes).await {
                Ok(reply) => {
                    served += 1;
                    Message::binary(reply)
                }
                Err(e) => {
                    info!(%peer, code = %e.code(), error = %e, "openpi request failed");
                    Message::text(error_text(&e))
                }
            },
            Some(Ok(Message::Text(_))) => Message::text(
                "invalid_request: text frames are not part of the openpi protocol; send the \
                 observation as msgpack in a binary frame",
            ),
            Some(Ok(Message::Close(_))) => break "closed by client",
            // Pings are answered by tungstenite itself; pongs and raw frames carry nothing.
            Some(Ok(_)) => continue,
            Some(Err(WsError::Capacity(e))) => {
                refuse_oversized(&mut ws, &e.to_string(), shared.config.max_message_bytes).await;
                break "message too large";
            }
            Some(Err(e)) => {
                debug!(%peer, error = %e, "openpi connection error");
                break "connection error";
            }
        };
        if ws.send(reply).await.is_err() {
            break "send failed";
        }
    };
    info!(%peer, served, reason, "openpi client disconnected");
    drop(permit);
}

async fn refuse_oversized(ws: &mut WebSocketStream<TcpStream>, detail: &str, limit: usize) {
    let text = format!("invalid_request: message too large ({detail}); the limit is {limit} bytes");
    let _ = ws.send(Message::text(text)).await;
    let _ = ws
        .close(Some(CloseFrame {
            code: CloseCode::Size,
            reason: "message too large".into(),
        }))
        .await;
}

async fn infer<B: PolicyBackend>(
    shared: &Shared<B>,
    session: &mut B::Session,
    bytes: &[u8],
) -> Result<Vec<u8>> {
    let value = decode(bytes, &shared.config.decode_limits)?;
    let observation = shared.mapping.map(value)?;
    let started = Instant::now();
    let chunk = shared.backend.infer(session, observation).await?;
    let infer_ms = started.elapsed().as_secs_f64() * 1e3;
    let actions = NdArray::from_f64(
        "actions",
        vec![chunk.horizon(), chunk.action_dim()],
        chunk.values(),
    )?;
    encode(&Value::map([
        ("actions", Value::NdArray(actions)),
        (
            "server_timing",
            Value::map([("infer_ms", Value::Float(infer_ms))]),
        ),
    ]))
}
