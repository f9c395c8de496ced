"""The gRPC API: ``interdiff.v1.InterDiff``, the standard health service and reflection."""

from __future__ import annotations

import logging
import threading
import time
from concurrent import futures

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from service import metrics, request_ids
from service.derivation import MeshFile, PointCloud
from service.engine import Engine, PredictParams, RolloutSummary, WindowOut
from service.errors import InvalidArgument, ServiceError, as_service_error, check_api_key
from service.grpc_gen.interdiff.v1 import interdiff_pb2 as pb
from service.grpc_gen.interdiff.v1 import interdiff_pb2_grpc as pb_grpc
from service.settings import Settings

log = logging.getLogger(__name__)
SERVICE = pb.DESCRIPTOR.services_by_name["InterDiff"].full_name
# Exact methods that need no API key: health and reflection.
OPEN_METHODS = frozenset({"/grpc.health.v1.Health/Check", "/grpc.health.v1.Health/Watch",
                          "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"})


# Trailing metadata of every error: the request field at fault, so a client need not parse it
# out of the message (HTTP sends the same in the error body's ``field``).
FIELD_METADATA = "interdiff-field"


def abort(context: grpc.ServicerContext, err: ServiceError) -> None:
    """End the call with ``err``'s status code and message, its field in trailing metadata."""
    if err.field:
        context.set_trailing_metadata(((FIELD_METADATA, err.field),))
    context.abort(err.grpc_code, str(err))


def _frames(frames: list[dict]) -> list[pb.Frame]:
    return [pb.Frame(joints=np.ravel(f["joints"]).tolist(), object_rotation=f["object_rotation"],
                     object_translation=f["object_translation"]) for f in frames]


def _diagnostics(d: dict) -> pb.WindowDiagnostics:
    return pb.WindowDiagnostics(index=d["index"], first_frame=d["first_frame"],
                                frames=d["frames"], corrected_steps=d["corrected_steps"],
                                reference=d["reference"] or "",
                                compute_seconds=d["compute_seconds"],
                                plausibility=[pb.SamplePlausibility(
                                    **{**p, "contact_marker": p["contact_marker"] or ""})
                                    for p in d["plausibility"]])


def _summary(s: RolloutSummary) -> pb.Summary:
    return pb.Summary(**s.to_dict())


def _params(req: pb.PredictRequest) -> PredictParams:
    for i, f in enumerate(req.past):
        for name, n in (("joints", 66), ("object_rotation", 4), ("object_translation", 3)):
            if len(getattr(f, name)) != n:
                raise InvalidArgument(f"past[{i}].{name}",
                                      f"expected {n} values, got {len(getattr(f, name))}")
    h = len(req.past)
    return PredictParams(
        req.object_id,
        np.array([list(f.joints) for f in req.past], dtype=np.float64).reshape(h, 22, 3),
        np.array([list(f.object_rotation) for f in req.past]).reshape(h, 4),
        np.array([list(f.object_translation) for f in req.past]).reshape(h, 3),
        req.horizon, req.samples, req.steps,
        req.correction_mode or (req.correction if req.HasField("correction") else None),
        req.seed if req.HasField("seed") else None, req.sampler or None,
        req.temperature if req.HasField("temperature") else None,
        req.hold if req.HasField("hold") else None,
        req.pace if req.HasField("pace") else None,
        req.blend if req.HasField("blend") else None)


