"""Where a served forecast's time goes, per window: the breakdown of the served path.

    python -m bench.window_profile [--requests 6] [--correction both] [--clients K]
                                   [--steps N] [--out docs/profile.md]

The service's own threads, in this process: the engine with its batcher on the main thread
(as ``python -m service`` runs it) and a client thread that sends what users send through
``Engine.rollout`` (the OMOMO large box registered from its mesh, the past of
``sub8_largebox_000`` while the box is held, 100 frames, the service's default steps
(``--steps`` for others), the correction that ``--correction`` names (default ``both``, the
served default), 1 and 5 samples) and encodes each window as the HTTP stream does
(``orjson.dumps``). The code's named sections (``model.timing``: ``denoiser``, ``hooks`` and
within them the correction's ``body and markers``, ``gate``, ``corrector``, ``blend``, and
guidance's ``past state``, ``energy and gradient``, ``floor``, ``push out``, ``carry``, and
its ``settle`` of a blended window (in ``window: finish``; its push and carry are counted in
theirs too); ``sampler update``; ``window: prepare`` / ``finish``; ``frames to lists``;
``plausibility``, the window's diagnostics) are timed on the torch thread; "hand-offs and
waits" is the request's wall time less all of those and the JSON: the batcher's queue and
bookkeeping and the threads' hand-offs. ``--clients K``: instead of 1 and 5 samples, one
sample from one client thread against K client threads at once (each sending
``--requests``), every section per window served (its total over all requests / their
windows), so the two columns' wall rows are the inverse throughputs, without HTTP. (The
torch profiler adds more to each of this code's small operations than they cost: a window
took 3-4x as long under it.)"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import orjson
import torch

from bench.output import emit, stamp
from model import timing
from model.data import default_data_root, examples
from service.derivation import MeshFile
from service.engine import Engine, PredictParams, WindowOut, default_steps
from service.server import freeze_heap
from service.settings import Settings

LABELS = ("denoiser", "hooks", "correction: body and markers", "correction: gate",
          "correction: corrector", "correction: blend", "guidance: past state",
          "guidance: energy and gradient", "guidance: floor", "guidance: push out",
          "guidance: carry", "guidance: settle", "sampler update", "window: prepare",
          "window: finish", "frames to lists", "plausibility")
TOP = ("denoiser", "hooks", "sampler update", "window: prepare", "window: finish",
       "frames to lists", "plausibility")
FINISH = ("guidance: settle",)  # sections of ``window: finish``


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--requests", type=int, default=6)
    ap.add_argument("--data", type=Path, default=default_data_root())
    ap.add_argument("--correction", default="both",
                    choices=("none", "corrector", "guidance", "both"))
    ap.add_argument("--clients", type=int, default=0,
                    help="compare one client with this many at once (1 sample each)")
    ap.add_argument("--steps", type=int, default=None,
                    help="diffusion steps each request asks for (default: the service's)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    settings = Settings(object_dir=Path(tempfile.mkdtemp(prefix="bench-profile-")))
    # Without --steps, requests give none: the service's defaults (its point forecast's
    # steps for one sample, its sampling steps for several).
    steps = (f"{args.steps} steps" if args.steps else
             f"the service's default steps ({default_steps(settings, 'ddim', 1.0)} sampled, "
             f"{default_steps(settings, 'ddim', 0.0)} for the point forecast)")
    engine = Engine(settings)
    assert engine.load(batcher_thread=False) and engine.batcher is not None
    results: dict[int, dict[str, float]] = {}
    failure: list[BaseException] = []

    def client() -> None:
        try:
            engine.warm(before_ready=freeze_heap if settings.gc_freeze else None)  # as served
            mesh = examples.mesh_path(args.data)
            oid = engine.register(MeshFile(mesh.read_bytes(), "obj", "largebox", 200_000))[
                "object_id"]
            # Even reading the take is torch work: on the torch thread (service/batcher.py).
            held = engine.batcher.call(
                lambda: examples.past_json(examples.pasts(args.data)["held"]))
            # (columns: samples per request, clients at once)
            cases = ((1, 1), (5, 1)) if not args.clients else ((1, 1), (1, args.clients))
            for samples, clients in cases:
                params = PredictParams(oid, held["joints"], held["object_rotation"],
                                       held["object_translation"], horizon=100,
                                       samples=samples, steps=args.steps,
                                       correction=args.correction, seed=1)

                def one(params: PredictParams = params) -> float:
                    spent = 0.0
                    for item in engine.rollout(params):
                        t0 = time.perf_counter()
                        if isinstance(item, WindowOut):
                            orjson.dumps({"type": "window", "index": item.index,
                                          "first_frame": item.first_frame,
                                          "frames": item.frames,
                                          "diagnostics": item.diagnostics})
                        spent += time.perf_counter() - t0
                    return spent

                one()  # warm
                spent: list[float] = []

                def each(spent: list[float] = spent, one=one) -> None:
                    spent.append(sum(one() for _ in range(args.requests)))

                with timing.collect() as got:
                    t0 = time.perf_counter()
                    senders = [threading.Thread(target=each) for _ in range(clients)]
                    for t in senders:
                        t.start()
                    for t in senders:
                        t.join()
                    wall = time.perf_counter() - t0
                json_s = sum(spent)
                windows = 4 * args.requests * clients
                row = {k: got.get(k, 0.0) / windows * 1000 for k in LABELS}
                row["JSON"] = json_s / windows * 1000
                row["wall"] = wall / windows * 1000
                row["hand-offs and waits"] = row["wall"] - sum(row[k] for k in TOP) \
                    - row["JSON"]
                results[len(results)] = row
        except BaseException as e:  # noqa: BLE001 - reported by the main thread
            failure.append(e)
        finally:
            engine.close()

    threading.Thread(target=client, name="client").start()
    engine.batcher.serve()
    if failure:
        raise failure[0]
    within = [k for k in LABELS if k.startswith(("correction", "guidance"))
              and k not in FINISH]
    names = (*TOP[:2], *within, *TOP[2:5], *FINISH, *TOP[5:], "JSON", "hand-offs and waits")
    second = f"{args.clients} clients at once" if args.clients else "5 samples"
    lines = [f"Profile of the served path, {stamp()}, torch {torch.__version__}, shipped "
             f"checkpoints (TorchScript on), held past, "
             f"mesh-registered box, 100 frames, {steps}, correction {args.correction}; "
             f"`python -m bench.window_profile --requests {args.requests} "
             f"--correction {args.correction}"
             + (f" --clients {args.clients}" if args.clients else "")
             + (f" --steps {args.steps}" if args.steps else "") + "`", "",
             f"| per window (ms) | 1 sample | share | {second} | share |",
             "|---|---|---|---|---|"]
    one_, two = results[0], results[1]
    for k in names:
        a, b = one_[k], two[k]
        label = (f"  within hooks: {k.split(': ')[1]}" if k in within else
                 f"  within finish: {k.split(': ')[1]}" if k in FINISH else k)
        lines.append(f"| {label} | {a:.1f} | {a / one_['wall']:.0%} | {b:.1f} | "
                     f"{b / two['wall']:.0%} |")
    lines.append(f"| whole window (wall) | {one_['wall']:.1f} | 100% | "
                 f"{two['wall']:.1f} | 100% |")
    emit("\n".join(lines) + "\n", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
