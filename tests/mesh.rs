//! The mesh as separate OS processes on loopback: a router, one vision, two LLM and one flow
//! worker, driven by concurrent robots over real Zenoh sessions.
//!
//! What must hold: distribution and batching change no number (every reply equals the
//! in-process model's actions for the same inputs and noise); batches of several robots form;
//! a SIGKILLed LLM replica costs no request its single reply, nobody waits past a deadline, and
//! a replica started later is used without restarting the router; an LLM replica stopped with
//! SIGTERM under load (a scale-down) exits 0, answers the batches it had queued `unavailable`
//! and the router serves them elsewhere, costing no robot an error; a router restarted on
//! its port is found again by the workers and robots that were connected to the old one, without
//! restarting them; bad input of every kind gets the right typed error without disturbing other
//! robots or any process; a burst beyond the queues' capacity is refused as overloaded, quickly;
//! a worker whose own queue refuses batches (as one shared by several routers does) costs no
//! robot an error; a robot with more requests in flight than its share has the rest refused
//! while another robot is served; processes that may lock memory pass frames through each
//! other's zenoh shared-memory pools, and one that may not (or whose config file says no)
//! stays off shared memory and is served all the same.

mod common;
#[allow(dead_code)]
#[path = "observability/http.rs"]
mod http;

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use common::*;
use vla_mesh_protocol::{InferOutcome, WIRE_VERSION};
use vla_runtime::models::foundry_vla::FoundryVla;

const FLOW_STEPS: usize = 8;

/// Sends robot `robot`'s request of `tick` and checks that it is answered with exactly the
/// in-process model's actions.
async fn expect_exact(
    session: &zenoh::Session,
    model: &FoundryVla,
    robot: u64,
    tick: u64,
    timeout_ms: u32,
) {
    let p = probe(&model.config, "tiny", robot, tick, timeout_ms);
    let (result, _) = send(session, &p).await;
    let reply = result.unwrap_or_else(|e| panic!("robot {robot} tick {tick}: no reply: {e}"));
    let got = actions_or_code(&reply)
        .unwrap_or_else(|code| panic!("robot {robot} tick {tick}: error {code}"));
    let d = max_diff(&got, &reference(model, &p, FLOW_STEPS));
    assert!(d <= 1e-6, "robot {robot} tick {tick}: differs by {d}");
}

/// Robots `0..robots` send their requests of ticks `0..ticks` in turn, all robots at once, and
/// each must be answered with exactly the in-process model's actions.
async fn all_robots_get_exact_actions(
    session: &zenoh::Session,
    model: &Arc<FoundryVla>,
    robots: u64,
    ticks: u64,
    timeout_ms: u32,
) {
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..robots {
        let (session, model) = (session.clone(), Arc::clone(model));
        tasks.spawn(async move {
            for tick in 0..ticks {
                expect_exact(&session, &model, robot, tick, timeout_ms).await;
            }
        });
    }
    while let Some(done) = tasks.join_next().await {
        done.expect("robot task");
    }
}

struct Mesh {
    port: u16,
    router: Proc,
    workers: Vec<Proc>,
    model: Arc<FoundryVla>,
    model_dir: std::path::PathBuf,
    logs: Scratch,
}

