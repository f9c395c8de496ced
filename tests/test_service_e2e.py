"""End-to-end: the real service as a subprocess, real Redis, real HTTP and gRPC clients."""

from __future__ import annotations

import json
import math
import signal
import threading
import time

import grpc
import httpx
import numpy as np
import pytest
import torch
import trimesh
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from bench.load_client import LoadClient, throughput
from model.body import CapsuleBody
from model.data import procedural
from model.geometry import ground_penetration
from model.hoi import JOINT, Motion
from service.grpc_gen.interdiff.v1 import interdiff_pb2 as pb
from service.grpc_gen.interdiff.v1 import interdiff_pb2_grpc as pb_grpc
from tests.servers import RedisServer, Service

KEY = "test-key-123"


@pytest.fixture(scope="module", params=["redis", "directory"])
def service(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(request.param)
    env = {}
    if request.param == "redis":  # the session's own Redis (conftest.redis_url)
        env["INTERDIFF_REDIS_URL"] = request.getfixturevalue("redis_url")
    s = Service(tmp, INTERDIFF_MAX_HORIZON="200", **env).wait_ready()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    """API keys on, one request admitted at a time."""
    s = Service(tmp_path_factory.mktemp("keyed"), INTERDIFF_API_KEYS=f"{KEY},other",
                INTERDIFF_QUEUE_SIZE="1").wait_ready()
    yield s
    s.stop()


def _past(frames=12, heading=0.3):
    seq = procedural.carry(frames=frames, heading=heading, start=(1.0, 2.0))
    return {"joints": seq.joints.tolist(), "object_rotation": seq.object_rotation.tolist(),
            "object_translation": seq.object_translation.tolist()}


BOX_POINTS = procedural.box_points((0.3, 0.33, 0.3), count=300).tolist()


def _register_points(client: httpx.Client, headers=None) -> str:
    r = client.post("/v1/objects", json={"points": BOX_POINTS, "name": "box"}, headers=headers)
    assert r.status_code == 201, r.text
    return r.json()["object_id"]


def _frame_shapes_ok(frame: dict) -> bool:
    return (np.shape(frame["joints"]) == (22, 3) and len(frame["object_rotation"]) == 4
            and len(frame["object_translation"]) == 3
            and math.isclose(np.linalg.norm(frame["object_rotation"]), 1.0, rel_tol=1e-4))


def test_register_and_lookup(service):
    c = httpx.Client(base_url=service.url, timeout=60)
    oid = _register_points(c)
    assert oid == _register_points(c)  # the same content, the same id
    mesh = trimesh.creation.box((0.4, 0.3, 0.2)).export(file_type="ply")
    r = c.post("/v1/objects", files={"file": ("crate.ply", mesh)})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["kind"] == "mesh" and body["faces"] == 12 and body["name"] == "crate"
    assert body["bounds_min"] == pytest.approx([-0.2, -0.15, -0.1])
    got = c.get(f"/v1/objects/{body['object_id']}")
    assert got.status_code == 200 and got.json()["object_id"] == body["object_id"]
    assert c.get("/v1/objects/obj_000000000000000000000000").status_code == 404


def test_registered_objects_survive_a_restart(service, tmp_path):
    c = httpx.Client(base_url=service.url, timeout=60)
    oid = _register_points(c)
    store = {k: service.env[k] for k in ("INTERDIFF_REDIS_URL", "INTERDIFF_OBJECT_DIR")
             if k in service.env}
    other = Service(tmp_path, **store).wait_ready()
    try:  # a second process on the same store (a replica, or a restart) knows the object
        r = httpx.get(f"{other.url}/v1/objects/{oid}", timeout=30)
        assert r.status_code == 200
    finally:
        other.stop()


def _medoid(samples: list) -> int:
    """The sample with the least summed mean point distance to the others (the definition of
    the consensus forecast), from [sample][frame][point] coordinates."""
    x = np.asarray(samples, dtype=np.float64)  # (S, F, P, 3)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1).mean(axis=(2, 3))  # (S, S)
    return int(d.sum(1).argmin())


def test_predict_http(service):
    c = httpx.Client(base_url=service.url, timeout=120)
    oid = _register_points(c)
    r = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 60,
                                    "samples": 3, "steps": 10, "seed": 5,
                                    "correction": "corrector"})
    assert r.status_code == 200, r.text
    out = r.json()
    assert len(out["frames"]) == 3 and all(len(s) == 60 for s in out["frames"])
    assert all(_frame_shapes_ok(f) for f in out["frames"][0])
    assert [w["first_frame"] for w in out["windows"]] == [0, 25, 50]
    assert out["summary"]["seed"] == 5 and out["summary"]["steps"] == 10
    assert out["summary"]["correction"] is True
    assert out["summary"]["consensus_sample"] == _medoid(
        [[f["joints"] + [f["object_translation"]] for f in s] for s in out["frames"]])
    # 10 steps: the 11 scheduled noise levels fall on the 6 steps of the second half.
    corrected = {t for w in out["windows"] for t in w["corrected_steps"]}
    assert corrected and all(t <= 560 for t in corrected)
    assert all(w["reference"] for w in out["windows"] if w["corrected_steps"])
    off = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 30,
                                      "steps": 10, "correction": False}).json()
    assert off["summary"]["correction"] is False
    assert all(not w["corrected_steps"] and w["reference"] is None for w in off["windows"])
    _check_plausibility(out)
    again = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 60,
                                        "samples": 3, "steps": 10, "seed": 5,
                                        "correction": "corrector"}).json()
    assert again["frames"] == out["frames"]  # reproducible under a seed
    # Several samples, sampler unset: DDIM at temperature 1 (the server's auto policy).
    assert out["summary"]["sampler"] == "ddim" and out["summary"]["temperature"] == 1.0
    # The point forecast: deterministic DDIM with no noise gives every sample one answer.
    point = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 30,
                                        "samples": 2, "steps": 10, "seed": 1,
                                        "sampler": "ddim", "temperature": 0}).json()
    assert point["frames"][0] == point["frames"][1]
    assert point["summary"]["sampler"] == "ddim" and point["summary"]["temperature"] == 0
    # One sample, sampler unset: the point forecast (DDIM at temperature 0), which no seed
    # changes; a given sampler is kept.
    ones = [c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 30,
                                        "steps": 10, "seed": seed}).json() for seed in (1, 2)]
    assert ones[0]["frames"] == ones[1]["frames"]
    assert ones[0]["summary"]["sampler"] == "ddim" and ones[0]["summary"]["temperature"] == 0
    assert ones[0]["summary"]["correction_mode"] == "guidance"  # the default (issue 11)
    drawn = [c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 30,
                                         "steps": 10, "seed": seed, "sampler": "ddpm"}).json()
             for seed in (1, 2)]
    assert drawn[0]["frames"] != drawn[1]["frames"]
    assert drawn[0]["summary"]["sampler"] == "ddpm" and drawn[0]["summary"]["temperature"] == 1
    for bad, field in (({"sampler": "euler"}, "sampler"), ({"temperature": 1.5}, "temperature")):
        r = c.post("/v1/predict", json={"object_id": oid, "past": _past(), **bad})
        assert r.status_code == 422 and r.json()["field"] == field, r.text


