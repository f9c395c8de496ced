"""The probes behind ``docs/generalisation.md``: what the fold models of a cross-validated
recipe do, beyond the crossval table.

    python bench/diagnose.py damping            # damped-velocity sweep, all 45 sequences
    python bench/diagnose.py still              # object error, still vs moving (fold 0)
    python bench/diagnose.py low-noise          # x0 estimate precision by noise level (fold 0)
    python bench/diagnose.py sampling           # samplers and temperatures (fold 0)
    python bench/diagnose.py folds              # DDIM point forecast and stillness gate, 4 folds
    python bench/diagnose.py hold --runs runs/crossval/long6k  # the point forecast held, 4 folds
    python bench/diagnose.py ground             # the floor and foot skating on the ground truth
    python bench/diagnose.py mirror --runs runs/crossval/w192 --folds 0 1  # mirror averaging
    python bench/diagnose.py seeds --seeds runs/crossval/w192 runs/crossval/w192s1 --folds 0
    python bench/diagnose.py hedge --runs runs/crossval/w192 --folds 0 1  # toward the last frame
    python bench/diagnose.py hedge --model checkpoints/diffusion.pt  # on its own training windows
    python bench/diagnose.py horizon --runs runs/crossval/w192 --folds 0 1  # a direct 100 frames
    python bench/diagnose.py blend --runs runs/crossval/w192  # the blend as served, settle
    python bench/diagnose.py mix --runs runs/crossval/w192  # the blend's ensemble and span
    python bench/diagnose.py direct --ensemble 1 3 5  # the direct forecaster alone, its recipe

The fold models come from ``python -m model crossval --name residual ...`` (``--runs``).
Errors in mm; windows every 20 frames on fold 0, every 10 over the folds; seeded.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from functools import partial
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import baselines  # noqa: E402
from model.body import HAND_MARKERS, BodyConfig, CapsuleBody  # noqa: E402
from model.correction import HOOK_POINTS  # noqa: E402
from model.data import default_data_root, omomo  # noqa: E402
from model.data.windows import make_windows, mirror  # noqa: E402
from model.diffusion.schedule import cosine  # noqa: E402
from model.geometry import (  # noqa: E402
    FOOT_CONTACT_HEIGHT,
    HAND_JOINTS,
    hand_object_distance,
    hold_until_touched,
    marker_object_distance,
    object_points_world,
)
from model.hoi import FUTURE, JOINT, PAST, Motion, blend, canonical_window  # noqa: E402
from model.nets.denoiser import Condition  # noqa: E402
from model.predictor import SHAPE_POINTS, Predictor, subsample_points  # noqa: E402
from model.tasks.evaluate import Sampler, forecast_diffusion  # noqa: E402
from model.tasks.train import data_split  # noqa: E402


def mm(a: torch.Tensor, b: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    return (a - b).norm(dim=-1).mean(dims) * 1000


class Fold:
    """The held-out windows of one fold and the fold's model."""

    def __init__(self, args, fold: int, stride: int) -> None:
        seqs = omomo.load_all(args.data / "omomo")
        pts = omomo.load_all_object_points(args.data / "omomo")
        names = data_split(args.data, 4, fold)["val"]
        self.w = make_windows([s for s in seqs if s.name in names], stride=stride)
        self.past, self.fut = self.w.motion.frame_slice(0, PAST), self.w.motion.frame_slice(PAST)
        self.pts = torch.stack([pts[self.w.object_names[i]] for i in self.w.object_index])
        self.pred = Predictor.load(args.runs / f"fold{fold}" / "diffusion.pt")
        self.cv = baselines.constant_velocity(self.past, 25)

    def forecast(self, samples: int = 1, **kw) -> Motion:
        return self.pred.predict_window(self.past, self.pts, samples=samples, steps=50,
                                        generator=torch.Generator().manual_seed(0), **kw).future

    def errors(self, m: Motion, samples: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S) body and object-translation errors."""
        f = self.fut.repeat(samples)
        return (mm(m.joints, f.joints, (1, 2)).reshape(-1, samples),
                mm(m.object_translation, f.object_translation, (1,)).reshape(-1, samples))


def damping(args) -> None:
    seqs = omomo.load_all(args.data / "omomo")
    w = make_windows(seqs, stride=10, length=PAST + 25)
    past = w.motion.frame_slice(0, PAST)
    fut = w.motion.frame_slice(PAST)
    print(f"{len(w)} windows, 25 frames\n\n| d | MPJPE-H | Trans. Err. |\n|---|---|---|")
    for d in (0.0, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 1.0):
        m = baselines.damped_velocity(past, 25, d, d)
        print(f"| {d} | {float(mm(m.joints, fut.joints, (0, 1, 2))):.1f} | "
              f"{float(mm(m.object_translation, fut.object_translation, (0, 1))):.1f} |")


def still(args) -> None:
    f = Fold(args, 0, 20)
    m = f.forecast(ddim=True, temperature=0.0)
    dv = baselines.damped_velocity(f.past, 25, 0.93, 0.97)
    speed = (f.past.object_translation[:, -1] - f.past.object_translation[:, -2]).norm(dim=-1)
    moved = (f.fut.object_translation[:, -1] - f.past.object_translation[:, -1]).norm(dim=-1)
    errs = {k: f.errors(x)[1][:, 0] for k, x in (("model", m), ("damped", dv), ("cv", f.cv))}
    print("| windows | model (DDIM, temperature 0) | damped velocity | constant velocity |")
    print("|---|---|---|---|")
    for name, sel in (("object still in the past", speed * 30 < 0.05),
                      ("object moving in the past", speed * 30 >= 0.05),
                      ("object still in the future", moved < 0.05)):
        print(f"| {name} ({int(sel.sum())}) | " + " | ".join(
            f"{float(e[sel].mean()):.1f}" for e in errs.values()) + " |")


@torch.no_grad()
def low_noise(args) -> None:
    f = Fold(args, 0, 20)
    pred, sched = f.pred, cosine(1000)
    pts = subsample_points(f.pts, SHAPE_POINTS, torch.Generator().manual_seed(0))
    m = canonical_window(f.w.motion)
    x = m.to_features()
    y0 = pred.target.encode(x, x[:, :PAST])
    mem = pred.net.encode(Condition(pred.normalizer.normalize(x[:, :PAST]), pts))
    still_ = (m.object_translation[:, -1] - m.object_translation[:, PAST - 1]).norm(dim=-1) < 0.05
    g = torch.Generator().manual_seed(0)
    print("| t | body | still object | moving object |\n|---|---|---|---|")
    for t in (10, 100, 300, 600, 900, 999):
        i = torch.full((len(f.w),), t)
        y_t = sched.q_sample(y0, i, torch.randn(y0.shape, generator=g)).float()
        est = Motion.from_features(pred.target.decode(pred.net.decode(y_t, i, mem),
                                                      x[:, :PAST]))
        body = mm(est.joints[:, PAST:], m.joints[:, PAST:], (0, 1, 2))
        obj = mm(est.object_translation[:, PAST:], m.object_translation[:, PAST:], (1,))
        print(f"| {t} | {float(body):.1f} | {float(obj[still_].mean()):.1f} | "
              f"{float(obj[~still_].mean()):.1f} |")


def sampling(args) -> None:
    f = Fold(args, 0, 20)
    print(f"{len(f.w)} windows\n\n| sampler | 1 sample | best of 5 |\n|---|---|---|")
    for ddim, tau in ((False, 1.0), (False, 0.5), (True, 0.0), (True, 1.0)):
        j, t = f.errors(f.forecast(5, ddim=ddim, temperature=tau), 5)
        print(f"| {'DDIM' if ddim else 'DDPM'}, temperature {tau:g} | {float(j[:, 0].mean()):.1f}"
              f" / {float(t[:, 0].mean()):.1f} | {float(j.min(1).values.mean()):.1f} / "
              f"{float(t.min(1).values.mean()):.1f} |")


def gate(f: Fold, m: Motion, radius: float, carry: bool = False,
         distance=hand_object_distance) -> Motion:
    """Hold the object at its last pose until a forecast wrist (or ``distance``'s hand
    points) comes within ``radius``."""
    return hold_until_touched(f.past, m, f.pts, radius, carry=carry, distance=distance)


BODY = CapsuleBody(BodyConfig())


def hand_markers_distance(m: Motion, points: torch.Tensor) -> torch.Tensor:
    """(B, T, M) each hand surface marker's distance to the nearest object point."""
    markers = BODY.markers(m.joints, only=list(HAND_MARKERS))
    return marker_object_distance(markers, object_points_world(m, points))


