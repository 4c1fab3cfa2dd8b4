# Grafana dashboard provisioning: every JSON file in the dashboards folder, kept in sync.
apiVersion: 1
providers:
  - name: uaq-monitor
    folder: uaq-monitor
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
