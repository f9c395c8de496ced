"""``python -m model bench``: the cost of one 25-frame window, and of real requests.

For each network config (``shipped``: the config of ``checkpoints/diffusion.pt``; untrained
weights: the cost does not depend on their values) and each step count: seconds per window
at batch 1 and 8, the share of time in the encoder, the decoder and the rest of the sampler,
the same window with the encoder recomputed at every step (as a ratio), and the peak
resident memory of a fresh process running that config.

Then what users send, in this process (``--real-only``: only this): the shipped checkpoints
as the service runs them (TorchScript), the OMOMO pasts of ``model.data.examples`` (the box
held, and not), the box's mesh-derived points, 100 frames, 50 steps; without correction, with
it, and with it at 5 samples, the calls interleaved; medians and the issue-10 ratios.
"""

from __future__ import annotations

import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from model.diffusion import sampling
from model.diffusion.schedule import cosine, respace
from model.hoi import FEATURE_DIMS, FUTURE, PAST
from model.nets.denoiser import CONFIGS, Condition, DenoiserConfig, InteractionDenoiser

STEPS = (1000, 100, 50, 20)
BATCHES = (1, 8)
SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "diffusion.pt"


def network_config(name: str) -> DenoiserConfig:
    """A named config, or ``shipped``: the one the shipped checkpoint was trained with (its
    named config with the training command's overrides)."""
    if name == "shipped":
        return DenoiserConfig(**torch.load(SHIPPED, map_location="cpu",
                                           weights_only=False)["config"])
    return CONFIGS[name]


class _Timed:
    """Wraps a denoiser and adds up the time spent in encode and in decode."""

    def __init__(self, net: InteractionDenoiser) -> None:
        self.net, self.enc, self.dec = net, 0.0, 0.0

    def encode(self, cond):
        t = time.perf_counter()
        out = self.net.encode(cond)
        self.enc += time.perf_counter() - t
        return out

    def decode(self, x, t, memory):
        s = time.perf_counter()
        out = self.net.decode(x, t, memory)
        self.dec += time.perf_counter() - s
        return out


@torch.no_grad()
def time_window(net: InteractionDenoiser, steps: int, batch: int, repeats: int,
                cache_encoder: bool = True) -> dict[str, float]:
    cond = Condition(torch.randn(batch, PAST, FEATURE_DIMS), torch.randn(batch, 256, 3))
    schedule = respace(cosine(), steps)
    timed = _Timed(net)
    sampling.sample(timed, schedule, cond, (batch, PAST + FUTURE, FEATURE_DIMS),
                    torch.Generator().manual_seed(0), cache_encoder=cache_encoder)  # warm-up
    timed.enc = timed.dec = 0.0
    t0 = time.perf_counter()
    for r in range(repeats):
        sampling.sample(timed, schedule, cond, (batch, PAST + FUTURE, FEATURE_DIMS),
                        torch.Generator().manual_seed(r), cache_encoder=cache_encoder)
    total = (time.perf_counter() - t0) / repeats
    return {"seconds": total, "encoder": timed.enc / repeats / total,
            "decoder": timed.dec / repeats / total}


