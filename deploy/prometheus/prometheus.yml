# Prometheus for uaq-monitor (deploy/compose.yaml mounts this folder at /etc/prometheus).
# On Kubernetes with prometheus-operator, deploy/k8s/servicemonitor.yaml replaces the scrape
# config and the rules load as a PrometheusRule (same files).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - rules/uaq-recording.yml
  - rules/uaq-alerts.yml

scrape_configs:
  - job_name: uaq-monitor
    metrics_path: /metrics
    static_configs:
      - targets: ["uaq-monitor:8000"]
