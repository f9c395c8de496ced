"""The open inference protocol (KServe v2, issue 13) spoken by Triton's own HTTP client
(``tritonclient`` from PyPI) to a real service process."""

import numpy as np
import pytest

from interdiff_client import Client, read_omomo
from tests.servers import Service

http = pytest.importorskip("tritonclient.http", reason="tritonclient[http] is not installed")
from tritonclient.utils import InferenceServerException  # noqa: E402

KEY = "kserve-test-key"


def auth() -> dict:
    """A new headers dict per call: tritonclient adds its binary-length header to the dict it
    is given, which would then go along with the next (JSON) request."""
    return {"Authorization": f"Bearer {KEY}"}


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    s = Service(tmp_path_factory.mktemp("kserve"), INTERDIFF_API_KEYS=KEY).wait_ready()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def triton(service):
    return http.InferenceServerClient(service.url.removeprefix("http://"))


def _inputs(past, object_id: str) -> list:
    tensors = []
    for name, a in (("joints", past.joints), ("object_rotation", past.object_rotation),
                    ("object_translation", past.object_translation)):
        t = http.InferInput(name, list(a.shape), "FP32")
        t.set_data_from_numpy(a.astype(np.float32), binary_data=False)
        tensors.append(t)
    t = http.InferInput("object_id", [1], "BYTES")
    t.set_data_from_numpy(np.array([object_id.encode()], dtype=object), binary_data=False)
    return [*tensors, t]


def test_metadata_and_readiness(triton):
    assert triton.is_server_live() and triton.is_server_ready()
    assert triton.is_model_ready("interdiff", headers=auth())
    meta = triton.get_model_metadata("interdiff", headers=auth())
    assert meta["name"] == "interdiff" and meta["versions"] == ["1"]
    assert {t["name"]: t["shape"] for t in meta["inputs"]}["joints"] == [-1, 22, 3]
    assert {t["name"] for t in meta["outputs"]} >= {"joints", "object_rotation",
                                                     "object_translation", "consensus_sample"}


def test_infer_gives_the_forecast_as_tensors(triton, service, data_root):
    past = read_omomo(data_root / "omomo/sequences/sub8_largebox_000.pt", start=40)
    with Client(service.url, api_key=KEY) as c:
        obj = c.register_object(data_root / "omomo/objects/largebox/largebox.obj")["object_id"]
        direct = c.predict(past, obj, horizon=30, samples=2, steps=4, seed=3)
    outputs = [http.InferRequestedOutput(n, binary_data=False)
               for n in ("joints", "object_translation", "consensus_sample", "seed")]
    r = triton.infer("interdiff", _inputs(past, obj), outputs=outputs, request_id="r-1",
                     parameters={"horizon": 30, "samples": 2, "steps": 4, "seed": 3},
                     headers=auth())
    joints = r.as_numpy("joints")
    assert joints.shape == (2, 30, 22, 3) and joints.dtype == np.float32
    assert r.get_response()["id"] == "r-1"
    assert int(r.as_numpy("seed")[0]) == 3
    # The same seeded forecast as /v1/predict gives.
    np.testing.assert_allclose(joints, direct.joints, atol=1e-4)
    np.testing.assert_allclose(r.as_numpy("object_translation"), direct.object_translation,
                               atol=1e-4)
    assert int(r.as_numpy("consensus_sample")[0]) == direct.consensus
    # Binary tensors both ways (Triton's default): the same numbers.
    binary = []
    for t in _inputs(past, obj):
        a = {"joints": past.joints, "object_rotation": past.object_rotation,
             "object_translation": past.object_translation}.get(t.name())
        t.set_data_from_numpy(a.astype(np.float32) if a is not None
                              else np.array([obj.encode()], dtype=object), binary_data=True)
        binary.append(t)
    b = triton.infer("interdiff", binary, parameters={"horizon": 30, "samples": 2, "steps": 4,
                                                      "seed": 3}, headers=auth())
    np.testing.assert_allclose(b.as_numpy("joints"), joints, atol=1e-4)
    assert b.as_numpy("object_rotation").shape == (2, 30, 4)


def test_infer_errors_name_the_tensor(triton, data_root):
    past = read_omomo(data_root / "omomo/sequences/sub8_largebox_000.pt", start=40)
    with pytest.raises(InferenceServerException, match="unknown object"):
        triton.infer("interdiff", _inputs(past, "obj_" + "0" * 24), headers=auth())
    bad = _inputs(past, "obj_" + "0" * 24)
    bad[0] = http.InferInput("joints", [10, 22, 3], "INT32")
    bad[0].set_data_from_numpy(np.zeros((10, 22, 3), np.int32), binary_data=False)
    with pytest.raises(InferenceServerException, match="inputs.joints: datatype must be FP32"):
        triton.infer("interdiff", bad, headers=auth())
    with pytest.raises(InferenceServerException, match="parameters.horizon: must be int"):
        triton.infer("interdiff", _inputs(past, "obj_" + "0" * 24),
                     parameters={"horizon": "long"}, headers=auth())
    with pytest.raises(InferenceServerException, match="API key"):
        triton.infer("interdiff", _inputs(past, "obj_" + "0" * 24))
