"""A direct long-horizon forecaster: the whole future in one pass, no rollout.

The diffusion model forecasts 25 frames at a time and rolls out, each window reading the last
forecast frames as its past; at 100 frames that compounds (``docs/generalisation.md``, "A
direct 100-frame forecast"). This network maps the canonical past (H frames, the features of
``model.hoi.Motion.to_features``) to ``frames`` future frames at once, as a residual over the
last past frame (zero velocity) in a truncated DCT basis over time (the smooth-trajectory
trick of Mao et al., ICCV 2019, and siMLPe, Guo et al., WACV 2023, whose MLP this follows).
Its output layer starts at zero, so an untrained network forecasts zero velocity exactly.
With ``object_inputs`` it also reads the object (``object_inputs``): its size, where it is
above the floor, and (2) how far each wrist is from it over the past.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from model.geometry import hand_object_distance, object_points_world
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
    # What it reads of the object besides its pose (``object_inputs``): 0 nothing, 1 its
    # shape (its extents and its lowest and highest points above the floor in the last past
    # frame), 2 also each wrist's distance to it in every past frame.
    object_inputs: int = 0


def object_input_dims(mode: int) -> int:
    return {0: 0, 1: 5, 2: 5 + 2 * PAST}[mode]


def object_inputs(past: Motion, points: torch.Tensor, mode: int) -> torch.Tensor:
    """(B, H) canonical past frames and (B, P, 3) object-frame points -> (B,
    ``object_input_dims(mode)``) in metres: the points' extents along the object's own axes,
    the posed object's lowest and highest z in the last past frame (the canonical frame keeps
    the floor at z = 0), and with ``mode`` 2 each wrist's distance to the nearest point in
    every past frame (clipped at ``HAND_REACH``)."""
    if mode == 0:
        return past.joints.new_zeros(past.joints.shape[0], 0)
    z = object_points_world(past.frame_slice(past.frames - 1), points)[:, 0, :, 2]  # (B, P)
    out = [points.amax(1) - points.amin(1), z.amin(1, keepdim=True), z.amax(1, keepdim=True)]
    if mode == 2:
        out.append(hand_object_distance(past, points).flatten(1))
    return torch.cat(out, 1)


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
        self.inp = nn.Linear(PAST * FEATURE_DIMS + FEATURE_DIMS
                             + object_input_dims(c.object_inputs), c.width)
        self.blocks = nn.Sequential(*[ResidualBlock(c.width, c.dropout) for _ in range(c.blocks)])
        head = nn.Linear(c.width, c.coefficients * FEATURE_DIMS)
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
        self.out = nn.Sequential(nn.LayerNorm(c.width), head)
        self.register_buffer("basis", dct_matrix(c.frames)[:c.coefficients].T.clone(),
                             persistent=False)  # (frames, K): the inverse DCT
        self.meta: dict = {}  # a loaded checkpoint's training record (``load``)

    def forward(self, past: torch.Tensor, objects: torch.Tensor | None = None) -> torch.Tensor:
        """``objects``: the past's ``object_inputs`` (B, ``object_input_dims``), needed when
        the config reads the object."""
        assert past.shape[1:] == (PAST, FEATURE_DIMS), past.shape
        last = past[:, -1:]
        parts = [(past - last).flatten(1) * self.MOTION_SCALE, last.flatten(1)]
        if self.config.object_inputs:
            assert objects is not None, "this forecaster reads the object: pass its inputs"
            parts.append(objects)
        x = torch.cat(parts, 1)
        coef = self.out(self.blocks(self.inp(x))).view(-1, self.config.coefficients,
                                                        FEATURE_DIMS)
        return last + self.basis @ coef

    @torch.no_grad()
    def forecast(self, past: Motion, frames: int | None = None,
                 points: torch.Tensor | None = None) -> Motion:
        """(B, >= H) world past -> (B, frames) world future (its last H frames read);
        ``points`` (B, P, 3), the object's, when the config reads the object."""
        frames = frames or self.config.frames
        assert frames <= self.config.frames, (frames, self.config.frames)
        past = past.frame_slice(past.frames - PAST)
        frame = canonical_frame(past)
        canonical = to_canonical(past, frame)
        objects = None
        if self.config.object_inputs:
            assert points is not None, "this forecaster reads the object: pass its points"
            objects = object_inputs(canonical, points, self.config.object_inputs)
        y = self(canonical.to_features(), objects)[:, :frames]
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
