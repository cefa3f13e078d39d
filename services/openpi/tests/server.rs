//! The WebSocket server over real sockets, driven by a real WebSocket client (tokio-tungstenite)
//! and a small in-test backend: metadata on connect, replies, per-connection sessions, malformed
//! frames answered without closing anything else, connection limits and shutdown.

use std::net::SocketAddr;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};
use vla_openpi::{decode, encode, DecodeLimits, NdArray, ServerConfig, Value};

#[path = "support/probe.rs"]
mod probe;

use probe::{Server, ACTION_DIM, HORIZON};

const STEP: Duration = Duration::from_secs(10);

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

async fn connect(addr: SocketAddr) -> (Ws, Value) {
    let (mut ws, _) = tokio::time::timeout(
        STEP,
        tokio_tungstenite::connect_async(format!("ws://{addr}")),
    )
    .await
    .expect("connect timed out")
    .expect("connect");
    let first = recv(&mut ws).await;
    let Message::Binary(bytes) = first else {
        panic!("metadata must be a binary frame, got {first:?}");
    };
    (ws, decode(&bytes, &DecodeLimits::default()).unwrap())
}

async fn recv(ws: &mut Ws) -> Message {
    tokio::time::timeout(STEP, ws.next())
        .await
        .expect("reply timed out")
        .expect("connection ended")
        .expect("read")
}

fn image(width: usize) -> NdArray {
    NdArray::from_u8("img", vec![2, width, 3], vec![128; 2 * width * 3]).unwrap()
}

fn observation(width: usize, state: [f32; 3], prompt: &str) -> Vec<u8> {
    encode(&Value::map([
        ("observation/image", Value::from(image(width))),
        (
            "observation/state",
            NdArray::from_f32("s", vec![3], &state).unwrap().into(),
        ),
        ("prompt", prompt.into()),
    ]))
    .unwrap()
}

/// Sends a frame and returns the decoded `actions` rows, panicking on an error reply.
async fn act(ws: &mut Ws, frame: Vec<u8>) -> Vec<Vec<f64>> {
    ws.send(Message::binary(frame)).await.unwrap();
    match recv(ws).await {
        Message::Binary(bytes) => {
            let reply = decode(&bytes, &DecodeLimits::default()).unwrap();
            let Some(Value::NdArray(a)) = reply.get("actions") else {
                panic!("reply without actions: {reply:?}");
            };
            assert_eq!(a.shape(), &[HORIZON, ACTION_DIM]);
            assert!(matches!(
                reply.get("server_timing").and_then(|t| t.get("infer_ms")),
                Some(Value::Float(ms)) if *ms >= 0.0
            ));
            a.to_f64_vec("actions")
                .unwrap()
                .chunks(ACTION_DIM)
                .map(<[f64]>::to_vec)
                .collect()
        }
        other => panic!("expected actions, got {other:?}"),
    }
}

