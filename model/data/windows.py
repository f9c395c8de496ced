"""Windows of H + F frames over sequences, the split by sequence, and augmentations.

The split (``split_by_sequence``) is by whole sequence, never by window, so no val frame is
seen in training: per object, sequences sorted by name, every sixth starting at the second
(positions 1, 7, 13, ...) is val, the rest train. On the shared OMOMO folder that is 9 val
and 36 train sequences, every object in both. The OMOMO sequences held back for final
evaluation are not in the shared folder at all.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import torch

from model import rotations
from model.hoi import SMPL_MIRROR, WINDOW, Motion, Sequence

MIRROR = torch.diag(torch.tensor([1.0, -1.0, 1.0]))  # reflect y


def split_by_sequence(names: list[str], objects: list[str]) -> dict[str, list[str]]:
    """Sequence names -> {"train": [...], "val": [...]} (see module doc)."""
    by_object: dict[str, list[str]] = defaultdict(list)
    for n, o in zip(names, objects, strict=True):
        by_object[o].append(n)
    out: dict[str, list[str]] = {"train": [], "val": []}
    for o in sorted(by_object):
        for i, n in enumerate(sorted(by_object[o])):
            out["val" if i % 6 == 1 else "train"].append(n)
    return {k: sorted(v) for k, v in out.items()}


def split_of(seqs: list[Sequence]) -> dict[str, list[str]]:
    """``split_by_sequence`` of loaded sequences."""
    return split_by_sequence([s.name for s in seqs], [s.object_name for s in seqs])


def rotate_z(m: Motion, angle: torch.Tensor) -> Motion:
    """Rotate every window (B,) about the world z axis through the origin."""
    r = rotations.rot_z(angle)  # (B, 3, 3)
    return Motion(torch.einsum("bij,btkj->btki", r, m.joints),
                  torch.einsum("bij,btjk->btik", r, m.object_rotation),
                  torch.einsum("bij,btj->bti", r, m.object_translation))


def mirror(m: Motion, points: torch.Tensor) -> tuple[Motion, torch.Tensor]:
    """Left-right mirror (reflect y, swap left and right joints) of motions and object points.

    The object is reflected too, so it stays where the hands hold it: its points become
    M p and its rotation M R M (M the reflection), a proper rotation again.
    """
    mm = MIRROR.to(m.joints)
    joints = (m.joints @ mm)[:, :, list(SMPL_MIRROR)]
    rot = mm @ m.object_rotation @ mm
    return Motion(joints, rot, m.object_translation @ mm), points @ mm


@dataclass(frozen=True)
class WindowSet:
    """All windows of a set of sequences, in the world frame.

    motion: (N, WINDOW) frames; object_index (N,) into ``object_names``; contact (N, WINDOW).
    """

    motion: Motion
    object_index: torch.Tensor
    contact: torch.Tensor
    object_names: tuple[str, ...]
    sequence_index: torch.Tensor
    sequence_names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.object_index.shape[0])

    def subset(self, idx: torch.Tensor) -> WindowSet:
        m = self.motion
        return WindowSet(Motion(m.joints[idx], m.object_rotation[idx], m.object_translation[idx]),
                         self.object_index[idx], self.contact[idx], self.object_names,
                         self.sequence_index[idx], self.sequence_names)


def make_windows(seqs: list[Sequence], stride: int = 1, length: int = WINDOW,
                 lead: int = 0) -> WindowSet:
    """Every window of ``length`` frames, starting every ``stride`` frames; with ``lead``,
    each also carries the ``lead`` frames before its start (``lead + length`` frames), NaN
    where they fall before the recording's first frame (not in contact)."""
    objects = tuple(sorted({s.object_name for s in seqs}))
    parts, obj, contact, seq_idx = [], [], [], []
    for k, s in enumerate(seqs):
        if len(s) < length:
            continue
        starts = range(lead, len(s) + lead - length + 1, stride)
        m = Motion.from_sequences([s])
        if lead:  # the lead frames before the recording's start: NaN
            m = Motion.concat([Motion(torch.full((1, lead, *m.joints.shape[2:]), torch.nan),
                                      torch.full((1, lead, 3, 3), torch.nan),
                                      torch.full((1, lead, 3), torch.nan)), m], 1)
        idx = torch.stack([torch.arange(st - lead, st + length) for st in starts])
        parts.append(Motion(m.joints[0][idx], m.object_rotation[0][idx],
                            m.object_translation[0][idx]))
        c = s.contact if s.contact is not None else torch.zeros(len(s), dtype=torch.bool)
        contact.append(torch.cat([torch.zeros(lead, dtype=torch.bool), c])[idx])
        obj.append(torch.full((len(idx),), objects.index(s.object_name)))
        seq_idx.append(torch.full((len(idx),), k))
    motion = Motion(torch.cat([p.joints for p in parts]),
                    torch.cat([p.object_rotation for p in parts]),
                    torch.cat([p.object_translation for p in parts]))
    return WindowSet(motion, torch.cat(obj), torch.cat(contact), objects,
                     torch.cat(seq_idx), tuple(s.name for s in seqs))
