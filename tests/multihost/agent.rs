//! The test's hands inside the lab: a copy of this test binary run in a host's namespace
//! (`ip netns exec HOST <test binary> --ignored --exact robot_side_agent`), taking commands on
//! stdin and answering one JSON line each on stdout.
//!
//! The test process itself stays in its own namespace, which has no route into the lab, so
//! everything that must happen on a lab host goes through an agent:
//! - `infer ID ROBOT TICK TIMEOUT_MS`: a robot (a Zenoh client connected to the hub) sends the
//!   request `common::probe(ROBOT, TICK)`; the answer carries the outcome code, the round-trip
//!   time and the actions as f32 bit patterns, so the test compares them exactly with the
//!   in-process model;
//! - `workers ID`: the worker ids whose liveliness tokens the host sees through the hub;
//! - `http ID HOST:PORT PATH`: an HTTP/1.1 GET (for the router's /readyz and /metrics, which
//!   listen on the hub's loopback); the answer carries the status and the body.
//!
//! Commands run concurrently; answers come back in completion order, each tagged with its id
//! and prefixed `AGENT ` (libtest prints its own lines on the same stdout). The agent exits when
//! stdin closes. [`Agent`] is the test-side handle of one.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::process::ChildStdin;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::common;

/// Environment of an agent: the hub's Zenoh endpoint.
pub const ENV_HUB: &str = "VLA_MH_AGENT_HUB";
/// Environment of an agent: the zenoh JSON5 config (leases) its client session uses.
pub const ENV_ZENOH_CONFIG: &str = "VLA_MH_AGENT_ZENOH_CONFIG";
/// Environment of an agent: the model folder whose sizes its requests follow.
pub const ENV_MODEL: &str = "VLA_MH_AGENT_MODEL";

const PREFIX: &str = "AGENT ";

/// Runs the agent on this process's stdin and stdout until stdin closes.
pub fn serve() {
    let var = |name: &str| {
        std::env::var(name).unwrap_or_else(|_| {
            panic!("{name} is not set: this is the lab agent, started by the multihost test")
        })
    };
    let (hub, config_path, model_dir) = (var(ENV_HUB), var(ENV_ZENOH_CONFIG), var(ENV_MODEL));
    let cfg = vla_runtime::models::foundry_vla::FoundryVlaConfig::from_dir(std::path::Path::new(
        &model_dir,
    ))
    .expect("agent: reading the model config");
    let (tx, mut rx) = tokio::sync::mpsc::channel::<String>(256);
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { break };
            if tx.blocking_send(line).is_err() {
                break;
            }
        }
    });
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("agent: tokio runtime");
    runtime.block_on(async move {
        let mut config = zenoh::Config::from_file(&config_path).expect("agent: zenoh config");
        for (key, value) in [
            ("mode", "\"client\"".to_owned()),
            ("scouting/multicast/enabled", "false".to_owned()),
            ("connect/endpoints", format!("[\"{hub}\"]")),
            // A robot waits for its hub however long it takes to come up.
            ("connect/timeout_ms", "-1".to_owned()),
            ("connect/exit_on_failure", "false".to_owned()),
        ] {
            config.insert_json5(key, &value).expect("agent: zenoh key");
        }
        let session = zenoh::open(config).await.expect("agent: zenoh session");
        let cfg = std::sync::Arc::new(cfg);
        let mut tasks = tokio::task::JoinSet::new();
        while let Some(line) = rx.recv().await {
            let (session, cfg) = (session.clone(), std::sync::Arc::clone(&cfg));
            tasks.spawn(async move {
                let answer = run_command(&session, &cfg, &line).await;
                println!("{PREFIX}{answer}");
            });
        }
        while tasks.join_next().await.is_some() {}
        let _ = session.close().await;
    });
}

async fn run_command(
    session: &zenoh::Session,
    cfg: &vla_runtime::models::foundry_vla::FoundryVlaConfig,
    line: &str,
) -> Value {
    let words: Vec<&str> = line.split_whitespace().collect();
    let id: u64 = words.get(1).and_then(|w| w.parse().ok()).unwrap_or(0);
    match words.as_slice() {
        ["infer", _, robot, tick, timeout] => {
            let (Ok(robot), Ok(tick), Ok(timeout)) = (robot.parse(), tick.parse(), timeout.parse())
            else {
                return json!({"id": id, "error": format!("bad infer command `{line}`")});
            };
            let probe = common::probe(cfg, "tiny", robot, tick, timeout);
            let (result, elapsed) = common::send(session, &probe).await;
            let (outcome, message) = common::outcome_text(&result);
            let bits: Vec<u32> = match &result {
                Ok(reply) => common::actions_or_code(reply)
                    .map(|a| a.iter().map(|v| v.to_bits()).collect())
                    .unwrap_or_default(),
                Err(_) => Vec::new(),
            };
            let request_id = result.as_ref().map(|r| r.0.request_id).unwrap_or(0);
            json!({
                "id": id, "outcome": outcome, "message": message, "bits": bits,
                "elapsed_ms": elapsed.as_secs_f64() * 1e3, "request_id": request_id,
            })
        }
        ["http", _, addr, path] => {
            let (addr, path) = (addr.to_string(), path.to_string());
            let start = Instant::now();
            let got = tokio::task::spawn_blocking(move || http_get(&addr, &path)).await;
            let elapsed_ms = start.elapsed().as_secs_f64() * 1e3;
            match got {
                Ok(Ok((status, body))) => {
                    json!({"id": id, "status": status, "body": body, "elapsed_ms": elapsed_ms})
                }
                Ok(Err(e)) => json!({"id": id, "error": e, "elapsed_ms": elapsed_ms}),
                Err(e) => json!({"id": id, "error": e.to_string()}),
            }
        }
        ["workers", _] => json!({"id": id, "workers": live_workers(session).await}),
        _ => json!({"id": id, "error": format!("unknown command `{line}`")}),
    }
}