def attach(f: Fold, m: Motion, radius: float) -> Motion:
    """Where a wrist is within ``radius`` of the object in the past's last frame, the object's
    forecast translation follows that wrist's forecast displacement (rotation as forecast)."""
    last = f.past.frame_slice(-1)
    d = hand_object_distance(last, f.pts)[:, 0]  # (B, 2)
    near, which = d.amin(-1) < radius, d.argmin(-1)
    idx, rows = [JOINT[j] for j in HAND_JOINTS], torch.arange(len(which))
    wrist = m.joints[:, :, idx][rows, :, which]  # (B, F, 3)
    follow = last.object_translation + wrist - last.joints[:, 0, idx][rows, which][:, None]
    return Motion(m.joints, m.object_rotation,
                  torch.where(near[:, None, None], follow, m.object_translation))


def summarise(rows: dict[str, list[tuple[float, float, float, float]]], what: str) -> None:
    """Each row's mean ± std over the folds of (MPJPE-H, / CV, Trans. Err., / CV)."""
    print(f"| {what} | MPJPE-H @25 (mm) | / CV | Trans. Err. @25 (mm) | / CV |")
    print("|---|---|---|---|---|")
    for name, v in rows.items():
        columns = enumerate(zip(*v, strict=True))  # mm, ratio, mm, ratio
        cells = [f"{statistics.fmean(c):.{2 if i % 2 else 1}f} ± "
                 f"{statistics.stdev(c):.{2 if i % 2 else 1}f}" for i, c in columns]
        print(f"| {name} | " + " | ".join(cells) + " |")


def hold(args) -> None:
    """The point forecast (DDIM, temperature 0) held until touched, at several radii, the
    object jumping to the forecast's pose at the touch or carried on from the held pose; one
    window of 25 frames, every held-out window of each fold."""
    rows: dict[str, list[tuple[float, float, float, float]]] = {}
    for k in args.folds:
        f = Fold(args, k, 10)
        cj, ct = (float(e.mean()) for e in f.errors(f.cv))
        point = f.forecast(ddim=True, temperature=0.0)
        variants = {"point forecast": point,
                    "damped velocity (the reference)": baselines.damped_velocity(
                        f.past, 25, 0.93, 0.97)}
        for r in (0.1, 0.15, 0.2, 0.25, 0.3):
            for carry in (False, True):
                how = "carried on" if carry else "jumps"
                variants[f"held, r = {r * 100:.0f} cm, {how}"] = gate(f, point, r, carry)
        for r in (0.1, 0.15, 0.2):
            variants[f"attached to the wrist within {r * 100:.0f} cm"] = attach(f, point, r)
        for r in (0.05, 0.1, 0.15):
            variants[f"held until a hand marker is within {r * 100:.0f} cm, carried on"] = gate(
                f, point, r, True, hand_markers_distance)
        for name, m in variants.items():
            j, t = (float(e.mean()) for e in f.errors(m))
            rows.setdefault(name, []).append((j, j / cj, t, t / ct))
        print(f"fold {k}: {len(f.w)} windows", flush=True)
    summarise(rows, "point forecast / post-process")


