"""``python -m model evaluate``: the forecast table on a split (``crossval`` runs it per fold).

Rows: zero velocity, constant velocity, diffusion without correction; at 25 future frames
(one window) and 100 (autoregressive rollout); Best-of-Many at 1, 5 and 10 samples (the first
k of the same 10 samples); with a corrector, the ablation variants (full InterDiff, without
the relative reference, without the schedule); physics guidance alone and after the corrector
(``model/guidance.py``; each object's windows run with its SDF grid). Windows start every
``--stride`` frames of the val sequences (``--long-stride`` beyond one window); the table
says how many there were.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from model import baselines, metrics
from model.body import CapsuleBody
from model.consensus import medoids, sample_means
from model.correction import CorrectionMode, Corrector
from model.data import omomo
from model.data.windows import make_windows, split_of
from model.diffusion.sampling import SAMPLERS
from model.guidance import Both, GuidanceConfig, GuidanceMode
from model.hoi import PAST, Motion
from model.nets.horizon import HorizonRegressor
from model.objects import SDFGrid
from model.predictor import DEFAULT_STEPS, Predictor
from model.tasks.report import format_table
from model.training.diffusion import TrainConfig

log = logging.getLogger(__name__)
# The baseline row's damping (human, object): the residual reference's defaults.
DAMPING = (TrainConfig.damping, TrainConfig.object_damping)
SDF_RESOLUTION = 64  # the service's default (INTERDIFF_SDF_RESOLUTION)


def forecast_diffusion(pred: Predictor, past: Motion, pts: torch.Tensor, horizon: int,
                       samples: int, steps: int, seed: int, batch: int = 64,
                       correction: CorrectionMode | None = None,
                       sampler: Sampler | None = None) -> Motion:
    """(B, H) pasts -> (B*S, horizon) futures, in chunks of ``batch`` windows."""
    sampler = sampler or Sampler()
    outs = []
    for s in range(0, past.joints.shape[0], batch):
        chunk = Motion(past.joints[s:s + batch], past.object_rotation[s:s + batch],
                       past.object_translation[s:s + batch])
        windows = pred.rollout(chunk, pts[s:s + batch], horizon, samples=samples,
                               steps=steps, seed=seed + s, correction=correction,
                               ddim=sampler.ddim, temperature=sampler.temperature,
                               hold=sampler.hold, pace=sampler.pace, blend=sampler.blend,
                               seam_from=sampler.seam_from)
        outs.append(Motion.concat([w.future for w in windows], 1))
    return Motion.concat(outs, 0)


def first_of(f: Motion, samples: int, k: int) -> Motion:
    """(B*S, T) element-major futures -> (B*k, T): each window's first k samples."""
    b = f.joints.shape[0] // samples
    keep = (torch.arange(b)[:, None] * samples + torch.arange(k)).reshape(-1)  # (B*k,)
    return Motion(f.joints[keep], f.object_rotation[keep], f.object_translation[keep])


