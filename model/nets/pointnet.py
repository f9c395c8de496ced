"""PointNet (Qi et al. 2017) shape encoder: a shared per-point MLP and a max pool."""

from __future__ import annotations

import torch
from torch import nn


class PointNet(nn.Module):
    """(B, P, 3) object-frame points -> (B, width) shape embedding."""

    def __init__(self, width: int, hidden: int = 128) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(3, 64), nn.GELU(), nn.Linear(64, hidden), nn.GELU(),
                                 nn.Linear(hidden, hidden))
        self.out = nn.Linear(hidden, width)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        assert points.ndim == 3 and points.shape[-1] == 3, points.shape
        return self.out(self.mlp(points).max(dim=1).values)
