//! Every PromQL expression the repository ships, read from where it lives: the dashboards'
//! panel targets and template variables, the Prometheus rule file, the prometheus-adapter rule
//! and the autoscaler that uses it; plus Grafana's variable substitution and the metric names
//! an expression reads.
//!
//! In: the files under dashboards/ and deploy/. Out: plain lists of expressions with where they
//! came from, so tests/observability.rs can evaluate each against a live Prometheus.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The repository root (the root package's manifest folder).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Every file under `dir` (recursively) whose name ends with one of `suffixes`, sorted.
pub fn files_under(dir: &Path, suffixes: &[&str]) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                stack.push(path);
            } else if path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| suffixes.iter().any(|s| n.ends_with(s)))
            {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

/// Reads a file, naming it when it cannot.
pub fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// Every YAML document of a file.
pub fn yaml_docs(path: &Path) -> Vec<serde_yaml::Value> {
    use serde::Deserialize;
    let text = read(path);
    serde_yaml::Deserializer::from_str(&text)
        .map(|doc| {
            let mut v = serde_yaml::Value::deserialize(doc)
                .unwrap_or_else(|e| panic!("{} is not valid YAML: {e}", path.display()));
            v.apply_merge()
                .unwrap_or_else(|e| panic!("{}: YAML merge keys: {e}", path.display()));
            v
        })
        .filter(|v| !v.is_null())
        .collect()
}

/// One Grafana dashboard file.
pub struct Dashboard {
    pub path: PathBuf,
    pub json: serde_json::Value,
}

/// The dashboards of dashboards/*.json.
pub fn dashboards() -> Vec<Dashboard> {
    files_under(&repo().join("dashboards"), &[".json"])
        .into_iter()
        .map(|path| {
            let json = serde_json::from_str(&read(&path))
                .unwrap_or_else(|e| panic!("{} is not valid JSON: {e}", path.display()));
            Dashboard { path, json }
        })
        .collect()
}

impl Dashboard {
    /// The file name, for messages.
    pub fn name(&self) -> String {
        self.path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }

    /// Every panel, rows' nested panels (collapsed rows) included.
    pub fn panels(&self) -> Vec<&serde_json::Value> {
        let mut out = Vec::new();
        let mut stack: Vec<&serde_json::Value> = self.json["panels"]
            .as_array()
            .map(|a| a.iter().rev().collect())
            .unwrap_or_default();
        while let Some(p) = stack.pop() {
            out.push(p);
            if let Some(inner) = p["panels"].as_array() {
                stack.extend(inner.iter().rev());
            }
        }
        out
    }

    /// `(panel title, refId, expr)` of every query target.
    pub fn exprs(&self) -> Vec<(String, String, String)> {
        self.panels()
            .into_iter()
            .flat_map(|p| {
                let title = p["title"].as_str().unwrap_or_default().to_owned();
                p["targets"]
                    .as_array()
                    .map(Vec::as_slice)
                    .unwrap_or_default()
                    .iter()
                    .filter_map(move |t| {
                        t["expr"].as_str().map(|e| {
                            (
                                title.clone(),
                                t["refId"].as_str().unwrap_or_default().to_owned(),
                                e.to_owned(),
                            )
                        })
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    /// The template variables.
    pub fn variables(&self) -> Vec<&serde_json::Value> {
        self.json["templating"]["list"]
            .as_array()
            .map(|a| a.iter().collect())
            .unwrap_or_default()
    }
}

/// The query of a `query` variable (string form or Grafana 10's object form).
pub fn variable_query(var: &serde_json::Value) -> Option<String> {
    var["query"]
        .as_str()
        .or_else(|| var["query"]["query"].as_str())
        .map(str::to_owned)
}

/// `label_values(SELECTOR, LABEL)` split into its selector and label.
pub fn parse_label_values(query: &str) -> Option<(String, String)> {
    let inner = query
        .trim()
        .strip_prefix("label_values(")?
        .strip_suffix(')')?;
    let (selector, label) = inner.rsplit_once(',')?;
    Some((selector.trim().to_owned(), label.trim().to_owned()))
}

/// Grafana's substitution: `$name`, `${name}` and `[[name]]` replaced by their values, longest
/// names first so `$model` never eats `$models`.
pub fn substitute(expr: &str, vars: &[(String, String)]) -> String {
    let mut vars: Vec<&(String, String)> = vars.iter().collect();
    vars.sort_by_key(|(name, _)| std::cmp::Reverse(name.len()));
    let mut out = expr.to_owned();
    for (name, value) in vars {
        out = out
            .replace(&format!("${{{name}}}"), value)
            .replace(&format!("[[{name}]]"), value)
            .replace(&format!("${name}"), value);
    }
    out
}

/// Grafana's "All" value of a multi-value variable for Prometheus: `(a|b|c)`, regex-escaped.
pub fn all_value(values: &[String]) -> String {
    let escaped: Vec<String> = values
        .iter()
        .map(|v| {
            v.chars()
                .flat_map(|c| {
                    let special = r"\.+*?()|[]{}^$".contains(c);
                    special
                        .then_some('\\')
                        .into_iter()
                        .chain(std::iter::once(c))
                })
                .collect()
        })
        .collect();
    format!("({})", escaped.join("|"))
}

/// The identifiers of an expression that name `vla_*` metrics, and those that name recorded
/// series (`level:metric:operation`, which contain a colon). Label values (inside quotes) and
/// adapter template fields (`<<.Series>>`) are skipped.
pub fn metric_names(expr: &str) -> (BTreeSet<String>, BTreeSet<String>) {
    let (mut raw, mut recorded) = (BTreeSet::new(), BTreeSet::new());
    let mut in_quote: Option<char> = None;
    let mut word = String::new();
    let mut flush = |word: &mut String| {
        if word.contains(':') && word.contains("vla_") {
            recorded.insert(word.clone());
        } else if word.starts_with("vla_") {
            raw.insert(word.clone());
        }
        word.clear();
    };
    for c in expr.chars() {
        if let Some(q) = in_quote {
            if c == q {
                in_quote = None;
            }
            continue;
        }
        if c == '"' || c == '\'' || c == '`' {
            flush(&mut word);
            in_quote = Some(c);
        } else if c.is_ascii_alphanumeric() || c == '_' || c == ':' {
            word.push(c);
        } else {
            flush(&mut word);
        }
    }
    flush(&mut word);
    (raw, recorded)
}

/// The rule file's rules: `(group, record or alert name, expr, is_recording)`.
pub fn rules() -> Vec<(String, String, String, bool)> {
    let mut out = Vec::new();
    for path in files_under(&repo().join("deploy/prometheus/rules"), &[".yml", ".yaml"]) {
        for doc in yaml_docs(&path) {
            for group in doc["groups"].as_sequence().into_iter().flatten() {
                let gname = group["name"].as_str().unwrap_or_default().to_owned();
                for rule in group["rules"].as_sequence().into_iter().flatten() {
                    let expr = rule["expr"].as_str().unwrap_or_default().trim().to_owned();
                    if let Some(record) = rule["record"].as_str() {
                        out.push((gname.clone(), record.to_owned(), expr, true));
                    } else if let Some(alert) = rule["alert"].as_str() {
                        out.push((gname.clone(), alert.to_owned(), expr, false));
                    }
                }
            }
        }
    }
    out
}

/// One prometheus-adapter external rule.
pub struct AdapterRule {
    pub series_query: String,
    pub metrics_query: String,
    pub name_matches: String,
    pub name_as: String,
}

/// The external rules of deploy/k8s/prometheus-adapter.yaml (its `config.yaml` key).
pub fn adapter_rules() -> Vec<AdapterRule> {
    let path = repo().join("deploy/k8s/prometheus-adapter.yaml");
    let mut out = Vec::new();
    for doc in yaml_docs(&path) {
        let Some(config) = doc["data"]["config.yaml"].as_str() else {
            continue;
        };
        let config: serde_yaml::Value = serde_yaml::from_str(config)
            .unwrap_or_else(|e| panic!("{}: config.yaml is not YAML: {e}", path.display()));
        for rule in config["externalRules"].as_sequence().into_iter().flatten() {
            let text = |v: &serde_yaml::Value| v.as_str().unwrap_or_default().trim().to_owned();
            out.push(AdapterRule {
                series_query: text(&rule["seriesQuery"]),
                metrics_query: text(&rule["metricsQuery"]),
                name_matches: text(&rule["name"]["matches"]),
                name_as: text(&rule["name"]["as"]),
            });
        }
    }
    out
}

/// The metric name of an adapter `seriesQuery` (`{__name__="x",...}` or `x{...}`).
pub fn series_query_name(query: &str) -> Option<String> {
    if let Some(rest) = query.split("__name__=\"").nth(1) {
        return rest.split('"').next().map(str::to_owned);
    }
    let name: String = query
        .chars()
        .take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == ':')
        .collect();
    (!name.is_empty()).then_some(name)
}

/// One External metric of a HorizontalPodAutoscaler.
pub struct HpaMetric {
    /// The autoscaler's name.
    pub hpa: String,
    /// The Deployment it scales.
    pub target: String,
    /// The external metric's name.
    pub metric: String,
    /// Its selector's matchLabels.
    pub labels: Vec<(String, String)>,
}

/// Every External metric of every HorizontalPodAutoscaler under deploy/k8s.
pub fn hpa_external_metrics() -> Vec<HpaMetric> {
    let mut out = Vec::new();
    for path in files_under(&repo().join("deploy/k8s"), &[".yaml", ".yml"]) {
        for doc in yaml_docs(&path) {
            if doc["kind"].as_str() != Some("HorizontalPodAutoscaler") {
                continue;
            }
            let name = doc["metadata"]["name"]
                .as_str()
                .unwrap_or_default()
                .to_owned();
            let target = doc["spec"]["scaleTargetRef"]["name"]
                .as_str()
                .unwrap_or_default()
                .to_owned();
            for metric in doc["spec"]["metrics"].as_sequence().into_iter().flatten() {
                if metric["type"].as_str() != Some("External") {
                    continue;
                }
                let m = &metric["external"]["metric"];
                let labels = m["selector"]["matchLabels"]
                    .as_mapping()
                    .map(|map| {
                        map.iter()
                            .map(|(k, v)| {
                                (
                                    k.as_str().unwrap_or_default().to_owned(),
                                    v.as_str().unwrap_or_default().to_owned(),
                                )
                            })
                            .collect()
                    })
                    .unwrap_or_default();
                out.push(HpaMetric {
                    hpa: name.clone(),
                    target: target.clone(),
                    metric: m["name"].as_str().unwrap_or_default().to_owned(),
                    labels,
                });
            }
        }
    }
    out
}

/// Metric names of a Prometheus text-format page: sample names and `# TYPE` family names.
pub fn exported_names(page: &str) -> BTreeSet<String> {
    let mut names = BTreeSet::new();
    for line in page.lines() {
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            if let Some(name) = rest.split_whitespace().next() {
                names.insert(name.to_owned());
            }
        } else if !line.starts_with('#') && !line.trim().is_empty() {
            let end = line.find(['{', ' ']).unwrap_or(line.len());
            names.insert(line[..end].to_owned());
        }
    }
    names
}

#[test]
fn metric_names_skip_label_values_and_split_recorded_series() {
    let (raw, recorded) = metric_names(
        r#"sum by (le) (rate(vla_a_bucket{model=~"vla_not_a_metric"}[5m])) / model:vla_b:rate1m"#,
    );
    assert_eq!(raw.into_iter().collect::<Vec<_>>(), ["vla_a_bucket"]);
    assert_eq!(
        recorded.into_iter().collect::<Vec<_>>(),
        ["model:vla_b:rate1m"]
    );
}

#[test]
fn substitution_covers_every_grafana_syntax_and_all_values_are_escaped_regexes() {
    let vars = vec![
        (
            "model".to_owned(),
            all_value(&["a.b".to_owned(), "c".to_owned()]),
        ),
        ("__rate_interval".to_owned(), "15s".to_owned()),
    ];
    assert_eq!(
        substitute(
            r#"x{m=~"$model",n=~"${model}",o=~"[[model]]"}[$__rate_interval]"#,
            &vars
        ),
        r#"x{m=~"(a\.b|c)",n=~"(a\.b|c)",o=~"(a\.b|c)"}[15s]"#
    );
    assert_eq!(
        parse_label_values(r#"label_values(up{job="x"}, model)"#),
        Some((r#"up{job="x"}"#.to_owned(), "model".to_owned()))
    );
}
