//! Checks of the shipped dashboards and deploy files that need no running process: they parse,
//! they follow the conventions Grafana and Prometheus need, and the files that refer to each
//! other agree (ports, names, mounted paths, model ids).
//!
//! In: dashboards/ and deploy/. Out: panics naming the file and the field that is wrong.

use std::collections::{BTreeMap, BTreeSet};

use super::promql::{self, files_under, read, repo, yaml_docs};

/// Every YAML, JSON and JSON5 file under deploy/ and dashboards/ parses; returns how many.
pub fn every_file_parses() -> usize {
    let mut count = 0;
    for dir in ["deploy", "dashboards"] {
        let root = repo().join(dir);
        for path in files_under(&root, &[".yml", ".yaml"]) {
            assert!(!yaml_docs(&path).is_empty(), "{} is empty", path.display());
            count += 1;
        }
        for path in files_under(&root, &[".json", ".json.example"]) {
            serde_json::from_str::<serde_json::Value>(&read(&path))
                .unwrap_or_else(|e| panic!("{} is not valid JSON: {e}", path.display()));
            count += 1;
        }
        for path in files_under(&root, &[".json5"]) {
            zenoh::Config::from_file(&path)
                .unwrap_or_else(|e| panic!("{} is not a zenoh config: {e}", path.display()));
            count += 1;
        }
    }
    count
}

