apiVersion: v1
kind: Service
metadata:
  name: uaq-monitor
  labels:
    app.kubernetes.io/name: uaq-monitor
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: uaq-monitor
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
