# Dashboards from deploy/grafana/dashboards/, mounted at /etc/dmpc/dashboards by compose.yaml.
apiVersion: 1
providers:
  - name: dmpc
    folder: DMPC
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/dmpc/dashboards
      foldersFromFilesStructure: false
