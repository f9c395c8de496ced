"""``Client``: register objects and forecast over HTTP or gRPC, with numpy in and out.

    from interdiff_client import Client, read_npz
    with Client("http://localhost:8000") as c:
        obj = c.register_object("box.obj")["object_id"]
        forecast = c.predict(read_npz("past.npz"), obj, horizon=100, samples=5)
        for window in c.stream(read_npz("past.npz"), obj):   # windows as they arrive
            print(window.index, window.joints.shape)

The same calls over ``transport="grpc"`` (url ``host:50051``). Refusals raise the typed
errors of ``interdiff_client.errors``; a full queue (429 / RESOURCE_EXHAUSTED) and an
unavailable service (503 / UNAVAILABLE, or no connection) are retried with exponential
backoff. Given several urls (replicas of one service on one Redis), each retry goes to the
next. A stream cut midway (its replica died) is resumed: the client fixes the seed of every
forecast (a random one when the caller gives none), so the next replica recomputes the same
windows, and those already given are skipped. ``deadline`` bounds each call, retries
included.
"""

from __future__ import annotations

import asyncio
import logging
import random
import secrets
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from interdiff_client import errors
from interdiff_client.forecast import Forecast, Past, Window
from interdiff_client.transports import ObjectSource, Transport, mesh_source, open_transport

log = logging.getLogger(__name__)
T = TypeVar("T")
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".stl")


class Stream:
    """The windows of one forecast as they arrive; ``summary`` once the last has come, and
    ``forecast()`` gathers the rest into a ``Forecast``."""

    def __init__(self, messages: Iterator[dict[str, Any]], past: Past, object_id: str) -> None:
        self._messages, self._past, self._object_id = messages, past, object_id
        self.windows: list[Window] = []
        self.summary: dict[str, Any] | None = None

    def __iter__(self) -> Iterator[Window]:
        for msg in self._messages:
            if msg["type"] == "window":
                w = Window.from_json(msg)
                self.windows.append(w)
                yield w
            else:
                self.summary = {k: v for k, v in msg.items() if k != "type"}

    def forecast(self) -> Forecast:
        for _ in self:
            pass
        if self.summary is None:
            raise errors.Internal("the stream ended without its summary")
        return Forecast.from_windows(self.windows, self.summary, self._past, self._object_id)


