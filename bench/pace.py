"""Where a 100-frame point forecast goes wrong, and what pacing its later windows does.

    python -m bench.pace --model runs/crossval/w192/fold0/diffusion.pt --fold 0
                         [--paces 1 0.6] [--hold-from 25 50]

A fold model (``python -m model crossval ...``) on its held-out fold's 100-frame windows
(every 30 frames), the point forecast as served but without correction (DDIM at temperature 0,
one step, the hold at 20 cm): per quarter of the horizon, MPJPE-H (mm) and the pelvis's mean
horizontal speed (m/s), for each pace (``Predictor.rollout``) against the recording and zero
velocity; and, unpaced, the forecast held at its pose of frame k from then on
(``--hold-from``): whether the windows after frame k add anything over standing still.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from bench.output import stamp
from model.data import default_data_root, omomo
from model.data.windows import make_windows
from model.hoi import FPS, PAST
from model.predictor import Predictor
from model.tasks.evaluate import Sampler, forecast_diffusion
from model.tasks.train import data_split

HORIZON = 100


def quarters(per_frame: torch.Tensor) -> str:
    """(B, T) -> the mean over rows and over each quarter of T, as ' / '-joined text."""
    q = per_frame.shape[1] // 4
    return " / ".join(f"{float(per_frame[:, i * q:(i + 1) * q].mean()):.2f}" for i in range(4))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--fold", type=int, required=True)
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--data", type=Path, default=default_data_root())
    ap.add_argument("--paces", type=float, nargs="+", default=[1.0, 0.6])
    ap.add_argument("--hold-from", type=int, nargs="*", default=[25, 50])
    args = ap.parse_args()
    torch.set_num_threads(1)
    pred = Predictor.load(args.model)
    held = set(data_split(args.data, args.folds, args.fold)["val"])
    seqs = [s for s in omomo.load_all(args.data / "omomo") if s.name in held]
    points = omomo.load_all_object_points(args.data / "omomo")
    w = make_windows(seqs, stride=30, length=PAST + HORIZON)
    past, fut = w.motion.frame_slice(0, PAST), w.motion.frame_slice(PAST)
    pts = torch.stack([points[w.object_names[i]] for i in w.object_index])

    def error(joints: torch.Tensor) -> torch.Tensor:  # (B, T) mm
        return (joints - fut.joints).norm(dim=-1).mean(-1) * 1000

    def speed(joints: torch.Tensor) -> torch.Tensor:  # (B, T) m/s, from the last past frame
        j = torch.cat([past.joints[:, -1:], joints], 1)[:, :, 0, :2]
        return (j[:, 1:] - j[:, :-1]).norm(dim=-1) * FPS

    print(f"{stamp()}; {args.model}, fold {args.fold}, {len(w)} windows of {HORIZON} frames\n")
    print("| forecast | MPJPE-H (mm) | per quarter | pelvis speed per quarter (m/s) |")
    print("|---|---|---|---|")
    still = past.joints[:, -1:].expand_as(fut.joints)
    for name, joints in (("recorded", fut.joints), ("zero velocity", still)):
        print(f"| {name} | {float(error(joints).mean()):.1f} | {quarters(error(joints))} | "
              f"{quarters(speed(joints))} |")
    for pace in args.paces:
        f = forecast_diffusion(pred, past, pts, HORIZON, 1, 1, 0,
                               sampler=Sampler(True, 0.0, 0.2, pace))
        e = error(f.joints)
        print(f"| pace {pace:g} | {float(e.mean()):.1f} | {quarters(e)} | "
              f"{quarters(speed(f.joints))} |")
        if pace == 1:
            for k in args.hold_from:
                kept = f.joints.clone()
                kept[:, k:] = f.joints[:, k - 1:k]
                print(f"| pace 1, held from frame {k} | {float(error(kept).mean()):.1f} | "
                      f"{quarters(error(kept))} | {quarters(speed(kept))} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
