"""The reverse process as a pure function of (denoiser, schedule, condition, generator).

The denoiser predicts x0. Each step: x0_hat = denoiser(x_t, t); an optional hook maps x0_hat
to a corrected x0 (the interaction correction plugs in here); then x_{t-1} is drawn from the
DDPM posterior q(x_{t-1} | x_t, x0) on the (possibly respaced) schedule, or computed by
deterministic DDIM (eta = 0). The denoiser's encoder output depends on the condition only,
so it is computed once per call, at its first step (``cache_encoder=False`` recomputes it
each step, for benchmarks); the jobs that take their first step together are encoded in one
call where the denoiser can (``encode_all``).

One driver for one or many processes: a ``Job`` is a reverse process in flight, and ``step``
advances several jobs (e.g. of concurrent requests) through one network call and one pass
of their hooks, batched where a hook says it can be (``BatchedX0Hook``); ``sample`` is
``step`` over one job.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import torch

from model.diffusion.schedule import Schedule
from model.timing import section

SAMPLERS = ("ddpm", "ddim")  # the DDPM posterior, or deterministic DDIM updates (``ddim=``)

class Denoiser(Protocol):
    def encode(self, condition: Any) -> Any: ...

    def decode(self, x_t: torch.Tensor, t: torch.Tensor, memory: Any) -> torch.Tensor: ...


@dataclass(frozen=True)
class StepInfo:
    """What the x0 hook is told at a step: the index on the schedule and the original t."""

    index: int
    t: int
    num_train_timesteps: int


@dataclass(frozen=True)
class Hooked:
    """What an x0 hook returns: the estimate to continue from and whether the hook changed
    it (the steps at which it did are reported as ``SampleOutput.hook_steps``)."""

    x0: torch.Tensor
    applied: bool


class X0Hook(Protocol):
    """Maps the denoiser's x0 estimate (B, T, D) at a step to the one the process continues
    from (the interaction correction plugs in here)."""

    def __call__(self, x0: torch.Tensor, info: StepInfo) -> Hooked: ...


class BatchedX0Hook(X0Hook, Protocol):
    """An x0 hook whose calls for several jobs (concurrent requests) run as one computation.

    ``apply_many`` gets (hook, x0, info) of hooks of this class with equal ``batch_key()``
    and returns each call's result, as calling the hooks one by one would.
    """

    def batch_key(self) -> Hashable: ...

    @classmethod
    def apply_many(cls, calls: Sequence[tuple[Any, torch.Tensor, StepInfo]]
                   ) -> list[Hooked]: ...


def apply_hooks(calls: Sequence[tuple[X0Hook | None, torch.Tensor, StepInfo]]
                ) -> list[Hooked]:
    """Each call's hook on its x0 (no hook: x0 unchanged), batched hooks grouped by class
    and ``batch_key`` into one ``apply_many`` each."""
    out: list[Hooked | None] = [None] * len(calls)
    groups: dict[tuple[type, Hashable], list[int]] = {}
    for k, (hook, x0, info) in enumerate(calls):
        if hook is None:
            out[k] = Hooked(x0, False)
        elif hasattr(type(hook), "apply_many"):  # a BatchedX0Hook (isinstance is slower)
            groups.setdefault((type(hook), cast(BatchedX0Hook, hook).batch_key()), []).append(k)
        else:
            out[k] = hook(x0, info)
    for (cls, _), members in groups.items():
        results = cls.apply_many([calls[k] for k in members])  # type: ignore[attr-defined]
        for k, r in zip(members, results, strict=True):
            out[k] = r
    assert all(r is not None for r in out)
    return out  # type: ignore[return-value]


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

    This is ``sample`` without the network and the hook (``Job`` holds one, ``step``
    drives it). The x0 sent back is the (corrected) estimate. ``temperature`` scales the
    initial noise and each DDPM step's noise (1: the model's distribution; below 1: samples
    nearer its mode). Returns (StopIteration.value) the SampleOutput.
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


@dataclass(eq=False)  # compared by identity: its fields hold tensors
class Job:
    """One reverse process in flight: its steps (``reverse_process``), what conditions them
    (``memory``, the encoder's output: None until the first step encodes it, and at every
    step where ``cache`` is False), its hook."""

    condition: Any
    memory: Any
    steps: Generator[Step, torch.Tensor, SampleOutput]
    hook: X0Hook | None
    rows: int
    cache: bool = True
    pending: Step | None = None
    hook_steps: list[int] = field(default_factory=list)
    result: SampleOutput | None = None


def start(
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
) -> Job:
    """A job ready for its first ``step`` (the arguments are ``sample``'s)."""
    steps = reverse_process(schedule, shape, generator, ddim=ddim, on_step=on_step,
                            temperature=temperature)
    job = Job(condition, None, steps, x0_hook, shape[0], cache=cache_encoder)
    job.pending = next(steps)
    return job


def encode_all(denoiser: Denoiser, conditions: Sequence[Any]) -> list[Any]:
    """``denoiser.encode`` of each condition: several in one ``encode_many`` call where the
    denoiser has one (its ``encode_many(cs)[k]`` is ``encode(cs[k])`` to rounding)."""
    many = getattr(denoiser, "encode_many", None)
    if many is not None and len(conditions) > 1:
        return many(conditions)
    return [denoiser.encode(c) for c in conditions]


def memories(denoiser: Denoiser, jobs: Sequence[Job]) -> list[Any]:
    """Each job's encoder output: its own where it has one, else its condition encoded (the
    jobs without one together, ``encode_all``), kept by the jobs that cache it."""
    fresh = iter(encode_all(denoiser, [j.condition for j in jobs if j.memory is None]))
    out = []
    for j in jobs:
        memory = j.memory if j.memory is not None else next(fresh)
        if j.cache:
            j.memory = memory
        out.append(memory)
    return out


def step(denoiser: Denoiser, jobs: Sequence[Job]) -> None:
    """One reverse step of each job: one ``decode`` over all their rows, their hooks (batched
    where they can be), each x0 sent on. A job whose process ends gets its ``result``."""
    pending = [j.pending for j in jobs]
    assert all(p is not None and j.result is None for p, j in zip(pending, jobs, strict=True))
    x = torch.cat([p[0] for p in pending if p is not None])
    t = torch.cat([p[1] for p in pending if p is not None])
    with section("denoiser"):
        memory = memories(denoiser, jobs)
        x0 = denoiser.decode(x, t, memory[0] if len(jobs) == 1 else torch.cat(memory))
    parts = torch.split(x0, [j.rows for j in jobs])
    infos = [p[2] for p in pending if p is not None]
    with section("hooks"):
        hooked = apply_hooks([(j.hook, part, info)
                              for j, part, info in zip(jobs, parts, infos, strict=True)])
    with section("sampler update"):
        for j, h, info in zip(jobs, hooked, infos, strict=True):
            if h.applied:
                j.hook_steps.append(info.t)
            try:
                j.pending = j.steps.send(h.x0)
            except StopIteration as done:
                j.pending, j.result = None, done.value
                j.result.hook_steps = j.hook_steps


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
    """Draw x0 ~ p(x0 | condition) by the reverse process: ``step`` over one job.

    Args:
        denoiser: has ``encode(condition)`` and ``decode(x_t, t, memory) -> x0``.
        schedule: the (respaced) schedule whose steps are run, last to first.
        shape: (B, T, D) of the sample.
        generator: the random source (the initial noise and each DDPM step).
        x0_hook: maps each x0 estimate to the one to continue from; told the step.
        ddim: deterministic DDIM updates instead of the DDPM posterior.
        cache_encoder: False: the encoder runs at every step (the published procedure).
        on_step: called with the step index before each step (may raise to cancel).
        temperature: scales the initial and per-step noise (see ``reverse_process``).
    Returns:
        SampleOutput with x0 and the original timesteps at which the hook applied.
    """
    job = start(denoiser, schedule, condition, shape, generator, x0_hook=x0_hook, ddim=ddim,
                cache_encoder=cache_encoder, on_step=on_step, temperature=temperature)
    while job.result is None:
        step(denoiser, [job])
    return job.result
