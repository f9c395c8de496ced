"""The HTTP API (FastAPI): ``create_app(settings, engine)``; OpenAPI at /openapi.json, docs
at /docs (served by the service itself, no internet needed)."""

import asyncio
import logging
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path as FilePath
from typing import Annotated, Any

import numpy as np
import orjson
from fastapi import Depends, FastAPI, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response, StreamingResponse
from fastapi.security import HTTPBearer
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import ValidationError
from starlette.datastructures import UploadFile as StarletteUpload
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.objects import OBJECT_ID_PATTERN
from service import inference_protocol, metrics, request_ids
from service.derivation import MeshFile, PointCloud
from service.engine import Engine, PredictParams, RolloutSummary, WindowOut
from service.errors import (
    BadRequest,
    Cancelled,
    InvalidArgument,
    NotReady,
    ServiceError,
    TooLarge,
    as_service_error,
    check_api_key,
)
from service.schemas import (
    ErrorBody,
    Health,
    ObjectShape,
    ObjectSummary,
    PredictResponse,
    request_models,
)
from service.settings import Settings

log = logging.getLogger(__name__)
STATIC = "/docs/static"
# The browser viewer's static files (no build step): public, like the docs; the API calls it
# makes carry the API key the user types in.
VIEWER = "/viewer"
VIEWER_FILES = FilePath(__file__).resolve().parent / "viewer"
# Exact paths that need no API key: health, the API's own description, metrics.
OPEN_PATHS = frozenset({"/v2/health/live", "/v2/health/ready", "/docs", "/redoc",
                        "/docs/oauth2-redirect", "/openapi.json", "/metrics"} |
                       {f"{STATIC}/{f}" for f in ("swagger-ui-bundle.js", "swagger-ui.css",
                                                  "favicon.png", "redoc.standalone.js")})
BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})
# Paths polled by probes and scrapers: counted, never logged.
QUIET_PATHS = frozenset({"/v2/health/live", "/v2/health/ready", "/metrics"})
MULTIPART_OVERHEAD = 64 * 1024  # boundaries and the name field around a mesh upload
ERRORS = {status: {"model": ErrorBody, "description": text} for status, text in (
    (400, "malformed request (e.g. a multipart body that cannot be parsed)"),
    (401, "missing or wrong API key"), (404, "unknown object"),
    (413, "request body over the limit"), (422, "invalid field (named in `field`)"),
    (429, "queue full: retry later"), (503, "not ready, draining, or the object store is "
                                            "unavailable"),
    (504, "deadline exceeded"), (500, "internal error (details in the server log only)"))}


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: ERRORS[s] for s in (*statuses, 401, 413, 500, 503)}


def get_engine(request: Request) -> Engine:
    return request.app.state.engine


EngineDep = Annotated[Engine, Depends(get_engine)]
# Documents the scheme (the docs page's Authorize button); the check itself is the one
# shared with gRPC, in the middleware below.
BEARER = [Depends(HTTPBearer(auto_error=False, description="an API key, when the server "
                             "has INTERDIFF_API_KEYS set"))]


def error_response(e: BaseException) -> JSONResponse:
    err = as_service_error(e)
    return JSONResponse(err.body(), status_code=err.http_status)


