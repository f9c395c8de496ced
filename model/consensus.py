"""The consensus forecast among S samples: the medoid, the sample closest on average to the
others, so a caller who wants one answer gets the most typical one, not sample 0."""

from __future__ import annotations

import torch

from model.hoi import Motion


def sample_distances(m: Motion) -> torch.Tensor:
    """(S, F) samples of one forecast -> (S, S) mean distance (m) between every two samples:
    over frames, of the 22 joints and the object's position together."""
    s = m.joints.shape[0]
    pts = torch.cat([m.joints, m.object_translation[:, :, None]], 2).reshape(s, -1, 3)
    return (pts[:, None] - pts[None]).norm(dim=-1).mean(-1)  # (S, S)


def medoid(m: Motion) -> int:
    """Index of the sample whose summed distance to all others is smallest (ties: lowest)."""
    return int(sample_distances(m).sum(1).argmin())
