"""Hardening (issue 9): every class of failure found by attacking a real service process.

Each test names its class: 1 bad input, 2 unbounded work, 3 work outliving its client,
4 non-finite answers, 5 drain and durability, 6 consistency. They run against a real server
process with its own Redis; the worker-limit tests run the real worker process.
"""

from __future__ import annotations

import json
import signal
import socket
import struct
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import redis
import torch
import trimesh

from model.data import procedural
from model.objects import ObjectError
from service.derivation import MeshFile, PointCloud, Workers
from service.engine import Engine, PredictParams
from service.errors import OutOfRange
from service.grpc_gen.interdiff.v1 import interdiff_pb2 as pb
from service.grpc_gen.interdiff.v1 import interdiff_pb2_grpc as pb_grpc
from service.settings import Settings
from tests.servers import RedisServer, Service, in_flight, tiny_checkpoint, tiny_corrector

KEY = "k-hardening"
AUTH = {"authorization": f"Bearer {KEY}"}
BOX = procedural.box_points((0.3, 0.33, 0.3), count=300).tolist()


def past(frames: int = 12) -> dict:
    seq = procedural.carry(frames=frames, heading=0.3, start=(1.0, 2.0))
    return {"joints": seq.joints.tolist(), "object_rotation": seq.object_rotation.tolist(),
            "object_translation": seq.object_translation.tolist()}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A keyed service on its own Redis (so the tests may flush it)."""
    tmp = tmp_path_factory.mktemp("hardening")
    rs = RedisServer().start()
    s = Service(tmp, INTERDIFF_REDIS_URL=rs.url, INTERDIFF_API_KEYS=KEY,
                INTERDIFF_STORE_CHECK_S="0.5").wait_ready()
    yield s, rs
    s.stop()
    rs.stop()


@pytest.fixture
def client(stack):
    return httpx.Client(base_url=stack[0].url, timeout=60, headers=AUTH)


def register(c: httpx.Client, points=BOX) -> str:
    r = c.post("/v1/objects", json={"points": points})
    assert r.status_code == 201, r.text
    return r.json()["object_id"]


def glb(doc: dict) -> bytes:
    """A GLB holding only a JSON chunk (enough for the counts check)."""
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    return struct.pack("<4sII", b"glTF", 2, 20 + len(js)) + struct.pack("<II", len(js),
                                                                         0x4E4F534A) + js


# 1. Bad input gives a 4xx naming the field, never a 500.

def test_ragged_and_overflowing_points_are_refused(client, stack):
    r = client.post("/v1/objects", json={"points": [[0, 0, 0], [1, 1], [0, 1, 0], [1, 0, 1]]})
    assert r.status_code == 422 and r.json()["field"] == "points.1", r.text
    overflow = [[0.0, 0.0, 0.0], [1e39, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    r = client.post("/v1/objects", json={"points": overflow})
    assert r.status_code == 422 and r.json()["field"] == "points.1.0", r.text
    # The same through gRPC, where no schema stands in front: refused by the asset itself.
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(stack[0].grpc_target))
    with pytest.raises(grpc.RpcError) as e:
        stub.RegisterObject(pb.RegisterObjectRequest(points=pb.PointCloud(
            xyz=np.ravel([[0, 0, 0], [1e39, 0, 0], [0, 1, 0], [0, 0, 1]]).tolist())),
            metadata=[("authorization", f"Bearer {KEY}")])
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.details().startswith("points.xyz: ")


def test_long_object_ids_and_odd_header_bytes(client, stack):
    r = client.get("/v1/objects/" + "a" * 5000)
    assert r.status_code == 422 and r.json()["field"] == "object_id", r.text
    r = client.post("/v1/predict", json={"object_id": "obj_" + "f" * 5000, "past": past()})
    assert r.status_code == 422 and r.json()["field"] == "object_id"
    # A header byte that is not UTF-8, and a key that is not ASCII: refusals, not crashes.
    raw = httpx.Client(base_url=stack[0].url, timeout=30)
    assert raw.get("/v2/health/live", headers={"x-odd": b"\xff\xfe"}).status_code == 200
    r = raw.get("/v2/models/interdiff", headers={"authorization": b"Bearer \xff\xfe"})
    assert r.status_code == 401 and r.json()["code"] == "unauthenticated"
    r = raw.get("/v2/models/interdiff", headers={"authorization": "Bearer ключ".encode()})
    assert r.status_code == 401


def test_parse_errors_do_not_leak_parser_text(client):
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
           "accessors": [{"count": 3, "componentType": 5126, "type": "VEC3",
                          "bufferView": 0}],
           "bufferViews": [{"buffer": 0, "byteLength": 36}], "buffers": [{"byteLength": 36}]}
    r = client.post("/v1/objects", files={"file": ("broken.glb", glb(doc))})
    assert r.status_code == 422, r.text
    assert r.json() == {"error": "file: not a readable GLB mesh", "field": "file",
                        "code": "invalid_argument"}


# 2. Unbounded work and memory.

def test_chunked_body_over_the_limit_is_refused_while_it_arrives(stack):
    """5 MiB of a chunked body, never finished: the 413 must come while it is still
    arriving (a server that reads the whole body first would wait for the rest)."""
    s = stack[0]
    with socket.create_connection(("127.0.0.1", s.http_port), timeout=10) as sock:
        sock.sendall(f"POST /v1/predict HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {KEY}"
                     "\r\ncontent-type: application/json\r\ntransfer-encoding: chunked\r\n\r\n"
                     .encode())
        chunk = b"%x\r\n%s\r\n" % (1024 * 1024, b" " * (1024 * 1024))
        try:
            for _ in range(5):
                sock.sendall(chunk)
        except OSError:
            pass  # the server may close once it has answered
        answer = b""
        while not answer.endswith(b"}"):
            part = sock.recv(4096)
            if not part:
                break
            answer += part
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b'"code":"invalid_argument"' in answer


@pytest.mark.parametrize("name,data", [
    ("coincident.obj", b"v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n"),
    ("chain.glb", glb({"asset": {"version": "2.0"}, "meshes": [],
                       "nodes": [{"children": [i + 1]} for i in range(199)] + [{}]})),
    ("primitives.glb", glb({"asset": {"version": "2.0"}, "nodes": [{"mesh": 0}],
                            "meshes": [{"primitives": [{"attributes": {}}] * 2000}]})),
    ("instances.glb", glb({"asset": {"version": "2.0"},
                           "accessors": [{"count": 150_000}],
                           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
                           "nodes": [{"children": list(range(1, 9))}] +
                                    [{"mesh": 0}] * 8})),
    ("huge.ply", b"ply\nformat ascii 1.0\nelement vertex 900000000\nproperty float x\n"
                 b"end_header\n"),
])
def test_hostile_meshes_are_refused_fast(client, name, data):
    t0 = time.perf_counter()
    r = client.post("/v1/objects", files={"file": (name, data)})
    assert r.status_code == 422 and r.json()["field"] == "file", r.text
    assert time.perf_counter() - t0 < 5


def test_coincident_points_are_refused(client):
    r = client.post("/v1/objects", json={"points": [[0.5, 0.5, 0.5]] * 5000})
    assert r.status_code == 422 and "no extent" in r.json()["error"]


def test_derivation_worker_enforces_its_time_and_memory_limits():
    sphere = trimesh.creation.icosphere(subdivisions=4).export(file_type="ply")
    source = MeshFile(sphere, "ply", "sphere", 200_000)
    # First a derivation within its limits, which also starts the workers' process server,
    # so that the timed call below measures the limit, not that start (seconds on a busy
    # machine).
    ok = Workers(timeout_s=60, memory_bytes=2**30).run(source, 256, 16)
    assert ok.asset.kind == "mesh" and ok.points.points.shape == (256, 3)
    assert ok.sdf.values.shape == (16, 16, 16)
    slow = Workers(timeout_s=0.05, memory_bytes=2**30)
    t0 = time.perf_counter()
    with pytest.raises(ObjectError, match="took over 0.05 s"):
        slow.run(source, 2048, 64)
    assert time.perf_counter() - t0 < 5
    tight = Workers(timeout_s=60, memory_bytes=4 * 2**20)
    with pytest.raises(ObjectError, match="more than 4 MiB|memory limit"):
        tight.run(source, 2048, 64)
    # Errors the worker finds come back with their field.
    with pytest.raises(ObjectError) as e:
        Workers(timeout_s=60, memory_bytes=2**30).run(
            PointCloud(np.zeros((10, 3)), "flat"), 64, 8)
    assert e.value.field == "points"


def test_sigusr1_writes_every_threads_stack_to_the_log_and_the_service_goes_on(client, stack):
    """What tests/servers.py asks of a service that does not stop before it kills it."""
    s = stack[0]
    log = Path(s.log.name)
    before = log.read_text()
    s.proc.send_signal(signal.SIGUSR1)
    end = time.monotonic() + 10
    while "Thread 0x" not in log.read_text()[len(before):] and time.monotonic() < end:
        time.sleep(0.1)
    dump = log.read_text()[len(before):]
    assert "Thread 0x" in dump and 'File "' in dump, dump[-2000:]
    assert s.proc.poll() is None
    assert client.get("/v2/health/ready").status_code == 200


# 3. Work that outlives its client.

def test_one_shot_predict_stops_when_its_client_disconnects(client, stack):
    oid = register(client)
    long = {"object_id": oid, "past": past(), "horizon": 300, "samples": 10, "steps": 1000}
    with pytest.raises(httpx.TimeoutException):
        client.post("/v1/predict", json=long, timeout=1.5)
    end = time.monotonic() + 5
    while in_flight(stack[0].url) > 0 and time.monotonic() < end:
        time.sleep(0.1)
    assert in_flight(stack[0].url) == 0


# 4. Non-finite answers.

def test_out_of_range_pasts_get_422_not_nan(client):
    oid = register(client)
    far = past()
    far["joints"] = (np.asarray(far["joints"]) + 1e30).tolist()
    for route in ("/v1/predict", "/v1/predict/stream"):
        r = client.post(route, json={"object_id": oid, "past": far, "steps": 2})
        assert r.status_code == 422 and r.json()["field"].startswith("past.joints"), r.text


def test_a_forecast_that_is_not_finite_is_refused(tmp_path):
    """A model that answers NaN (here: weights set to NaN) never reaches a caller as NaN."""
    ckpt = torch.load(tiny_checkpoint(tmp_path / "nan.pt"), weights_only=False)
    ckpt["model"] = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                     for k, v in ckpt["model"].items()}
    torch.save(ckpt, tmp_path / "nan.pt")
    engine = Engine(Settings(diffusion_checkpoint=tmp_path / "nan.pt",
                             corrector_checkpoint=tiny_corrector(tmp_path / "c.pt"),
                             object_dir=tmp_path / "objects", surface_points=128,
                             sdf_resolution=12, default_steps=2))
    try:
        engine.load_and_warm()
        assert engine.ready.is_set(), engine.load_error
        oid = engine.register(PointCloud(np.asarray(BOX), "box"))["object_id"]
        p = past()
        with pytest.raises(OutOfRange) as e:
            list(engine.rollout(PredictParams(oid, p["joints"], p["object_rotation"],
                                              p["object_translation"], steps=2)))
        assert e.value.field == "past" and e.value.http_status == 422
        assert engine.in_flight == 0
    finally:
        engine.close()


# 5. Drain and durability.

def test_an_object_lost_from_redis_is_saved_again(client, stack):
    s, rs = stack
    oid = register(client, (np.asarray(BOX) * 1.5).tolist())
    r = redis.Redis.from_url(rs.url)
    assert r.exists(f"interdiff:object:{oid}")
    r.flushall()  # our own Redis: as if restarted without persistence
    end = time.monotonic() + 5
    while not r.exists(f"interdiff:object:{oid}") and time.monotonic() < end:
        time.sleep(0.1)
    assert r.exists(f"interdiff:object:{oid}"), "not saved again within 5 s"
    assert "interdiff_objects_resaved_total 1" in httpx.get(f"{s.url}/metrics").text or \
        "interdiff_objects_resaved_total 2" in httpx.get(f"{s.url}/metrics").text


def test_sigterm_keeps_answering_503_until_in_flight_work_ends(tmp_path):
    s = Service(tmp_path, INTERDIFF_SHUTDOWN_GRACE_S="60").wait_ready()
    c = httpx.Client(base_url=s.url, timeout=120)
    oid = register(c)
    lines: list[str] = []

    def stream() -> None:
        with c.stream("POST", "/v1/predict/stream", json={
                "object_id": oid, "past": past(), "horizon": 100, "steps": 1000,
                "samples": 2}) as r:
            lines.extend(r.iter_lines())

    t = threading.Thread(target=stream)
    t.start()
    time.sleep(1.0)
    s.proc.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    during = [httpx.get(f"{s.url}/v2/health/ready", timeout=5) for _ in range(3)]
    refused = httpx.post(f"{s.url}/v1/predict", json={"object_id": oid, "past": past()},
                         timeout=5)
    t.join(60)
    assert all(r.status_code == 503 and r.json()["draining"] for r in during)
    assert refused.status_code == 503 and refused.json()["code"] == "unavailable"
    assert json.loads(lines[-1])["type"] == "summary"  # the stream in flight finished
    assert s.proc.wait(30) == 0


# 6. Consistency between transports and with the documents.

def test_grpc_needs_the_bearer_scheme_like_http(stack):
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(stack[0].grpc_target))
    req = pb.GetObjectRequest(object_id="obj_" + "0" * 24)
    with pytest.raises(grpc.RpcError) as e:
        stub.GetObject(req, metadata=[("authorization", KEY)])  # a bare key
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with pytest.raises(grpc.RpcError) as e:
        stub.GetObject(req, metadata=[("authorization", f"Bearer {KEY}")])
    assert e.value.code() == grpc.StatusCode.NOT_FOUND


def test_open_paths_are_exact(stack):
    raw = httpx.Client(base_url=stack[0].url, timeout=30)
    for path in ("/v2/health/live", "/v2/health/ready", "/openapi.json", "/docs", "/metrics"):
        assert raw.get(path).status_code == 200, path
    for path in ("/v2/health/anything", "/docsx", "/openapi.json.bak", "/metricsx"):
        assert raw.get(path).status_code == 401, path


def test_openapi_tells_the_truth(client):
    spec = client.get("/openapi.json").json()
    metrics = spec["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert len(metrics) == 1 and next(iter(metrics)).startswith("text/plain")
    register_op = spec["paths"]["/v1/objects"]["post"]
    assert "201" in register_op["responses"] and "200" not in register_op["responses"]
    for path, ops in spec["paths"].items():
        for op in ops.values():
            for status, resp in op["responses"].items():
                if status[0] in "45" and path != "/v2/health/ready":
                    ref = resp["content"]["application/json"]["schema"]["$ref"]
                    assert ref.endswith("/ErrorBody"), (path, status)
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    past_schema = spec["components"]["schemas"]["Past"]["properties"]["joints"]
    assert past_schema["minItems"] == 10 and past_schema["items"]["minItems"] == 22
    html = client.get("/docs").text
    assert "cdn.jsdelivr" not in html and "/docs/static/swagger-ui-bundle.js" in html
    assert client.get("/docs/static/swagger-ui-bundle.js").status_code == 200


def test_every_error_has_the_one_schema(client):
    for r in (client.get("/nope"), client.delete("/v1/objects"),
              client.post("/v1/objects", content=b"--x\r\n", headers={
                  "content-type": "multipart/form-data; boundary=x"}),
              client.post("/v1/predict", json={"object_id": "obj_" + "0" * 24,
                                               "past": past()})):
        assert r.status_code >= 400
        body = r.json()
        assert set(body) == {"error", "field", "code"}, body


def test_registration_limits_are_the_same_over_both_transports(tmp_path):
    """One check in the engine: HTTP and gRPC refuse the same over-limit uploads."""
    s = Service(tmp_path, INTERDIFF_MAX_POINTS="50", INTERDIFF_MAX_MESH_BYTES="2000").wait_ready()
    try:
        c = httpx.Client(base_url=s.url, timeout=60)
        stub = pb_grpc.InterDiffStub(grpc.insecure_channel(s.grpc_target))
        many = BOX[:60]
        r = c.post("/v1/objects", json={"points": many})
        assert r.status_code == 422 and r.json()["field"] == "points", r.text
        with pytest.raises(grpc.RpcError) as e:
            stub.RegisterObject(pb.RegisterObjectRequest(points=pb.PointCloud(
                xyz=np.ravel(many).tolist())))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.details().startswith("points.xyz: 60 points")
        big = trimesh.creation.icosphere(subdivisions=3).export(file_type="stl")
        assert len(big) > 2000
        r = c.post("/v1/objects", files={"file": ("ball.stl", big)})
        assert r.status_code == 413 and r.json()["code"] == "invalid_argument"
        with pytest.raises(grpc.RpcError) as e:
            stub.RegisterObject(pb.RegisterObjectRequest(mesh=pb.MeshFile(data=big,
                                                                          format="stl")))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert e.value.details().startswith("mesh.data: ")
    finally:
        s.stop()
