"""Serving speed on real requests: issue 10's ratios, measured in one run, calls interleaved.

    python -m bench.serving [--repeats 5] [--steps N] [--out docs/bench-serving.md]

What users send: the shipped service (``python -m service``, its checkpoints, default
settings) on free ports of 127.0.0.1; the OMOMO large box registered from its mesh; pasts
from ``sub8_largebox_000`` while the box is held and while nobody touches it; 100 future
frames, the service's default steps (``--steps`` to ask for others), over HTTP, sent by
``bench.load_client`` (whose own CPU the throughput rows print: the clients share the
service's cores). Each ratio
alternates its two calls ``--repeats`` times after a warm-up round, so the shared machine's
drift falls on both; the table gives the medians beside the ratio, with the time and
machine.

1. correction on / off (1 sample), held and not held; guidance and both (issue 11) / none,
   held;
2. 5 samples / 1 sample, the default correction;
3. 16 clients' throughput / one client's (streams, the default correction, 1 sample, held);
   with ``--workers N``, also 16 clients' throughput from the service run as N workers
   (``INTERDIFF_WORKERS``) / one client's of the one-process service, their runs alternated;
4. the first streamed window's arrival / the whole 100 frames (one client);
5. the published procedure (the paper-size transformer, 1000 steps, the encoder run at every
   step, 4 windows; in this process, untrained weights: the cost does not depend on them)
   / this service's 100 frames with correction, on the same CPU in the same run;
6. the point forecast blended toward the direct forecast / not (``blend``), held and not
   held, the default correction.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import torch

from bench.load_client import Load, LoadClient, throughput
from bench.output import emit, stamp
from model.data import default_data_root, examples
from model.diffusion import sampling
from model.nets.denoiser import CONFIGS, InteractionDenoiser
from model.predictor import Predictor, finish_window
from service.engine import default_steps
from service.settings import Settings
from tests.servers import ROOT, SHIPPED_ENV, Service

GOALS = {"correction": "at most 1.3x", "samples": "at most 2.0x, aim 1.5x",
         "clients": "at least 3.5x", "first": "at most 0.3", "paper": "at least 60x",
         "guidance": "at most 1.3x (issue 11)", "blend": "none set (one MLP pass per request)"}
# The groups of rows, in their order (``--only`` picks some).
GROUPS = ("correction", "samples", "clients", "first", "paper", "blend")


def encoder_every_step(pred: Predictor):
    """A runner that runs the encoder at every step, as the published procedure does."""
    @torch.no_grad()
    def run(window):
        job = next(window)
        job.cache = False  # ``sampling.step`` encodes the condition at every step
        while job.result is None:
            sampling.step(pred.net, [job])
        return finish_window(window, job.result)
    return run


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def alternate(a, b, repeats: int) -> tuple[float, float]:
    """Medians of a() and b(), alternating (a b, b a, ...) after one warm-up of each."""
    ta, tb = alternate_times(a, b, repeats)
    return statistics.median(ta), statistics.median(tb)


def alternate_times(a, b, repeats: int) -> tuple[list[float], list[float]]:
    """Every time of a() and of b(), alternating (a b, b a, ...) after one warm-up of each."""
    ta, tb = [], []
    a(), b()
    for r in range(repeats):
        for which in ("ab" if r % 2 == 0 else "ba"):
            (ta if which == "a" else tb).append(timed(a if which == "a" else b))
    return ta, tb


def register_mesh(url: str, mesh: Path) -> str:
    """Register ``mesh`` (an object's mesh file) with the service at ``url``; its object id."""
    r = httpx.post(f"{url}/v1/objects", timeout=120, files={"file": (mesh.name, mesh.read_bytes())})
    r.raise_for_status()
    return r.json()["object_id"]


def generator(*runs: list[Load]) -> str:
    """The load generator's own CPU in each run (median), so a table says what it took."""
    cores = " / ".join(f"{statistics.median(x.generator_cores for x in r):.2f}" for r in runs)
    return f" (the clients' own CPU: {cores} cores)"


def published_row(data: Path, service_call: Callable[[], None], repeats: int
                  ) -> tuple[str, str, str, str]:
    """The published procedure, in this process, on the same CPU, against ``service_call``
    (this service's 100 frames with correction), alternated."""
    shipped = Predictor.load(ROOT / "checkpoints" / "diffusion.pt")
    torch.manual_seed(0)
    paper = Predictor(InteractionDenoiser(CONFIGS["paper"]).eval(), shipped.normalizer,
                      {}, shipped.target)
    past_m, pts = examples.in_process(data)["held"]

    def published() -> None:
        list(paper.rollout(past_m, pts, 100, steps=1000, run=encoder_every_step(paper)))

    pub_t, svc_t = [], []
    service_call()
    for _ in range(max(1, repeats // 2)):
        pub_t.append(timed(published))
        svc_t.append(timed(service_call))
    pub, svc = statistics.median(pub_t), statistics.median(svc_t)
    return ("published procedure / this service's 100 frames with correction",
            f"{pub / svc:.0f}x", f"{pub:.1f} s / {svc:.2f} s", GOALS["paper"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--data", type=Path, default=default_data_root())
    ap.add_argument("--steps", type=int, default=None,
                    help="diffusion steps each request asks for (default: the service's)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--only", nargs="+", choices=GROUPS, default=list(GROUPS),
                    help="only these groups of rows")
    ap.add_argument("--workers", type=int, default=None,
                    help="also measure 16 clients against the service as this many workers")
    args = ap.parse_args()
    want = set(args.only)
    data = args.data
    tmp = Path(tempfile.mkdtemp(prefix="bench-serving-"))
    s = Service(tmp, **SHIPPED_ENV, INTERDIFF_TORCH_THREADS="0").wait_ready(180)
    rows: list[tuple[str, str, str, str]] = []
    try:
        c = LoadClient(s.url)
        mesh = examples.mesh_path(data)
        oid = register_mesh(s.url, mesh)
        ps = {k: examples.past_json(v) for k, v in examples.pasts(data).items()}
        settings = Settings()
        default = settings.default_correction  # what a request without the option gets
        # Without --steps, requests give none: the service's defaults (its point forecast's
        # steps for one sample, its sampling steps for several).
        asked = {"steps": args.steps} if args.steps else {}
        steps = (f"{args.steps} steps" if args.steps else
                 f"the service's default steps ({default_steps(settings, 'ddim', 1.0)} sampled, "
                 f"{default_steps(settings, 'ddim', 0.0)} for the point forecast)")

        def predict(past: dict, **kw):
            def call() -> None:
                c.post("/v1/predict", {"object_id": oid, "past": past, "horizon": 100,
                                       "seed": 1, **asked, **kw})
            return call

        for name, past in ps.items() if "correction" in want else ():
            on, off = alternate(predict(past, correction=True), predict(past, correction=False),
                                args.repeats)
            rows.append((f"100 frames with correction / without ({name})", f"{on / off:.2f}x",
                         f"{on:.2f} s / {off:.2f} s", GOALS["correction"]))
        for mode in ("guidance", "both") if "correction" in want else ():
            on, off = alternate(predict(ps["held"], correction=mode),
                                predict(ps["held"], correction="none"), args.repeats)
            rows.append((f"100 frames with {mode} / without (held)", f"{on / off:.2f}x",
                         f"{on:.2f} s / {off:.2f} s", GOALS["guidance"]))
        for name, past in ps.items() if "blend" in want else ():
            on, off = alternate(predict(past, blend=True), predict(past, blend=False),
                                args.repeats)
            rows.append((f"100 frames blended toward the direct forecast / not ({default}, "
                         f"{name})", f"{on / off:.2f}x", f"{on:.2f} s / {off:.2f} s",
                         GOALS["blend"]))
        for name, past in ps.items() if "samples" in want else ():
            five, one = alternate(predict(past, samples=5), predict(past, samples=1),
                                  args.repeats)
            rows.append((f"5 samples / 1 sample, default correction ({default}, {name})",
                         f"{five / one:.2f}x",
                         f"{five:.2f} s / {one:.2f} s", GOALS["samples"]))

        held = ps["held"]

        def stream_once(cc: LoadClient) -> tuple[float, float]:
            return cc.stream("/v1/predict/stream",
                             {"object_id": oid, "past": held, "horizon": 100, **asked})

        if "clients" in want:
            one_t, many_t, wide_t = [], [], []
            throughput(s.url, 1, 1, stream_once)
            if args.workers:
                # The same service as several workers beside it, idle while the other runs.
                wide = Service(tmp / "workers", **SHIPPED_ENV, INTERDIFF_TORCH_THREADS="0",
                               INTERDIFF_WORKERS=str(args.workers)).wait_ready(180)
                # The same id (an object's id is its content's hash): the same requests.
                assert register_mesh(wide.url, mesh) == oid
                throughput(wide.url, 16, 1, stream_once)  # every worker warm
            try:
                for _ in range(2 if not args.workers else 3):
                    one_t.append(throughput(s.url, 1, 6, stream_once))
                    many_t.append(throughput(s.url, 16, 2, stream_once))
                    if args.workers:
                        wide_t.append(throughput(wide.url, 16, 2, stream_once))
            finally:
                if args.workers:
                    wide.stop()
            one, many = (statistics.median(x.rate for x in t) for t in (one_t, many_t))
            rows.append((f"16 clients' throughput / one client's (default correction, "
                         f"{default})", f"{many / one:.2f}x",
                         f"{many:.2f} / {one:.2f} requests/s{generator(many_t, one_t)}",
                         GOALS["clients"]))
            if args.workers:
                w = statistics.median(x.rate for x in wide_t)
                rows.append((f"16 clients' throughput, {args.workers} workers / one client's, "
                             f"one process ({default})", f"{w / one:.2f}x",
                             f"{w:.2f} / {one:.2f} requests/s{generator(wide_t, one_t)}",
                             GOALS["clients"]))
        if "first" in want:
            firsts, wholes = zip(*(stream_once(c) for _ in range(args.repeats + 1)),
                                 strict=True)
            f, w = statistics.median(firsts[1:]), statistics.median(wholes[1:])
            rows.append(("first streamed window / whole 100 frames", f"{f / w:.2f}",
                         f"{f:.2f} s / {w:.2f} s", GOALS["first"]))

        if "paper" in want:
            rows.append(published_row(data, predict(held, correction=True), args.repeats))
    finally:
        s.stop()
    header = (f"Serving benchmark, {stamp()}, torch "
              f"{torch.__version__}, shipped checkpoints, HTTP, 100 frames, {steps}; "
              f"`python -m bench.serving --repeats {args.repeats}"
              f"{f' --steps {args.steps}' if args.steps else ''}"
              f"{' --only ' + ' '.join(args.only) if want != set(GROUPS) else ''}"
              f"{f' --workers {args.workers}' if args.workers else ''}`")
    lines = [header, "", "| figure | ratio | medians | goal |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {m} | {g} |" for a, b, m, g in rows]
    emit("\n".join(lines) + "\n", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
