# Redis with persistence (a volume per pod) and a password, for the registered objects.
# Its configuration is docker/redis.conf, copied here (a test keeps the two equal).
# Or use an external Redis: drop this file and point the Secret's redis-url at it.
apiVersion: v1
kind: ConfigMap
metadata:
  name: interdiff-redis-conf
data:
  redis.conf: |
    # Redis for the InterDiff service: registered objects must survive restarts.
    # The password comes from the command line (compose: --requirepass "$REDIS_PASSWORD"), never
    # from this file; with one set, protected mode is moot but stays on.
    bind 0.0.0.0
    port 6379
    protected-mode yes
    # Persistence: an append-only file synced every second, and snapshots.
    appendonly yes
    appendfsync everysec
    save 900 1
    save 300 10
    # The data folder comes from the command line (compose: --dir /data, a named volume).
    # A bound on memory; registered objects have no TTL and must never be evicted: when full,
    # writes fail (the service answers 503) rather than objects silently disappearing.
    maxmemory 512mb
    maxmemory-policy noeviction
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: interdiff-redis
  labels:
    app.kubernetes.io/name: interdiff-redis
spec:
  serviceName: interdiff-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: interdiff-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: interdiff-redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        fsGroup: 999
      containers:
        - name: redis
          image: redis:7.0-alpine
          command: ["sh", "-c", "exec redis-server /etc/redis/redis.conf --dir /data --requirepass \"$REDIS_PASSWORD\""]
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: interdiff-secrets
                  key: redis-password
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["sh", "-c", "redis-cli -a \"$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
            periodSeconds: 5
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 640Mi
          volumeMounts:
            - name: data
              mountPath: /data
            - name: conf
              mountPath: /etc/redis
      volumes:
        - name: conf
          configMap:
            name: interdiff-redis-conf
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
---
apiVersion: v1
kind: Service
metadata:
  name: interdiff-redis
spec:
  selector:
    app.kubernetes.io/name: interdiff-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
