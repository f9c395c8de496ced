"""How the network's output becomes the x0 estimate: directly (``x0``), or through the
v-parameterisation (``v``; Salimans & Ho 2022), x0 = sqrt(alpha_bar_t) x_t - sqrt(1 -
alpha_bar_t) v, so that at low noise the estimate is x_t itself plus a small correction.

Why: a network that outputs x0 directly must copy its input through every layer when the
noise is low, and does so only to a few centimetres (measured on held-out takes: 41 mm of
joint error and 26 mm on a still object at t = 10, where the noise is about 1 mm); the last
reverse steps cannot then refine anything. With ``v`` the skip path is exact. The sampler and
the batcher see the same ``encode``/``decode`` either way; only the training target of the
network changes (its loss is still on x0).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from model.diffusion.sampling import encode_all
from model.diffusion.schedule import Schedule

OUTPUTS = ("x0", "v")


class Preconditioned:
    """A denoiser whose ``decode`` returns x0 from the network's ``v`` output.

    Args:
        net: has ``encode(condition)``, ``decode(x_t, t, memory)`` and ``config``.
        schedule: the full training schedule; t are its original timesteps.
    """

    def __init__(self, net: Any, schedule: Schedule) -> None:
        self.net, self.config = net, net.config
        assert schedule.timesteps[0] == 0 and len(schedule) == schedule.num_train_timesteps
        self.alpha_bar = schedule.alpha_bar.float()  # (T,) indexed by original t

    def encode(self, condition: Any) -> Any:
        return self.net.encode(condition)

    def encode_many(self, conditions: Sequence[Any]) -> list[Any]:
        return encode_all(self.net, conditions)

    def decode(self, x_t: torch.Tensor, t: torch.Tensor, memory: Any) -> torch.Tensor:
        """x_t (B, T, D), t (B,) original timesteps -> x0 estimate (B, T, D)."""
        v = self.net.decode(x_t, t, memory)
        ab = self.alpha_bar.to(x_t.device)[t][:, None, None]
        return ab.sqrt() * x_t - (1 - ab).sqrt() * v

    def __call__(self, x_t: torch.Tensor, t: torch.Tensor, condition: Any) -> torch.Tensor:
        return self.decode(x_t, t, self.encode(condition))

    def eval(self) -> Preconditioned:
        self.net.eval()
        return self

    def train(self, mode: bool = True) -> Preconditioned:
        self.net.train(mode)
        return self

    def parameters(self):
        return self.net.parameters()

    def state_dict(self) -> dict:
        return self.net.state_dict()




def denoiser(net: Any, schedule: Schedule) -> Any:
    """The net as the sampler should call it, by its config's ``output``."""
    output = getattr(net.config, "output", "x0")
    assert output in OUTPUTS, output
    return Preconditioned(net, schedule) if output == "v" else net
