//! The mesh across hosts: four Linux network namespaces on one switch, each running its part of
//! the mesh as separate `vla-mesh` processes, and a cable pulled and plugged back in.
//!
//! Lab (`multihost/netns.rs`): hosts `hub` (10.213.0.1: `vla-mesh zenohd` and `serve router`),
//! `vf` (.2: a vision and a flow worker), `llm` (.3: two LLM workers) and `robots` (.4: the
//! fleet), each wired by a veth pair to a bridge in a fifth namespace. Every mesh process
//! connects to the hub's zenohd, so all traffic crosses the switch through the hub; multicast
//! scouting is off; leases are 2 s, so a dead link is noticed within a few seconds. The test
//! process has no route into the lab: it drives robots and reads the router's metrics through
//! agents (`multihost/agent.rs`) running inside hosts.
//!
//! Workers and robots are Zenoh clients of the hub, the router a peer. Workers cannot be peers
//! here: zenoh 1.10 puts every peer of a router in one region south of it and assumes those
//! peers reach each other directly (a gossip clique), so the hub never brokers between two of
//! its peers, and a router peer would never see a worker peer's liveliness token across hosts.
//!
//! What must hold (DESIGN.md §3, "loses them the moment a worker dies"; issue 4):
//! - requests crossing three hosts get exactly the in-process model's actions;
//! - when the llm host's link dies, the router sees both LLM replicas gone within a few seconds
//!   (`/readyz` 503, `vla_router_stage_live_replicas{stage="llm"} 0`), requests caught on the dead
//!   link are answered `unavailable` once the lease runs out and later ones at once, never
//!   after their deadline, and the hub keeps forwarding while it closes the dead links;
//! - when the link returns, the same processes (same pids, none restarted) serve again:
//!   replicas back, `/readyz` 200, exact actions.
//!
//! Needs root and iproute2. Without them the test prints a notice and returns, except under
//! `CI=true`, where it fails.

#[path = "multihost/agent.rs"]
mod agent;
mod common;
#[path = "multihost/netns.rs"]
mod netns;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use agent::Agent;
use netns::Lab;
use serde_json::Value;
use vla_runtime::models::foundry_vla::FoundryVla;

const NET: &str = "10.213.0";
const HOSTS: [&str; 4] = ["hub", "vf", "llm", "robots"];
const ZENOHD_PORT: u16 = 7447;
/// The router's metrics listener, on the hub's loopback.
const METRICS: &str = "127.0.0.1:9464";
const LEASE_MS: u64 = 2000;
const FLOW_STEPS: usize = 8;
/// Deadline of the requests sent while the link is down: far longer than failure detection, so
/// a request that hangs until its deadline cannot pass for one answered promptly.
const LONG_DEADLINE_MS: u32 = 20_000;

/// The lab agent. Not a test of its own: the multi-host test runs it inside its namespaces.
#[test]
#[ignore = "the lab agent; the multi-host test starts it inside a namespace"]
fn robot_side_agent() {
    agent::serve();
}

/// Whether the lab can be built here; under `CI=true` it must.
fn lab_possible() -> bool {
    match netns::can_build() {
        Ok(()) => true,
        Err(why) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "the multi-host test cannot run under CI=true: {why}"
            );
            eprintln!("notice: skipping the multi-host test: {why}");
            false
        }
    }
}

/// The zenoh settings every mesh process and robot shares (`--zenoh-config`): leases short
/// enough that a dead link is noticed in seconds, quick reconnects, and clients that wait for
/// their hub instead of exiting when it is not up yet.
fn mesh_config(lease_ms: u64) -> String {
    format!(
        r#"// Lab mesh processes: short leases, quick reconnects, no multicast.
{{
  scouting: {{ multicast: {{ enabled: false }} }},
  connect: {{
    timeout_ms: -1,
    exit_on_failure: false,
    retry: {{ period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2 }},
  }},
  transport: {{
    unicast: {{ open_timeout: 2000, accept_timeout: 2000 }},
    link: {{ tx: {{ lease: {lease_ms}, keep_alive: 4 }} }},
  }},
}}
"#
    )
}