def folds(args) -> None:
    rows: dict[str, list[tuple[float, float, float, float]]] = {}
    for k in range(4):
        f = Fold(args, k, 10)
        cj, ct = (float(e.mean()) for e in f.errors(f.cv))
        ddpm = f.forecast()
        variants = {"DDPM, temperature 1 (served)": ddpm,
                    "DDIM, temperature 0": f.forecast(ddim=True, temperature=0.0)}
        for r in (0.15, 0.2, 0.25):
            variants[f"DDPM + still-until-touched gate, r = {r * 100:.0f} cm"] = gate(f, ddpm, r)
        for name, m in variants.items():
            j, t = (float(e.mean()) for e in f.errors(m))
            rows.setdefault(name, []).append((j, j / cj, t, t / ct))
    summarise(rows, "sampler / post-process")


# The served point forecast's sampler (no correction), both arms of the mirror probe.
POINT_FORECAST = Sampler(ddim=True, temperature=0.0, hold=0.2)


def window_of(pred: Predictor, pts: torch.Tensor):
    """One window of the served point forecast of ``pred`` from a past (one DDIM step at
    temperature 0, the hold at 20 cm, no correction)."""
    s = POINT_FORECAST
    kw = dict(steps=1, ddim=s.ddim, temperature=s.temperature, hold=s.hold)
    return lambda history: pred.predict_window(history, pts, **kw).future


def mirrored_window_of(pred: Predictor, pts: torch.Tensor):
    """The mirror image of the point forecast from the mirrored past (left and right
    swapped, y reflected: ``model.data.windows.mirror``, the training's augmentation)."""
    def window(history: Motion) -> Motion:
        mp, mpts = mirror(history, pts)
        return mirror(window_of(pred, mpts)(mp), mpts)[0]
    return window


def averaged_rollout(windows, past: Motion, horizon: int) -> Motion:
    """A rollout to ``horizon`` frames whose every window is the mean of the windows that
    ``windows`` (past -> future) forecast from the same past, the object's rotation the one
    nearest the mean; each next window reads the last H frames of the averaged forecast."""
    import roma

    history, parts, made = past, [], 0
    while made < horizon:
        fs = [w(history) for w in windows]
        n = len(fs)
        f = Motion(sum(g.joints for g in fs) / n,
                   roma.special_procrustes(sum(g.object_rotation for g in fs) / n),
                   sum(g.object_translation for g in fs) / n)
        parts.append(f)
        history = history.cat(f).frame_slice(-PAST)
        made += f.frames
    return Motion.concat(parts, 1).frame_slice(0, horizon)


def load_takes(args) -> tuple[list, dict[str, torch.Tensor]]:
    """All shared OMOMO sequences and each object's points, read once per probe."""
    return (omomo.load_all(args.data / "omomo"),
            omomo.load_all_object_points(args.data / "omomo"))


def probe_windows(args, takes, k: int, horizon: int, stride: int):
    """Fold ``k``'s held-out windows of ``takes`` (``load_takes``) as the crossval table cuts
    them at ``horizon``: past, future, each window's object points and object name."""
    seqs, points = takes
    names = data_split(args.data, 4, k)["val"]
    w = make_windows([s for s in seqs if s.name in names], stride=stride, length=PAST + horizon)
    objects = [w.object_names[i] for i in w.object_index]
    pts = torch.stack([points[o] for o in objects])
    return w.motion.frame_slice(0, PAST), w.motion.frame_slice(PAST), pts, objects


def in_chunks(makers, past: Motion, pts: torch.Tensor, horizon: int, size: int = 64) -> Motion:
    """``averaged_rollout`` of the windows that ``makers`` (object points -> window) make,
    ``size`` forecast windows at a time."""
    def rows(s: int) -> Motion:
        part = slice(s, s + size)
        return Motion(past.joints[part], past.object_rotation[part],
                      past.object_translation[part])
    return Motion.concat([averaged_rollout([m(pts[s:s + size]) for m in makers], rows(s),
                                           horizon) for s in range(0, len(pts), size)], 0)


def errors_mm(m: Motion, fut: Motion) -> tuple[float, float]:
    """MPJPE-H and Trans. Err. (mm) of a forecast against the recorded future."""
    return (float(mm(m.joints, fut.joints, (1, 2)).mean()),
            float(mm(m.object_translation, fut.object_translation, (1,)).mean()))


