# Unit tests of rules/vla-mesh.rules.yml: `promtool test rules deploy/prometheus/tests/vla-mesh.rules.test.yml`
rule_files:
  - ../rules/vla-mesh.rules.yml

evaluation_interval: 15s

tests:
  # A stage that loses its last replica alerts after 30 s; one that keeps a replica does not.
  - interval: 15s
    input_series:
      - series: 'vla_router_stage_live_replicas{model="tiny",stage="llm",instance="router:9400",job="vla-mesh-router"}'
        values: "2 2 1 0 0 0 0 0 0"
      - series: 'vla_router_stage_live_replicas{model="tiny",stage="vision",instance="router:9400",job="vla-mesh-router"}'
        values: "1 1 1 1 1 1 1 1 1"
    alert_rule_test:
      - eval_time: 45s
        alertname: VlaMeshStageWithoutReplicas
        exp_alerts: []
      - eval_time: 2m
        alertname: VlaMeshStageWithoutReplicas
        exp_alerts:
          - exp_labels:
              severity: critical
              model: tiny
              stage: llm
              instance: router:9400
              job: vla-mesh-router
            exp_annotations:
              summary: "llm of tiny has no live replica"
              description: "Start a worker for this stage; until then every request for the model fails."

  # 10 of 100 replies per second overloaded: error ratio 0.1 recorded, alert after 5 m.
  - interval: 15s
    input_series:
      - series: 'vla_router_requests_total{model="tiny",outcome="ok",job="vla-mesh-router"}'
        values: "0+1350x40"
      - series: 'vla_router_requests_total{model="tiny",outcome="overloaded",job="vla-mesh-router"}'
        values: "0+150x40"
    promql_expr_test:
      - expr: model:vla_router_error_ratio:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'model:vla_router_error_ratio:rate1m{model="tiny"}'
            value: 0.1
    alert_rule_test:
      - eval_time: 3m
        alertname: VlaMeshServerErrors
        exp_alerts: []
      - eval_time: 10m
        alertname: VlaMeshServerErrors
        exp_alerts:
          - exp_labels:
              severity: warning
              model: tiny
            exp_annotations:
              summary: "tiny: more than 5% of requests fail on the mesh's side"
              description: "Overloaded, unavailable, internal or deadline_exceeded replies; see the stages dashboard."

  # A router that stops answering scrapes pages after a minute.
  - interval: 15s
    input_series:
      - series: 'up{job="vla-mesh-router",instance="router:9400"}'
        values: "1 1 0 0 0 0 0 0"
    alert_rule_test:
      - eval_time: 1m45s
        alertname: VlaMeshRouterDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: vla-mesh-router
              instance: router:9400
            exp_annotations:
              summary: "vla-mesh router router:9400 is not answering scrapes"
              description: "Robots that use this router get no action chunks."
