"""Guidance's energy and its gradient (one Gauss-Newton iteration's work), as served
(``model.guidance.energy``: only the points that count measured with autograd) against its
definition (``energy_by_definition``: every frame and point, every capsule; the served
energy before session 15).

    python -m bench.guidance_energy [--repeats 30]

On real frames: the 25 frames after the held past of ``sub8_largebox_000``
(``model.data.examples``), the box registered from its mesh as the service derives it (a
64^3 SDF grid; the energy sees 64 of its surface points, as the hook does), the served
weights, margin and reach, the hand holding; 1, 5 and 16 rows (the rows of concurrent
windows guided together), each row's frames moved by a few millimetres of seeded noise so
that rows differ. The ways' calls alternate within each repeat (``bench.cpu_trials.compare``);
the difference is the largest absolute one from the first way's, over the energy (m^2) and
its gradient.
"""

from __future__ import annotations

import argparse

import torch

from bench.cpu_trials import ROWS, Variant, compare, table
from bench.output import stamp
from model.body import CapsuleBody
from model.data import default_data_root, examples
from model.guidance import GuidanceConfig, energy, energy_by_definition
from model.hoi import FEATURE_DIMS, FUTURE, Motion


def variants(frames: Motion, points: torch.Tensor, sdf) -> dict[str, Variant]:
    body, c = CapsuleBody(), GuidanceConfig()
    g = torch.Generator().manual_seed(0)
    inputs = {b: (frames.to_features().repeat(b, 1, 1)
                  + 0.003 * torch.randn(b, FUTURE, FEATURE_DIMS, generator=g),
                  points.expand(b, -1, -1), torch.ones(b)) for b in ROWS}

    def run(fn):
        def call(b):
            feats, pts, holding = inputs[b]
            x = feats.clone().requires_grad_(True)
            e = fn(body, Motion.from_features(x), pts, sdf, holding, c.weights, None, c.gap,
                   c.margin, c.reach)
            (grad,) = torch.autograd.grad(e.sum(), x)
            return e.detach(), grad
        return call

    return {"every point (definition, before)": run(energy_by_definition),
            "the points that count (served)": run(energy)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    data = default_data_root()
    points, sdf = examples.box_geometry(data)
    points = points[:, :64]
    frames = examples.futures(data)["held"]
    print(f"Guidance's energy and gradient, {stamp()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; `python -m bench.guidance_energy --repeats "
          f"{args.repeats}`\n")
    rows = compare(variants(frames, points, sdf), args.repeats)
    print(table(rows).replace("/ eager", "/ definition"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
