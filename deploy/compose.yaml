# The monitor with Prometheus and Grafana:  docker compose -f deploy/compose.yaml up --build
#   monitor     http://localhost:8000/docs
#   Prometheus  http://localhost:9090   (rules and alerts from deploy/prometheus/)
#   Grafana     http://localhost:3000   (dashboard "uaq-monitor"; admin / admin on first login)
name: uaq-monitor

services:
  uaq-monitor:
    build:
      context: ..
      dockerfile: Dockerfile
    image: uaq-monitor:latest
    environment:
      UAQ_HOST: 0.0.0.0
      UAQ_PORT: "8000"
      UAQ_WORKERS: "2"
      UAQ_ON_OOD: abstain
      PROMETHEUS_MULTIPROC_DIR: /run/uaq-metrics
      # UAQ_MODEL: /models/model.onnx          # a model of your own, with
      # UAQ_CALIBRATION: /models/calibration.json
      # UAQ_API_KEY_FILE: /run/secrets/uaq_api_key
    # volumes:
    #   - ./my-model:/models:ro
    tmpfs:
      - /run/uaq-metrics
      - /tmp
    read_only: true
    ports:
      - "8000:8000"
    restart: unless-stopped
    stop_grace_period: 20s

  prometheus:
    image: prom/prometheus:v2.53.2
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - uaq-monitor
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.2.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/uaq-monitor.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