def _far_past(frames=12, away=5.0):
    """A walk past a box standing ``away`` metres to the side: out of any hand's reach."""
    seq = procedural.untouched(frames=frames)
    trans = seq.object_translation + torch.tensor([0.0, away, 0.0])
    return {"joints": seq.joints.tolist(), "object_rotation": seq.object_rotation.tolist(),
            "object_translation": trans.tolist()}


def test_hold_keeps_an_untouched_object_still(service):
    c = httpx.Client(base_url=service.url, timeout=60)
    oid = _register_points(c)
    past = _far_past()
    last = np.asarray(past["object_translation"][-1])
    body = {"object_id": oid, "past": past, "horizon": 30, "samples": 2, "steps": 6,
            "seed": 4, "correction": "none"}
    held = c.post("/v1/predict", json={**body, "hold": 0.5}).json()
    assert held["summary"]["hold"] == 0.5
    moved = c.post("/v1/predict", json={**body, "hold": 0}).json()
    assert moved["summary"]["hold"] == 0
    held_t = np.array([[f["object_translation"] for f in s] for s in held["frames"]])
    moved_t = np.array([[f["object_translation"] for f in s] for s in moved["frames"]])
    # Five metres from every hand: held at its last pose in every frame of both windows,
    # while the same forecast without the hold moves it; the first window's body is the same
    # either way (the second's past holds a different object pose).
    assert np.abs(held_t - last).max() < 1e-5
    assert np.abs(moved_t - last).max() > 1e-4
    assert held["frames"][0][24]["joints"] == moved["frames"][0][24]["joints"]
    r = c.post("/v1/predict", json={**body, "hold": 2.0})
    assert r.status_code == 422 and r.json()["field"] == "hold", r.text
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(service.grpc_target))
    resp = stub.Predict(pb.PredictRequest(object_id=oid, past=_grpc_frames(past), horizon=25,
                                          steps=6, correction_mode="none", hold=0.5))
    assert resp.summary.hold == pytest.approx(0.5)
    assert np.abs(np.array([f.object_translation for f in resp.samples[0].frames])
                  - last).max() < 1e-5


