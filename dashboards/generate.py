#!/usr/bin/env python3
"""Writes the vla-mesh Grafana dashboards (fleet-overview.json, stages.json) beside this file.

The JSON files are what Grafana imports and what tests/observability.rs checks against a real
Prometheus scraping a real mesh; this script is their source, so that every panel of every stage
row is built the same way. Edit here, run `python3 dashboards/generate.py`, commit both.

Metric names and labels follow the metrics contract (vla_router_*, vla_worker_*; labels model,
stage, outcome, reason). Every panel and template variable uses the `datasource` variable, and
every rate window is `$__rate_interval`.
"""

import json
import os

DS = {"type": "prometheus", "uid": "${datasource}"}
RI = "$__rate_interval"
# Stages in request-flow order: Foundry-VLA's three stages, then VAT's one fused stage.
STAGES = [
    ("vision", "Foundry-VLA · vision (images → image tokens)"),
    ("llm", "Foundry-VLA · llm (prompt + image tokens → action conditioning)"),
    ("flow", "Foundry-VLA · flow (conditioning → action chunk)"),
    ("vat", "VAT · vat (images + task → action chunk, one fused stage)"),
]


class Layout:
    """Hands out panel ids and grid positions, row by row, 24 columns wide."""

    def __init__(self):
        self.next_id = 1
        self.y = 0
        self.x = 0
        self.row_h = 0
        self.panels = []

    def _id(self):
        pid = self.next_id
        self.next_id += 1
        return pid

    def row(self, title):
        self.newline()
        self.panels.append(
            {
                "type": "row",
                "title": title,
                "id": self._id(),
                "collapsed": False,
                "gridPos": {"h": 1, "w": 24, "x": 0, "y": self.y},
                "panels": [],
            }
        )
        self.y += 1

    def newline(self):
        if self.x:
            self.y += self.row_h
            self.x = 0
            self.row_h = 0

    def add(self, panel, w, h):
        if self.x + w > 24:
            self.newline()
        panel["id"] = self._id()
        panel["gridPos"] = {"h": h, "w": w, "x": self.x, "y": self.y}
        self.panels.append(panel)
        self.x += w
        self.row_h = max(self.row_h, h)


def target(expr, legend, ref, instant=False):
    t = {
        "datasource": DS,
        "editorMode": "code",
        "expr": expr,
        "legendFormat": legend,
        "range": not instant,
        "instant": instant,
        "refId": ref,
    }
    if instant:
        t["format"] = "table"
    return t


def targets(pairs, instant=False):
    return [target(e, l, chr(ord("A") + i), instant) for i, (e, l) in enumerate(pairs)]


def timeseries(title, description, unit, pairs, stack=False, min_zero=True):
    custom = {
        "drawStyle": "line",
        "lineWidth": 1,
        "fillOpacity": 10,
        "showPoints": "never",
        "spanNulls": False,
        "stacking": {"mode": "normal" if stack else "none", "group": "A"},
    }
    defaults = {"unit": unit, "custom": custom, "color": {"mode": "palette-classic"}}
    if min_zero:
        defaults["min"] = 0
    return {
        "type": "timeseries",
        "title": title,
        "description": description,
        "datasource": DS,
        "fieldConfig": {"defaults": defaults, "overrides": []},
        "options": {
            "legend": {"displayMode": "list", "placement": "bottom", "showLegend": True},
            "tooltip": {"mode": "multi", "sort": "desc"},
        },
        "targets": targets(pairs),
    }


def stat(title, description, unit, pairs, thresholds=None, decimals=None):
    steps = thresholds or [{"color": "green", "value": None}]
    defaults = {
        "unit": unit,
        "color": {"mode": "thresholds"},
        "thresholds": {"mode": "absolute", "steps": steps},
    }
    if decimals is not None:
        defaults["decimals"] = decimals
    return {
        "type": "stat",
        "title": title,
        "description": description,
        "datasource": DS,
        "fieldConfig": {"defaults": defaults, "overrides": []},
        "options": {
            "reduceOptions": {"calcs": ["lastNotNull"], "fields": "", "values": False},
            "colorMode": "value",
            "graphMode": "area",
            "justifyMode": "auto",
            "orientation": "auto",
            "textMode": "auto",
        },
        "targets": targets(pairs),
    }


