"""The HTTP API (FastAPI): ``create_app(settings, engine)``; OpenAPI at /docs."""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import threading
import time
from collections.abc import AsyncIterator
from typing import Annotated

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response, StreamingResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.datastructures import UploadFile as StarletteUpload

from model.objects import ObjectAsset, ObjectError
from service import metrics
from service.batcher import Cancelled, DeadlineExceeded
from service.engine import (
    Engine,
    InvalidArgument,
    NotReady,
    PredictParams,
    QueueFull,
    RolloutSummary,
    WindowOut,
)
from service.registry import StoreUnavailable, UnknownObject
from service.schemas import ObjectSummary, PointsBody, PredictBody, PredictResponse
from service.settings import Settings

log = logging.getLogger(__name__)
OPEN_PATHS = ("/v2/health/", "/docs", "/openapi.json", "/redoc")


def get_engine(request: Request) -> Engine:
    return request.app.state.engine


EngineDep = Annotated[Engine, Depends(get_engine)]


def _error(status: int, message: str, field: str | None = None) -> JSONResponse:
    return JSONResponse({"error": message, "field": field}, status_code=status)


def error_response(e: BaseException) -> JSONResponse:
    """The engine's exceptions as HTTP statuses; never a bare 500 for a known failure."""
    if isinstance(e, InvalidArgument):
        return _error(422, str(e), e.field)
    if isinstance(e, ObjectError):
        return _error(422, str(e), "file" if str(e).startswith("file") else "points")
    if isinstance(e, UnknownObject):
        return _error(404, f"object_id: unknown object {e.args[0]!r}", "object_id")
    if isinstance(e, QueueFull):
        return _error(429, str(e))
    if isinstance(e, NotReady):
        return _error(503, str(e))
    if isinstance(e, StoreUnavailable):
        return _error(503, f"object store unavailable, cannot persist or load: {e}")
    if isinstance(e, DeadlineExceeded):
        return _error(504, str(e))
    log.exception("unexpected error", exc_info=e)
    return _error(500, f"internal error: {type(e).__name__}")