def test_pace_plays_the_later_windows_slower(service):
    """``pace`` over HTTP and gRPC: the first window as forecast, every later one at that
    fraction of its forecast speed; sampled forecasts default to 1."""
    c = httpx.Client(base_url=service.url, timeout=60)
    oid = _register_points(c)
    body = {"object_id": oid, "past": _past(), "horizon": 50, "seed": 2, "blend": False}
    plain = c.post("/v1/predict", json={**body, "pace": 1}).json()
    slow = c.post("/v1/predict", json={**body, "pace": 0.5}).json()
    assert plain["summary"]["pace"] == 1 and slow["summary"]["pace"] == 0.5
    joints = lambda r: np.array([f["joints"] for f in r["frames"][0]])  # noqa: E731
    a, b = joints(plain), joints(slow)
    np.testing.assert_array_equal(b[:25], a[:25])  # the first window: the same forecast
    # Both second windows follow the same first one: at half speed, the slowed window's
    # frame 2m is the forecast's frame m, and frame 2m - 1 halfway to it.
    np.testing.assert_allclose(b[25 + 1:50:2], a[25:37], atol=1e-5)
    np.testing.assert_allclose(b[25], (a[24] + a[25]) / 2, atol=1e-5)
    assert np.abs(b[25:] - a[25:]).max() > 1e-3
    sampled = c.post("/v1/predict", json={**body, "samples": 2, "steps": 4}).json()
    assert sampled["summary"]["pace"] == 1
    for bad in (0, 1.5):
        r = c.post("/v1/predict", json={**body, "pace": bad})
        assert r.status_code == 422 and r.json()["field"] == "pace", r.text
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(service.grpc_target))
    resp = stub.Predict(pb.PredictRequest(object_id=oid, past=_grpc_frames(body["past"]),
                                          horizon=50, seed=2, pace=0.5, blend=False))
    assert resp.summary.pace == pytest.approx(0.5)
    got = np.array([f.joints for f in resp.samples[0].frames]).reshape(b.shape)
    np.testing.assert_allclose(got, b, atol=1e-5)


def test_blend_draws_the_point_forecast_toward_the_direct_forecast(service):
    """``blend`` over HTTP and gRPC: the first 100 frames are the plain forecast blended frame
    t by t / 100 toward the loaded direct forecaster's forecast of the past (computed here
    from its checkpoint), frame 100 is the direct forecast's; on for every point forecast
    unless asked otherwise (the server's default, ``always``, since session 29), off for
    samples."""
    from model.nets.horizon import HorizonRegressor
    from model.rotations import quat_to_matrix

    c = httpx.Client(base_url=service.url, timeout=60)
    oid = _register_points(c)
    past = _past()
    body = {"object_id": oid, "past": past, "horizon": 110, "seed": 2, "correction": "none"}
    default = c.post("/v1/predict", json=body).json()
    plain = c.post("/v1/predict", json={**body, "blend": False}).json()
    blended = c.post("/v1/predict", json={**body, "blend": True}).json()
    assert default["summary"]["blend"] is True and plain["summary"]["blend"] is False
    joints = lambda r: np.array([f["joints"] for f in r["frames"][0]])  # noqa: E731
    np.testing.assert_array_equal(joints(default), joints(blended))
    sampled = c.post("/v1/predict", json={**body, "samples": 2, "steps": 2}).json()
    assert sampled["summary"]["blend"] is False
    short = c.post("/v1/predict", json={**body, "horizon": 25}).json()
    assert short["summary"]["blend"] is True
    np.testing.assert_array_equal(joints(short), joints(blended)[:25])
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)[None]  # noqa: E731
    m = Motion(t(past["joints"]), quat_to_matrix(t(past["object_rotation"])),
               t(past["object_translation"]))
    direct = HorizonRegressor.load(service.env["INTERDIFF_HORIZON_CHECKPOINT"]).forecast(m)
    d = direct.joints[0].numpy()
    w = (np.arange(1, 101) / 100)[:, None, None]
    a, b = joints(plain), joints(blended)
    np.testing.assert_allclose(b[:25], (1 - w[:25]) * a[:25] + w[:25] * d[:25], atol=1e-4)
    np.testing.assert_allclose(b[99], d[99], atol=1e-4)
    assert np.abs(b[:100] - a[:100]).max() > 1e-3  # the direct forecast moved them
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(service.grpc_target))
    resp = stub.Predict(pb.PredictRequest(object_id=oid, past=_grpc_frames(past), horizon=110,
                                          seed=2, correction_mode="none", blend=True))
    assert resp.summary.blend is True
    got = np.array([f.joints for f in resp.samples[0].frames]).reshape(b.shape)
    np.testing.assert_allclose(got, b, atol=1e-5)
    r = c.post("/v1/predict", json={**body, "blend": "yes"})
    assert r.status_code == 422 and r.json()["field"] == "blend", r.text
    meta = c.get("/v2/models/interdiff").json()
    assert meta["direct"]["config"]["frames"] == 100 and meta["defaults"]["point_blend"] == "always"