/// The hub's zenohd config: where it listens, and the same leases.
fn zenohd_config(listen: &str, lease_ms: u64) -> String {
    format!(
        r#"// zenohd of the lab's hub host.
{{
  listen: {{ endpoints: ["{listen}"] }},
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{
    unicast: {{ open_timeout: 2000, accept_timeout: 2000 }},
    link: {{ tx: {{ lease: {lease_ms}, keep_alive: 4 }} }},
  }},
}}
"#
    )
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

/// The lab with the whole mesh started on it.
struct Mesh {
    lab: Lab,
    robots: Agent,
    hub: Agent,
    model: FoundryVla,
    model_dir: PathBuf,
    mesh_config: PathBuf,
    hub_endpoint: String,
    logs: common::Scratch,
}

/// The long-running processes (everything but one-shot fleets), by name.
const SERVING: [&str; 8] = [
    "zenohd",
    "router",
    "vision-a",
    "flow-a",
    "llm-a",
    "llm-b",
    "robots-agent",
    "hub-agent",
];

impl Mesh {
    fn start() -> Mesh {
        let logs = common::scratch("multihost");
        let model_dir = common::tiny_model(&logs);
        let model = FoundryVla::load(&model_dir).expect("loading the tiny model in-process");
        let mut lab = Lab::new(NET, &HOSTS, &logs);
        let hub_endpoint = format!("tcp/{}:{ZENOHD_PORT}", lab.host("hub").addr);
        let zenohd_path = logs.join("zenohd.json5");
        std::fs::write(&zenohd_path, zenohd_config(&hub_endpoint, LEASE_MS)).unwrap();
        let mesh_config_path = logs.join("mesh.json5");
        std::fs::write(&mesh_config_path, mesh_config(LEASE_MS)).unwrap();
        let bin = Path::new(common::BIN);
        let (dir, cfg) = (
            model_dir.display().to_string(),
            mesh_config_path.display().to_string(),
        );

        lab.spawn(
            "hub",
            "zenohd",
            bin,
            &strings(&["zenohd", "--config", &zenohd_path.display().to_string()]),
            &[],
            false,
        );
        let mut router = strings(&[
            "serve",
            "router",
            "--model",
            &dir,
            "--listen",
            "tcp/127.0.0.1:7448",
            "--connect",
            &hub_endpoint,
            "--zenoh-config",
            &cfg,
            "--max-batch",
            "8",
            "--max-queue-delay-ms",
            "10",
        ]);
        router.extend(strings(&["--metrics-listen", METRICS]));
        lab.spawn("hub", "router", bin, &router, &[], false);
        for (host, stage, id) in [
            ("vf", "vision", "vision-a"),
            ("vf", "flow", "flow-a"),
            ("llm", "llm", "llm-a"),
            ("llm", "llm", "llm-b"),
        ] {
            let mut args = strings(&[
                "serve",
                stage,
                "--model",
                &dir,
                "--worker-id",
                id,
                "--connect",
                &hub_endpoint,
                "--mode",
                "client",
                "--zenoh-config",
                &cfg,
            ]);
            if stage == "flow" {
                args.extend(strings(&["--flow-steps", &FLOW_STEPS.to_string()]));
            }
            lab.spawn(host, id, bin, &args, &[], false);
        }
        let env = [
            (agent::ENV_HUB, hub_endpoint.clone()),
            (agent::ENV_ZENOH_CONFIG, cfg.clone()),
            (agent::ENV_MODEL, dir.clone()),
        ];
        let robots = Agent::start(&mut lab, "robots", "robots-agent", &env);
        let hub = Agent::start(&mut lab, "hub", "hub-agent", &env);
        Mesh {
            lab,
            robots,
            hub,
            model,
            model_dir,
            mesh_config: mesh_config_path,
            hub_endpoint,
            logs,
        }
    }

    /// Sends `(robot, tick)` requests at once with `timeout_ms`; their answers, in order.
    fn infer_all(&mut self, requests: &[(u64, u64)], timeout_ms: u32) -> Vec<Value> {
        let ids: Vec<u64> = requests
            .iter()
            .map(|(robot, tick)| {
                self.robots
                    .send("infer", &format!("{robot} {tick} {timeout_ms}"))
            })
            .collect();
        let within = Duration::from_millis(u64::from(timeout_ms) + 10_000);
        ids.into_iter()
            .map(|id| self.robots.wait(id, within))
            .collect()
    }

