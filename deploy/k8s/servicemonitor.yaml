# prometheus-operator: scrape every uaq-monitor pod behind the Service. The job label is the
# Service name (uaq-monitor), as the rules in deploy/prometheus/rules expect.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: uaq-monitor
  labels:
    app.kubernetes.io/name: uaq-monitor
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: uaq-monitor
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