def table(title, description, pairs):
    return {
        "type": "table",
        "title": title,
        "description": description,
        "datasource": DS,
        "fieldConfig": {"defaults": {}, "overrides": []},
        "options": {"showHeader": True, "cellHeight": "sm"},
        "transformations": [
            {
                "id": "organize",
                "options": {"excludeByName": {"Time": True, "Value": True}},
            }
        ],
        "targets": targets(pairs, instant=True),
    }


def datasource_var():
    return {
        "name": "datasource",
        "label": "Data source",
        "type": "datasource",
        "query": "prometheus",
        "current": {},
        "hide": 0,
        "includeAll": False,
        "multi": False,
        "options": [],
        "refresh": 1,
        "regex": "",
    }


def query_var(name, label, query):
    return {
        "name": name,
        "label": label,
        "type": "query",
        "datasource": DS,
        "definition": query,
        "query": {"query": query, "refId": "PrometheusVariableQueryEditor-VariableQuery"},
        "current": {"selected": True, "text": ["All"], "value": ["$__all"]},
        "hide": 0,
        "includeAll": True,
        "multi": True,
        "options": [],
        "refresh": 2,
        "regex": "",
        "sort": 1,
    }


MODEL_VAR = query_var("model", "Model", "label_values(vla_router_stage_live_replicas, model)")
STAGE_VAR = query_var(
    "stage", "Stage", 'label_values(vla_router_stage_live_replicas{model=~"$model"}, stage)'
)


def dashboard(uid, title, description, variables, panels):
    return {
        "__inputs": [],
        "__requires": [
            {"type": "grafana", "id": "grafana", "name": "Grafana", "version": "10.4.0"},
            {"type": "datasource", "id": "prometheus", "name": "Prometheus", "version": "1.0.0"},
        ],
        "annotations": {
            "list": [
                {
                    "builtIn": 1,
                    "datasource": {"type": "grafana", "uid": "-- Grafana --"},
                    "enable": True,
                    "hide": True,
                    "iconColor": "rgba(0, 211, 255, 1)",
                    "name": "Annotations & Alerts",
                    "type": "dashboard",
                }
            ]
        },
        "description": description,
        "editable": True,
        "fiscalYearStartMonth": 0,
        "graphTooltip": 1,
        "id": None,
        "links": [
            {
                "type": "dashboards",
                "tags": ["vla-mesh"],
                "asDropdown": False,
                "title": "vla-mesh",
                "includeVars": True,
                "keepTime": True,
            }
        ],
        "panels": panels,
        "refresh": "10s",
        "schemaVersion": 39,
        "tags": ["vla-mesh"],
        "templating": {"list": variables},
        "time": {"from": "now-30m", "to": "now"},
        "timepicker": {},
        "timezone": "browser",
        "title": title,
        "uid": uid,
        "version": 1,
        "weekStart": "",
    }


def q(quantile, metric, sel, by):
    group = ", ".join(by + ["le"])
    return f"histogram_quantile({quantile}, sum by ({group}) (rate({metric}_bucket{{{sel}}}[{RI}])))"


def mean(metric, sel, by=""):
    group = f" by ({by})" if by else ""
    return (
        f"sum{group} (rate({metric}_sum{{{sel}}}[{RI}]))"
        f" / sum{group} (rate({metric}_count{{{sel}}}[{RI}]))"
    )


