# The router: robots' requests arrive through the zenohd hub; it batches them per stage and
# dispatches to the stage workers below. One replica per fleet name (--fleet).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-mesh-router
  namespace: vla-mesh
  labels:
    app.kubernetes.io/name: vla-mesh
    app.kubernetes.io/component: router
    app.kubernetes.io/part-of: vla-mesh
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-mesh
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vla-mesh
        app.kubernetes.io/component: router
        app.kubernetes.io/part-of: vla-mesh
      annotations:
        vla-mesh.io/metrics-port: "9400"
    spec:
      # Time to answer in-flight batches after SIGTERM before the pod is killed.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      initContainers:
        - name: model
          image: vla-mesh:latest
          command: ["/bin/sh", "-c"]
          args: ["test -f /models/foundry-vla/model.safetensors || exec vla-mesh init-model --preset tiny --seed 7 --out /models/foundry-vla"]
          resources:
            requests: { cpu: 500m, memory: 512Mi }
          volumeMounts:
            - name: models
              mountPath: /models
        - name: model-vat
          image: vla-mesh:latest
          command: ["/bin/sh", "-c"]
          args: ["test -f /models/vat/model.safetensors || exec vla-mesh init-model --preset vat-tiny --seed 7 --out /models/vat"]
          resources:
            requests: { cpu: 500m, memory: 512Mi }
          volumeMounts:
            - name: models
              mountPath: /models
      containers:
        - name: router
          image: vla-mesh:latest
          command: ["vla-mesh"]
          args:
            - serve
            - router
            - --model
            - foundry-vla=/models/foundry-vla
            - --model
            - vat=/models/vat
            - --max-batch
            - "8"
            - --max-queue-delay-ms
            - "5"
            - --zenoh-config
            - /etc/vla-mesh/zenoh/member.json5
            - --mode
            - peer
            - --metrics-listen
            - "0.0.0.0:9400"
          ports:
            - name: metrics
              containerPort: 9400
          env:
            - name: RUST_LOG
              value: info,zenoh=warn
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 1Gi }
          readinessProbe:
            httpGet: { path: /readyz, port: metrics }
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: { path: /healthz, port: metrics }
            initialDelaySeconds: 10
            periodSeconds: 10
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: zenoh-config
              mountPath: /etc/vla-mesh/zenoh
              readOnly: true
      volumes:
        # The demo writes the seeded tiny preset into an emptyDir (init container above). For a
        # real checkpoint, replace this with a read-only PersistentVolumeClaim holding the folder
        # written by `vla-mesh convert`, and drop the init container.
        - name: models
          emptyDir: {}
        - name: zenoh-config
          configMap:
            name: vla-mesh-zenoh
---
apiVersion: v1
kind: Service
metadata:
  name: vla-mesh-router-metrics
  namespace: vla-mesh
  labels:
    app.kubernetes.io/name: vla-mesh
    app.kubernetes.io/component: router
    vla-mesh.io/metrics: "true"
spec:
  # Headless: Prometheus scrapes every replica, not one behind a virtual IP.
  clusterIP: None
  selector:
    app.kubernetes.io/name: vla-mesh
    app.kubernetes.io/component: router
  ports:
    - name: metrics
      port: 9400
      targetPort: metrics
