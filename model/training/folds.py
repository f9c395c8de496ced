"""Folds for cross-validation: by whole sequence, blocked in recording order.

For each object its sequences are sorted by name (the take index is the recording order) and
cut into ``k`` contiguous runs; fold i holds run i of every object, so the last fold holds the
last-recorded takes of every object and no fold's takes are interleaved with its training
takes. Every sequence is in exactly one fold. A single held-out split (the old
``split_by_sequence``) took takes 1, 7, 13... whose neighbours in recording order were in
training, which overstated generalisation.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np


def blocked_folds(names: list[str], objects: list[str], k: int) -> list[list[str]]:
    """Sequence names -> k lists of held-out names (see module doc); each sorted."""
    if k < 2:
        raise ValueError(f"need at least 2 folds, got {k}")
    by_object: dict[str, list[str]] = defaultdict(list)
    for n, o in zip(names, objects, strict=True):
        by_object[o].append(n)
    folds: list[list[str]] = [[] for _ in range(k)]
    for o in sorted(by_object):
        takes = sorted(by_object[o])
        if len(takes) < k:
            raise ValueError(f"object {o!r} has {len(takes)} sequences, fewer than {k} folds")
        for i, run in enumerate(np.array_split(np.array(takes), k)):
            folds[i].extend(str(n) for n in run)
    return [sorted(f) for f in folds]


def fold_split(names: list[str], objects: list[str], k: int, fold: int
               ) -> dict[str, list[str]]:
    """{"train": ..., "val": ...} for one fold: val is fold ``fold``, train all the others."""
    folds = blocked_folds(names, objects, k)
    if not 0 <= fold < k:
        raise ValueError(f"fold must be in [0, {k}), got {fold}")
    val = set(folds[fold])
    return {"train": sorted(n for n in names if n not in val), "val": sorted(val)}
