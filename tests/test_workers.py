"""Several serving processes on one pair of ports (``INTERDIFF_WORKERS``, service/workers.py):
both answer, an object registered through one is served by the other, metrics are summed over
them, a worker that dies is started again while the other serves, SIGTERM stops them all
cleanly, and a taken port stops the service at once."""

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from interdiff_client import Client, read_omomo
from model.data import examples
from tests.servers import ROOT, Service, free_port


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(p) for p in f.read().split()]


def _workers_seen(url: str, calls: int) -> dict[str, int]:
    """How many of ``calls`` requests, each on a new connection, each worker answered."""
    seen: dict[str, int] = {}
    for _ in range(calls):
        r = httpx.get(f"{url}/v2/health/live", timeout=10)
        assert r.status_code == 200
        worker = r.headers["x-interdiff-worker"]
        seen[worker] = seen.get(worker, 0) + 1
    return seen


def _counted(url: str, route: str) -> float:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith("interdiff_requests_total{")
               and f'route="{route}"' in line and 'status="200"' in line)


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("workers"), INTERDIFF_WORKERS="2").wait_ready(120)
    yield s
    s.stop()


def test_both_workers_answer_and_share_objects_and_metrics(two, data_root):
    assert len(_children(two.proc.pid)) == 2
    seen = _workers_seen(two.url, 40)
    assert set(seen) == {"0", "1"}, seen  # 40 connections all on one worker: p = 2^-39
    # Ready from one worker (wait_ready) means ready from every worker, over both transports.
    ready = [httpx.get(f"{two.url}/v2/health/ready", timeout=10) for _ in range(20)]
    assert {r.headers["x-interdiff-worker"] for r in ready} == {"0", "1"}
    assert all(r.status_code == 200 for r in ready)
    for _ in range(6):  # new channels, so both workers' health services answer
        with grpc.insecure_channel(two.grpc_target) as channel:
            assert health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(), timeout=10).status == \
                health_pb2.HealthCheckResponse.SERVING

    before = _counted(two.url, "/v2/health/live")
    _workers_seen(two.url, 20)
    # Summed over both workers: one worker's own count would miss the other's share.
    assert _counted(two.url, "/v2/health/live") - before == 20

    # An object registered through one worker, forecast by the other: the shared store.
    mesh = examples.mesh_path(data_root)
    r = httpx.post(f"{two.url}/v1/objects", timeout=120,
                   files={"file": (mesh.name, mesh.read_bytes())})
    assert r.status_code == 201, r.text
    obj, registrar = r.json()["object_id"], r.headers["x-interdiff-worker"]
    past = examples.past_json(examples.pasts(data_root)["held"])
    for _ in range(40):  # new connections until the other worker answers
        r = httpx.post(f"{two.url}/v1/predict", timeout=120, json={
            "object_id": obj, "past": past, "horizon": 30, "steps": 2})
        assert r.status_code == 200, r.text
        if r.headers["x-interdiff-worker"] != registrar:
            break
    assert r.headers["x-interdiff-worker"] != registrar
    frames = r.json()["frames"][0]
    assert len(frames) == 30 and np.isfinite(np.array([f["joints"] for f in frames])).all()
    with Client(two.grpc_target, transport="grpc") as g:
        got = list(g.stream(read_omomo(data_root / "omomo/sequences/sub8_largebox_000.pt",
                                       start=40), obj, horizon=30, samples=2, steps=2))
    assert [w.frames for w in got] == [25, 5]


