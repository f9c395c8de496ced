"""One serving process: HTTP and gRPC, one model instance (``python -m service`` with one
worker, or each of the workers that ``service/workers.py`` starts).

Start-up: both servers listen at once (liveness answers), the model loads and is warmed by
one real prediction, and only then readiness turns true (HTTP /v2/health/ready, gRPC health
SERVING). SIGTERM: readiness turns false, new predictions get 503 / UNAVAILABLE while both
ports stay open and in-flight work finishes (at most ``INTERDIFF_SHUTDOWN_GRACE_S``); then the
servers close and the process exits 0. A second SIGTERM skips the wait.

Threads: uvicorn runs on one of its own, gRPC on its pool, and the main thread runs every
tensor operation (``service/batcher.py`` says why).
"""

from __future__ import annotations

import ctypes
import faulthandler
import gc
import logging
import os
import signal
import threading
import time

import uvicorn

from service import metrics, tracing
from service.engine import Engine
from service.grpc_api import build_server, set_serving
from service.http_app import create_app
from service.request_ids import configure_logging
from service.settings import Settings
from service.workers import shared_socket

log = logging.getLogger("service")


class DrainingServer(uvicorn.Server):
    """A uvicorn server that drains before it closes: told to exit, it marks the engine
    draining and keeps its port open (answering 503 to readiness and to new work) until the
    engine's in-flight requests are done or the grace period is over."""

    def __init__(self, config: uvicorn.Config, engine: Engine, on_drain, grace_s: float) -> None:
        super().__init__(config)
        self._engine, self._on_drain, self._grace_s = engine, on_drain, grace_s
        self._drain_started = False

    def handle_exit(self, sig, frame) -> None:
        if self._drain_started:  # a second signal: stop now
            super().handle_exit(sig, frame)
            return
        self._drain_started = True
        self._on_drain()
        threading.Thread(target=self._exit_when_idle, args=(sig, frame), name="drain",
                         daemon=True).start()

    def _exit_when_idle(self, sig, frame) -> None:
        end = time.monotonic() + self._grace_s
        while self._engine.in_flight > 0 and time.monotonic() < end:
            time.sleep(0.05)
        # A forecast leaves the engine as its last message goes out: let the responses send
        # their final bytes (uvicorn's request tasks end) and their clients read them before
        # the port closes, or a client still reading would meet a closed port.
        while self.server_state.tasks and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(min(DRAIN_LINGER_S, max(0.0, end - time.monotonic())))
        log.info("drained (%d requests still in flight); closing the servers",
                 self._engine.in_flight)
        super().handle_exit(sig, frame)


DRAIN_LINGER_S = 0.3  # s: the port stays open this long after the last response went out
M_ARENA_MAX = -8  # glibc's mallopt parameter, as the MALLOC_ARENA_MAX variable sets it


def cap_malloc_arenas(arenas: int) -> None:
    """glibc gives threads their own malloc arenas (up to 8 per core) and keeps freed memory
    in each, so a server with many threads (gRPC's pool, one rollout thread per request)
    grows its RSS for a long while after warm-up. Cap the arenas, as MALLOC_ARENA_MAX does."""
    if arenas <= 0:
        return
    try:
        ctypes.CDLL("libc.so.6").mallopt(M_ARENA_MAX, arenas)
    except (OSError, AttributeError):
        log.info("not glibc: malloc arenas left as they are")


def freeze_heap() -> int:
    """Move every object alive now into the garbage collector's permanent generation
    (``gc.freeze``, after a collection of what is garbage already); the count. Called once
    warm: the modules, the model and the caches then stay out of every later collection,
    whose full passes otherwise walk all of them (224 ms for one, ``docs/profile.md``
    section 15)."""
    gc.collect()
    gc.freeze()
    count = gc.get_freeze_count()
    metrics.GC_FROZEN.set(count)
    return count


def serve(settings: Settings) -> int:
    """Serve until SIGTERM; the exit code. One of several workers (``settings.worker`` set)
    shares both ports with the others (SO_REUSEPORT)."""
    cap_malloc_arenas(settings.malloc_arenas)
    configure_logging(settings.log_level, settings.log_format)
    if settings.worker is not None:
        log.info("worker %d (pid %d)", settings.worker, os.getpid())
    tracing.setup(settings.tracing, settings.otlp_endpoint)
    engine = Engine(settings)
    try:
        grpc_server, health_servicer, grpc_port = build_server(
            settings, engine, shared=settings.worker is not None)
    except RuntimeError as e:  # the port is taken (one process never shares it)
        log.error("gRPC port %d: %s", settings.grpc_port, e)
        engine.close()
        return 1
    grpc_server.start()
    log.info("gRPC listening on %s:%d", settings.host, grpc_port)

    def drain() -> None:
        if not engine.draining.is_set():
            log.info("draining: refusing new work, finishing in-flight requests (grace %.0f s)",
                     settings.shutdown_grace_s)
            engine.draining.set()
            set_serving(health_servicer, False)

    config = uvicorn.Config(create_app(settings, engine), host=settings.host,
                            port=settings.http_port, log_level=settings.log_level.lower(),
                            timeout_graceful_shutdown=int(settings.shutdown_grace_s),
                            access_log=False, log_config=None)  # our handler, our format
    server = DrainingServer(config, engine, drain, settings.shutdown_grace_s)

    exit_code = 0

    def serve_http() -> None:
        nonlocal exit_code
        log.info("HTTP listening on %s:%d (API docs at /docs, the viewer at /viewer/)",
                 settings.host, settings.http_port)
        try:
            server.run(None if settings.worker is None else
                       [shared_socket(settings.host, settings.http_port)])
        except SystemExit as e:  # uvicorn could not start (e.g. the port is taken)
            exit_code = int(e.code or 1)
        except OSError as e:  # a worker's shared port taken by another program
            log.error("HTTP port %d: %s", settings.http_port, e)
            exit_code = 1
        finally:
            drain()
            grpc_server.stop(settings.shutdown_grace_s).wait()
            engine.close()  # ends the batcher's loop on the main thread

    # uvicorn runs on a thread of its own, so it leaves signals to this (main) thread.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, server.handle_exit)
    # `kill -USR1 <pid>`: every thread's stack to stderr, the service going on (for a
    # process that does not stop or answer; tests/servers.py asks before it kills one).
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    http = threading.Thread(target=serve_http, name="http")
    http.start()
    # The main thread loads the model and then runs torch, all of it (service/batcher.py:
    # libgomp serves the initial thread's team best); the warm-up is sent from another.
    if engine.load(batcher_thread=False):
        assert engine.batcher is not None

        def frozen() -> None:
            log.info("%d objects out of the garbage collector's sight", freeze_heap())

        def warm() -> None:
            engine.warm(before_ready=frozen if settings.gc_freeze else None)
            if engine.ready.is_set() and engine.peers is not None:
                engine.peers.mark_ready()
                log.info("warm; ready while every worker is")
                # gRPC health follows the workers' readiness until the drain ends it.
                serving = None
                while not engine.draining.is_set():
                    now = engine.serving()
                    if now != serving:
                        serving = now
                        set_serving(health_servicer, serving)
                    time.sleep(0.5)
                set_serving(health_servicer, False)  # (should a check race the drain's)
            elif engine.serving():
                set_serving(health_servicer, True)
                log.info("ready")

        threading.Thread(target=warm, name="warm-up", daemon=True).start()
        engine.batcher.serve()
    while http.is_alive():  # a timeout, so that signals reach their handlers
        http.join(timeout=0.5)
    tracing.shutdown()
    log.info("stopped")
    return exit_code
