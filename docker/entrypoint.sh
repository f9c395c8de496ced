#!/usr/bin/env sh
# Container entrypoint: pre-flight checks, then the service.
#   entrypoint.sh          check, then exec python -m service
#   entrypoint.sh check    only the checks (settings parse, checkpoint present, Redis answers)
set -eu
PYTHON="${PYTHON:-python}"
"$PYTHON" - <<'PY'
import os, sys, time
from service.settings import Settings, redacted

s = Settings()
if not s.diffusion_checkpoint.exists():
    sys.exit(f"entrypoint: checkpoint {s.diffusion_checkpoint} not found")
if s.redis_url:
    import redis
    wait = float(os.environ.get("INTERDIFF_REDIS_WAIT_S", "30"))
    client = redis.Redis.from_url(s.redis_url, socket_timeout=1, socket_connect_timeout=1)
    end = time.monotonic() + wait
    while True:
        try:
            client.ping()
            break
        except redis.RedisError as e:
            if time.monotonic() > end:
                sys.exit(f"entrypoint: Redis at {redacted(s.redis_url)} did not answer in {wait:.0f} s: {e}")
            time.sleep(0.5)
print(f"entrypoint: ok (checkpoint {s.diffusion_checkpoint}, store "
      f"{'redis ' + redacted(s.redis_url) if s.redis_url else 'directory ' + str(s.object_dir)})")
PY
if [ "${1:-}" = "check" ]; then
  exit 0
fi
exec "$PYTHON" -m service "$@"