class Guard:
    """ASGI middleware, before any route: the API key, the body size limit enforced while
    the body arrives (chunked or not), and request counts and latencies by route."""

    def __init__(self, app, settings: Settings) -> None:
        self.app, self.settings = app, settings
        # Which of several workers answered (service/workers.py), for logs and load checks.
        self._worker = ([] if settings.worker is None else
                        [(b"x-interdiff-worker", str(settings.worker).encode())])

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = {"code": 500}
        rid = request_ids.begin(dict(scope.get("headers", [])).get(b"x-request-id"))

        async def send_observed(message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                message = {**message, "headers": [*message.get("headers", []),
                                                  (b"x-request-id", rid.encode()),
                                                  *self._worker]}
            await send(message)

        try:
            refusal, receive = await self._admit(scope, receive)
            await (refusal or self.app)(scope, receive, send_observed)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            took = time.perf_counter() - t0
            metrics.REQUESTS.labels("http", route, str(status["code"])).inc()
            metrics.LATENCY.labels("http", route).observe(took)
            if scope["path"] not in QUIET_PATHS:
                log.info("%s %s %d %.3f s", scope["method"], scope["path"], status["code"], took)

    async def _admit(self, scope, receive):
        headers = dict(scope.get("headers", []))  # raw bytes: any header bytes are fine here
        path = scope["path"]
        if path not in OPEN_PATHS and path != VIEWER and not path.startswith(VIEWER + "/"):
            try:
                check_api_key(headers.get(b"authorization"), self.settings.api_keys)
            except ServiceError as e:
                return error_response(e), receive
        if scope["method"] not in BODY_METHODS:
            return None, receive
        limit = (self.settings.max_mesh_bytes + MULTIPART_OVERHEAD
                 if scope["path"] == "/v1/objects" else self.settings.max_request_bytes)
        size = headers.get(b"content-length", b"")
        if size.isdigit() and int(size) > limit:
            return error_response(TooLarge(None, f"request body of {int(size)} bytes, the "
                                           f"limit is {limit}")), receive
        # Read the body here, counting, so no route ever holds more than the limit.
        parts: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client left mid-body
                break
            parts.append(message.get("body", b""))
            total += len(parts[-1])
            if total > limit:
                return error_response(TooLarge(None, f"request body over the limit of {limit} "
                                               "bytes")), receive
            if not message.get("more_body", False):
                break
        replay = [{"type": "http.request", "body": b"".join(parts), "more_body": False}]

        async def replayed():
            return replay.pop() if replay else await receive()

        return None, replayed


def create_app(settings: Settings, engine: Engine) -> FastAPI:
    PredictBody, PointsBody = request_models(settings)
    app = FastAPIOffline(
        title="InterDiff prediction service", version="1.0", static_url=STATIC,
        description="Forecasts 3D human-object interactions (InterDiff, ICCV 2023). Register "
        "an object, then send past frames and get its future, whole or streamed. Every error "
        "is an `ErrorBody` naming the field at fault.")
    app.add_middleware(Guard, settings=settings)
    app.state.engine = engine
    app.mount(VIEWER, StaticFiles(directory=VIEWER_FILES, html=True), name="viewer")

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(_first_invalid(exc.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        body = {"error": str(exc.detail), "field": None, "code": {
            400: "invalid_argument", 404: "not_found", 405: "unimplemented"}.get(
                exc.status_code, "unknown")}
        return JSONResponse(body, status_code=exc.status_code, headers=exc.headers)

    @app.get("/v2/health/live", responses=errors())
    def live() -> dict:
        return {"live": True}

    @app.get("/v2/health/ready", response_model=Health,
             responses={503: {"model": Health, "description": "not ready or draining"}})
    def ready(engine: EngineDep) -> JSONResponse:
        ok = engine.serving()
        return JSONResponse({"ready": ok, "draining": engine.draining.is_set()},
                            status_code=200 if ok else 503)

    @app.get("/v2", dependencies=BEARER, responses=errors())
    def server_metadata() -> dict:
        """The open inference protocol's server metadata."""
        return inference_protocol.server_metadata()

    @app.get("/v2/models/interdiff", dependencies=BEARER, responses=errors())
    def model_metadata(engine: EngineDep) -> dict:
        """The open inference protocol's model metadata (its input and output tensors), and
        the model's configs, training data and figures."""
        return inference_protocol.model_metadata(engine.metadata())

    @app.get("/v2/models/interdiff/ready", dependencies=BEARER, response_class=Response,
             responses={200: {"description": "the model serves (no body)"}, **errors(503)})
    def model_ready(engine: EngineDep) -> Response:
        """200 when the model serves, 503 while it loads or drains (the protocol's model
        readiness; the same as /v2/health/ready for this one-model server)."""
        if engine.serving():
            return Response(status_code=200)
        return error_response(NotReady("the model is loading or the server is draining"))

    @app.post("/v2/models/interdiff/infer", dependencies=BEARER,
              responses={200: {"description": "output tensors", "content": {
                  "application/json": {"schema": inference_protocol.RESPONSE_SCHEMA},
                  "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}},
                  **errors(400, 404, 422, 429, 504)},
              openapi_extra={"requestBody": {"required": True, "content": {
                  "application/json": {"schema": inference_protocol.REQUEST_SCHEMA}}}})
    async def infer(request: Request, engine: EngineDep) -> Response:
        """The forecast by the open inference protocol (KServe v2): inputs ``joints`` FP32
        [H, 22, 3], ``object_rotation`` FP32 [H, 4], ``object_translation`` FP32 [H, 3],
        ``object_id`` BYTES [1]; parameters ``horizon``, ``samples``, ``steps``,
        ``correction``, ``seed``, ``sampler``, ``temperature``, ``hold``, ``pace``,
        ``blend``; outputs ``joints`` [S, F, 22, 3], ``object_rotation`` [S, F, 4],
        ``object_translation`` [S, F, 3], ``consensus_sample``, ``seed``. Tensors as JSON or
        by the binary extension."""
        try:
            body, blob = inference_protocol.parse_request(
                await request.body(), request.headers.get(inference_protocol.HEADER_LENGTH))
            params = inference_protocol.params_of(body, blob)
            wanted = inference_protocol.wanted_outputs(body)
            items = [item async for item in forecast(engine, params, request)[0]]
            request_id = body.get("id")
            content, head = inference_protocol.infer_response(
                items, request_id if isinstance(request_id, str) else None, wanted)
        except Exception as e:  # noqa: BLE001 - mapped to a status
            return error_response(e)
        if head is None:
            return Response(content, media_type="application/json")
        return Response(content, media_type="application/octet-stream",
                        headers={inference_protocol.HEADER_LENGTH: str(head)})

    @app.get("/metrics", response_class=PlainTextResponse, responses={200: {
        "description": f"Prometheus text format ({CONTENT_TYPE_LATEST})"}})
    def prometheus() -> Response:
        content, media_type = metrics.exposition()
        return Response(content, media_type=media_type)

    @app.post("/v1/objects", response_model=ObjectSummary, status_code=201,
              dependencies=BEARER, responses=errors(400, 422, 429),
              openapi_extra={"requestBody": {"required": True, "content": {
                  "multipart/form-data": {"schema": {
                      "type": "object", "required": ["file"], "properties": {
                          "file": {"type": "string", "format": "binary", "description":
                                   "OBJ, PLY, GLB or STL (the type from the file name), at "
                                   f"most {settings.max_mesh_bytes} bytes and "
                                   f"{settings.max_mesh_vertices} vertices"},
                          "name": {"type": "string", "maxLength": 200}}}},
                  "application/json": {"schema": PointsBody.model_json_schema(
                      ref_template="#/components/schemas/{model}")}}}})
    async def register(request: Request, engine: EngineDep) -> JSONResponse:
        """Register a mesh (multipart field ``file``: OBJ, PLY, GLB, STL) or a point cloud
        (JSON ``{"points": P x 3, "name": ...}``). The same content returns the same id.
        Its geometry is derived before it is stored, in a worker with time and memory
        limits."""
        kind = request.headers.get("content-type", "")
        source: MeshFile | PointCloud
        try:
            if kind.startswith("multipart/form-data"):
                source = await _mesh_upload(request, settings)
            elif kind.split(";")[0].strip() in ("application/json", ""):
                try:
                    body = PointsBody.model_validate_json(await request.body())
                except ValidationError as e:
                    raise _first_invalid(e.errors(), "points") from None
                points = body.model_dump()
                source = PointCloud(np.asarray(points["points"], dtype=np.float64),
                                    points["name"] or "")
            else:
                raise InvalidArgument("content-type", "send multipart/form-data (a mesh "
                                      "file) or application/json (points)")
            summary = await asyncio.to_thread(engine.register, source)
        except Exception as e:  # noqa: BLE001 - mapped to a status
            return error_response(e)
        return JSONResponse(summary, status_code=201)

    @app.get("/v1/objects/{object_id}", response_model=ObjectSummary, dependencies=BEARER,
             responses=errors(404, 422))
    async def get_object(object_id: Annotated[str, Path(pattern=OBJECT_ID_PATTERN,
                                                        max_length=28)],
                         engine: EngineDep) -> JSONResponse:
        try:
            return JSONResponse(await asyncio.to_thread(engine.object_summary, object_id))
        except Exception as e:  # noqa: BLE001
            return error_response(e)

    @app.get("/v1/objects/{object_id}/shape", response_model=ObjectShape,
             dependencies=BEARER, responses=errors(404, 422))
    async def get_object_shape(object_id: Annotated[str, Path(pattern=OBJECT_ID_PATTERN,
                                                              max_length=28)],
                               engine: EngineDep) -> JSONResponse:
        """The registered mesh or point cloud in the object's own frame (what the viewer
        draws)."""
        try:
            return JSONResponse(await asyncio.to_thread(engine.object_shape, object_id))
        except Exception as e:  # noqa: BLE001
            return error_response(e)

    def params_of(body) -> PredictParams:
        return PredictParams(body.object_id, body.past.joints, body.past.object_rotation,
                             body.past.object_translation, body.horizon, body.samples,
                             body.steps, body.correction, body.seed, body.sampler,
                             body.temperature, body.hold, body.pace, body.blend)

    def forecast(engine: Engine, params: PredictParams, request: Request
                 ) -> tuple[AsyncIterator, threading.Event]:
        """The engine's rollout of a request, run in a thread and stopped (its cancel flag
        set) when the client disconnects."""
        cancel = threading.Event()
        return _until_disconnected(_threaded(engine.rollout(params, cancel), cancel), request,
                                   cancel), cancel

    @app.post("/v1/predict", response_model=PredictResponse, dependencies=BEARER,
              responses=errors(400, 404, 422, 429, 504))
    async def predict(body: PredictBody, request: Request,  # type: ignore[valid-type]
                      engine: EngineDep) -> Response:
        """Forecast ``horizon`` future frames; answers when the whole rollout is done. A
        client that disconnects stops the work at the next diffusion step."""
        items: list = []
        try:
            async for item in forecast(engine, params_of(body), request)[0]:
                items.append(item)
        except Exception as e:  # noqa: BLE001 - mapped to a status
            return error_response(e)
        windows = [w for w in items if isinstance(w, WindowOut)]
        summary = next(w for w in items if isinstance(w, RolloutSummary))
        frames = [sum((w.frames[s] for w in windows), []) for s in range(summary.samples)]
        # orjson: the same JSON numbers as the standard library's, 10-15x sooner for a
        # forecast's thousands of frame values (the frames are finite: the engine checks).
        return Response(orjson.dumps({"frames": frames,
                                      "windows": [w.diagnostics for w in windows],
                                      "summary": summary.to_dict()}),
                        media_type="application/json")

    @app.post("/v1/predict/stream", dependencies=BEARER, responses={
        200: {"content": {"application/x-ndjson": {"schema": {"type": "string"}},
                          "text/event-stream": {"schema": {"type": "string"}}},
              "description": "one JSON message per line (or SSE event): `window` messages, "
                             "then a `summary`, or an `error` message if it fails midway"},
        **errors(400, 404, 422, 429, 504)})
    async def predict_stream(body: PredictBody, request: Request,  # type: ignore[valid-type]
                             engine: EngineDep) -> Response:
        """Stream each window as soon as it exists (NDJSON, or SSE with
        ``Accept: text/event-stream``), then a final summary message."""
        sse = "text/event-stream" in request.headers.get("accept", "")
        windows, cancel = forecast(engine, params_of(body), request)
        try:
            first = await windows.__anext__()  # errors before the first window get a status
        except Exception as e:  # noqa: BLE001
            return error_response(e)
        t_start = time.perf_counter()

        def encode(msg: dict) -> bytes:
            text = orjson.dumps(msg)  # as in predict
            return b"event: %s\ndata: %s\n\n" % (msg["type"].encode(), text) if sse \
                else text + b"\n"

        def message(item: WindowOut | RolloutSummary) -> dict:
            if isinstance(item, WindowOut):
                return {"type": "window", "index": item.index, "first_frame": item.first_frame,
                        "frames": item.frames, "diagnostics": item.diagnostics}
            return {"type": "summary", **item.to_dict()}

        async def body_iter() -> AsyncIterator[bytes]:
            metrics.FIRST_WINDOW.observe(time.perf_counter() - t_start)
            try:
                yield encode(message(first))
                async for item in windows:
                    yield encode(message(item))
            except Exception as e:  # noqa: BLE001 - mid-stream: report in-band, then stop
                yield encode({"type": "error", **as_service_error(e).body()})
            finally:
                cancel.set()

        return StreamingResponse(body_iter(), media_type="text/event-stream" if sse
                                 else "application/x-ndjson")

    return app


async def _mesh_upload(request: Request, settings: Settings) -> MeshFile:
    try:
        form = await request.form(max_files=1, max_fields=4)
    except StarletteHTTPException as e:  # the multipart parser's refusals
        raise BadRequest("file", f"malformed multipart body ({e.detail})") from None
    upload = form.get("file")
    if not isinstance(upload, StarletteUpload):
        raise InvalidArgument("file", "a mesh file is required (multipart field 'file')")
    data = await upload.read(settings.max_mesh_bytes + 1)  # the engine checks the limit
    filename = upload.filename or ""
    name = str(form.get("name") or filename)[:200]
    suffix = filename.rsplit(".", 1)[-1] if "." in filename else ""
    return MeshFile(data, suffix, name.rsplit(".", 1)[0], settings.max_mesh_vertices)


def _first_invalid(errors, field: str | None = None) -> InvalidArgument:
    """pydantic's first validation error as an InvalidArgument on its exact path (``body``
    and ``path`` prefixes dropped), or on ``field`` when it has no path."""
    first = errors[0] if errors else {}
    loc = ".".join(str(p) for p in first.get("loc", ()) if p not in ("body", "path"))
    return InvalidArgument(loc or field, str(first.get("msg", "invalid")))


def _threaded(it: Iterator, cancel: threading.Event) -> AsyncIterator:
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


async def _until_disconnected(items: AsyncIterator, request: Request,
                              cancel: threading.Event) -> AsyncIterator:
    """``items``, stopped (``cancel`` set, then Cancelled raised) as soon as the client
    disconnects, so its work stops at the next diffusion step."""
    gone = asyncio.Event()

    async def watch() -> None:
        # The body has been read: the next message the server can receive is the disconnect.
        while (await request.receive())["type"] != "http.disconnect":
            pass
        log.info("client disconnected; cancelling its request")
        gone.set()
        cancel.set()

    watcher = asyncio.create_task(watch())
    try:
        async for item in items:
            yield item
    finally:
        watcher.cancel()
    if gone.is_set():
        raise Cancelled("the client disconnected")
