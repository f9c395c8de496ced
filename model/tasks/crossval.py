"""``python -m model crossval --name NAME [--folds K] [KEY=VALUE ...]``: a recipe's honest figures.

For each of K blocked folds by whole sequence (``model/training/folds.py``) it trains the
diffusion model (the recipe given by the config name and KEY=VALUE overrides) on the other
folds, optionally a corrector too (``--corrector-steps``), and evaluates on the held-out fold
the same table as ``evaluate``. Prints and writes (``docs/crossval/NAME.md`` and ``.json``)
each row's mean and spread over folds, and each fold's figures. Resumable: a fold whose model
is trained is not trained again, and a fold already evaluated is read back.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
import statistics
from pathlib import Path

import torch

from model import metrics
from model.guidance import GuidanceConfig
from model.predictor import DEFAULT_STEPS
from model.tasks.evaluate import (
    SCHEDULED_CORRECTOR,
    VARIANTS,
    Sampler,
    add_corrector_max_t_argument,
    add_sampler_arguments,
    evaluate,
)
from model.tasks.train import data_split, run_training

log = logging.getLogger(__name__)
RATIOS = ("mpjpe_h/cv", "mpjpe_h/best", "trans_err/cv")  # best: the better of zero and CV


def start_from(args, fold: int, run: Path) -> None:
    """With ``--start-from NAME``, a fold not yet begun starts from recipe NAME's finished
    run of the same fold (its ``last.pt``): for a recipe whose first steps are NAME's, such
    as a rollout phase after the plain recipe (``rollout_from``, whose learning rate keeps
    the plain recipe's over those steps)."""
    last = run / "diffusion" / "last.pt"
    if not args.start_from or last.exists():
        return
    source = Path("runs") / "crossval" / args.start_from / f"fold{fold}" / "diffusion" / "last.pt"
    if not source.exists():
        raise SystemExit(f"--start-from {args.start_from}: {source} is missing; run that "
                         f"recipe's fold {fold} first")
    last.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, last)
    log.info("fold %d starts from %s", fold, source)


def train_fold(args, fold: int, run: Path) -> tuple[Path, Path | None, Path | None]:
    """The fold's diffusion model, its corrector (or None) and its direct forecaster (None
    where neither the blend nor the model's plan reads one), each trained unless it exists."""
    ship = run / "diffusion.pt"
    if not ship.exists():
        start_from(args, fold, run)
        run_training(argparse.Namespace(
            what="diffusion", data=args.data, config=args.config, run=run / "diffusion",
            ship=ship, folds=args.folds, fold=fold, overrides=args.overrides, crossval=None))
    corr = None
    if args.corrector_steps:
        corr = run / "corrector.pt"
        if not corr.exists():
            run_training(argparse.Namespace(
                what="corrector", data=args.data, config="default", run=run / "corrector",
                ship=corr, folds=args.folds, fold=fold, crossval=None,
                overrides=[f"steps={args.corrector_steps}", "batch=16",
                           f"eval_every={args.corrector_steps}"]))
    direct = run / "horizon.pt" if args.blend or has_plan(ship) else None
    if direct is not None and not direct.exists():
        run_training(argparse.Namespace(
            what="horizon", data=args.data, run=None, ship=direct,
            folds=args.folds, fold=fold, crossval=None, figures=None,
            overrides=args.direct_train))
    return ship, corr, direct


def has_plan(ship: Path) -> bool:
    """Whether a diffusion checkpoint's model reads a plan (``DenoiserConfig.plan``), which
    needs the fold's direct forecaster at evaluation as blending does."""
    return bool(torch.load(ship, map_location="cpu", weights_only=False)["config"].get("plan"))


def variants_of(args) -> list[str]:
    """The evaluated variants: as asked, else the diffusion alone and, with a corrector, the
    full model."""
    if args.variants:
        return args.variants
    return ["diffusion", "full"] if args.corrector_steps else ["diffusion"]


def sampler_of(args) -> Sampler:
    return Sampler.parse(args.sampler, args.temperature, args.hold, args.pace, args.blend)


def evaluate_fold(args, fold: int, ship: Path, corr: Path | None, direct: Path | None
                  ) -> dict:
    """``evaluate`` on the held-out fold, refusing models that saw any of its takes."""
    rows = evaluate(args.data, ship, f"fold:{fold}", args.horizon, args.samples, args.steps,
                    args.seed, corr, tuple(variants_of(args)), args.stride, args.long_stride,
                    args.folds, require_held_out=True,
                    guidance=GuidanceConfig.parse(args.guidance), sampler=sampler_of(args),
                    corrector_max_t=args.corrector_max_t,
                    direct=direct)
    return {"held_out": data_split(args.data, args.folds, fold)["val"], "rows": rows}