def mirror_probe(args) -> None:
    """Test-time mirror averaging of the point forecast against the plain one, at 25 frames
    (windows every 10) and 100 (every 30), as the crossval table cuts them; MPJPE-H and
    Trans. Err. in mm, the same windows for both."""
    takes = load_takes(args)
    for k in args.folds:
        pred = Predictor.load(args.runs / f"fold{k}" / "diffusion.pt")
        for horizon, stride in ((25, 10), (100, 30)):
            past, fut, pts, _ = probe_windows(args, takes, k, horizon, stride)
            plain = forecast_diffusion(pred, past, pts, horizon, 1, 1, 0,
                                       sampler=POINT_FORECAST)
            averaged = in_chunks([partial(window_of, pred), partial(mirrored_window_of, pred)],
                                 past, pts, horizon)
            (j0, t0), (j1, t1) = errors_mm(plain, fut), errors_mm(averaged, fut)
            print(f"fold {k}, {horizon} frames, {len(pts)} windows: plain {j0:.1f} / {t0:.1f}, "
                  f"mirror-averaged {j1:.1f} / {t1:.1f} ({j1 / j0 - 1:+.1%} / "
                  f"{t1 / t0 - 1:+.1%})", flush=True)


def seeds_probe(args) -> None:
    """The point forecast of each run in ``--seeds`` (fold models of one recipe trained
    with other seeds), their spread, and the forecast of their mean (every window the mean
    of the models' windows) at 25 and 100 frames, as the crossval table cuts them; MPJPE-H
    and Trans. Err. in mm, the same windows for all."""
    takes = load_takes(args)
    for k in args.folds:
        preds = [Predictor.load(r / f"fold{k}" / "diffusion.pt") for r in args.seeds]
        for horizon, stride in ((25, 10), (100, 30)):
            past, fut, pts, _ = probe_windows(args, takes, k, horizon, stride)
            each = [errors_mm(forecast_diffusion(p, past, pts, horizon, 1, 1, 0,
                                                 sampler=POINT_FORECAST), fut) for p in preds]
            mean = errors_mm(in_chunks([partial(window_of, p) for p in preds],
                                       past, pts, horizon), fut)
            js, ts = [e[0] for e in each], [e[1] for e in each]
            print(f"fold {k}, {horizon} frames, {len(pts)} windows: "
                  + ", ".join(f"{r.name} {j:.1f} / {t:.1f}" for r, (j, t) in
                              zip(args.seeds, each, strict=True))
                  + f"; spread (max - min) {max(js) - min(js):.1f} / {max(ts) - min(ts):.1f}"
                  + (f", std {statistics.stdev(js):.1f} / {statistics.stdev(ts):.1f}"
                     if len(js) > 1 else "")
                  + f"; the models' mean {mean[0]:.1f} / {mean[1]:.1f}", flush=True)


def hedges(past: Motion, f: Motion) -> dict[str, Motion]:
    """The forecast ``f`` (B, T) drawn toward the past's last frame (zero velocity) in three
    ways: by one factor on every frame, by a factor falling linearly from 1 at the past to
    ``end`` at frame 100, and (T > 25) the first window as forecast with the later frames'
    motion after its last frame scaled."""
    t = torch.arange(1, f.frames + 1, dtype=torch.float32)
    zv = baselines.zero_velocity(past, f.frames)
    out = {"as forecast": f}
    out |= {f"every frame x {lam:g}": blend(zv, f, torch.full_like(t, lam))
            for lam in (0.9, 0.8, 0.7)}
    out |= {f"ramp to {end:g} at 100": blend(zv, f, 1 - (1 - end) * t / 100)
            for end in (0.8, 0.6, 0.4)}
    if f.frames > FUTURE:
        later = t > FUTURE
        for lam in (0.8, 0.6, 0.4):
            g = blend(f.frame_slice(FUTURE - 1, FUTURE), f, torch.where(later, lam, 1.0))
            out[f"after frame 25 x {lam:g}"] = Motion.concat(
                [f.frame_slice(0, FUTURE), g.frame_slice(FUTURE)], 1)
    return out


def baseline_mm(past: Motion, fut: Motion) -> float:
    """The MPJPE-H (mm) that issue 8's ratios divide by: constant velocity's at 25 frames,
    the better of zero and constant velocity's beyond one window."""
    both = (baselines.constant_velocity, baselines.zero_velocity)
    return min(errors_mm(b(past, fut.frames), fut)[0]
               for b in (both if fut.frames > FUTURE else both[:1]))


def hedge_probe(args) -> None:
    """The served point forecast (no correction) of each fold model in ``--runs`` drawn
    toward the past's last frame (``hedges``), at 25 frames (windows every 10) and 100
    (every 30), as the crossval table cuts them; MPJPE-H and Trans. Err. in mm, the ratio
    to the better of zero and constant velocity at 100 frames, to constant velocity at 25."""
    takes = load_takes(args)
    for k in args.folds:
        pred = Predictor.load(args.model or args.runs / f"fold{k}" / "diffusion.pt")
        for horizon, stride in ((25, 10), (100, 30)):
            past, fut, pts, _ = probe_windows(args, takes, k, horizon, stride)
            base = baseline_mm(past, fut)
            f = forecast_diffusion(pred, past, pts, horizon, 1, 1, 0, sampler=POINT_FORECAST)
            cells = []
            for name, m in hedges(past, f).items():
                j, t = errors_mm(m, fut)
                cells.append(f"{name} {j:.1f} / {t:.1f} ({j / base:.3f})")
            print(f"fold {k}, {horizon} frames, {len(pts)} windows: " + "; ".join(cells),
                  flush=True)


def shares(m: Motion, fut: Motion, pts: torch.Tensor, body: CapsuleBody) -> str:
    """The object in the body, contact floating and foot skating (%, ``model.metrics``) of a
    forecast ``m`` of the recorded future ``fut``."""
    from model import metrics

    per = metrics.window_metrics(metrics.Forecast(m, 1), fut, pts, body)
    return " / ".join(f"{float(per[n].mean()):.2f}" for n in
                      ("pene", "contact_floating", "foot_skating"))