def test_windows_past_frame_100_start_where_the_motion_was_going(service):
    """INTERDIFF_SEAM_FROM (100): over HTTP, each sample's windows from frame 100 on start at
    the constant-velocity step of the frames before them; the earlier joins are as
    forecast."""
    c = httpx.Client(base_url=service.url, timeout=60)
    oid = _register_points(c)
    out = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 150,
                                      "samples": 2, "steps": 2, "seed": 4}).json()
    assert c.get("/v2/models/interdiff").json()["defaults"]["seam_from"] == 100
    for sample in out["frames"]:
        j = np.array([f["joints"] for f in sample])
        t = np.array([f["object_translation"] for f in sample])
        for start in (100, 125):
            np.testing.assert_allclose(j[start], 2 * j[start - 1] - j[start - 2], atol=1e-4)
            np.testing.assert_allclose(t[start], 2 * t[start - 1] - t[start - 2], atol=1e-4)
        assert np.abs(j[75] - (2 * j[74] - j[73])).max() > 1e-3  # before 100: as forecast


def test_correction_modes(service):
    """correction: true / false as before, or none / corrector / guidance / both, over HTTP
    and gRPC; guidance changes the forecast at its late steps only."""
    c = httpx.Client(base_url=service.url, timeout=120)
    oid = _register_points(c)
    outs = {}
    for mode, expected in (("none", "none"), (False, "none"), (True, "corrector"),
                           ("guidance", "guidance"), ("both", "both")):
        r = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "horizon": 25,
                                        "steps": 10, "seed": 4, "correction": mode})
        assert r.status_code == 200, r.text
        outs[mode] = r.json()
        assert outs[mode]["summary"]["correction_mode"] == expected
        assert outs[mode]["summary"]["correction"] == (expected != "none")
    guided = outs["guidance"]["windows"][0]
    # The default guides the noise levels up to t = 100 of 1000 (of 10 steps: the nearest).
    assert guided["corrected_steps"] and max(guided["corrected_steps"]) <= 200
    assert guided["reference"] is None  # guidance has no reference system
    assert outs["guidance"]["frames"] != outs["none"]["frames"]
    assert outs[False]["frames"] == outs["none"]["frames"]
    r = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "correction": "physics"})
    assert r.status_code == 422 and r.json()["field"] == "correction", r.text
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(service.grpc_target))
    resp = stub.Predict(pb.PredictRequest(object_id=oid, past=_grpc_frames(_past()), horizon=25,
                                          steps=10, seed=4, correction_mode="both"))
    assert resp.summary.correction_mode == "both" and resp.summary.correction
    legacy = stub.Predict(pb.PredictRequest(object_id=oid, past=_grpc_frames(_past()),
                                            horizon=25, steps=10, seed=4, correction=False))
    assert legacy.summary.correction_mode == "none"


def _check_plausibility(out: dict) -> None:
    """Each window carries each sample's plausibility, and it describes the frames returned:
    the ground penetration recomputed here from them is the one reported."""
    body = CapsuleBody()
    for w in out["windows"]:
        checks = w["plausibility"]
        assert len(checks) == len(out["frames"])
        for s, check in enumerate(checks):
            assert check.keys() == {"body_into_object_mm", "hand_inside_object_pct",
                                    "object_into_body_mm", "object_inside_body_pct",
                                    "ground_penetration_mm", "hand_contact", "contact_marker",
                                    "foot_skating_pct"}
            assert 0 <= check["hand_inside_object_pct"] <= 100
            assert check["hand_contact"] == (check["contact_marker"] is not None)
            frames = out["frames"][s][w["first_frame"]:w["first_frame"] + w["frames"]]
            joints = torch.tensor([f["joints"] for f in frames])[None]
            ground = ground_penetration(body, Motion(joints, torch.eye(3).expand(
                1, len(frames), 3, 3), torch.zeros(1, len(frames), 3))).amax() * 1000
            assert abs(check["ground_penetration_mm"] - float(ground)) < 0.05
            # Foot skating recomputed from the returned frames by hand: a foot joint below
            # 7 cm that moves faster than 0.3 m/s across the floor, at 30 frames a second.
            feet = joints[0][:, [JOINT["l_foot"], JOINT["r_foot"]]]  # (F, 2, 3)
            speed = (feet[1:, :, :2] - feet[:-1, :, :2]).norm(dim=-1) * 30
            down = feet[1:, :, 2] < 0.07
            skating = 100 * float((down & (speed > 0.3)).sum()) / max(int(down.sum()), 1)
            assert abs(check["foot_skating_pct"] - skating) < 0.01


