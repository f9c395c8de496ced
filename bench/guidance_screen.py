"""The screen that chose guidance's settings (issue 11): each candidate on held-out folds.

    python -m bench.guidance_screen [--recipe residual|long6k] [--folds 0 1] [--out FILE]

For each candidate ``GuidanceConfig`` (the words below), ``python -m model crossval`` of a
recipe's fold models and per-fold correctors (trained if they are missing) evaluates the
guidance variant on each held-out fold at 100 frames, 1 sample, 50 steps (the setting of
issue 11's goals), beside no correction and the ground truth; the table gives the mean over
the folds. ``residual``: the 2,000-step recipe with DDPM, the screen of session 6
(docs/crossval/guidance-screen.md); ``long6k``: the shipped 6,000-step recipe as it is
served (the DDIM point forecast, the hold), with the candidates of session 9. Cached per fold
and config under ``runs/crossval/NAME``, so a second run only prints.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from bench.output import emit, stamp
from model.data import default_data_root
from model.guidance import GuidanceConfig
from model.tasks import crossval

# Every candidate's words are read over session 6's default (what each row says it changes
# is relative to it), so that the rows stay the configs they were when the default moves on.
SESSION6 = ("object_into_body=4 contact=4 max_t=100 iterations=2 floor=3 gap=0 margin=0 "
            "reach=0 rate=0.5 points=64 whole_body=0")
# (what it tries, its words). The first version's guidance first; the served default last.
CANDIDATES = (
    ("first version: 10 noise levels (t <= 500), equal weights, no floor step",
     "max_t=500 floor=0 object_into_body=1 contact=1 gap=0.05"),
    ("+ whole-body lift onto the floor at the last step",
     "max_t=500 floor=1 object_into_body=1 contact=1 gap=0.05"),
    ("3 noise levels (t <= 100), whole-body lift",
     "floor=1 object_into_body=1 contact=1 gap=0.05"),
    ("3 noise levels, whole-body lift held once lifted",
     "floor=2 object_into_body=1 contact=1 gap=0.05"),
    ("3 noise levels, one iteration, whole-body lift",
     "floor=1 iterations=1 object_into_body=1 contact=1 gap=0.05"),
    ("3 noise levels, per-joint floor clamp", "object_into_body=1 contact=1 gap=0.05"),
    ("3 noise levels, clamp, contact weight 4", "object_into_body=1 gap=0.05"),
    ("3 noise levels, clamp, object-out-of-body and contact weights 4", "gap=0.05"),
    ("the same, the hand pulled within 1 cm of the object (5 cm before)", "gap=0.01"),
    ("the same, contact weight 16", "gap=0.01 contact=16"),
    ("the same, the hand pulled onto the object (served from session 6)", ""),
)
# The same screen of the served recipe (session 9): a margin the object's points are pushed
# out of the body to, the Gauss-Newton step that removes a depth, the hand pulled onto the
# object in every frame the forecast brings it near (not only where the past ends holding),
# and fewer noise levels (the cost).
SERVED_CANDIDATES = (
    ("served before (session 6's choice)", ""),
    ("+ 1 cm margin, rate 2", "margin=0.01 rate=2"),
    ("+ reach 5 cm", "reach=0.05"),
    ("+ reach 10 cm", "reach=0.1"),
    ("+ 1 cm margin, rate 2, reach 5 cm", "margin=0.01 rate=2 reach=0.05"),
    ("the last noise level only", "max_t=0"),
    ("the last noise level only, 1 cm margin, rate 2, reach 5 cm",
     "max_t=0 margin=0.01 rate=2 reach=0.05"),
    ("the last noise level only, 1 cm margin, rate 2, reach 5 cm, 3 iterations",
     "max_t=0 margin=0.01 rate=2 reach=0.05 iterations=3"),
    ("+ 1 cm margin, rate 2, the object's 256 points (64 before)",
     "margin=0.01 rate=2 points=256"),
    ("+ 1 cm margin, rate 2, reach 5 cm, 256 points", "margin=0.01 rate=2 reach=0.05 points=256"),
    ("the last noise level only, 1 cm margin, rate 2, reach 5 cm, 256 points",
     "max_t=0 margin=0.01 rate=2 reach=0.05 points=256"),
    ("the last noise level only, 1 cm margin, rate 2, reach 5 cm, the whole body",
     "max_t=0 margin=0.01 rate=2 reach=0.05 whole_body=1"),
    # The pull onto the object pushes the object into the hand and arm (one Gauss-Newton
    # step follows the sum of the terms): the penetration terms weighted up against it.
    ("the last noise level only, 1 cm margin, rate 2, object out of body 16",
     "max_t=0 margin=0.01 rate=2 object_into_body=16"),
    ("the last noise level only, 1 cm margin, rate 2, reach 5 cm, object out of body 16 (served)",
     "max_t=0 margin=0.01 rate=2 reach=0.05 object_into_body=16"),
    ("the same, 3 iterations", "max_t=0 margin=0.01 rate=2 reach=0.05 object_into_body=16 "
     "iterations=3"),
    ("the same (2 iterations), body out of object 4 too",
     "max_t=0 margin=0.01 rate=2 reach=0.05 object_into_body=16 body_into_object=4"),
    ("the last noise level only, 1 cm margin, rate 2, reach 5 cm, pulled to 1 cm",
     "max_t=0 margin=0.01 rate=2 reach=0.05 gap=0.01"),
)
# name, training overrides, sampler (name, temperature, hold), candidates
RECIPES = {
    "residual": ("residual", ["steps=2000", "eval_every=500"], ("ddpm", 1.0, 0.0), CANDIDATES),
    "long6k": ("long6k", ["steps=6000", "eval_every=1000"], ("ddim", 0.0, 0.2),
               SERVED_CANDIDATES),
}
KEYS = ("mpjpe_h", "trans_err", "pene", "hand_inside", "contact_floating", "ground",
        "foot_skating")
HEAD = ("MPJPE-H mm", "Trans. mm", "object in body %", "hands in object %", "floating %",
        "below floor mm", "skating %")


def rows_for(recipe: str, folds: list[int], variant: str, words: str, data: Path
             ) -> list[dict]:
    """Each fold's evaluation rows of one variant and config (crossval's cache)."""
    name, overrides, (sampler, temperature, hold), _ = RECIPES[recipe]
    args = argparse.Namespace(
        name=name, folds=4, config="default", corrector_steps=800,
        horizon=[100], samples=[1], steps=50, seed=0, stride=10, long_stride=30, out=None,
        variants=[variant], guidance=words.split(), overrides=overrides,
        data=data, sampler=sampler, temperature=temperature, hold=hold)
    return [crossval.fold_result(args, fold)["rows"] for fold in folds]


def mean_row(per_fold: list[dict], prefix: str) -> list[float]:
    """The mean over folds of the row whose name starts with ``prefix`` (a guidance row's
    name also gives its settings, relative to the default of the day it was computed)."""
    rows = []
    for f in per_fold:
        names = [n for n in f if n.startswith(prefix) and "100 frames" in n]
        assert len(names) == 1, (prefix, names)
        rows.append(f[names[0]])
    return [statistics.fmean(r[k] for r in rows) for k in KEYS]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recipe", choices=sorted(RECIPES), default="residual")
    ap.add_argument("--folds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--data", type=Path, default=default_data_root())
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    base = rows_for(args.recipe, args.folds, "diffusion", "", args.data)
    table = [("ground truth", mean_row(base, "ground truth")),
             ("no correction", mean_row(base, "diffusion without correction"))]
    for what, change in RECIPES[args.recipe][3]:
        words = f"{SESSION6} {change}"
        per_fold = rows_for(args.recipe, args.folds, "guidance", words, args.data)
        table.append((f"{what}: `{GuidanceConfig.parse(words).spec(full=True)}`",
                      mean_row(per_fold, "physics guidance")))
    folds = " ".join(map(str, args.folds))
    lines = [f"Guidance screen, {stamp()}, folds {folds} of 4 (held out, the {args.recipe} "
             "recipe's fold models), 100 frames, 1 sample, 50 steps, mean over the folds; "
             f"`python -m bench.guidance_screen --recipe {args.recipe} --folds {folds}`", "",
             "| guidance | " + " | ".join(HEAD) + " |", "|---" * (len(HEAD) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(f"{v:.1f}" for v in vals) + " |"
              for name, vals in table]
    emit("\n".join(lines) + "\n", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