/// The dashboards follow the conventions: a datasource variable used everywhere, model (and
/// stage) variables from label_values, `$__rate_interval` in every range, unique ids, no
/// overlapping panels, stage rows in request-flow order.
pub fn dashboards_follow_the_conventions() {
    let boards = promql::dashboards();
    assert!(boards.len() >= 2, "expected the fleet and stage dashboards");
    let mut uids = BTreeSet::new();
    for board in &boards {
        let name = board.name();
        let j = &board.json;
        let schema = j["schemaVersion"].as_u64().unwrap_or(0);
        assert!(
            (36..=41).contains(&schema),
            "{name}: schemaVersion {schema}"
        );
        let uid = j["uid"].as_str().unwrap_or_default();
        assert!(!uid.is_empty() && uid.len() <= 40, "{name}: uid `{uid}`");
        assert!(uids.insert(uid.to_owned()), "{name}: uid {uid} used twice");
        assert!(
            j["id"].is_null(),
            "{name}: id must be null to import anywhere"
        );
        assert!(
            j["title"].as_str().is_some_and(|t| !t.is_empty()),
            "{name}: no title"
        );

        let vars = board.variables();
        let var = |n: &str| vars.iter().find(|v| v["name"] == n).copied();
        let ds = var("datasource").unwrap_or_else(|| panic!("{name}: no datasource variable"));
        assert_eq!(ds["type"], "datasource", "{name}: datasource variable type");
        assert_eq!(
            ds["query"], "prometheus",
            "{name}: datasource variable query"
        );
        let model = var("model").unwrap_or_else(|| panic!("{name}: no model variable"));
        for v in vars.iter().filter(|v| v["type"] == "query") {
            let vname = v["name"].as_str().unwrap_or_default();
            assert_eq!(
                v["datasource"]["uid"], "${datasource}",
                "{name}: variable {vname}"
            );
            let q = promql::variable_query(v).unwrap_or_default();
            assert!(
                promql::parse_label_values(&q).is_some(),
                "{name}: variable {vname} is not label_values(...): `{q}`"
            );
        }
        let (_, label) =
            promql::parse_label_values(&promql::variable_query(model).unwrap_or_default())
                .unwrap_or_default();
        assert_eq!(label, "model", "{name}: model variable reads label {label}");

        let mut ids = BTreeSet::new();
        let mut boxes: Vec<(String, [i64; 4])> = Vec::new();
        for panel in board.panels() {
            let title = panel["title"].as_str().unwrap_or_default();
            let id = panel["id"]
                .as_u64()
                .unwrap_or_else(|| panic!("{name}: `{title}` has no id"));
            assert!(ids.insert(id), "{name}: panel id {id} used twice");
            let g = &panel["gridPos"];
            let pos = ["x", "y", "w", "h"].map(|k| g[k].as_i64().unwrap_or(-1));
            assert!(
                pos.iter().all(|v| *v >= 0) && pos[0] + pos[2] <= 24,
                "{name}: `{title}` gridPos {g}"
            );
            for (other, o) in &boxes {
                let overlap = pos[0] < o[0] + o[2]
                    && o[0] < pos[0] + pos[2]
                    && pos[1] < o[1] + o[3]
                    && o[1] < pos[1] + pos[3];
                assert!(!overlap, "{name}: `{title}` overlaps `{other}`");
            }
            boxes.push((title.to_owned(), pos));
            if panel["type"] == "row" {
                continue;
            }
            assert_eq!(
                panel["datasource"]["uid"], "${datasource}",
                "{name}: `{title}` datasource"
            );
            let targets = panel["targets"]
                .as_array()
                .map(Vec::as_slice)
                .unwrap_or_default();
            assert!(!targets.is_empty(), "{name}: `{title}` has no query");
            for t in targets {
                assert_eq!(
                    t["datasource"]["uid"], "${datasource}",
                    "{name}: `{title}` target"
                );
                let expr = t["expr"].as_str().unwrap_or_default();
                for range in expr.split('[').skip(1) {
                    let window = range.split(']').next().unwrap_or_default();
                    assert_eq!(
                        window, "$__rate_interval",
                        "{name}: `{title}` uses a fixed window in `{expr}`"
                    );
                }
            }
        }
    }

    // The stage dashboard: one row per stage, in request-flow order.
    let stages = boards
        .iter()
        .find(|b| b.json["uid"] == "vla-mesh-stages")
        .expect("the stages dashboard (uid vla-mesh-stages)");
    let rows: Vec<(i64, String)> = stages
        .panels()
        .into_iter()
        .filter(|p| p["type"] == "row")
        .map(|p| {
            (
                p["gridPos"]["y"].as_i64().unwrap_or(0),
                p["title"].as_str().unwrap_or_default().to_owned(),
            )
        })
        .collect();
    let position = |stage: &str| {
        rows.iter()
            .find(|(_, t)| t.contains(&format!("· {stage} (")))
            .map(|(y, _)| *y)
            .unwrap_or_else(|| panic!("stages dashboard: no row for {stage} in {rows:?}"))
    };
    let order: Vec<i64> = ["vision", "llm", "flow", "vat"].map(position).to_vec();
    assert!(
        order.windows(2).all(|w| w[0] < w[1]),
        "stage rows out of request-flow order: {rows:?}"
    );
}

fn text(v: &serde_yaml::Value) -> String {
    match v {
        serde_yaml::Value::String(s) => s.clone(),
        serde_yaml::Value::Number(n) => n.to_string(),
        serde_yaml::Value::Bool(b) => b.to_string(),
        _ => String::new(),
    }
}

fn strings(v: &serde_yaml::Value) -> Vec<String> {
    v.as_sequence().into_iter().flatten().map(text).collect()
}

/// The value after `flag` in an argument list.
fn flag<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