/// The worker ids whose liveliness tokens this host sees now (through the hub).
async fn live_workers(session: &zenoh::Session) -> Vec<String> {
    let Ok(key) = vla_mesh_protocol::keys::all_workers("default") else {
        return Vec::new();
    };
    let Ok(replies) = session
        .liveliness()
        .get(key)
        .timeout(Duration::from_secs(3))
        .await
    else {
        return Vec::new();
    };
    let mut ids = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Ok(token) = vla_mesh_protocol::WorkerToken::parse(sample.key_expr().as_str()) {
                ids.push(token.worker_id);
            }
        }
    }
    ids.sort();
    ids
}

/// A GET with `Connection: close`; the status and the body (chunked bodies decoded).
fn http_get(addr: &str, path: &str) -> Result<(u16, String), String> {
    let socket: std::net::SocketAddr = addr.parse().map_err(|e| format!("{addr}: {e}"))?;
    let mut stream = std::net::TcpStream::connect_timeout(&socket, Duration::from_secs(2))
        .map_err(|e| format!("connect {addr}: {e}"))?;
    stream
        .set_read_timeout(Some(Duration::from_secs(5)))
        .map_err(|e| e.to_string())?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .map_err(|e| format!("write {addr}: {e}"))?;
    let mut raw = Vec::new();
    stream
        .read_to_end(&mut raw)
        .map_err(|e| format!("read {addr}{path}: {e}"))?;
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, body) = text
        .split_once("\r\n\r\n")
        .ok_or_else(|| format!("no header end in {text:?}"))?;
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| format!("no status in {head:?}"))?;
    let chunked = head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked");
    Ok((
        status,
        if chunked {
            dechunk(body)
        } else {
            body.to_owned()
        },
    ))
}

fn dechunk(mut body: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = body.split_once("\r\n") {
        let Ok(size) = usize::from_str_radix(size.trim(), 16) else {
            break;
        };
        if size == 0 || rest.len() < size {
            break;
        }
        out.push_str(&rest[..size]);
        body = rest[size..].trim_start_matches("\r\n");
    }
    out
}

/// The test-side handle of an agent running in the lab.
pub struct Agent {
    /// Which host it runs on, for messages.
    pub host: String,
    stdin: ChildStdin,
    answers: mpsc::Receiver<Value>,
    early: HashMap<u64, Value>,
    next_id: u64,
}

impl Agent {
    /// Starts an agent on `host` of `lab`, as process `name`.
    pub fn start(
        lab: &mut crate::netns::Lab,
        host: &str,
        name: &str,
        env: &[(&str, String)],
    ) -> Agent {
        let exe = std::env::current_exe().expect("the test binary's path");
        let args: Vec<String> = [
            "--ignored",
            "--exact",
            "--nocapture",
            "--test-threads",
            "1",
            "robot_side_agent",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let index = lab.spawn(host, name, &exe, &args, env, true);
        let child = &mut lab.procs[index].child;
        let stdin = child.stdin.take().expect("agent stdin");
        let stdout = child.stdout.take().expect("agent stdout");
        let (tx, answers) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                // libtest's "test robot_side_agent ... " shares the first answer's line.
                let Some((_, answer)) = line.split_once(PREFIX) else {
                    continue;
                };
                match serde_json::from_str::<Value>(answer) {
                    Ok(value) => {
                        if tx.send(value).is_err() {
                            break;
                        }
                    }
                    Err(e) => eprintln!("agent: unreadable answer {answer:?}: {e}"),
                }
            }
        });
        Agent {
            host: host.to_owned(),
            stdin,
            answers,
            early: HashMap::new(),
            next_id: 1,
        }
    }

    /// Sends command `verb ARGS` and returns its id.
    pub fn send(&mut self, verb: &str, args: &str) -> u64 {
        let id = self.next_id;
        self.next_id += 1;
        writeln!(self.stdin, "{verb} {id} {args}")
            .and_then(|()| self.stdin.flush())
            .unwrap_or_else(|e| panic!("agent on {}: its stdin closed: {e}", self.host));
        id
    }

    /// The answer to command `id`, waiting at most `within`.
    pub fn wait(&mut self, id: u64, within: Duration) -> Value {
        if let Some(answer) = self.early.remove(&id) {
            return answer;
        }
        let deadline = Instant::now() + within;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let answer = self.answers.recv_timeout(left).unwrap_or_else(|e| {
                panic!(
                    "agent on {}: no answer to command {id} within {within:?}: {e}",
                    self.host
                )
            });
            let got = answer["id"].as_u64().unwrap_or(0);
            if got == id {
                return answer;
            }
            self.early.insert(got, answer);
        }
    }

    /// Sends one command and waits for its answer.
    pub fn call(&mut self, verb: &str, args: &str, within: Duration) -> Value {
        let id = self.send(verb, args);
        self.wait(id, within)
    }
}