class InterDiffServicer(pb_grpc.InterDiffServicer):
    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def _run(self, request, context):
        cancel = threading.Event()
        context.add_callback(cancel.set)
        remaining = context.time_remaining()
        deadline = time.monotonic() + remaining if remaining is not None else None
        return self.engine.rollout(_params(request), cancel, deadline)

    def _observe(self, route: str, t0: float, code: grpc.StatusCode) -> None:
        metrics.REQUESTS.labels("grpc", route, code.name).inc()
        metrics.LATENCY.labels("grpc", route).observe(time.perf_counter() - t0)

    def Predict(self, request, context):
        t0 = time.perf_counter()
        try:
            items = list(self._run(request, context))
        except Exception as e:  # noqa: BLE001 - mapped to a status code
            err = as_service_error(e)
            self._observe("Predict", t0, err.grpc_code)
            abort(context, err)
        windows = [w for w in items if isinstance(w, WindowOut)]
        summary = next(w for w in items if isinstance(w, RolloutSummary))
        samples = [pb.Sample(frames=_frames(sum((w.frames[s] for w in windows), [])))
                   for s in range(summary.samples)]
        self._observe("Predict", t0, grpc.StatusCode.OK)
        return pb.PredictResponse(samples=samples,
                                  windows=[_diagnostics(w.diagnostics) for w in windows],
                                  summary=_summary(summary))

    def PredictStream(self, request, context):
        t0 = time.perf_counter()
        code = grpc.StatusCode.OK
        try:
            for i, item in enumerate(self._run(request, context)):
                if i == 0:
                    metrics.FIRST_WINDOW.observe(time.perf_counter() - t0)
                if isinstance(item, WindowOut):
                    yield pb.PredictStreamResponse(window=pb.Window(
                        diagnostics=_diagnostics(item.diagnostics),
                        samples=[pb.Sample(frames=_frames(s)) for s in item.frames]))
                else:
                    yield pb.PredictStreamResponse(summary=_summary(item))
        except Exception as e:  # noqa: BLE001
            err = as_service_error(e)
            code = err.grpc_code
            if code != grpc.StatusCode.CANCELLED:
                abort(context, err)
        finally:
            self._observe("PredictStream", t0, code)

    def RegisterObject(self, request, context):
        t0 = time.perf_counter()
        try:
            s = self.engine.settings
            which = request.WhichOneof("source")
            name = request.name[:200]
            if which == "mesh":
                source: MeshFile | PointCloud = MeshFile(
                    request.mesh.data, request.mesh.format, name, s.max_mesh_vertices,
                    field="mesh.data")
            elif which == "points":
                n = len(request.points.xyz)
                if n % 3:
                    raise InvalidArgument("points.xyz", f"expected P x 3 values, got {n}")
                source = PointCloud(np.asarray(request.points.xyz, dtype=np.float64)
                                    .reshape(-1, 3), name, field="points.xyz")
            else:
                raise InvalidArgument("source", "give a mesh or points")
            summary = self.engine.register(source)
        except Exception as e:  # noqa: BLE001
            err = as_service_error(e)
            self._observe("RegisterObject", t0, err.grpc_code)
            abort(context, err)
        self._observe("RegisterObject", t0, grpc.StatusCode.OK)
        return pb.ObjectSummary(**summary)

    def GetObject(self, request, context):
        t0 = time.perf_counter()
        try:
            summary = self.engine.object_summary(request.object_id)
        except Exception as e:  # noqa: BLE001
            err = as_service_error(e)
            self._observe("GetObject", t0, err.grpc_code)
            abort(context, err)
        self._observe("GetObject", t0, grpc.StatusCode.OK)
        return pb.ObjectSummary(**summary)


class AuthInterceptor(grpc.ServerInterceptor):
    """When API keys are set, every method except health and reflection needs one."""

    def __init__(self, keys: list[str]) -> None:
        self.keys = keys

    def intercept_service(self, continuation, details):
        if not self.keys or details.method in OPEN_METHODS:
            return continuation(details)
        meta = dict(details.invocation_metadata or ())
        try:
            check_api_key(meta.get("authorization"), self.keys)
            return continuation(details)
        except ServiceError as e:
            refusal = e

        def deny(request, context):
            abort(context, refusal)

        handler = continuation(details)
        if handler is not None and handler.response_streaming:
            return grpc.unary_stream_rpc_method_handler(deny)
        return grpc.unary_unary_rpc_method_handler(deny)


class RequestIdInterceptor(grpc.ServerInterceptor):
    """Every call gets its request id (the caller's ``x-request-id`` metadata, or a new one),
    sent back as initial metadata and current while its handler runs, so log lines carry
    it."""

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if handler is None or handler.request_streaming:
            return handler
        given = dict(details.invocation_metadata or ()).get(request_ids.HEADER)

        def begin(context) -> None:
            rid = request_ids.begin(given)
            context.send_initial_metadata(((request_ids.HEADER, rid),))

        if handler.response_streaming:
            def streaming(request, context):
                begin(context)
                yield from handler.unary_stream(request, context)

            return grpc.unary_stream_rpc_method_handler(
                streaming, handler.request_deserializer, handler.response_serializer)

        def unary(request, context):
            begin(context)
            return handler.unary_unary(request, context)

        return grpc.unary_unary_rpc_method_handler(
            unary, handler.request_deserializer, handler.response_serializer)


def build_server(settings: Settings, engine: Engine, shared: bool = False
                 ) -> tuple[grpc.Server, health.HealthServicer, int]:
    """The gRPC server, its health servicer and its port; ``shared``: one of several workers'
    on the same port (SO_REUSEPORT, ``service/workers.py``)."""
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max(8, settings.queue_size)),
                         interceptors=[RequestIdInterceptor(),
                                       AuthInterceptor(settings.api_keys)],
                         options=[("grpc.max_receive_message_length", settings.max_mesh_bytes
                                   + 1024 * 1024), ("grpc.so_reuseport", int(shared))])
    pb_grpc.add_InterDiffServicer_to_server(InterDiffServicer(engine), server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for name in ("", SERVICE):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    reflection.enable_server_reflection(
        (SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    port = server.add_insecure_port(f"{settings.host}:{settings.grpc_port}")
    return server, health_servicer, port


def set_serving(health_servicer: health.HealthServicer, serving: bool) -> None:
    status = (health_pb2.HealthCheckResponse.SERVING if serving
              else health_pb2.HealthCheckResponse.NOT_SERVING)
    for name in ("", SERVICE):
        health_servicer.set(name, status)