def horizon_probe(args) -> None:
    """The direct 100-frame forecaster (``model.nets.horizon``) trained on each fold's train
    sequences (about a minute), against the fold model's point forecast in ``--runs`` (no
    correction, and as served: guidance with the object's SDF grid) and their blends
    (``ramp_blend``: the rollout's weight falling from 1 to 0 over the 100 frames), at 25
    frames (windows every 10) and 100 (every 30), as the crossval table cuts them. MPJPE-H /
    Trans. Err. in mm (the ratio to the better of zero and constant velocity at 100 frames,
    to constant velocity at 25), then the object in the body, contact floating and foot
    skating (%) as ``model.metrics`` measures them."""
    from model.guidance import GuidanceConfig, push_and_carry
    from model.nets.horizon import ramp_blend
    from model.tasks.evaluate import correction_modes, forecast_variant
    from model.training.horizon import HorizonTrainConfig, train_horizon

    takes = load_takes(args)
    sdfs = omomo.object_sdfs(args.data / "omomo", 64)
    guidance = correction_modes(None, ["guidance"])["guidance"]
    served = GuidanceConfig()
    body = CapsuleBody()
    for k in args.folds:
        pred = Predictor.load(args.runs / f"fold{k}" / "diffusion.pt")
        direct = train_horizon(args.data, data_split(args.data, 4, k),
                               cfg=HorizonTrainConfig(seed=args.horizon_seed))
        for horizon, stride in ((25, 10), (100, 30)):
            past, fut, pts, objects = probe_windows(args, takes, k, horizon, stride)
            base = baseline_mm(past, fut)
            plain = forecast_diffusion(pred, past, pts, 100, 1, 1, 0, sampler=POINT_FORECAST)
            guided = forecast_variant(pred, past, pts, objects, 100, 1, 1, 0, guidance, sdfs,
                                      POINT_FORECAST)
            whole = direct.forecast(past, 100)
            blended = ramp_blend(guided, whole)
            rows = {"rollout": plain, "direct": whole, "ramp blend": ramp_blend(plain, whole),
                    "rollout, guidance (served)": guided, "ramp blend, guidance": blended,
                    # guidance's last act (the object out of the body, the hands carried)
                    # once more, on the blended frames
                    "ramp blend, guidance, pushed after": push_and_carry(body, blended, pts,
                                                                         served)}
            cells = []
            for name, m in rows.items():
                m = m.frame_slice(0, horizon)
                j, t = errors_mm(m, fut)
                cells.append(f"{name} {j:.1f} / {t:.1f} ({j / base:.3f}), "
                             + shares(m, fut, pts, body))
            cells.append(f"ground truth {shares(fut, fut, pts, body)}")
            print(f"fold {k}, {horizon} frames, {len(pts)} windows: " + "; ".join(cells),
                  flush=True)


def blend_probe(args) -> None:
    """The served path of the blend (``Predictor.rollout`` with ``blend``; the point forecast
    with guidance, the direct forecaster trained on fold F's train sequences as the horizon
    probe trains it) under each ``--settle`` (guidance's push once more on the blended
    windows from that frame on, ``GuidanceHook.settle``; 100: never), at 25 frames (windows
    every 10; a 25-frame forecast is the first window of the 100-frame one) and 100 (every
    30), beside the same forecast not blended and the recorded future's own shares; figures
    as the horizon probe's."""
    import dataclasses

    from model.guidance import GuidanceConfig
    from model.tasks.evaluate import correction_modes, forecast_variant
    from model.training.horizon import HorizonTrainConfig, train_horizon

    takes = load_takes(args)
    sdfs = omomo.object_sdfs(args.data / "omomo", 64)
    body = CapsuleBody()
    sampler = dataclasses.replace(POINT_FORECAST, blend=True)
    served_mode = correction_modes(None, ["guidance"])["guidance"]
    for k in args.folds:
        pred = Predictor.load(args.runs / f"fold{k}" / "diffusion.pt")
        pred.direct = train_horizon(args.data, data_split(args.data, 4, k),
                                    cfg=HorizonTrainConfig(seed=args.horizon_seed))
        for horizon, stride in ((25, 10), (100, 30)):
            past, fut, pts, objects = probe_windows(args, takes, k, horizon, stride)
            base = baseline_mm(past, fut)
            served = forecast_variant(pred, past, pts, objects, horizon, 1, 1, 0,
                                      served_mode, sdfs, POINT_FORECAST)
            j, t = errors_mm(served, fut)
            cells = [f"not blended: {j:.1f} / {t:.1f} ({j / base:.3f}), "
                     + shares(served, fut, pts, body)]
            for settle in (args.settle if horizon > FUTURE else args.settle[:1]):
                for n in (args.settle_points if settle < horizon else args.settle_points[:1]):
                    mode = correction_modes(None, ["guidance"], GuidanceConfig(
                        settle=settle, settle_points=n))
                    m = forecast_variant(pred, past, pts, objects, horizon, 1, 1, 0,
                                         mode["guidance"], sdfs, sampler)
                    j, t = errors_mm(m, fut)
                    cells.append(f"settle from {settle} ({n} points): {j:.1f} / {t:.1f} "
                                 f"({j / base:.3f}), " + shares(m, fut, pts, body))
            cells.append(f"ground truth {shares(fut, fut, pts, body)}")
            print(f"fold {k}, {horizon} frames, {len(pts)} windows: " + "; ".join(cells),
                  flush=True)


