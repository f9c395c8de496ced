# Forecasts are CPU-bound: scale on CPU.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: interdiff
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: interdiff
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