@dataclass(frozen=True)
class Sampler:
    """How the forecasts are drawn: the DDPM posterior (the evaluation's default) or
    deterministic DDIM updates, the initial and per-step noise scaled by ``temperature``
    (``model.diffusion.sampling.reverse_process``); ``hold``: the radius (m) within which a
    forecast wrist must come before the object may move (``model.geometry.
    hold_until_touched``; 0: off); ``pace``: every window after the first played at this
    fraction of its forecast speed (``Predictor.rollout``; 1: off); ``blend``: the first
    frames drawn toward the predictor's direct forecast; ``seam_from``: the windows from that
    frame on made to start where the motion was going (both ``Predictor.rollout``)."""

    ddim: bool = False
    temperature: float = 1.0
    hold: float = 0.0
    pace: float = 1.0
    blend: bool = False
    seam_from: int | None = None

    @staticmethod
    def parse(name: str, temperature: float, hold: float = 0.0, pace: float = 1.0,
              blend: bool = False) -> Sampler:
        if name not in SAMPLERS or temperature < 0 or hold < 0 or not 0 < pace <= 1:
            raise ValueError(f"sampler must be ddpm or ddim, temperature and hold >= 0, pace "
                             f"in (0, 1]: {name}, {temperature}, {hold}, {pace}")
        return Sampler(name == "ddim", temperature, hold, pace, blend)

    def label(self) -> str:
        """'' for the evaluation's default, else e.g. 'ddim, temperature 0, hold 20 cm'."""
        if self == Sampler():
            return ""
        hold = f", hold {self.hold * 100:g} cm" if self.hold else ""
        pace = f", pace {self.pace:g}" if self.pace != 1 else ""
        blend = ", blended with the direct forecast" if self.blend else ""
        seam = f", seams from frame {self.seam_from}" if self.seam_from is not None else ""
        return (f"{'ddim' if self.ddim else 'ddpm'}, temperature {self.temperature:g}{hold}"
                + pace + blend + seam)

    def argv(self) -> str:
        """The command-line arguments that give this sampler ('' for the default)."""
        if self == Sampler():
            return ""
        hold = f" --hold {self.hold:g}" if self.hold else ""
        pace = f" --pace {self.pace:g}" if self.pace != 1 else ""
        blend = " --blend" if self.blend else ""
        return f"--sampler {'ddim' if self.ddim else 'ddpm'} --temperature {self.temperature:g}" \
            + hold + pace + blend

    def tag(self) -> str:
        """The sampler in a cached evaluation's file name ('' for the default), e.g.
        '-ddim0-hold0.2'."""
        if self == Sampler():
            return ""
        hold = f"-hold{self.hold:g}" if self.hold else ""
        pace = f"-pace{self.pace:g}" if self.pace != 1 else ""
        blend = "-blend" if self.blend else ""
        seam = f"-seam{self.seam_from}" if self.seam_from is not None else ""
        return (f"-{'ddim' if self.ddim else 'ddpm'}{self.temperature:g}{hold}{pace}{blend}"
                + seam)


VARIANTS = ("diffusion", "full", "no-relative", "no-schedule", "guidance", "both")
# The variants whose corrector runs on its schedule (``--corrector-max-t`` applies to them).
SCHEDULED_CORRECTOR = ("full", "no-relative", "both")
VARIANT_NAMES = {"diffusion": "diffusion without correction", "full": "InterDiff (full)",
                 "no-relative": "w/o relative reference (ground only)",
                 "no-schedule": "w/o schedule (every second-half step, no gate)",
                 "guidance": "physics guidance", "both": "corrector, then guidance"}


@dataclass(frozen=True)
class PerObject:
    """A correction that needs the object's SDF grid: made per object, its windows run apart."""

    make: Callable[[SDFGrid], GuidanceMode | Both]
    corrector: Corrector | None = None  # the one it runs first, if any


Variant = CorrectionMode | PerObject | None


def correction_modes(corrector_path: Path | None, variants: list[str],
                     guidance: GuidanceConfig | None = None,
                     corrector_max_t: int | None = None) -> dict[str, Variant]:
    """Each variant's correction; ``corrector_max_t``: the corrector's schedule up to that
    original timestep (``CorrectionMode.max_t``; None: the paper's, up to T/2)."""
    corr = Corrector.load(corrector_path) if corrector_path and corrector_path.exists() else None
    g = guidance or GuidanceConfig()
    modes: dict[str, Variant] = {}
    for v in variants:
        if v == "diffusion":
            modes[v] = None
        elif v == "guidance":
            modes[v] = PerObject(lambda sdf: GuidanceMode(sdf, g))
        elif corr is None:
            log.warning("no corrector at %s: skipping variant %s", corrector_path, v)
        elif v == "both":
            first = CorrectionMode(corr, max_t=corrector_max_t)
            modes[v] = PerObject(lambda sdf, c=first: Both(c, GuidanceMode(sdf, g)), corr)
        else:
            modes[v] = CorrectionMode(corr, relative=v != "no-relative",
                                      scheduled=v != "no-schedule", max_t=corrector_max_t)
    return modes


