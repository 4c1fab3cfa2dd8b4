# Alerts for uaq-monitor. Unit tests: promtool test rules tests/uaq-rules.test.yml
groups:
  - name: uaq-monitor.alerts
    rules:
      # The shift alarm: the agent's inputs no longer look like its training states.
      - alert: UAQDistributionShift
        expr: |
          uaq:ood_ratio:rate5m > 3 * uaq:false_alarm_rate
          and on (job)
          sum by (job) (uaq:decisions:rate5m) > 0.1
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value | humanizePercentage }} of decisions are OOD"
          description: >-
            Over 5 minutes the OOD ratio is more than 3x the calibrated false-alarm rate
            (1 - TPR). The agent is seeing states unlike its training states: a sensor fault,
            a changed environment, or a new operating regime. Check the energy panels, then the
            agent's inputs; the guard is taking the fallback on these states.
      # The episode-level alarm: the world the agent acts in changed (its dynamics, or a
      # sustained drop of the energy), as calibrated CUSUMs on the clients' streams saw it.
      - alert: UAQShiftAlarm
        expr: uaq:shift_alarms:increase15m > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value | humanize }} episode-level shift alarms in 15 min"
          description: >-
            A calibrated CUSUM on the energy or on the transition score crossed its threshold:
            the dynamics or the inputs of at least one agent have moved away from nominal for
            longer than noise explains (calibrated for a few false alarms per 10,000 steps).
            Check the transition-score panel; physics or actuator changes show there first.
      - alert: UAQNoTraffic
        expr: sum by (job) (uaq:decisions:rate5m) == 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: no guard decisions for 10 minutes"
          description: The monitor is up but no agent is asking it for decisions.
      - alert: UAQMonitorDown
        expr: up{job="uaq-monitor"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }}: uaq-monitor is not scraped"
          description: Prometheus cannot scrape the monitor; agents may be running unguarded.
      - alert: UAQErrorDecisions
        expr: sum by (job) (uaq:decisions:rate5m{outcome="error"}) > 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.job }}: the model fails ({{ $value | humanize }} errors/s)"
          description: >-
            Decisions with reason non_finite_output or inference_error: the model produced NaN
            or failed. These decisions took the fallback; check the model file and its logs.
      - alert: UAQHighLatency
        expr: uaq:request_duration_seconds:p99_5m > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: p99 request latency {{ $value | humanizeDuration }}"
          description: The p99 of /v1 request handling is above 50 ms; scale out or check load.
      - alert: UAQRequestErrors
        expr: uaq:request_errors:ratio5m > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value | humanizePercentage }} of requests answered 5xx"
          description: >-
            Over 5 minutes more than 5% of POST requests got a 5xx: mostly 503s shed because the
            worker was full (scale out; the HPA should be adding pods), else failures (see the
            requests panel by status and the logs).
