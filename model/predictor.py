"""Load the checkpoints once, predict a window, roll out any horizon.

The world frame is the caller's: each window is canonicalised by its own past (pelvis on the
origin, heading +x), sampled, and moved back, so callers never see the canonical frame.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch

from model.diffusion import sampling
from model.diffusion.preconditioning import denoiser
from model.diffusion.schedule import Schedule, cosine, respace
from model.diffusion.target import Target
from model.geometry import hand_object_distance, hold_until_touched
from model.hoi import (
    FUTURE,
    PAST,
    CanonicalFrame,
    Motion,
    canonical_frame,
    from_canonical,
    resample,
    to_canonical,
)
from model.hoi import blend as blend_frames
from model.nets.denoiser import Condition, DenoiserConfig, InteractionDenoiser, TracedDenoiser
from model.nets.horizon import HorizonRegressor, ramp_weights
from model.timing import section

SHAPE_POINTS = 256  # points the shape encoder sees per window (a fixed subset)
POINTS_SEED = 0  # the subset: the same for every request, so only the noise draws on a seed
SHAPE_CACHE = 64  # objects whose shape embedding a predictor keeps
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


@dataclass
class WindowResult:
    """One predicted window, S samples per input in the caller's world frame (B*S, F).

    ``next_past`` (B*S, H) and ``next_points`` (B*S, P, 3): the next window's past (the last
    H frames of this one, per sample) and object points, so that a rollout does no tensor
    work of its own between windows.
    """

    future: Motion
    index: int
    first_frame: int
    corrections: list[int] = field(default_factory=list)
    seconds: float = 0.0
    reference: str | None = None
    next_past: Motion | None = None
    next_points: torch.Tensor | None = None
    direct: Motion | None = None  # the direct forecast the window was blended toward (Lead)
    plan: Motion | None = None  # the direct forecast the window's plan tokens came from


@dataclass(frozen=True)
class Lead:
    """What a window of a blended forecast (``Predictor.rollout``'s ``blend``) is drawn
    toward: the direct forecast of the request's past, (B*S, N) in the world (None: the
    window is the first and makes it, ``Predictor.direct``), and the window's first frame in
    the forecast (< N)."""

    direct: Motion | None
    first_frame: int


class Correction(Protocol):
    """What corrects the sampler's x0 estimates: it makes each window's hook
    (``model.correction.CorrectionMode``; ``model.guidance.GuidanceMode`` and ``Both``)."""

    def hook(self, normalizer: Any, past: Motion, points: torch.Tensor,
             schedule: Schedule) -> Any: ...


# A window as a coroutine: it prepares its reverse process and yields it as a sampling job,
# is sent the job's output, and returns the window (``Predictor.window``). A runner drives
# one to its result: ``Predictor.run_here`` on the calling thread, or a batcher's.
Window = Generator[sampling.Job, sampling.SampleOutput, WindowResult]
Runner = Callable[[Window], WindowResult]


def finish_window(window: Window, output: sampling.SampleOutput) -> WindowResult:
    """Send a window its finished job's output; the window's result (every runner's last
    move)."""
    try:
        window.send(output)
    except StopIteration as done:
        return done.value
    raise RuntimeError("a window coroutine yielded twice")


def paced(past: Motion, future: Motion, pace: float) -> Motion:
    """``future`` (B, F) after ``past`` (B, >= 1) played at ``pace`` times its speed: frame k
    (1-based) is the forecast at time pace * k after the past's last frame (time 0),
    interpolated as the speed augmentation interpolates (``model.hoi.resample``)."""
    path = past.frame_slice(past.frames - 1).cat(future)  # (B, 1 + F)
    speed = torch.full((path.joints.shape[0],), pace)
    return resample(path, speed, future.frames + 1).frame_slice(1)


def seamed(past: Motion, future: Motion) -> Motion:
    """``future`` (B, F) made to start where ``past`` (B, >= 2) was going: the first frame's
    offset from the past's constant-velocity step (last + (last - the one before), joints and
    the object's translation; the rotation as it is) added to the window, fading linearly from
    all of it at the first frame to nothing after the last, so the join is as smooth as the
    past and the window ends where it was forecast."""
    last, before = past.frame_slice(past.frames - 1), past.frame_slice(past.frames - 2,
                                                                        past.frames - 1)
    fade = 1 - torch.arange(future.frames, dtype=future.joints.dtype) / future.frames
    dj = (2 * last.joints - before.joints) - future.joints[:, :1]  # (B, 1, J, 3)
    dt = (2 * last.object_translation - before.object_translation) \
        - future.object_translation[:, :1]  # (B, 1, 3)
    return Motion(future.joints + fade[None, :, None, None] * dj, future.object_rotation,
                  future.object_translation + fade[None, :, None] * dt)


def history_condition(context: Motion, frame: CanonicalFrame, normalizer: Normalizer,
                      count: int, stride: int) -> torch.Tensor:
    """A longer past's history tokens (B, E, D + 1), oldest first: of ``context`` (B, N >= H),
    whose last H frames are the past, the frames ``stride``, 2 ``stride``, ... ``count``
    ``stride`` before the past's first, in the past's canonical ``frame``, normalised, with a
    last feature 1 where the frame is known: 0 (and zero features) where the context does not
    reach back that far or the frame is not finite (NaN marks a frame before a recording's
    start)."""
    n = context.frames
    idx = n - PAST - stride * torch.arange(count, 0, -1)  # (E,)
    at = idx.clamp(min=0)
    m = Motion(context.joints[:, at], context.object_rotation[:, at],
               context.object_translation[:, at])
    x = to_canonical(m, frame).to_features()  # (B, E, D)
    known = (idx >= 0)[None] & torch.isfinite(x).all(-1)  # (B, E)
    x = torch.where(known[..., None], normalizer.normalize(torch.nan_to_num(x)), 0.0)
    return torch.cat([x, known[..., None].to(x.dtype)], -1)


def plan_condition(direct: Motion, first_frame: int | torch.Tensor, frame: CanonicalFrame,
                   normalizer: Normalizer, count: int, stride: int) -> torch.Tensor:
    """A window's plan tokens (B, N, D + 1) for a model with a plan: of the direct forecast
    ``direct`` (B, M) of the forecast's first M frames (world), the frames ``stride``, 2
    ``stride``, ... ``count`` ``stride`` of the window whose first frame is the forecast's
    frame ``first_frame`` + 1 (one for all rows, or (B,) one per row), in the window's
    canonical ``frame``, normalised, with a last feature 1; 0 (and zero features) where the
    direct forecast does not reach."""
    b = direct.joints.shape[0]
    first = torch.as_tensor(first_frame).reshape(-1, 1)  # (B or 1, 1)
    idx = (first + stride * torch.arange(1, count + 1) - 1).expand(b, count)  # 0-based
    known = idx < direct.frames
    m = direct.frames_at(idx.clamp(max=direct.frames - 1))
    x = normalizer.normalize(to_canonical(m, frame).to_features())  # (B, N, D)
    x = torch.where(known[..., None], x, 0.0)
    return torch.cat([x, known[..., None].to(x.dtype)], -1)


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
                 meta: dict | None = None, target: Target | None = None, *,
                 traced: bool = False, direct: HorizonRegressor | None = None) -> None:
        self.base_schedule = cosine(net.config.num_train_timesteps)
        self.network = net.eval()  # the module; ``net`` is it as the sampler calls it
        self.net = denoiser(TracedDenoiser(net) if traced else net, self.base_schedule)
        self.normalizer = normalizer
        self.target = target or Target("absolute", normalizer.mean, normalizer.std)
        self.meta = meta or {}
        # The direct long-horizon forecaster a blended rollout draws toward (None: none),
        # its frames whole windows (each window's frames are blended with one slice of it).
        if direct is not None and direct.config.frames % FUTURE:
            raise ValueError(f"a direct forecaster of {direct.config.frames} frames: blending "
                             f"needs a multiple of the window's {FUTURE}")
        self.direct = direct.eval() if direct is not None else None
        # The past frames a window reads (the last H, and a history's span before them).
        self.context_frames = net.config.context_frames
        self._shapes: OrderedDict[tuple, torch.Tensor] = OrderedDict()
        self._shapes_lock = threading.Lock()

    def shape_embedding(self, points: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) object points -> their shape embeddings (B, W), each row's computed
        alone (so it does not depend on what else is in the batch) and kept for the
        SHAPE_CACHE objects last seen: an object's windows, and its later requests', see the
        same fixed subset of its points (``subsample_points``). (A predictor's network is
        not trained further: its embeddings would go stale.)"""
        rows = []
        for p in points.detach():
            key = (p.dtype, p.shape, p.numpy().tobytes())
            with self._shapes_lock:
                known = self._shapes.get(key)
                if known is not None:
                    self._shapes.move_to_end(key)
            if known is None:
                known = self.network.shape(p[None])[0]
                with self._shapes_lock:
                    self._shapes[key] = known
                    while len(self._shapes) > SHAPE_CACHE:
                        self._shapes.popitem(last=False)
            rows.append(known)
        return torch.stack(rows)

    @staticmethod
    def load(path: str | Path, *, traced: bool = False,
             direct: str | Path | None = None) -> Predictor:
        """A checkpoint's predictor; ``traced``: its decoder and encoder run as TorchScript
        graphs (``model.nets.denoiser.TracedDenoiser``), as the service serves it;
        ``direct``: the direct forecaster's checkpoint (``HorizonRegressor.save``) that
        blended rollouts draw toward."""
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        net = InteractionDenoiser(DenoiserConfig(**ckpt["config"]))
        net.load_state_dict(ckpt["model"])
        norm = Normalizer(ckpt["normalizer"]["mean"], ckpt["normalizer"]["std"])
        target = Target.from_dict(ckpt["target"]) if "target" in ckpt else None
        meta = {k: v for k, v in ckpt.items()
                if k not in ("model", "optimizer", "normalizer", "target", "ema")}
        return Predictor(net, norm, meta, target, traced=traced,
                         direct=HorizonRegressor.load(direct) if direct else None)

    def window(
        self,
        past: Motion,
        points: torch.Tensor,
        *,
        samples: int = 1,
        steps: int = DEFAULT_STEPS,
        generator: torch.Generator | None = None,
        ddim: bool = False,
        correction: Correction | None = None,
        temperature: float = 1.0,
        hold: float = 0.0,
        pace: float = 1.0,
        lead: Lead | None = None,
        seam: bool = False,
        plan: Lead | None = None,
    ) -> Window:
        """One window's forecast as a coroutine (see ``Window``; the arguments are
        ``predict_window``'s). All its tensor work happens inside the runner's calls."""
        with torch.no_grad(), section("window: prepare"):
            assert past.frames >= PAST, f"need at least {PAST} past frames, got {past.frames}"
            context = past.frame_slice(max(0, past.frames - self.context_frames))
            past = past.frame_slice(past.frames - PAST)
            frame = canonical_frame(past)
            past_c = to_canonical(past, frame)
            c = self.network.config
            history = history_condition(context, frame, self.normalizer, c.history,
                                        c.history_stride).repeat_interleave(samples, 0) \
                if c.history else None
            past_x = past_c.to_features().repeat_interleave(samples, 0)  # (B*S, H, D)
            feats = self.normalizer.normalize(past_x)
            target = self.target.bind(past_x)
            shown = subsample_points(points, SHAPE_POINTS, torch.Generator().manual_seed(
                POINTS_SEED))
            pts = shown.repeat_interleave(samples, 0)
            shape_emb = self.shape_embedding(shown).repeat_interleave(samples, 0)
            schedule = respace(self.base_schedule, steps)
            past_s = past_c.repeat(samples)
            hook = correction.hook(target, past_s, pts, schedule) if correction else None
            contact = hand_object_distance(past_s, pts) if self.net.config.contact_inputs \
                else None
            rep = type(frame)(frame.origin.repeat_interleave(samples, 0),
                              frame.yaw.repeat_interleave(samples, 0))  # one per sample
            planned, plan_tokens = self._plan(past, shown, rep, plan, samples)
            direct = None
            if lead is not None:
                assert self.direct is not None, "a blended window needs the direct forecaster"
                # The direct forecast held like the rollout's (the hold's radius, the same
                # points): blending two held objects keeps the object still.
                direct = lead.direct if lead.direct is not None else hold_until_touched(
                    past, self.direct.forecast(past, points=shown), shown, hold).repeat(samples)
            shape = (feats.shape[0], PAST + FUTURE, feats.shape[-1])
            job = sampling.start(self.net, schedule, Condition(feats, pts, contact, shape_emb,
                                                                     history, plan_tokens),
                                 shape,
                                 generator, x0_hook=hook, ddim=ddim, temperature=temperature)
        out = yield job
        with torch.no_grad(), section("window: finish"):
            m = Motion.from_features(target.denormalize(out.x0)).frame_slice(PAST)
            m = hold_until_touched(past_s, m, pts, hold)
            future = from_canonical(m, rep)
            pasts = past.repeat(samples)
            if pace != 1:
                future = paced(pasts, future, pace)
            if seam:
                future = seamed(pasts, future)
            own = future  # what the next window reads: the rollout's own frames
            if lead is not None and direct is not None:
                future, ended = self._blend(future, direct, lead.first_frame, hook)
                if ended:  # the later windows continue the blended forecast
                    own = future
            known = context.repeat(samples) if self.context_frames > PAST else pasts
            next_past = known.cat(own).frame_slice(-self.context_frames)
            next_points = points.repeat_interleave(samples, 0) if samples > 1 else points
        return WindowResult(future, 0, 0, out.hook_steps,
                            reference=hook.reference_name() if hook else None,
                            next_past=next_past, next_points=next_points, direct=direct,
                            plan=planned)

    def _plan(self, past: Motion, shown: torch.Tensor, frame: CanonicalFrame,
              plan: Lead | None, samples: int
              ) -> tuple[Motion | None, torch.Tensor | None]:
        """``frame``: the past's canonical frame, one per sample (B*S). For a model with a
        plan: the direct forecast (B*S, M) of the request's past that
        the plan tokens read (``plan.direct``, or made of this window's past when that is
        None) and this window's tokens (``plan_condition``, every flag 0 without a
        ``plan``: past the direct forecast's frames). (None, None) for a model without."""
        c = self.network.config
        if not c.plan:
            return None, None
        if plan is None:
            tokens = torch.zeros(past.joints.shape[0] * samples, c.plan, c.features + 1)
            return None, tokens
        assert self.direct is not None, "a model with a plan needs the direct forecaster"
        direct = plan.direct if plan.direct is not None else \
            self.direct.forecast(past, points=shown).repeat(samples)
        return direct, plan_condition(direct, plan.first_frame, frame, self.normalizer, c.plan,
                                      c.plan_stride)

    @staticmethod
    def _blend(future: Motion, direct: Motion, first_frame: int, hook: Any
               ) -> tuple[Motion, bool]:
        """A window's frames (B*S, F), frames ``first_frame`` + 1 ... of the forecast,
        blended toward the direct forecast (B*S, N) with its ramp's weights
        (``model.nets.horizon.ramp_weights``), then settled by the window's hook where it
        has a ``settle`` (guidance's push out of the body, on the frames the blend moved);
        and whether the blend ends in it (its last frame the direct forecast's)."""
        n = direct.frames
        assert first_frame + future.frames <= n, (first_frame, future.frames, n)
        w = ramp_weights(first_frame, future.frames, n).to(future.joints.dtype)
        part = direct.frame_slice(first_frame, first_frame + future.frames)
        blended = blend_frames(future, part, w)
        settle = getattr(hook, "settle", None)
        if settle is not None:
            blended = settle(blended, first_frame)
        return blended, bool(w[-1] == 1)

    def run_here(self, window: Window) -> WindowResult:
        """Drive a window on the calling thread (the runner when none is given)."""
        with torch.no_grad():
            job = next(window)
            while job.result is None:
                sampling.step(self.net, [job])
            return finish_window(window, job.result)

    def predict_window(
        self,
        past: Motion,
        points: torch.Tensor,
        *,
        samples: int = 1,
        steps: int = DEFAULT_STEPS,
        generator: torch.Generator | None = None,
        ddim: bool = False,
        correction: Correction | None = None,
        temperature: float = 1.0,
        hold: float = 0.0,
        pace: float = 1.0,
        lead: Lead | None = None,
        seam: bool = False,
        plan: Lead | None = None,
        run: Runner | None = None,
    ) -> WindowResult:
        """Forecast F future frames after each past.

        Args:
            past: (B, >= H) past frames in the world; the last H are used.
            points: (B, P, 3) object-frame surface points of each window's object.
            samples: S samples per past, drawn as one batch.
            steps: reverse steps (the schedule respaced to this many).
            correction: the interaction correction (None: off).
            temperature: scales the sampler's noise (1: the model's distribution).
            hold: an object no forecast wrist comes within this many metres of stays at
                its last pose (``model.geometry.hold_until_touched``; 0: off).
            pace: the future played at this fraction of its forecast speed (``paced``; 1:
                as forecast).
            lead: the window blended toward the direct forecast (``Lead``; None: not).
            seam: the window made to start where its past was going (``seamed``).
            plan: for a model with a plan, the direct forecast its plan tokens read and the
                window's first frame in it (``Lead``; ``direct`` None: made of this past;
                None: no plan, every token's flag 0).
            run: drives the window (``run_here`` when None; a batcher's runner shares the
                network with other requests).
        Returns:
            WindowResult whose ``future`` is (B*S, F), element-major.
        """
        return (run or self.run_here)(self.window(
            past, points, samples=samples, steps=steps, generator=generator, ddim=ddim,
            correction=correction, temperature=temperature, hold=hold, pace=pace, lead=lead,
            seam=seam, plan=plan))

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
        correction: Correction | None = None,
        temperature: float = 1.0,
        hold: float = 0.0,
        pace: float = 1.0,
        blend: bool = False,
        seam_from: int | None = None,
        run: Runner | None = None,
    ) -> Iterator[WindowResult]:
        """Yield each window of a ``horizon``-frame forecast as soon as it exists.

        The last H generated frames become the next past. Each of the S samples continues
        its own trajectory. ``pace`` < 1: every window after the first is played at that
        fraction of the speed it was forecast at (``paced``), the slowed frames becoming
        the next past, so the motion slows window by window (the point forecast's hedge
        against a future it cannot see: ``docs/generalisation.md``). ``blend``: the first N
        frames (the direct forecaster's, ``self.direct``) drawn toward its forecast of the
        past (held by ``hold`` as the rollout is), frame t by t / N (``Lead``): each window
        as sampled, its next past the rollout's own frames, until the blend's last window,
        whose blended frames (the last the direct forecast's) the later windows continue.
        Every tensor operation runs inside ``run`` (see ``predict_window``), none on the
        iterating thread.
        ``seam_from``: every window that starts at or after this frame of the forecast is made
        to start where the motion was going (``seamed``; None: none): past frame 100 the
        rollout's own pasts make its window joins jump (``docs/generalisation.md``).
        A model with a plan (``DenoiserConfig.plan``) reads the direct forecaster's forecast
        of the request's past (``self.direct``, not held) over each window's frames, and
        none past its end.
        """
        if horizon < 1:
            raise ValueError("horizon must be >= 1")
        if not 0 < pace <= 1:
            raise ValueError(f"pace must be in (0, 1], got {pace}")
        if blend and self.direct is None:
            raise ValueError("blend needs the direct forecaster (Predictor.direct)")
        span = self.direct.config.frames if blend and self.direct is not None else 0
        g = torch.Generator().manual_seed(seed)
        history, pts = past, points
        produced, index, per_past = 0, 0, samples
        direct: Motion | None = None
        planned: Motion | None = None  # for a model with a plan: the direct forecast it reads
        plans = bool(self.network.config.plan)
        if plans and self.direct is None:
            raise ValueError("a model with a plan needs the direct forecaster (Predictor.direct)")
        while produced < horizon:
            start = time.perf_counter()
            lead = Lead(direct, produced) if produced < span else None
            r = self.predict_window(history, pts, samples=per_past, steps=steps, generator=g,
                                    ddim=ddim, correction=correction, temperature=temperature,
                                    hold=hold, pace=pace if index > 0 else 1.0, lead=lead,
                                    seam=seam_from is not None and produced >= seam_from,
                                    plan=Lead(planned, produced) if plans else None, run=run)
            direct, planned = r.direct, r.plan
            take = min(FUTURE, horizon - produced)
            fut = r.future if take == FUTURE else r.future.frame_slice(0, take)
            yield WindowResult(fut, index, produced, r.corrections,
                               time.perf_counter() - start, r.reference)
            assert r.next_past is not None and r.next_points is not None
            history, pts, per_past = r.next_past, r.next_points, 1
            produced += take
            index += 1