def fleet():
    m = 'model=~"$model"'
    lay = Layout()
    lay.row("Fleet: what the robots see")
    lay.add(
        stat(
            "Replies / s",
            "Replies the router sent per second, every outcome.",
            "reqps",
            [(f"sum(rate(vla_router_requests_total{{{m}}}[{RI}]))", "replies/s")],
        ),
        4,
        5,
    )
    lay.add(
        stat(
            "Error ratio",
            "Share of replies that were typed errors (any outcome but ok).",
            "percentunit",
            [
                (
                    f'sum(rate(vla_router_requests_total{{{m},outcome!="ok"}}[{RI}]))'
                    f" / clamp_min(sum(rate(vla_router_requests_total{{{m}}}[{RI}])), 1e-9)",
                    "errors",
                )
            ],
            thresholds=[
                {"color": "green", "value": None},
                {"color": "orange", "value": 0.01},
                {"color": "red", "value": 0.05},
            ],
        ),
        4,
        5,
    )
    lay.add(
        stat(
            "p99 end-to-end latency",
            "Arrival at the router to reply, 99th percentile over all selected models.",
            "s",
            [(q(0.99, "vla_router_request_duration_seconds", m, []), "p99")],
            thresholds=[
                {"color": "green", "value": None},
                {"color": "orange", "value": 0.25},
                {"color": "red", "value": 1},
            ],
        ),
        4,
        5,
    )
    lay.add(
        stat(
            "Deadline misses / s",
            "Requests answered deadline_exceeded: a robot that got no chunk in time.",
            "reqps",
            [(f"sum(rate(vla_router_deadline_misses_total{{{m}}}[{RI}]))", "misses/s")],
            thresholds=[{"color": "green", "value": None}, {"color": "red", "value": 0.001}],
        ),
        4,
        5,
    )
    lay.add(
        stat(
            "Router ready",
            "1 when every stage of every served model has a live replica (the router's /readyz).",
            "none",
            [("min(vla_router_ready)", "ready")],
            thresholds=[{"color": "red", "value": None}, {"color": "green", "value": 1}],
        ),
        4,
        5,
    )
    lay.add(
        stat(
            "Workers ready",
            "Worker processes whose model is loaded, out of those scraped.",
            "none",
            [("sum(vla_worker_ready)", "ready"), ("count(vla_worker_ready)", "scraped")],
        ),
        4,
        5,
    )
    lay.row("Latency and traffic")
    lay.add(
        timeseries(
            "End-to-end latency (p50 / p95 / p99)",
            "histogram_quantile over vla_router_request_duration_seconds, per model.",
            "s",
            [
                (q(p, "vla_router_request_duration_seconds", m, ["model"]), f"p{int(p * 100)} {{{{model}}}}")
                for p in (0.5, 0.95, 0.99)
            ],
        ),
        12,
        8,
    )
    lay.add(
        timeseries(
            "Replies / s by outcome",
            "Every reply is counted once, under its outcome (ok or the typed error code).",
            "reqps",
            [
                (
                    f"sum by (model, outcome) (rate(vla_router_requests_total{{{m}}}[{RI}]))",
                    "{{model}} {{outcome}}",
                )
            ],
            stack=True,
        ),
        12,
        8,
    )
    lay.row("Errors")
    lay.add(
        timeseries(
            "Errors / s by outcome",
            "Typed errors only. overloaded/unavailable mean back off; invalid_request and "
            "unknown_model are client bugs; deadline_exceeded is a late chunk.",
            "reqps",
            [
                (
                    f'sum by (outcome) (rate(vla_router_requests_total{{{m},outcome!="ok"}}[{RI}]))',
                    "{{outcome}}",
                ),
                # The router counts requests for models it does not serve under model="", so a
                # misconfigured robot shows up here whatever model is selected.
                (
                    f'sum by (outcome) (rate(vla_router_requests_total{{model="",outcome!="ok"}}[{RI}]))',
                    "unserved model: {{outcome}}",
                ),
            ],
            stack=True,
        ),
        6,
        8,
    )
    lay.add(
        timeseries(
            "Deadline misses / s",
            "Requests answered deadline_exceeded, per model.",
            "reqps",
            [
                (
                    f"sum by (model) (rate(vla_router_deadline_misses_total{{{m}}}[{RI}]))",
                    "{{model}}",
                )
            ],
        ),
        6,
        8,
    )
    lay.add(
        timeseries(
            "Stage rejections / s by reason",
            "Items refused at a stage, all stages together.",
            "reqps",
            [
                (
                    f"sum by (stage, reason) (rate(vla_router_stage_rejections_total{{{m}}}[{RI}]))",
                    "{{stage}} {{reason}}",
                )
            ],
            stack=True,
        ),
        6,
        8,
    )
    lay.add(
        timeseries(
            "Robots over their share / s",
            "Requests refused overloaded because their robot already had the router's "
            "--max-requests-per-robot in flight: a robot that stopped waiting for its answers. "
            "The other robots keep their share of the queues.",
            "reqps",
            [
                (
                    f"sum by (model) (rate(vla_router_robot_limit_refusals_total{{{m}}}[{RI}]))",
                    "{{model}}",
                )
            ],
        ),
        6,
        8,
    )
    lay.row("Capacity")
    sm = 'model=~"$model",stage=~"$stage"'
    lay.add(
        timeseries(
            "Live replicas per stage",
            "Replicas the router sees through liveliness tokens; a drop is a dead worker.",
            "none",
            [
                (
                    f"sum by (model, stage) (vla_router_stage_live_replicas{{{sm}}})",
                    "{{model}} {{stage}}",
                )
            ],
        ),
        8,
        8,
    )
    lay.add(
        timeseries(
            "Queue depth per stage",
            "Items waiting in the router's stage queues.",
            "none",
            [
                (
                    f"sum by (model, stage) (vla_router_stage_queue_depth{{{sm}}})",
                    "{{model}} {{stage}}",
                )
            ],
        ),
        8,
        8,
    )
    lay.add(
        timeseries(
            "p95 queue time per stage",
            "Time an item waited in a stage queue until its batch left.",
            "s",
            [(q(0.95, "vla_router_stage_queue_seconds", sm, ["stage"]), "{{stage}}")],
        ),
        8,
        8,
    )
    lay.add(
        timeseries(
            "Scrape targets up",
            "Prometheus' own view: 1 per process it scraped successfully.",
            "none",
            [('sum by (job) (up{job=~"vla-mesh.*"})', "{{job}}")],
            stack=True,
        ),
        12,
        7,
    )
    lay.add(
        table(
            "Worker kernels",
            "Precision and GEMM kernel each worker picked at run time.",
            [("count by (stage, precision, kernel) (vla_worker_kernel_info)", "")],
        ),
        12,
        7,
    )
    return dashboard(
        "vla-mesh-fleet",
        "vla-mesh · fleet overview",
        "What the fleet of robots sees from the vla-mesh router: traffic, end-to-end latency, "
        "typed errors, deadline misses and live replicas per stage.",
        [datasource_var(), MODEL_VAR, STAGE_VAR],
        lay.panels,
    )