def forecast_variant(pred: Predictor, past: Motion, pts: torch.Tensor, names: list[str],
                     horizon: int, samples: int, steps: int, seed: int, mode: Variant,
                     sdfs: dict[str, SDFGrid] | None, sampler: Sampler | None = None
                     ) -> Motion:
    """``forecast_diffusion`` under a variant; a ``PerObject`` one runs each object's windows
    with that object's grid and puts the rows back in window order (element-major)."""
    if not isinstance(mode, PerObject):
        return forecast_diffusion(pred, past, pts, horizon, samples, steps, seed,
                                  correction=mode, sampler=sampler)
    if sdfs is None or any(n not in sdfs for n in names):
        raise ValueError("guidance variants need every object's SDF grid (sdf_resolution > 0)")
    parts: list[tuple[torch.Tensor, Motion]] = []
    for name in sorted(set(names)):
        idx = torch.tensor([i for i, n in enumerate(names) if n == name])
        f = forecast_diffusion(pred, past.rows(idx), pts[idx], horizon, samples, steps, seed,
                               correction=mode.make(sdfs[name]), sampler=sampler)
        parts.append((idx, f))
    order = torch.cat([(idx[:, None] * samples + torch.arange(samples)).reshape(-1)
                       for idx, _ in parts])  # where each row of the concatenation belongs
    joined = Motion.concat([f for _, f in parts], 0)
    back = torch.empty_like(order)
    back[order] = torch.arange(len(order))
    return joined.rows(back)


def evaluate_sequences(pred: Predictor, modes: dict[str, Variant], chosen: list,
                       points: dict[str, torch.Tensor], horizons: list[int], samples: list[int],
                       steps: int, seed: int = 0, stride: int = 10, long_stride: int = 30,
                       sdfs: dict[str, SDFGrid] | None = None,
                       labels: dict[str, str] | None = None, sampler: Sampler | None = None
                       ) -> dict[str, dict[str, float]]:
    """The table's rows on the windows of ``chosen`` sequences (see module doc); with the
    objects' SDF grids, also the body's penetration into them (``metrics.SDF_NAMES``).
    ``labels``: each variant's name in the rows (default ``VARIANT_NAMES``); ``sampler``:
    how the forecasts sample (default: DDPM at temperature 1)."""
    labels = labels or guidance_labels(None, sampler)
    body = CapsuleBody()
    rows: dict[str, dict[str, float]] = {}
    max_s = max(samples)
    for h in horizons:
        # A model with a longer past (a history) also reads the frames before each window's
        # past (NaN before a recording's start); every other forecaster, the H past frames.
        lead = pred.context_frames - PAST
        w = make_windows(chosen, stride=stride if h <= 25 else long_stride, length=PAST + h,
                         lead=lead)
        context = w.motion.frame_slice(0, lead + PAST)
        past, fut = w.motion.frame_slice(lead, lead + PAST), w.motion.frame_slice(lead + PAST)
        pts = torch.stack([points[w.object_names[i]] for i in w.object_index])
        names = [w.object_names[i] for i in w.object_index]
        grids = [sdfs[n] for n in names] if sdfs and all(n in sdfs for n in names) else None
        log.info("horizon %d: %d windows", h, len(w))
        # The recorded future itself: its own plausibility figures (penetration, floating,
        # ground, skating) are the bar the forecasts' are measured against.
        m = metrics.window_metrics(metrics.Forecast(fut, 1), fut, pts, body, grids)
        rows[f"ground truth, {h} frames"] = {k: float(v.mean()) for k, v in m.items()}
        for name, fn in (("zero velocity", baselines.zero_velocity),
                         ("constant velocity", baselines.constant_velocity),
                         ("damped velocity (d={}, {})".format(*DAMPING),
                          lambda p, n: baselines.damped_velocity(p, n, *DAMPING))):
            m = metrics.window_metrics(metrics.Forecast(fn(past, h), 1), fut, pts, body, grids)
            rows[f"{name}, {h} frames"] = {k: float(v.mean()) for k, v in m.items()}
        for variant, mode in modes.items():
            t0 = time.perf_counter()
            f = forecast_variant(pred, context, pts, names, h, max_s, steps, seed, mode, sdfs,
                                 sampler)
            secs = time.perf_counter() - t0
            per = metrics.window_metrics(metrics.Forecast(f, max_s), fut, pts, body,
                                         grids)  # (B, S)
            for k in samples:
                bom = metrics.best_of_many({n: v[:, :k] for n, v in per.items()})
                name = f"{labels[variant]}, {h} frames, {k} sample{'s' if k > 1 else ''}"
                rows[name] = {n: float(v.mean()) for n, v in bom.items()}
                if k > 1:  # the one answer a caller gets: the medoid of the k samples
                    firsts = first_of(f, max_s, k)
                    pick = medoids(firsts, k)  # (B,)
                    rows[f"{labels[variant]}, {h} frames, consensus of {k}"] = {
                        n: float(v[torch.arange(len(pick)), pick].mean())
                        for n, v in per.items()}
                    # A candidate point forecast: the k samples' average.
                    m = metrics.window_metrics(metrics.Forecast(
                        sample_means(firsts, k), 1), fut, pts, body, grids)
                    rows[f"{labels[variant]}, {h} frames, mean of {k}"] = {
                        n: float(v.mean()) for n, v in m.items()}
            rows[f"_cost, {variant}, {h} frames"] = {"seconds": secs, "windows": float(len(w))}
            log.info("%s at %d frames: %.0f s", variant, h, secs)
    return rows


