# Prometheus for a vla-mesh: the router and every stage worker serve /metrics on the port given
# by `--metrics-listen HOST:PORT` (9400 in compose.yaml and deploy/k8s).
#
# Works as is with deploy/compose.yaml (service names resolve through Docker's DNS, and every
# replica of a scaled service is found). On bare hosts, set the router's address below and list
# the worker processes in targets/workers.json (format: targets/workers.json.example): they are
# picked up without a restart. In Kubernetes, the Prometheus Operator's ServiceMonitors in
# deploy/k8s/servicemonitors.yaml do this job instead.
global:
  # Stage queues move in milliseconds; 5 s keeps rate() windows short ($__rate_interval = 20 s in
  # Grafana) at a negligible cost (a few hundred series per process).
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 15s
  external_labels:
    mesh: vla-mesh

rule_files:
  - rules/*.yml

scrape_configs:
  # The router: the robots' entry point (requests, latency, per-stage queues, replicas).
  - job_name: vla-mesh-router
    metrics_path: /metrics
    static_configs:
      - targets: ["router:9400"]
        labels:
          component: router

  # Stage workers (vision, llm, flow, vat). Every sample already carries stage and model labels;
  # `component` says which kind of process it came from.
  - job_name: vla-mesh-workers
    metrics_path: /metrics
    dns_sd_configs:
      # Docker compose: a service name resolves to every replica of the service.
      - names: [vision, llm, flow]
        type: A
        port: 9400
        refresh_interval: 15s
    file_sd_configs:
      - files: ["targets/workers*.json"]
        refresh_interval: 30s
    relabel_configs:
      - source_labels: [__meta_dns_name]
        regex: (.+)
        target_label: service
      - target_label: component
        replacement: worker
