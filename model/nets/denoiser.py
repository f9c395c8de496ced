"""The interaction denoiser: predicts the clean window x0 from a noisy one x_t.

Encoder: a transformer over the H past frames, the object's shape embedding (PointNet)
added to each. Decoder: a transformer over the H + F noisy frames with a timestep
embedding, cross-attending to the encoder's output. Shape letters: B batch, T frames (H+F),
D features per frame, P points, W width.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from model.hoi import FEATURE_DIMS, FUTURE, PAST
from model.nets.pointnet import PointNet


@dataclass(frozen=True)
class DenoiserConfig:
    width: int = 128
    heads: int = 4
    encoder_layers: int = 2
    decoder_layers: int = 3
    feedforward: int = 256
    dropout: float = 0.1
    past: int = PAST
    future: int = FUTURE
    features: int = FEATURE_DIMS
    num_train_timesteps: int = 1000

    def to_dict(self) -> dict:
        return asdict(self)


CONFIGS = {
    "default": DenoiserConfig(),
    "paper": DenoiserConfig(width=256, heads=4, encoder_layers=8, decoder_layers=8,
                            feedforward=1024),
    "tiny": DenoiserConfig(width=32, heads=2, encoder_layers=1, decoder_layers=1,
                           feedforward=64, dropout=0.0),
}


@dataclass(frozen=True)
class Condition:
    """What a window is conditioned on: past (B, H, D) normalised features, points (B, P, 3)."""

    past: torch.Tensor
    points: torch.Tensor


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of integer timesteps (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None].to(t.device)
    return torch.cat([args.cos(), args.sin()], dim=-1)


class InteractionDenoiser(nn.Module):
    def __init__(self, config: DenoiserConfig) -> None:
        super().__init__()
        self.config = c = config
        self.shape = PointNet(c.width)
        self.past_in = nn.Linear(c.features, c.width)
        self.x_in = nn.Linear(c.features, c.width)
        self.past_pos = nn.Parameter(torch.randn(c.past, c.width) * 0.02)
        self.x_pos = nn.Parameter(torch.randn(c.past + c.future, c.width) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(c.width, c.width), nn.SiLU(),
                                   nn.Linear(c.width, c.width))
        enc = nn.TransformerEncoderLayer(c.width, c.heads, c.feedforward, c.dropout,
                                         batch_first=True, norm_first=True, activation="gelu")
        dec = nn.TransformerDecoderLayer(c.width, c.heads, c.feedforward, c.dropout,
                                         batch_first=True, norm_first=True, activation="gelu")
        self.encoder = nn.TransformerEncoder(enc, c.encoder_layers, enable_nested_tensor=False)
        self.decoder = nn.TransformerDecoder(dec, c.decoder_layers)
        self.out_norm = nn.LayerNorm(c.width)
        self.out = nn.Linear(c.width, c.features)

    def encode(self, cond: Condition) -> torch.Tensor:
        """Condition -> memory (B, H, W); depends on the past only, so once per window."""
        b, h, d = cond.past.shape
        assert h == self.config.past and d == self.config.features, cond.past.shape
        shape = self.shape(cond.points)  # (B, W)
        tokens = self.past_in(cond.past) + self.past_pos + shape[:, None]
        return self.encoder(tokens)

    def decode(self, x_t: torch.Tensor, t: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """x_t (B, T, D), t (B,) original timesteps, memory (B, H, W) -> x0 estimate (B, T, D)."""
        b, n, d = x_t.shape
        assert n == self.config.past + self.config.future and d == self.config.features
        temb = self.t_mlp(timestep_embedding(t, self.config.width))  # (B, W)
        tokens = self.x_in(x_t) + self.x_pos + temb[:, None]
        h = self.decoder(tokens, memory)
        return self.out(self.out_norm(h))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition) -> torch.Tensor:
        return self.decode(x_t, t, self.encode(cond))
