"""Load benchmark: N concurrent clients against a real service process.

    python bench/load.py [--clients 1 4 16] [--requests 32] [--horizon 100] [--samples 1]
                         [--past held|"not held"]

What users send (``model.data.examples``): the OMOMO large box registered from its mesh, a
real past of ``sub8_largebox_000`` (while the box is held, by default), correction on. For
each batch setting (the batcher with INTERDIFF_MAX_BATCH=32, and without it: 1) the script
starts ``python -m service`` on free ports and for each N drives N client threads that
together send ``--requests`` streaming predictions over HTTP (NDJSON; ``bench.load_client``).
It prints p50 / p95 latency, time to the first window, throughput and errors. Bounded:
every request has a timeout and the loop ends after the fixed request count. The ratios of
issue 10 (correction, samples, clients, first window, the published procedure) come from
``bench/serving.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.load_client import LoadClient  # noqa: E402
from bench.serving import register_mesh  # noqa: E402
from model.data import default_data_root, examples  # noqa: E402
from tests.servers import SHIPPED_ENV, Service  # noqa: E402


def percentile(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def run_clients(url: str, body: dict, clients: int, requests: int) -> dict:
    latencies, firsts, errors = [], [], []
    lock = threading.Lock()
    counter = {"left": requests}

    def client() -> None:
        with LoadClient(url, timeout=120) as c:
            while True:
                with lock:
                    if counter["left"] == 0:
                        return
                    counter["left"] -= 1
                try:
                    first, whole = c.stream("/v1/predict/stream", body)
                    with lock:
                        latencies.append(whole)
                        firsts.append(first)
                except Exception as e:  # noqa: BLE001 - counted and reported
                    with lock:
                        errors.append(str(e)[:200])
                    c.close()  # a failed answer may leave the connection mid-body

    start = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    return {"p50": percentile(latencies, 50), "p95": percentile(latencies, 95),
            "first_p50": percentile(firsts, 50), "first_p95": percentile(firsts, 95),
            "throughput": len(latencies) / wall, "errors": len(errors),
            "error_sample": errors[:1]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--requests", type=int, default=32)
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--steps", type=int, default=0, help="0: the server default")
    ap.add_argument("--batches", type=int, nargs="+", default=[32, 1])
    ap.add_argument("--correction", default="true")
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--past", choices=("held", "not held"), default="held")
    args = ap.parse_args()
    data = default_data_root()
    past = examples.past_json(examples.pasts(data)[args.past])
    mesh = examples.mesh_path(data)
    rows = []
    for batch in args.batches:
        with tempfile.TemporaryDirectory() as tmp:
            env = {k: v for k, v in os.environ.items() if k.startswith("INTERDIFF_")}
            env.update({**SHIPPED_ENV, "INTERDIFF_MAX_BATCH": str(batch),
                        "INTERDIFF_QUEUE_SIZE": "64"})
            svc = Service(Path(tmp), **env).wait_ready(180)
            try:
                body = {"object_id": register_mesh(svc.url, mesh), "past": past,
                        "horizon": args.horizon, "seed": 0, "samples": args.samples,
                        "correction": args.correction == "true"}
                if args.steps:
                    body["steps"] = args.steps
                for n in args.clients:
                    run_clients(svc.url, body, n, n)  # warm-up round
                    r = run_clients(svc.url, body, n, max(args.requests, n))
                    rows.append({"batch": batch, "clients": n, **r})
                    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
            finally:
                svc.stop()
    print(f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, horizon {args.horizon}, "
          f"correction {args.correction}, {args.samples} sample(s), past {args.past}, object "
          f"registered from its mesh, {args.requests} requests per row, machine: "
          f"{os.cpu_count()} cores")
    print("| max batch | clients | p50 (s) | p95 (s) | first window p50 (s) | "
          "first window p95 (s) | throughput (req/s) | errors |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['batch']} | {r['clients']} | {r['p50']:.2f} | {r['p95']:.2f} | "
              f"{r['first_p50']:.2f} | {r['first_p95']:.2f} | {r['throughput']:.2f} | "
              f"{r['errors']} |")
    base = {r["batch"]: r["throughput"] for r in rows if r["clients"] == 1}
    for r in rows:
        if r["clients"] == max(args.clients) and r["batch"] in base:
            print(f"max batch {r['batch']}: {r['clients']} clients give "
                  f"{r['throughput'] / base[r['batch']]:.1f}x one client's throughput")


if __name__ == "__main__":
    main()
