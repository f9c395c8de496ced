# Replace these values before applying (or create the Secret yourself and drop this file):
# the API keys clients send as "Authorization: Bearer <key>" (comma-separated), and the
# Redis password, which the Redis URL repeats.
apiVersion: v1
kind: Secret
metadata:
  name: interdiff-secrets
type: Opaque
stringData:
  api-keys: "change-me-key"
  redis-password: "change-me-password"
  redis-url: "redis://:change-me-password@interdiff-redis:6379/0"
