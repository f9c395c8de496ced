"""The object registry: where registered objects live and how their geometry is cached.

Stores (the source mesh or points, and the summary; no expiry):
* ``RedisStore``: several replicas share it, a restart loses nothing.
* ``DirectoryStore``: a local directory, for a machine with no Redis.

Derived geometry (surface points, SDF grid) is cached in a bounded in-process LRU and, with
Redis, under versioned keys with a TTL. A cold miss computes once even under concurrent
requests (one lock per object). With Redis slow or down, objects the process already holds
keep working; registration raises ``StoreUnavailable``; redis-py reconnects by itself.

An object is stored only once its geometry has been derived, so a failed derivation leaves
nothing behind. Objects this process holds are checked against the store every few seconds
(``keep``): one lost from the store (Redis restarted without persistence, flushed, evicted)
is saved again, so that other replicas and restarts keep finding it.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import redis

from model import binary
from model.objects import DERIVATION_VERSION, OBJECT_ID_PATTERN, ObjectAsset, SDFGrid, SurfacePoints
from service import metrics
from service.derivation import Derived, InProcess, Source, Workers
from service.errors import StoreUnavailable, UnknownObject

log = logging.getLogger(__name__)
PREFIX = "interdiff"
OBJECT_ID = re.compile(OBJECT_ID_PATTERN)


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

    def missing(self, object_ids: list[str]) -> list[str]: ...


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
            log.warning("Redis at %s unavailable: %s", self.url, e)
            raise StoreUnavailable("object store unavailable, cannot persist or load objects; "
                                   "retry later") from e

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

    def missing(self, object_ids: list[str]) -> list[str]:
        pipe = self.client.pipeline(transaction=False)
        for object_id in object_ids:
            pipe.exists(f"{PREFIX}:object:{object_id}")
        found = self._call(pipe.execute)
        return [i for i, n in zip(object_ids, found, strict=True) if not n]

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
            # A name of this process's and thread's own: workers and replicas sharing the
            # directory may save the same object at once.
            tmp = self.root / f"{asset.object_id}{suffix}.{os.getpid()}-{threading.get_ident()}.tmp"
            tmp.write_bytes(data)
            tmp.replace(self.root / f"{asset.object_id}{suffix}")

    def get(self, object_id: str) -> tuple[ObjectAsset, dict] | None:
        a, s = self.root / f"{object_id}.idfb", self.root / f"{object_id}.json"
        if not (a.exists() and s.exists()):
            return None
        return ObjectAsset.from_bytes(a.read_bytes()), json.loads(s.read_text())

    def get_blob(self, key: str) -> bytes | None:
        return None  # derived geometry is recomputed per process without Redis

    def put_blob(self, key: str, data: bytes, ttl_s: int) -> None:
        pass

    def missing(self, object_ids: list[str]) -> list[str]:
        return [i for i in object_ids if not (self.root / f"{i}.idfb").exists()]


class Registry:
    def __init__(self, store: Store, *, points: int, sdf_resolution: int, ttl_s: int,
                 local_capacity: int, deriver: Workers | InProcess | None = None) -> None:
        self.store, self.n_points, self.resolution = store, points, sdf_resolution
        self.ttl_s, self.capacity = ttl_s, local_capacity
        self.deriver = deriver or InProcess()
        self._local: OrderedDict[str, ObjectGeometry] = OrderedDict()
        self._lock = threading.Lock()
        self._flights: dict[str, tuple[threading.Lock, int]] = {}  # id -> (lock, waiters)
        self._stop = threading.Event()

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

    def register(self, source: Source) -> dict:
        """Derive the geometry (raises ObjectError), then persist the asset (raises
        StoreUnavailable) and cache what was derived."""
        derived = self.deriver.run(source, self.n_points, self.resolution)
        asset = derived.asset
        summary = self.summary_of(asset)
        self.store.put(asset, summary)
        self._hold(derived, summary)
        self._cache_derived(derived)
        log.info("registered %s (%s, %d vertices) in the %s store", asset.object_id,
                 asset.kind, len(asset.vertices), self.store.name)
        return summary

    def summary(self, object_id: str) -> dict:
        with self._lock:
            if object_id in self._local:
                return self._local[object_id].summary
        return self._stored(object_id)[1]

    def stored_asset(self, object_id: str) -> ObjectAsset:
        with self._lock:
            if object_id in self._local:
                return self._local[object_id].asset
        return self._stored(object_id)[0]

    def _stored(self, object_id: str) -> tuple[ObjectAsset, dict]:
        found = self.store.get(object_id) if OBJECT_ID.fullmatch(object_id) else None
        if found is None:
            raise UnknownObject(object_id)
        return found

    def geometry(self, object_id: str) -> ObjectGeometry:
        """Points and SDF of a registered object: local cache, then Redis, then derived."""
        with self._lock:
            if object_id in self._local:
                self._local.move_to_end(object_id)
                metrics.CACHE.labels("local", "hit").inc()
                return self._local[object_id]
            lock, waiters = self._flights.get(object_id, (threading.Lock(), 0))
            self._flights[object_id] = (lock, waiters + 1)
        metrics.CACHE.labels("local", "miss").inc()
        try:
            with lock:  # one derivation per object, however many requests wait for it
                with self._lock:
                    if object_id in self._local:
                        return self._local[object_id]
                return self._load(*self._stored(object_id))
        finally:
            with self._lock:  # the last waiter removes the flight: no lock per id ever asked
                lock, waiters = self._flights[object_id]
                if waiters == 1:
                    del self._flights[object_id]
                else:
                    self._flights[object_id] = (lock, waiters - 1)

    def _load(self, asset: ObjectAsset, summary: dict) -> ObjectGeometry:
        pts = self._get_blob(self._derived_key(asset.object_id, "points"),
                             SurfacePoints.from_bytes)
        grid = self._get_blob(self._derived_key(asset.object_id, "sdf"), SDFGrid.from_bytes)
        if pts is None or grid is None:
            derived = self.deriver.run(asset, self.n_points, self.resolution)
            self._cache_derived(derived)
        else:
            derived = Derived(asset, pts, grid)
        return self._hold(derived, summary)

    def _hold(self, d: Derived, summary: dict) -> ObjectGeometry:
        """Put an object's geometry in the in-process LRU."""
        geo = ObjectGeometry(d.asset, d.points, d.sdf, summary)
        with self._lock:
            self._local[d.asset.object_id] = geo
            self._local.move_to_end(d.asset.object_id)
            while len(self._local) > self.capacity:
                self._local.popitem(last=False)
        return geo

    def _get_blob(self, key: str, parse):
        try:
            raw = self.store.get_blob(key)
        except StoreUnavailable:
            raw = None
        if raw is not None:
            try:
                value = parse(raw)
                metrics.CACHE.labels("redis", "hit").inc()
                return value
            except binary.FormatError as e:
                log.warning("discarding bad cache entry %s: %s", key, e)
        metrics.CACHE.labels("redis", "miss").inc()
        return None

    def _cache_derived(self, d: Derived) -> None:
        """Cache the derived points and SDF in the store (best effort)."""
        for what, value in (("points", d.points), ("sdf", d.sdf)):
            self._put_blob(self._derived_key(d.asset.object_id, what), value.to_bytes())

    def _put_blob(self, key: str, data: bytes) -> None:
        try:
            self.store.put_blob(key, data, self.ttl_s)
        except StoreUnavailable as e:
            log.warning("could not cache %s: %s", key, e)

    # Keeping the store whole.

    def resave_missing(self) -> list[str]:
        """Save again every object this process holds that the store has lost."""
        with self._lock:
            held = dict(self._local)
        if not held:
            return []
        lost = self.store.missing(list(held))
        for object_id in lost:
            geo = held[object_id]
            self.store.put(geo.asset, geo.summary)
            self._cache_derived(Derived(geo.asset, geo.points, geo.sdf))
            metrics.RESAVED.inc()
            log.warning("object %s was missing from the %s store; saved it again", object_id,
                        self.store.name)
        return lost

    def keep(self, interval_s: float) -> threading.Thread:
        """Run ``resave_missing`` every ``interval_s`` in a daemon thread until ``close``."""

        def loop() -> None:
            while not self._stop.wait(interval_s):
                try:
                    self.resave_missing()
                except StoreUnavailable:
                    pass  # counted in REDIS_ERRORS; tried again next time
                except Exception:
                    log.exception("checking the object store failed")

        thread = threading.Thread(target=loop, name="registry-keeper", daemon=True)
        thread.start()
        return thread

    def close(self) -> None:
        self._stop.set()
        self.deriver.close()
