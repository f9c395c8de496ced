"""The interaction denoiser: predicts the clean window x0 from a noisy one x_t.

Encoder: a transformer over the H past frames, the object's shape embedding (PointNet)
added to each; optionally (``history``) also over E earlier frames, one every
``history_stride``, each with a flag that says whether the caller's past reached back to
it. Decoder: a transformer over the H + F noisy frames with a timestep embedding,
cross-attending to the encoder's output. Shape letters: B batch, T frames (H+F), D features
per frame, P points, W width, E history frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import torch
from torch import nn

from model.hoi import FEATURE_DIMS, FUTURE, PAST
from model.nets.pointnet import PointNet
from model.nets.tracing import frozen_trace

CONTACT_SCALE = 0.3  # m: contact distances enter the encoder in units of 30 cm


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
    # QnA (Arar et al. 2022, used by InterDiff in its middle layers): local attention with
    # learned queries over windows of ``qna_window`` frames; this many blocks sit between
    # the first and second half of the decoder. 0: off (the shipped default).
    qna_layers: int = 0
    qna_window: int = 5
    # Per past frame, the wrists' distances to the object surface (model.geometry
    # .hand_object_distance) as extra encoder inputs: whether the object is in hand. 0: off.
    contact_inputs: int = 0
    # What the output layer predicts: "x0", or "v" (model/diffusion/preconditioning.py).
    output: str = "x0"
    # A longer past: this many earlier frames as extra encoder tokens, one every
    # ``history_stride`` frames before the H past frames (frames -stride*E ... -stride of the
    # past's first), each with a flag, 0 where the caller's past does not reach. 0: off.
    history: int = 0
    history_stride: int = 5
    # A plan: this many extra encoder tokens of the direct forecaster's forecast
    # (``model.nets.horizon``) of the request's past over this window's frames, one every
    # ``plan_stride`` frames of the window's future (its frames stride, 2 stride, ...), each
    # with a flag, 0 where the forecast does not reach (``model.predictor.plan_condition``).
    # So a later window of a rollout sees where the direct forecast, which does not
    # compound, puts the person. 0: off.
    plan: int = 0
    plan_stride: int = 5

    @property
    def context_frames(self) -> int:
        """The past frames the model reads: the H past frames and the history's span."""
        return self.past + self.history * self.history_stride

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
    """What a window is conditioned on: past (B, H, D) normalised features, points (B, P, 3)
    of the object, optionally contact (B, H, C) hand-object distances (m), the points'
    shape embedding (B, W) when it is known (``InteractionDenoiser.shape`` of each row's
    points: an object's is the same in every window), and the history (B, E, D + 1): the
    earlier frames' normalised features and their known flag (``model.predictor.
    history_condition``) for a model with ``history``; the plan (B, N, D + 1), likewise of
    the direct forecast's frames (``model.predictor.plan_condition``) for a model with
    ``plan``."""

    past: torch.Tensor
    points: torch.Tensor
    contact: torch.Tensor | None = None
    shape: torch.Tensor | None = None
    history: torch.Tensor | None = None
    plan: torch.Tensor | None = None


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of integer timesteps (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None].to(t.device)
    return torch.cat([args.cos(), args.sin()], dim=-1)