def evaluate(data_root: Path, checkpoint: Path, split: str, horizons: list[int],
             samples: list[int], steps: int, seed: int = 0, corrector: Path | None = None,
             variants: tuple[str, ...] = ("diffusion",), stride: int = 10,
             long_stride: int = 30, folds: int = 4, require_held_out: bool = False,
             sdf_resolution: int = SDF_RESOLUTION, guidance: GuidanceConfig | None = None,
             sampler: Sampler | None = None, corrector_max_t: int | None = None,
             direct: Path | None = None) -> dict[str, dict[str, float]]:
    """The table on ``split``: "val" (the first version's interleaved split) or "fold:I"
    (fold I of ``folds`` blocked folds; only honest for a model not trained on it). A
    checkpoint trained on some of the split's sequences is warned about, or refused with
    ``require_held_out``. ``sdf_resolution`` > 0: the objects' SDF grids, derived at that
    resolution as the service derives them (``omomo.object_sdfs``), give the body's
    penetration into them and let the guidance variants run (0: left out). ``guidance``: the
    guidance variants' config (default ``GuidanceConfig()``), named in their rows when not
    the default. ``sampler``: how the forecasts sample, named in the model rows when not
    DDPM at temperature 1 (the service's own default is its sampler policy).
    ``corrector_max_t``: the corrector's schedule up to that original timestep (None: the
    paper's, T/2), named in the rows that correct when given."""
    from model.tasks.train import data_split

    if sampler is not None and sampler.blend and direct is None:
        raise SystemExit("--blend needs the direct forecaster's checkpoint (--direct)")
    pred = Predictor.load(checkpoint, direct=direct if sampler and sampler.blend else None)
    if pred.network.config.plan and pred.direct is None:  # a plan reads the direct forecast
        if direct is None:
            raise SystemExit("a model with a plan needs the direct forecaster (--direct)")
        pred.direct = HorizonRegressor.load(direct)
    modes = correction_modes(corrector, list(variants), guidance, corrector_max_t)
    labels = guidance_labels(guidance, sampler, corrector_max_t)
    seqs = omomo.load_all(data_root / "omomo")
    if split.startswith("fold:"):
        names = data_split(data_root, folds, int(split.split(":")[1]))["val"]
    else:
        names = split_of(seqs)[split]
    correctors = {m.corrector for m in modes.values() if m is not None and m.corrector}
    checked = [("diffusion", pred.meta), *(("corrector", c.meta) for c in correctors),
               *([("direct forecaster", pred.direct.meta)] if pred.direct is not None else [])]
    for what, meta in checked:
        seen = set(meta.get("split", {}).get("train", [])) & set(names)
        if seen and require_held_out:
            raise ValueError(f"the {what} checkpoint was trained on {sorted(seen)}")
        if seen:
            log.warning("the %s checkpoint was trained on %d of these %d sequences: the "
                        "figures are not held-out figures", what, len(seen), len(names))
    chosen = [s for s in seqs if s.name in names]
    points = omomo.load_all_object_points(data_root / "omomo")
    sdfs = omomo.object_sdfs(data_root / "omomo", sdf_resolution) if sdf_resolution else None
    return evaluate_sequences(pred, modes, chosen, points, horizons, samples, steps, seed,
                              stride, long_stride, sdfs, labels, sampler)


