# Grafana datasource provisioning: the dashboards refer to this datasource by its uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: uaq-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
