"""The two wire formats behind one interface: JSON over HTTP and protobuf over gRPC.

A transport turns one call into one wire request and the service's answer (or refusal) into
plain dicts and typed errors (``errors``); retries, deadlines and numpy arrays are the
client's (``client.py``). Both speak the same dict shapes: the HTTP API's JSON.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

import grpc
import httpx

from interdiff_client import errors
from interdiff_client.grpc_gen.interdiff.v1 import interdiff_pb2 as pb
from interdiff_client.grpc_gen.interdiff.v1 import interdiff_pb2_grpc as pb_grpc

SERVICE = "interdiff.v1.InterDiff"
FIELD_METADATA = "interdiff-field"  # the service's trailing metadata: the field at fault
MAX_MESSAGE = 64 * 1024 * 1024


class Transport(Protocol):
    def health(self, timeout: float) -> dict[str, bool]: ...

    def register(self, source: ObjectSource, timeout: float) -> dict[str, Any]: ...

    def get_object(self, object_id: str, timeout: float) -> dict[str, Any]: ...

    def predict(self, request: dict[str, Any], timeout: float) -> dict[str, Any]: ...

    def stream(self, request: dict[str, Any], timeout: float) -> Iterator[dict[str, Any]]: ...

    def close(self) -> None: ...


class ObjectSource:
    """A mesh file's bytes and format, or a point cloud (P x 3 nested lists)."""

    def __init__(self, *, mesh: bytes | None = None, format: str = "",  # noqa: A002
                 points: list[list[float]] | None = None, name: str = "") -> None:
        self.mesh, self.format, self.points, self.name = mesh, format, points, name


# ---- HTTP ----------------------------------------------------------------------------------

def _http_error(r: httpx.Response) -> errors.InterDiffError:
    try:
        body = r.json()
        message, field, code = body["error"], body.get("field"), body.get("code", "")
    except (ValueError, KeyError, TypeError):
        message, field, code = r.text[:500] or r.reason_phrase, None, ""
    cls = errors.BY_CODE.get(code) or errors.BY_STATUS.get(r.status_code,
                                                           errors.InterDiffError)
    return cls(message, field)


class HTTPTransport:
    def __init__(self, url: str, api_key: str | None) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers)

    def _call(self, method: str, path: str, timeout: float, **kw) -> httpx.Response:
        try:
            r = self.http.request(method, path, timeout=timeout, **kw)
        except httpx.TimeoutException as e:
            raise errors.DeadlineExceeded(f"no answer within {timeout:.1f} s ({e})") from e
        except httpx.TransportError as e:
            raise errors.Unavailable(f"cannot reach {self.http.base_url} ({e})") from e
        if r.status_code >= 400:
            raise _http_error(r)
        return r

    def health(self, timeout: float) -> dict[str, bool]:
        try:
            r = self.http.get("/v2/health/ready", timeout=timeout)
            return {"ready": bool(r.json()["ready"]), "draining": bool(r.json()["draining"])}
        except (httpx.HTTPError, ValueError, KeyError) as e:
            raise errors.Unavailable(f"cannot reach {self.http.base_url} ({e})") from e

    def register(self, source: ObjectSource, timeout: float) -> dict[str, Any]:
        if source.mesh is not None:
            name = f"{source.name or 'object'}.{source.format}"
            return self._call("POST", "/v1/objects", timeout,
                              files={"file": (name, source.mesh)},
                              data={"name": source.name} if source.name else None).json()
        body: dict[str, Any] = {"points": source.points}
        if source.name:
            body["name"] = source.name
        return self._call("POST", "/v1/objects", timeout, json=body).json()

    def get_object(self, object_id: str, timeout: float) -> dict[str, Any]:
        return self._call("GET", f"/v1/objects/{object_id}", timeout).json()

    def predict(self, request: dict[str, Any], timeout: float) -> dict[str, Any]:
        return self._call("POST", "/v1/predict", timeout, json=request).json()

    def stream(self, request: dict[str, Any], timeout: float) -> Iterator[dict[str, Any]]:
        try:
            with self.http.stream("POST", "/v1/predict/stream", json=request,
                                  timeout=timeout) as r:
                if r.status_code >= 400:
                    r.read()
                    raise _http_error(r)
                for line in r.iter_lines():
                    if not line.strip():
                        continue
                    msg = json.loads(line)
                    if msg.get("type") == "error":
                        raise errors.from_code(msg.get("code", ""), msg.get("error", ""),
                                               msg.get("field"))
                    yield msg
        except httpx.TimeoutException as e:
            raise errors.DeadlineExceeded(f"no answer within {timeout:.1f} s ({e})") from e
        except httpx.TransportError as e:  # includes a stream cut by a dying server
            raise errors.Unavailable(f"lost {self.http.base_url} ({e})") from e

    def close(self) -> None:
        self.http.close()


# ---- gRPC ----------------------------------------------------------------------------------

def _grpc_error(e: grpc.RpcError) -> errors.InterDiffError:
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    message = (e.details() if hasattr(e, "details") else None) or str(code)
    trailing = dict(e.trailing_metadata() or ()) if hasattr(e, "trailing_metadata") else {}
    field = trailing.get(FIELD_METADATA)
    return errors.BY_CODE.get(code.name.lower(), errors.InterDiffError)(message, field)


def _frames_pb(frames: dict[str, list]) -> list[pb.Frame]:
    return [pb.Frame(joints=[v for joint in j for v in joint], object_rotation=r,
                     object_translation=t)
            for j, r, t in zip(frames["joints"], frames["object_rotation"],
                               frames["object_translation"], strict=True)]


