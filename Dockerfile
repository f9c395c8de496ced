# The InterDiff prediction service (CPU). Build: docker build -t interdiff .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app

# CPU torch first, from the CPU wheel index, so nothing pulls a CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
COPY proto ./proto
COPY checkpoints ./checkpoints
COPY docker ./docker
RUN pip install . && useradd --create-home --uid 10001 interdiff \
    && mkdir -p /app/var/objects && chown -R interdiff /app/var

USER interdiff
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready', timeout=2).status == 200 else 1)"
ENTRYPOINT ["/app/docker/entrypoint.sh"]