def flop_rate(sel, by):
    """FLOP/s of the workers while computing: the arithmetic of the items they answered over the
    time their batches took, summed over the replicas matched by `sel`, per `by` labels."""
    group = f" by ({', '.join(by)})" if by else ""
    return (
        f"sum{group} (rate(vla_worker_flop_total{{{sel}}}[{RI}]))"
        f" / sum{group} (rate(vla_worker_batch_compute_seconds_sum{{{sel}}}[{RI}]))"
    )


def cpu_share(sel, by):
    """`flop_rate` over the CPU's arithmetic ceiling for the stage's precision, which each worker
    measures at start (the replicas' mean): what `vla-mesh bench` prints as "of CPU"."""
    group = f" by ({', '.join(by)})" if by else ""
    return f"({flop_rate(sel, by)}) / avg{group} (vla_worker_flop_per_second_ceiling{{{sel}}})"


def stage_row(lay, stage, title):
    s = f'model=~"$model",stage="{stage}"'
    lay.row(title)
    lay.add(
        timeseries(
            f"{stage}: queue vs compute time",
            "Queue: wait in the router's stage queue until the batch left. Compute: batch sent "
            "to batch reply as the router sees it (worker compute plus transport).",
            "s",
            [
                (q(0.5, "vla_router_stage_queue_seconds", s, []), "queue p50"),
                (q(0.95, "vla_router_stage_queue_seconds", s, []), "queue p95"),
                (q(0.5, "vla_router_stage_compute_seconds", s, []), "compute p50"),
                (q(0.95, "vla_router_stage_compute_seconds", s, []), "compute p95"),
            ],
        ),
        8,
        8,
    )
    lay.add(
        timeseries(
            f"{stage}: batch size",
            "Items per batch the router sent: mean and p95. Near 1 under load means the batch "
            "window is too short; at max-batch means the stage is saturated.",
            "none",
            [
                (mean("vla_router_stage_batch_size", s), "mean"),
                (q(0.95, "vla_router_stage_batch_size", s, []), "p95"),
            ],
        ),
        8,
        8,
    )
    lay.add(
        timeseries(
            f"{stage}: queue depth and in flight",
            "Items waiting at the router, batches the router has out, batches the workers are "
            "computing.",
            "none",
            [
                (f"sum(vla_router_stage_queue_depth{{{s}}})", "queued items (router)"),
                (f"sum(vla_router_stage_inflight_batches{{{s}}})", "in-flight batches (router)"),
                (f"sum(vla_worker_inflight_batches{{{s}}})", "computing batches (workers)"),
            ],
        ),
        8,
        8,
    )
    lay.add(
        stat(
            f"{stage}: live replicas",
            "Replicas of this stage the router sees through liveliness.",
            "none",
            [(f"sum by (model) (vla_router_stage_live_replicas{{{s}}})", "{{model}}")],
            thresholds=[{"color": "red", "value": None}, {"color": "green", "value": 1}],
            decimals=0,
        ),
        4,
        8,
    )
    lay.add(
        timeseries(
            f"{stage}: rejections by reason",
            "Items this stage answered with an error, by its code (overloaded, unavailable, "
            "deadline_exceeded, ...).",
            "reqps",
            [
                (
                    f"sum by (reason) (rate(vla_router_stage_rejections_total{{{s}}}[{RI}]))",
                    "{{reason}}",
                )
            ],
            stack=True,
        ),
        5,
        8,
    )
    lay.add(
        timeseries(
            f"{stage}: retries",
            "Batch attempts that failed as a whole (a replica vanished, stayed silent or "
            "answered an error), the batches sent again because of them, and batches a worker "
            "refused as overloaded (its own queue full, e.g. shared with other routers), which "
            "wait in the router's queue instead.",
            "ops",
            [
                (f"sum(rate(vla_router_stage_failed_attempts_total{{{s}}}[{RI}]))", "failed attempts/s"),
                (f"sum(rate(vla_router_stage_retries_total{{{s}}}[{RI}]))", "retries/s"),
                (f"sum(rate(vla_router_stage_refused_batches_total{{{s}}}[{RI}]))", "refused/s"),
            ],
        ),
        5,
        8,
    )
    lay.add(
        timeseries(
            f"{stage}: worker compute",
            "Inside the workers: batch compute time, and the router-seen compute minus it (the "
            "mesh's transport and serialisation overhead per batch, mean).",
            "s",
            [
                (q(0.5, "vla_worker_batch_compute_seconds", s, []), "worker p50"),
                (q(0.95, "vla_worker_batch_compute_seconds", s, []), "worker p95"),
                (
                    f"({mean('vla_router_stage_compute_seconds', s)})"
                    f" - ({mean('vla_worker_batch_compute_seconds', s)})",
                    "mesh overhead (mean)",
                ),
            ],
            min_zero=False,
        ),
        5,
        8,
    )
    lay.add(
        timeseries(
            f"{stage}: worker items and batches",
            "Items the workers processed per second, and batches answered per second by outcome.",
            "ops",
            [
                (f"sum(rate(vla_worker_items_total{{{s}}}[{RI}]))", "items/s"),
                (
                    f"sum by (outcome) (rate(vla_worker_batches_total{{{s}}}[{RI}]))",
                    "batches/s {{outcome}}",
                ),
            ],
        ),
        5,
        8,
    )
    lay.add(
        timeseries(
            f"{stage}: arithmetic while computing",
            "FLOP/s of the workers while they compute (the model's arithmetic for the items "
            "answered, over their batches' compute time), against the ceiling each worker "
            "measured (at start and when idle, the highest reading): its precision's instruction "
            "alone on its compute threads. Far "
            "below the ceiling at small batches means the stage waits on memory (its weights "
            "stream once per batch): batching more raises it.",
            "flops",
            [
                (flop_rate(s, []), "while computing"),
                (f"avg(vla_worker_flop_per_second_ceiling{{{s}}})", "ceiling"),
            ],
        ),
        24,
        6,
    )


