"""Does a warmed-up Engine slow down forecasts in its own process? (a probe for the profile)

    python -m bench.thread_probe            # torch's default threads
    OMP_WAIT_POLICY=PASSIVE python -m bench.thread_probe

Times one 100-frame forecast with correction (1 sample, the held past of
``bench/checkpoints.py``, 50 steps) through ``Predictor.rollout`` directly: alone in a fresh
process, after a second thread has run torch and exited, and after an ``Engine`` has loaded
and warmed up (its batcher thread alive). Prints the median of 3 of each, in that order.
"""

from __future__ import annotations

import statistics
import tempfile
import threading
import time
from pathlib import Path

import torch

from model.correction import CorrectionMode, Corrector
from model.data import default_data_root, examples
from model.predictor import Predictor
from service.engine import Engine
from service.settings import Settings
from tests.servers import ROOT


def main() -> None:
    p = Predictor.load(ROOT / "checkpoints" / "diffusion.pt")
    mode = CorrectionMode(Corrector.load(ROOT / "checkpoints" / "corrector.pt"))
    past, pts = examples.in_process(default_data_root())["held"]

    def median_s() -> float:
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            list(p.rollout(past, pts, 100, samples=1, correction=mode))
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    print(f"torch threads: {torch.get_num_threads()}")
    list(p.rollout(past, pts, 25, correction=mode))  # warm-up
    print(f"alone: {median_s():.3f} s")
    other = threading.Thread(target=lambda: list(p.rollout(past, pts, 25)))
    other.start()
    other.join()
    print(f"after a second thread ran torch and exited: {median_s():.3f} s")
    engine = Engine(Settings(object_dir=Path(tempfile.mkdtemp())))
    try:
        engine.load_and_warm()
        print(f"after an Engine loaded and warmed up: {median_s():.3f} s")
    finally:
        engine.close()


if __name__ == "__main__":
    main()
