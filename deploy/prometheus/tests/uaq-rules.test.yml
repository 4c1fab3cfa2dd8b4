# promtool test rules tests/uaq-rules.test.yml   (from deploy/prometheus)
rule_files:
  - ../rules/uaq-recording.yml
  - ../rules/uaq-alerts.yml

evaluation_interval: 1m

tests:
  # In-distribution traffic at the calibrated false-alarm rate (5% OOD), then a shift.
  - interval: 1m
    input_series:
      - series: 'uaq_decisions_total{job="uaq-monitor", instance="a", outcome="in_distribution"}'
        values: "0+95x40"
      - series: 'uaq_decisions_total{job="uaq-monitor", instance="a", outcome="ood"}'
        values: "0+5x20 160+60x19"
      - series: 'uaq_decisions_total{job="uaq-monitor", instance="a", outcome="error"}'
        values: "0x40"
      - series: 'uaq_calibration_tpr_target{job="uaq-monitor", instance="a"}'
        values: "0.95x40"
      - series: 'up{job="uaq-monitor", instance="a"}'
        values: "1x40"
    promql_expr_test:
      - expr: uaq:ood_ratio:rate5m
        eval_time: 15m
        exp_samples:
          - labels: 'uaq:ood_ratio:rate5m{job="uaq-monitor"}'
            value: 0.05
      - expr: round(uaq:false_alarm_rate, 0.0001)  # 1 - 0.95 is not 0.05 in binary
        eval_time: 15m
        exp_samples:
          - labels: '{job="uaq-monitor"}'
            value: 0.05
    alert_rule_test:
      - alertname: UAQDistributionShift
        eval_time: 15m
        exp_alerts: []
      - alertname: UAQNoTraffic
        eval_time: 15m
        exp_alerts: []
      - alertname: UAQErrorDecisions
        eval_time: 15m
        exp_alerts: []
      - alertname: UAQDistributionShift
        eval_time: 35m
        exp_alerts:
          - exp_labels:
              job: uaq-monitor
              severity: warning
            exp_annotations:
              summary: "uaq-monitor: 38.71% of decisions are OOD"
              description: >-
                Over 5 minutes the OOD ratio is more than 3x the calibrated false-alarm rate
                (1 - TPR). The agent is seeing states unlike its training states: a sensor fault,
                a changed environment, or a new operating regime. Check the energy panels, then the
                agent's inputs; the guard is taking the fallback on these states.

  # A monitor that is up but gets no requests; the shift alert stays quiet (no ratio).
  - interval: 1m
    input_series:
      - series: 'uaq_decisions_total{job="uaq-monitor", instance="a", outcome="in_distribution"}'
        values: "0x20"
      - series: 'uaq_decisions_total{job="uaq-monitor", instance="a", outcome="ood"}'
        values: "0x20"
      - series: 'uaq_calibration_tpr_target{job="uaq-monitor", instance="a"}'
        values: "0.95x20"
    alert_rule_test:
      - alertname: UAQNoTraffic
        eval_time: 8m
        exp_alerts: []
      - alertname: UAQNoTraffic
        eval_time: 15m
        exp_alerts:
          - exp_labels:
              job: uaq-monitor
              severity: warning
            exp_annotations:
              summary: "uaq-monitor: no guard decisions for 10 minutes"
              description: The monitor is up but no agent is asking it for decisions.
      - alertname: UAQDistributionShift
        eval_time: 15m
        exp_alerts: []

  # Error decisions (the model returned NaN or failed), a scrape target down, slow requests.
  - interval: 1m
    input_series:
      - series: 'uaq_decisions_total{job="uaq-monitor", instance="a", outcome="in_distribution"}'
        values: "0+100x30"
      - series: 'uaq_decisions_total{job="uaq-monitor", instance="a", outcome="error"}'
        values: "0+3x30"
      - series: 'up{job="uaq-monitor", instance="b"}'
        values: "1x5 0x25"
      - series: 'uaq_request_duration_seconds_bucket{job="uaq-monitor", instance="a", le="0.01"}'
        values: "0+900x30"
      - series: 'uaq_request_duration_seconds_bucket{job="uaq-monitor", instance="a", le="0.1"}'
        values: "0+950x30"
      - series: 'uaq_request_duration_seconds_bucket{job="uaq-monitor", instance="a", le="+Inf"}'
        values: "0+1000x30"
    alert_rule_test:
      - alertname: UAQErrorDecisions
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              job: uaq-monitor
              severity: critical
            exp_annotations:
              summary: "uaq-monitor: the model fails (50m errors/s)"
              description: >-
                Decisions with reason non_finite_output or inference_error: the model produced
                NaN or failed. These decisions took the fallback; check the model file and its
                logs.
      - alertname: UAQMonitorDown
        eval_time: 10m
        exp_alerts:
          - exp_labels:
              job: uaq-monitor
              instance: b
              severity: critical
            exp_annotations:
              summary: "b: uaq-monitor is not scraped"
              description: Prometheus cannot scrape the monitor; agents may be running unguarded.
      - alertname: UAQHighLatency
        eval_time: 25m
        exp_alerts:
          - exp_labels:
              job: uaq-monitor
              severity: warning
            exp_annotations:
              summary: "uaq-monitor: p99 request latency 100ms"
              description: The p99 of /v1 request handling is above 50 ms; scale out or check load.

  # Shift alarms: quiet while none are raised, firing in the 15 minutes after one.
  - interval: 1m
    input_series:
      - series: 'uaq_shift_alarms_total{job="uaq-monitor", instance="a"}'
        values: "0x20 1x30"
    promql_expr_test:
      - expr: uaq:shift_alarms:increase15m
        eval_time: 30m
        exp_samples:
          - labels: 'uaq:shift_alarms:increase15m{job="uaq-monitor"}'
            value: 1
    alert_rule_test:
      - alertname: UAQShiftAlarm
        eval_time: 15m
        exp_alerts: []
      - alertname: UAQShiftAlarm
        eval_time: 25m
        exp_alerts:
          - exp_labels:
              job: uaq-monitor
              severity: warning
            exp_annotations:
              summary: "uaq-monitor: 1 episode-level shift alarms in 15 min"
              description: >-
                A calibrated CUSUM on the energy or on the transition score crossed its
                threshold: the dynamics or the inputs of at least one agent have moved away from
                nominal for longer than noise explains (calibrated for a few false alarms per
                10,000 steps). Check the transition-score panel; physics or actuator changes
                show there first.
      - alertname: UAQShiftAlarm
        eval_time: 50m
        exp_alerts: []

  # POST requests: quiet with a few 4xx, firing once more than 5% are answered 5xx.
  - interval: 1m
    input_series:
      - series: 'uaq_requests_total{job="uaq-monitor", instance="a", code="200"}'
        values: "0+100x40"
      - series: 'uaq_requests_total{job="uaq-monitor", instance="a", code="422"}'
        values: "0+10x40"
      - series: 'uaq_requests_total{job="uaq-monitor", instance="a", code="503"}'
        values: "0x20 0+30x20"
    promql_expr_test:
      - expr: uaq:request_errors:ratio5m
        eval_time: 15m
        exp_samples:
          - labels: 'uaq:request_errors:ratio5m{job="uaq-monitor"}'
            value: 0
    alert_rule_test:
      - alertname: UAQRequestErrors
        eval_time: 15m
        exp_alerts: []
      - alertname: UAQRequestErrors
        eval_time: 35m
        exp_alerts:
          - exp_labels:
              job: uaq-monitor
              severity: warning
            exp_annotations:
              summary: "uaq-monitor: 21.43% of requests answered 5xx"
              description: >-
                Over 5 minutes more than 5% of POST requests got a 5xx: mostly 503s shed
                because the worker was full (scale out; the HPA should be adding pods), else
                failures (see the requests panel by status and the logs).
