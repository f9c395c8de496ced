"""The consensus forecast among S samples: the medoid, the sample closest on average to the
others, so a caller who wants one answer gets the most typical one, not sample 0."""

from __future__ import annotations

import roma
import torch

from model.hoi import Motion


def sample_distances(m: Motion, samples: int | None = None) -> torch.Tensor:
    """(B*S, F) samples, element-major (S of each of B forecasts; all one forecast when
    ``samples`` is None) -> (B, S, S) mean distance (m) between every two samples of a
    forecast: over frames, of the 22 joints and the object's position together."""
    n = m.joints.shape[0]
    s = n if samples is None else samples
    pts = torch.cat([m.joints, m.object_translation[:, :, None]], 2).reshape(n // s, s, -1, 3)
    return (pts[:, :, None] - pts[:, None]).norm(dim=-1).mean(-1)  # (B, S, S)


def medoids(m: Motion, samples: int) -> torch.Tensor:
    """(B*S, F) element-major samples -> (B,) each forecast's medoid (ties: lowest)."""
    return sample_distances(m, samples).sum(2).argmin(1)


def medoid(m: Motion) -> int:
    """Index of the sample whose summed distance to all others is smallest (ties: lowest)."""
    return int(medoids(m, m.joints.shape[0])[0])


def sample_means(m: Motion, samples: int) -> Motion:
    """(B*S, F) element-major samples -> (B, F) their average: the mean of each joint's and
    of the object's positions, and the rotation nearest the mean of the object's rotation
    matrices (``roma.special_procrustes``). Not a sample the model drew: its motion is the
    samples' blur (a candidate point forecast, measured by ``model evaluate``)."""
    b = m.joints.shape[0] // samples
    mean = lambda x: x.reshape(b, samples, *x.shape[1:]).mean(1)  # noqa: E731
    return Motion(mean(m.joints), roma.special_procrustes(mean(m.object_rotation)),
                  mean(m.object_translation))