class QnABlock(nn.Module):
    """Query-and-attend: each frame aggregates its local window with learned queries.

    Keys and values come from the window of ``window`` frames centred on each frame; the
    queries are learned parameters shared by all windows (one per head), so the layer is a
    learned, content-aware local pooling. Pre-norm residual, then a feed-forward layer.
    """

    def __init__(self, width: int, heads: int, window: int, feedforward: int,
                 dropout: float) -> None:
        super().__init__()
        assert window % 2 == 1 and width % heads == 0
        self.heads, self.window = heads, window
        self.query = nn.Parameter(torch.randn(heads, width // heads) * (width // heads) ** -0.5)
        self.kv = nn.Linear(width, 2 * width)
        self.proj = nn.Linear(width, width)
        self.n1, self.n2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.ff = nn.Sequential(nn.Linear(width, feedforward), nn.GELU(), nn.Dropout(dropout),
                                nn.Linear(feedforward, width))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, w = x.shape
        h, d, k = self.heads, w // self.heads, self.window
        kv = self.kv(self.n1(x))  # (B, T, 2W)
        pad = torch.nn.functional.pad(kv.transpose(1, 2), (k // 2, k // 2), mode="replicate")
        win = pad.unfold(2, k, 1)  # (B, 2W, T, K)
        keys, values = win.reshape(b, 2, h, d, t, k).unbind(1)  # (B, H, D, T, K) each
        att = torch.einsum("hd,bhdtk->bhtk", self.query, keys).softmax(-1)
        out = torch.einsum("bhtk,bhdtk->bthd", att, values).reshape(b, t, w)
        x = x + self.drop(self.proj(out))
        return x + self.drop(self.ff(self.n2(x)))


class InteractionDenoiser(nn.Module):
    def __init__(self, config: DenoiserConfig) -> None:
        super().__init__()
        self.config = c = config
        self.shape = PointNet(c.width)
        self.past_in = nn.Linear(c.features + c.contact_inputs, c.width)
        self.x_in = nn.Linear(c.features, c.width)
        self.past_pos = nn.Parameter(torch.randn(c.past, c.width) * 0.02)
        if c.history:
            self.history_in = nn.Linear(c.features + 1, c.width)
            self.history_pos = nn.Parameter(torch.randn(c.history, c.width) * 0.02)
        if c.plan:
            self.plan_in = nn.Linear(c.features + 1, c.width)
            self.plan_pos = nn.Parameter(torch.randn(c.plan, c.width) * 0.02)
        self.x_pos = nn.Parameter(torch.randn(c.past + c.future, c.width) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(c.width, c.width), nn.SiLU(),
                                   nn.Linear(c.width, c.width))
        enc = nn.TransformerEncoderLayer(c.width, c.heads, c.feedforward, c.dropout,
                                         batch_first=True, norm_first=True, activation="gelu")
        dec = nn.TransformerDecoderLayer(c.width, c.heads, c.feedforward, c.dropout,
                                         batch_first=True, norm_first=True, activation="gelu")
        self.encoder = nn.TransformerEncoder(enc, c.encoder_layers, enable_nested_tensor=False)
        first = c.decoder_layers // 2 if c.qna_layers else c.decoder_layers
        self.decoder = nn.TransformerDecoder(dec, first)
        if c.qna_layers:
            self.qna = nn.ModuleList(QnABlock(c.width, c.heads, c.qna_window, c.feedforward,
                                              c.dropout) for _ in range(c.qna_layers))
            self.decoder2 = nn.TransformerDecoder(dec, c.decoder_layers - first)
        self.out_norm = nn.LayerNorm(c.width)
        self.out = nn.Linear(c.width, c.features)

    def encode(self, cond: Condition) -> torch.Tensor:
        """Condition -> memory (B, E + H + N, W); depends on the past only, so once per
        window."""
        return self.encode_past(self.past_inputs(cond), self.shape_of(cond),
                                *self.extra_inputs(cond))

    def encode_many(self, conditions: Sequence[Condition]) -> list[torch.Tensor]:
        """Several windows' conditions encoded in one call: ``encode`` of each, to rounding
        (``model.diffusion.sampling.memories``: the windows of concurrent requests)."""
        return _encode_many(self, self.encode_past, conditions)

    def extra_inputs(self, cond: Condition) -> tuple[torch.Tensor, ...]:
        """The condition's extra tokens' inputs, checked: its history for a model with a
        history, then its plan for a model with a plan (``encode_past``'s ``extra``)."""
        c, b = self.config, cond.past.shape[0]
        out = []
        for count, given, name in ((c.history, cond.history, "history"),
                                   (c.plan, cond.plan, "plan")):
            if count:
                assert given is not None and given.shape == (b, count, c.features + 1), \
                    f"this model needs the {name}"
                out.append(given)
        return tuple(out)

    def shape_of(self, cond: Condition) -> torch.Tensor:
        """The condition's shape embedding (B, W): the one it carries, else its points'."""
        return self.shape(cond.points) if cond.shape is None else cond.shape

    def past_inputs(self, cond: Condition) -> torch.Tensor:
        """The encoder's inputs per past frame (B, H, D + C): the features, and the contact
        distances when the model takes them."""
        b, h, d = cond.past.shape
        assert h == self.config.past and d == self.config.features, cond.past.shape
        if not self.config.contact_inputs:
            return cond.past
        assert cond.contact is not None and cond.contact.shape == (
            b, h, self.config.contact_inputs), "this model needs the contact inputs"
        return torch.cat([cond.past, cond.contact / CONTACT_SCALE], -1)

    def encode_past(self, past: torch.Tensor, shape: torch.Tensor, *extra: torch.Tensor
                    ) -> torch.Tensor:
        """``past_inputs`` (B, H, D + C), the shape embedding (B, W) and ``extra_inputs``
        (for a model with a history, the history (B, E, D + 1); for one with a plan, then the
        plan (B, N, D + 1)) -> memory (B, E + H + N, W)."""
        c = self.config
        assert len(extra) == bool(c.history) + bool(c.plan), len(extra)
        tokens = self.past_in(past) + self.past_pos + shape[:, None]
        if c.history:
            earlier = self.history_in(extra[0]) + self.history_pos + shape[:, None]
            tokens = torch.cat([earlier, tokens], 1)
        if c.plan:
            later = self.plan_in(extra[-1]) + self.plan_pos + shape[:, None]
            tokens = torch.cat([tokens, later], 1)
        return self.encoder(tokens)

    def decode(self, x_t: torch.Tensor, t: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """x_t (B, T, D), t (B,) original timesteps, memory (B, H, W) -> x0 estimate (B, T, D)."""
        b, n, d = x_t.shape
        assert n == self.config.past + self.config.future and d == self.config.features
        temb = self.t_mlp(timestep_embedding(t, self.config.width))  # (B, W)
        tokens = self.x_in(x_t) + self.x_pos + temb[:, None]
        h = self.decoder(tokens, memory)
        if self.config.qna_layers:
            for blk in self.qna:
                h = blk(h)
            h = self.decoder2(h, memory)
        return self.out(self.out_norm(h))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition) -> torch.Tensor:
        return self.decode(x_t, t, self.encode(cond))


class _Decode(nn.Module):
    def __init__(self, net: InteractionDenoiser) -> None:
        super().__init__()
        self.net = net

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self.net.decode(x_t, t, memory)


class _EncodePast(nn.Module):
    def __init__(self, net: InteractionDenoiser) -> None:
        super().__init__()
        self.net = net

    def forward(self, past: torch.Tensor, shape: torch.Tensor, *extra: torch.Tensor
                ) -> torch.Tensor:
        return self.net.encode_past(past, shape, *extra)


class TracedDenoiser:
    """The network with its decoder and its encoder's transformer traced and frozen by
    TorchScript, for serving: the decoder step the sampler repeats, 0.64x eager's time for
    one row and 0.86x for sixteen on the 2-core CPU (``bench/cpu_trials.py``), the encoder
    about half (``docs/profile.md``, section 11), the same answer to rounding. The shape
    encoder (the object's PointNet) stays eager: an object's embedding is computed once
    (``Predictor.shape_embedding``)."""

    def __init__(self, net: InteractionDenoiser, example_rows: int = 5) -> None:
        c = net.config
        self.config, self.network = c, net.eval()
        with torch.no_grad():
            cond = Condition(torch.zeros(example_rows, c.past, c.features),
                             torch.zeros(example_rows, 64, 3),
                             torch.zeros(example_rows, c.past, c.contact_inputs)
                             if c.contact_inputs else None,
                             history=torch.zeros(example_rows, c.history, c.features + 1)
                             if c.history else None,
                             plan=torch.zeros(example_rows, c.plan, c.features + 1)
                             if c.plan else None)
            inputs = (net.past_inputs(cond), net.shape(cond.points), *net.extra_inputs(cond))
            example = (torch.zeros(example_rows, c.past + c.future, c.features),
                       torch.zeros(example_rows, dtype=torch.long), net.encode_past(*inputs))
        self._decode = frozen_trace(_Decode(net), example)
        self._encode_past = frozen_trace(_EncodePast(net), inputs)

    def encode(self, cond: Condition) -> torch.Tensor:
        return self._encode_past(self.network.past_inputs(cond), self.network.shape_of(cond),
                                 *self.network.extra_inputs(cond))

    def encode_many(self, conditions: Sequence[Condition]) -> list[torch.Tensor]:
        return _encode_many(self.network, self._encode_past, conditions)

    def decode(self, x_t: torch.Tensor, t: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self._decode(x_t, t, memory)


def _encode_many(net: InteractionDenoiser, encode_past: Callable[..., torch.Tensor],
                 conditions: Sequence[Condition]) -> list[torch.Tensor]:
    """Each condition's encoder inputs (``encode``'s), joined along the rows, through
    ``encode_past`` once, split back per condition."""
    inputs = [(net.past_inputs(c), net.shape_of(c), *net.extra_inputs(c)) for c in conditions]
    memory = encode_past(*(torch.cat(parts) for parts in zip(*inputs, strict=True)))
    return list(memory.split([c.past.shape[0] for c in conditions]))