    /// Asserts `answer` (to request `(robot, tick)`) carries exactly the in-process actions.
    fn assert_exact(&self, answer: &Value, robot: u64, tick: u64) {
        assert_eq!(
            answer["outcome"], "ok",
            "robot {robot} tick {tick}: {answer}"
        );
        let p = common::probe(&self.model.config, "tiny", robot, tick, 1000);
        assert_eq!(
            answer["request_id"].as_u64(),
            Some(p.request.request_id),
            "reply for another request"
        );
        let got: Vec<f32> = answer["bits"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|b| f32::from_bits(b.as_u64().unwrap_or(0) as u32))
                    .collect()
            })
            .unwrap_or_default();
        let want = common::reference(&self.model, &p, FLOW_STEPS);
        let d = common::max_diff(&got, &want);
        assert!(
            d <= 1e-6,
            "robot {robot} tick {tick}: the mesh differs from in-process by {d}"
        );
    }

    /// GET `path` on the router's metrics listener, from inside the hub: (status, body).
    fn router_http(&mut self, path: &str) -> (u64, String) {
        let answer = self.hub.call(
            "http",
            &format!("{METRICS} {path}"),
            Duration::from_secs(10),
        );
        match answer["status"].as_u64() {
            Some(status) => (status, answer["body"].as_str().unwrap_or("").to_owned()),
            None => (0, answer["error"].to_string()),
        }
    }

    /// The router's sample of `name` whose labels contain `label` ("" for none), if any.
    fn router_metric(&mut self, name: &str, label: &str) -> Option<f64> {
        let (status, body) = self.router_http("/metrics");
        if status != 200 {
            return None;
        }
        metric_values(&body, name, label).into_iter().next()
    }

    /// The router's `vla_router_stage_live_replicas` for `stage`, if it exports one.
    fn live_replicas(&mut self, stage: &str) -> Option<f64> {
        self.router_metric(
            "vla_router_stage_live_replicas",
            &format!("stage=\"{stage}\""),
        )
    }

    /// Replies the router has counted as `unavailable`, over all models.
    fn unavailable_replies(&mut self) -> f64 {
        let (status, body) = self.router_http("/metrics");
        assert_eq!(status, 200, "router /metrics: {body}");
        metric_values(
            &body,
            "vla_router_requests_total",
            "outcome=\"unavailable\"",
        )
        .iter()
        .sum()
    }

    /// Polls `/readyz` every 100 ms until it answers `status`; the time that took.
    fn wait_readyz(&mut self, status: u64, since: Instant, within: Duration) -> Duration {
        loop {
            let (got, body) = self.router_http("/readyz");
            if got == status {
                return since.elapsed();
            }
            assert!(
                since.elapsed() < within,
                "/readyz still {got} ({body}) {within:?} after, expected {status}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Polls the live replicas of `stage` until they are `want`.
    fn wait_live(&mut self, stage: &str, want: f64, since: Instant, within: Duration) -> Duration {
        loop {
            let got = self.live_replicas(stage);
            if got == Some(want) {
                return since.elapsed();
            }
            assert!(
                since.elapsed() < within,
                "live {stage} replicas {got:?} {within:?} after, expected {want}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Waits (bounded) until a request crosses the whole mesh; checks its actions.
    fn wait_served(&mut self, within: Duration) -> Duration {
        let start = Instant::now();
        for tick in 0.. {
            let answer = self.infer_all(&[(900, tick)], 3000).remove(0);
            if answer["outcome"] == "ok" {
                self.assert_exact(&answer, 900, tick);
                return start.elapsed();
            }
            assert!(
                start.elapsed() < within,
                "the mesh served nothing within {within:?}; last answer {answer}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        unreachable!()
    }

    /// The pids of the long-running processes, asserting each is still running in its host.
    fn serving_pids(&mut self) -> Vec<(String, u32)> {
        let mut pids = Vec::new();
        for name in SERVING {
            let proc = self.lab.proc(name);
            assert!(proc.alive(), "{name} exited");
            let (pid, netns) = (proc.child.id(), proc.netns.clone());
            let host = netns.rsplit('-').next().unwrap_or_default().to_owned();
            assert!(
                self.lab.pids_in(&host).contains(&pid),
                "{name} (pid {pid}) is not running inside {netns}"
            );
            pids.push((name.to_owned(), pid));
        }
        pids
    }
}

/// The values of the samples of `name` whose labels contain `label`, in Prometheus text format.
fn metric_values(body: &str, name: &str, label: &str) -> Vec<f64> {
    body.lines()
        .filter(|l| {
            l.strip_prefix(name)
                .is_some_and(|rest| rest.starts_with('{') || rest.starts_with(' '))
        })
        .filter(|l| l.contains(label))
        .filter_map(|l| l.rsplit(' ').next()?.trim().parse().ok())
        .collect()
}

/// The names of `pid`'s threads that are inside close(2) at this moment (from
/// `/proc/<pid>/task/<tid>/syscall`, whose first field is the syscall number).
fn threads_in_close(pid: u32) -> Vec<String> {
    let close = libc::SYS_close.to_string();
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap_or_else(|e| panic!("listing the threads of pid {pid}: {e}"));
    tasks
        .filter_map(|task| {
            let dir = task.ok()?.path();
            let syscall = std::fs::read_to_string(dir.join("syscall")).ok()?;
            (syscall.split_whitespace().next() == Some(close.as_str())).then(|| {
                let name = std::fs::read_to_string(dir.join("comm")).unwrap_or_default();
                format!("{} ({})", name.trim(), dir.display())
            })
        })
        .collect()
}

#[test]
fn an_llm_host_cut_off_is_detected_answered_unavailable_and_served_again_without_restarts() {
    if !lab_possible() {
        return;
    }
    let mut mesh = Mesh::start();
    let up = mesh.wait_served(Duration::from_secs(120));
    let (status, body) = mesh.router_http("/healthz");
    assert_eq!((status, body.trim()), (200, "ok"), "router /healthz");
    mesh.wait_readyz(200, Instant::now(), Duration::from_secs(30));
    let workers = mesh
        .robots
        .call("workers", "", Duration::from_secs(10))
        .to_string();
    for id in ["vision-a", "flow-a", "llm-a", "llm-b"] {
        assert!(
            workers.contains(id),
            "{id} not live seen from robots: {workers}"
        );
    }
    mesh.wait_live("llm", 2.0, Instant::now(), Duration::from_secs(30));
    assert_eq!(mesh.router_metric("vla_router_ready", ""), Some(1.0));
    eprintln!("multihost: mesh served across hosts {up:?} after start");

    // 1. Requests cross robots -> hub -> vf -> llm -> vf -> hub -> robots, exactly.
    let fleet = mesh.lab.spawn(
        "robots",
        "fleet",
        Path::new(common::BIN),
        &strings(&[
            "robots",
            "--count",
            "4",
            "--rate",
            "5",
            "--duration",
            "3",
            "--timeout-ms",
            "5000",
            "--model",
            &mesh.model_dir.display().to_string(),
            "--connect",
            &mesh.hub_endpoint.clone(),
            "--zenoh-config",
            &mesh.mesh_config.display().to_string(),
        ]),
        &[],
        false,
    );
    let requests: Vec<(u64, u64)> = (0..8).flat_map(|r| (0..2).map(move |t| (r, t))).collect();
    let answers = mesh.infer_all(&requests, 10_000);
    for (answer, (robot, tick)) in answers.iter().zip(&requests) {
        mesh.assert_exact(answer, *robot, *tick);
    }
    let fleet_start = Instant::now();
    let status = loop {
        if let Ok(Some(status)) = mesh.lab.procs[fleet].child.try_wait() {
            break status;
        }
        assert!(
            fleet_start.elapsed() < Duration::from_secs(60),
            "vla-mesh robots did not finish"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        status.success(),
        "vla-mesh robots across hosts failed ({status})"
    );
    let pids = mesh.serving_pids();
    let unavailable_before = mesh.unavailable_replies();

    // 2. Pull the llm host's cable at the switch.
    let cut = Instant::now();
    mesh.lab.set_link("llm", false);
    // Requests caught on the dead link: answered once the lease runs out, not at the deadline.
    let caught: Vec<(u64, u64)> = (30..36).map(|r| (r, 0)).collect();
    let caught_ids: Vec<u64> = caught
        .iter()
        .map(|(r, t)| {
            mesh.robots
                .send("infer", &format!("{r} {t} {LONG_DEADLINE_MS}"))
        })
        .collect();
    let detected = mesh.wait_readyz(503, cut, Duration::from_secs(15));
    let live_gone = mesh.wait_live("llm", 0.0, cut, Duration::from_secs(15));
    assert_eq!(mesh.router_metric("vla_router_ready", ""), Some(0.0));
    for stage in ["vision", "flow"] {
        assert_eq!(
            mesh.live_replicas(stage),
            Some(1.0),
            "{stage} replicas should be untouched"
        );
    }
    let prompt_limit = Duration::from_millis(2 * LEASE_MS + 3000);
    let mut caught_slowest = Duration::ZERO;
    for id in caught_ids {
        let answer = mesh.robots.wait(id, Duration::from_secs(30));
        let elapsed = Duration::from_secs_f64(answer["elapsed_ms"].as_f64().unwrap_or(1e9) / 1e3);
        assert_eq!(
            answer["outcome"], "unavailable",
            "a request caught on the dead link: {answer}"
        );
        assert!(
            elapsed < prompt_limit,
            "a request caught on the dead link waited {elapsed:?} (deadline {LONG_DEADLINE_MS} ms)"
        );
        caught_slowest = caught_slowest.max(elapsed);
    }
    // Requests after the loss is known are refused at once.
    let later: Vec<(u64, u64)> = (40..48).map(|r| (r, 0)).collect();
    let mut slowest_refusal = Duration::ZERO;
    for answer in mesh.infer_all(&later, LONG_DEADLINE_MS) {
        assert_eq!(answer["outcome"], "unavailable", "with no LLM: {answer}");
        let elapsed = Duration::from_secs_f64(answer["elapsed_ms"].as_f64().unwrap_or(1e9) / 1e3);
        slowest_refusal = slowest_refusal.max(elapsed);
    }
    assert!(
        slowest_refusal < Duration::from_secs(2),
        "refusals took up to {slowest_refusal:?}"
    );
    let counted = mesh.unavailable_replies() - unavailable_before;
    assert!(
        counted >= (caught.len() + later.len()) as f64,
        "the router counted {counted} unavailable replies, sent {}",
        caught.len() + later.len()
    );
    // Keep the link down past the workers' own lease, so they lose their sessions too. The hub
    // has closed both dead links by now; none of its threads may be stuck closing one (a thread
    // seen inside close(2) twice, 100 ms apart: an ordinary close takes microseconds).
    let zenohd = mesh.lab.proc("zenohd").child.id();
    let watch_until = Instant::now() + Duration::from_millis(LEASE_MS + 1000);
    let mut closing = Vec::new();
    while Instant::now() < watch_until {
        let now_closing = threads_in_close(zenohd);
        let stuck: Vec<&String> = now_closing
            .iter()
            .filter(|t| closing.contains(*t))
            .collect();
        assert!(
            stuck.is_empty(),
            "hub zenohd threads blocked in close(2) while the llm link is down: {stuck:?}"
        );
        closing = now_closing;
        std::thread::sleep(Duration::from_millis(100));
    }
    let outage = cut.elapsed();

    // 3. Plug it back: the same processes serve again.
    let plugged = Instant::now();
    mesh.lab.set_link("llm", true);
    let ready_again = mesh.wait_readyz(200, plugged, Duration::from_secs(30));
    let both_back = mesh.wait_live("llm", 2.0, plugged, Duration::from_secs(30));
    assert_eq!(mesh.router_metric("vla_router_ready", ""), Some(1.0));
    mesh.wait_served(Duration::from_secs(30));
    let served_again = plugged.elapsed();
    let requests: Vec<(u64, u64)> = (0..8).flat_map(|r| (5..7).map(move |t| (r, t))).collect();
    let answers = mesh.infer_all(&requests, 10_000);
    for (answer, (robot, tick)) in answers.iter().zip(&requests) {
        mesh.assert_exact(answer, *robot, *tick);
    }
    assert_eq!(
        mesh.serving_pids(),
        pids,
        "a process was restarted or replaced"
    );
    eprintln!(
        "multihost: link cut -> /readyz 503 after {detected:?}, llm replicas 0 after \
         {live_gone:?}; requests caught on the dead link answered within {caught_slowest:?}; \
         refusals within {slowest_refusal:?}; outage {outage:?}; link back -> \
         /readyz 200 after {ready_again:?}, both llm replicas after {both_back:?}, first \
         exact reply by {served_again:?}"
    );
    drop(mesh);
}

impl Drop for Mesh {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            std::fs::remove_dir_all(&self.logs).ok();
        }
    }
}
