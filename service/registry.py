"""The object registry: where registered objects live and how their geometry is cached.

Stores (the source mesh or points, and the summary; no expiry):
* ``RedisStore``: several replicas share it, a restart loses nothing.
* ``DirectoryStore``: a local directory, for a machine with no Redis.

Derived geometry (surface points, SDF grid) is cached in a bounded in-process LRU and, with
Redis, under versioned keys with a TTL. A cold miss computes once even under concurrent
requests (one lock per object). With Redis slow or down, objects the process already holds
keep working; registration raises ``StoreUnavailable``; redis-py reconnects by itself.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import redis

from model import binary
from model.objects import (
    DERIVATION_VERSION,
    ObjectAsset,
    SDFGrid,
    SurfacePoints,
    sdf_grid,
    surface_points,
)
from service import metrics

log = logging.getLogger(__name__)
PREFIX = "interdiff"


class StoreUnavailable(RuntimeError):
    """The object store cannot be reached (Redis down or timing out)."""


class UnknownObject(KeyError):
    pass


@dataclass(frozen=True)
class ObjectGeometry:
    asset: ObjectAsset
    points: SurfacePoints
    sdf: SDFGrid
    summary: dict


class Store(Protocol):
    name: str

    def put(self, asset: ObjectAsset, summary: dict) -> None: ...

    def get(self, object_id: str) -> tuple[ObjectAsset, dict] | None: ...

    def get_blob(self, key: str) -> bytes | None: ...

    def put_blob(self, key: str, data: bytes, ttl_s: int) -> None: ...


class RedisStore:
    name = "redis"

    def __init__(self, url: str, timeout_s: float) -> None:
        self.client = redis.Redis.from_url(url, socket_timeout=timeout_s,
                                           socket_connect_timeout=timeout_s,
                                           retry_on_timeout=False, health_check_interval=10)
        self.url = url

    def _call(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (redis.RedisError, OSError) as e:
            metrics.REDIS_ERRORS.inc()
            raise StoreUnavailable(f"Redis at {self.url} unavailable: {e}") from e

    def put(self, asset: ObjectAsset, summary: dict) -> None:
        key = f"{PREFIX}:object:{asset.object_id}"
        self._call(self.client.hset, key, mapping={"asset": asset.to_bytes(),
                                                   "summary": json.dumps(summary)})

    def get(self, object_id: str) -> tuple[ObjectAsset, dict] | None:
        raw = self._call(self.client.hmget, f"{PREFIX}:object:{object_id}", ["asset", "summary"])
        if raw[0] is None:
            return None
        return ObjectAsset.from_bytes(raw[0]), json.loads(raw[1])

    def get_blob(self, key: str) -> bytes | None:
        return self._call(self.client.get, f"{PREFIX}:{key}")

    def put_blob(self, key: str, data: bytes, ttl_s: int) -> None:
        self._call(self.client.set, f"{PREFIX}:{key}", data, ttl_s)

    def ping(self) -> bool:
        try:
            return bool(self.client.ping())
        except (redis.RedisError, OSError):
            return False


class DirectoryStore:
    """Objects as files: ``<id>.idfb`` (the asset) and ``<id>.json`` (its summary)."""

    name = "directory"

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    def put(self, asset: ObjectAsset, summary: dict) -> None:
        # Write-then-rename so a crash never leaves a half-written object.
        for suffix, data in ((".idfb", asset.to_bytes()), (".json", json.dumps(summary).encode())):
            tmp = self.root / f"{asset.object_id}{suffix}.tmp"
            tmp.write_bytes(data)
            tmp.replace(self.root / f"{asset.object_id}{suffix}")

    def get(self, object_id: str) -> tuple[ObjectAsset, dict] | None:
        if not object_id.replace("_", "").isalnum():
            return None
        a, s = self.root / f"{object_id}.idfb", self.root / f"{object_id}.json"
        if not (a.exists() and s.exists()):
            return None
        return ObjectAsset.from_bytes(a.read_bytes()), json.loads(s.read_text())

    def get_blob(self, key: str) -> bytes | None:
        return None  # derived geometry is recomputed per process without Redis

    def put_blob(self, key: str, data: bytes, ttl_s: int) -> None:
        pass


class Registry:
    def __init__(self, store: Store, *, points: int, sdf_resolution: int, ttl_s: int,
                 local_capacity: int) -> None:
        self.store, self.n_points, self.resolution = store, points, sdf_resolution
        self.ttl_s, self.capacity = ttl_s, local_capacity
        self._local: OrderedDict[str, ObjectGeometry] = OrderedDict()
        self._lock = threading.Lock()
        self._flights: dict[str, threading.Lock] = {}

    def _derived_key(self, object_id: str, what: str) -> str:
        size = self.n_points if what == "points" else self.resolution
        return f"derived:v{DERIVATION_VERSION}:{object_id}:{what}:{size}"

    def summary_of(self, asset: ObjectAsset) -> dict:
        b = asset.bounds()
        return {"object_id": asset.object_id, "name": asset.name, "kind": asset.kind,
                "vertices": int(len(asset.vertices)),
                "faces": 0 if asset.faces is None else int(len(asset.faces)),
                "surface_points": self.n_points, "bounds_min": b[0].tolist(),
                "bounds_max": b[1].tolist(), "sdf_resolution": self.resolution,
                "derivation_version": DERIVATION_VERSION}

    def register(self, asset: ObjectAsset) -> dict:
        """Persist the asset (raises StoreUnavailable), derive and cache its geometry."""
        summary = self.summary_of(asset)
        self.store.put(asset, summary)
        self._derive(asset, summary)
        log.info("registered %s (%s, %d vertices) in the %s store", asset.object_id,
                 asset.kind, len(asset.vertices), self.store.name)
        return summary

    def summary(self, object_id: str) -> dict:
        with self._lock:
            if object_id in self._local:
                return self._local[object_id].summary
        found = self.store.get(object_id)
        if found is None:
            raise UnknownObject(object_id)
        return found[1]

    def geometry(self, object_id: str) -> ObjectGeometry:
        """Points and SDF of a registered object: local cache, then Redis, then computed."""
        with self._lock:
            if object_id in self._local:
                self._local.move_to_end(object_id)
                metrics.CACHE.labels("local", "hit").inc()
                return self._local[object_id]
            flight = self._flights.setdefault(object_id, threading.Lock())
        metrics.CACHE.labels("local", "miss").inc()
        with flight:  # one computation per object, however many requests wait for it
            with self._lock:
                if object_id in self._local:
                    return self._local[object_id]
            found = self.store.get(object_id)
            if found is None:
                raise UnknownObject(object_id)
            return self._derive(*found)

    def _derive(self, asset: ObjectAsset, summary: dict) -> ObjectGeometry:
        pts = self._cached(asset.object_id, "points", SurfacePoints.from_bytes,
                           lambda: surface_points(asset, self.n_points))
        grid = self._cached(asset.object_id, "sdf", SDFGrid.from_bytes,
                            lambda: sdf_grid(asset, self.resolution))
        geo = ObjectGeometry(asset, pts, grid, summary)
        with self._lock:
            self._local[asset.object_id] = geo
            self._local.move_to_end(asset.object_id)
            while len(self._local) > self.capacity:
                self._local.popitem(last=False)
        return geo

    def _cached(self, object_id: str, what: str, parse, compute):
        key = self._derived_key(object_id, what)
        try:
            raw = self.store.get_blob(key)
        except StoreUnavailable:
            raw = None
        if raw is not None:
            try:
                metrics.CACHE.labels("redis", "hit").inc()
                return parse(raw)
            except binary.FormatError as e:
                log.warning("discarding bad cache entry %s: %s", key, e)
        metrics.CACHE.labels("redis", "miss").inc()
        value = compute()
        try:
            self.store.put_blob(key, value.to_bytes(), self.ttl_s)
        except StoreUnavailable as e:
            log.warning("could not cache %s: %s", key, e)
        return value
