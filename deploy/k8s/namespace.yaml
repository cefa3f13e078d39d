apiVersion: v1
kind: Namespace
metadata:
  name: vla-mesh
  labels:
    app.kubernetes.io/part-of: vla-mesh