def aggregate(per_fold: list[dict]) -> dict[str, dict[str, tuple[float, float]]]:
    """Row -> metric -> (mean, std) over folds; plus each row's MPJPE-H and Trans. Err. as a
    ratio to constant velocity at the same horizon, and MPJPE-H to the better of zero and
    constant velocity (each ratio taken per fold, then averaged)."""
    names = [n for n in per_fold[0]["rows"] if not n.startswith("_")]
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for n in names:
        out[n] = {}
        found = re.search(r"(\d+) frames", n)
        h = found.group(1) if found else ""
        cv, zv = f"constant velocity, {h} frames", f"zero velocity, {h} frames"
        for k in (*metrics.NAMES, *metrics.SDF_NAMES, *RATIOS):
            if "/" not in k and not all(k in f["rows"][n] for f in per_fold):
                continue  # a metric that some folds lack (evaluated before it existed)
            if k == "mpjpe_h/best":
                vals = [f["rows"][n]["mpjpe_h"] / min(f["rows"][cv]["mpjpe_h"],
                                                      f["rows"][zv]["mpjpe_h"])
                        for f in per_fold]
            elif "/" in k:
                base = k.split("/")[0]
                vals = [f["rows"][n][base] / f["rows"][cv][base] for f in per_fold]
            else:
                vals = [f["rows"][n][k] for f in per_fold]
            out[n][k] = (statistics.fmean(vals), statistics.stdev(vals) if len(vals) > 1 else 0)
    return out


def command_of(args, only: bool = True) -> str:
    """The command line that makes this report (with ``only``, its ``--only`` folds too)."""
    return ("python -m model crossval --name " + args.name + f" --folds {args.folds} --config "
            f"{args.config} --corrector-steps {args.corrector_steps} --horizon "
            f"{' '.join(map(str, args.horizon))} --samples {' '.join(map(str, args.samples))} "
            f"--steps {args.steps} --stride {args.stride} --long-stride {args.long_stride} "
            + (f"--variants {' '.join(args.variants)} " if args.variants else "")
            + (f"--guidance {' '.join(args.guidance)} " if args.guidance else "")
            + (f"--corrector-max-t {args.corrector_max_t} "
               if args.corrector_max_t is not None else "")
            + (sampler_of(args).argv() + " " if sampler_of(args) != Sampler() else "")
            + (f"--direct-train {' '.join(args.direct_train)} " if args.direct_train else "")
            + (f"--start-from {args.start_from} " if args.start_from else "")
            + (f"--only {' '.join(map(str, args.only))} " if only and args.only else "")
            + " ".join(args.overrides)).strip()


def reused_folds(args) -> dict[int, dict]:
    """Fold -> result, from committed reports (``--reuse``) of this very command: runs/ is
    per machine, so a report's folds need not be trained again elsewhere. A report of any
    other command is refused."""
    out: dict[int, dict] = {}
    for path in args.reuse or []:
        report = json.loads(Path(path).read_text())
        words = report["command"].split()
        numbers: list[int] = list(range(args.folds))
        if "--only" in words:
            at = words.index("--only") + 1
            end = next((i for i in range(at, len(words)) if not words[i].isdigit()), len(words))
            numbers, words = [int(w) for w in words[at:end]], words[:at - 1] + words[end:]
        if " ".join(words) != command_of(args, only=False):
            raise SystemExit(f"{path} is the report of another command:\n  {' '.join(words)}"
                             f"\nthis one is\n  {command_of(args, only=False)}")
        for fold, result in zip(numbers, report["folds"], strict=True):
            if result["held_out"] != data_split(args.data, args.folds, fold)["val"]:
                raise SystemExit(f"{path}: fold {fold} held out other takes than this data's")
            out[fold] = result
    return out


