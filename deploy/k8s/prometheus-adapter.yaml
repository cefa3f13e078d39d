# prometheus-adapter configuration (its --config file) that serves the LLM autoscaler's metric.
# Merge `externalRules` into the adapter's own config (for the prometheus-community Helm chart:
# `rules.external`); the adapter must query the Prometheus that scrapes the mesh
# (servicemonitors.yaml), whose series carry the `namespace` label the adapter matches on.
#
# vla_mesh_stage_queue_seconds_mean{model, stage}: mean time an item waited in the router's stage
# queue over the last 2 minutes, in seconds; 0 while no item passed (so an idle mesh scales down
# instead of stalling the autoscaler on a missing value).
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter-vla-mesh
  namespace: monitoring
  labels:
    app.kubernetes.io/part-of: vla-mesh
data:
  config.yaml: |
    externalRules:
      - seriesQuery: '{__name__="vla_router_stage_queue_seconds_count",namespace!="",model!="",stage!=""}'
        resources:
          overrides:
            namespace: { resource: namespace }
        name:
          matches: ^vla_router_stage_queue_seconds_count$
          as: vla_mesh_stage_queue_seconds_mean
        metricsQuery: |
          sum(rate(vla_router_stage_queue_seconds_sum{<<.LabelMatchers>>}[2m]))
            / clamp_min(sum(rate(<<.Series>>{<<.LabelMatchers>>}[2m])), 1e-9)