def mean_of(forecasts: list[Motion]) -> Motion:
    """The forecasts' running mean, frame by frame (rotations: the one nearest the mean)."""
    mean = forecasts[0]
    for i in range(1, len(forecasts)):
        mean = blend(mean, forecasts[i], torch.full((mean.frames,), 1.0 / (i + 1)))
    return mean


def mix_probe(args) -> None:
    """The blend's two knobs, offline, on each fold's held-out windows: the direct forecaster
    as the mean of ``--ensemble`` forecasters (training seeds 0 ... n - 1, as the horizon
    probe trains them) and the ramp's span (``--spans``: the direct forecast's share of frame
    t is t / span, whole from frame span on; served: one seed, span 100; ``--pose-spans``:
    another span for the pose, ``pose_blend``; ``--anchors``: the direct forecast made again
    from the blended frames, ``re_anchored``). The rollout is the
    served one (the point forecast with guidance), blended after it is made, as
    ``ramp_blend`` does (with the push after the blend off, the served blend is that:
    ``tests/test_horizon.py``). At 25 frames (windows every 10) and 100 (every 30); MPJPE-H /
    Trans. Err. mm (the ratio as issue 8's), then the object in the body, contact floating
    and foot skating (%)."""
    from model.nets.horizon import ramp_weights
    from model.tasks.evaluate import correction_modes, forecast_variant
    from model.training.horizon import HorizonTrainConfig, train_horizon

    takes = load_takes(args)
    sdfs = omomo.object_sdfs(args.data / "omomo", 64)
    guidance = correction_modes(None, ["guidance"])["guidance"]
    body = CapsuleBody()
    for k in args.folds:
        pred = Predictor.load(args.runs / f"fold{k}" / "diffusion.pt")
        split = data_split(args.data, 4, k)
        directs = [train_horizon(args.data, split, cfg=HorizonTrainConfig(seed=s))
                   for s in range(max(args.ensemble))]
        for horizon, stride in ((25, 10), (100, 30)):
            past, fut, pts, objects = probe_windows(args, takes, k, horizon, stride)
            base = baseline_mm(past, fut)
            guided = forecast_variant(pred, past, pts, objects, horizon, 1, 1, 0, guidance,
                                      sdfs, POINT_FORECAST)
            forecasts = [d.forecast(past, 100).frame_slice(0, horizon) for d in directs]
            rows = {"rollout, guidance (served)": guided}
            for n in args.ensemble:
                mean = rows[f"direct x{n}"] = mean_of(forecasts[:n])
                for span in args.spans:
                    w = ramp_weights(0, horizon, span).to(mean.joints.dtype)
                    blended = rows[f"direct x{n}, span {span}"] = blend(guided, mean, w)
                    for anchors in args.anchors if n == 1 and horizon > FUTURE else []:
                        frames = [int(a) for a in anchors.split(",")]
                        rows[f"span {span}, re-anchored at {anchors}"] = re_anchored(
                            guided, blended, directs[0], w, frames, past)
                    for pose in args.pose_spans:
                        rows[f"direct x{n}, span {span}, pose span {pose}"] = pose_blend(
                            guided, mean, w, ramp_weights(0, horizon, pose).to(w.dtype))
            cells = []
            for name, m in rows.items():
                j, t = errors_mm(m, fut)
                cells.append(f"{name}: {j:.1f} / {t:.1f} ({j / base:.3f}), "
                             + shares(m, fut, pts, body))
            print(f"fold {k}, {horizon} frames, {len(pts)} windows: " + "; ".join(cells),
                  flush=True)


def direct_probe(args) -> None:
    """The direct forecaster alone (no fold diffusion model needed), trained per fold on the
    fold's train sequences as the horizon probe trains it, under each ``--direct-variants``
    (comma-separated ``HorizonTrainConfig`` / ``HorizonConfig`` overrides; empty: the served
    recipe) and as the mean of ``--ensemble`` of them (training seeds 0 ... n - 1, as the mix
    probe averages them), on the fold's held-out 100-frame windows (every 30 frames);
    MPJPE-H / Trans. Err. mm (the ratio to the better of zero and constant velocity), at 100
    frames and over the first 25 of them."""
    import dataclasses

    from model.nets.horizon import HorizonConfig, ramp_weights
    from model.training.horizon import HorizonTrainConfig, train_horizon

    takes = load_takes(args)
    nets = {f.name for f in dataclasses.fields(HorizonConfig)}
    for k in args.folds:
        split = data_split(args.data, 4, k)
        past, fut, pts, _ = probe_windows(args, takes, k, 100, 30)
        base = baseline_mm(past, fut)
        cells = []
        for spec in args.direct_variants:
            pairs = dict(kv.split("=") for kv in spec.split(",") if kv)
            net = {key: type(getattr(HorizonConfig(), key))(v) for key, v in pairs.items()
                   if key in nets}
            train = {key: type(getattr(HorizonTrainConfig(), key))(v)
                     for key, v in pairs.items() if key not in nets}
            forecasts = [train_horizon(args.data, split, HorizonConfig(**net),
                                       HorizonTrainConfig(**{**train, "seed": s}))
                         .forecast(past, 100, pts) for s in range(max(args.ensemble))]
            for n in args.ensemble:
                mean = mean_of(forecasts[:n])
                j, t = errors_mm(mean, fut)
                j25, _ = errors_mm(mean.frame_slice(0, 25), fut.frame_slice(0, 25))
                # Its part of the ramp blend's error bound: each frame's MPJPE-H x its share
                # t / 100 of the blend, averaged over the 100 frames.
                per_frame = mm(mean.joints, fut.joints, (2,)).mean(0)  # (100,)
                share = float((per_frame * ramp_weights(0, 100, 100)).mean())
                cells.append(f"{spec or 'served'} x{n}: {j:.1f} / {t:.1f} ({j / base:.3f}), "
                             f"first 25 {j25:.1f}, blend share {share:.1f}")
            print(f"fold {k}, 100 frames, {len(past.joints)} windows: " + "; ".join(cells),
                  flush=True)