class Client:
    """A connection to one InterDiff service.

    Args:
        url: ``http://host:8000`` for HTTP, ``host:50051`` for gRPC; or a list of replicas
            of one service, tried in turn.
        api_key: sent as ``Authorization: Bearer <key>`` when the service has keys.
        transport: ``"http"`` or ``"grpc"``.
        deadline: seconds each call may take, retries included (default 300).
        retries: how many times a retryable refusal is tried again (default 4).
        backoff: the first wait between tries, doubled each time, with jitter (seconds).
    """

    def __init__(self, url: str | list[str] = "http://localhost:8000",
                 api_key: str | None = None, transport: str = "http", deadline: float = 300.0,
                 retries: int = 4, backoff: float = 0.5) -> None:
        self.urls = [url] if isinstance(url, str) else list(url)
        if not self.urls:
            raise ValueError("url: give at least one address")
        self.url, self.transport_name = self.urls[0], transport
        self.deadline, self.retries, self.backoff = deadline, retries, backoff
        self._transports = [open_transport(u, transport, api_key) for u in self.urls]
        self._current = 0

    @property
    def transport(self) -> Transport:
        """The replica calls go to now (the next one after a retryable failure)."""
        return self._transports[self._current]

    def _fail_over(self) -> None:
        self._current = (self._current + 1) % len(self._transports)
        self.url = self.urls[self._current]

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for t in self._transports:
            t.close()

    # -- calls --------------------------------------------------------------------------------

    def health(self, deadline: float = 5.0) -> dict[str, bool]:
        """``{"ready": ..., "draining": ...}``; raises ``Unavailable`` when unreachable."""
        return self.transport.health(deadline)

    def wait_ready(self, timeout: float = 120.0, poll: float = 0.5) -> None:
        """Block until the service says it is ready (``Unavailable`` after ``timeout``)."""
        end = time.monotonic() + timeout
        while True:
            try:
                if self.health(min(5.0, timeout))["ready"]:
                    return
            except errors.Unavailable:
                pass
            if time.monotonic() > end:
                raise errors.Unavailable(f"{self.url} was not ready within {timeout:.0f} s")
            time.sleep(poll)

    def register_object(self, source: str | Path | np.ndarray, name: str | None = None,
                        deadline: float | None = None) -> dict[str, Any]:
        """Register a mesh file (OBJ, PLY, GLB, STL), a points file (``.npy``, P x 3) or a
        (P, 3) array of surface points in the object's own frame (metres).

        Returns:
            The service's object summary; ``["object_id"]`` is what ``predict`` takes. The id
            is derived from the content: registering the same object again gives the same id.
        """
        src = object_source(source, name)
        return self._retrying(lambda t: self.transport.register(src, t), deadline)

    def get_object(self, object_id: str, deadline: float | None = None) -> dict[str, Any]:
        return self._retrying(lambda t: self.transport.get_object(object_id, t), deadline)

    def predict(self, past: Past, object_id: str, horizon: int | None = None,
                samples: int | None = None, *, deadline: float | None = None,
                **options: Any) -> Forecast:
        """Forecast ``horizon`` frames after ``past`` (the service's defaults where None).

        Args:
            past: at least 10 frames (``interdiff_client.readers`` read them from files).
            object_id: a registered object's id.
            options: ``steps``, ``correction`` ("none", "corrector", "guidance", "both" or a
                bool), ``seed``, ``sampler`` ("ddpm", "ddim"), ``temperature``, ``hold``
                (metres: the object held still until a forecast wrist comes this near; 0:
                off), ``pace`` (each window after the first played at this fraction of its
                forecast speed; 1: off), ``blend`` (bool: the first 100 frames drawn toward
                the server's direct long-horizon forecast).
        Returns:
            The ``Forecast``: (S, F, ...) arrays, each window's diagnostics, the summary
            (its ``consensus_sample`` is ``Forecast.consensus``).
        """
        req = request_body(past, object_id, horizon, samples, options)
        body = self._retrying(lambda t: self.transport.predict(req, t), deadline)
        return Forecast.from_json(body, past)

    def stream(self, past: Past, object_id: str, horizon: int | None = None,
               samples: int | None = None, *, deadline: float | None = None,
               **options: Any) -> Stream:
        """The same forecast, one ``Window`` at a time as the service computes it."""
        options.setdefault("seed", secrets.randbits(63))  # what makes a resumed stream agree
        req = request_body(past, object_id, horizon, samples, options)
        return Stream(self._retrying_stream(req, deadline), past, object_id)

    # -- retries ------------------------------------------------------------------------------

    def _waits(self, deadline: float | None) -> Iterator[float]:
        """Seconds left for each try; sleeps between tries (exponential, with jitter)."""
        end = time.monotonic() + (deadline or self.deadline)
        for attempt in range(self.retries + 1):
            left = end - time.monotonic()
            if left <= 0:
                return
            yield left
            pause = self.backoff * 2 ** attempt * random.uniform(0.5, 1.0)
            time.sleep(max(0.0, min(pause, end - time.monotonic())))

    def _retrying(self, call: Callable[[float], T], deadline: float | None) -> T:
        last: errors.InterDiffError | None = None
        for left in self._waits(deadline):
            try:
                return call(left)
            except errors.InterDiffError as e:
                if not e.retryable:
                    raise
                log.info("%s (%s); retrying", e.code, e.message)
                last = e
                self._fail_over()
        raise last or errors.DeadlineExceeded("the deadline passed before the first try")

    def _retrying_stream(self, req: dict, deadline: float | None) -> Iterator[dict]:
        """The stream's messages; after a retryable failure, the same (seeded) request again,
        on the next replica, skipping the windows already given."""
        last: errors.InterDiffError | None = None
        given = 0
        for left in self._waits(deadline):
            try:
                for msg in self.transport.stream(req, left):
                    if msg["type"] == "window" and msg["index"] < given:
                        continue
                    if msg["type"] == "window":
                        given = msg["index"] + 1
                    yield msg
                return
            except errors.InterDiffError as e:
                if not e.retryable:
                    raise
                log.info("%s (%s); %s the stream on the next replica", e.code, e.message,
                         "resuming" if given else "retrying")
                last = e
                self._fail_over()
        raise last or errors.DeadlineExceeded("the deadline passed before the first try")


