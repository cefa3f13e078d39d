# Recording and alerting rules for a vla-mesh (metric catalog: the router's vla_router_* and the
# workers' vla_worker_* series). Checked by `promtool check rules` and unit-tested by
# `promtool test rules deploy/prometheus/tests/vla-mesh.rules.test.yml` (tests/observability.rs
# runs both, and evaluates every recording rule against a live mesh).
groups:
  - name: vla-mesh-recording
    rules:
      - record: model:vla_router_requests:rate1m
        expr: sum by (model, outcome) (rate(vla_router_requests_total[1m]))
      - record: model:vla_router_error_ratio:rate1m
        expr: |
          sum by (model) (rate(vla_router_requests_total{outcome!="ok"}[1m]))
            / clamp_min(sum by (model) (rate(vla_router_requests_total[1m])), 1e-9)
      - record: model:vla_router_request_duration_seconds:p95_rate1m
        expr: histogram_quantile(0.95, sum by (model, le) (rate(vla_router_request_duration_seconds_bucket[1m])))
      - record: model:vla_router_request_duration_seconds:p99_rate1m
        expr: histogram_quantile(0.99, sum by (model, le) (rate(vla_router_request_duration_seconds_bucket[1m])))
      - record: model_stage:vla_router_stage_queue_seconds:p95_rate1m
        expr: histogram_quantile(0.95, sum by (model, stage, le) (rate(vla_router_stage_queue_seconds_bucket[1m])))
      - record: model_stage:vla_router_stage_queue_seconds:mean_rate1m
        expr: |
          sum by (model, stage) (rate(vla_router_stage_queue_seconds_sum[1m]))
            / clamp_min(sum by (model, stage) (rate(vla_router_stage_queue_seconds_count[1m])), 1e-9)
      - record: model_stage:vla_router_stage_compute_seconds:p95_rate1m
        expr: histogram_quantile(0.95, sum by (model, stage, le) (rate(vla_router_stage_compute_seconds_bucket[1m])))
      - record: model_stage:vla_router_stage_batch_size:mean_rate1m
        expr: |
          sum by (model, stage) (rate(vla_router_stage_batch_size_sum[1m]))
            / clamp_min(sum by (model, stage) (rate(vla_router_stage_batch_size_count[1m])), 1e-9)

  - name: vla-mesh-alerts
    rules:
      - alert: VlaMeshRouterDown
        expr: up{job="vla-mesh-router"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "vla-mesh router {{ $labels.instance }} is not answering scrapes"
          description: "Robots that use this router get no action chunks."
      - alert: VlaMeshRouterNotReady
        expr: vla_router_ready == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "vla-mesh router {{ $labels.instance }} is not ready"
          description: "Some stage of a served model has no live replica; its requests are answered unavailable."
      - alert: VlaMeshStageWithoutReplicas
        expr: vla_router_stage_live_replicas == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.stage }} of {{ $labels.model }} has no live replica"
          description: "Start a worker for this stage; until then every request for the model fails."
      - alert: VlaMeshWorkerDown
        expr: up{job="vla-mesh-workers"} == 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "vla-mesh worker {{ $labels.instance }} is not answering scrapes"
          description: "The router stops routing to a dead worker by itself; check capacity on the other replicas."
      - alert: VlaMeshServerErrors
        expr: |
          sum by (model) (rate(vla_router_requests_total{outcome=~"overloaded|unavailable|internal|deadline_exceeded"}[5m]))
            / clamp_min(sum by (model) (rate(vla_router_requests_total[5m])), 1e-9) > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.model }}: more than 5% of requests fail on the mesh's side"
          description: "Overloaded, unavailable, internal or deadline_exceeded replies; see the stages dashboard."
      - alert: VlaMeshDeadlineMisses
        expr: sum by (model) (rate(vla_router_deadline_misses_total[5m])) > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.model }}: robots miss deadlines"
          description: "More than one deadline miss every 20 s, sustained; robots stall while they wait."
      - alert: VlaMeshStageQueueing
        expr: model_stage:vla_router_stage_queue_seconds:p95_rate1m > 0.1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.stage }} of {{ $labels.model }}: p95 queue time above 100 ms"
          description: "The stage is saturated; add replicas of it (the LLM stage autoscales on this in Kubernetes)."
      - alert: VlaMeshRetries
        expr: sum by (model, stage) (rate(vla_router_stage_retries_total[10m])) > 0
        for: 10m
        labels:
          severity: info
        annotations:
          summary: "{{ $labels.stage }} of {{ $labels.model }}: batches are being retried"
          description: "Replicas keep failing or disappearing mid-batch."