/// The compose file brings up what the README says, and its pieces agree with prometheus.yml
/// and the Grafana provisioning.
pub fn compose_agrees_with_prometheus_and_grafana() {
    let deploy = repo().join("deploy");
    let compose = yaml_docs(&deploy.join("compose.yaml")).remove(0);
    let services = compose["services"].as_mapping().expect("compose services");
    let service = |n: &str| {
        services
            .get(n)
            .unwrap_or_else(|| panic!("compose.yaml has no `{n}` service"))
    };
    for name in [
        "zenohd",
        "router",
        "vision",
        "llm",
        "flow",
        "prometheus",
        "grafana",
    ] {
        service(name);
    }
    assert_eq!(
        text(&service("llm")["deploy"]["replicas"]),
        "2",
        "two LLM replicas"
    );
    for name in ["router", "vision", "llm", "flow"] {
        let args = strings(&service(name)["command"]);
        assert_eq!(
            args.get(..2),
            Some(&["vla-mesh".to_owned(), "serve".to_owned()][..])
        );
        assert_eq!(
            args.get(2).map(String::as_str),
            Some(name),
            "{name} serves its own stage"
        );
        assert_eq!(
            flag(&args, "--metrics-listen"),
            Some("0.0.0.0:9400"),
            "{name}"
        );
        assert_eq!(flag(&args, "--connect"), Some("tcp/zenohd:7447"), "{name}");
        // Workers are clients of the hub, the router its one peer (member.json5 says why).
        let want = if name == "router" {
            Some("peer")
        } else {
            Some("client")
        };
        assert_eq!(flag(&args, "--mode"), want, "{name}: zenoh mode");
    }
    // One /dev/shm and unlimited lockable memory for every mesh process, or zenoh's shared
    // memory between them stays off (services/cli/src/shared_memory.rs).
    assert_eq!(text(&service("zenohd")["ipc"]), "shareable", "zenohd ipc");
    for (name, svc) in services {
        let name = text(name);
        // The one-shot `models` service opens no zenoh session.
        if text(&svc["image"]) != "vla-mesh:latest" || name == "models" {
            continue;
        }
        if name != "zenohd" {
            assert_eq!(text(&svc["ipc"]), "service:zenohd", "{name}: ipc");
        }
        for bound in ["soft", "hard"] {
            assert_eq!(
                text(&svc["ulimits"]["memlock"][bound]),
                "-1",
                "{name}: memlock {bound} limit"
            );
        }
    }
    let zenohd = strings(&service("zenohd")["command"]);
    let hub = flag(&zenohd, "--config").expect("zenohd --config");
    assert!(
        hub.starts_with("/etc/vla-mesh/zenoh/"),
        "zenohd config {hub}"
    );
    let file = hub.trim_start_matches("/etc/vla-mesh/zenoh/");
    assert!(
        deploy.join("zenoh").join(file).is_file(),
        "deploy/zenoh/{file}"
    );

    // Every bind-mounted host path exists, relative to deploy/.
    for (name, svc) in services {
        for volume in strings(&svc["volumes"]) {
            let host = volume.split(':').next().unwrap_or_default();
            if host.starts_with('.') {
                assert!(
                    deploy.join(host).exists(),
                    "{}: mount {host} missing",
                    text(name)
                );
            }
        }
    }

    // Prometheus scrapes the router and every worker service on the port they listen on.
    let prom = yaml_docs(&deploy.join("prometheus/prometheus.yml")).remove(0);
    let jobs = prom["scrape_configs"]
        .as_sequence()
        .expect("scrape_configs");
    let job = |n: &str| {
        jobs.iter()
            .find(|j| j["job_name"].as_str() == Some(n))
            .unwrap_or_else(|| panic!("prometheus.yml has no job {n}"))
    };
    let router_targets: Vec<String> = job("vla-mesh-router")["static_configs"]
        .as_sequence()
        .into_iter()
        .flatten()
        .flat_map(|c| strings(&c["targets"]))
        .collect();
    assert!(
        router_targets.contains(&"router:9400".to_owned()),
        "{router_targets:?}"
    );
    let dns = &job("vla-mesh-workers")["dns_sd_configs"][0];
    assert_eq!(text(&dns["port"]), "9400");
    let names: BTreeSet<String> = strings(&dns["names"]).into_iter().collect();
    for stage in ["vision", "llm", "flow"] {
        assert!(
            names.contains(stage),
            "workers job misses {stage}: {names:?}"
        );
    }

    // Grafana: the datasource points at the prometheus service; the dashboards provider reads
    // the folder compose mounts dashboards/ on.
    let ds = yaml_docs(&deploy.join("grafana/provisioning/datasources/prometheus.yaml")).remove(0);
    let source = &ds["datasources"][0];
    assert_eq!(text(&source["type"]), "prometheus");
    assert_eq!(text(&source["url"]), "http://prometheus:9090");
    let provider =
        yaml_docs(&deploy.join("grafana/provisioning/dashboards/vla-mesh.yaml")).remove(0);
    let path = text(&provider["providers"][0]["options"]["path"]);
    let mounts = strings(&service("grafana")["volumes"]);
    assert!(
        mounts
            .iter()
            .any(|m| m.starts_with("../dashboards:") && m.contains(&path)),
        "grafana mounts {mounts:?}, provider reads {path}"
    );
}

