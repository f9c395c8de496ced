"""Several serving processes on the same two ports (``INTERDIFF_WORKERS`` > 1).

Why. One serving process runs its Python (HTTP, gRPC, the per-window work between the
network calls) under one interpreter lock, and under many clients that lock, not the cores,
is what a busy service waits on (``docs/workers.md``). So this process, the supervisor, starts
``workers`` copies of the service (``service/server.py``), each with the model and its share
of the cores' torch threads, each binding both ports with SO_REUSEPORT so that the kernel
spreads new connections over them. The objects they serve are in the shared store (Redis or
the object directory), as for replicas.

The supervisor imports no torch. It holds both ports bound (not listening) while it runs, so
another program cannot take them, and fails at once if one is taken. Prometheus metrics are
summed over the workers (prometheus-client's multiprocess mode: a fresh directory for their
values; ``/metrics`` on any worker reports all of them), and a worker reports ready only while
every worker is (``Peers``). SIGTERM and SIGINT go to every
worker, which drains as a single process does; the supervisor exits when they all have, 0 if
they all exited 0. A worker that dies is started again; one that dies within
``EARLY_EXIT_S`` of its start ``EARLY_EXITS`` times in a row (a bad setting, a taken port)
stops the service with its exit code.
"""

from __future__ import annotations

import ctypes
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from service.request_ids import configure_logging
from service.settings import Settings

log = logging.getLogger("service.workers")

EARLY_EXIT_S = 30.0  # s: a worker that exits sooner after its start counts as failing to start
EARLY_EXITS = 3  # such exits in a row of one worker stop the service
RESTART_DELAY_S = 1.0  # s: before a worker that died is started again
KILL_AFTER_S = 15.0  # s past the drain's grace: workers still running are killed


@dataclass(frozen=True)
class Peers:
    """The workers' readiness, shared through marker files in the supervisor's directory:
    each worker marks itself ready (its pid) when warm, and reports ready only while every
    worker's mark names a live process, so that a readiness probe never passes while some
    worker still warms or is being started again."""

    root: Path
    count: int
    index: int

    def mark_ready(self) -> None:
        tmp = self.root / f".ready-{self.index}.{os.getpid()}"
        tmp.write_text(str(os.getpid()))
        tmp.replace(self.root / f"ready-{self.index}")

    def all_ready(self) -> bool:
        for k in range(self.count):
            try:
                os.kill(int((self.root / f"ready-{k}").read_text()), 0)
            except (OSError, ValueError):  # no mark, or its process is gone
                return False
        return True


def worker_count(settings: Settings) -> int:
    """How many workers ``settings`` asks for: ``workers``, or one per usable core for 0."""
    return settings.workers or len(os.sched_getaffinity(0))


def torch_threads(settings: Settings, workers: int) -> int:
    """Each worker's torch threads: the setting, or the usable cores shared out (at least 1),
    so that the workers' OpenMP teams do not outnumber the cores (``service/batcher.py``)."""
    return settings.torch_threads or max(1, len(os.sched_getaffinity(0)) // workers)


def shared_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) with SO_REUSEPORT, not listening: each worker binds
    its own (the kernel spreads new connections over those that listen), and the supervisor
    holds one so that a program without SO_REUSEPORT cannot take the port; OSError if it is
    taken."""
    family, kind, proto, _, address = socket.getaddrinfo(
        host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind(address)
    return sock


PR_SET_PDEATHSIG = 1  # prctl(2): the signal a process gets when its parent thread dies


def _term_on_parent_death() -> None:
    """In a new worker before it runs Python's service: SIGTERM when the supervisor dies."""
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class _Worker:
    index: int
    proc: subprocess.Popen
    started: float
    early_exits: int = 0


