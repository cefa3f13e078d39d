# Loads every dashboard JSON of the repository's dashboards/ folder (mounted at the path below by
# deploy/compose.yaml) into a "vla-mesh" folder, and reloads them when the files change.
apiVersion: 1
providers:
  - name: vla-mesh
    orgId: 1
    folder: vla-mesh
    type: file
    disableDeletion: false
    allowUiUpdates: true
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/vla-mesh
      foldersFromFilesStructure: false
