"""Request ids and JSON logs (issue 13): every answer carries its call's id (the caller's
X-Request-ID when it sends one), over HTTP and gRPC, and the log lines written for the call
carry the same id."""

import json
import time
from pathlib import Path

import grpc
import httpx
import pytest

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
