"""Load the checkpoints once, predict a window, roll out any horizon.

The world frame is the caller's: each window is canonicalised by its own past (pelvis on the
origin, heading +x), sampled, and moved back, so callers never see the canonical frame.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch

from model.correction import CorrectionMode
from model.diffusion import sampling
from model.diffusion.preconditioning import denoiser
from model.diffusion.schedule import cosine, respace
from model.diffusion.target import Target
from model.geometry import hand_object_distance
from model.hoi import FUTURE, PAST, Motion, canonical_frame, from_canonical, to_canonical
from model.nets.denoiser import Condition, DenoiserConfig, InteractionDenoiser

SHAPE_POINTS = 256  # points the shape encoder sees per window (a seeded subset)
DEFAULT_STEPS = 50


@dataclass(frozen=True)
class Normalizer:
    """Per-feature mean and std of canonical training windows (D,)."""

    mean: torch.Tensor
    std: torch.Tensor

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean

    @staticmethod
    def fit(features: torch.Tensor) -> Normalizer:
        flat = features.reshape(-1, features.shape[-1])
        return Normalizer(flat.mean(0), flat.std(0).clamp_min(1e-3))


# Maps (x0 in normalised canonical features (N, T, D), step info, context) -> corrected x0.
CorrectionHook = Callable[[torch.Tensor, sampling.StepInfo], torch.Tensor]


@dataclass
class WindowResult:
    """One predicted window, S samples per input in the caller's world frame (B*S, F)."""

    future: Motion
    index: int
    first_frame: int
    corrections: list[int] = field(default_factory=list)
    seconds: float = 0.0
    reference: str | None = None


def subsample_points(points: torch.Tensor, count: int, generator: torch.Generator | None
                     ) -> torch.Tensor:
    """(B, P, 3) -> (B, count, 3): a seeded subset (with repeats if P < count)."""
    b, p, _ = points.shape
    idx = torch.randint(0, p, (count,), generator=generator) if p < count else \
        torch.randperm(p, generator=generator)[:count]
    return points[:, idx]


class Predictor:
    """The diffusion model with its normaliser (of the past condition) and its target (what
    it diffuses: ``model.diffusion.target``), ready to forecast."""

    def __init__(self, net: InteractionDenoiser, normalizer: Normalizer,
                 meta: dict | None = None, target: Target | None = None) -> None:
        self.base_schedule = cosine(net.config.num_train_timesteps)
        self.network = net.eval()  # the module; ``net`` is it as the sampler calls it
        self.net = denoiser(net, self.base_schedule)
        self.normalizer = normalizer
        self.target = target or Target("absolute", normalizer.mean, normalizer.std)
        self.meta = meta or {}

    @staticmethod
    def load(path: str | Path) -> Predictor:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        net = InteractionDenoiser(DenoiserConfig(**ckpt["config"]))
        net.load_state_dict(ckpt["model"])
        norm = Normalizer(ckpt["normalizer"]["mean"], ckpt["normalizer"]["std"])
        target = Target.from_dict(ckpt["target"]) if "target" in ckpt else None
        meta = {k: v for k, v in ckpt.items()
                if k not in ("model", "optimizer", "normalizer", "target", "ema")}
        return Predictor(net, norm, meta, target)

    @torch.no_grad()
    def predict_window(
        self,
        past: Motion,
        points: torch.Tensor,
        *,
        samples: int = 1,
        steps: int = DEFAULT_STEPS,
        generator: torch.Generator | None = None,
        ddim: bool = False,
        x0_hook: CorrectionHook | None = None,
        on_step: Callable[[int], None] | None = None,
        sampler: sampling.Sampler | None = None,
        correction: CorrectionMode | None = None,
        temperature: float = 1.0,
    ) -> WindowResult:
        """Forecast F future frames after each past.

        Args:
            past: (B, >= H) past frames in the world; the last H are used.
            points: (B, P, 3) object-frame surface points of each window's object.
            samples: S samples per past, drawn as one batch.
            steps: reverse steps (the schedule respaced to this many).
            temperature: scales the sampler's noise (1: the model's distribution).
        Returns:
            WindowResult whose ``future`` is (B*S, F), element-major.
        """
        assert past.frames >= PAST, f"need at least {PAST} past frames, got {past.frames}"
        past = past.frame_slice(past.frames - PAST)
        frame = canonical_frame(past)
        past_c = to_canonical(past, frame)
        past_x = past_c.to_features().repeat_interleave(samples, 0)  # (B*S, H, D)
        feats = self.normalizer.normalize(past_x)
        target = self.target.bind(past_x)
        pts = subsample_points(points, SHAPE_POINTS, generator).repeat_interleave(samples, 0)
        schedule = respace(self.base_schedule, steps)
        hook = None
        if correction is not None:
            assert x0_hook is None, "one x0 hook at a time"
            hook = correction.hook(target, past_c.repeat(samples), pts, schedule)
            x0_hook = hook
        shape = (feats.shape[0], PAST + FUTURE, feats.shape[-1])
        contact = hand_object_distance(past_c.repeat(samples), pts) \
            if self.net.config.contact_inputs else None
        out = (sampler or sampling.sample)(self.net, schedule, Condition(feats, pts, contact),
                                           shape,
                                           generator, x0_hook=x0_hook, ddim=ddim,
                                           on_step=on_step, temperature=temperature)
        m = Motion.from_features(target.denormalize(out.x0)).frame_slice(PAST)
        rep = type(frame)(frame.origin.repeat_interleave(samples, 0),
                          frame.yaw.repeat_interleave(samples, 0))
        return WindowResult(from_canonical(m, rep), 0, 0, out.hook_steps,
                            reference=hook.reference_name() if hook else None)

    def rollout(
        self,
        past: Motion,
        points: torch.Tensor,
        horizon: int,
        *,
        samples: int = 1,
        steps: int = DEFAULT_STEPS,
        seed: int = 0,
        ddim: bool = False,
        hook_factory: Callable[[Motion, torch.Tensor], CorrectionHook | None] | None = None,
        on_step: Callable[[int], None] | None = None,
        sampler: sampling.Sampler | None = None,
        correction: CorrectionMode | None = None,
        temperature: float = 1.0,
    ) -> Iterator[WindowResult]:
        """Yield each window of a ``horizon``-frame forecast as soon as it exists.

        The last H generated frames become the next past. Each of the S samples continues
        its own trajectory. ``hook_factory(past, points)`` may build an x0 hook per window.
        """
        import time

        if horizon < 1:
            raise ValueError("horizon must be >= 1")
        g = torch.Generator().manual_seed(seed)
        history = past.frame_slice(past.frames - PAST)
        pts = points
        produced, index, per_past = 0, 0, samples
        while produced < horizon:
            start = time.perf_counter()
            hook = hook_factory(history, pts) if hook_factory else None
            r = self.predict_window(history, pts, samples=per_past, steps=steps, generator=g,
                                    ddim=ddim, x0_hook=hook, on_step=on_step, sampler=sampler,
                                    correction=correction, temperature=temperature)
            take = min(FUTURE, horizon - produced)
            fut = r.future.frame_slice(0, take)
            yield WindowResult(fut, index, produced, r.corrections,
                               time.perf_counter() - start, r.reference)
            if per_past > 1:
                history = history.repeat(per_past)
                pts = pts.repeat_interleave(per_past, 0)
                per_past = 1
            history = history.cat(r.future).frame_slice(-PAST)
            produced += take
            index += 1
