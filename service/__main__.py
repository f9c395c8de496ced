"""``python -m service``: HTTP and gRPC, the model loaded once per serving process.

One worker (``INTERDIFF_WORKERS=1``, the default): this process serves (``service/server.py``).
Several: this process supervises that many serving processes on the same two ports
(``service/workers.py``).

Start-up: both servers listen at once (liveness answers), the model loads and is warmed by
one real prediction, and only then readiness turns true (HTTP /v2/health/ready, gRPC health
SERVING). SIGTERM: readiness turns false, new predictions get 503 / UNAVAILABLE while both
ports stay open and in-flight work finishes (at most ``INTERDIFF_SHUTDOWN_GRACE_S``); then the
servers close and the process exits 0. A second SIGTERM skips the wait.
"""

from __future__ import annotations

from service.settings import Settings


def main() -> None:
    settings = Settings()
    if settings.workers == 1 or settings.worker is not None:
        from service.server import serve

        raise SystemExit(serve(settings))
    from service.workers import supervise  # no torch in the supervisor

    raise SystemExit(supervise(settings))


if __name__ == "__main__":
    main()
