# The service's settings (service/settings.py; every name is an INTERDIFF_ setting).
apiVersion: v1
kind: ConfigMap
metadata:
  name: interdiff-settings
data:
  INTERDIFF_HOST: "0.0.0.0"
  INTERDIFF_HTTP_PORT: "8000"
  INTERDIFF_GRPC_PORT: "50051"
  INTERDIFF_SHUTDOWN_GRACE_S: "20"
  INTERDIFF_QUEUE_SIZE: "32"
  INTERDIFF_TORCH_THREADS: "2"
