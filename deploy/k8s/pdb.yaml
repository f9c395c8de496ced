apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: interdiff
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: interdiff
