"""Which thread runs torch decides how fast a forecast is: the probe behind service/batcher.py.

    python -m bench.thread_probe [--rounds 2]

One 100-frame forecast with correction (1 sample, the held past of ``model.data.examples``,
the shipped checkpoints as served, 50 steps), median of 3 after a warm-up, in a fresh
process per case (OpenMP thread teams outlive the work that made them):

- ``main``: on the process's main thread, nothing else running torch;
- ``thread``: on a second thread while the main thread waits;
- ``batcher thread``: sent from the main thread to a ``Batcher`` on a thread of its own;
- ``batcher main``: sent from a second thread to a ``Batcher`` serving on the main thread
  (how ``python -m service`` runs).

The cases alternate over ``--rounds`` rounds so the machine's drift falls on all of them.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import threading
import time

from bench.output import stamp

CASES = ("main", "thread", "batcher thread", "batcher main")


def one_case(case: str) -> float:
    import torch

    from model.correction import CorrectionMode, Corrector
    from model.data import default_data_root, examples
    from model.predictor import Predictor
    from service.batcher import Batcher
    from tests.servers import ROOT

    p = Predictor.load(ROOT / "checkpoints" / "diffusion.pt", traced=True)
    mode = CorrectionMode(Corrector.load(ROOT / "checkpoints" / "corrector.pt", traced=True))
    batcher = Batcher(p.net, 32, 0.0, thread=case == "batcher thread") \
        if case.startswith("batcher") else None
    result: list[float] = []

    def forecast() -> None:
        prepare = batcher.call if batcher is not None else (lambda fn: fn())
        past, pts = prepare(lambda: examples.in_process(default_data_root())["held"])
        run = batcher.runner() if batcher is not None else None

        def once() -> float:
            t0 = time.perf_counter()
            list(p.rollout(past, pts, 100, correction=mode, run=run))
            return time.perf_counter() - t0

        once()
        result.append(statistics.median(once() for _ in range(3)))
        if batcher is not None:
            batcher.close()

    with torch.no_grad():
        if case == "main" or case == "batcher thread":
            forecast()
        elif case == "thread":
            t = threading.Thread(target=forecast)
            t.start()
            t.join()
        else:
            threading.Thread(target=forecast).start()
            assert batcher is not None
            batcher.serve()
    return result[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--case", choices=CASES, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(one_case(args.case))
        return 0
    times: dict[str, list[float]] = {c: [] for c in CASES}
    for r in range(args.rounds):
        for case in (CASES if r % 2 == 0 else CASES[::-1]):
            out = subprocess.run([sys.executable, "-m", "bench.thread_probe", "--case", case],
                                 capture_output=True, text=True, check=True)
            times[case].append(float(out.stdout.strip().splitlines()[-1]))
    base = statistics.median(times["main"])
    print(f"Thread probe, {stamp()}; "
          f"`python -m bench.thread_probe --rounds {args.rounds}`\n")
    print("| where torch runs | 100 frames with correction (s) | / main |\n|---|---|---|")
    for case in CASES:
        t = statistics.median(times[case])
        print(f"| {case} | {t:.3f} | {t / base:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