def stages():
    sm = 'model=~"$model",stage=~"$stage"'
    lay = Layout()
    lay.row("All stages side by side")
    lay.add(
        timeseries(
            "p95 queue time by stage",
            "Where requests wait. The stage whose queue time grows is the one to scale.",
            "s",
            [(q(0.95, "vla_router_stage_queue_seconds", sm, ["stage"]), "{{stage}}")],
        ),
        6,
        8,
    )
    lay.add(
        timeseries(
            "p95 compute time by stage",
            "Batch sent to batch reply, as the router sees it.",
            "s",
            [(q(0.95, "vla_router_stage_compute_seconds", sm, ["stage"]), "{{stage}}")],
        ),
        6,
        8,
    )
    lay.add(
        timeseries(
            "Rejections / s by stage and reason",
            "Items refused at each stage.",
            "reqps",
            [
                (
                    f"sum by (stage, reason) (rate(vla_router_stage_rejections_total{{{sm}}}[{RI}]))",
                    "{{stage}} {{reason}}",
                )
            ],
            stack=True,
        ),
        6,
        8,
    )
    lay.add(
        timeseries(
            "Retries / s by stage",
            "Failed batches sent again to another replica (or back to the queue).",
            "ops",
            [
                (
                    f"sum by (stage) (rate(vla_router_stage_retries_total{{{sm}}}[{RI}]))",
                    "{{stage}}",
                )
            ],
        ),
        6,
        8,
    )
    lay.add(
        timeseries(
            "Share of the CPU while computing, by stage",
            "Each stage's arithmetic rate while its workers compute, over the CPU's ceiling for "
            "its precision (measured by each worker at start and when idle), as `vla-mesh bench` "
            "prints it. "
            "Compute-bound stages at large batches sit near 0.8; one far lower is waiting on "
            "memory or on something besides its products.",
            "percentunit",
            [(cpu_share(sm, ["stage"]), "{{stage}}")],
        ),
        24,
        7,
    )
    for stage, title in STAGES:
        stage_row(lay, stage, title)
    return dashboard(
        "vla-mesh-stages",
        "vla-mesh · stages",
        "Per-stage view in request-flow order (vision → llm → flow, then VAT's fused stage): "
        "queue vs compute time, batch size, queue depth and in-flight batches, replicas, "
        "rejections, retries, the workers' own compute and their arithmetic against the CPU's "
        "ceiling.",
        [datasource_var(), MODEL_VAR, STAGE_VAR],
        lay.panels,
    )


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    for name, board in (("fleet-overview.json", fleet()), ("stages.json", stages())):
        with open(os.path.join(here, name), "w", encoding="utf-8") as f:
            json.dump(board, f, indent=2, ensure_ascii=False)
            f.write("\n")


if __name__ == "__main__":
    main()
