"""The InterDiff prediction service: HTTP (FastAPI) and gRPC in one process."""
