"""Reliability suite: attack a real service process and print one table of what held.

    python -m bench.reliability [--short] [--tiny] [--soak-s 600] [--cases 10000]
                                [--out docs/reliability.md]

Everything runs against ``python -m service`` processes started here on free ports of
127.0.0.1, with a redis-server of their own; every part is bounded in time and requests.

* schemathesis over the whole OpenAPI document (all checks but one, see below);
* a fuzz corpus made here: OBJ, PLY (ascii and binary), STL (ascii and binary), GLB and
  JSON point clouds, valid and broken (truncated, flipped bytes, lying headers, hostile
  node graphs, non-finite and huge coordinates, degenerate geometry, wrong types);
* Redis stopped and restarted (without persistence) under streaming clients;
* SIGTERM under streaming clients;
* a client disconnect on each prediction route (HTTP one-shot and stream, gRPC unary and
  stream): how soon the work stops;
* a soak: clients on every prediction route for ``--soak-s`` seconds.

schemathesis's ``positive_data_acceptance`` check is left out: it expects every
schema-valid request to succeed, while the service refuses (422, field named) what JSON
Schema cannot say: past arrays of unequal lengths, zero quaternions, objects with no
extent, ids that are well formed but unknown answer 404 (which that check accepts).

``--short`` is the CI version (a few hundred cases, one outage, short soak); ``--tiny``
serves the tiny untrained test model instead of the shipped checkpoints (the service
machinery is the same; predictions are faster).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import httpx
import numpy as np
import redis
import trimesh

from bench.output import emit, stamp
from model.data import procedural
from service.grpc_gen.interdiff.v1 import interdiff_pb2 as pb
from service.grpc_gen.interdiff.v1 import interdiff_pb2_grpc as pb_grpc
from tests.servers import SHIPPED_ENV, RedisServer, Service

KEY = "reliability-key"
AUTH = {"authorization": f"Bearer {KEY}"}
METADATA = [("authorization", f"Bearer {KEY}")]
# The suite's request shape: small enough that hundreds of them fit in minutes on 2 cores.
LIMITS = {"INTERDIFF_MAX_STEPS": "1000", "INTERDIFF_MAX_HORIZON": "100",
          "INTERDIFF_MAX_SAMPLES": "2", "INTERDIFF_MAX_PAST_FRAMES": "30",
          "INTERDIFF_DEFAULT_STEPS": "10", "INTERDIFF_STORE_CHECK_S": "1"}


@dataclass
class Row:
    test: str
    scale: str
    measured: str
    goal: str
    ok: bool
    notes: list[str] = field(default_factory=list)


def past(frames: int = 12, heading: float = 0.3) -> dict:
    seq = procedural.carry(frames=frames, heading=heading, start=(1.0, 2.0))
    return {"joints": seq.joints.tolist(), "object_rotation": seq.object_rotation.tolist(),
            "object_translation": seq.object_translation.tolist()}


def grpc_past(p: dict) -> list[pb.Frame]:
    return [pb.Frame(joints=np.ravel(j).tolist(), object_rotation=q, object_translation=t)
            for j, q, t in zip(p["joints"], p["object_rotation"], p["object_translation"],
                               strict=True)]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def metric(url: str, name: str) -> float:
    text = httpx.get(f"{url}/metrics", timeout=10).text
    return sum(float(ln.split()[-1]) for ln in text.splitlines()
               if ln.startswith(name) and not ln.startswith("#"))


def register_box(c: httpx.Client, scale: float = 1.0) -> str:
    mesh = trimesh.creation.box((0.3 * scale, 0.33 * scale, 0.3 * scale))
    r = c.post("/v1/objects", files={"file": ("box.obj", mesh.export(file_type="obj"))})
    r.raise_for_status()
    return r.json()["object_id"]


def start(tmp: Path, redis_url: str | None, tiny: bool, **env: str) -> Service:
    tmp.mkdir(parents=True, exist_ok=True)
    shipped = {} if tiny else SHIPPED_ENV
    extra = {"INTERDIFF_REDIS_URL": redis_url} if redis_url else {}
    return Service(tmp, INTERDIFF_API_KEYS=KEY, **LIMITS, **shipped, **extra,
                   **env).wait_ready(180)


# 1. schemathesis.

def schemathesis_row(s: Service, cases: int, tmp: Path) -> Row:
    exe = shutil.which("schemathesis") or str(Path(sys.executable).parent / "schemathesis")
    per_operation = max(1, cases // 8)
    report = tmp / "schemathesis"
    cmd = [exe, "run", f"{s.url}/openapi.json", "--checks", "all",
           "--exclude-checks", "positive_data_acceptance", "-n", str(per_operation),
           "-H", f"Authorization: Bearer {KEY}", "--report", "json",
           "--report-dir", str(report), "--no-color", "--request-timeout", "60",
           "--seed", "1", "--generation-database", "none", "-w", "2",
           "--max-time", str(max(30, cases // 25))]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    found = sorted(report.glob("json-*.json"))
    if not found:
        return Row("schemathesis, whole spec", f"{cases} cases asked", "did not run", "", False,
                   [out.stdout[-2000:], out.stderr[-2000:]])
    doc = json.loads(found[-1].read_text())
    generated = doc["test_cases"]["generated"]
    failures = {f["code"]: f["count"] for f in doc["failures"]}
    server_errors = failures.get("ST101", 0)
    violations = sum(n for code, n in failures.items() if code != "ST101")
    ok = server_errors == 0 and violations == 0 and not doc["errors"]
    notes = [] if ok else [out.stdout[-6000:]]
    return Row("schemathesis, whole spec (all checks but positive_data_acceptance)",
               f"{generated} cases", f"{server_errors} server errors, {violations} other "
               f"failures ({', '.join(failures) or 'none'})", "0 server errors, 0 schema "
               "violations", ok, notes)


# 2. The mesh and point-cloud fuzz corpus.

def _glb_json(doc: dict, binary: bytes = b"") -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    out = struct.pack("<II", len(js), 0x4E4F534A) + js
    if binary:
        binary += b"\0" * (-len(binary) % 4)
        out += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(out)) + out


def corpus(seed: int = 0) -> list[tuple[str, str, object]]:
    """(label, kind, payload): kind 'file' (payload (name, bytes)) or 'points' (JSON)."""
    rng = random.Random(seed)
    meshes = {"box": trimesh.creation.box((0.3, 0.2, 0.4)),
              "sphere": trimesh.creation.icosphere(subdivisions=2, radius=0.2),
              "cylinder": trimesh.creation.cylinder(radius=0.1, height=0.5)}
    formats = {"obj": lambda m: m.export(file_type="obj").encode()
               if isinstance(m.export(file_type="obj"), str) else m.export(file_type="obj"),
               "ply": lambda m: m.export(file_type="ply"),
               "ascii.ply": lambda m: m.export(file_type="ply", encoding="ascii"),
               "stl": lambda m: m.export(file_type="stl"),
               "ascii.stl": lambda m: m.export(file_type="stl_ascii").encode()
               if isinstance(m.export(file_type="stl_ascii"), str)
               else m.export(file_type="stl_ascii"),
               "glb": lambda m: m.export(file_type="glb")}
    items: list[tuple[str, str, object]] = []
    for mname, mesh in meshes.items():
        for fmt, export in formats.items():
            data = export(mesh)
            ext = fmt.split(".")[-1]
            base = f"{mname}.{fmt}"
            items.append((f"{base} valid", "file", (f"{mname}.{ext}", data)))
            for frac in (0.1, 0.5, 0.9):
                items.append((f"{base} truncated {frac}", "file",
                              (f"{mname}.{ext}", data[:int(len(data) * frac)])))
            for k in range(3):
                flipped = bytearray(data)
                for _ in range(max(1, len(data) // 200)):
                    flipped[rng.randrange(len(flipped))] = rng.randrange(256)
                items.append((f"{base} flipped {k}", "file", (f"{mname}.{ext}", bytes(flipped))))
            items.append((f"{base} as the wrong type", "file",
                          (f"{mname}.{'obj' if ext != 'obj' else 'glb'}", data)))
    # Lying headers and hostile graphs.
    items += [
        ("ply announcing 1e9 vertices", "file", ("a.ply", b"ply\nformat ascii 1.0\nelement "
                                                 b"vertex 1000000000\nproperty float x\n"
                                                 b"end_header\n")),
        ("ply without end_header", "file", ("a.ply", b"ply\nformat ascii 1.0\n" + b"x" * 9000)),
        ("binary stl with a lying count", "file",
         ("a.stl", b"\0" * 80 + struct.pack("<I", 10**8) + b"\0" * 500)),
        ("stl shorter than its header", "file", ("a.stl", b"\0" * 40)),
        ("glb node chain 2000 deep", "file", ("a.glb", _glb_json(
            {"asset": {"version": "2.0"}, "nodes": [{"children": [i + 1]} for i in range(1999)]
             + [{}]}))),
        ("glb node cycle", "file", ("a.glb", _glb_json(
            {"asset": {"version": "2.0"}, "nodes": [{"children": [1]}, {"children": [0]}],
             "scenes": [{"nodes": [0]}]}))),
        ("glb 5000 primitives", "file", ("a.glb", _glb_json(
            {"asset": {"version": "2.0"}, "nodes": [{"mesh": 0}],
             "meshes": [{"primitives": [{"attributes": {}}] * 5000}]}))),
        ("glb 1000 instances of a big mesh", "file", ("a.glb", _glb_json(
            {"asset": {"version": "2.0"}, "accessors": [{"count": 10000}],
             "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
             "nodes": [{"children": list(range(1, 1001))}] + [{"mesh": 0}] * 1000}))),
        ("glb json chunk not json", "file", ("a.glb", struct.pack("<4sII", b"glTF", 2, 40)
                                             + struct.pack("<II", 20, 0x4E4F534A)
                                             + b"{not json at all...}")),
        ("glb wrong magic", "file", ("a.glb", b"glTX" + b"\0" * 100)),
        ("obj three coincident vertices", "file", ("a.obj", b"v 0 0 0\nv 0 0 0\nv 0 0 0\n"
                                                   b"f 1 2 3\n")),
        ("obj nan coordinates", "file", ("a.obj", b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")),
        ("obj 1e39 coordinates", "file", ("a.obj", b"v 1e39 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")),
        ("obj face indices out of range", "file", ("a.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"
                                                   b"f 1 2 99\n")),
        ("obj one million face lines", "file", ("a.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"
                                                + b"f 1 2 3\n" * 1_000_000)),
        ("empty file", "file", ("a.obj", b"")),
        ("whitespace only", "file", ("a.ply", b" \n" * 100)),
        ("random bytes", "file", ("a.glb", bytes(rng.randrange(256) for _ in range(4096)))),
        ("no extension", "file", ("mesh", b"v 0 0 0\n")),
        ("unsupported type", "file", ("a.fbx", b"Kaydara FBX Binary")),
    ]
    for k in range(20):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20000)))
        items.append((f"random bytes {k}", "file", (f"r.{rng.choice(['obj', 'ply', 'stl', 'glb'])}",
                                                    data)))
    # Point clouds.
    good = procedural.box_points((0.3, 0.33, 0.3), count=300).tolist()
    items += [
        ("points valid", "points", {"points": good}),
        ("points ragged", "points", {"points": [[0, 0, 0], [1, 1], [0, 1, 0], [1, 0, 1]]}),
        ("points 1e39", "points", {"points": [[1e39, 0, 0]] + good[1:]}),
        ("points three", "points", {"points": good[:3]}),
        ("points coincident", "points", {"points": [[0.1, 0.1, 0.1]] * 1000}),
        ("points as strings", "points", {"points": [["a", "b", "c"]] * 4}),
        ("points nested too deep", "points", {"points": [[[0, 0, 0]]] * 4}),
        ("points not a list", "points", {"points": 7}),
        ("points extra field", "points", {"points": good, "colour": "red"}),
        ("points empty body", "points", {}),
        ("points null", "points", {"points": None}),
        ("points four coplanar", "points", {"points": [[0, 0, 0], [1, 0, 0], [0, 1, 0],
                                                        [1, 1, 0]]}),
    ]
    for k in range(20):
        n = rng.randrange(4, 2000)
        pts = (np.random.default_rng(k).normal(size=(n, 3)) * rng.choice([1e-4, 0.1, 10, 2e3]))
        items.append((f"points random {k}", "points", {"points": pts.tolist()}))
    return items


def fuzz_row(s: Service) -> Row:
    c = httpx.Client(base_url=s.url, timeout=60, headers=AUTH)
    register_box(c)  # warm
    before = rss_mb(s.proc.pid)
    items = corpus()
    server_errors, slow, wrong = [], [], []
    counts = {"2xx": 0, "4xx": 0}
    for label, kind, payload in items:
        t0 = time.perf_counter()
        if kind == "file":
            name, data = payload  # type: ignore[misc]
            r = c.post("/v1/objects", files={"file": (name, data)})
        else:
            r = c.post("/v1/objects", json=payload)
        took = time.perf_counter() - t0
        if r.status_code >= 500:
            server_errors.append(f"{label}: {r.status_code} {r.text[:200]}")
        elif r.status_code == 201:
            counts["2xx"] += 1
        elif 400 <= r.status_code < 500:
            counts["4xx"] += 1
            body = r.json()
            if set(body) != {"error", "field", "code"}:
                wrong.append(f"{label}: {body}")
        else:
            wrong.append(f"{label}: status {r.status_code}")
        if took > 5:
            slow.append(f"{label}: {took:.1f} s")
    time.sleep(1)
    after = rss_mb(s.proc.pid)
    growth = after / before - 1
    ok = not server_errors and not slow and not wrong and growth < 0.10
    return Row("mesh and point-cloud fuzz corpus", f"{len(items)} uploads, 6 formats",
               f"{counts['2xx']} x 201, {counts['4xx']} x 4xx, {len(server_errors)} x 5xx, "
               f"{len(slow)} over 5 s, RSS {before:.0f} -> {after:.0f} MB ({growth:+.1%})",
               "a clear 4xx or 201 each, no 5xx, none over 5 s, RSS within 10 %", ok,
               server_errors + slow + wrong)


# 3. Redis outage.

class Streams:
    """``n`` client threads streaming predictions until stopped; counts what went wrong."""

    def __init__(self, url: str, object_id: str, n: int, body: dict | None = None) -> None:
        self.url, self.n = url, n
        self.body = body or {"object_id": object_id, "past": past(), "horizon": 20, "steps": 5}
        self.ok = 0
        self.started = 0  # predictions whose first line has arrived
        self.failed: list[str] = []
        self.truncated = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.threads = [threading.Thread(target=self._run, daemon=True) for _ in range(n)]

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=120, headers=AUTH) as c:
            while not self._stop.is_set():
                self.one(c)

    def one(self, c: httpx.Client) -> None:
        try:
            with c.stream("POST", "/v1/predict/stream", json=self.body) as r:
                if r.status_code != 200:
                    raise RuntimeError(f"status {r.status_code}: {r.read()[:200]!r}")
                last = None
                for line in r.iter_lines():
                    if last is None:
                        with self._lock:
                            self.started += 1
                    last = json.loads(line)
                    if last["type"] == "error":
                        raise RuntimeError(f"in-band error: {last}")
                if last is None or last["type"] != "summary":
                    with self._lock:
                        self.truncated += 1
                    return
            with self._lock:
                self.ok += 1
        except Exception as e:  # noqa: BLE001 - counted
            with self._lock:
                self.failed.append(str(e)[:300])

    def start(self) -> Streams:
        for t in self.threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self.threads:
            t.join(120)


def outage_row(s: Service, rs: RedisServer, clients: int, down_s: float) -> Row:
    c = httpx.Client(base_url=s.url, timeout=60, headers=AUTH)
    held = [register_box(c, scale) for scale in (1.0, 1.3, 1.6)]
    streams = Streams(s.url, held[0], clients).start()
    time.sleep(1.0)
    rs.stop()
    time.sleep(down_s)
    rs.start()  # the same port, no persistence: every key is gone
    t_back = time.monotonic()
    r = redis.Redis.from_url(rs.url)
    recovered = None
    while time.monotonic() - t_back < 15:
        present = all(r.exists(f"interdiff:object:{oid}") for oid in held)
        fresh = c.post("/v1/objects", json={"points": (np.asarray(
            procedural.box_points((0.3, 0.33, 0.3), count=100)) * 1.1).tolist()})
        if present and fresh.status_code == 201:
            recovered = time.monotonic() - t_back
            break
        time.sleep(0.2)
    time.sleep(1.0)
    streams.stop()
    lost = sum(not r.exists(f"interdiff:object:{oid}") for oid in held)
    ok = not streams.failed and not streams.truncated and lost == 0 and \
        recovered is not None and recovered <= 5
    return Row(f"Redis stopped {down_s:g} s and restarted empty", f"{clients} streaming "
               f"clients, {len(held)} objects held", f"{len(streams.failed)} failed of "
               f"{streams.ok + len(streams.failed)} predictions, {lost} objects lost, "
               f"recovered in {'-' if recovered is None else f'{recovered:.1f} s'}",
               "0 failed, 0 lost, recovery within 5 s", ok, streams.failed[:5])


# 4. SIGTERM under load.

def sigterm_row(tmp: Path, tiny: bool, streams_n: int) -> Row:
    s = start(tmp, None, tiny, INTERDIFF_SHUTDOWN_GRACE_S="120")
    c = httpx.Client(base_url=s.url, timeout=60, headers=AUTH)
    oid = register_box(c)
    body = {**long_body(oid, tiny), "horizon": 100}  # four windows: three left at SIGTERM
    done: list[Streams] = []
    threads = []
    for _ in range(streams_n):
        st = Streams(s.url, oid, 0, body)
        done.append(st)
        threads.append(threading.Thread(target=st.one, args=(httpx.Client(
            base_url=s.url, timeout=300, headers=AUTH),), daemon=True))
    for t in threads:
        t.start()
    # SIGTERM once every stream is under way (its first window arrived), however fast the
    # machine: a fixed wait let short forecasts end before it.
    end = time.monotonic() + 120
    while sum(st.started for st in done) < streams_n and time.monotonic() < end:
        time.sleep(0.02)
    s.proc.send_signal(signal.SIGTERM)
    ready_codes: list[str] = []
    while any(t.is_alive() for t in threads):
        try:
            ready_codes.append(str(httpx.get(f"{s.url}/v2/health/ready", timeout=2).status_code))
        except httpx.HTTPError as e:
            ready_codes.append(type(e).__name__)
        time.sleep(0.1)
    for t in threads:
        t.join(300)
    code = s.proc.wait(60)
    s.log.close()
    finished = sum(st.ok for st in done)
    truncated = sum(st.truncated + len(st.failed) for st in done)
    not_503 = [x for x in ready_codes if x != "503"]
    ok = (finished == streams_n and truncated == 0 and bool(ready_codes) and not not_503
          and code == 0)
    return Row("SIGTERM during streams", f"{streams_n} streams in flight",
               f"{finished} finished, {truncated} truncated, readiness during drain: "
               f"{len(ready_codes) - len(not_503)}/{len(ready_codes)} x 503, exit {code}",
               "0 truncated, readiness 503 during drain, exit 0", ok,
               [f"readiness answers: {sorted(set(ready_codes))}"] if not_503 else [])


# 5. Client disconnects.

def long_body(object_id: str, tiny: bool) -> dict:
    """A request that runs for seconds on either model (the tiny one is ~10x faster)."""
    return {"object_id": object_id, "past": past(), "horizon": 50,
            "steps": 1000 if tiny else 100, "samples": 2}


def disconnect_row(s: Service, tiny: bool) -> Row:
    c = httpx.Client(base_url=s.url, timeout=60, headers=AUTH)
    oid = register_box(c)
    long = long_body(oid, tiny)
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(s.grpc_target))
    req = pb.PredictRequest(object_id=oid, past=grpc_past(long["past"]), horizon=50,
                            steps=long["steps"], samples=2)

    def raw_http(path: str) -> Callable[[threading.Event], None]:
        """Send the request on a bare socket and close it when told: a client that leaves
        at any moment, before or after the first byte of the answer."""
        data = json.dumps(long).encode()
        head = (f"POST {path} HTTP/1.1\r\nhost: 127.0.0.1\r\nauthorization: Bearer {KEY}\r\n"
                f"content-type: application/json\r\ncontent-length: {len(data)}\r\n\r\n")

        def run(stop: threading.Event) -> None:
            with socket.create_connection(("127.0.0.1", s.http_port), timeout=30) as sock:
                sock.sendall(head.encode() + data)
                stop.wait()

        return run

    def grpc_unary(stop: threading.Event) -> None:
        f = stub.Predict.future(req, metadata=METADATA)
        stop.wait()
        f.cancel()

    def grpc_stream(stop: threading.Event) -> None:
        it = stub.PredictStream(req, metadata=METADATA)
        stop.wait()
        it.cancel()

    results, bad = [], []
    routes: dict[str, Callable[[threading.Event], None]] = {
        "HTTP /v1/predict": raw_http("/v1/predict"),
        "HTTP /v1/predict/stream": raw_http("/v1/predict/stream"),
        "gRPC Predict": grpc_unary, "gRPC PredictStream": grpc_stream}
    for name, run in routes.items():
        # Many concurrent requests, so the work is still going when the clients leave.
        stops = [threading.Event() for _ in range(4)]
        threads = [threading.Thread(target=_quiet(run), args=(e,), daemon=True) for e in stops]
        for t in threads:
            t.start()
        time.sleep(1.0)
        steps_at = metric(s.url, "interdiff_diffusion_steps_total")
        busy = metric(s.url, "interdiff_requests_in_flight")
        t0 = time.monotonic()
        for e in stops:
            e.set()
        while metric(s.url, "interdiff_requests_in_flight") > 0 and time.monotonic() - t0 < 10:
            time.sleep(0.02)
        stopped = time.monotonic() - t0
        for t in threads:
            t.join(30)
        after = metric(s.url, "interdiff_diffusion_steps_total") - steps_at
        results.append(f"{name}: {stopped * 1000:.0f} ms, {after / len(stops):.0f} steps")
        if busy == 0 or stopped > 1.0:
            bad.append(f"{name}: in flight at disconnect {busy:.0f}, stopped after "
                       f"{stopped:.2f} s")
    return Row("client disconnects, each prediction route", "4 clients leave each route "
               "mid-forecast", "time until no work is in flight, and diffusion steps each job "
               "ran after its client left: " + "; ".join(results),
               "work stops at the next step once the server sees the disconnect (held: in "
               "flight back to 0 within 1 s)", not bad, bad)


def _quiet(fn):
    def run(*args):
        try:
            fn(*args)
        except Exception:  # noqa: BLE001 - the client side of a disconnect may raise
            pass
    return run


# 6. Soak.

def soak_row(s: Service, clients: int, seconds: float) -> Row:
    c = httpx.Client(base_url=s.url, timeout=60, headers=AUTH)
    oid = register_box(c)
    body = {"object_id": oid, "past": past(), "horizon": 20, "steps": 10}
    stub = pb_grpc.InterDiffStub(grpc.insecure_channel(s.grpc_target))
    req = pb.PredictRequest(object_id=oid, past=grpc_past(body["past"]), horizon=20, steps=10)
    errors: list[str] = []
    count = [0]
    lock = threading.Lock()
    stop = threading.Event()

    def client(k: int) -> None:
        with httpx.Client(base_url=s.url, timeout=120, headers=AUTH) as cc:
            i = 0
            while not stop.is_set():
                i += 1
                try:
                    route = (k + i) % 4
                    if route == 0:
                        r = cc.post("/v1/predict", json=body)
                        if r.status_code != 200:
                            raise RuntimeError(f"{r.status_code} {r.text[:200]}")
                    elif route == 1:
                        with cc.stream("POST", "/v1/predict/stream", json=body) as r:
                            lines = list(r.iter_lines())
                            if r.status_code != 200 or json.loads(lines[-1])["type"] != "summary":
                                raise RuntimeError(f"stream {r.status_code} {lines[-1][:200]}")
                    elif route == 2:
                        stub.Predict(req, metadata=METADATA, timeout=120)
                    else:
                        last = list(stub.PredictStream(req, metadata=METADATA, timeout=120))[-1]
                        if not last.HasField("summary"):
                            raise RuntimeError("gRPC stream without a summary")
                    with lock:
                        count[0] += 1
                except Exception as e:  # noqa: BLE001 - counted
                    with lock:
                        errors.append(str(e)[:300])

    threads = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(clients)]
    for t in threads:
        t.start()
    warm_s = min(60.0, seconds / 5)
    time.sleep(warm_s)
    warm = rss_mb(s.proc.pid)
    peak = warm
    end = time.monotonic() + seconds - warm_s
    while time.monotonic() < end:
        time.sleep(min(5.0, max(0.0, end - time.monotonic())))
        peak = max(peak, rss_mb(s.proc.pid))
    final = rss_mb(s.proc.pid)
    stop.set()
    for t in threads:
        t.join(180)
    growth = final / warm - 1
    ok = not errors and growth < 0.05
    return Row(f"soak, {seconds / 60:.1f} min", f"{clients} clients, all 4 prediction routes",
               f"{count[0]} predictions, {len(errors)} errors, RSS after warm-up {warm:.0f} -> "
               f"{final:.0f} MB ({growth:+.1%}, peak {peak:.0f})", "0 errors, RSS growth "
               "under 5 % after warm-up", ok, errors[:5])


# The run.

def run(short: bool = False, tiny: bool = False, soak_s: float | None = None,
        cases: int | None = None) -> list[Row]:
    # The short version's share of CI's test time: 142 s of 959 in session 20's CI on an AMD
    # EPYC (schemathesis 62 s of it, held by its time cap), 110-120 s with these sizes.
    cases = cases or (250 if short else 10_000)
    soak_s = soak_s if soak_s is not None else (12.0 if short else 600.0)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="reliability-") as d:
        tmp = Path(d)
        rs = RedisServer().start()
        s = start(tmp / "main", rs.url, tiny)
        try:
            rows.append(schemathesis_row(s, cases, tmp))
            rows.append(fuzz_row(s))
            rows.append(outage_row(s, rs, 4 if short else 16, 2.0 if short else 5.0))
            rows.append(disconnect_row(s, tiny))
            rows.append(soak_row(s, 4 if short else 16, soak_s))
        finally:
            s.stop()
            rs.stop()
        rows.append(sigterm_row(tmp / "sigterm", tiny, 2 if short else 8))
    return rows


def table(rows: list[Row], header: str) -> str:
    lines = [header, "", "| test | scale | measured | goal | held |", "|---|---|---|---|---|"]
    lines += [f"| {r.test} | {r.scale} | {r.measured} | {r.goal} | "
              f"{'yes' if r.ok else '**no**'} |" for r in rows]
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--short", action="store_true", help="the CI version")
    ap.add_argument("--tiny", action="store_true", help="serve the tiny test model")
    ap.add_argument("--soak-s", type=float, default=None)
    ap.add_argument("--cases", type=int, default=None, help="schemathesis cases in all")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    t0 = time.time()
    rows = run(args.short, args.tiny, args.soak_s, args.cases)
    header = (f"Reliability suite, {stamp()}, model: "
              f"{'tiny test model' if args.tiny else 'shipped checkpoints'}, "
              f"{'short' if args.short else 'full'} run in {(time.time() - t0) / 60:.1f} min; "
              f"`python -m bench.reliability{' --short' if args.short else ''}"
              f"{' --tiny' if args.tiny else ''}`")
    emit(table(rows, header), args.out)
    for r in rows:
        for n in r.notes:
            print(f"--- {r.test}:\n{n}\n")
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