def test_stream_ndjson_first_window_before_the_last(service):
    c = httpx.Client(base_url=service.url, timeout=120)
    oid = _register_points(c)
    arrivals, messages = [], []
    t0 = time.perf_counter()
    with c.stream("POST", "/v1/predict/stream",
                  json={"object_id": oid, "past": _past(), "horizon": 100, "steps": 200}) as r:
        assert r.headers["content-type"].startswith("application/x-ndjson")
        for line in r.iter_lines():
            messages.append(json.loads(line))
            arrivals.append(time.perf_counter() - t0)
    assert [m["type"] for m in messages] == ["window"] * 4 + ["summary"]
    assert [m["first_frame"] for m in messages[:4]] == [0, 25, 50, 75]
    last_compute = messages[3]["diagnostics"]["compute_seconds"]
    # The first window was delivered while the later windows were still being computed.
    assert arrivals[0] + 0.5 * last_compute < arrivals[3]
    assert messages[-1]["windows"] == 4


def test_the_benchmarks_load_client_reads_whole_answers_and_raises_on_errors(service):
    """``bench.load_client``, which every throughput figure is measured with."""
    oid = _register_points(httpx.Client(base_url=service.url, timeout=60))
    body = {"object_id": oid, "past": _past(), "horizon": 50, "steps": 4}
    with LoadClient(service.url) as c:
        first, whole = c.stream("/v1/predict/stream", body)
        assert 0 < first <= whole
        frames = json.loads(c.post("/v1/predict", body))["frames"]  # on the same connection
        assert len(frames) == 1 and len(frames[0]) == 50 and _frame_shapes_ok(frames[0][0])
        with pytest.raises(RuntimeError, match="404"):
            c.stream("/v1/predict/stream", {**body, "object_id": "obj_" + "0" * 24})
        time.sleep(6)  # past uvicorn's keep-alive (5 s): the server closes the connection
        assert c.stream("/v1/predict/stream", body)[1] > 0  # sent again on a new one
    load = throughput(service.url, 3, 2, lambda c: c.stream("/v1/predict/stream", body))
    assert load.rate > 0 and load.generator_cores > 0
    with pytest.raises(RuntimeError, match="2 of 2 clients failed"):
        throughput(service.url, 2, 1, lambda c: c.post("/v1/predict", {**body, "horizon": -1}))


def test_stream_sse(service):
    c = httpx.Client(base_url=service.url, timeout=120)
    oid = _register_points(c)
    with c.stream("POST", "/v1/predict/stream", headers={"Accept": "text/event-stream"},
                  json={"object_id": oid, "past": _past(), "horizon": 30, "steps": 5}) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        text = r.read().decode()
    events = [b.split("\n") for b in text.strip().split("\n\n")]
    assert [e[0] for e in events] == ["event: window", "event: window", "event: summary"]
    window = json.loads(events[1][1][len("data: "):])
    assert window["first_frame"] == 25
    assert len(window["diagnostics"]["plausibility"]) == 1  # one sample
    assert "ground_penetration_mm" in window["diagnostics"]["plausibility"][0]


def _bad(past=None, **kw):
    return {"object_id": kw.pop("object_id", "obj_x"), "past": past or _past(), **kw}


