# The mesh in namespace vla-mesh: `kubectl apply -k deploy/k8s`.
# Not included (they live in other namespaces or need CRDs; apply them where your monitoring
# runs): servicemonitors.yaml (Prometheus Operator), prometheus-adapter.yaml (adapter rules).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: vla-mesh
resources:
  - namespace.yaml
  - configmap-zenoh.yaml
  - zenohd.yaml
  - router.yaml
  - vision.yaml
  - llm.yaml
  - llm-hpa.yaml
  - flow.yaml
  - vat.yaml
images:
  # Point at your registry: the image built from deploy/Dockerfile.
  - name: vla-mesh
    newName: vla-mesh
    newTag: latest
