"""What the diffusion model diffuses: the window's canonical features, or their residual over
a reference extrapolation of the past.

``residual`` (the default for new models): y = (x - ref(past)) / std, where ref repeats the H
past frames and continues the last frame-to-frame feature velocity with a damping d per frame
(ref[H-1+k] = x[H-1] + v * (d + d^2 + ... + d^k), one d for the human, one for the
object), so that a still person, or one who slows
down, is the easy case: the network adds only what the extrapolation misses (the trick of
motion forecasting since Mao et al., ICCV 2019, which pads with the last pose). ``absolute``
(the first shipped model): y = (x - mean) / std per feature. Shape letters: B batch, T frames
(H + F), H past frames, D features per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from model.hoi import HUMAN_DIMS

KINDS = ("absolute", "residual")


@dataclass(frozen=True)
class Target:
    """The map between canonical window features x (B, T, D) and the diffused y (B, T, D).

    mean, std: (D,) statistics of what is normalised (the features for ``absolute``; the
    future frames' residuals for ``residual``, whose mean is kept at zero so that the known
    past maps to exactly zero). damping: d of the reference for the human's features,
    object_damping: for the object's (``residual`` only; objects keep moving longer).
    """

    kind: str
    mean: torch.Tensor
    std: torch.Tensor
    damping: float = 0.0
    object_damping: float = 0.0

    def __post_init__(self) -> None:
        assert self.kind in KINDS, self.kind
        assert self.mean.shape == self.std.shape and self.mean.ndim == 1, self.mean.shape

    def reference(self, past: torch.Tensor, frames: int) -> torch.Tensor:
        """past (B, H, D) -> (B, frames, D): the past, then the damped constant velocity."""
        b, h, d = past.shape
        if self.kind == "absolute":
            return torch.zeros(b, frames, d, dtype=past.dtype, device=past.device)
        k = torch.arange(1, frames - h + 1, dtype=past.dtype, device=past.device)[:, None]
        damping = torch.full((d,), self.damping, dtype=past.dtype, device=past.device)
        damping[HUMAN_DIMS:] = self.object_damping
        reach = torch.cumsum(damping ** k, 0)  # (F, D)
        v = past[:, -1] - past[:, -2]  # (B, D)
        future = past[:, -1:] + reach[None] * v[:, None]
        return torch.cat([past, future], 1)

    def encode(self, x: torch.Tensor, past: torch.Tensor) -> torch.Tensor:
        """x (B, T, D) features with past (B, H, D) -> y (B, T, D)."""
        return (x - self.reference(past, x.shape[1]) - self.mean) / self.std

    def decode(self, y: torch.Tensor, past: torch.Tensor) -> torch.Tensor:
        """The exact inverse of ``encode``."""
        return y * self.std + self.mean + self.reference(past, y.shape[1])

    def bind(self, past: torch.Tensor) -> BoundTarget:
        """The map for these pasts (B, H, D), as a normaliser of (B, T, D) features."""
        return BoundTarget(self, past)

    @staticmethod
    def fit(kind: str, windows: torch.Tensor, past: int, damping: float = 0.0,
            object_damping: float = 0.0) -> Target:
        """Statistics from training windows (N, T, D) whose first ``past`` frames are known."""
        if kind == "absolute":
            flat = windows.reshape(-1, windows.shape[-1])
            return Target(kind, flat.mean(0), flat.std(0).clamp_min(1e-3))
        probe = Target(kind, torch.zeros(windows.shape[-1]), torch.ones(windows.shape[-1]),
                       damping, object_damping)
        r = probe.encode(windows, windows[:, :past])[:, past:]
        flat = r.reshape(-1, r.shape[-1])
        return Target(kind, torch.zeros_like(flat[0]), flat.std(0).clamp_min(1e-3), damping,
                      object_damping)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "mean": self.mean, "std": self.std, "damping": self.damping,
                "object_damping": self.object_damping}

    @staticmethod
    def from_dict(d: dict) -> Target:
        return Target(d["kind"], d["mean"], d["std"], float(d.get("damping", 0.0)),
                      float(d.get("object_damping", 0.0)))


@dataclass(frozen=True)
class BoundTarget:
    """A Target bound to B pasts: ``normalize`` is x -> y, ``denormalize`` is y -> x."""

    target: Target
    past: torch.Tensor  # (B, H, D) canonical past features

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self._reference(x.shape[1]) - self.target.mean) / self.target.std

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.target.std + self.target.mean + self._reference(y.shape[1])

    def _reference(self, frames: int) -> torch.Tensor:
        """The past's reference over ``frames`` frames, computed once per length (a hook
        maps x0 back and forth at many steps of one window)."""
        cache = self.__dict__.setdefault("_references", {})  # frozen: not via setattr
        if frames not in cache:
            cache[frames] = self.target.reference(self.past, frames)
        return cache[frames]
