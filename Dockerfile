# The InterDiff prediction service (CPU).
#   docker build -t interdiff:0.1.0 --build-arg COMMIT=$(git rev-parse --short HEAD) .
# BASE: any image with Python 3.11 and pip at /usr/local/bin or on the PATH (the default from
# Docker Hub; on a machine without a registry, one built from Debian's packages).
ARG BASE=python:3.11-slim

# ---- build: a virtual environment with the locked dependencies ----------------------------
FROM ${BASE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /venv
ENV PATH=/venv/bin:$PATH
# torch's CPU build first, from the CPU wheel index (or wheels in docker/wheels/, if any), so
# nothing pulls a CUDA build; then everything else from the lock file, before any code is
# copied, so a code change reuses this layer.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
COPY docker/wheels/ /wheels/
COPY docker/certs/ /certs/
COPY requirements.lock /tmp/requirements.lock
RUN if [ -f /certs/ca.crt ]; then export PIP_CERT=/certs/ca.crt; fi \
    && pip install --find-links /wheels torch==2.13.0 --index-url ${TORCH_INDEX} \
       --extra-index-url https://pypi.org/simple \
    && pip install --find-links /wheels -r /tmp/requirements.lock

# ---- run: the environment, the code, the weights; no compilers, no pip cache --------------
FROM ${BASE}
ARG VERSION=0.1.0
ARG COMMIT=unknown
LABEL org.opencontainers.image.title="interdiff" \
      org.opencontainers.image.description="InterDiff human-object interaction forecasting service" \
      org.opencontainers.image.version="${VERSION}" \
      org.opencontainers.image.revision="${COMMIT}" \
      org.opencontainers.image.licenses="code: see README; weights: CC BY-NC-SA 4.0 (trained on OMOMO)"
# numba caches its compiled loops (model/body_kernels.py) where the service may write.
ENV PATH=/venv/bin:$PATH PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/app/var/numba \
    INTERDIFF_HTTP_PORT=8000 INTERDIFF_GRPC_PORT=50051
COPY --from=build /venv /venv
WORKDIR /app
COPY checkpoints ./checkpoints
COPY docker/entrypoint.sh docker/redis.conf ./docker/
COPY proto ./proto
COPY model ./model
COPY service ./service
RUN useradd --create-home --uid 10001 interdiff && mkdir -p /app/var/objects \
    && chown -R interdiff /app/var
USER interdiff
# The geometry loops compiled here, into NUMBA_CACHE_DIR, so that a container's start (each
# worker's) reads them from the cache instead of compiling them (8-10 s cold on 2 cores
# against about 1 s read; numba compiles afresh where the CPU differs from the builder's).
RUN python -c "from model import body_kernels; body_kernels.warm()"
EXPOSE 8000 50051
# Readiness on whatever port the settings give.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD python -c "import os, sys, urllib.request; port = os.environ.get('INTERDIFF_HTTP_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(f'http://127.0.0.1:{port}/v2/health/ready', timeout=2).status == 200 else 1)"
ENTRYPOINT ["/app/docker/entrypoint.sh"]