@pytest.mark.parametrize("body,field", [
    (lambda oid: _bad({**_past(frames=12), "joints": _past(frames=11)["joints"]}, object_id=oid),
     "past.object_rotation"),
    (lambda oid: _bad(_past(frames=6), object_id=oid), "past.joints"),
    (lambda oid: _bad({**_past(), "joints": [[[float("nan")] * 3] * 22] * 12}, object_id=oid),
     "past.joints.0.0.0"),
    (lambda oid: _bad({**_past(), "joints": [[[0.0] * 2] * 22] * 12}, object_id=oid),
     "past.joints.0.0"),
    (lambda oid: _bad(object_id=oid, horizon=100000), "horizon"),
    (lambda oid: _bad(object_id=oid, samples=1000), "samples"),
    (lambda oid: _bad(object_id=oid, steps=5000), "steps"),
    (lambda oid: _bad(object_id=oid, horizon=-3), "horizon"),
    (lambda oid: {"object_id": oid}, "past"),
])
def test_bad_requests_name_the_field(service, body, field):
    c = httpx.Client(base_url=service.url, timeout=60)
    oid = _register_points(c)
    payload = body(oid)
    raw = json.dumps(payload, allow_nan=True)
    for route in ("/v1/predict", "/v1/predict/stream"):
        r = c.post(route, content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 422, (route, r.text)
        assert r.json()["field"] == field, r.json()


def test_unknown_object_and_limits(service):
    c = httpx.Client(base_url=service.url, timeout=60)
    r = c.post("/v1/predict", json=_bad(object_id="obj_" + "0" * 24))
    assert r.status_code == 404 and r.json()["field"] == "object_id"
    r = c.post("/v1/predict", json=_bad(object_id="obj_nope"))  # not an id at all
    assert r.status_code == 422 and r.json()["field"] == "object_id"
    big = b"x" * (4 * 1024 * 1024 + 10)
    r = c.post("/v1/predict", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = c.post("/v1/objects", files={"file": ("a.ply", b"garbage bytes")})
    assert r.status_code == 422 and r.json()["field"] == "file"
    r = c.post("/v1/objects", files={"file": ("a.fbx", b"garbage bytes")})
    assert r.status_code == 422 and "not one of" in r.json()["error"]
    r = c.post("/v1/objects", json={"points": [[0.0, float("inf"), 0.0]] * 5}.__repr__()
               .replace("'", '"').replace("inf", "1e999"),
               headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_health_metadata_metrics(service):
    c = httpx.Client(base_url=service.url, timeout=30)
    assert c.get("/v2/health/live").status_code == 200
    assert c.get("/v2/health/ready").json()["ready"] is True
    meta = c.get("/v2/models/interdiff").json()
    assert meta["diffusion"]["config_name"] == "tiny"
    assert meta["diffusion"]["target"] == "residual"
    assert meta["object_store"] == ("redis" if "INTERDIFF_REDIS_URL" in service.env
                                    else "directory")
    assert c.get("/docs").status_code == 200
    assert "/v1/predict/stream" in c.get("/openapi.json").json()["paths"]
    text = c.get("/metrics").text
    for name in ("interdiff_requests_total", "interdiff_batch_rows", "interdiff_queue_wait",
                 "interdiff_diffusion_steps_total", "interdiff_cache_total",
                 "interdiff_redis_errors_total", "interdiff_request_seconds"):
        assert name in text
    assert 'route="/v1/predict"' in text


def _grpc_frames(past: dict) -> list[pb.Frame]:
    return [pb.Frame(joints=np.ravel(j).tolist(), object_rotation=q, object_translation=t)
            for j, q, t in zip(past["joints"], past["object_rotation"],
                               past["object_translation"], strict=True)]


def test_grpc_end_to_end(service):
    ch = grpc.insecure_channel(service.grpc_target)
    stub = pb_grpc.InterDiffStub(ch)
    h = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""))
    assert h.status == health_pb2.HealthCheckResponse.SERVING
    mesh = trimesh.creation.icosphere(2, 0.2).export(file_type="stl")
    summary = stub.RegisterObject(pb.RegisterObjectRequest(
        mesh=pb.MeshFile(data=mesh, format="stl"), name="ball"))
    assert summary.kind == "mesh" and summary.object_id.startswith("obj_")
    assert stub.GetObject(pb.GetObjectRequest(object_id=summary.object_id)).name == "ball"
    pts = stub.RegisterObject(pb.RegisterObjectRequest(
        points=pb.PointCloud(xyz=np.ravel(BOX_POINTS).tolist())))
    req = pb.PredictRequest(object_id=pts.object_id, past=_grpc_frames(_past()), horizon=40,
                            samples=3, steps=8, seed=3)
    resp = stub.Predict(req)
    assert len(resp.samples) == 3 and len(resp.samples[0].frames) == 40
    assert resp.summary.consensus_sample == _medoid(
        [[np.reshape(f.joints, (22, 3)).tolist() + [list(f.object_translation)]
          for f in s.frames] for s in resp.samples])
    assert len(resp.samples[0].frames[0].joints) == 66 and resp.summary.windows == 2
    stream = list(stub.PredictStream(req))
    assert [m.WhichOneof("message") for m in stream] == ["window", "window", "summary"]
    assert stream[1].window.diagnostics.first_frame == 25
    checks = stream[1].window.diagnostics.plausibility
    assert len(checks) == 3 and all(c.hand_contact == (c.contact_marker != "") for c in checks)
    assert all(0 <= c.foot_skating_pct <= 100 for c in checks)
    assert len(resp.windows[0].plausibility) == 3
    assert stream[-1].summary.consensus_sample == resp.summary.consensus_sample
    point = stub.Predict(pb.PredictRequest(object_id=pts.object_id, past=_grpc_frames(_past()),
                                           horizon=25, samples=2, steps=8, sampler="ddim",
                                           temperature=0.0))
    assert point.summary.sampler == "ddim" and point.summary.temperature == 0.0
    assert list(point.samples[0].frames[5].joints) == list(point.samples[1].frames[5].joints)
    with pytest.raises(grpc.RpcError) as bad:
        stub.Predict(pb.PredictRequest(object_id=pts.object_id, past=_grpc_frames(_past()),
                                       sampler="euler"))
    assert bad.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "sampler" in bad.value.details()
    # The same seed gives the same numbers over both APIs' unary and streaming forms.
    assert list(stream[0].window.samples[0].frames[3].joints) == \
        list(resp.samples[0].frames[3].joints)
    http = httpx.post(f"{service.url}/v1/predict", timeout=120, json={
        "object_id": pts.object_id, "past": _past(), "horizon": 40, "samples": 3,
        "steps": 8, "seed": 3}).json()
    for s in (0, 2):  # JSON's numbers are the float32 forecast's, as gRPC's floats are
        got = np.float32([f["joints"] for f in http["frames"][s]]).reshape(40, 66)
        assert (got == np.float32([list(f.joints) for f in resp.samples[s].frames])).all()
    with pytest.raises(grpc.RpcError) as e:
        stub.GetObject(pb.GetObjectRequest(object_id="obj_missing"))
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    bad = pb.PredictRequest(object_id=pts.object_id, past=_grpc_frames(_past())[:4])
    with pytest.raises(grpc.RpcError) as e:
        stub.Predict(bad)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "past" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        list(stub.PredictStream(pb.PredictRequest(object_id=pts.object_id,
                                                  past=_grpc_frames(_past()), samples=99)))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "samples" in e.value.details()
    frames = _grpc_frames(_past())
    frames[2].joints[5] = float("nan")
    with pytest.raises(grpc.RpcError) as e:
        stub.Predict(pb.PredictRequest(object_id=pts.object_id, past=frames))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "NaN" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        stub.Predict(pb.PredictRequest(object_id=pts.object_id, past=frames[:1] + [
            pb.Frame(joints=[0.0] * 10, object_rotation=[0, 0, 0, 1],
                     object_translation=[0, 0, 0])] * 11))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "joints" in e.value.details()


def test_grpc_deadline(service):
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(service.grpc_target))
    pts = stub.RegisterObject(pb.RegisterObjectRequest(
        points=pb.PointCloud(xyz=np.ravel(BOX_POINTS).tolist())))
    req = pb.PredictRequest(object_id=pts.object_id, past=_grpc_frames(_past()), horizon=200,
                            steps=1000, samples=4)
    with pytest.raises(grpc.RpcError) as e:
        stub.Predict(req, timeout=0.5)
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED


def test_grpc_reflection_lists_the_service(service):
    stub = reflection_pb2_grpc.ServerReflectionStub(grpc.insecure_channel(service.grpc_target))
    resp = next(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(
        list_services="")])))
    names = {s.name for s in resp.list_services_response.service}
    assert {"interdiff.v1.InterDiff", "grpc.health.v1.Health"} <= names


def test_api_keys(keyed):
    c = httpx.Client(base_url=keyed.url, timeout=60)
    assert c.get("/v2/health/ready").status_code == 200  # health needs no key
    assert c.post("/v1/objects", json={"points": BOX_POINTS}).status_code == 401
    bad = {"Authorization": "Bearer wrong"}
    assert c.get("/v1/objects/obj_x", headers=bad).status_code == 401
    ok = {"Authorization": f"Bearer {KEY}"}
    oid = _register_points(c, headers=ok)
    assert c.get(f"/v1/objects/{oid}", headers={"Authorization": "Bearer other"}).status_code \
        == 200
    ch = grpc.insecure_channel(keyed.grpc_target)
    stub = pb_grpc.InterDiffStub(ch)
    with pytest.raises(grpc.RpcError) as e:
        stub.GetObject(pb.GetObjectRequest(object_id=oid))
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with pytest.raises(grpc.RpcError) as e:
        list(stub.PredictStream(pb.PredictRequest(object_id=oid), metadata=[
            ("authorization", "Bearer nope")]))
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    got = stub.GetObject(pb.GetObjectRequest(object_id=oid),
                         metadata=[("authorization", f"Bearer {KEY}")])
    assert got.object_id == oid
    h = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""))
    assert h.status == health_pb2.HealthCheckResponse.SERVING


def _long_stream(url: str, oid: str, started: threading.Event, stop: threading.Event):
    with httpx.Client(base_url=url, timeout=120) as c, c.stream(
            "POST", "/v1/predict/stream", headers={"Authorization": f"Bearer {KEY}"},
            json={"object_id": oid, "past": _past(), "horizon": 300, "steps": 1000,
                  "samples": 8}) as r:
        for _ in r.iter_lines():
            started.set()
            if stop.is_set():
                break  # leaving the block closes the connection mid-stream


def _predict_soon(c: httpx.Client, headers: dict, oid: str, within: float = 15.0):
    """A small prediction, retried while the freed slot is still being released."""
    deadline = time.monotonic() + within
    while True:
        r = c.post("/v1/predict", headers=headers, json={"object_id": oid, "past": _past(),
                                                         "steps": 2})
        if r.status_code == 200 or time.monotonic() > deadline:
            return r
        time.sleep(0.2)