class Observe:
    """ASGI middleware: API keys, body size limit, request counts and latencies by route."""

    def __init__(self, app, settings: Settings) -> None:
        self.app, self.settings = app, settings

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = {"code": 500}

        async def send_observed(message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        headers = {k.decode().lower(): v.decode() for k, v in scope.get("headers", [])}
        refusal = self._refuse(headers, scope["path"])
        try:
            await (refusal or self.app)(scope, receive, send_observed)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            metrics.REQUESTS.labels("http", route, str(status["code"])).inc()
            metrics.LATENCY.labels("http", route).observe(time.perf_counter() - t0)

    def _refuse(self, headers: dict[str, str], path: str) -> JSONResponse | None:
        keys = self.settings.api_keys
        if keys and not (path.startswith(OPEN_PATHS) or path == "/metrics"):
            header = headers.get("authorization", "")
            token = header[7:] if header.lower().startswith("bearer ") else ""
            if not any(secrets.compare_digest(token, k) for k in keys):
                return _error(401, "missing or wrong API key (Authorization: Bearer <key>)")
        size = headers.get("content-length")
        limit = self.settings.max_mesh_bytes if path == "/v1/objects" else \
            self.settings.max_request_bytes
        if size is not None and size.isdigit() and int(size) > limit:
            return _error(413, f"request body of {size} bytes, the limit is {limit}")
        return None


def create_app(settings: Settings, engine: Engine) -> FastAPI:
    app = FastAPI(title="InterDiff prediction service", version="1.0",
                  description="Forecasts 3D human-object interactions (InterDiff, ICCV 2023).")
    app.add_middleware(Observe, settings=settings)
    app.state.engine = engine

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {}
        loc = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        return _error(422, f"{loc}: {first.get('msg', 'invalid')}", loc or None)

    @app.get("/v2/health/live")
    def live() -> dict:
        return {"live": True}

    @app.get("/v2/health/ready")
    def ready(engine: EngineDep) -> JSONResponse:
        ok = engine.ready.is_set() and not engine.draining.is_set()
        return JSONResponse({"ready": ok, "draining": engine.draining.is_set()},
                            status_code=200 if ok else 503)

    @app.get("/v2/models/interdiff")
    def model_metadata(engine: EngineDep) -> dict:
        return engine.metadata()

    @app.get("/metrics")
    def prometheus() -> Response:
        return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)

    @app.post("/v1/objects", response_model=ObjectSummary,
              responses={422: {}, 413: {}, 503: {}},
              openapi_extra={"requestBody": {"content": {
                  "multipart/form-data": {"schema": {"type": "object", "properties": {
                      "file": {"type": "string", "format": "binary"},
                      "name": {"type": "string"}}}},
                  "application/json": {"schema": PointsBody.model_json_schema()}}}})
    async def register(request: Request, engine: EngineDep) -> JSONResponse:
        """Register a mesh (multipart field ``file``: OBJ, PLY, GLB, STL) or a point cloud
        (JSON ``{"points": P x 3, "name": ...}``). The same content returns the same id."""
        kind = request.headers.get("content-type", "")
        try:
            if kind.startswith("multipart/form-data"):
                form = await request.form()
                upload = form.get("file")
                if not isinstance(upload, StarletteUpload):
                    return _error(422, "file: a mesh file is required", "file")
                data = await upload.read()
                if len(data) > settings.max_mesh_bytes:
                    return _error(413, f"file: {len(data)} bytes, limit {settings.max_mesh_bytes}",
                                  "file")
                name = str(form.get("name") or upload.filename or "")
                suffix = (upload.filename or "").rsplit(".", 1)[-1] if upload.filename else ""
                asset = await asyncio.to_thread(ObjectAsset.from_mesh_bytes, data, suffix,
                                                name.rsplit(".", 1)[0],
                                                settings.max_mesh_vertices)
            else:
                try:
                    body = PointsBody.model_validate_json(await request.body())
                except ValueError as e:
                    return _error(422, f"points: {e}".splitlines()[0], "points")
                if len(body.points) > settings.max_points:
                    return _error(422, f"points: {len(body.points)} points, limit "
                                       f"{settings.max_points}", "points")
                asset = ObjectAsset.from_points(np.asarray(body.points), body.name or "")
            summary = await asyncio.to_thread(engine.register, asset)
        except (ObjectError, StoreUnavailable) as e:
            return error_response(e)
        return JSONResponse(summary, status_code=201)

    @app.get("/v1/objects/{object_id}", response_model=ObjectSummary, responses={404: {}})
    async def get_object(object_id: str, engine: EngineDep) -> JSONResponse:
        try:
            return JSONResponse(await asyncio.to_thread(engine.object_summary, object_id))
        except (UnknownObject, StoreUnavailable) as e:
            return error_response(e)

    def params_of(body: PredictBody) -> PredictParams:
        return PredictParams(body.object_id, body.past.joints, body.past.object_rotation,
                             body.past.object_translation, body.horizon, body.samples,
                             body.steps, body.correction, body.seed, body.sampler,
                             body.temperature)

    @app.post("/v1/predict", response_model=PredictResponse,
              responses={404: {}, 422: {}, 429: {}, 503: {}})
    async def predict(body: PredictBody, request: Request, engine: EngineDep) -> JSONResponse:
        """Forecast ``horizon`` future frames; answers when the whole rollout is done."""
        cancel = threading.Event()
        try:
            items = await asyncio.to_thread(lambda: list(engine.rollout(params_of(body), cancel)))
        except Exception as e:  # noqa: BLE001 - mapped to a status
            return error_response(e)
        windows = [w for w in items if isinstance(w, WindowOut)]
        summary = next(w for w in items if isinstance(w, RolloutSummary))
        frames = [sum((w.frames[s] for w in windows), []) for s in range(summary.samples)]
        return JSONResponse({"frames": frames, "windows": [w.diagnostics for w in windows],
                             "summary": summary.to_dict()})

    @app.post("/v1/predict/stream", responses={200: {"content": {
        "application/x-ndjson": {}, "text/event-stream": {}}}})
    async def predict_stream(body: PredictBody, request: Request,
                             engine: EngineDep) -> Response:
        """Stream each window as soon as it exists (NDJSON, or SSE with
        ``Accept: text/event-stream``), then a final summary message."""
        sse = "text/event-stream" in request.headers.get("accept", "")
        cancel = threading.Event()
        windows = _threaded(engine.rollout(params_of(body), cancel), cancel)
        try:
            first = await windows.__anext__()  # errors before the first window get a status
        except StopAsyncIteration:
            return _error(500, "no output")
        except Exception as e:  # noqa: BLE001
            return error_response(e)
        t_start = time.perf_counter()

        def encode(item: WindowOut | RolloutSummary) -> str:
            if isinstance(item, WindowOut):
                msg = {"type": "window", "index": item.index, "first_frame": item.first_frame,
                       "frames": item.frames, "diagnostics": item.diagnostics}
            else:
                msg = {"type": "summary", **item.to_dict()}
            text = json.dumps(msg, separators=(",", ":"))
            return f"event: {msg['type']}\ndata: {text}\n\n" if sse else text + "\n"

        async def body_iter() -> AsyncIterator[str]:
            metrics.FIRST_WINDOW.observe(time.perf_counter() - t_start)
            try:
                yield encode(first)
                async for item in windows:
                    yield encode(item)
            except Exception as e:  # noqa: BLE001 - mid-stream: report in-band, then stop
                msg = {"type": "error", "error": str(e) or type(e).__name__}
                yield (f"event: error\ndata: {json.dumps(msg)}\n\n" if sse
                       else json.dumps(msg) + "\n")
            finally:
                cancel.set()

        return StreamingResponse(body_iter(), media_type="text/event-stream" if sse
                                 else "application/x-ndjson")

    return app


def _threaded(it, cancel: threading.Event) -> AsyncIterator:
    """Run a blocking iterator in a thread; its items arrive through an asyncio queue.

    When the consumer goes away (disconnect, cancellation), ``cancel`` is set, so the
    batcher drops the work at its next step.
    """
    loop = asyncio.get_running_loop()
    q: asyncio.Queue = asyncio.Queue()
    done = object()

    def pump() -> None:
        try:
            for item in it:
                loop.call_soon_threadsafe(q.put_nowait, item)
                if cancel.is_set():
                    break
        except BaseException as e:  # noqa: BLE001 - re-raised in the consumer
            loop.call_soon_threadsafe(q.put_nowait, e)
        finally:
            loop.call_soon_threadsafe(q.put_nowait, done)

    threading.Thread(target=pump, name="rollout", daemon=True).start()

    async def consume() -> AsyncIterator:
        try:
            while True:
                item = await q.get()
                if item is done:
                    return
                if isinstance(item, BaseException):
                    if isinstance(item, Cancelled):
                        return
                    raise item
                yield item
        finally:
            cancel.set()

    return consume()