def _frames_json(frames) -> list[dict[str, Any]]:
    out = []
    for f in frames:
        j = list(f.joints)
        out.append({"joints": [j[i:i + 3] for i in range(0, len(j), 3)],
                    "object_rotation": list(f.object_rotation),
                    "object_translation": list(f.object_translation)})
    return out


def _diagnostics_json(d) -> dict[str, Any]:
    return {"index": d.index, "first_frame": d.first_frame, "frames": d.frames,
            "corrected_steps": list(d.corrected_steps), "reference": d.reference or None,
            "compute_seconds": d.compute_seconds,
            "plausibility": [{**_fields(p), "contact_marker": p.contact_marker or None}
                             for p in d.plausibility]}


def _fields(msg) -> dict[str, Any]:
    return {f.name: getattr(msg, f.name) for f in msg.DESCRIPTOR.fields}


def _request_pb(r: dict[str, Any]) -> pb.PredictRequest:
    c = r.get("correction")
    return pb.PredictRequest(
        object_id=r["object_id"], past=_frames_pb(r["past"]), horizon=r.get("horizon") or 0,
        samples=r.get("samples") or 0, steps=r.get("steps") or 0,
        correction_mode=c if isinstance(c, str) else "",
        **({"correction": c} if isinstance(c, bool) else {}),
        **({"seed": r["seed"]} if r.get("seed") is not None else {}),
        sampler=r.get("sampler") or "",
        **({"temperature": r["temperature"]} if r.get("temperature") is not None else {}),
        **({"hold": r["hold"]} if r.get("hold") is not None else {}),
        **({"pace": r["pace"]} if r.get("pace") is not None else {}),
        **({"blend": r["blend"]} if r.get("blend") is not None else {}))


class GRPCTransport:
    def __init__(self, target: str, api_key: str | None) -> None:
        self.target = target
        self.channel = grpc.insecure_channel(target, options=[
            ("grpc.max_receive_message_length", MAX_MESSAGE),
            ("grpc.max_send_message_length", MAX_MESSAGE)])
        self.stub = pb_grpc.InterDiffStub(self.channel)
        self.metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()

    def _unary(self, method, request, timeout: float):
        try:
            return method(request, timeout=timeout, metadata=self.metadata)
        except grpc.RpcError as e:
            raise _grpc_error(e) from None

    def health(self, timeout: float) -> dict[str, bool]:
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        try:
            r = health_pb2_grpc.HealthStub(self.channel).Check(
                health_pb2.HealthCheckRequest(service=SERVICE), timeout=timeout)
        except grpc.RpcError as e:
            raise _grpc_error(e) from None
        ready = r.status == health_pb2.HealthCheckResponse.SERVING
        return {"ready": ready, "draining": False}

    def register(self, source: ObjectSource, timeout: float) -> dict[str, Any]:
        if source.mesh is not None:
            req = pb.RegisterObjectRequest(mesh=pb.MeshFile(data=source.mesh,
                                                            format=source.format),
                                           name=source.name)
        else:
            req = pb.RegisterObjectRequest(points=pb.PointCloud(
                xyz=[v for p in source.points or () for v in p]), name=source.name)
        return _summary_of_object(self._unary(self.stub.RegisterObject, req, timeout))

    def get_object(self, object_id: str, timeout: float) -> dict[str, Any]:
        return _summary_of_object(self._unary(self.stub.GetObject,
                                              pb.GetObjectRequest(object_id=object_id),
                                              timeout))

    def predict(self, request: dict[str, Any], timeout: float) -> dict[str, Any]:
        r = self._unary(self.stub.Predict, _request_pb(request), timeout)
        return {"frames": [_frames_json(s.frames) for s in r.samples],
                "windows": [_diagnostics_json(w) for w in r.windows],
                "summary": _fields(r.summary)}

    def stream(self, request: dict[str, Any], timeout: float) -> Iterator[dict[str, Any]]:
        call = self.stub.PredictStream(_request_pb(request), timeout=timeout,
                                       metadata=self.metadata)
        try:
            for msg in call:
                if msg.WhichOneof("message") == "window":
                    d = _diagnostics_json(msg.window.diagnostics)
                    yield {"type": "window", "index": d["index"],
                           "first_frame": d["first_frame"],
                           "frames": [_frames_json(s.frames) for s in msg.window.samples],
                           "diagnostics": d}
                else:
                    yield {"type": "summary", **_fields(msg.summary)}
        except grpc.RpcError as e:
            raise _grpc_error(e) from None
        finally:
            call.cancel()  # a consumer that stops early stops the server's work

    def close(self) -> None:
        self.channel.close()


def _summary_of_object(s) -> dict[str, Any]:
    d = _fields(s)
    d["bounds_min"], d["bounds_max"] = list(s.bounds_min), list(s.bounds_max)
    return d


def open_transport(url: str, transport: str, api_key: str | None) -> Transport:
    """``http``: url like ``http://host:8000``; ``grpc``: ``host:50051`` (a ``grpc://``
    prefix is dropped)."""
    if transport == "http":
        if "://" not in url:
            url = "http://" + url
        return HTTPTransport(url, api_key)
    if transport == "grpc":
        return GRPCTransport(url.split("://", 1)[-1], api_key)
    raise ValueError(f"transport: expected 'http' or 'grpc', got {transport!r}")


def mesh_source(path: Path, name: str | None = None) -> ObjectSource:
    return ObjectSource(mesh=path.read_bytes(), format=path.suffix.lstrip(".").lower(),
                        name=name if name is not None else path.stem)