class AsyncClient:
    """``Client``'s calls as coroutines (and ``stream`` as an async iterator), for asyncio
    programs; each call runs the synchronous client in a worker thread."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.sync = Client(*args, **kwargs)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        await asyncio.to_thread(self.sync.close)

    async def health(self, deadline: float = 5.0) -> dict[str, bool]:
        return await asyncio.to_thread(self.sync.health, deadline)

    async def register_object(self, source, name: str | None = None,
                              deadline: float | None = None) -> dict[str, Any]:
        return await asyncio.to_thread(self.sync.register_object, source, name, deadline)

    async def get_object(self, object_id: str, deadline: float | None = None) -> dict:
        return await asyncio.to_thread(self.sync.get_object, object_id, deadline)

    async def predict(self, past: Past, object_id: str, horizon: int | None = None,
                      samples: int | None = None, **kw: Any) -> Forecast:
        return await asyncio.to_thread(self.sync.predict, past, object_id, horizon, samples,
                                       **kw)

    async def stream(self, past: Past, object_id: str, horizon: int | None = None,
                     samples: int | None = None, **kw: Any) -> AsyncIterator[Window]:
        """Windows as they arrive; leaving the loop early cancels the forecast."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue()
        stop = threading.Event()
        done = object()

        def pump() -> None:
            try:
                for w in self.sync.stream(past, object_id, horizon, samples, **kw):
                    loop.call_soon_threadsafe(queue.put_nowait, w)
                    if stop.is_set():
                        break
            except BaseException as e:  # noqa: BLE001 - handed to the consumer
                loop.call_soon_threadsafe(queue.put_nowait, e)
            finally:
                loop.call_soon_threadsafe(queue.put_nowait, done)

        thread = threading.Thread(target=pump, daemon=True, name="interdiff-stream")
        thread.start()
        try:
            while (item := await queue.get()) is not done:
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()


def object_source(source: str | Path | np.ndarray, name: str | None = None) -> ObjectSource:
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
        if path.suffix.lower() in MESH_SUFFIXES:
            return mesh_source(path, name)
        if path.suffix.lower() == ".npy":
            return points_source(np.load(path, allow_pickle=False),
                                 name if name is not None else path.stem)
        raise errors.InvalidArgument(f"{path.name}: expected a mesh (.obj, .ply, .glb, .stl) "
                                     "or points (.npy, P x 3)", "source")
    return points_source(source, name or "")


def points_source(points, name: str) -> ObjectSource:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise errors.InvalidArgument(f"points: expected P x 3, got {p.shape}", "points")
    return ObjectSource(points=p.tolist(), name=name)


def request_body(past: Past, object_id: str, horizon: int | None, samples: int | None,
                 options: dict[str, Any]) -> dict[str, Any]:
    allowed = {"steps", "correction", "seed", "sampler", "temperature", "hold", "pace",
               "blend"}
    unknown = set(options) - allowed
    if unknown:
        raise TypeError(f"unknown option(s) {sorted(unknown)}; expected {sorted(allowed)}")
    if not isinstance(past, Past):
        raise TypeError("past: expected an interdiff_client.Past (see interdiff_client."
                        "readers)")
    body = {"object_id": object_id, "past": past.to_json(), "horizon": horizon,
            "samples": samples, **options}
    return {k: v for k, v in body.items() if v is not None}
