"""The reverse process as a pure function of (denoiser, schedule, condition, generator).

The denoiser predicts x0. Each step: x0_hat = denoiser(x_t, t); an optional hook maps x0_hat
to a corrected x0 (the interaction correction plugs in here); then x_{t-1} is drawn from the
DDPM posterior q(x_{t-1} | x_t, x0) on the (possibly respaced) schedule, or computed by
deterministic DDIM (eta = 0). The denoiser's encoder output depends on the condition only,
so it is computed once per call (``cache_encoder=False`` recomputes it each step, for
benchmarks).
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from model.diffusion.schedule import Schedule


class Denoiser(Protocol):
    def encode(self, condition: Any) -> Any: ...

    def decode(self, x_t: torch.Tensor, t: torch.Tensor, memory: Any) -> torch.Tensor: ...


@dataclass(frozen=True)
class StepInfo:
    """What the x0 hook is told at a step: the index on the schedule and the original t."""

    index: int
    t: int
    num_train_timesteps: int


X0Hook = Callable[[torch.Tensor, StepInfo], torch.Tensor]


@dataclass
class SampleOutput:
    x0: torch.Tensor  # (B, T, D) the final sample
    hook_steps: list[int] = field(default_factory=list)  # original t at which the hook ran


Step = tuple[torch.Tensor, torch.Tensor, StepInfo]  # x_t (B, T, D), t (B,), the step


def reverse_process(
    schedule: Schedule,
    shape: tuple[int, ...],
    generator: torch.Generator | None = None,
    *,
    ddim: bool = False,
    on_step: Callable[[int], None] | None = None,
    temperature: float = 1.0,
) -> Generator[Step, torch.Tensor, SampleOutput]:
    """The reverse process as a coroutine: yields (x_t, t, step) and is sent back x0.

    This is ``sample`` without the network and the hook, so a batcher can run the steps of
    many calls through one network call (and their hooks through one correction). The x0
    sent back is the (corrected) estimate. ``temperature`` scales the initial noise and each
    DDPM step's noise (1: the model's distribution; below 1: samples nearer its mode).
    Returns (StopIteration.value) the SampleOutput.
    """
    device = schedule.alpha_bar.device
    x = torch.randn(shape, generator=generator, device=device) * temperature
    out = SampleOutput(x0=x)
    ab, ab_prev = schedule.alpha_bar, schedule.alpha_bar_prev
    for i in reversed(range(len(schedule))):
        if on_step is not None:
            on_step(i)
        t = int(schedule.timesteps[i])
        x0 = yield (x, torch.full((shape[0],), t, dtype=torch.long),
                    StepInfo(i, t, schedule.num_train_timesteps))
        if i == 0:
            x = x0
            break
        a, a_prev = float(ab[i]), float(ab_prev[i])
        if ddim:
            eps = (x - a**0.5 * x0) / (1 - a) ** 0.5
            x = a_prev**0.5 * x0 + (1 - a_prev) ** 0.5 * eps
        else:
            beta = 1 - a / a_prev
            mean = (a_prev**0.5 * beta / (1 - a)) * x0 + ((1 - beta) ** 0.5 * (1 - a_prev)
                                                          / (1 - a)) * x
            var = beta * (1 - a_prev) / (1 - a)
            x = mean + temperature * var**0.5 * torch.randn(shape, generator=generator,
                                                            device=device)
    out.x0 = x
    return out


def sample(
    denoiser: Denoiser,
    schedule: Schedule,
    condition: Any,
    shape: tuple[int, ...],
    generator: torch.Generator | None = None,
    *,
    x0_hook: X0Hook | None = None,
    ddim: bool = False,
    cache_encoder: bool = True,
    on_step: Callable[[int], None] | None = None,
    temperature: float = 1.0,
) -> SampleOutput:
    """Draw x0 ~ p(x0 | condition) by the reverse process.

    Args:
        denoiser: has ``encode(condition)`` and ``decode(x_t, t, memory) -> x0``.
        schedule: the (respaced) schedule whose steps are run, last to first.
        shape: (B, T, D) of the sample.
        generator: the random source (the initial noise and each DDPM step).
        x0_hook: maps each x0 estimate to a corrected x0; told the step.
        ddim: deterministic DDIM updates instead of the DDPM posterior.
        on_step: called with the step index before each step (may raise to cancel).
        temperature: scales the initial and per-step noise (see ``reverse_process``).
    Returns:
        SampleOutput with x0 and the original timesteps at which the hook was applied.
    """
    memory = denoiser.encode(condition) if cache_encoder else None
    steps = reverse_process(schedule, shape, generator, ddim=ddim, on_step=on_step,
                            temperature=temperature)
    hook_steps: list[int] = []
    x_t, t, info = next(steps)
    while True:
        mem = memory if cache_encoder else denoiser.encode(condition)
        x0 = denoiser.decode(x_t, t, mem)
        if x0_hook is not None:
            new = x0_hook(x0, info)
            if new is not x0:
                hook_steps.append(info.t)
            x0 = new
        try:
            x_t, t, info = steps.send(x0)
        except StopIteration as done:
            out: SampleOutput = done.value
            out.hook_steps = hook_steps
            return out


# The signature of ``sample``, which a batcher may replace.
Sampler = Callable[..., SampleOutput]
