apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: uaq-monitor
  labels:
    app.kubernetes.io/name: uaq-monitor
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: uaq-monitor
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
