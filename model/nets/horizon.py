"""A direct long-horizon forecaster: the whole future in one pass, no rollout.

The diffusion model forecasts 25 frames at a time and rolls out, each window reading the last
forecast frames as its past; at 100 frames that compounds (``docs/generalisation.md``, "A
direct 100-frame forecast"). This network maps the canonical past (H frames, the features of
``model.hoi.Motion.to_features``) to ``frames`` future frames at once, as a residual over the
last past frame (zero velocity) in a truncated DCT basis over time (the smooth-trajectory
trick of Mao et al., ICCV 2019, and siMLPe, Guo et al., WACV 2023, whose MLP this follows).
Its output layer starts at zero, so an untrained network forecasts zero velocity exactly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from model.hoi import (
    FEATURE_DIMS,
    PAST,
    Motion,
    blend,
    canonical_frame,
    from_canonical,
    to_canonical,
)
from model.nets.dct import dct_matrix


@dataclass(frozen=True)
class HorizonConfig:
    frames: int = 100  # the future it forecasts
    width: int = 256
    blocks: int = 3
    coefficients: int = 10  # DCT coefficients over the future's frames
    dropout: float = 0.3


class ResidualBlock(nn.Module):
    def __init__(self, width: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.ff = nn.Sequential(nn.Linear(width, 2 * width), nn.GELU(), nn.Dropout(dropout),
                                nn.Linear(2 * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ff(self.norm(x))


class HorizonRegressor(nn.Module):
    """(B, H, D) canonical past features -> (B, frames, D) canonical future features."""

    # The past's motion relative to its last frame is centimetres; this brings it to ~1.
    MOTION_SCALE = 10.0

    def __init__(self, config: HorizonConfig | None = None) -> None:
        super().__init__()
        c = self.config = config or HorizonConfig()
        self.inp = nn.Linear(PAST * FEATURE_DIMS + FEATURE_DIMS, c.width)
        self.blocks = nn.Sequential(*[ResidualBlock(c.width, c.dropout) for _ in range(c.blocks)])
        head = nn.Linear(c.width, c.coefficients * FEATURE_DIMS)
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
        self.out = nn.Sequential(nn.LayerNorm(c.width), head)
        self.register_buffer("basis", dct_matrix(c.frames)[:c.coefficients].T.clone(),
                             persistent=False)  # (frames, K): the inverse DCT
        self.meta: dict = {}  # a loaded checkpoint's training record (``load``)

    def forward(self, past: torch.Tensor) -> torch.Tensor:
        assert past.shape[1:] == (PAST, FEATURE_DIMS), past.shape
        last = past[:, -1:]
        x = torch.cat([(past - last).flatten(1) * self.MOTION_SCALE, last.flatten(1)], 1)
        coef = self.out(self.blocks(self.inp(x))).view(-1, self.config.coefficients,
                                                        FEATURE_DIMS)
        return last + self.basis @ coef

    @torch.no_grad()
    def forecast(self, past: Motion, frames: int | None = None) -> Motion:
        """(B, >= H) world past -> (B, frames) world future (its last H frames read)."""
        frames = frames or self.config.frames
        assert frames <= self.config.frames, (frames, self.config.frames)
        past = past.frame_slice(past.frames - PAST)
        frame = canonical_frame(past)
        y = self(to_canonical(past, frame).to_features())[:, :frames]
        return from_canonical(Motion.from_features(y), frame)

    def save(self, path: str | Path, **meta) -> None:
        """Its config and weights, and ``meta`` (what trained it: data, seed, commit,
        figures), which ``load`` puts back in ``meta``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"config": asdict(self.config), "model": self.state_dict(), **meta}, path)

    @staticmethod
    def load(path: str | Path) -> HorizonRegressor:
        """A saved forecaster (``save``), in eval mode, its record in ``meta``."""
        ck = torch.load(path, map_location="cpu", weights_only=False)
        net = HorizonRegressor(HorizonConfig(**ck["config"]))
        net.load_state_dict(ck["model"])
        net.meta = {k: v for k, v in ck.items() if k not in ("config", "model")}
        return net.eval()


def ramp_weights(first_frame: int, frames: int, span: int) -> torch.Tensor:
    """The direct forecast's share (frames,) in frames ``first_frame`` + 1 ...
    ``first_frame`` + ``frames`` (1-based) of a forecast: t / ``span``, 1 from frame
    ``span`` on."""
    t = torch.arange(first_frame + 1, first_frame + frames + 1, dtype=torch.float32)
    return (t / span).clamp(max=1.0)


def ramp_blend(rollout: Motion, direct: Motion) -> Motion:
    """Frame t (1-based) of a forecast T frames long: (1 - t / T) of ``rollout`` and t / T of
    ``direct`` (``model.hoi.blend``), so the first frames are the rollout's and the last the
    direct one's."""
    t = rollout.frames
    assert direct.frames == t and direct.joints.shape == rollout.joints.shape
    return blend(rollout, direct, ramp_weights(0, t, t).to(rollout.joints.dtype))