def re_anchored(rollout: Motion, blended: Motion, direct, weight: torch.Tensor,
                anchors: list[int], past: Motion) -> Motion:
    """``blended``, the ramp blend (``weight``) of ``rollout`` (B, T) toward ``direct``'s
    forecast of ``past``, with the direct forecast made again at each anchor frame a (1-based,
    ascending) from the blend's last ``PAST`` frames up to a: frames a + 1 ... are blended
    (same ``weight``) toward that later forecast instead."""
    out = blended
    for a in anchors:
        known = past.cat(out.frame_slice(0, a))
        later = direct.forecast(known, rollout.frames - a)
        rest = blend(rollout.frame_slice(a), later, weight[a:])
        out = out.frame_slice(0, a).cat(rest)
    return out


def pose_blend(a: Motion, b: Motion, weight: torch.Tensor, pose_weight: torch.Tensor
               ) -> Motion:
    """``blend`` of ``a`` toward ``b`` with ``weight`` (T,) for the pelvis and the object, and
    ``pose_weight`` (T,) for the joints relative to the pelvis (the pose apart from where the
    body is)."""
    m = blend(a, b, weight)
    pelvis = JOINT["pelvis"]
    local_a = a.joints - a.joints[:, :, pelvis:pelvis + 1]
    local_b = b.joints - b.joints[:, :, pelvis:pelvis + 1]
    local = local_a + pose_weight[None, :, None, None] * (local_b - local_a)
    return Motion(m.joints[:, :, pelvis:pelvis + 1] + local, m.object_rotation,
                  m.object_translation)


def steps_mm(joints: torch.Tensor) -> torch.Tensor:
    """(..., T, J, 3) joints -> (..., T - 1): the joints' mean speed from each frame to the
    next, mm a frame."""
    return (joints[..., 1:, :, :] - joints[..., :-1, :, :]).norm(dim=-1).mean(-1) * 1000


def joins(args) -> None:
    """How smooth a 200-frame point forecast is across its window joins, blended and not: the
    shipped checkpoints (``checkpoints/diffusion.pt`` and ``horizon.pt``), the README's real
    pasts (held and not held), served settings without correction; the joints' mean speed
    (mm a frame) from each join's last frame to the next, the median over all frames and the
    largest step; without correction and with guidance (the box's SDF grid from its mesh, as
    served). No recorded future: smoothness only, not accuracy."""
    from model.data import examples
    from model.guidance import GuidanceMode

    pred = Predictor.load(ROOT / "checkpoints" / "diffusion.pt",
                          direct=ROOT / "checkpoints" / "horizon.pt")
    s = POINT_FORECAST
    _, sdf = examples.box_geometry(args.data)
    for name, (past, pts) in examples.in_process(args.data).items():
        for mode in (None, GuidanceMode(sdf)):
            for blended in (False, True):
                ws = pred.rollout(past, pts, 200, steps=1, ddim=s.ddim,
                                  temperature=s.temperature, hold=s.hold, blend=blended,
                                  correction=mode)
                f = torch.cat([past.joints[:, -1:]] + [w.future.joints for w in ws], 1)[0]
                speed = steps_mm(f)  # step k: frame k -> k + 1
                at = ", ".join(f"{k}: {float(speed[k]):.1f}" for k in range(0, 200, FUTURE))
                print(f"{name}, {'guidance' if mode else 'no correction'}, "
                      f"{'blended' if blended else 'plain'}: median "
                      f"{float(speed.median()):.1f} mm a frame; at the joins (past's last "
                      f"frame = 0) {at}; largest {float(speed.max()):.1f} (step "
                      f"{int(speed.argmax())})", flush=True)


def long_joins(args) -> None:
    """The same over many pasts: every shared sequence's windows every ``--stride-long``
    frames (the shipped model has seen them all: smoothness, not generalisation), a 200-frame
    point forecast with guidance as served, plain and blended; each join's mean step (mm a
    frame: the joints' mean speed from a window's last frame to the next one's first), its
    95th percentile, and the share of steps over the recordings' own 99.9th percentile of the
    same speed; and the same for 5 samples as served (DDIM at temperature 1, 3 steps), and
    both with the windows from frame 100 on seamed (``model.predictor.seamed``)."""
    import dataclasses

    from model.tasks.evaluate import correction_modes, forecast_variant

    seqs, points = load_takes(args)
    sdfs = omomo.object_sdfs(args.data / "omomo", 64)
    rec = torch.cat([steps_mm(s.joints) for s in seqs])
    limit = float(rec.quantile(0.999))
    w = make_windows(seqs, stride=args.stride_long, length=PAST)
    objects = [w.object_names[i] for i in w.object_index]
    pts = torch.stack([points[o] for o in objects])
    pred = Predictor.load(ROOT / "checkpoints" / "diffusion.pt",
                          direct=ROOT / "checkpoints" / "horizon.pt")
    mode = correction_modes(None, ["guidance"])["guidance"]
    print(f"{len(pts)} pasts; the recordings' 99.9th percentile step {limit:.1f} mm a frame",
          flush=True)
    runs = [("plain", 1, 1, POINT_FORECAST),
            ("blended", 1, 1, dataclasses.replace(POINT_FORECAST, blend=True)),
            # the served samples: DDIM at temperature 1 in 3 steps, never blended
            ("5 samples", 5, 3, dataclasses.replace(POINT_FORECAST, temperature=1.0)),
            # the windows from frame 100 on started where the motion was going (``seamed``)
            ("plain, seams from frame 100", 1, 1,
             dataclasses.replace(POINT_FORECAST, seam_from=100)),
            ("5 samples, seams from frame 100", 5, 3,
             dataclasses.replace(POINT_FORECAST, temperature=1.0, seam_from=100))]
    for label, samples, steps, sampler in runs:
        f = forecast_variant(pred, w.motion, pts, objects, 200, samples, steps, 0, mode, sdfs,
                             sampler)
        j = torch.cat([w.motion.joints[:, -1:].repeat_interleave(samples, 0), f.joints], 1)
        step = steps_mm(j)  # (B, 200)
        cells = [f"{k}: {float(step[:, k].mean()):.1f} / {float(step[:, k].quantile(0.95)):.1f}"
                 for k in range(FUTURE, 200, FUTURE)]
        within = torch.ones(200, dtype=torch.bool)
        within[FUTURE::FUTURE] = False
        print(f"{label}: at the joins (mean / 95th pct) "
              + ", ".join(cells) + f"; within windows {float(step[:, within].mean()):.1f}; "
              f"steps over the limit: joins {float((step[:, ~within] > limit).float().mean()):.1%}"
              f", within windows {float((step[:, within] > limit).float().mean()):.1%}",
              flush=True)


