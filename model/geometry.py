"""Contact and penetration between the body and an object, batched in torch.

Shape letters: B batch, T frames, M markers, P object points.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from model import body_kernels
from model.body import (
    BONE,
    HAND_MARKERS,
    RING_TABLE,
    SURFACE_PER_CAPSULE,
    CapsuleBody,
    Capsules,
    capsule_sdf_below,
    capsules_near,
)
from model.hoi import FPS, JOINT, Motion
from model.objects import SDFGrid

CONTACT_THRESHOLD = 0.02  # m: a marker this close to the object's points touches it


def object_points_world(m: Motion, points: torch.Tensor) -> torch.Tensor:
    """Object-frame points (P, 3) or (B, P, 3) posed by m -> (B, T, P, 3) world points."""
    if points.ndim == 2:
        points = points[None].expand(m.joints.shape[0], -1, -1)
    return (torch.einsum("btij,bpj->btpi", m.object_rotation, points)
            + m.object_translation[:, :, None])


def marker_object_distance(markers: torch.Tensor, object_points: torch.Tensor,
                           ceiling: float | None = None) -> torch.Tensor:
    """Each marker's distance to the nearest object point: (B,T,M,3), (B,T,P,3) -> (B,T,M);
    with a ``ceiling`` (m), distances above it read as it (for tests against a threshold no
    higher: the compiled loop then skips the markers far from the object)."""
    if body_kernels.applies(markers, object_points):
        return body_kernels.nearest_point_distance(
            markers, object_points, math.inf if ceiling is None else ceiling)
    d = torch.cdist(markers, object_points).amin(-1)
    return d if ceiling is None else d.clamp(max=ceiling)


def contact_state(body: CapsuleBody, m: Motion, points: torch.Tensor,
                  threshold: float = CONTACT_THRESHOLD) -> tuple[torch.Tensor, torch.Tensor]:
    """Per frame and marker: distance to the object (B, T, M) and contact (B, T, M) bool."""
    d = marker_object_distance(body.markers(m.joints), object_points_world(m, points))
    return d, d < threshold


def object_points_inside_body(body: CapsuleBody, m: Motion, points: torch.Tensor) -> torch.Tensor:
    """(B, T, P) bool: object points inside the body."""
    return body.signed_distance(m.joints, object_points_world(m, points)) < 0


def markers_inside_object(body: CapsuleBody, m: Motion, sdf: SDFGrid) -> torch.Tensor:
    """(B, T, M) signed distance of each body marker to the object, by its SDF grid."""
    markers = body.markers(m.joints)  # (B, T, M, 3), world
    local = torch.einsum("btji,btmj->btmi", m.object_rotation,
                         markers - m.object_translation[:, :, None])  # R^T (x - t)
    return sdf.query(local)


HAND_JOINTS = ("l_wrist", "r_wrist")
HAND_REACH = 1.0  # m: hand-object distances are clipped here (farther is just "far")


def hand_object_distance(m: Motion, points: torch.Tensor) -> torch.Tensor:
    """(B, T) frames and (B, P, 3) object points -> (B, T, 2): each wrist's distance to the
    nearest object surface point, clipped at HAND_REACH (the denoiser's contact input)."""
    wrists = m.joints[:, :, [JOINT[j] for j in HAND_JOINTS]]  # (B, T, 2, 3)
    return marker_object_distance(wrists, object_points_world(m, points), HAND_REACH)


def hold_until_touched(past: Motion, future: Motion, points: torch.Tensor, radius: float,
                       carry: bool = True,
                       distance: Callable[[Motion, torch.Tensor], torch.Tensor]
                       = hand_object_distance) -> Motion:
    """An object nobody touches stays where it is: the forecast object held at its last
    past pose until a forecast wrist comes within ``radius`` (m) of the held object's
    surface points (or one already was in the past's last frame); the body is untouched.

    past (B, >= 1) and future (B, F) frames, points (B, P, 3) object-frame. From the first
    touched frame k on, ``carry``: the object moves as the forecast moves it from frame
    k - 1 on, starting from the held pose (no jump); else it takes the forecast's own pose
    at k. Never touched: held for all F frames. ``radius`` 0 returns ``future`` itself.
    ``distance``: (frames, points) -> (B, T, K) the hand's distances to the object (default:
    the wrists').
    """
    if radius <= 0:
        return future
    last = past.frame_slice(-1)
    frames = future.frames
    if distance is hand_object_distance and radius <= HAND_REACH and body_kernels.applies(
            past.joints, future.joints, future.object_rotation, points):
        # The same as one loop, each wrist's search ended at its first point within radius.
        hands = [JOINT[j] for j in HAND_JOINTS]
        rot, tr = body_kernels.hold(last.object_rotation[:, 0], last.object_translation[:, 0],
                                    last.joints[:, 0, hands], future.object_rotation,
                                    future.object_translation, future.joints[:, :, hands],
                                    points, radius, carry)
        return Motion(future.joints, rot.to(future.object_rotation.dtype),
                      tr.to(future.object_translation.dtype))
    held = Motion(future.joints, last.object_rotation.expand(-1, frames, -1, -1),
                  last.object_translation.expand(-1, frames, -1))
    near = distance(held, points).amin(-1) < radius  # (B, F)
    near[:, 0] |= distance(last, points).amin(-1)[:, 0] < radius
    touched = torch.cummax(near.int(), 1).values.bool()  # (B, F)
    rot, tr = future.object_rotation, future.object_translation
    if carry:  # the forecast's motion from the frame before the touch, applied to the held pose
        first = torch.where(touched.any(1), touched.int().argmax(1), 0)  # (B,)
        rows = torch.arange(len(first))  # frame k - 1 of the future is row k below
        ref_r = torch.cat([last.object_rotation, rot], 1)[rows, first]
        ref_t = torch.cat([last.object_translation, tr], 1)[rows, first]
        rot = rot @ (ref_r.transpose(-1, -2) @ last.object_rotation[:, 0])[:, None]
        tr = tr - ref_t[:, None] + last.object_translation
    return Motion(future.joints,
                  torch.where(touched[..., None, None], rot, last.object_rotation),
                  torch.where(touched[..., None], tr, last.object_translation))


# Plausibility: penetration both ways, the ground, foot skating. Shape letters as above; N
# body surface points (``CapsuleBody.surface_grid``).

HAND_CAPSULES = ("l_hand", "r_hand")
FOOT_JOINTS = ("l_foot", "r_foot")
# A foot joint this low is on the ground (OMOMO's foot joints stand at about 0.05 m), and one
# on the ground that moves faster than this across it skates. On all 45 OMOMO takes the
# ground truth skates in 5.9 % of its foot-contact frames with these two values
# (``python bench/diagnose.py ground``).
FOOT_CONTACT_HEIGHT = 0.07  # m
SKATE_SPEED = 0.3  # m/s


def body_into_object(body: CapsuleBody, m: Motion, sdf: SDFGrid,
                     scale: torch.Tensor | None = None, *, capsules: Capsules | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The body's surface inside the object, by the object's SDF grid (trilinear,
    differentiable in the motion).

    Only the capsules near the object's inside are sampled, and the grid is read only at
    their points near it (the same figures: the others' points all read zero or more).
    Returns:
        depth (B, T): the deepest body point inside the object (m; 0 when none is),
        share (B, T): the share of body surface points inside,
        hand_share (B, T): the share of the hands' surface points inside.
    """
    c = body.capsules(m.joints, scale) if capsules is None else capsules
    every = c.r.shape[-1] * SURFACE_PER_CAPSULE  # the body's surface points, N
    hand_capsules = [BONE[n] for n in HAND_CAPSULES]
    zero = m.joints.new_zeros(m.joints.shape[:2])
    box = sdf.negative_box
    if box is None:  # nothing in the grid is inside
        return zero, zero, zero
    # Only the capsules that reach, in some frame, the sphere around the part of the grid
    # that can read below zero (``SDFGrid.negative_box``); the others' points cannot be
    # inside. Where that part touches the grid's border (which sdf_grid pads, so it does not
    # for a registered object), a point beyond the grid may read from it: it reads its
    # clamp's value plus its distance out, so only a point nearer than the grid's deepest
    # value to the grid can: the sphere around the whole grid, widened by that depth, then.
    lo, hi = (torch.as_tensor(x, dtype=m.joints.dtype)
              for x in (box[:2] if box[2] else (sdf.lo, sdf.hi)))
    radius = float((hi - lo).norm()) / 2 + (0.0 if box[2] else -float(sdf.values.min()))
    if body_kernels.applies(c.a, c.b, c.r, m.object_rotation, m.object_translation):
        # The same reading as one loop, capsule by capsule and frame by frame.
        grid = (sdf.values, sdf.lo, sdf.hi, np.stack(box[:2]))
        ball = ((lo + hi).double().numpy() / 2, radius)
        depth, count, hands = body_kernels.body_inside(
            c.a, c.b, c.r, m.object_rotation, m.object_translation, RING_TABLE, grid, ball,
            hand_capsules)
        return (depth.to(zero.dtype), count.to(zero.dtype) / every,
                hands.to(zero.dtype) / (len(hand_capsules) * SURFACE_PER_CAPSULE))
    centre = torch.einsum("btij,j->bti", m.object_rotation, (lo + hi) / 2) + \
        m.object_translation  # (B, T, 3)
    near = capsules_near(c, centre, radius).flatten(0, 1).any(0)  # (K,)
    only = near.nonzero()[:, 0].tolist()
    if not only:
        return zero, zero, zero
    pts = body.surface_grid(m.joints, scale, only=only, capsules=c)  # (B, T, n, 3), world
    local = torch.einsum("btji,btnj->btni", m.object_rotation,
                         pts - m.object_translation[:, :, None])  # R^T (x - t)
    d = sdf.query_inside(local)  # (B, T, n): below zero inside, 0 elsewhere
    inside = d < 0
    hands = torch.isin(torch.tensor(only).repeat_interleave(SURFACE_PER_CAPSULE),
                       torch.tensor(hand_capsules))
    return ((-d).clamp(min=0).amax(-1), inside.float().sum(-1) / every,
            inside[..., hands].float().sum(-1) / (len(hand_capsules) * SURFACE_PER_CAPSULE))


def object_into_body(body: CapsuleBody, m: Motion, points: torch.Tensor,
                     scale: torch.Tensor | None = None, *, capsules: Capsules | None = None,
                     world: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The object's surface points inside the body (the capsules' signed distance).

    Returns depth (B, T): the deepest object point inside (m; 0 when none is), and share
    (B, T): the share of object points inside. ``capsules`` and ``world`` (the points placed
    in the world, ``object_points_world``): when known.
    """
    world = object_points_world(m, points) if world is None else world
    c = body.capsules(m.joints, scale) if capsules is None else capsules
    d = capsule_sdf_below(c, world)  # (B, T, P): only the capsules near the object measured
    return (-d).clamp(min=0).amax(-1), (d < 0).float().mean(-1)


def ground_penetration(body: CapsuleBody, m: Motion, scale: torch.Tensor | None = None, *,
                       capsules: Capsules | None = None) -> torch.Tensor:
    """(B, T): how far the body's lowest point lies below the floor z = 0 (m; 0 above it)."""
    c = body.capsules(m.joints, scale) if capsules is None else capsules
    lowest = (torch.minimum(c.a[..., 2], c.b[..., 2]) - c.r).amin(-1)
    return (-lowest).clamp(min=0)


def foot_steps(m: Motion) -> tuple[torch.Tensor, torch.Tensor]:
    """Each foot joint's move across the ground from frame to frame (B, T-1, 2, 2: m, x and
    y) and whether it is on the ground (below FOOT_CONTACT_HEIGHT) in the frame it moves into
    (B, T-1, 2): what foot skating is measured (``foot_skating``) and guided
    (``guidance.skating_energy``) on."""
    feet = m.joints[:, :, [JOINT[j] for j in FOOT_JOINTS]]  # (B, T, 2, 3)
    return feet[:, 1:, :, :2] - feet[:, :-1, :, :2], feet[:, 1:, :, 2] < FOOT_CONTACT_HEIGHT


def foot_skating(m: Motion, fps: float) -> torch.Tensor:
    """(B,): the share of foot-on-the-ground frames (a foot joint below FOOT_CONTACT_HEIGHT)
    in which that foot slides faster than SKATE_SPEED across the ground; 0 without contact.
    Needs at least two frames (speeds are frame-to-frame)."""
    step, down = foot_steps(m)
    speed = step.norm(dim=-1) * fps  # (B, T-1, 2)
    skating = (down & (speed > SKATE_SPEED)).float().sum((1, 2))
    return skating / down.float().sum((1, 2)).clamp_min(1)


@dataclass(frozen=True)
class Plausibility:
    """A window's plausibility per sample (S,): what a caller needs to judge a forecast.

    body_depth / object_depth: the deepest body point inside the object / object point
    inside the body (m); hand_inside / object_inside: the share of the hands' surface points
    inside the object / of the object's points inside the body, averaged over the frames;
    ground: the deepest the body goes below z = 0 (m); contact_marker: per sample, the index
    of the hand marker most often within ``contact`` of the object, -1 if none ever is;
    foot_skating: the share of the window's foot-on-the-ground frames in which the foot slides
    (``foot_skating``, at the model's frame rate).
    """

    body_depth: torch.Tensor
    hand_inside: torch.Tensor
    object_depth: torch.Tensor
    object_inside: torch.Tensor
    ground: torch.Tensor
    contact_marker: torch.Tensor
    foot_skating: torch.Tensor


def plausibility(body: CapsuleBody, m: Motion, points: torch.Tensor, sdf: SDFGrid,
                 contact: float) -> Plausibility:
    """The measures above for the S samples of one window: m (S, F) in the frame whose floor
    is z = 0, the object's points (S, P, 3) and SDF grid; ``contact`` (m): how near a hand
    marker must come to the object's points to touch it."""
    c = body.capsules(m.joints)  # once, for every measure below
    world = object_points_world(m, points)
    body_depth, _, hand_inside = body_into_object(body, m, sdf, capsules=c)
    object_depth, object_inside = object_into_body(body, m, points, capsules=c, world=world)
    hand = list(HAND_MARKERS)
    d = marker_object_distance(body.markers(m.joints, capsules=c, only=hand), world,
                               contact)  # (S, F, H), only what lies within ``contact`` counts
    frames = (d < contact).sum(1)  # (S, H): frames in contact per hand marker
    best = frames.argmax(-1)
    marker = torch.where(frames.amax(-1) > 0, torch.tensor(hand)[best], -1)
    return Plausibility(body_depth.amax(-1), hand_inside.mean(-1), object_depth.amax(-1),
                        object_inside.mean(-1), ground_penetration(body, m, capsules=c).amax(-1),
                        marker, foot_skating(m, FPS))