/// One worker process of a mesh: stage, worker id, extra flags.
type WorkerSpec<'a> = (&'a str, &'a str, &'a [&'a str]);

impl Mesh {
    /// A router with `router_flags`, one vision, two LLM and one flow worker.
    fn start(name: &str, router_flags: &[&str]) -> Mesh {
        Mesh::start_with(
            name,
            router_flags,
            &[
                ("vision", "vision-a", &[]),
                ("llm", "llm-a", &[]),
                ("llm", "llm-b", &[]),
                ("flow", "flow-a", &[]),
            ],
        )
    }

    fn start_with(name: &str, router_flags: &[&str], workers: &[WorkerSpec]) -> Mesh {
        let logs = scratch(name);
        let model_dir = tiny_model(&logs);
        let port = free_port();
        let router = router(&model_dir, port, router_flags, &logs);
        let workers = workers
            .iter()
            .map(|(stage, id, extra)| worker_with(stage, id, &model_dir, port, extra, &logs))
            .collect();
        let model = Arc::new(FoundryVla::load(&model_dir).unwrap());
        Mesh {
            port,
            router,
            workers,
            model,
            model_dir,
            logs,
        }
    }

    async fn ready(&self, session: &zenoh::Session) {
        let ids: Vec<&str> = self.workers.iter().map(|w| w.name.as_str()).collect();
        wait_for_workers(session, &ids, Duration::from_secs(60)).await;
        // The router discovers the same tokens; its first good reply proves it is serving.
        let probe = probe(&self.model.config, "tiny", 999, 0, 5000);
        for attempt in 0..100 {
            let (result, _) = send(session, &probe).await;
            if let Ok(reply) = &result {
                if actions_or_code(reply).is_ok() {
                    return;
                }
            }
            assert!(
                attempt < 99,
                "router never served: {:?}\n{}",
                result.err(),
                self.router.log_text()
            );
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

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn twenty_robots_get_exactly_the_in_process_actions_and_batches_form() {
    let mut mesh = Mesh::start("equal", &["--max-batch", "8", "--max-queue-delay-ms", "20"]);
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..20u64 {
        let (session, model) = (session.clone(), Arc::clone(&mesh.model));
        tasks.spawn(async move {
            let mut max_batch = 0;
            for tick in 0..3 {
                let p = probe(&model.config, "tiny", robot, tick, 10_000);
                let (result, _) = send(&session, &p).await;
                let reply = result.unwrap_or_else(|e| panic!("robot {robot}: {e}"));
                if let InferOutcome::Ok { timings } = &reply.0.result {
                    max_batch = max_batch.max(
                        timings
                            .stages
                            .iter()
                            .map(|s| s.batch_size)
                            .max()
                            .unwrap_or(0),
                    );
                }
                let got = actions_or_code(&reply)
                    .unwrap_or_else(|code| panic!("robot {robot}: error {code}"));
                let want = reference(&model, &p, FLOW_STEPS);
                let d = max_diff(&got, &want);
                assert!(
                    d <= 1e-6,
                    "robot {robot} tick {tick}: mesh differs from in-process by {d}"
                );
            }
            max_batch
        });
    }
    let mut largest = 0;
    while let Some(done) = tasks.join_next().await {
        largest = largest.max(done.expect("robot task"));
    }
    assert!(largest > 1, "no stage ever batched more than one request");
    assert!(mesh.all_alive(), "a process exited");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_killed_llm_replica_costs_no_reply_and_a_new_one_is_used_without_restart() {
    let mut mesh = Mesh::start("kill", &["--max-batch", "4", "--max-queue-delay-ms", "5"]);
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    const TIMEOUT_MS: u32 = 4000;
    let killed = Arc::new(tokio::sync::Notify::new());
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..20u64 {
        let (session, model, killed) = (
            session.clone(),
            Arc::clone(&mesh.model),
            Arc::clone(&killed),
        );
        tasks.spawn(async move {
            let (mut ok, mut errors, mut after_kill_ok) = (0, Vec::new(), 0);
            let kill_seen = killed.notified();
            tokio::pin!(kill_seen);
            let mut dead = false;
            for tick in 0..12 {
                if !dead && futures_poll(&mut kill_seen) {
                    dead = true;
                }
                let p = probe(&model.config, "tiny", robot, tick, TIMEOUT_MS);
                let (result, elapsed) = send(&session, &p).await;
                assert!(
                    elapsed <= Duration::from_millis(u64::from(TIMEOUT_MS) + 1000),
                    "robot {robot} waited {elapsed:?}, past its deadline"
                );
                let reply = result.unwrap_or_else(|e| panic!("robot {robot}: no reply: {e}"));
                assert_eq!(
                    reply.0.request_id, p.request.request_id,
                    "reply for another request"
                );
                match actions_or_code(&reply) {
                    Ok(got) => {
                        assert!(max_diff(&got, &reference(&model, &p, FLOW_STEPS)) <= 1e-6);
                        ok += 1;
                        if dead {
                            after_kill_ok += 1;
                        }
                    }
                    Err(code) => errors.push(code),
                }
            }
            (ok, errors, after_kill_ok)
        });
    }
    // Kill one LLM replica once the load is under way.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let llm_a = mesh.workers.iter_mut().find(|p| p.name == "llm-a").unwrap();
    llm_a.kill();
    killed.notify_waiters();
    let (mut ok, mut after, mut errors) = (0, 0, Vec::new());
    while let Some(done) = tasks.join_next().await {
        let (o, e, a) = done.expect("robot task");
        ok += o;
        after += a;
        errors.extend(e);
    }
    assert_eq!(
        ok + errors.len(),
        240,
        "every request gets exactly one reply"
    );
    assert!(after > 0, "nothing succeeded after the kill");
    // A batch in flight on the dead replica is retried on the survivor, well inside the 4 s
    // deadline: the death costs no robot an error.
    assert!(
        errors.is_empty(),
        "requests failed after one replica died: {errors:?}"
    );
    assert!(mesh.router.alive(), "the router exited");

    // A replica started later is used without restarting anything: stop the other original one.
    mesh.workers.push(worker(
        "llm",
        "llm-c",
        &mesh.model_dir,
        mesh.port,
        &mesh.logs,
    ));
    wait_for_workers(&session, &["llm-c"], Duration::from_secs(60)).await;
    mesh.workers
        .iter_mut()
        .find(|p| p.name == "llm-b")
        .unwrap()
        .kill();
    let mut served = 0;
    for tick in 0..40 {
        let p = probe(&mesh.model.config, "tiny", 77, 100 + tick, TIMEOUT_MS);
        if let (Ok(reply), _) = send(&session, &p).await {
            if let Ok(got) = actions_or_code(&reply) {
                assert!(max_diff(&got, &reference(&mesh.model, &p, FLOW_STEPS)) <= 1e-6);
                served += 1;
            }
        }
    }
    assert!(
        served >= 30,
        "only {served} of 40 requests served by the late replica"
    );
    assert!(mesh.router.alive(), "the router exited");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_llm_replica_stopped_with_sigterm_under_load_exits_cleanly_and_costs_no_robot_an_error()
{
    // What a scale-down or a rolling update does to a replica: the robots keep sending from
    // before the signal until after the replica has exited.
    let (router_metrics, router_listen) = metrics_endpoint();
    let mut mesh = Mesh::start(
        "sigterm",
        &[
            "--max-batch",
            "1",
            "--max-queue-delay-ms",
            "0",
            "--metrics-listen",
            &router_listen,
        ],
    );
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    // Set once the replica has exited; then each robot counts itself once a request it sent
    // after the exit is answered, and stops when all have.
    let exited = Arc::new(AtomicBool::new(false));
    let served_after_exit = Arc::new(AtomicUsize::new(0));
    const ROBOTS: u64 = 16;
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..ROBOTS {
        let (session, model) = (session.clone(), Arc::clone(&mesh.model));
        let (exited, served_after_exit) = (Arc::clone(&exited), Arc::clone(&served_after_exit));
        tasks.spawn(async move {
            let mut counted = false;
            for tick in 0.. {
                if served_after_exit.load(Ordering::Relaxed) == ROBOTS as usize {
                    break;
                }
                let after_exit = exited.load(Ordering::Relaxed);
                expect_exact(&session, &model, robot, tick, 10_000).await;
                if after_exit && !counted {
                    counted = true;
                    served_after_exit.fetch_add(1, Ordering::Relaxed);
                }
            }
        });
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let llm_a = mesh.workers.iter_mut().find(|p| p.name == "llm-a").unwrap();
    // The tiny model computes a batch in about a millisecond, so a plain SIGTERM rarely finds
    // one waiting. Stopped for a moment first, the replica has batches in its queue and socket
    // when the signal is handled: those are the ones the drain must answer `unavailable` for
    // the router to send elsewhere.
    let pid = llm_a.child.id();
    signal("-STOP", pid);
    tokio::time::sleep(Duration::from_millis(400)).await;
    signal("-TERM", pid);
    signal("-CONT", pid);
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = llm_a.child.try_wait().unwrap() {
            break status;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "llm-a still running 20 s after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(
        status.success(),
        "llm-a exited with {status} after SIGTERM:\n{}",
        llm_a.log_text()
    );
    exited.store(true, Ordering::Relaxed);
    // Every robot task ends once all have been served after the exit (each request has a 10 s
    // deadline, and a robot that gets an error panics its task).
    let all_served = tokio::time::timeout(Duration::from_secs(60), async {
        while let Some(robot) = tasks.join_next().await {
            robot.expect("robot task");
        }
    });
    assert!(
        all_served.await.is_ok(),
        "only {} of {ROBOTS} robots were served after the exit within 60 s",
        served_after_exit.load(Ordering::Relaxed)
    );
    // The drain did refuse batches, and the router sent each of them again.
    let llm_a = mesh.workers.iter().find(|p| p.name == "llm-a").unwrap();
    let log = llm_a.log_text();
    assert!(
        !log.contains('\x1b'),
        "terminal colour codes in a log file:\n{log}"
    );
    let refused: f64 = log
        .lines()
        .filter(|l| l.contains("stopped"))
        .find_map(|l| {
            l.split("refused=")
                .nth(1)?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no `stopped refused=N` line in llm-a's log:\n{log}"));
    assert!(
        refused >= 1.0,
        "llm-a refused nothing while draining:\n{log}"
    );
    let retried = scrape(
        router_metrics,
        "vla_router_stage_retries_total{",
        "stage=\"llm\"",
    );
    eprintln!("llm-a refused {refused} batches while draining; the router retried {retried}");
    assert!(
        retried >= refused,
        "the router retried {retried} LLM batches; llm-a refused {refused}"
    );
    let others_alive = mesh
        .workers
        .iter_mut()
        .filter(|p| p.name != "llm-a")
        .all(Proc::alive);
    assert!(mesh.router.alive() && others_alive, "a process exited");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_restarted_router_is_rejoined_by_its_workers_and_robots_without_restarting_them() {
    let mut mesh = Mesh::start_with(
        "restart",
        &[],
        &[
            ("vision", "vision-a", &[]),
            ("llm", "llm-a", &[]),
            ("flow", "flow-a", &[]),
        ],
    );
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    mesh.router.kill();

    // With no router, a robot hears so within its deadline instead of hanging.
    const TIMEOUT_MS: u32 = 2000;
    let p = probe(&mesh.model.config, "tiny", 3, 0, TIMEOUT_MS);
    let (result, elapsed) = send(&session, &p).await;
    assert!(
        result
            .as_ref()
            .map_or(true, |r| actions_or_code(r).is_err()),
        "a reply with actions came from a killed router"
    );
    assert!(
        elapsed <= Duration::from_millis(u64::from(TIMEOUT_MS) + 1000),
        "a request to a dead router waited {elapsed:?}"
    );

    // The same port, as a restarted pod or unit would have; nothing else restarts, and the
    // robot keeps the session it opened before.
    let downtime = std::time::Instant::now();
    mesh.router = router(&mesh.model_dir, mesh.port, &[], &mesh.logs);
    let mut tick = 1;
    loop {
        let p = probe(&mesh.model.config, "tiny", 3, tick, TIMEOUT_MS);
        tick += 1;
        if let (Ok(reply), _) = send(&session, &p).await {
            if let Ok(got) = actions_or_code(&reply) {
                assert!(max_diff(&got, &reference(&mesh.model, &p, FLOW_STEPS)) <= 1e-6);
                break;
            }
        }
        assert!(
            downtime.elapsed() < Duration::from_secs(60),
            "the mesh did not serve again within 60 s of the router's restart:\n{}",
            mesh.router.log_text()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    eprintln!("served again {:?} after the restart", downtime.elapsed());
    for tick in 1000..1010 {
        expect_exact(&session, &mesh.model, 4, tick, 10_000).await;
    }
    assert!(mesh.all_alive(), "a process exited");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_worker_refusing_batches_from_its_full_queue_costs_no_robot_an_error() {
    // The vision worker computes one batch and queues one more; the router keeps up to 16
    // one-item batches outstanding at it. That is what a worker shared by several routers looks
    // like to each of them: its queue is full although their own counts say there is room.
    let (worker_metrics, worker_listen) = metrics_endpoint();
    let (router_metrics, router_listen) = metrics_endpoint();
    let small_queue = ["--queue-depth", "1", "--metrics-listen", &worker_listen];
    let mut mesh = Mesh::start_with(
        "refusing",
        &[
            "--max-batch",
            "1",
            "--max-queue-delay-ms",
            "0",
            "--metrics-listen",
            &router_listen,
        ],
        &[
            ("vision", "vision-small", &small_queue),
            ("llm", "llm-a", &[]),
            ("flow", "flow-a", &[]),
        ],
    );
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    all_robots_get_exact_actions(&session, &mesh.model, 24, 2, 20_000).await;
    // The refusals did happen (the worker counts them itself), and the router counted them as
    // refusals, not as failed attempts.
    let refused = scrape(
        worker_metrics,
        "vla_worker_batches_total{",
        "outcome=\"overloaded\"",
    );
    assert!(refused > 0.0, "the vision worker never refused a batch");
    let requeued = scrape(
        router_metrics,
        "vla_router_stage_refused_batches_total{",
        "stage=\"vision\"",
    );
    assert_eq!(
        requeued, refused,
        "refusals the router saw against those the worker sent"
    );
    let failed = scrape(
        router_metrics,
        "vla_router_stage_failed_attempts_total{",
        "",
    );
    assert_eq!(failed, 0.0, "a refusal counted as a failed attempt");
    assert!(mesh.all_alive(), "a process exited");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_runaway_robot_gets_its_share_and_costs_the_other_robots_nothing() {
    let (router_metrics, router_listen) = metrics_endpoint();
    let mut mesh = Mesh::start_with(
        "runaway",
        &[
            "--max-requests-per-robot",
            "2",
            "--metrics-listen",
            &router_listen,
        ],
        &[
            ("vision", "vision-a", &[]),
            ("llm", "llm-a", &[]),
            ("flow", "flow-a", &[]),
        ],
    );
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    // The tiny model answers in milliseconds; with the flow worker stopped, requests stay in
    // flight as a 1.7B model's would for seconds.
    let flow = mesh.workers.iter().find(|p| p.name == "flow-a").unwrap();
    let pid = flow.child.id();
    signal("-STOP", pid);
    let spawn = |robot: u64, tick: u64| {
        let (session, model) = (session.clone(), Arc::clone(&mesh.model));
        tokio::spawn(async move {
            let p = probe(&model.config, "tiny", robot, tick, 20_000);
            let (result, _) = send(&session, &p).await;
            let reply = result.expect("a reply");
            actions_or_code(&reply).map(|got| max_diff(&got, &reference(&model, &p, FLOW_STEPS)))
        })
    };
    let runaway: Vec<_> = (0..6).map(|tick| spawn(7, tick)).collect();
    // The 4 requests beyond its share are refused while the 2 admitted wait.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while runaway.iter().filter(|t| t.is_finished()).count() < 4 {
        assert!(
            std::time::Instant::now() < deadline,
            "the requests beyond the robot's share were not refused"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let calm = spawn(8, 0);
    tokio::time::sleep(Duration::from_millis(200)).await;
    signal("-CONT", pid);

    let calm = calm.await.unwrap();
    assert!(
        calm.as_ref().is_ok_and(|d| *d <= 1e-6),
        "the other robot got {calm:?}"
    );
    let (mut served, mut refused) = (0, 0);
    for task in runaway {
        match task.await.unwrap() {
            Ok(d) => {
                assert!(d <= 1e-6, "differs by {d}");
                served += 1;
            }
            Err(code) if code == "overloaded" => refused += 1,
            Err(code) => panic!("unexpected {code}"),
        }
    }
    assert_eq!((served, refused), (2, 4));
    let counted = scrape(
        router_metrics,
        "vla_router_robot_limit_refusals_total{",
        "model=\"tiny\"",
    );
    assert_eq!(counted, 4.0, "refusals counted against the robot limit");
    assert!(mesh.all_alive(), "a process exited");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn processes_on_one_machine_pass_frames_through_shared_memory_only_where_that_is_safe() {
    let logs = scratch("shared-memory");
    let model_dir = tiny_model(&logs);
    let port = free_port();
    let network_only = logs.join("network-only.json5");
    std::fs::write(
        &network_only,
        "{ transport: { shared_memory: { enabled: false } } }",
    )
    .unwrap();
    let network_only = network_only.display().to_string();
    let privileged = may_lock_without_limit();
    // What a process needs for a pool at all (services/cli/src/shared_memory.rs: an eighth of
    // /dev/shm's free space, at least 8 MiB).
    let pools_fit = dev_shm_free() >= 64 << 20;
    // A worker as an unprivileged service runs: no CAP_IPC_LOCK, 8 MiB of lockable memory
    // (without privileges, every process here already runs so).
    let unprivileged = [
        "prlimit",
        "--memlock=8388608:8388608",
        "setpriv",
        "--bounding-set",
        "-ipc_lock",
        "--inh-caps",
        "-ipc_lock",
    ];
    let llm_args = worker_args("llm", "llm-a", &model_dir, port, &[]);
    let router = router(&model_dir, port, &["--max-queue-delay-ms", "10"], &logs);
    let workers = vec![
        worker("vision", "vision-a", &model_dir, port, &logs),
        if privileged {
            Proc::start_under(&unprivileged, "llm-a", &llm_args, &logs)
        } else {
            Proc::start("llm-a", &llm_args, &logs)
        },
        worker_with(
            "flow",
            "flow-a",
            &model_dir,
            port,
            &["--zenoh-config", &network_only],
            &logs,
        ),
    ];
    let model = Arc::new(FoundryVla::load(&model_dir).unwrap());
    let mut mesh = Mesh {
        port,
        router,
        workers,
        model,
        model_dir,
        logs,
    };
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    all_robots_get_exact_actions(&session, &mesh.model, 4, 3, 10_000).await;

    let said = |proc: &Proc| {
        let log = proc.log_text();
        log.lines()
            .find_map(|l| {
                l.split_once("zenoh shared memory: ")
                    .map(|(_, s)| s.to_owned())
            })
            .unwrap_or_else(|| panic!("{} logged nothing of shared memory:\n{log}", proc.name))
    };
    let router_pools = pools_mapped_by(mesh.router.child.id());
    let [vision, llm, flow] = &mesh.workers[..] else {
        unreachable!()
    };
    assert!(
        said(flow).starts_with("off: the zenoh config file"),
        "{}",
        said(flow)
    );
    assert!(said(llm).contains("RLIMIT_MEMLOCK"), "{}", said(llm));
    for proc in [llm, flow] {
        let pools = pools_mapped_by(proc.child.id());
        assert!(
            pools.is_empty(),
            "{} has shared memory off but maps {pools:?}",
            proc.name
        );
    }
    if privileged && pools_fit {
        for proc in [&mesh.router, vision] {
            assert!(said(proc).starts_with("a pool of "), "{}", said(proc));
        }
        // The router's batches reached the vision worker through the router's pool, and its
        // replies came back through the worker's: each maps the other's.
        let vision_pools = pools_mapped_by(vision.child.id());
        let both: Vec<_> = router_pools.intersection(&vision_pools).collect();
        assert!(
            both.len() >= 2,
            "the router ({router_pools:?}) and the vision worker ({vision_pools:?}) share {both:?}"
        );
    } else {
        // This machine lets no process lock memory without limit, or has no room for a pool:
        // the guard keeps every vla-mesh process off shared memory, and the requests above went
        // over the network.
        eprintln!("no CAP_IPC_LOCK or no room in /dev/shm here: only the guard was exercised");
        let why = if privileged {
            "/dev/shm"
        } else {
            "RLIMIT_MEMLOCK"
        };
        for proc in [&mesh.router, vision] {
            assert!(said(proc).contains(why), "{}", said(proc));
        }
        assert!(router_pools.is_empty(), "the router maps {router_pools:?}");
    }
    assert!(mesh.all_alive(), "a process exited");
}

/// Whether this process may lock memory without limit (`CAP_IPC_LOCK`, or an unlimited
/// `RLIMIT_MEMLOCK`), as its children then may.
fn may_lock_without_limit() -> bool {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let ipc_lock = status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|caps| caps >> 14 & 1 == 1);
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes one rlimit into `limit`.
    let read = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut limit) } == 0;
    ipc_lock || (read && limit.rlim_cur == libc::RLIM_INFINITY)
}

/// The free bytes of /dev/shm (0 without one).
fn dev_shm_free() -> u64 {
    // SAFETY: an all-zero statvfs is a valid value for statvfs to overwrite.
    let mut stat: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: the path is a NUL-terminated C string and `stat` a valid out-pointer.
    let read = unsafe { libc::statvfs(c"/dev/shm".as_ptr(), &mut stat) } == 0;
    if read {
        stat.f_bavail.saturating_mul(stat.f_frsize)
    } else {
        0
    }
}

/// The zenoh shared-memory pools process `pid` maps: its `/dev/shm/*.zenoh` mappings of 1 MiB
/// or more (zenoh's own bookkeeping segments are a few pages).
fn pools_mapped_by(pid: u32) -> std::collections::BTreeSet<String> {
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).unwrap();
    maps.lines()
        .filter_map(|line| {
            let mut fields = line.split_whitespace();
            let range = fields.next()?;
            let path = fields.nth(4)?;
            let (start, end) = range.split_once('-')?;
            let size = u64::from_str_radix(end, 16).ok()? - u64::from_str_radix(start, 16).ok()?;
            (path.starts_with("/dev/shm/") && path.ends_with(".zenoh") && size >= 1 << 20)
                .then(|| path.to_owned())
        })
        .collect()
}

/// A free loopback port for a process's `--metrics-listen`, and the flag's value.
fn metrics_endpoint() -> (u16, String) {
    let port = free_port();
    (port, format!("127.0.0.1:{port}"))
}

/// Sends signal `name` (`-STOP`, `-TERM`, ...) to process `pid`.
fn signal(name: &str, pid: u32) {
    let sent = std::process::Command::new("kill")
        .args([name, &pid.to_string()])
        .status()
        .unwrap();
    assert!(sent.success(), "kill {name} {pid} failed");
}

/// The sum of the samples on `port`'s `/metrics` whose line starts with `series` and contains
/// `label`.
fn scrape(port: u16, series: &str, label: &str) -> f64 {
    let page = http::get(port, "/metrics").expect("a /metrics page");
    page.body
        .lines()
        .filter(|l| l.starts_with(series) && l.contains(label))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// Polls a pinned future once without waiting.
fn futures_poll<F: std::future::Future>(f: &mut std::pin::Pin<&mut F>) -> bool {
    let waker = std::task::Waker::noop();
    let mut cx = std::task::Context::from_waker(waker);
    f.as_mut().poll(&mut cx).is_ready()
}

fn error_code(
    result: Result<
        (
            vla_mesh_protocol::InferReply,
            Vec<vla_mesh_protocol::WireTensor>,
        ),
        String,
    >,
) -> String {
    match result {
        Ok(reply) => match actions_or_code(&reply) {
            Ok(_) => "ok".into(),
            Err(code) => code,
        },
        Err(e) => format!("transport: {e}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_input_gets_typed_errors_and_disturbs_nobody() {
    let mut mesh = Mesh::start("bad", &["--max-frame-bytes", "4000000"]);
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    let cfg = mesh.model.config.clone();

    // Good robots keep going while the bad ones send.
    let mut good = tokio::task::JoinSet::new();
    for robot in 0..4u64 {
        let (session, model) = (session.clone(), Arc::clone(&mesh.model));
        good.spawn(async move {
            for tick in 0..10 {
                let p = probe(&model.config, "tiny", robot, tick, 10_000);
                let (result, _) = send(&session, &p).await;
                let got = actions_or_code(&result.expect("reply")).expect("good request failed");
                assert!(max_diff(&got, &reference(&model, &p, FLOW_STEPS)) <= 1e-6);
            }
        });
    }

    let key = "vla/default/infer/tiny";
    let raw = |bytes: Vec<u8>| {
        let session = session.clone();
        async move {
            vla_router::client::infer_bytes(&session, key, bytes, Duration::from_secs(10))
                .await
                .map_err(|e| e.to_string())
        }
    };
    assert_eq!(
        error_code(raw(b"certainly not a frame".to_vec()).await),
        "invalid_request"
    );
    let good_frame = {
        let p = probe(&cfg, "tiny", 50, 0, 5000);
        vla_mesh_protocol::encode(&p.request, &p.tensors).unwrap()
    };
    let mut other_version = good_frame.clone();
    other_version[4..6].copy_from_slice(&(WIRE_VERSION + 1).to_le_bytes());
    assert_eq!(error_code(raw(other_version).await), "invalid_request");
    let truncated = good_frame[..good_frame.len() / 2].to_vec();
    assert_eq!(error_code(raw(truncated).await), "invalid_request");

    let mut unknown = probe(&cfg, "tiny", 51, 0, 5000);
    unknown.request.model = "no-such-model".into();
    let (r, _) = vla_router_send(&session, &unknown, "vla/default/infer/no-such-model").await;
    assert_eq!(error_code(r), "unknown_model");

    let mut nan = probe(&cfg, "tiny", 52, 0, 5000);
    let mut values = nan.tensors[2].to_f32().unwrap();
    values[1] = f32::NAN;
    nan.tensors[2] =
        vla_mesh_protocol::WireTensor::from_f32("proprio", nan.tensors[2].shape.clone(), &values)
            .unwrap();
    assert_eq!(error_code(send(&session, &nan).await.0), "invalid_request");

    let mut shape = probe(&cfg, "tiny", 53, 0, 5000);
    let v = shape.tensors[3].to_f32().unwrap();
    shape.tensors[3] =
        vla_mesh_protocol::WireTensor::from_f32("past_actions", vec![v.len()], &v).unwrap();
    assert_eq!(
        error_code(send(&session, &shape).await.0),
        "invalid_request"
    );

    let mut dtype = probe(&cfg, "tiny", 54, 0, 5000);
    let n = dtype.tensors[0].numel();
    dtype.tensors[0] = vla_mesh_protocol::WireTensor::from_i64(
        "images",
        dtype.tensors[0].shape.clone(),
        &vec![1; n],
    )
    .unwrap();
    assert_eq!(
        error_code(send(&session, &dtype).await.0),
        "invalid_request"
    );

    let mut placeholders = probe(&cfg, "tiny", 55, 0, 5000);
    let mut ids = placeholders.tensors[1].to_i64().unwrap();
    let at = ids.iter().position(|&id| id == cfg.image_token_id).unwrap();
    ids[at] = 20;
    placeholders.tensors[1] =
        vla_mesh_protocol::WireTensor::from_i64("input_ids", vec![ids.len()], &ids).unwrap();
    assert_eq!(
        error_code(send(&session, &placeholders).await.0),
        "invalid_request"
    );

    let mut oversize = probe(&cfg, "tiny", 56, 0, 5000);
    let big = vec![0.0f32; 1_200_000];
    oversize
        .tensors
        .push(vla_mesh_protocol::WireTensor::from_f32("padding", vec![big.len()], &big).unwrap());
    assert_eq!(
        error_code(send(&session, &oversize).await.0),
        "invalid_request"
    );

    while let Some(done) = good.join_next().await {
        done.expect("a good robot was disturbed");
    }
    assert!(mesh.all_alive(), "a process exited");
}

async fn vla_router_send(
    session: &zenoh::Session,
    p: &Probe,
    key: &str,
) -> (
    Result<
        (
            vla_mesh_protocol::InferReply,
            Vec<vla_mesh_protocol::WireTensor>,
        ),
        String,
    >,
    Duration,
) {
    let start = std::time::Instant::now();
    let frame = vla_mesh_protocol::encode(&p.request, &p.tensors).unwrap();
    let r = vla_router::client::infer_bytes(session, key, frame, Duration::from_secs(10))
        .await
        .map_err(|e| e.to_string());
    (r, start.elapsed())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_burst_beyond_capacity_is_refused_as_overloaded_quickly() {
    let mut mesh = Mesh::start(
        "overload",
        &[
            "--queue-capacity",
            "2",
            "--max-batch",
            "1",
            "--max-queue-delay-ms",
            "0",
        ],
    );
    let session = client(mesh.port).await;
    mesh.ready(&session).await;
    let mut tasks = tokio::task::JoinSet::new();
    for robot in 0..120u64 {
        let (session, model) = (session.clone(), Arc::clone(&mesh.model));
        tasks.spawn(async move {
            let p = probe(&model.config, "tiny", robot, 0, 20_000);
            let (result, elapsed) = send(&session, &p).await;
            (error_code(result), elapsed)
        });
    }
    let (mut overloaded, mut ok, mut slowest_refusal) = (0, 0, Duration::ZERO);
    while let Some(done) = tasks.join_next().await {
        let (code, elapsed) = done.unwrap();
        match code.as_str() {
            "overloaded" => {
                overloaded += 1;
                slowest_refusal = slowest_refusal.max(elapsed);
            }
            "ok" => ok += 1,
            other => panic!("unexpected outcome {other}"),
        }
    }
    assert!(
        overloaded > 0,
        "a burst of 120 never overflowed queues of 2"
    );
    assert!(ok > 0, "nothing was served");
    assert!(
        slowest_refusal < Duration::from_secs(3),
        "refusals took {slowest_refusal:?}"
    );
    assert!(mesh.all_alive(), "a process exited");
}
