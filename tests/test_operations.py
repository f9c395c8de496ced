"""Request ids and JSON logs (issue 13): every answer carries its call's id (the caller's
X-Request-ID when it sends one), over HTTP and gRPC, and the log lines written for the call
carry the same id."""

import json
import time
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from interdiff_client import Past
from service.grpc_gen.interdiff.v1 import interdiff_pb2 as pb
from service.grpc_gen.interdiff.v1 import interdiff_pb2_grpc as pb_grpc
from tests.servers import Service


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("ops"), INTERDIFF_LOG_FORMAT="json").wait_ready()
    yield s
    s.stop()


def _log_lines(s: Service) -> list[dict]:
    time.sleep(0.3)  # the server's handler flushes per record; let the last one land
    lines = Path(s.log.name).read_text().splitlines()
    return [json.loads(line) for line in lines if line.startswith("{")]


def test_http_request_id_is_echoed_and_logged(service):
    r = httpx.get(f"{service.url}/v1/objects/obj_{'0' * 24}",
                  headers={"X-Request-ID": "trace-abc.123"})
    assert r.status_code == 404 and r.headers["x-request-id"] == "trace-abc.123"
    made = httpx.get(f"{service.url}/v1/objects/obj_{'1' * 24}").headers["x-request-id"]
    assert len(made) == 32 and made != "trace-abc.123"  # a new one when none is given
    odd = httpx.get(f"{service.url}/v2/health/live", headers={"X-Request-ID": "a b\tc"})
    assert odd.headers["x-request-id"] != "a b\tc"  # not echoed unless plain
    lines = _log_lines(service)
    mine = [line for line in lines if line["request_id"] == "trace-abc.123"]
    assert mine and "/v1/objects/" in mine[-1]["message"] and " 404 " in mine[-1]["message"]
    assert all({"time", "level", "logger", "message", "request_id"} <= set(line)
               for line in lines)


def test_grpc_request_id_is_echoed(service):
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(service.grpc_target))
    with pytest.raises(grpc.RpcError) as e:
        stub.GetObject(pb.GetObjectRequest(object_id="obj_" + "0" * 24),
                       metadata=(("x-request-id", "grpc-trace-7"),))
    assert dict(e.value.initial_metadata())["x-request-id"] == "grpc-trace-7"
    future = stub.GetObject.future(pb.GetObjectRequest(object_id="obj_" + "1" * 24))
    with pytest.raises(grpc.RpcError):
        future.result()
    assert len(dict(future.initial_metadata())["x-request-id"]) == 32


def test_the_warm_heap_is_out_of_the_collectors_sight(service):
    # gc.freeze after the warm-up, before readiness: the modules, the model and the caches
    # (far more than 10,000 objects) are never walked again by a full collection.
    text = httpx.get(f"{service.url}/metrics").text
    frozen = [float(line.split()[-1]) for line in text.splitlines()
              if line.startswith("interdiff_gc_frozen_objects ")]
    assert frozen and frozen[0] > 10_000, frozen


def test_tracing_spans_for_a_forecast(tmp_path):
    """INTERDIFF_TRACING=console: a forecast gives its span, each window's queue wait under
    it, the batched diffusion steps linked to it, and the timed sections (the denoiser, the
    correction) inside the steps."""
    s = Service(tmp_path, INTERDIFF_TRACING="console").wait_ready()
    try:
        from interdiff_client import Client

        with Client(s.url) as c:
            obj = c.register_object(np.eye(4, 3) * 0.3)["object_id"]
            c.predict(Past(*_still_past()), obj, horizon=30, steps=4,
                      correction="corrector")
    finally:
        s.stop()  # flushes the spans
    spans = [json.loads(line) for line in Path(s.log.name).read_text().splitlines()
             if line.startswith('{"name"')]
    by_name: dict[str, list[dict]] = {}
    for sp in spans:
        by_name.setdefault(sp["name"], []).append(sp)
    forecasts = [f for f in by_name["forecast"] if f["attributes"]["horizon"] == 30]
    assert len(forecasts) == 1  # the warm-up's forecast is the other one
    f = forecasts[0]
    assert f["attributes"]["windows"] == 2 and f["attributes"]["correction"] == "corrector"
    fid = f["context"]["span_id"]
    waits = [w for w in by_name["queue wait"] if w["parent_id"] == fid]
    assert len(waits) == 2  # one per window
    steps = [st for st in by_name["diffusion step"]
             if any(link["context"]["span_id"] == fid for link in st["links"])]
    assert len(steps) == 8  # 4 steps per window, 2 windows
    below = {st["context"]["span_id"] for st in steps}
    inside: set[str] = set()
    for _ in range(4):  # the sections nest (the correction's inside the hooks')
        for sp in spans:
            if sp["parent_id"] in below:
                below.add(sp["context"]["span_id"])
                inside.add(sp["name"])
    assert {"denoiser", "hooks", "sampler update"} <= inside
    assert any(n.startswith("correction: ") for n in inside), inside


def _still_past():
    joints = np.zeros((10, 22, 3))
    joints[:, :, 2] = np.linspace(0.1, 1.6, 22)
    return joints, np.tile([0.0, 0.0, 0.0, 1.0], (10, 1)), np.tile([0.5, 0.0, 0.3], (10, 1))
