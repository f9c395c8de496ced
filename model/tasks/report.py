"""``python -m model data-report``: what the data holds, the body calibration, the baselines."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from model import baselines, metrics
from model.body import CapsuleBody
from model.data import omomo, skeleton
from model.data.windows import make_windows, split_of
from model.geometry import marker_object_distance, object_points_world
from model.hoi import FUTURE, PAST, Motion

log = logging.getLogger(__name__)


def body_calibration(seqs, points: dict[str, torch.Tensor], body: CapsuleBody) -> dict[str, float]:
    """On frames labelled contact: nearest-marker distance and object points inside the body."""
    dists, inside, inside_all = [], [], []
    for s in seqs:
        m = Motion.from_sequences([s])
        wp = object_points_world(m, points[s.object_name])
        d = marker_object_distance(body.markers(m.joints), wp).min(-1).values[0]  # (T,)
        pen = (body.signed_distance(m.joints, wp) < 0).float().mean(-1)[0]  # (T,)
        c = s.contact
        dists.append(d[c])
        inside.append(pen[c])
        inside_all.append(pen)
    d, p, pa = torch.cat(dists), torch.cat(inside), torch.cat(inside_all)
    return {"contact_frames": int(d.numel()),
            "marker_dist_median_mm": float(d.median() * 1000),
            "marker_dist_p90_mm": float(d.quantile(0.9) * 1000),
            "within_2cm_pct": float((d < 0.02).float().mean() * 100),
            "within_5cm_pct": float((d < 0.05).float().mean() * 100),
            "pene_contact_pct": float(p.mean() * 100),
            "pene_all_pct": float(pa.mean() * 100)}


def baseline_table(val_seqs, points: dict[str, torch.Tensor], body: CapsuleBody,
                   stride: int = 5) -> dict[str, dict[str, float]]:
    w = make_windows(val_seqs, stride=stride)
    past, future = w.motion.frame_slice(0, PAST), w.motion.frame_slice(PAST)
    pts = torch.stack([points[w.object_names[i]] for i in w.object_index])
    out = {}
    for name, fn in (("zero velocity", baselines.zero_velocity),
                     ("constant velocity", baselines.constant_velocity)):
        m = metrics.window_metrics(metrics.Forecast(fn(past, FUTURE), 1), future, pts, body)
        out[name] = {k: float(v.mean()) for k, v in m.items()}
    out["_windows"] = {"count": float(len(w))}
    return out


def format_table(rows: dict[str, dict[str, float]], cols=metrics.NAMES) -> str:
    head = "| method | " + " | ".join(f"{c} ({metrics.UNITS[c]})" for c in cols) + " |"
    sep = "|---" * (len(cols) + 1) + "|"
    lines = [head, sep]
    for name, r in rows.items():
        if name.startswith("_"):
            continue
        lines.append(f"| {name} | " + " | ".join(f"{r.get(c, float('nan')):.1f}" for c in cols)
                     + " |")
    return "\n".join(lines)


def data_report(root: Path) -> str:
    body = CapsuleBody()
    out = [f"# Data report ({root})", ""]
    omomo_root = root / "omomo"
    if (omomo_root / "sequences").exists():
        seqs = omomo.load_all(omomo_root)
        points = omomo.load_all_object_points(omomo_root)
        split = split_of(seqs)
        frames = sum(len(s) for s in seqs)
        contact = sum(int(s.contact.sum()) for s in seqs) / frames
        out += ["## omomo", "",
                f"sequences {len(seqs)} (train {len(split['train'])}, val {len(split['val'])}),"
                f" frames {frames}, objects {len(points)}, object contact {contact:.1%}",
                f"val sequences: {', '.join(split['val'])}", ""]
        cal = body_calibration(seqs, points, body)
        out += ["### Body surface calibration (capsule body, default radii)", "",
                "| figure | value |", "|---|---|"]
        out += [f"| {k} | {v:.1f} |" for k, v in cal.items()]
        val = [s for s in seqs if s.name in split["val"]]
        table = baseline_table(val, points, body)
        out += ["", f"### Sanity forecasters, val split, {FUTURE} future frames "
                f"({int(table['_windows']['count'])} windows, stride 5)", "",
                format_table(table), ""]
    else:
        out += [f"omomo: not found under {root}", ""]
    skel = root / "hoi-skeleton"
    if skel.exists():
        out += ["## hoi-skeleton", "", "| sequence | frames | contact |", "|---|---|---|"]
        for f in sorted(skel.glob("*.data")):
            s = skeleton.load_sequence(f)
            out.append(f"| {s.name} | {len(s)} | {float(s.contact.float().mean()):.1%} |")
        out += ["", "Layout skeleton21 (21 joints); 15 map to SMPL joints, the model does not "
                "serve this layout.", ""]
    return "\n".join(out)
