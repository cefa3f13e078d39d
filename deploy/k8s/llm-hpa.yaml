# Scales the LLM stage on the time requests wait for it: the router's mean LLM queue time over
# 2 min, served as an External metric by prometheus-adapter (rule in prometheus-adapter.yaml).
# Queue time, not CPU, is the signal: an LLM replica is busy at full CPU whether or not robots
# are waiting, while queue time grows exactly when replicas are too few.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vla-mesh-llm
  namespace: vla-mesh
  labels:
    app.kubernetes.io/name: vla-mesh
    app.kubernetes.io/component: llm
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: vla-mesh-llm
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: External
      external:
        metric:
          name: vla_mesh_stage_queue_seconds_mean
          selector:
            matchLabels:
              model: foundry-vla
              stage: llm
        target:
          # desired replicas = ceil(current × queue time / 25 ms)
          type: Value
          value: 25m
  behavior:
    scaleUp:
      # Robots stall while requests queue: react within a scrape or two.
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # An LLM replica takes a while to load its weights: do not give one back on a short lull.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
