"""A window's plausibility diagnostics (``model.geometry.plausibility``), measured against
only the capsules near the object (served) and against every capsule (before session 14).

    python -m bench.plausibility [--repeats 100]

On real frames: 25 frames of ``sub8_largebox_000`` while the box is carried and 25 in which
nobody touches it (``model.data.examples``), the box registered from its mesh as the service
derives it (2,048 surface points, a 64^3 SDF grid), for 1, 5 and 16 samples (the rows of one
window). The two ways' calls alternate within each repeat (``bench.cpu_trials.compare``),
and each answer is compared with the first way's (the largest absolute difference, m or
share).
"""

from __future__ import annotations

import argparse

import torch

from bench.cpu_trials import ROWS, Variant, compare, table
from bench.output import stamp
from model.body import BONE, HAND_MARKERS, CapsuleBody, capsule_sdf, surface_capsule
from model.data import default_data_root, examples
from model.geometry import (
    HAND_CAPSULES,
    foot_skating,
    ground_penetration,
    marker_object_distance,
    object_points_world,
    plausibility,
)
from model.hoi import FPS, Motion
from model.objects import SDFGrid

CONTACT = 0.05


def every_capsule(body: CapsuleBody, m: Motion, points: torch.Tensor, sdf: SDFGrid
                  ) -> tuple[torch.Tensor, ...]:
    """The measures as computed before: every capsule's surface points in the object's grid,
    every object point against every capsule."""
    c = body.capsules(m.joints)
    world = object_points_world(m, points)
    pts = body.surface_grid(m.joints, capsules=c)
    local = torch.einsum("btji,btnj->btni", m.object_rotation,
                         pts - m.object_translation[:, :, None])
    d = sdf.query(local)
    hands = torch.isin(surface_capsule(), torch.tensor([BONE[n] for n in HAND_CAPSULES]))
    od = capsule_sdf(c, world)
    hand = list(HAND_MARKERS)
    near = marker_object_distance(body.markers(m.joints, capsules=c, only=hand), world)
    frames = (near < CONTACT).sum(1)
    marker = torch.where(frames.amax(-1) > 0, torch.tensor(hand)[frames.argmax(-1)], -1)
    return ((-d).clamp(min=0).amax(-1).amax(-1), (d[..., hands] < 0).float().mean(-1).mean(-1),
            (-od).clamp(min=0).amax(-1).amax(-1), (od < 0).float().mean(-1).mean(-1),
            ground_penetration(body, m, capsules=c).amax(-1), marker.float(),
            foot_skating(m, FPS))


def served(body: CapsuleBody, m: Motion, points: torch.Tensor, sdf: SDFGrid
           ) -> tuple[torch.Tensor, ...]:
    p = plausibility(body, m, points, sdf, CONTACT)
    return (p.body_depth, p.hand_inside, p.object_depth, p.object_inside, p.ground,
            p.contact_marker.float(), p.foot_skating)


def variants(frames: Motion, points: torch.Tensor, sdf: SDFGrid) -> dict[str, Variant]:
    body = CapsuleBody()
    inputs = {b: (frames.repeat(b), points.expand(b, -1, -1)) for b in ROWS}

    def run(fn):
        def call(b):
            with torch.no_grad():
                return fn(body, *inputs[b], sdf)
        return call

    return {"every capsule (before)": run(every_capsule), "near capsules only (served)":
            run(served)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=100)
    args = ap.parse_args()
    data = default_data_root()
    points, sdf = examples.box_geometry(data)
    print(f"Plausibility diagnostics, {stamp()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; `python -m bench.plausibility --repeats "
          f"{args.repeats}`")
    for name, frames in examples.futures(data).items():
        rows = compare(variants(frames, points, sdf), args.repeats)
        print(f"\n25 frames after the {name} past (box from its mesh: 2,048 points):\n")
        print(table(rows).replace("/ eager", "/ every capsule"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