def _peak_rss_mb(config: str) -> float:
    """Peak RSS of a fresh process that builds the config and samples one 50-step window."""
    code = (
        "import resource, torch\n"
        "from model.tasks.bench import network_config, time_window\n"
        "from model.nets.denoiser import InteractionDenoiser\n"
        f"net = InteractionDenoiser(network_config({config!r})).eval()\n"
        "time_window(net, 50, 8, 1)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def run(configs: list[str], repeats: int) -> list[dict]:
    rows = []
    for name in configs:
        net = InteractionDenoiser(network_config(name)).eval()
        params = sum(p.numel() for p in net.parameters()) / 1e6
        peak = _peak_rss_mb(name)
        for steps in STEPS:
            reps = 1 if steps >= 1000 and name == "paper" else repeats
            for batch in BATCHES:
                r = time_window(net, steps, batch, reps)
                no_cache = time_window(net, steps, batch, 1, cache_encoder=False) \
                    if steps <= 100 else None
                rows.append({"config": name, "params_m": params, "steps": steps, "batch": batch,
                             **r, "recompute_ratio": (no_cache["seconds"] / r["seconds"])
                             if no_cache else float("nan"), "peak_rss_mb": peak})
    return rows


@torch.no_grad()
def time_correction(repeats: int) -> list[dict]:
    """The corrector's cost per 25-frame window: one hook call (markers, gate, predictor,
    reference, blend) times the 11 scheduled corrections, gate forced open."""
    from model.correction import CorrectionHook, Corrector, scheduled_steps
    from model.data import procedural
    from model.hoi import Motion, canonical_window
    from model.nets.stgnn import CorrectorConfig, InteractionPredictor
    from model.predictor import Normalizer

    m = Motion.from_sequences([procedural.carry(frames=PAST + FUTURE)])
    m = canonical_window(m)
    norm = Normalizer.fit(m.to_features())
    corr = Corrector(InteractionPredictor(CorrectorConfig()))
    rows = []
    for batch in BATCHES:
        mb = m.repeat(batch)
        pts = torch.randn(batch, 64, 3) * 0.15
        steps = scheduled_steps(cosine())
        hook = CorrectionHook(corr, norm, mb.frame_slice(0, PAST), pts, steps, gate=False)
        x0 = norm.normalize(mb.to_features())
        info = sampling.StepInfo(0, 0, 1000)
        hook(x0, info)
        t0 = time.perf_counter()
        for _ in range(repeats):
            hook(x0, info)
        per_call = (time.perf_counter() - t0) / repeats
        rows.append({"batch": batch, "per_call": per_call, "per_window": per_call * len(steps)})
    return rows


def format_rows(rows: list[dict]) -> str:
    lines = ["| config | params (M) | steps | batch | s / window | encoder | decoder | rest | "
             "encoder every step (x) | peak RSS (MB) |", "|---" * 10 + "|"]
    for r in rows:
        rest = 1 - r["encoder"] - r["decoder"]
        lines.append(f"| {r['config']} | {r['params_m']:.2f} | {r['steps']} | {r['batch']} | "
                     f"{r['seconds']:.3f} | {r['encoder']:.1%} | {r['decoder']:.1%} | "
                     f"{rest:.1%} | {r['recompute_ratio']:.2f} | {r['peak_rss_mb']:.0f} |")
    return "\n".join(lines)


@torch.no_grad()
def time_real_requests(data: Path, repeats: int) -> list[tuple[str, float, float, float]]:
    """(past, seconds without correction, with, with at 5 samples) medians, interleaved."""
    from model.correction import CorrectionMode, Corrector
    from model.data import examples
    from model.predictor import Predictor

    root = Path(__file__).resolve().parents[2] / "checkpoints"
    pred = Predictor.load(root / "diffusion.pt", traced=True)
    mode = CorrectionMode(Corrector.load(root / "corrector.pt", traced=True))
    kinds = {"without correction": (1, None), "with correction": (1, mode),
             "with correction, 5 samples": (5, mode)}
    out = []
    for name, (past, pts) in examples.in_process(data).items():
        times: dict[str, list[float]] = {k: [] for k in kinds}
        for r in range(repeats + 1):
            for k in (list(kinds) if r % 2 == 0 else list(kinds)[::-1]):
                samples, correction = kinds[k]
                t0 = time.perf_counter()
                list(pred.rollout(past, pts, 100, samples=samples, seed=r,
                                  correction=correction))
                if r > 0:  # the first round warms up
                    times[k].append(time.perf_counter() - t0)
        out.append((name, *(statistics.median(times[k]) for k in kinds)))
    return out


def main(args) -> None:
    if not args.real_only:
        configs(args)
    from model.data import default_data_root

    rows = time_real_requests(args.data or default_data_root(), max(args.repeats, 3))
    print(f"\nreal requests ({time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, "
          f"{torch.get_num_threads()} torch threads): 100 frames, 50 steps, TorchScript")
    print("| past | no correction (s) | correction (s) | 5 samples (s) | correction / none | "
          "5 samples / 1 |")
    print("|---|---|---|---|---|---|")
    for name, none, corr, five in rows:
        print(f"| {name} | {none:.3f} | {corr:.3f} | {five:.3f} | {corr / none:.2f}x | "
              f"{five / corr:.2f}x |")


def configs(args) -> None:
    rows = run(args.configs, args.repeats)
    print(f"machine: {platform.processor() or platform.machine()}, "
          f"{torch.get_num_threads()} torch threads, torch {torch.__version__}")
    print(format_rows(rows))
    corr = time_correction(args.repeats * 3)
    print("\n| corrector | batch | s / correction | s / window (11 corrections) |")
    print("|---|---|---|---|")
    for r in corr:
        print(f"| default | {r['batch']} | {r['per_call']:.4f} | {r['per_window']:.3f} |")
    print(json.dumps(rows), file=sys.stderr)
