# Recording rules: the series the alerts and the dashboard read, aggregated per job (one
# monitored service, all its instances and workers).
groups:
  - name: uaq-monitor.recording
    rules:
      # Guard decisions per second by outcome (in_distribution, ood, error).
      - record: uaq:decisions:rate5m
        expr: sum by (job, outcome) (rate(uaq_decisions_total[5m]))
      # Fraction of decisions that were OOD; NaN without traffic.
      - record: uaq:ood_ratio:rate5m
        expr: |
          sum by (job) (rate(uaq_decisions_total{outcome="ood"}[5m]))
            /
          sum by (job) (rate(uaq_decisions_total[5m]))
      # The OOD ratio expected on in-distribution traffic: 1 - the calibrated TPR.
      - record: uaq:false_alarm_rate
        expr: 1 - max by (job) (uaq_calibration_tpr_target)
      - record: uaq:fallbacks:rate5m
        expr: sum by (job) (rate(uaq_fallbacks_total[5m]))
      - record: uaq:request_duration_seconds:p99_5m
        expr: |
          histogram_quantile(0.99,
            sum by (job, le) (rate(uaq_request_duration_seconds_bucket[5m])))
      # Episode-level shift alarms raised (CUSUM on the energy or the transition score).
      - record: uaq:shift_alarms:increase15m
        expr: sum by (job) (increase(uaq_shift_alarms_total[15m]))
      # Fraction of POST requests answered 5xx (shed 503s included); 0 without errors, NaN
      # without traffic.
      - record: uaq:request_errors:ratio5m
        expr: |
          (
            sum by (job) (rate(uaq_requests_total{code=~"5.."}[5m]))
              or
            sum by (job) (rate(uaq_requests_total[5m])) * 0
          )
            /
          sum by (job) (rate(uaq_requests_total[5m]))