/// Sends a message and returns the text of the error reply.
async fn error_reply(ws: &mut Ws, msg: Message) -> String {
    ws.send(msg).await.unwrap();
    match recv(ws).await {
        Message::Text(t) => t.to_string(),
        other => panic!("expected an error text frame, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metadata_arrives_first_and_each_observation_gets_a_chunk() {
    let server = Server::start(ServerConfig::default()).await;
    let (mut ws, metadata) = connect(server.addr).await;
    assert_eq!(metadata.get("policy"), Some(&Value::from("probe")));
    assert_eq!(metadata.get("action_horizon"), Some(&Value::Int(4)));
    for call in 1..=3 {
        let rows = act(&mut ws, observation(5, [0.5, 0.25, 9.0], "go")).await;
        for (t, row) in rows.iter().enumerate() {
            assert_eq!(row, &vec![call as f64, 0.75, 5.0 + t as f64]);
        }
    }
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_frames_get_error_replies_and_the_connection_keeps_working() {
    let server = Server::start(ServerConfig::default()).await;
    let (mut ws, _) = connect(server.addr).await;
    let no_image = encode(&Value::map([(
        "observation/state",
        Value::from(vec![0.0, 1.0]),
    )]))
    .unwrap();
    let float_image = encode(&Value::map([
        (
            "observation/image",
            NdArray::from_f32("i", vec![2, 2, 3], &[0.5; 12])
                .unwrap()
                .into(),
        ),
        ("observation/state", Value::from(vec![0.0, 1.0])),
    ]))
    .unwrap();
    let gray_image = encode(&Value::map([
        (
            "observation/image",
            NdArray::from_u8("i", vec![2, 2], vec![0; 4])
                .unwrap()
                .into(),
        ),
        ("observation/state", Value::from(vec![0.0, 1.0])),
    ]))
    .unwrap();
    let short_state = encode(&Value::map([
        ("observation/image", Value::from(image(2))),
        ("observation/state", Value::from(vec![1.0])),
    ]))
    .unwrap();
    let mut truncated = observation(4, [0.0; 3], "go");
    truncated.truncate(truncated.len() / 2);
    let cases: Vec<(Message, &str)> = vec![
        (Message::binary(b"\xc1\xc1not msgpack".to_vec()), "marker"),
        (Message::binary(truncated), "truncated"),
        (Message::text("{\"observation\": 1}"), "text frames"),
        (Message::binary(no_image), "`observation/image` is missing"),
        (Message::binary(float_image), "uint8"),
        (Message::binary(gray_image), "3 dimensions"),
        (Message::binary(short_state), "[0, 2)"),
        (
            Message::binary(encode(&Value::from(vec![1.0])).unwrap()),
            "dict",
        ),
    ];
    for (msg, needle) in cases {
        let text = error_reply(&mut ws, msg).await;
        assert!(text.starts_with("invalid_request: "), "{text}");
        assert!(text.contains(needle), "{needle}: {text}");
    }
    // A backend failure keeps its own code.
    let text = error_reply(&mut ws, Message::binary(observation(3, [0.0; 3], "fail"))).await;
    assert_eq!(text, "unavailable: no live flow worker");
    // The session survived every error; the failed backend call counted, so this is call 2.
    let rows = act(&mut ws, observation(3, [1.0, 2.0, 0.0], "go")).await;
    assert_eq!(rows[0], vec![2.0, 3.0, 3.0]);
    // Pings are answered and change nothing.
    ws.send(Message::Ping(b"hb".to_vec().into())).await.unwrap();
    assert!(matches!(recv(&mut ws).await, Message::Pong(p) if &p[..] == b"hb"));
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_close_only_that_connection() {
    let server = Server::start(ServerConfig {
        max_message_bytes: 4096,
        ..ServerConfig::default()
    })
    .await;
    let (mut good, _) = connect(server.addr).await;
    let (mut big, _) = connect(server.addr).await;
    big.send(Message::binary(observation(1000, [0.0; 3], "go")))
        .await
        .unwrap();
    let text = match recv(&mut big).await {
        Message::Text(t) => t.to_string(),
        other => panic!("expected the size error, got {other:?}"),
    };
    assert!(
        text.contains("too large") && text.contains("4096"),
        "{text}"
    );
    match recv(&mut big).await {
        Message::Close(Some(frame)) => assert_eq!(frame.code, CloseCode::Size),
        other => panic!("expected a close 1009, got {other:?}"),
    }
    let rows = act(&mut good, observation(4, [0.0; 3], "go")).await;
    assert_eq!(rows[0][2], 4.0);
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_clients_keep_their_own_sessions_while_a_bad_client_spams() {
    let server = Server::start(ServerConfig::default()).await;
    let addr = server.addr;
    let spammer = tokio::spawn(async move {
        let (mut ws, _) = connect(addr).await;
        let mut errors = 0;
        for i in 0..60u8 {
            let msg = if i % 2 == 0 {
                Message::binary(vec![0xdd, 0xff, 0xff, 0xff, i])
            } else {
                Message::text("garbage")
            };
            let text = error_reply(&mut ws, msg).await;
            assert!(text.starts_with("invalid_request"), "{text}");
            errors += 1;
        }
        errors
    });
    let clients: Vec<_> = (0..8)
        .map(|c| {
            tokio::spawn(async move {
                let (mut ws, _) = connect(addr).await;
                for call in 1..=15 {
                    let state = [c as f32, call as f32, 0.0];
                    let prompt = if call % 5 == 0 { "slow" } else { "go" };
                    let rows = act(&mut ws, observation(2 + c, state, prompt)).await;
                    assert_eq!(
                        rows[0],
                        vec![call as f64, (c + call) as f64, (2 + c) as f64]
                    );
                }
            })
        })
        .collect();
    for c in clients {
        tokio::time::timeout(Duration::from_secs(60), c)
            .await
            .expect("client timed out")
            .expect("client failed");
    }
    assert_eq!(spammer.await.unwrap(), 60);
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_limit_are_refused_with_503() {
    let server = Server::start(ServerConfig {
        max_connections: 1,
        ..ServerConfig::default()
    })
    .await;
    let (mut first, _) = connect(server.addr).await;
    let refused = tokio::time::timeout(
        STEP,
        tokio_tungstenite::connect_async(format!("ws://{}", server.addr)),
    )
    .await
    .unwrap();
    match refused {
        Err(WsError::Http(resp)) => assert_eq!(resp.status().as_u16(), 503),
        other => panic!("expected HTTP 503, got {other:?}"),
    }
    act(&mut first, observation(2, [0.0; 3], "go")).await;
    // The slot frees when the first client leaves.
    first.close(None).await.unwrap();
    drop(first);
    let deadline = tokio::time::Instant::now() + STEP;
    loop {
        match tokio_tungstenite::connect_async(format!("ws://{}", server.addr)).await {
            Ok(_) => break,
            Err(_) if tokio::time::Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            Err(e) => panic!("slot never freed: {e}"),
        }
    }
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_closes_open_connections_with_going_away() {
    let server = Server::start(ServerConfig::default()).await;
    let (mut ws, _) = connect(server.addr).await;
    act(&mut ws, observation(2, [0.0; 3], "go")).await;
    let addr = server.addr;
    server.shutdown().await;
    match recv(&mut ws).await {
        Message::Close(Some(frame)) => assert_eq!(frame.code, CloseCode::Away),
        other => panic!("expected going-away, got {other:?}"),
    }
    assert!(
        TcpStream::connect(addr).await.is_err(),
        "listener still open"
    );
}
