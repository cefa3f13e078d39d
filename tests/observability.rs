//! The dashboards and deploy files proved against the real thing: a mesh of `vla-mesh`
//! processes on loopback wired as deploy/compose.yaml wires them (a hub `vla-mesh zenohd` from
//! deploy/zenoh/hub.json5; router, vision, llm, flow and vat workers as its peers through
//! deploy/zenoh/member.json5, each with `--metrics-listen`), driven by a simulated fleet with bad
//! requests mixed in, scraped by a real `prometheus` binary; every PromQL expression we ship is
//! evaluated through its HTTP API.
//!
//! What must hold:
//! - every panel query of every dashboard (template variables substituted the way Grafana does,
//!   their values read live through the variables' own label_values queries) succeeds and
//!   returns at least one series with a number in it; every recording rule produces series;
//!   every alert expression evaluates; the prometheus-adapter query behind the LLM autoscaler
//!   returns a value;
//! - every `vla_*` metric name those files read is in the live `/metrics` of the processes, and
//!   the bad requests show up under their outcomes;
//! - `promtool` accepts deploy/prometheus (config, rules, rule unit tests);
//! - every YAML/JSON/JSON5 file under deploy/ and dashboards/ parses, and the files that refer to
//!   each other agree (static_checks.rs); the zenoh configs route a worker behind a host router
//!   to the router process and a robot at the hub (zenoh_topology.rs).
//!
//! Without the prometheus/promtool binaries the tests that need them print a notice and pass,
//! except under `CI=true`, where they fail (.ci/run installs Debian's prometheus package).
//! Everything listens on and talks to 127.0.0.1 only.

mod common;
#[path = "observability/http.rs"]
mod http;
#[path = "observability/promql.rs"]
mod promql;
#[path = "observability/static_checks.rs"]
mod static_checks;
#[path = "observability/zenoh_topology.rs"]
mod zenoh_topology;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{free_port, Proc};
use promql::repo;
use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::WireTensor;
use vla_worker::metrics::FLOP_CEILING;

/// What `$__rate_interval` becomes: Grafana's is at least 4 scrape intervals (1 s here).
const RATE_INTERVAL: &str = "15s";

/// A binary from `$env` or `PATH`; `None` (with a notice) when missing outside CI.
fn tool(name: &str, env: &str) -> Option<PathBuf> {
    let found = std::env::var_os(env)
        .map(PathBuf::from)
        .filter(|p| p.is_file())
        .or_else(|| {
            let paths = std::env::var_os("PATH")?;
            std::env::split_paths(&paths)
                .map(|d| d.join(name))
                .find(|p| p.is_file())
        });
    if found.is_none() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "`{name}` not found on PATH (or in ${env}); .ci/run installs Debian's prometheus package"
        );
        eprintln!("notice: `{name}` not found on PATH (or in ${env}); skipping");
    }
    found
}

/// A temporary folder removed when dropped, also on failure (the logs in it are printed first).
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("vla-obs-{}-{name}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        std::fs::create_dir_all(&dir).expect("scratch dir");
        Scratch(dir)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            for log in promql::files_under(&self.0, &[".log"]) {
                let text = std::fs::read_to_string(&log).unwrap_or_default();
                let lines: Vec<&str> = text.lines().collect();
                let tail = lines[lines.len().saturating_sub(30)..].join("\n");
                eprintln!("---- {} (last 30 lines)\n{tail}", log.display());
            }
        }
        std::fs::remove_dir_all(&self.0).ok();
    }
}

