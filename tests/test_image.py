"""The container image, verified (issue 13): built from the Dockerfile, run by compose with its
Redis, healthy by its own health check, a forecast streamed over HTTP and gRPC from outside
the container, and a clean exit on SIGTERM.

Needs a Docker daemon (``.ci/run`` starts one where dockerd is installed); skipped, with the
reason, where none runs. On a machine with no container registry, ``.ci/run`` builds the base
image from Debian's packages (``docker/build-base.sh``) and Redis's on it
(``docker/redis.Dockerfile``) and names them in INTERDIFF_TEST_BASE_IMAGE and
INTERDIFF_TEST_REDIS_IMAGE.
"""

import json
import os
import shutil
import subprocess
import time
import uuid

import numpy as np
import pytest

from interdiff_client import Client, read_omomo
from tests.servers import ROOT, free_port

pytestmark = pytest.mark.slow
IMAGE = "interdiff:0.1.0"


def _run(*args: str, timeout: float = 120, check: bool = True, **kw):
    return subprocess.run(list(args), cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, check=check, **kw)


def _compose() -> list[str]:
    if shutil.which("docker") and _run("docker", "compose", "version",
                                       check=False).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("no docker compose (neither the plugin nor docker-compose)")


@pytest.fixture(scope="module")
def image():
    if shutil.which("docker") is None:
        pytest.skip("no docker CLI on this machine")
    info = _run("docker", "info", check=False, timeout=30)
    if info.returncode != 0:
        pytest.skip(f"no Docker daemon reachable (DOCKER_HOST="
                    f"{os.environ.get('DOCKER_HOST', 'default')}): {info.stderr.strip()[:200]}")
    base = os.environ.get("INTERDIFF_TEST_BASE_IMAGE", "python:3.11-slim")
    args = ["docker", "build", "--network", "host", "--build-arg", f"BASE={base}",
            "--build-arg", "COMMIT=test", "-t", IMAGE, "."]
    if os.environ.get("INTERDIFF_TEST_TORCH_INDEX"):
        args[2:2] = ["--build-arg", f"TORCH_INDEX={os.environ['INTERDIFF_TEST_TORCH_INDEX']}"]
    built = _run(*args, timeout=2400, check=False)
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    return IMAGE


def test_image_is_lean_non_root_and_labelled(image):
    config = json.loads(_run("docker", "image", "inspect", image, "--format",
                             "{{json .Config}}").stdout)
    assert config["User"] == "interdiff"
    assert "/v2/health/ready" in " ".join(config["Healthcheck"]["Test"])
    assert config["Labels"]["org.opencontainers.image.revision"] == "test"
    assert config["Labels"]["org.opencontainers.image.version"] == "0.1.0"
    size = int(_run("docker", "image", "inspect", image, "--format", "{{.Size}}").stdout)
    print(f"\nimage {image}: {size / 1e9:.2f} GB")
    tools = _run("docker", "run", "--rm", "--entrypoint", "sh", image, "-c",
                 "command -v gcc cc make pip3 || true; python -c 'import grpc_tools' 2>&1 "
                 "| tail -1").stdout
    assert "gcc" not in tools and "make" not in tools
    assert "No module named 'grpc_tools'" in tools  # no code generator at run time
    # The geometry loops were compiled at build time into the service user's numba cache.
    cached = _run("docker", "run", "--rm", "--entrypoint", "sh", image, "-c",
                  "ls \"$NUMBA_CACHE_DIR\"/*/*.nbi 2>/dev/null | wc -l").stdout
    assert int(cached.strip()) >= 6, cached


def test_compose_serves_and_stops_cleanly(image, data_root):
    compose = _compose()
    http_port, grpc_port = free_port(), free_port()
    env = {**os.environ, "REDIS_PASSWORD": uuid.uuid4().hex,
           "INTERDIFF_HOST_HTTP_PORT": str(http_port),
           "INTERDIFF_HOST_GRPC_PORT": str(grpc_port)}
    if os.environ.get("INTERDIFF_TEST_REDIS_IMAGE"):
        env["INTERDIFF_REDIS_IMAGE"] = os.environ["INTERDIFF_TEST_REDIS_IMAGE"]
    project = ["-p", f"interdifftest{uuid.uuid4().hex[:8]}"]
    up = _run(*compose, *project, "up", "-d", "--no-build", env=env, timeout=300, check=False)
    assert up.returncode == 0, up.stderr[-2000:]
    try:
        container = _run(*compose, *project, "ps", "-q", "interdiff", env=env).stdout.strip()
        status, end = "", time.monotonic() + 240
        while status != "healthy" and time.monotonic() < end:
            time.sleep(3)
            status = _run("docker", "inspect", "-f", "{{.State.Health.Status}}", container,
                          check=False).stdout.strip()
        logs = _run("docker", "logs", container, check=False)
        assert status == "healthy", logs.stdout[-2000:] + logs.stderr[-2000:]
        past = read_omomo(data_root / "omomo/sequences/sub8_largebox_000.pt", start=40)
        mesh = data_root / "omomo/objects/largebox/largebox.obj"
        with Client(f"http://127.0.0.1:{http_port}") as c:
            obj = c.register_object(mesh)["object_id"]
            windows = list(c.stream(past, obj, horizon=30, steps=5))
        assert [w.frames for w in windows] == [25, 5]
        with Client(f"127.0.0.1:{grpc_port}", transport="grpc") as g:
            assert g.get_object(obj)["object_id"] == obj  # the object, through Redis
            stream = g.stream(past, obj, horizon=30, samples=2, steps=5)
            got = list(stream)
        assert [w.frames for w in got] == [25, 5] and stream.summary["samples"] == 2
        assert all(np.isfinite(w.joints).all() for w in got)
        # SIGTERM (docker stop): the service drains and exits 0 within the grace.
        _run("docker", "stop", "-t", "40", container, timeout=60)
        code = _run("docker", "inspect", "-f", "{{.State.ExitCode}}", container).stdout
        assert code.strip() == "0", _run("docker", "logs", container, check=False).stderr[-2000:]
    finally:
        _run(*compose, *project, "down", "-v", env=env, timeout=120, check=False)
