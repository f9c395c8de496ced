"""Noise schedules as immutable data, and respacing to fewer steps.

A schedule holds, for each of its steps i, the original timestep t_i in [0, T) and
alpha_bar_i. The full cosine schedule (Nichol & Dhariwal 2021) has t_i = i. Respacing keeps a
subset of the original timesteps and derives new betas from their alpha_bar, so the forward
marginals q(x_t | x_0) at the kept steps are exactly the full schedule's (improved-diffusion
``respace.py``). A respaced schedule is a new object; nothing is mutated, so one model can
serve concurrent requests with different step counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

T_DEFAULT = 1000
COSINE_S = 0.008


@dataclass(frozen=True)
class Schedule:
    """timesteps (N,) original indices, increasing; alpha_bar (N,) float64, decreasing."""

    timesteps: torch.Tensor
    alpha_bar: torch.Tensor
    num_train_timesteps: int

    def __post_init__(self) -> None:
        assert self.timesteps.shape == self.alpha_bar.shape
        assert self.alpha_bar.dtype == torch.float64

    def __len__(self) -> int:
        return int(self.timesteps.shape[0])

    @property
    def alpha_bar_prev(self) -> torch.Tensor:
        return torch.cat([self.alpha_bar.new_ones(1), self.alpha_bar[:-1]])

    @property
    def betas(self) -> torch.Tensor:
        return 1 - self.alpha_bar / self.alpha_bar_prev

    def q_sample(self, x0: torch.Tensor, i: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(alpha_bar) x0 + sqrt(1 - alpha_bar) eps at step indices i (B,)."""
        ab = self.alpha_bar.to(x0.device)[i].to(x0.dtype).view(-1, *([1] * (x0.ndim - 1)))
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise


@lru_cache(maxsize=8)
def cosine(num_timesteps: int = T_DEFAULT, s: float = COSINE_S,
           max_beta: float = 0.999) -> Schedule:
    """The cosine schedule: alpha_bar(t) = f(t) / f(0), f(t) = cos^2(((t/T) + s)/(1 + s) pi/2)."""
    f = lambda t: math.cos((t / num_timesteps + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    betas = [min(1 - f(i + 1) / f(i), max_beta) for i in range(num_timesteps)]
    alpha_bar = torch.cumprod(1 - torch.tensor(betas, dtype=torch.float64), 0)
    return Schedule(torch.arange(num_timesteps), alpha_bar, num_timesteps)


@lru_cache(maxsize=64)
def respace(base: Schedule, steps: int) -> Schedule:
    """A new schedule on ``steps`` evenly spaced original timesteps (always keeping t = T-1)."""
    n = len(base)
    if not 1 <= steps <= n:
        raise ValueError(f"steps must be in [1, {n}], got {steps}")
    if steps == n:
        return base
    kept = torch.unique(torch.round(torch.linspace(0, n - 1, steps)).long()) if steps > 1 \
        else torch.tensor([n - 1])
    return Schedule(base.timesteps[kept], base.alpha_bar[kept], base.num_train_timesteps)
