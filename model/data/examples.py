"""What users send, from the shared OMOMO data: the benchmarks' real requests.

The take ``sub8_largebox_000`` (a person carrying the large box), with two pasts of H frames:
one ending mid-way through the frames in which the box is held, one ending at the first frame
in which nobody touches it; and the box's surface points derived from its mesh as the
service derives a registered object's.
"""

from __future__ import annotations

from pathlib import Path

import torch

from model.data import omomo
from model.hoi import FUTURE, PAST, Motion, Sequence
from model.objects import ObjectAsset, SDFGrid, sdf_grid, surface_points

TAKE = "sub8_largebox_000"
OBJECT = "largebox"


def mesh_path(data: Path) -> Path:
    return data / "omomo" / "objects" / OBJECT / f"{OBJECT}.obj"


def _take_and_cuts(data: Path) -> tuple[Sequence, dict[str, int]]:
    """The take, and the frame each past ends before."""
    seq = omomo.load_sequence(data / "omomo" / "sequences" / f"{TAKE}.pt")
    assert seq.contact is not None
    held = int(seq.contact.float().nonzero()[len(seq.contact.nonzero()) // 2])
    free = max(int((~seq.contact).float().nonzero()[0]), PAST)
    return seq, {"held": held, "not held": free}


def pasts(data: Path) -> dict[str, Sequence]:
    """{"held": ..., "not held": ...}: the two H-frame pasts of the take."""
    seq, cuts = _take_and_cuts(data)
    return {name: seq.slice(cut - PAST, cut) for name, cut in cuts.items()}


def futures(data: Path) -> dict[str, Motion]:
    """The F recorded frames that follow each past, as (1, F) motions (what the benchmarks
    of a window's geometry measure)."""
    seq, cuts = _take_and_cuts(data)
    return {name: Motion.from_sequences([seq.slice(cut, cut + FUTURE)])
            for name, cut in cuts.items()}


def past_json(s: Sequence) -> dict[str, list]:
    """A past as the HTTP API takes it."""
    return {"joints": s.joints.tolist(), "object_rotation": s.object_rotation.tolist(),
            "object_translation": s.object_translation.tolist()}


def in_process(data: Path) -> dict[str, tuple[Motion, torch.Tensor]]:
    """Each past as a (1, H) Motion with the box's mesh-derived points (1, P, 3)."""
    pts = torch.from_numpy(surface_points(ObjectAsset.from_file(mesh_path(data))).points)[None]
    return {name: (Motion.from_sequences([s]), pts) for name, s in pasts(data).items()}


def box_geometry(data: Path, points: int = 2048, resolution: int = 64
                 ) -> tuple[torch.Tensor, SDFGrid]:
    """The box's surface points (1, P, 3, float32) and SDF grid, derived from its mesh as the
    service derives a registered object's (its defaults: 2,048 points, a 64^3 grid)."""
    asset = ObjectAsset.from_file(mesh_path(data))
    return (torch.from_numpy(surface_points(asset, points).points).float()[None],
            sdf_grid(asset, resolution))
