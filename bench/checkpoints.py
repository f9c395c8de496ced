"""Two checkpoints' serving cost on real requests, in one run, with the calls interleaved.

    python bench/checkpoints.py OLD.pt NEW.pt [--corrector checkpoints/corrector.pt]

The requests are what users send: pasts from the shared OMOMO takes while the object is held
and while it is not, the object registered from its mesh (surface points derived as the
service derives them), 100 frames with correction on, 1 and 5 samples, 50 steps. Each
configuration alternates between the two checkpoints ``--repeats`` times, so the machine's
drift falls on both; the table gives the median seconds of each and their ratio, with the
time and machine.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model.correction import CorrectionMode, Corrector  # noqa: E402
from model.data import default_data_root, examples  # noqa: E402
from model.predictor import Predictor  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    p.add_argument("--corrector", type=Path, default=ROOT / "checkpoints" / "corrector.pt")
    p.add_argument("--data", type=Path, default=default_data_root())
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    models = {"old": Predictor.load(args.old), "new": Predictor.load(args.new)}
    mode = CorrectionMode(Corrector.load(args.corrector))
    pasts = examples.in_process(args.data)
    print(f"{time.strftime('%Y-%m-%d %H:%M')} UTC, {platform.machine()} "
          f"{platform.processor() or 'CPU'}, 1 torch thread; {args.horizon} frames, 50 steps, "
          f"correction on; old = {args.old}, new = {args.new}\n")
    print("| past | samples | old s (median) | new s (median) | new / old |")
    print("|---|---|---|---|---|")
    for name, (past, pts) in pasts.items():
        for samples in (1, 5):
            times: dict[str, list[float]] = {"old": [], "new": []}
            for r in range(args.repeats + 1):
                for key in ("old", "new") if r % 2 == 0 else ("new", "old"):
                    t0 = time.perf_counter()
                    list(models[key].rollout(past, pts, args.horizon, samples=samples,
                                             seed=r, correction=mode))
                    if r > 0:  # the first round warms both up
                        times[key].append(time.perf_counter() - t0)
            o, n = statistics.median(times["old"]), statistics.median(times["new"])
            print(f"| {name} | {samples} | {o:.3f} | {n:.3f} | {n / o:.2f} |")


if __name__ == "__main__":
    main()
