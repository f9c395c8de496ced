"""The denoiser step on the CPU, made cheaper how? Each way measured in one run, interleaved.

    python -m bench.denoiser [--repeats 200]

One ``decode`` call of the shipped network (checkpoints/diffusion.pt) on the rows a step
carries (1, 5, 16: one request, five samples, sixteen clients' windows), timed per call:

- eager ``torch.no_grad`` (what the service runs),
- eager ``torch.inference_mode``,
- ``torch.jit.trace`` + ``torch.jit.freeze`` (TorchScript, an exported graph),
- ``torch.compile`` (inductor, dynamic batch), with its compile time.

Each variant's answer is compared with eager's (the largest absolute difference over the
features), so a faster path that changes the forecast shows it. The variants' calls
alternate within each repeat (a b c d, then d c b a), so the machine's drift falls on all.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
from datetime import UTC, datetime

import torch

from model.hoi import FUTURE, PAST
from model.nets.denoiser import Condition
from model.predictor import SHAPE_POINTS, Predictor
from tests.servers import ROOT

ROWS = (1, 5, 16)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    net = Predictor.load(ROOT / "checkpoints" / "diffusion.pt").network
    d = net.config.features
    g = torch.Generator().manual_seed(0)
    inputs = {}
    with torch.no_grad():
        for b in ROWS:
            cond = Condition(torch.randn(b, PAST, d, generator=g),
                             torch.randn(b, SHAPE_POINTS, 3, generator=g) * 0.2)
            inputs[b] = (torch.randn(b, PAST + FUTURE, d, generator=g),
                         torch.randint(0, 1000, (b,), generator=g), net.encode(cond))

    class Decode(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, x, t, memory):
            return self.net.decode(x, t, memory)

    with torch.no_grad():
        traced = torch.jit.freeze(torch.jit.trace(Decode().eval(), inputs[5]))
    t0 = time.perf_counter()
    compiled = torch.compile(net.decode, dynamic=True)
    with torch.no_grad():
        for b in ROWS:
            compiled(*inputs[b])
    compile_s = time.perf_counter() - t0

    def eager(b):
        with torch.no_grad():
            return net.decode(*inputs[b])

    def inference(b):
        with torch.inference_mode():
            return net.decode(*inputs[b])

    def script(b):
        with torch.no_grad():
            return traced(*inputs[b])

    def inductor(b):
        with torch.no_grad():
            return compiled(*inputs[b])

    variants: dict[str, Callable[[int], torch.Tensor]] = {
        "eager, no_grad (served)": eager, "eager, inference_mode": inference,
        "TorchScript (trace + freeze)": script, "torch.compile (inductor)": inductor}
    rows = []
    for b in ROWS:
        reference = eager(b)
        times: dict[str, list[float]] = {k: [] for k in variants}
        for fn in variants.values():  # warm-up
            fn(b)
        order = list(variants)
        for r in range(args.repeats):
            for k in (order if r % 2 == 0 else order[::-1]):
                t1 = time.perf_counter()
                variants[k](b)
                times[k].append(time.perf_counter() - t1)
        base = statistics.median(times[order[0]])
        for k, fn in variants.items():
            med = statistics.median(times[k])
            diff = float((fn(b) - reference).abs().max())
            rows.append((b, k, med * 1000, med / base, diff))
    print(f"Denoiser step, {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()} "
          f"({platform.machine()}, {len(os.sched_getaffinity(0))} cores), torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads, shipped network; "
          f"`python -m bench.denoiser --repeats {args.repeats}`; torch.compile took "
          f"{compile_s:.0f} s for the three row counts\n")
    print("| rows | variant | ms per call (median) | / eager | max abs difference |")
    print("|---|---|---|---|---|")
    for b, k, ms, ratio, diff in rows:
        print(f"| {b} | {k} | {ms:.2f} | {ratio:.2f} | {diff:.1e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
