apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: uaq-monitor
  labels:
    app.kubernetes.io/name: uaq-monitor
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: uaq-monitor