def ground(args) -> None:
    """The ground truth against ``docs/physics.md``'s thresholds, all 45 sequences: how high
    the capsule body's lowest point stands above z = 0, and how often its feet skate."""
    from model.body import CapsuleBody
    from model.geometry import FOOT_JOINTS, foot_skating
    from model.hoi import FPS, JOINT, Motion

    body = CapsuleBody()
    lows, skate, contact = [], 0.0, 0.0
    for s in omomo.load_all(args.data / "omomo"):
        m = Motion.from_sequences([s])
        c = body.capsules(m.joints)
        lows.append(float((torch.minimum(c.a[..., 2], c.b[..., 2]) - c.r).amin()))
        feet = m.joints[:, 1:, [JOINT[j] for j in FOOT_JOINTS], 2]
        frames = float((feet < FOOT_CONTACT_HEIGHT).sum())
        skate += float(foot_skating(m, FPS)) * frames
        contact += frames
    print(f"lowest body point above the floor, per sequence: {min(lows) * 1000:.0f} to "
          f"{max(lows) * 1000:.0f} mm; feet skating in {skate / contact:.1%} of "
          f"{int(contact)} foot-contact frames")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("probe", choices=["damping", "still", "low-noise", "sampling", "folds",
                                     "hold", "ground", "mirror", "seeds", "hedge", "horizon",
                                     "blend", "joins", "long-joins", "mix", "direct"])
    p.add_argument("--data", type=Path, default=default_data_root())
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "crossval" / "residual")
    p.add_argument("--folds", type=int, nargs="+", default=[0, 1, 2, 3],
                   help="the folds the hold, mirror, seeds, hedge and horizon probes read")
    p.add_argument("--seeds", type=Path, nargs="+", default=[],
                   help="the seeds probe's runs: one recipe's fold models, other seeds")
    p.add_argument("--model", type=Path, default=None,
                   help="the hedge probe's one checkpoint for every fold (default: --runs')")
    p.add_argument("--horizon-seed", type=int, default=0,
                   help="the horizon and blend probes' training seed for the direct "
                   "forecaster")
    p.add_argument("--stride-long", type=int, default=90,
                   help="the long-joins probe's stride between pasts (frames)")
    p.add_argument("--settle", type=int, nargs="+", default=[100, 0, 25],
                   help="the blend probe's settle settings (the first one's alone at 25 "
                   "frames: a later push leaves the first window as it is)")
    p.add_argument("--settle-points", type=int, nargs="+", default=[HOOK_POINTS],
                   help="the blend probe's counts of object points its settle pushes with")
    p.add_argument("--ensemble", type=int, nargs="+", default=[1, 3],
                   help="the mix probe's ensemble sizes of direct forecasters")
    p.add_argument("--spans", type=int, nargs="+", default=[100, 75, 50],
                   help="the mix probe's ramp spans (frames)")
    p.add_argument("--anchors", nargs="*", default=[],
                   help="the mix probe's re-anchorings, each a comma-separated list of frames: "
                   "the direct forecast made again from the blended frames up to each "
                   "(``re_anchored``), e.g. 25 25,50,75")
    p.add_argument("--pose-spans", type=int, nargs="*", default=[],
                   help="the mix probe's ramp spans for the pose (the joints relative to the "
                   "pelvis; the pelvis and the object keep --spans'), each beside every span")
    p.add_argument("--direct-variants", nargs="+", default=[""],
                   help="the direct probe's recipes, each comma-separated KEY=VALUE overrides "
                   "of HorizonTrainConfig and HorizonConfig (empty: the served one)")
    args = p.parse_args()
    torch.manual_seed(0)
    {"damping": damping, "still": still, "low-noise": low_noise, "sampling": sampling,
     "folds": folds, "hold": hold, "ground": ground, "mirror": mirror_probe,
     "seeds": seeds_probe, "hedge": hedge_probe,
     "horizon": horizon_probe, "blend": blend_probe, "joins": joins,
     "long-joins": long_joins, "mix": mix_probe, "direct": direct_probe}[args.probe](args)


if __name__ == "__main__":
    main()
