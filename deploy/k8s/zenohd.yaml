# The zenohd hub (`vla-mesh zenohd`, a plain zenoh router): every mesh pod and every robot
# connects to the `vla-mesh-zenohd` Service.
# Robots outside the cluster reach it through a LoadBalancer or NodePort Service of your choice
# on port 7447 (not created here: it exposes the mesh).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-mesh-zenohd
  namespace: vla-mesh
  labels:
    app.kubernetes.io/name: vla-mesh
    app.kubernetes.io/component: zenohd
    app.kubernetes.io/part-of: vla-mesh
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-mesh
      app.kubernetes.io/component: zenohd
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vla-mesh
        app.kubernetes.io/component: zenohd
        app.kubernetes.io/part-of: vla-mesh
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: zenohd
          image: vla-mesh:latest
          command: ["vla-mesh", "zenohd", "--config", "/etc/vla-mesh/zenoh/hub.json5"]
          ports:
            - name: zenoh
              containerPort: 7447
          resources:
            requests: { cpu: 500m, memory: 256Mi }
            limits: { memory: 1Gi }
          readinessProbe:
            tcpSocket: { port: zenoh }
            periodSeconds: 5
          livenessProbe:
            tcpSocket: { port: zenoh }
            periodSeconds: 10
          volumeMounts:
            - name: zenoh-config
              mountPath: /etc/vla-mesh/zenoh
              readOnly: true
      volumes:
        - name: zenoh-config
          configMap:
            name: vla-mesh-zenoh
---
apiVersion: v1
kind: Service
metadata:
  name: vla-mesh-zenohd
  namespace: vla-mesh
  labels:
    app.kubernetes.io/name: vla-mesh
    app.kubernetes.io/component: zenohd
spec:
  selector:
    app.kubernetes.io/name: vla-mesh
    app.kubernetes.io/component: zenohd
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