/// A child process that is killed when dropped.
struct Spawned(Child);

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Polls `check` every 250 ms until it returns `Some` or `within` is over.
fn wait_for<T>(within: Duration, mut check: impl FnMut() -> Option<T>) -> Option<T> {
    let deadline = Instant::now() + within;
    loop {
        if let Some(v) = check() {
            return Some(v);
        }
        if Instant::now() > deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// One mesh process and the port of its metrics listener.
struct Member {
    name: String,
    metrics: u16,
    proc: Proc,
}

fn start_member(name: &str, args: Vec<String>, logs: &Path) -> Member {
    let metrics = free_port();
    let mut args = args;
    args.extend(["--metrics-listen".into(), format!("127.0.0.1:{metrics}")]);
    Member {
        name: name.to_owned(),
        metrics,
        proc: Proc::start(name, &args, logs),
    }
}

fn strings(items: &[&str]) -> Vec<String> {
    items.iter().map(|s| s.to_string()).collect()
}

/// Request loops run by the test itself (the parts `vla-mesh robots` cannot send): VAT robots,
/// VAT requests with the wrong camera count, and Foundry-VLA requests whose 2 ms budget cannot
/// be met. Bounded in count; they stop when `stop` is set.
fn spawn_traffic(
    rt: &tokio::runtime::Runtime,
    zenoh_port: u16,
    foundry: &Path,
    vat: &Path,
    stop: Arc<AtomicBool>,
    seen: Arc<Mutex<BTreeMap<String, usize>>>,
) {
    let fcfg = vla_runtime::models::foundry_vla::FoundryVlaConfig::from_dir(foundry)
        .expect("foundry config");
    let vcfg = vla_runtime::models::vat::VatConfig::from_dir(vat).expect("vat config");
    let session = rt.block_on(common::client(zenoh_port));
    for kind in ["vat-good", "vat-bad", "tight-deadline"] {
        let (session, stop, seen) = (session.clone(), Arc::clone(&stop), Arc::clone(&seen));
        let (fcfg, vcfg) = (fcfg.clone(), vcfg.clone());
        rt.spawn(async move {
            for tick in 0..2000u64 {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let (request, tensors) = match kind {
                    "vat-good" => {
                        let p = common::vat_probe(&vcfg, "vat_tiny", tick % 2, tick, 5000);
                        (p.request, p.tensors)
                    }
                    "vat-bad" => {
                        let mut p = common::vat_probe(&vcfg, "vat_tiny", 7, tick, 5000);
                        let (c, side) = (vcfg.cameras + 1, vcfg.img_size);
                        let wrong = vec![0.0; c * 3 * side * side];
                        p.tensors = vec![WireTensor::from_f32(
                            names::IMAGES,
                            vec![c, 3, side, side],
                            &wrong,
                        )
                        .expect("tensor")];
                        (p.request, p.tensors)
                    }
                    _ => {
                        let p = common::probe(&fcfg, "tiny", 50, tick, 2);
                        (p.request, p.tensors)
                    }
                };
                let (result, _) = common::send_request(&session, &request, &tensors).await;
                let (code, _) = common::outcome_text(&result);
                *seen
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .entry(format!("{kind}:{code}"))
                    .or_default() += 1;
                let pause = if kind == "vat-good" { 120 } else { 400 };
                tokio::time::sleep(Duration::from_millis(pause)).await;
            }
        });
    }
}

/// How one expression must come back.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Want {
    /// At least one series, and a number (not NaN) in one of them.
    Data,
    /// Status success; an empty result is fine (alert conditions that do not hold).
    Success,
}

fn check(port: u16, expr: &str, want: Want) -> Result<usize, String> {
    let series = http::query(port, expr)?;
    if want == Want::Success {
        return Ok(series.len());
    }
    if series.is_empty() {
        return Err("no series".into());
    }
    if series.iter().all(|s| s.number().is_nan()) {
        return Err(format!("only NaN: {series:?}"));
    }
    Ok(series.len())
}

#[test]
fn every_shipped_promql_expression_returns_data_from_a_real_prometheus_scraping_a_real_mesh() {
    let Some(prometheus) = tool("prometheus", "VLA_PROMETHEUS") else {
        return;
    };
    let scratch = Scratch::new("live");
    let dir = scratch.0.clone();
    let foundry = common::tiny_model(&dir);
    let vat = common::vat_tiny_model(&dir);
    let path = |p: &Path| p.display().to_string();

    // The topology of deploy/compose.yaml, on loopback: a hub zenohd from deploy/zenoh/hub.json5,
    // and every mesh process a peer of it through deploy/zenoh/member.json5.
    let zport = free_port();
    let zenoh = format!("tcp/127.0.0.1:{zport}");
    let zenoh_dir = repo().join("deploy/zenoh");
    let hub_args = vec![
        "zenohd".into(),
        "--config".into(),
        path(&zenoh_dir.join("hub.json5")),
        "--listen".into(),
        zenoh.clone(),
    ];
    let mut hub = Proc::start("zenohd", &hub_args, &dir);
    let member = |mut args: Vec<String>| {
        args.extend([
            "--zenoh-config".into(),
            path(&zenoh_dir.join("member.json5")),
        ]);
        args.extend(["--connect".into(), zenoh.clone()]);
        args
    };
    let router_args = vec![
        "serve".into(),
        "router".into(),
        "--model".into(),
        path(&foundry),
        "--model".into(),
        path(&vat),
        "--listen".into(),
        format!("tcp/127.0.0.1:{}", free_port()),
        "--max-batch".into(),
        "4".into(),
        "--max-queue-delay-ms".into(),
        "5".into(),
        // member.json5 makes a process a client; the router is the hub's one peer.
        "--mode".into(),
        "peer".into(),
    ];
    let mut members = vec![start_member("router", member(router_args), &dir)];
    for (stage, model) in [
        ("vision", &foundry),
        ("llm", &foundry),
        ("flow", &foundry),
        ("vat", &vat),
    ] {
        let id = format!("{stage}-a");
        let mut args = strings(&["serve", stage, "--worker-id", &id, "--mode", "client"]);
        args.extend(["--model".into(), path(model)]);
        members.push(start_member(&id, member(args), &dir));
    }

    // Health at once, readiness once models are loaded and the router sees every stage.
    for m in &mut members {
        let (name, port) = (m.name.clone(), m.metrics);
        let ready = wait_for(Duration::from_secs(180), || {
            assert!(m.proc.alive(), "{name} exited:\n{}", m.proc.log_text());
            http::get(port, "/readyz").ok().filter(|a| a.status == 200)
        });
        assert!(ready.is_some(), "{name} never became ready on /readyz");
        let health = http::get(port, "/healthz").expect("healthz");
        assert_eq!(
            (health.status, health.body.trim()),
            (200, "ok"),
            "{name} /healthz"
        );
    }

    // Traffic: a good fleet and a fleet asking for a model nobody serves (both `vla-mesh
    // robots`), plus the test's own VAT and bad-request loops.
    let robots = |count: &str, id: &[&str]| {
        let mut args = strings(&[
            "robots",
            "--count",
            count,
            "--rate",
            "4",
            "--duration",
            "600",
        ]);
        args.extend([
            "--model".into(),
            path(&foundry),
            "--connect".into(),
            zenoh.clone(),
        ]);
        args.extend(strings(id));
        args
    };
    let _fleet = Proc::start("robots", &robots("3", &[]), &dir);
    let _lost = Proc::start(
        "robots-unknown",
        &robots("1", &["--model-id", "nosuch"]),
        &dir,
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let stop = Arc::new(AtomicBool::new(false));
    let seen = Arc::new(Mutex::new(BTreeMap::new()));
    spawn_traffic(
        &rt,
        zport,
        &foundry,
        &vat,
        Arc::clone(&stop),
        Arc::clone(&seen),
    );

    // Prometheus, scraping every second, with the shipped rules loaded.
    let pport = free_port();
    let targets = |names: &[&str]| -> String {
        members
            .iter()
            .filter(|m| names.contains(&m.name.as_str()))
            .map(|m| format!("\"127.0.0.1:{}\"", m.metrics))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let config = format!(
        "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n  evaluation_interval: 1s\n\
         rule_files:\n  - \"{rules}/*.yml\"\n\
         scrape_configs:\n\
         \x20 - job_name: vla-mesh-router\n    static_configs:\n      - targets: [{router}]\n\
         \x20 - job_name: vla-mesh-workers\n    static_configs:\n      - targets: [{workers}]\n",
        rules = repo().join("deploy/prometheus/rules").display(),
        router = targets(&["router"]),
        workers = targets(&["vision-a", "llm-a", "flow-a", "vat-a"]),
    );
    let config_path = dir.join("prometheus.yml");
    std::fs::write(&config_path, config).expect("write prometheus.yml");
    let log = std::fs::File::create(dir.join("prometheus.log")).expect("log");
    let _prometheus = Spawned(
        Command::new(&prometheus)
            .arg(format!("--config.file={}", config_path.display()))
            .arg(format!(
                "--storage.tsdb.path={}",
                dir.join("tsdb").display()
            ))
            .arg(format!("--web.listen-address=127.0.0.1:{pport}"))
            .arg("--log.level=warn")
            .stdout(log.try_clone().expect("log"))
            .stderr(log)
            .spawn()
            .expect("spawn prometheus"),
    );
    let up = wait_for(Duration::from_secs(60), || {
        let t = http::targets(pport).ok()?;
        (t.len() == members.len() && t.iter().all(|t| t.health == "up")).then_some(t)
    });
    assert!(
        up.is_some(),
        "not every target up: {:?}",
        http::targets(pport).map(|t| t
            .into_iter()
            .map(|t| format!("{} {} {} {}", t.job, t.url, t.health, t.last_error))
            .collect::<Vec<_>>())
    );
    let scrapes = wait_for(Duration::from_secs(60), || {
        let s = http::query(pport, "min(count_over_time(up[1m]))").ok()?;
        s.first().filter(|s| s.number() >= 12.0).map(|s| s.number())
    });
    assert!(
        scrapes.is_some(),
        "fewer than 12 scrapes of some target in 60 s"
    );

    // Template variables, read live through their own queries (model first: stage uses it).
    let mut vars: Vec<(String, String)> = vec![
        ("__rate_interval".into(), RATE_INTERVAL.into()),
        ("datasource".into(), "prometheus".into()),
    ];
    let mut variable_queries = 0;
    let boards = promql::dashboards();
    for name in ["model", "stage"] {
        let mut values = BTreeSet::new();
        for board in &boards {
            for v in board.variables().into_iter().filter(|v| v["name"] == name) {
                let q = promql::variable_query(v).expect("variable query");
                let (selector, label) = promql::parse_label_values(&q).expect("label_values");
                let selector = promql::substitute(&selector, &vars);
                let got = wait_for(Duration::from_secs(30), || {
                    http::label_values(pport, &label, &selector)
                        .ok()
                        .filter(|v| !v.is_empty())
                })
                .unwrap_or_else(|| panic!("{}: variable {name} ({q}) has no values", board.name()));
                variable_queries += 1;
                values.extend(got);
            }
        }
        let want: &[&str] = if name == "model" {
            &["tiny", "vat_tiny"]
        } else {
            &["vision", "llm", "flow", "vat"]
        };
        for w in want {
            assert!(values.contains(*w), "variable {name} lacks {w}: {values:?}");
        }
        let values: Vec<String> = values.into_iter().collect();
        vars.push((name.to_owned(), promql::all_value(&values)));
    }

    // The workers (f32) export their arithmetic ceiling only where the CPU has the instruction
    // it is measured on; elsewhere the panels that read it are empty, and must still parse.
    let ceiling_here = vla_runtime::arithmetic_ceiling(vla_runtime::Precision::F32, 1).is_ok();
    let needs_ceiling = |expr: &str| expr.contains(FLOP_CEILING);
    // Everything to evaluate, with where it came from.
    let mut pending: Vec<(String, String, Want)> = Vec::new();
    let mut dashboard_targets = 0;
    for board in &boards {
        for (title, refid, expr) in board.exprs() {
            let expr = promql::substitute(&expr, &vars);
            assert!(
                !expr.contains('$'),
                "{}: `{title}` keeps a variable: {expr}",
                board.name()
            );
            let want = if ceiling_here || !needs_ceiling(&expr) {
                Want::Data
            } else {
                Want::Success
            };
            pending.push((format!("{} · {title} · {refid}", board.name()), expr, want));
            dashboard_targets += 1;
        }
    }
    let rules = promql::rules();
    for (group, name, expr, recording) in &rules {
        if *recording {
            pending.push((format!("record {name}"), name.clone(), Want::Data));
        } else {
            pending.push((format!("alert {group}/{name}"), expr.clone(), Want::Success));
        }
    }
    let hpas = promql::hpa_external_metrics();
    let adapter = promql::adapter_rules();
    for rule in &adapter {
        let series = promql::series_query_name(&rule.series_query).expect("seriesQuery name");
        for promql::HpaMetric {
            hpa,
            metric,
            labels,
            ..
        } in hpas.iter().filter(|h| h.metric == rule.name_as)
        {
            // The HPA's selector, with the model id of this test's mesh.
            let matchers: Vec<String> = labels
                .iter()
                .map(|(k, v)| {
                    let v = if k == "model" { "tiny" } else { v.as_str() };
                    format!("{k}=\"{v}\"")
                })
                .collect();
            let expr = rule
                .metrics_query
                .replace("<<.Series>>", &series)
                .replace("<<.LabelMatchers>>", &matchers.join(","))
                .replace("<<.GroupBy>>", "");
            pending.push((format!("adapter {metric} for {hpa}"), expr, Want::Data));
        }
    }
    assert!(
        !adapter.is_empty() && !hpas.is_empty(),
        "no adapter rule or HPA found"
    );
    let total = pending.len();

    // Series appear as traffic reaches every stage: retry what fails, within a bound.
    let deadline = Instant::now() + Duration::from_secs(60);
    let failures = loop {
        let failed: Vec<(String, String, Want, String)> = pending
            .iter()
            .filter_map(|(what, expr, want)| {
                check(pport, expr, *want)
                    .err()
                    .map(|e| (what.clone(), expr.clone(), *want, e))
            })
            .collect();
        if failed.is_empty() || Instant::now() > deadline {
            break failed;
        }
        pending = failed
            .iter()
            .map(|(w, e, k, _)| (w.clone(), e.clone(), *k))
            .collect();
        std::thread::sleep(Duration::from_secs(2));
    };
    assert!(
        failures.is_empty(),
        "{} of {total} expressions failed:\n{}\ntraffic seen: {:?}",
        failures.len(),
        failures
            .iter()
            .map(|(what, expr, _, e)| format!("  {what}\n    {expr}\n    -> {e}"))
            .collect::<Vec<_>>()
            .join("\n"),
        seen.lock().unwrap_or_else(|e| e.into_inner())
    );

    // Every vla_* name the shipped files read is exported by some process right now.
    let mut exported = BTreeSet::new();
    for m in &members {
        let page = http::get(m.metrics, "/metrics").expect("metrics");
        assert_eq!(page.status, 200, "{} /metrics", m.name);
        exported.extend(promql::exported_names(&page.body));
    }
    let mut used = BTreeSet::new();
    let mut recorded_used = BTreeSet::new();
    let mut take = |expr: &str| {
        let (raw, recorded) = promql::metric_names(expr);
        used.extend(raw);
        recorded_used.extend(recorded);
    };
    for board in &boards {
        board.exprs().iter().for_each(|(_, _, e)| take(e));
        board
            .variables()
            .iter()
            .filter_map(|v| promql::variable_query(v))
            .for_each(|q| take(&q));
    }
    rules.iter().for_each(|(_, _, e, _)| take(e));
    for rule in &adapter {
        take(&rule.series_query);
        take(&rule.metrics_query);
        take(&rule.name_matches.replace(['^', '$'], ""));
    }
    let missing: Vec<&String> = used
        .iter()
        .filter(|n| !exported.contains(*n) && (ceiling_here || n.as_str() != FLOP_CEILING))
        .collect();
    assert!(
        missing.is_empty(),
        "metric names used in dashboards/deploy but not exported: {missing:?}"
    );
    let defined: BTreeSet<&String> = rules.iter().filter(|r| r.3).map(|r| &r.1).collect();
    let undefined: Vec<&String> = recorded_used
        .iter()
        .filter(|n| !defined.contains(n))
        .collect();
    assert!(
        undefined.is_empty(),
        "recorded series used but never recorded: {undefined:?}"
    );

    // The bad requests arrived as what they are.
    let outcomes = http::query(pport, "sum by (model, outcome) (vla_router_requests_total)")
        .expect("outcomes");
    let count = |model: &str, outcome: &str| {
        outcomes
            .iter()
            .filter(|s| {
                s.labels.get("model").map(String::as_str).unwrap_or("") == model
                    && s.labels.get("outcome").map(String::as_str) == Some(outcome)
            })
            .map(http::Series::number)
            .sum::<f64>()
    };
    for (model, outcome) in [
        ("tiny", "ok"),
        ("vat_tiny", "ok"),
        ("vat_tiny", "invalid_request"),
        ("", "unknown_model"),
        ("tiny", "deadline_exceeded"),
    ] {
        assert!(
            count(model, outcome) > 0.0,
            "no {outcome} replies counted for model `{model}`: {outcomes:?}"
        );
    }
    stop.store(true, Ordering::Relaxed);
    for m in &mut members {
        assert!(m.proc.alive(), "{} exited during the run", m.name);
    }
    assert!(hub.alive(), "the hub zenohd exited during the run");
    println!(
        "evaluated {total} PromQL expressions through /api/v1/query ({dashboard_targets} dashboard \
         targets, {} recording rules, {} alert rules, {} adapter queries) plus {variable_queries} \
         template-variable queries; {} vla_* names all exported",
        rules.iter().filter(|r| r.3).count(),
        rules.iter().filter(|r| !r.3).count(),
        adapter.len(),
        used.len()
    );
}

#[test]
fn promtool_accepts_the_shipped_config_and_rules_and_their_unit_tests_pass() {
    let Some(promtool) = tool("promtool", "VLA_PROMTOOL") else {
        return;
    };
    let prom = repo().join("deploy/prometheus");
    let rules = promql::files_under(&prom.join("rules"), &[".yml"]);
    let tests = promql::files_under(&prom.join("tests"), &[".yml"]);
    assert!(
        !rules.is_empty() && !tests.is_empty(),
        "no rule files or rule tests"
    );
    let mut runs: Vec<Vec<String>> = vec![vec![
        "check".into(),
        "config".into(),
        prom.join("prometheus.yml").display().to_string(),
    ]];
    runs.push(
        ["check", "rules"]
            .iter()
            .map(|s| s.to_string())
            .chain(rules.iter().map(|p| p.display().to_string()))
            .collect(),
    );
    runs.push(
        ["test", "rules"]
            .iter()
            .map(|s| s.to_string())
            .chain(tests.iter().map(|p| p.display().to_string()))
            .collect(),
    );
    for args in runs {
        let out = Command::new(&promtool)
            .args(&args)
            .current_dir(&prom)
            .output()
            .expect("run promtool");
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        println!("promtool {}:\n{text}", args.join(" "));
        assert!(
            out.status.success(),
            "promtool {} failed:\n{text}",
            args.join(" ")
        );
        assert!(
            text.contains("SUCCESS"),
            "promtool {} said no SUCCESS:\n{text}",
            args.join(" ")
        );
    }
}

#[test]
fn deploy_and_dashboard_files_parse_and_agree_with_each_other() {
    let parsed = static_checks::every_file_parses();
    assert!(
        parsed >= 20,
        "only {parsed} files parsed under deploy/ and dashboards/"
    );
    static_checks::dashboards_follow_the_conventions();
    static_checks::compose_agrees_with_prometheus_and_grafana();
    static_checks::k8s_manifests_agree();
    // zenoh's loader rejects unknown keys, so a typo in a config file fails here, not silently.
    assert!(
        zenoh::Config::from_json5("{ scouting: { multicast: { enabeld: false } } }").is_err(),
        "zenoh accepted an unknown key; the JSON5 checks below would prove less"
    );
    let configs = static_checks::zenoh_configs();
    assert!(configs.len() >= 7, "zenoh configs found: {}", configs.len());
    static_checks::zenoh_configs_are_safe(&configs);
}

// The HTTP client's own tests live here, not in http.rs: tests/mesh.rs includes that file too,
// and its tests would run twice.
#[test]
fn encode_leaves_unreserved_characters_and_escapes_the_rest() {
    assert_eq!(
        http::encode(r#"sum(rate(x{a=~"b|c"}[15s]))"#),
        "sum%28rate%28x%7Ba%3D~%22b%7Cc%22%7D%5B15s%5D%29%29"
    );
}

#[test]
fn chunked_bodies_are_joined_and_plain_ones_cut_at_their_length() {
    let chunked =
        b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n3\r\nabc\r\n2\r\nde\r\n0\r\n\r\n";
    let a = http::parse_response(chunked).unwrap();
    assert_eq!((a.status, a.body.as_str()), (200, "abcde"));
    let plain = b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 9\r\n\r\nnot readyXYZ";
    let a = http::parse_response(plain).unwrap();
    assert_eq!((a.status, a.body.as_str()), (503, "not ready"));
    assert!(
        http::parse_response(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n9\r\nab")
            .is_err()
    );
}
