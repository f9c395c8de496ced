apiVersion: v1
kind: Service
metadata:
  name: interdiff
spec:
  selector:
    app.kubernetes.io/name: interdiff
  ports:
    - name: http
      port: 8000
      targetPort: http
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