def supervise(settings: Settings) -> int:
    """Run ``worker_count(settings)`` workers until SIGTERM (or SIGINT); the exit code."""
    configure_logging(settings.log_level, settings.log_format)
    n = worker_count(settings)
    if 0 in (settings.http_port, settings.grpc_port):
        log.error("several workers need fixed ports (INTERDIFF_HTTP_PORT and "
                  "INTERDIFF_GRPC_PORT are %d and %d)", settings.http_port, settings.grpc_port)
        return 2
    try:
        held = [shared_socket(settings.host, port)
                for port in (settings.http_port, settings.grpc_port)]
    except OSError as e:
        log.error("cannot bind %s:%d and %d: %s", settings.host, settings.http_port,
                  settings.grpc_port, e)
        return 1
    run_dir = Path(tempfile.mkdtemp(prefix="interdiff-workers-"))
    metrics_dir = run_dir / "metrics"
    metrics_dir.mkdir()
    env = {**os.environ, "INTERDIFF_WORKERS": str(n), "INTERDIFF_WORKER_DIR": str(run_dir),
           "INTERDIFF_TORCH_THREADS": str(torch_threads(settings, n)),
           "PROMETHEUS_MULTIPROC_DIR": str(metrics_dir)}

    def start(index: int) -> _Worker:
        # Its own process group: a terminal's Ctrl-C reaches the supervisor only, which
        # passes one SIGINT on (two would skip the drain); SIGTERM to it should the
        # supervisor die, so that no worker outlives it holding the ports.
        proc = subprocess.Popen([sys.executable, "-m", "service"],
                                env={**env, "INTERDIFF_WORKER": str(index)},
                                process_group=0, preexec_fn=_term_on_parent_death)
        log.info("worker %d started (pid %d)", index, proc.pid)
        return _Worker(index, proc, time.monotonic())

    stopping: list[float] = []  # when the first signal came

    def on_signal(sig: int, _frame) -> None:
        if not stopping:
            log.info("stopping: %s to %d workers", signal.Signals(sig).name, len(workers))
            stopping.append(time.monotonic())
        for w in workers:  # a second signal too: the workers skip their drain
            if w.proc.poll() is None:
                w.proc.send_signal(sig)

    workers: list[_Worker] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    code = 0
    try:
        workers = [start(k) for k in range(n)]
        log.info("%d workers on HTTP %s:%d and gRPC %s:%d, %s torch threads each", n,
                 settings.host, settings.http_port, settings.host, settings.grpc_port,
                 env["INTERDIFF_TORCH_THREADS"])
        code = _watch(workers, start, stopping, settings.shutdown_grace_s, run_dir)
    finally:
        for w in workers:
            if w.proc.poll() is None:
                w.proc.kill()
                w.proc.wait()
        for sock in held:
            sock.close()
        shutil.rmtree(run_dir, ignore_errors=True)
    log.info("stopped")
    return code


def _watch(workers: list[_Worker], start, stopping: list[float], grace_s: float,
           run_dir: Path) -> int:
    """Restart workers that die until told to stop, then wait for all; the exit code."""
    from prometheus_client import multiprocess

    code = 0
    while True:
        if stopping and all(w.proc.poll() is not None for w in workers):
            return code or (1 if any(w.proc.returncode for w in workers) else 0)
        if stopping and time.monotonic() > stopping[0] + grace_s + KILL_AFTER_S:
            log.error("workers still running %.0f s after SIGTERM; killing them",
                      grace_s + KILL_AFTER_S)
            return 1
        for k, w in enumerate(workers):
            rc = w.proc.poll()
            if rc is None or stopping:
                continue
            multiprocess.mark_process_dead(w.proc.pid, str(run_dir / "metrics"))
            (run_dir / f"ready-{w.index}").unlink(missing_ok=True)
            early = time.monotonic() - w.started < EARLY_EXIT_S
            log.warning("worker %d (pid %d) exited with %d%s; starting it again", w.index,
                        w.proc.pid, rc, " soon after its start" if early else "")
            if early and w.early_exits + 1 >= EARLY_EXITS:
                log.error("worker %d exited %d times in a row soon after its start; stopping",
                          w.index, EARLY_EXITS)
                stopping.append(time.monotonic())
                for other in workers:
                    if other.proc.poll() is None:
                        other.proc.send_signal(signal.SIGTERM)
                code = rc or 1
                break
            time.sleep(RESTART_DELAY_S)
            if stopping:  # a signal came meanwhile
                break
            workers[k] = start(w.index)
            workers[k].early_exits = w.early_exits + 1 if early else 0
        time.sleep(0.2)