def format_report(args, per_fold: list[dict], agg: dict) -> str:
    numbers = args.only if args.only is not None else list(range(len(per_fold)))
    first = next(iter(agg.values()), {})
    cols = tuple(c for c in (*metrics.NAMES, *metrics.SDF_NAMES, *RATIOS) if c in first)
    unit = {**metrics.UNITS, **{r: "x" for r in RATIOS}}
    cmd = command_of(args)
    lines = [f"# Cross-validation: {args.name}", "", f"`{cmd}`", "",
             f"{args.folds} blocked folds by whole sequence"
             + (f" (of them: {', '.join(map(str, numbers))})" if args.only else "")
             + "; mean ± std over folds. Units: "
             "mm, Rot. Err. 1e-3 quaternion L1, Pene. and contact floating %; ratios (x) to "
             "constant velocity (cv) and to the better of zero and constant velocity (best), "
             "taken per fold.", "",
             "| method | " + " | ".join(f"{c} ({unit[c]})" for c in cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for n, r in agg.items():
        cells = [f"{r[c][0]:.2f} ± {r[c][1]:.2f}" if "/" in c else f"{r[c][0]:.1f} ± {r[c][1]:.1f}"
                 for c in cols]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += ["", "Per fold, MPJPE-H (mm) and Trans. Err. (mm):", "",
              "| method | " + " | ".join(f"fold {i}" for i in numbers) + " |",
              "|---" * (len(per_fold) + 1) + "|"]
    for n in agg:
        lines.append(f"| {n} | " + " | ".join(
            f"{f['rows'][n]['mpjpe_h']:.1f} / {f['rows'][n]['trans_err']:.1f}"
            for f in per_fold) + " |")
    lines += ["", "Held-out sequences:", ""]
    for i, f in zip(numbers, per_fold, strict=True):
        windows = {k[6:]: int(v["windows"]) for k, v in f["rows"].items()
                   if k.startswith("_cost")}
        lines.append(f"- fold {i}: {', '.join(f['held_out'])} (windows: {windows})")
    return "\n".join(lines)


def fold_result(args, fold: int) -> dict:
    """Fold ``fold``'s evaluation (trained and evaluated if not yet, then cached): the
    held-out sequences and the table's rows."""
    run = Path("runs") / "crossval" / args.name / f"fold{fold}"
    asked = "-" + "-".join(args.variants) if args.variants else ""
    if {"guidance", "both"} & set(variants_of(args)):  # every setting in the name
        spec = GuidanceConfig.parse(args.guidance).spec(full=True)
        asked += "-" + re.sub(r"[^a-z0-9.]+", "_", spec)
    if args.corrector_max_t is not None and set(SCHEDULED_CORRECTOR) & set(variants_of(args)):
        asked += f"-cmax{args.corrector_max_t}"
    asked += sampler_of(args).tag()
    if args.horizon != [25, 100] or args.samples != [1, 5]:
        asked += f"-h{'_'.join(map(str, args.horizon))}-s{'_'.join(map(str, args.samples))}"
    cached = run / f"eval-{args.steps}-c{args.corrector_steps}{asked}.json"
    if cached.exists():  # read back: the fold's model is not needed
        return json.loads(cached.read_text())
    result = evaluate_fold(args, fold, *train_fold(args, fold, run))
    cached.write_text(json.dumps(result, indent=1))
    return result


def main(args) -> None:
    folds = args.only if args.only is not None else range(args.folds)
    reused = reused_folds(args)
    per_fold = [reused[fold] if fold in reused else fold_result(args, fold) for fold in folds]
    if args.only is not None and len(args.only) == 1:
        return
    agg = aggregate(per_fold)
    text = format_report(args, per_fold, agg)
    print(text)
    out = args.out or Path("docs") / "crossval" / f"{args.name}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    command = text.split("`")[1]
    out.with_suffix(".json").write_text(json.dumps(
        {"command": command, "folds": per_fold, "mean_std": agg}, indent=1))


def add_arguments(p) -> None:
    p.add_argument("--name", required=True, help="the recipe's name (runs/crossval/NAME)")
    p.add_argument("--folds", type=int, default=4)
    p.add_argument("--only", type=int, nargs="+", default=None,
                   help="train and evaluate these folds only (more than one: their report)")
    p.add_argument("--config", default="default", help="named network config")
    p.add_argument("--corrector-steps", type=int, default=0,
                   help="also train a corrector per fold for this many steps (0: none)")
    p.add_argument("--horizon", type=int, nargs="+", default=[25, 100])
    p.add_argument("--samples", type=int, nargs="+", default=[1, 5])
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stride", type=int, default=10)
    p.add_argument("--long-stride", type=int, default=30)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--start-from", default=None, metavar="NAME",
                   help="each fold not yet begun starts from recipe NAME's finished run of it")
    p.add_argument("--reuse", type=Path, nargs="+", default=None, metavar="JSON",
                   help="committed reports of this same command whose folds are read, not run")
    p.add_argument("--variants", nargs="+", default=None, choices=VARIANTS,
                   help="the evaluated variants (default: diffusion, and full with a corrector)")
    add_corrector_max_t_argument(p)
    add_sampler_arguments(p)
    p.add_argument("--guidance", nargs="+", default=[], metavar="KEY=VALUE",
                   help="the guidance variants' config (model.guidance.GuidanceConfig.parse)")
    p.add_argument("--direct-train", nargs="+", default=[], metavar="KEY=VALUE",
                   help="with --blend: the direct forecaster's training overrides "
                        "(model.training.horizon; default its shipped recipe)")
    p.add_argument("overrides", nargs="*", help="KEY=VALUE for the diffusion recipe")
