# Grafana datasource for the mesh's Prometheus (deploy/compose.yaml names it `prometheus`).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: vla-mesh-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # Prometheus' scrape_interval (deploy/prometheus/prometheus.yml): Grafana derives
      # $__rate_interval from it (4 × 5 s = 20 s at the least).
      timeInterval: 5s
      httpMethod: POST
