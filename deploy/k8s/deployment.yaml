# The service: replicas share registered objects through Redis (redis.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: interdiff
  labels:
    app.kubernetes.io/name: interdiff
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: interdiff
  template:
    metadata:
      labels:
        app.kubernetes.io/name: interdiff
    spec:
      # SIGTERM drains: in-flight forecasts get INTERDIFF_SHUTDOWN_GRACE_S (20 s), then the
      # servers close; the pod's grace covers that, the preStop pause and the exit.
      terminationGracePeriodSeconds: 35
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: interdiff
          image: interdiff:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
            - name: grpc
              containerPort: 50051
          envFrom:
            - configMapRef:
                name: interdiff-settings
          env:
            - name: INTERDIFF_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: interdiff-secrets
                  key: api-keys
            - name: INTERDIFF_REDIS_URL
              valueFrom:
                secretKeyRef:
                  name: interdiff-secrets
                  key: redis-url
          # Loading and warming the model takes seconds to a minute on a CPU.
          startupProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /v2/health/ready
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 10
            failureThreshold: 3
          lifecycle:
            preStop:
              # Let the endpoints controller take the pod out of the Service before it drains.
              exec:
                command: ["sleep", "5"]
          # Measured: 532-577 MB resident under 16 clients after warm-up (README, soak);
          # mesh uploads run in a worker that may add up to INTERDIFF_DERIVE_MEMORY_MB (1536).
          resources:
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              memory: 2560Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: false
            capabilities:
              drop: ["ALL"]