/// The zenoh files: multicast scouting off everywhere, a lease of at most 5 s, the mode each
/// file is for.
pub fn zenoh_configs_are_safe(configs: &[(String, zenoh::Config)]) {
    for (name, config) in configs {
        let get = |key: &str| config.get_json(key).unwrap_or_default();
        assert_eq!(
            get("scouting/multicast/enabled"),
            "false",
            "{name}: multicast scouting"
        );
        let lease: u64 = get("transport/link/tx/lease").parse().unwrap_or(u64::MAX);
        assert!(
            lease <= 5000,
            "{name}: lease {lease} ms is too long to notice loss quickly"
        );
        let mode = get("mode");
        let want = if name.contains("client") || name.contains("member") {
            "\"client\""
        } else {
            "\"router\""
        };
        assert_eq!(mode, want, "{name}: mode");
    }
}

/// Every zenoh config shipped: deploy/zenoh/*.json5 and the JSON5 values of the k8s ConfigMap.
pub fn zenoh_configs() -> Vec<(String, zenoh::Config)> {
    let mut out = Vec::new();
    for path in files_under(&repo().join("deploy/zenoh"), &[".json5"]) {
        let config =
            zenoh::Config::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        out.push((path.display().to_string(), config));
    }
    for doc in yaml_docs(&repo().join("deploy/k8s/configmap-zenoh.yaml")) {
        for (key, value) in doc["data"].as_mapping().into_iter().flatten() {
            let key = text(key);
            let config = zenoh::Config::from_json5(&text(value))
                .unwrap_or_else(|e| panic!("configmap-zenoh.yaml {key}: {e}"));
            out.push((format!("configmap-zenoh.yaml:{key}"), config));
        }
    }
    out
}

