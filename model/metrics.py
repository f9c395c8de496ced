"""Forecast metrics over the future frames, in the paper's units, and Best-of-Many.

Every metric maps (prediction, truth) of shapes (B, S, F, ...) with S samples to (B, S): one
value per window and sample; ``best_of_many`` takes the minimum over samples per window.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from model import rotations
from model.body import CapsuleBody
from model.geometry import (
    CONTACT_THRESHOLD,
    body_into_object,
    foot_skating,
    ground_penetration,
    marker_object_distance,
    object_into_body,
    object_points_world,
)
from model.hoi import FPS, Motion
from model.objects import SDFGrid

NAMES = ("mpjpe_h", "trans_err", "rot_err", "mpjpe_o", "pene", "contact_floating",
         "pene_depth", "ground", "foot_skating")
# With the objects' SDF grids: the body's penetration into the object.
SDF_NAMES = ("hand_inside", "body_depth")
UNITS = {"mpjpe_h": "mm", "trans_err": "mm", "rot_err": "1e-3", "mpjpe_o": "mm",
         "pene": "%", "contact_floating": "%", "pene_depth": "mm", "ground": "mm",
         "foot_skating": "%", "hand_inside": "%", "body_depth": "mm"}
FLOAT_THRESHOLD = 0.02  # m: truth touches, prediction farther than this from the object


@dataclass(frozen=True)
class Forecast:
    """S samples of future motion per window: each field is (B*S, F, ...), element-major."""

    motion: Motion
    samples: int


def window_metrics(pred: Forecast, truth: Motion, object_points: torch.Tensor,
                   body: CapsuleBody, sdfs: Sequence[SDFGrid] | None = None
                   ) -> dict[str, torch.Tensor]:
    """All metrics per window and sample, (B, S) each.

    ``pene`` is the share of object points inside the body and ``pene_depth`` the deepest
    (max over frames), ``ground`` the body's deepest point below z = 0, ``foot_skating`` the
    share of foot-contact frames that slide (``model.geometry``); with ``sdfs`` (one SDF grid
    per window's object) also ``hand_inside``, the share of the hands' surface inside the
    object, and ``body_depth``, the deepest body point inside it.

    Args:
        pred: S samples of the F future frames of B windows.
        truth: (B, F) true future frames.
        object_points: (B, P, 3) object-frame surface points of each window's object.
    """
    s = pred.samples
    t = truth.repeat(s)
    p = pred.motion
    b = truth.joints.shape[0]
    pts = object_points.repeat_interleave(s, 0)
    shape = (b, s)
    mpjpe = (p.joints - t.joints).norm(dim=-1).mean((-1, -2)) * 1000
    trans = (p.object_translation - t.object_translation).norm(dim=-1).mean(-1) * 1000
    rot = rotations.quat_l1(p.object_quat(), t.object_quat()).mean(-1) * 1000
    wp, wt = object_points_world(p, pts), object_points_world(t, pts)
    mpjpe_o = (wp - wt).norm(dim=-1).mean((-1, -2)) * 1000
    d_true = marker_object_distance(body.markers(t.joints), wt).min(-1).values  # (BS, F)
    d_pred = marker_object_distance(body.markers(p.joints), wp).min(-1).values
    touching = d_true < CONTACT_THRESHOLD
    floating = touching & (d_pred > FLOAT_THRESHOLD)
    floating_share = floating.float().sum(-1) / touching.float().sum(-1).clamp_min(1) * 100
    depth, inside = object_into_body(body, p, pts, world=wp)
    pene = inside.mean(-1) * 100  # the share of object points inside the body, over frames
    out = {"mpjpe_h": mpjpe, "trans_err": trans, "rot_err": rot, "mpjpe_o": mpjpe_o,
           "pene": pene, "contact_floating": floating_share,
           "pene_depth": depth.amax(-1) * 1000,
           "ground": ground_penetration(body, p).amax(-1) * 1000,
           "foot_skating": foot_skating(p, FPS) * 100}
    if sdfs is not None:
        assert len(sdfs) == b, (len(sdfs), b)
        hand, deepest = torch.zeros(b * s), torch.zeros(b * s)
        for grid in {id(g): g for g in sdfs}.values():  # each object's windows at once
            rows = torch.tensor([i * s + k for i, g in enumerate(sdfs) if g is grid
                                 for k in range(s)])
            d, _, h = body_into_object(body, Motion(p.joints[rows], p.object_rotation[rows],
                                                    p.object_translation[rows]), grid)
            hand[rows], deepest[rows] = h.mean(-1) * 100, d.amax(-1) * 1000
        out["hand_inside"], out["body_depth"] = hand, deepest
    return {k: v.reshape(shape) for k, v in out.items()}


def best_of_many(per_sample: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """(B, S) per metric -> (B,): each metric's best sample per window."""
    return {k: v.min(dim=1).values for k, v in per_sample.items()}
