"""The Python client and the ``interdiff`` command line against a real service process, over
HTTP and gRPC alike (issue 12): register, predict, stream, typed errors, retries, the API key.
"""

import asyncio
import json
import logging
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from interdiff_client import (
    AsyncClient,
    Client,
    InvalidArgument,
    NotFound,
    Unauthenticated,
    read_omomo,
)
from interdiff_client.forecast import Forecast
from tests.servers import ROOT, RedisServer, Service, in_flight

TAKE = "omomo/sequences/sub8_largebox_000.pt"
MESH = "omomo/objects/largebox/largebox.obj"
KEY = "client-test-key"


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("client"), INTERDIFF_API_KEYS=KEY).wait_ready()
    yield s
    s.stop()


def _address(service, transport: str) -> str:
    return service.url if transport == "http" else service.grpc_target


@pytest.fixture(params=["http", "grpc"])
def client(request, service):
    with Client(_address(service, request.param), api_key=KEY,
                transport=request.param) as c:
        yield c


@pytest.fixture(scope="module")
def past(data_root):
    return read_omomo(data_root / TAKE, start=60)


def test_register_predict_and_stream(client, data_root, past):
    mesh = client.register_object(data_root / MESH)
    assert mesh["kind"] == "mesh" and mesh["name"] == "largebox"
    points = np.load(data_root / "omomo/objects/smallbox/sample_points.npy")
    cloud = client.register_object(points, name="smallbox")
    assert cloud["kind"] == "points" and cloud["name"] == "smallbox"
    assert client.get_object(mesh["object_id"]) == mesh
    f = client.predict(past, mesh["object_id"], horizon=30, samples=2, steps=4, seed=11)
    assert f.joints.shape == (2, 30, 22, 3)
    assert f.object_rotation.shape == (2, 30, 4) and f.object_translation.shape == (2, 30, 3)
    assert [w["frames"] for w in f.windows] == [25, 5]
    assert all(len(w["plausibility"]) == 2 for w in f.windows)
    assert f.summary["seed"] == 11 and f.consensus in (0, 1) and f.past is past
    assert f.summary["correction_mode"] == "guidance"  # the default the folds chose (issue 11)
    # The stream of the same seeded request: the same frames, window by window.
    stream = client.stream(past, mesh["object_id"], horizon=30, samples=2, steps=4, seed=11)
    windows = list(stream)
    assert [(w.index, w.first_frame, w.frames) for w in windows] == [(0, 0, 25), (1, 25, 5)]
    assert stream.summary["windows"] == 2
    whole = Forecast.from_windows(windows, stream.summary)
    np.testing.assert_allclose(whole.joints, f.joints, atol=1e-5)
    np.testing.assert_allclose(whole.object_translation, f.object_translation, atol=1e-5)


def test_errors_are_typed_with_their_field(client, past):
    with pytest.raises(NotFound) as e:
        client.get_object("obj_" + "0" * 24)
    assert e.value.field == "object_id" and e.value.status == 404
    with pytest.raises(NotFound):
        list(client.stream(past, "obj_" + "0" * 24, horizon=5, steps=2))
    obj = client.register_object(np.eye(4, 3), name="tetra")["object_id"]
    with pytest.raises(InvalidArgument) as e:
        client.predict(past, obj, horizon=100000)
    assert e.value.field == "horizon" and e.value.code == "invalid_argument"


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_api_key_is_sent_and_required(service, transport):
    with Client(_address(service, transport), transport=transport) as c, \
            pytest.raises(Unauthenticated):
        c.register_object(np.eye(4, 3))


def test_async_stream(service, past):
    async def run() -> tuple[list, dict]:
        async with AsyncClient(service.url, api_key=KEY) as c:
            obj = (await c.register_object(np.eye(4, 3), name="tetra"))["object_id"]
            got = [w async for w in c.stream(past, obj, horizon=30, steps=2)]
            return got, await c.health()

    windows, health = asyncio.run(run())
    assert [w.frames for w in windows] == [25, 5] and health["ready"]


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_full_queue_is_retried_until_it_frees(tmp_path, past, transport, caplog):
    """One request admitted at a time: a second, sent while a long one runs, is refused with
    429 / RESOURCE_EXHAUSTED and retried by the client until the first is done."""
    s = Service(tmp_path, INTERDIFF_QUEUE_SIZE="1").wait_ready()
    try:
        with Client(_address(s, transport), transport=transport, backoff=0.2,
                    retries=30) as c:
            obj = c.register_object(np.eye(4, 3))["object_id"]
            long = threading.Thread(target=c.predict, args=(past, obj),
                                    kwargs={"horizon": 200, "steps": 100, "samples": 4,
                                            "sampler": "ddpm"})  # every step run: ~1.4 s
            long.start()
            # Sent only once the long one is admitted (a fixed sleep raced it on a fast machine).
            end = time.monotonic() + 30
            while in_flight(s.url) < 1 and long.is_alive() and time.monotonic() < end:
                time.sleep(0.01)
            assert in_flight(s.url) == 1, "the long request was never seen admitted"
            with caplog.at_level(logging.INFO, "interdiff_client.client"):
                f = c.predict(past, obj, horizon=5, steps=2)
            long.join()
        assert f.frames == 5
        assert any("resource_exhausted" in r.message for r in caplog.records)
    finally:
        s.stop()


def test_store_outage_is_retried_until_it_returns(tmp_path, past, caplog):
    """Redis down: registering answers 503 (UNAVAILABLE) and the client retries; Redis back on
    the same port: the registration goes through."""
    redis = RedisServer().start()
    s = Service(tmp_path, INTERDIFF_REDIS_URL=redis.url).wait_ready()
    back = RedisServer(redis.port)
    timer = threading.Timer(1.5, back.start)
    try:
        redis.stop()
        timer.start()
        with Client(s.url, backoff=0.3, retries=20) as c, \
                caplog.at_level(logging.INFO, "interdiff_client.client"):
            summary = c.register_object(np.eye(4, 3) * 0.2)
        assert summary["kind"] == "points"
        assert any("unavailable" in r.message for r in caplog.records)
    finally:
        timer.join()
        s.stop()
        back.stop()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "interdiff_client.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_command_line(service, data_root, tmp_path):
    base = ["--url", service.url, "--api-key", KEY]
    r = _cli(*base, "--json", "health")
    assert r.returncode == 0 and json.loads(r.stdout)["ready"]
    r = _cli(*base, "register", str(data_root / MESH))
    assert r.returncode == 0, r.stderr
    obj = r.stdout.strip()
    assert obj.startswith("obj_")
    out = tmp_path / "forecast.npz"
    r = _cli(*base, "--json", "predict", "--object", obj, "--past", str(data_root / TAKE),
             "--start", "30", "--horizon", "30", "--samples", "2", "--steps", "3",
             "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["frames"] == 30
    assert r.stderr == ""  # piped: no progress bar
    f = Forecast.load(out)
    assert f.joints.shape == (2, 30, 22, 3) and len(f.past) == 10
    r = _cli("export", str(out), "--to", str(tmp_path / "f.glb"), "--mesh",
             str(data_root / MESH))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "f.glb").read_bytes()[:4] == b"glTF"
    r = _cli(*base, "--json", "predict", "--object", "obj_" + "0" * 24, "--past",
             str(data_root / TAKE), "--out", str(out))
    assert r.returncode == 1
    assert json.loads(r.stderr)["code"] == "not_found"
    r = _cli(*base, "predict", "--object", obj, "--past", str(tmp_path / "f.glb"))
    assert r.returncode == 1 and "expected .npz" in r.stderr
