# uaq-monitor on Kubernetes: one uvicorn worker per pod, scaled
# by replicas and the HorizontalPodAutoscaler. The model and calibration come from the
# ConfigMap that `python deploy/k8s/render.py` writes; without it, drop the UAQ_MODEL and
# UAQ_CALIBRATION variables and the `model` volume to serve the image's bundled model.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: uaq-monitor
  labels:
    app.kubernetes.io/name: uaq-monitor
    app.kubernetes.io/component: ood-monitor
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: uaq-monitor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: uaq-monitor
        app.kubernetes.io/component: ood-monitor
    spec:
      # Longer than the drain (UAQ_DRAIN_SECONDS, not ready but serving) plus uvicorn's
      # graceful shutdown for in-flight requests (drain + 5 s): 10 + 15 = 25 s < 30 s.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: uaq-monitor
          image: uaq-monitor:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: UAQ_HOST
              value: "0.0.0.0"
            - name: UAQ_PORT
              value: "8000"
            - name: UAQ_WORKERS
              value: "1"
            - name: UAQ_DRAIN_SECONDS
              value: "10"
            - name: UAQ_ON_OOD
              value: abstain
            - name: UAQ_MODEL
              value: /models/model.onnx
            - name: UAQ_CALIBRATION
              value: /models/calibration.json
            - name: PROMETHEUS_MULTIPROC_DIR
              value: /run/uaq-metrics
            # Bearer token for /v1 and /v2, when the Secret exists (probes and /metrics
            # need none).
            - name: UAQ_API_KEY
              valueFrom:
                secretKeyRef:
                  name: uaq-monitor-api-key
                  key: api-key
                  optional: true
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: model
              mountPath: /models
              readOnly: true
            - name: metrics
              mountPath: /run/uaq-metrics
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: model
          configMap:
            name: uaq-monitor-model
        # prometheus-client's multiprocess files: memory-backed, emptied by the server at start.
        - name: metrics
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 16Mi