def test_queue_full_then_cancellation_frees_the_slot(keyed):
    ok = {"Authorization": f"Bearer {KEY}"}
    c = httpx.Client(base_url=keyed.url, timeout=120)
    oid = _register_points(c, headers=ok)
    started, stop = threading.Event(), threading.Event()
    t = threading.Thread(target=_long_stream, args=(keyed.url, oid, started, stop))
    t.start()
    assert started.wait(60)
    r = c.post("/v1/predict", headers=ok, json={"object_id": oid, "past": _past(), "steps": 2})
    assert r.status_code == 429, r.text
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(keyed.grpc_target))
    with pytest.raises(grpc.RpcError) as e:
        stub.Predict(pb.PredictRequest(object_id=oid, past=_grpc_frames(_past()), steps=2),
                     metadata=[("authorization", f"Bearer {KEY}")])
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    stop.set()  # the client disconnects: its batch slot must free at the next step
    t.join(60)
    r = _predict_soon(c, ok, oid)
    assert r.status_code == 200, r.text
    # The same through gRPC: cancel a stream after its first window.
    call = stub.PredictStream(pb.PredictRequest(
        object_id=oid, past=_grpc_frames(_past()), horizon=300, steps=1000, samples=8),
        metadata=[("authorization", f"Bearer {KEY}")])
    next(call)
    call.cancel()
    r = _predict_soon(c, ok, oid)
    assert r.status_code == 200, r.text


def test_redis_outage_and_recovery(tmp_path):
    rs = RedisServer().start()
    s = Service(tmp_path, INTERDIFF_REDIS_URL=rs.url, INTERDIFF_REDIS_TIMEOUT_S="0.3").wait_ready()
    try:
        c = httpx.Client(base_url=s.url, timeout=60)
        oid = _register_points(c)
        rs.stop()  # Redis goes down
        t0 = time.perf_counter()
        r = c.post("/v1/predict", json={"object_id": oid, "past": _past(), "steps": 3})
        assert r.status_code == 200, r.text  # known to the process: still served
        r = c.post("/v1/objects", json={"points": (np.array(BOX_POINTS) * 2).tolist()})
        assert r.status_code == 503 and "cannot persist" in r.json()["error"]
        stub = pb_grpc.InterDiffStub(grpc.insecure_channel(s.grpc_target))
        with pytest.raises(grpc.RpcError) as e:
            stub.RegisterObject(pb.RegisterObjectRequest(points=pb.PointCloud(
                xyz=(np.ravel(BOX_POINTS) * 3).tolist())))
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        assert time.perf_counter() - t0 < 20  # short timeouts: nothing hangs
        assert "interdiff_redis_errors_total" in c.get("/metrics").text
        RedisServer(rs.port).start()  # Redis returns (empty: it kept nothing on disk)
        try:
            r = c.post("/v1/objects", json={"points": (np.array(BOX_POINTS) * 2).tolist()})
            assert r.status_code == 201, r.text
        finally:
            RedisServer(rs.port).proc = None
    finally:
        s.stop()
        import subprocess

        subprocess.run(["redis-cli", "-p", str(rs.port), "shutdown", "nosave"],
                       capture_output=True)


def test_graceful_shutdown_finishes_streams(tmp_path):
    s = Service(tmp_path, INTERDIFF_SHUTDOWN_GRACE_S="30").wait_ready()
    c = httpx.Client(base_url=s.url, timeout=120)
    oid = _register_points(c)
    messages = []
    with c.stream("POST", "/v1/predict/stream",
                  json={"object_id": oid, "past": _past(), "horizon": 100, "steps": 300}) as r:
        lines = r.iter_lines()
        messages.append(json.loads(next(lines)))
        s.proc.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        # Draining: readiness is false and new work is refused while the stream goes on.
        try:
            ready = httpx.get(f"{s.url}/v2/health/ready", timeout=2)
            assert ready.status_code == 503
        except httpx.TransportError:
            pass  # the listener may already be closed; that is also "not ready"
        for line in lines:
            messages.append(json.loads(line))
    assert [m["type"] for m in messages] == ["window"] * 4 + ["summary"]
    assert s.proc.wait(30) == 0


def test_the_suite_uses_a_redis_it_started(redis_url):
    import os

    import redis

    if "INTERDIFF_TEST_REDIS_URL" not in os.environ:  # never the machine's 6379
        assert redis.Redis.from_url(redis_url).connection_pool.connection_kwargs["port"] != 6379
    assert redis.Redis.from_url(redis_url, socket_timeout=1).ping()