def test_a_dead_worker_is_started_again_while_the_other_serves(two):
    first = _children(two.proc.pid)
    os.kill(first[0], signal.SIGKILL)
    # The other answers meanwhile (a connection the kernel had queued for the killed worker is
    # reset: a client tries again).
    answers = []
    for _ in range(10):
        try:
            answers.append(httpx.get(f"{two.url}/v2/health/live", timeout=10))
        except httpx.TransportError:
            continue
    assert answers and all(r.status_code == 200 for r in answers)
    # The worker that lives on reports not ready while the other is missing or warming.
    killed = re.search(rf"worker (\d) started \(pid {first[0]}\)",
                       open(two.log.name).read()).group(1)
    end = time.monotonic() + 10
    while True:
        r = httpx.get(f"{two.url}/v2/health/ready", timeout=10)
        if r.status_code == 503 and r.headers["x-interdiff-worker"] != killed:
            break
        assert time.monotonic() < end, "the other worker stayed ready"
        time.sleep(0.05)
    end = time.monotonic() + 90
    while time.monotonic() < end:
        now = _children(two.proc.pid)
        if len(now) == 2 and first[0] not in now:
            seen = _workers_seen(two.url, 20)
            if len(seen) == 2 and httpx.get(f"{two.url}/v2/health/ready").status_code == 200:
                break
        time.sleep(0.5)
    else:
        pytest.fail(f"the killed worker was not replaced: {_children(two.proc.pid)}")
    assert first[1] in _children(two.proc.pid)  # the other went on
    assert f"(pid {first[0]}) exited with -9" in open(two.log.name).read()


def test_sigterm_stops_every_worker_and_exits_0(two):
    # (The module's last test on the shared service: it stops it.)
    kids = _children(two.proc.pid)
    assert len(kids) == 2
    assert two.stop() == 0
    assert not [pid for pid in kids if _running(pid)]


def test_no_worker_outlives_a_killed_supervisor(tmp_path):
    s = Service(tmp_path, INTERDIFF_WORKERS="2").wait_ready(120)
    kids = _children(s.proc.pid)
    s.proc.kill()
    s.proc.wait()
    end = time.monotonic() + 40  # each drains first (nothing in flight)
    while time.monotonic() < end and any(_running(pid) for pid in kids):
        time.sleep(0.2)
    left = [pid for pid in kids if _running(pid)]
    for pid in left:  # where a worker that did not stop was: its threads' stacks, to the log
        os.kill(pid, signal.SIGUSR1)
    time.sleep(1 if left else 0)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    s.stop()
    assert not left, Path(s.log.name).read_text()[-8000:]


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "zombie" not in f.read().lower()
    except FileNotFoundError:
        return False


def _start_beside(listener: socket.socket, tmp_path, **env: str) -> str:
    """Run ``python -m service`` with ``env`` while ``listener`` holds its port; the exit
    code must be 1: its output."""
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    port = str(listener.getsockname()[1])
    env = {"INTERDIFF_HTTP_PORT": str(free_port()), "INTERDIFF_GRPC_PORT": str(free_port()),
           **{k: port if v == "TAKEN" else v for k, v in env.items()}}
    try:
        done = subprocess.run([sys.executable, "-m", "service"], cwd=ROOT, timeout=60,
                              capture_output=True, text=True,
                              env={**os.environ, "INTERDIFF_HOST": "127.0.0.1",
                                   "INTERDIFF_OBJECT_DIR": str(tmp_path / "objects"), **env})
    finally:
        listener.close()
    assert done.returncode == 1, done.stderr[-2000:]
    return done.stderr + done.stdout


def test_a_taken_port_stops_the_service_at_once(tmp_path):
    taken = socket.socket()
    out = _start_beside(taken, tmp_path, INTERDIFF_WORKERS="2", INTERDIFF_HTTP_PORT="TAKEN")
    assert "cannot bind 127.0.0.1:" in out


def test_one_process_does_not_share_a_taken_grpc_port(tmp_path):
    # A listener that would share the port (SO_REUSEPORT, as another worker's): one process
    # refuses it rather than splitting its clients with it.
    taken = socket.socket()
    taken.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    out = _start_beside(taken, tmp_path, INTERDIFF_GRPC_PORT="TAKEN")
    assert "gRPC port " in out and "Failed to bind" in out