/// The Kubernetes manifests agree with each other: each stage a Deployment with replicas,
/// resource requests, probes on the metrics port, the port Prometheus is told about and a
/// Service for it; the router serves the model ids the workers announce; the HPA scales the LLM
/// Deployment on a metric the adapter serves.
pub fn k8s_manifests_agree() {
    let dir = repo().join("deploy/k8s");
    let mut deployments = BTreeMap::new();
    let mut services = Vec::new();
    for path in files_under(&dir, &[".yaml"]) {
        for doc in yaml_docs(&path) {
            assert!(
                doc["apiVersion"].as_str().is_some() && doc["kind"].as_str().is_some(),
                "{}: a document without apiVersion/kind",
                path.display()
            );
            match doc["kind"].as_str() {
                Some("Deployment") => {
                    deployments.insert(text(&doc["metadata"]["name"]), doc);
                }
                Some("Service") => services.push(doc),
                _ => {}
            }
        }
    }
    let kustomization = yaml_docs(&dir.join("kustomization.yaml")).remove(0);
    for file in strings(&kustomization["resources"]) {
        assert!(
            dir.join(&file).is_file(),
            "kustomization lists missing {file}"
        );
    }

    let mut worker_models = BTreeSet::new();
    let mut router_models = BTreeSet::new();
    for stage in ["router", "vision", "llm", "flow", "vat"] {
        let name = format!("vla-mesh-{stage}");
        let d = deployments
            .get(&name)
            .unwrap_or_else(|| panic!("no Deployment {name}"));
        assert!(
            d["spec"]["replicas"].as_u64().is_some_and(|r| r >= 1),
            "{name}: replicas"
        );
        let pod = &d["spec"]["template"];
        let c = &pod["spec"]["containers"][0];
        let args = strings(&c["args"]);
        assert_eq!(
            args.get(..2),
            Some(&["serve".to_owned(), stage.to_owned()][..]),
            "{name}"
        );
        let listen = flag(&args, "--metrics-listen")
            .unwrap_or_else(|| panic!("{name}: no --metrics-listen"));
        let port = listen.rsplit(':').next().unwrap_or_default().to_owned();
        assert_eq!(
            text(&pod["metadata"]["annotations"]["vla-mesh.io/metrics-port"]),
            port,
            "{name}: annotation vs --metrics-listen"
        );
        let ports = c["ports"].as_sequence().into_iter().flatten();
        assert!(
            ports
                .clone()
                .any(|p| text(&p["name"]) == "metrics" && text(&p["containerPort"]) == port),
            "{name}: no containerPort `metrics` {port}"
        );
        for probe in ["readinessProbe", "livenessProbe"] {
            assert_eq!(
                text(&c[probe]["httpGet"]["port"]),
                "metrics",
                "{name}: {probe}"
            );
        }
        assert_eq!(
            text(&c["readinessProbe"]["httpGet"]["path"]),
            "/readyz",
            "{name}"
        );
        for resource in ["cpu", "memory"] {
            assert!(
                !text(&c["resources"]["requests"][resource]).is_empty(),
                "{name}: no {resource} request"
            );
        }
        let labels = &pod["metadata"]["labels"];
        assert!(
            services.iter().any(|s| {
                let sel = &s["spec"]["selector"];
                text(&sel["app.kubernetes.io/component"]) == stage
                    && text(&labels["app.kubernetes.io/component"]) == stage
                    && s["spec"]["ports"]
                        .as_sequence()
                        .into_iter()
                        .flatten()
                        .any(|p| text(&p["name"]) == "metrics")
            }),
            "{name}: no metrics Service selecting it"
        );
        if stage == "router" {
            assert_eq!(
                flag(&args, "--mode"),
                Some("peer"),
                "{name}: the router is the hub's one peer"
            );
            for spec in args.iter().skip(1).zip(args.iter().skip(2)) {
                if spec.0 == "--model" {
                    router_models.insert(spec.1.split('=').next().unwrap_or_default().to_owned());
                }
            }
        } else {
            worker_models.insert(flag(&args, "--model-id").unwrap_or_default().to_owned());
            assert_eq!(
                flag(&args, "--mode"),
                Some("client"),
                "{name}: workers are zenoh clients"
            );
        }
    }
    assert_eq!(
        router_models, worker_models,
        "router serves what the workers announce"
    );

    let adapter: BTreeSet<String> = promql::adapter_rules()
        .into_iter()
        .map(|r| r.name_as)
        .collect();
    let hpas = promql::hpa_external_metrics();
    assert!(!hpas.is_empty(), "no HPA with an External metric");
    for promql::HpaMetric {
        hpa,
        target,
        metric,
        labels,
    } in hpas
    {
        assert_eq!(target, "vla-mesh-llm", "{hpa} scales {target}");
        assert!(
            deployments.contains_key(&target),
            "{hpa}: no Deployment {target}"
        );
        assert!(
            adapter.contains(&metric),
            "{hpa}: {metric} is not served by the adapter {adapter:?}"
        );
        assert!(
            labels.iter().any(|(k, v)| k == "stage" && v == "llm"),
            "{hpa}: selector {labels:?} does not pick the llm stage"
        );
    }
}
