"""The served steps on the CPU, made cheaper how? Each way measured in one run, interleaved.

    python -m bench.cpu_trials [--repeats 200]

1. One ``decode`` call of the shipped network (checkpoints/diffusion.pt) on the rows a step
carries (1, 5, 16: one request, five samples, sixteen clients' windows), timed per call:

- eager ``torch.no_grad`` (what the service runs),
- eager ``torch.inference_mode``,
- ``torch.jit.trace`` + ``torch.jit.freeze`` (TorchScript, an exported graph),
- ``torch.compile`` (inductor, dynamic batch), with its compile time.

2. The correction's geometry at a hooked step (the future's capsules, markers, their
distance to the object's points and the object points' signed distance to the body: what
``correct_many`` computes before the corrector), eager / TorchScript / torch.compile, on
25 frames of the held past of ``model.data.examples`` with 64 object points.

Each variant's answer is compared with eager's (the largest absolute difference), so a
faster path that changes the forecast shows it. The variants' calls alternate within each
repeat (a b c d, then d c b a), so the machine's drift falls on all.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from bench.output import stamp
from model.body import CapsuleBody
from model.data import default_data_root, examples
from model.geometry import marker_object_distance
from model.hoi import FUTURE, PAST
from model.nets.denoiser import Condition
from model.nets.tracing import frozen_trace
from model.predictor import SHAPE_POINTS, Predictor
from tests.servers import ROOT

ROWS = (1, 5, 16)
Variant = Callable[[int], tuple[torch.Tensor, ...]]


def compare(variants: dict[str, Variant], repeats: int) -> list[tuple]:
    """(rows, variant, ms per call, / the first variant, max abs difference from it)."""
    out = []
    for b in ROWS:
        times: dict[str, list[float]] = {k: [] for k in variants}
        for fn in variants.values():  # warm-up
            fn(b)
        order = list(variants)
        for r in range(repeats):
            for k in (order if r % 2 == 0 else order[::-1]):
                t1 = time.perf_counter()
                variants[k](b)
                times[k].append(time.perf_counter() - t1)
        base = statistics.median(times[order[0]])
        reference = variants[order[0]](b)
        for k, fn in variants.items():
            med = statistics.median(times[k])
            diff = max(float((x - y).abs().max()) for x, y in zip(fn(b), reference,
                                                                  strict=True))
            out.append((b, k, med * 1000, med / base, diff))
    return out


def table(rows: list[tuple]) -> str:
    lines = ["| rows | variant | ms per call (median) | / eager | max abs difference |",
             "|---|---|---|---|---|"]
    lines += [f"| {b} | {k} | {ms:.2f} | {ratio:.2f} | {diff:.1e} |"
              for b, k, ms, ratio, diff in rows]
    return "\n".join(lines)


class _Decode(torch.nn.Module):
    def __init__(self, net) -> None:
        super().__init__()
        self.net = net

    def forward(self, x, t, memory):
        return self.net.decode(x, t, memory)


def denoiser_variants() -> tuple[dict[str, Variant], float]:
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
    traced = frozen_trace(_Decode(net), inputs[5])
    t0 = time.perf_counter()
    compiled = torch.compile(net.decode, dynamic=True)
    with torch.no_grad():
        for b in ROWS:
            compiled(*inputs[b])
    compile_s = time.perf_counter() - t0

    def run(fn, mode=torch.no_grad):
        def call(b):
            with mode():
                return (fn(*inputs[b]),)
        return call

    return {"eager, no_grad (served before)": run(net.decode),
            "eager, inference_mode": run(net.decode, torch.inference_mode),
            "TorchScript (trace + freeze; served)": run(traced),
            "torch.compile (inductor)": run(compiled)}, compile_s


class _Geometry(torch.nn.Module):
    """What correct_many computes before the corrector, for the future frames."""

    def __init__(self) -> None:
        super().__init__()
        self.body = CapsuleBody()

    def forward(self, joints, scale, points, rot, trans):
        c = self.body.capsules(joints, scale)
        markers = self.body.markers(joints, capsules=c)
        wp = torch.einsum("btij,bpj->btpi", rot, points) + trans[:, :, None]
        return (markers, marker_object_distance(markers, wp),
                self.body.signed_distance(joints, wp, capsules=c))


def geometry_variants() -> tuple[dict[str, Variant], float]:
    past, pts = examples.in_process(default_data_root())["held"]
    g = torch.Generator().manual_seed(0)
    geo = _Geometry()
    inputs = {}
    for b in ROWS:  # 25 frames: the past's last frame held still, plus a little noise
        m = past.frame_slice(PAST - 1).repeat(b)
        joints = m.joints.expand(b, 25, -1, -1) + 0.01 * torch.randn(b, 25, 22, 3, generator=g)
        inputs[b] = (joints, geo.body.scale(joints), pts[:, :64].expand(b, -1, -1),
                     m.object_rotation.expand(b, 25, -1, -1),
                     m.object_translation.expand(b, 25, -1))
    traced = frozen_trace(geo, inputs[5])
    t0 = time.perf_counter()
    compiled = torch.compile(geo, dynamic=True)
    with torch.no_grad():
        for b in ROWS:
            compiled(*inputs[b])
    compile_s = time.perf_counter() - t0

    def run(fn):
        def call(b):
            with torch.no_grad():
                return fn(*inputs[b])
        return call

    return {"eager (served)": run(geo), "TorchScript (trace + freeze)": run(traced),
            "torch.compile (inductor)": run(compiled)}, compile_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    den, den_s = denoiser_variants()
    den_rows = compare(den, args.repeats)
    geo, geo_s = geometry_variants()
    geo_rows = compare(geo, args.repeats // 2)
    print(f"CPU trials, {stamp()}, torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads; "
          f"`python -m bench.cpu_trials --repeats {args.repeats}`\n")
    print(f"The denoiser step (shipped network; torch.compile took {den_s:.0f} s for the "
          f"three row counts):\n\n{table(den_rows)}\n")
    print(f"The correction's geometry at a hooked step (torch.compile took {geo_s:.0f} s):"
          f"\n\n{table(geo_rows)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
