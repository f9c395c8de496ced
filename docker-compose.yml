# The service and Redis (persistence on). Scale replicas with: docker compose up --scale interdiff=3
# (then drop the fixed host ports below or put a load balancer in front).
services:
  redis:
    image: ${INTERDIFF_REDIS_IMAGE:-redis:7.0-alpine}
    restart: unless-stopped
    deploy:
      resources:
        limits:
          memory: 640M  # maxmemory 512mb (docker/redis.conf) plus Redis's own
    # The password from the environment (or an .env file): compose refuses to start without it.
    command: ["sh", "-c", "exec redis-server /usr/local/etc/redis/redis.conf --dir /data --requirepass \"$$REDIS_PASSWORD\""]
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD (e.g. in .env)}
    volumes:
      - ./docker/redis.conf:/usr/local/etc/redis/redis.conf:ro
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10

  interdiff:
    build:
      context: .
      args:
        BASE: ${INTERDIFF_BASE_IMAGE:-python:3.11-slim}
    image: interdiff:0.1.0
    restart: unless-stopped
    # Measured: 532-577 MB resident under 16 clients; a mesh upload's worker may add 1.5 GB.
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 2560M
    environment:
      INTERDIFF_REDIS_URL: redis://:${REDIS_PASSWORD}@redis:6379/0
      INTERDIFF_HTTP_PORT: "8000"
      INTERDIFF_GRPC_PORT: "50051"
    ports:
      - "${INTERDIFF_HOST_HTTP_PORT:-8000}:8000"
      - "${INTERDIFF_HOST_GRPC_PORT:-50051}:50051"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready', timeout=2).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3
    stop_grace_period: 30s

volumes:
  redis-data:
