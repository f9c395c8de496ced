"""The orthonormal DCT-II over time and its inverse, truncated to K coefficients."""

from __future__ import annotations

import math
from functools import lru_cache

import torch


@lru_cache(maxsize=8)
def dct_matrix(n: int) -> torch.Tensor:
    """(n, n) orthonormal DCT-II: row k is basis k; its transpose is the inverse."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None]
    m = torch.cos(math.pi * (i + 0.5) * k / n) * math.sqrt(2.0 / n)
    m[0] /= math.sqrt(2.0)
    return m.float()


def dct(x: torch.Tensor, k: int) -> torch.Tensor:
    """(..., T, C) -> (..., K, C): the first K coefficients over the time axis."""
    return dct_matrix(x.shape[-2]).to(x)[:k] @ x


def idct(c: torch.Tensor, n: int) -> torch.Tensor:
    """(..., K, C) -> (..., T=n, C): back to time from the first K coefficients."""
    return dct_matrix(n).to(c)[: c.shape[-2]].T @ c
