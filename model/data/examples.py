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
from model.hoi import PAST, Motion, Sequence
from model.objects import ObjectAsset, surface_points

TAKE = "sub8_largebox_000"
OBJECT = "largebox"


def mesh_path(data: Path) -> Path:
    return data / "omomo" / "objects" / OBJECT / f"{OBJECT}.obj"


def pasts(data: Path) -> dict[str, Sequence]:
    """{"held": ..., "not held": ...}: the two H-frame pasts of the take."""
    seq = omomo.load_sequence(data / "omomo" / "sequences" / f"{TAKE}.pt")
    assert seq.contact is not None
    held = int(seq.contact.float().nonzero()[len(seq.contact.nonzero()) // 2])
    free = max(int((~seq.contact).float().nonzero()[0]), PAST)
    return {"held": seq.slice(held - PAST, held), "not held": seq.slice(free - PAST, free)}


def past_json(s: Sequence) -> dict[str, list]:
    """A past as the HTTP API takes it."""
    return {"joints": s.joints.tolist(), "object_rotation": s.object_rotation.tolist(),
            "object_translation": s.object_translation.tolist()}


def in_process(data: Path) -> dict[str, tuple[Motion, torch.Tensor]]:
    """Each past as a (1, H) Motion with the box's mesh-derived points (1, P, 3)."""
    pts = torch.from_numpy(surface_points(ObjectAsset.from_file(mesh_path(data))).points)[None]
    return {name: (Motion.from_sequences([s]), pts) for name, s in pasts(data).items()}