def guidance_labels(guidance: GuidanceConfig | None, sampler: Sampler | None = None,
                    corrector_max_t: int | None = None) -> dict[str, str]:
    """The variants' row names: the sampler in every one when not the served default, the
    guidance config's words in those that guide, the corrector's schedule in those that run
    it on a schedule when not the paper's."""
    spec = guidance.spec() if guidance else ""
    how = sampler.label() if sampler else ""
    labels = {k: f"{v} ({spec})" if spec and k in ("guidance", "both") else v
              for k, v in VARIANT_NAMES.items()}
    if corrector_max_t is not None:
        labels = {k: f"{v} (corrector t <= {corrector_max_t})"
                  if k in SCHEDULED_CORRECTOR else v for k, v in labels.items()}
    return {k: f"{v} [{how}]" if how else v for k, v in labels.items()}


def main(args) -> None:
    if args.analysis:
        for k, v in correction_analysis(args.data, args.checkpoint, args.corrector, args.stride,
                                        args.steps, args.seed).items():
            print(f"| {k} | {v:.1f} |")
        return
    rows = evaluate(args.data, args.checkpoint, args.split, args.horizon, args.samples,
                    args.steps, args.seed, args.corrector, tuple(args.variants), args.stride,
                    args.long_stride, args.folds, guidance=GuidanceConfig.parse(args.guidance),
                    sampler=Sampler.parse(args.sampler, args.temperature, args.hold, args.pace,
                                          args.blend),
                    corrector_max_t=args.corrector_max_t, direct=args.direct)
    cmd = (f"python -m model evaluate --checkpoint {args.checkpoint} --split {args.split} "
           f"--corrector {args.corrector} --variants {' '.join(args.variants)} "
           f"--sampler {args.sampler} --temperature {args.temperature:g} "
           + (f"--hold {args.hold:g} " if args.hold else "")
           + (f"--pace {args.pace:g} " if args.pace != 1 else "")
           + (f"--blend --direct {args.direct} " if args.blend else "")
           + (f"--guidance {' '.join(args.guidance)} " if args.guidance else "")
           + (f"--corrector-max-t {args.corrector_max_t} "
              if args.corrector_max_t is not None else "") +
           f"--horizon {' '.join(map(str, args.horizon))} "
           f"--samples {' '.join(map(str, args.samples))} --steps {args.steps} "
           f"--stride {args.stride} --long-stride {args.long_stride}")
    print(f"`{cmd}`\n")
    print(format_table(rows))
    for name, r in rows.items():
        if name.startswith("_cost"):
            print(f"{name[6:]}: {int(r['windows'])} windows, {r['seconds']:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"command": cmd, "rows": rows}, indent=2))


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", type=Path, default=Path("checkpoints/diffusion.pt"))
    p.add_argument("--direct", type=Path, default=Path("checkpoints/horizon.pt"),
                   help="the direct forecaster that --blend draws toward")
    p.add_argument("--split", default="val",
                   help="train or val (the first version's split), or fold:I (blocked folds)")
    p.add_argument("--folds", type=int, default=4, help="number of folds for --split fold:I")
    p.add_argument("--horizon", type=int, nargs="+", default=[25, 100])
    p.add_argument("--samples", type=int, nargs="+", default=[1, 5, 10])
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    p.add_argument("--analysis", action="store_true",
                   help="decompose the full model's object error instead of the table")
    p.add_argument("--stride", type=int, default=10, help="window start spacing, 25 frames")
    p.add_argument("--long-stride", type=int, default=30, help="the same beyond one window")
    p.add_argument("--corrector", type=Path, default=Path("checkpoints/corrector.pt"))
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    add_corrector_max_t_argument(p)
    add_sampler_arguments(p)
    p.add_argument("--guidance", nargs="+", default=[], metavar="KEY=VALUE",
                   help="the guidance variants' config (model.guidance.GuidanceConfig.parse)")


@torch.no_grad()
def correction_analysis(data_root: Path, checkpoint: Path, corrector_path: Path,
                        stride: int = 20, steps: int = DEFAULT_STEPS, seed: int = 0
                        ) -> dict[str, float]:
    """Why the full model's object error is what it is, at 25 frames on the val split.

    Object translation error (mm) of: constant velocity; the corrector alone given the true
    future human (the reference chosen from the true contacts, or from the ground only);
    the corrector applied once to the diffusion's human forecast; the diffusion alone; and
    the diffusion's wrist error, which bounds a hand-relative object forecast.
    """
    from model.correction import choose_reference, contact_counts
    from model.hoi import JOINT, canonical_frame, canonical_window, to_canonical

    body = CapsuleBody()
    pred, corr = Predictor.load(checkpoint), Corrector.load(corrector_path)
    seqs = omomo.load_all(data_root / "omomo")
    names = split_of(seqs)["val"]
    chosen = [s for s in seqs if s.name in names]
    points = omomo.load_all_object_points(data_root / "omomo")
    w = make_windows(chosen, stride=stride, length=PAST + 25)
    pts = torch.stack([points[w.object_names[i]] for i in w.object_index])
    m = canonical_window(w.motion)
    truth = m.frame_slice(PAST)
    rows = torch.arange(len(w))

    def err(t: torch.Tensor) -> float:
        return float((t - truth.object_translation).norm(dim=-1).mean() * 1000)

    out = {"windows": float(len(w))}
    out["constant velocity"] = err(baselines.constant_velocity(m.frame_slice(0, PAST), 25)
                                   .object_translation)

    def corrector_on(human: torch.Tensor, ref_from: Motion | None) -> tuple[float, float]:
        joints = torch.cat([m.joints[:, :PAST], human], 1)
        rot, trans = corr.predict(joints, m.object_rotation[:, :PAST],
                                  m.object_translation[:, :PAST])
        ref = choose_reference(contact_counts(body, ref_from, pts)) if ref_from is not None \
            else torch.zeros(len(w), dtype=torch.long)
        return err(trans[rows, ref, PAST:]), float((ref > 0).float().mean() * 100)

    out["corrector, true human, reference from true contacts"], share = corrector_on(
        truth.joints, truth)
    out["windows with a marker reference (%)"] = share
    out["corrector, true human, ground only"], _ = corrector_on(truth.joints, None)
    r = pred.predict_window(w.motion.frame_slice(0, PAST), pts, steps=steps,
                            generator=torch.Generator().manual_seed(seed))
    f = to_canonical(r.future, canonical_frame(w.motion.frame_slice(0, PAST)))
    out["diffusion alone"] = err(f.object_translation)
    out["corrector once on the diffusion's human, reference from its contacts"], _ = \
        corrector_on(f.joints, Motion(f.joints, f.object_rotation, f.object_translation))
    wrists = [JOINT["l_wrist"], JOINT["r_wrist"]]
    out["diffusion wrist error (mm)"] = float(
        (f.joints[:, :, wrists] - truth.joints[:, :, wrists]).norm(dim=-1).mean() * 1000)
    return out


def add_corrector_max_t_argument(p) -> None:
    p.add_argument("--corrector-max-t", type=int, default=None, metavar="T",
                   help="run the corrector at its schedule's noise levels up to original "
                        "timestep T (default: the paper's, up to T/2 = 500)")


def add_sampler_arguments(p) -> None:
    p.add_argument("--sampler", default="ddpm", choices=SAMPLERS,
                   help="the reverse process (default: DDPM; the service serves DDIM by default)")
    p.add_argument("--temperature", type=float, default=1.0,
                   help="scales the initial and per-step noise (0 with ddim: deterministic)")
    p.add_argument("--hold", type=float, default=0.0, metavar="METRES",
                   help="hold each object still until a forecast wrist comes this near "
                        "(model.geometry.hold_until_touched; default 0: off)")
    p.add_argument("--pace", type=float, default=1.0,
                   help="play every window after the first at this fraction of its forecast "
                        "speed (Predictor.rollout; default 1: off)")
    p.add_argument("--blend", action="store_true",
                   help="blend the first 100 frames toward the direct forecaster "
                        "(Predictor.rollout; crossval trains one per fold)")
