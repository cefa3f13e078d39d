# Prometheus Operator scrape configuration for the mesh (needs the monitoring.coreos.com CRDs,
# e.g. from kube-prometheus-stack; apply separately: `kubectl apply -f servicemonitors.yaml`).
# Every replica is scraped through the headless `vla-mesh-*-metrics` Services. The operator adds
# the `namespace`, `pod` and `service` labels; `job` is set to the names deploy/prometheus uses,
# so the dashboards and alert rules work unchanged.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: vla-mesh-router
  namespace: vla-mesh
  labels:
    app.kubernetes.io/part-of: vla-mesh
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-mesh
      app.kubernetes.io/component: router
      vla-mesh.io/metrics: "true"
  endpoints:
    - port: metrics
      path: /metrics
      interval: 5s
      relabelings:
        - targetLabel: job
          replacement: vla-mesh-router
        - targetLabel: component
          replacement: router
---
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: vla-mesh-workers
  namespace: vla-mesh
  labels:
    app.kubernetes.io/part-of: vla-mesh
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-mesh
      vla-mesh.io/metrics: "true"
    matchExpressions:
      - key: app.kubernetes.io/component
        operator: In
        values: [vision, llm, flow, vat]
  endpoints:
    - port: metrics
      path: /metrics
      interval: 5s
      relabelings:
        - targetLabel: job
          replacement: vla-mesh-workers
        - targetLabel: component
          replacement: worker
