"""Turning an upload into a registered object's geometry, in a worker process with limits.

Parsing a mesh and deriving its surface points and SDF grid is the one piece of work whose
cost the caller controls with a small file. ``Workers`` runs each derivation in a fresh child
of a fork server (forked from a process that has already imported the geometry code, so a
job starts in milliseconds) under a wall-clock limit and an address-space limit, at a lower
CPU priority than predictions. A job over its limits is killed and the caller gets a 422
that says which limit; a job can never block the server's own threads or its shutdown.
``InProcess`` runs the same function inline, for tools and unit tests.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import resource
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np

from model.objects import ObjectAsset, ObjectError, SDFGrid, SurfacePoints, sdf_grid, surface_points
from service.errors import Internal, QueueFull

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MeshFile:
    data: bytes
    file_type: str
    name: str
    max_vertices: int
    field: str = "file"


@dataclass(frozen=True)
class PointCloud:
    points: np.ndarray
    name: str
    field: str = "points"


Source = MeshFile | PointCloud | ObjectAsset


@dataclass(frozen=True)
class Derived:
    asset: ObjectAsset
    points: SurfacePoints
    sdf: SDFGrid


def derive(source: Source, n_points: int, resolution: int) -> Derived:
    """The asset, its surface points and SDF; an ObjectError names the source's own field
    (``file`` over HTTP, ``mesh.data`` or ``points.xyz`` over gRPC)."""
    try:
        if isinstance(source, MeshFile):
            asset = ObjectAsset.from_mesh_bytes(source.data, source.file_type, source.name,
                                                source.max_vertices)
        elif isinstance(source, PointCloud):
            asset = ObjectAsset.from_points(source.points, source.name)
        else:
            asset = source
    except ObjectError as e:
        raise ObjectError(field_of(source), e.message) from None
    try:
        return Derived(asset, surface_points(asset, n_points), sdf_grid(asset, resolution))
    except MemoryError:
        raise  # the worker's memory limit: reported as such
    except Exception as e:
        if isinstance(source, ObjectAsset):
            raise  # a stored asset that no longer derives is our fault, not the caller's
        log.warning("deriving an upload failed: %s: %s", type(e).__name__, e, exc_info=True)
        raise ObjectError(field_of(source), "its geometry could not be derived (the surface "
                          "is inconsistent)") from None


def field_of(source: Source) -> str:
    return "object_id" if isinstance(source, ObjectAsset) else source.field


class InProcess:
    def run(self, source: Source, n_points: int, resolution: int) -> Derived:
        return derive(source, n_points, resolution)

    def close(self) -> None:
        pass


def _child(conn: Connection, source: Source, n_points: int, resolution: int,
           memory_bytes: int) -> None:
    """The worker: limits itself, derives, sends bytes back (never an exception object)."""
    try:
        os.nice(10)
        with open("/proc/self/statm") as f:
            in_use = int(f.read().split()[0]) * resource.getpagesize()
        resource.setrlimit(resource.RLIMIT_AS, (in_use + memory_bytes, resource.RLIM_INFINITY))
        d = derive(source, n_points, resolution)
        conn.send(("ok", d.asset.to_bytes(), d.points.to_bytes(), d.sdf.to_bytes()))
    except ObjectError as e:
        conn.send(("invalid", e.field, e.message))
    except MemoryError:
        conn.send(("memory", "", ""))
    except BaseException as e:  # noqa: BLE001 - reported to the parent as text
        conn.send(("error", type(e).__name__, str(e)[:500]))
    finally:
        conn.close()


class Workers:
    """At most ``concurrency`` derivations at once, each in its own limited child process."""

    def __init__(self, timeout_s: float, memory_bytes: int, concurrency: int = 1,
                 wait_s: float = 10.0) -> None:
        self.timeout_s, self.memory_bytes, self.wait_s = timeout_s, memory_bytes, wait_s
        self._ctx = mp.get_context("forkserver")
        self._ctx.set_forkserver_preload(["service.derivation"])
        self._slots = threading.BoundedSemaphore(concurrency)
        self._running: set[mp.process.BaseProcess] = set()
        self._lock = threading.Lock()
        self._closed = False

    def run(self, source: Source, n_points: int, resolution: int) -> Derived:
        if not self._slots.acquire(timeout=self.wait_s):
            raise QueueFull("object registration is busy (derivations in progress); "
                            "retry later")
        try:
            return self._run(source, n_points, resolution)
        finally:
            self._slots.release()

    def _run(self, source: Source, n_points: int, resolution: int) -> Derived:
        field = field_of(source)
        parent, child = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=_child, name="derive", daemon=True,
                                 args=(child, source, n_points, resolution, self.memory_bytes))
        with self._lock:
            if self._closed:
                raise Internal("the service is shutting down")
            proc.start()
            self._running.add(proc)
        child.close()
        t0 = time.monotonic()
        try:
            if not parent.poll(self.timeout_s):
                raise ObjectError(field, f"deriving its geometry took over {self.timeout_s:g} s "
                                  "(the limit): too complex")
            try:
                msg = parent.recv()
            except EOFError:
                raise ObjectError(field, "the derivation worker died (over its memory "
                                  f"limit of {self.memory_bytes // 2**20} MiB?)") from None
        finally:
            if proc.is_alive():
                proc.kill()
            proc.join(5)
            parent.close()
            with self._lock:
                self._running.discard(proc)
        kind, *rest = msg
        if kind == "ok":
            log.debug("derived %s in %.2f s", field, time.monotonic() - t0)
            return Derived(ObjectAsset.from_bytes(rest[0]), SurfacePoints.from_bytes(rest[1]),
                           SDFGrid.from_bytes(rest[2]))
        if kind == "invalid":
            raise ObjectError(rest[0], rest[1])
        if kind == "memory":
            raise ObjectError(field, f"deriving its geometry needs more than "
                              f"{self.memory_bytes // 2**20} MiB (the limit): too complex")
        log.error("derivation failed in the worker: %s: %s", rest[0], rest[1])
        raise Internal("internal error while deriving the object's geometry")

    def close(self) -> None:
        """Kill running derivations (shutdown)."""
        with self._lock:
            self._closed = True
            for proc in self._running:
                proc.kill()
