"""Physics guidance at sampling time (issue 11): through the sampler's x0 hook, a few gradient
steps on the x0 estimate's future frames that lower the body's penetration into the object
(by the object's SDF grid), the object's into the body (the capsules' signed distance), the
body's below the floor, the gap between hand and object while the hand holds it, and (off
by default) a foot on the ground that slides across it.

The schedule is the corrector's (``correction.scheduled_steps``: late steps only) and each
term's weight fades with the noise level as the corrector's blend does (x (1 - t/T); at the
sampler's last step, whose estimate is the forecast, whole even if a one-step schedule ends
there at t = T - 1). The
past frames are never changed. With every weight zero the hook is the identity (and says it
did not apply). It composes with the interaction corrector: ``Both`` runs the corrector's
hook first, then this one. Shape letters: B rows (windows x samples), T = H + F frames.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from model import body_kernels
from model.body import (
    BONE,
    END_SEGMENTS,
    HAND_MARKERS,
    RING_TABLE,
    SURFACE_PER_CAPSULE,
    CapsuleBody,
    Capsules,
    capsule_sdf_and_normal_below,
    capsule_sdf_below_and_capsule,
)
from model.correction import (
    CONTACT,
    HOOK_POINTS,
    CorrectionHook,
    CorrectionMode,
    correct_many,
    joined,
    per_row,
    scheduled_steps,
)
from model.diffusion.sampling import Hooked, StepInfo
from model.diffusion.schedule import Schedule
from model.geometry import (
    SKATE_SPEED,
    foot_steps,
    ground_penetration,
    marker_object_distance,
    object_points_world,
)
from model.hoi import FPS, HUMAN_DIMS, JOINT, PAST, TRANSLATION_FEATURES, Motion
from model.objects import SDFGrid
from model.timing import section

# The body parts that handle objects, whose surface guidance keeps out of the object: the
# hands first (the contact term uses their points), then the forearms.
GUIDED_CAPSULES = [BONE[n] for n in ("l_hand", "r_hand", "l_forearm", "r_forearm")]
# The same first, then every other capsule (``GuidanceConfig.whole_body``).
WHOLE_BODY = GUIDED_CAPSULES + [k for k in BONE.values() if k not in GUIDED_CAPSULES]


@dataclass(frozen=True)
class Weights:
    """Each term's weight (the energies are mean squared depths and gaps, in m^2)."""

    body_into_object: float = 1.0
    object_into_body: float = 1.0
    ground: float = 1.0
    contact: float = 1.0
    skating: float = 0.0  # a foot on the ground sliding faster than SKATE_SPEED (m^2 a frame)

    def any(self) -> bool:
        # Not ``dataclasses.astuple``, which deep-copies: this is asked at every sampler step.
        return any(getattr(self, f.name) != 0 for f in dataclasses.fields(self))


Grids = SDFGrid | Sequence[tuple[SDFGrid, torch.Tensor]]  # one grid, or each with its rows


def energy(body: CapsuleBody, m: Motion, points: torch.Tensor, sdf: Grids,
           holding: torch.Tensor, weights: Weights, scale: torch.Tensor | None = None,
           gap: float = CONTACT, margin: float = 0.0, reach: float = 0.0,
           whole_body: bool = False) -> torch.Tensor:
    """The guidance energy (B,) of future frames m (B, F) in the canonical frame (floor
    z = 0): each term the mean over frames and points of squared penetration depths (m^2;
    the hands' and forearms' surface points inside the object, the object's points inside
    the body, the body's capsules below the floor) or, for rows that ``holding`` (B,) marks,
    of the hands' nearest surface point's distance to the object beyond ``gap`` (and, with
    ``reach`` > 0, in every frame whose nearest hand point is within ``reach`` of it: a
    contact the forecast itself makes). ``sdf``: the object's grid, or (grid, row indices)
    for rows of several objects. ``margin`` (m): the object-into-body term counts an object
    point as inside until it is this far out of the body (0: the surface), so that its steps
    carry points out, not just onto the surface (the body-into-object term has none: it would
    fight the contact term's pull onto the object). ``whole_body``: the body's points kept
    out of the object are every capsule's, not only the hands' and forearms'. The skating
    term: ``skating_energy``.

    The penetration and contact terms are sums over a few points of many (the points inside,
    the nearest pair): each first finds them without gradient, then measures only them with
    it (``_inside_object``, ``_inside_body``, ``_hand_gap``); the rest add nothing to the
    energy nor to its gradient, so it is the same energy and gradient as measuring every
    point, to rounding, for a fraction of the work. (With none found, a term is still a
    zero that autograd differentiates: to a zero gradient.) On the CPU (``body_kernels``
    on, the grids of one resolution) the four geometric terms and their gradient are one
    compiled loop (``_CompiledEnergy``): the same energy and gradient to float rounding."""
    c = body.capsules(m.joints, scale)  # one capsule set for every term
    grids = _stacked_grids(sdf, m.joints.shape[0])
    if grids is not None and body_kernels.compiled(m.joints, m.object_rotation, points):
        total = _CompiledEnergy.apply(
            c.a, c.b, c.r, m.object_rotation, m.object_translation,
            _compiled_terms(points, m.joints.shape[0], grids, holding, weights, gap, margin,
                            reach, whole_body))
        if weights.skating:
            total = total + weights.skating * skating_energy(m)
        return total
    total = m.joints.new_zeros(m.joints.shape[0])
    wp = object_points_world(m, points)  # (B, F, P, 3)
    arms = body.surface_grid(m.joints, only=WHOLE_BODY if whole_body else GUIDED_CAPSULES,
                             capsules=c)  # (B, F, N, 3)
    if weights.body_into_object:
        local = torch.einsum("btji,btnj->btni", m.object_rotation,
                             arms - m.object_translation[:, :, None])
        total = total + weights.body_into_object * _inside_object(sdf, local)
    if weights.object_into_body:
        total = total + weights.object_into_body * _inside_body(c, wp, margin)
    if weights.ground:
        below = (c.r - torch.minimum(c.a[..., 2], c.b[..., 2])).clamp(min=0)  # (B, F, K)
        total = total + weights.ground * (below ** 2).mean((1, 2))
    if weights.contact and (reach > 0 or bool(holding.any())):
        hands = arms[:, :, :2 * SURFACE_PER_CAPSULE]  # the two hand capsules come first
        total = total + weights.contact * _hand_gap(hands, wp, holding, gap, reach)
    if weights.skating:
        total = total + weights.skating * skating_energy(m)
    return total


# The default body, built once: its tables took 0.24 ms to build, once a window before.
DEFAULT_BODY = CapsuleBody()


def energy_and_gradient(body: CapsuleBody, features: torch.Tensor, points: torch.Tensor,
                        sdf: Grids, holding: torch.Tensor, weights: Weights,
                        scale: torch.Tensor, gap: float = CONTACT, margin: float = 0.0,
                        reach: float = 0.0, whole_body: bool = False
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """``energy`` (B,) of future frames given as canonical features (B, F, D) of bodies of
    the sizes ``scale`` (B,) (the arguments as ``energy``'s) and its gradient in those
    features (B, F, D). On the CPU (``body_kernels`` on, the grids of one resolution, no
    skating term) the capsules, the rotation, the four terms and the gradient back to the
    features are compiled loops with no torch operation between
    (``body_kernels.guidance_energy_features``); otherwise autograd's gradient of
    ``energy``. The same energy and gradient to float rounding
    (``tests/test_guidance.py``)."""
    grids = _stacked_grids(sdf, features.shape[0])
    if grids is not None and not weights.skating and body_kernels.compiled(features, points):
        return body_kernels.guidance_energy_features(
            features, scale, body.tables,
            *_compiled_terms(points, features.shape[0], grids, holding, weights, gap, margin,
                             reach, whole_body))
    with torch.enable_grad():
        leaf = features.detach().requires_grad_(True)
        e = energy(body, Motion.from_features(leaf), points, sdf, holding, weights, scale,
                   gap, margin, reach, whole_body)
        if not bool((e > 0).any()):  # nothing to lower: no gradient needed
            return e.detach(), torch.zeros_like(features)
        (grad,) = torch.autograd.grad(e.sum(), leaf)
    return e.detach(), grad


def _compiled_terms(points: torch.Tensor, rows: int,
                    grids: tuple[list[tuple[np.ndarray, ...]], list[int]],
                    holding: torch.Tensor, weights: Weights, gap: float, margin: float,
                    reach: float, whole_body: bool) -> tuple:
    """The compiled energy's arguments after the body's pose (``body_kernels.guidance_energy``
    and ``guidance_energy_features``), from ``energy``'s: each of the ``rows`` rows' object
    points (B, P, 3), the capsules kept out of the object, the surface ring, the grids
    (``_stacked_grids``), which rows hold, the four weights, the margin, gap and reach, and
    whether the contact term is measured at all."""
    return ((points if points.ndim == 3 else points[None]).expand(rows, -1, -1),
            WHOLE_BODY if whole_body else GUIDED_CAPSULES, RING_TABLE, *grids, holding,
            (weights.body_into_object, weights.object_into_body, weights.ground,
             weights.contact), margin, gap, reach,
            bool(weights.contact) and (reach > 0 or bool(holding.any())))


class _CompiledEnergy(torch.autograd.Function):
    """``energy``'s four geometric terms by one compiled loop (``body_kernels.guidance_energy``),
    which computes their gradient with them: in the capsules and the object's pose, from
    which autograd takes it on to the features (through the capsules' construction from the
    joints and the rotation's from its 6D). The same energy and gradient as the torch
    formulas to float rounding (``tests/test_guidance.py``), in a few dozen operations where
    those take several hundred."""

    @staticmethod
    def forward(ctx, a: torch.Tensor, b: torch.Tensor, r: torch.Tensor,  # type: ignore[override]
                rotation: torch.Tensor, translation: torch.Tensor, rest: tuple) -> torch.Tensor:
        e, *grads = body_kernels.guidance_energy(a, b, r, rotation, translation, *rest)
        ctx.save_for_backward(*grads)
        return e.to(translation.dtype)

    @staticmethod
    def backward(ctx, g: torch.Tensor):  # type: ignore[override]
        ga, gb, gr, grot, gtrans = ctx.saved_tensors
        g3, g4 = g[:, None, None], g[:, None, None, None]
        return ga * g4, gb * g4, gr * g3, grot * g4, gtrans * g3, None


def _stacked_grids(sdf: Grids, rows: int
                   ) -> tuple[list[tuple[np.ndarray, ...]], list[int]] | None:
    """The object grids as the compiled energy takes them (values, lo, hi, the negative box
    (2, 3), empty where no node is below zero) and each of the ``rows`` rows' index into
    them; None where they differ in resolution."""
    groups = [(sdf, None)] if isinstance(sdf, SDFGrid) else list(sdf)
    if len({g.values.shape for g, _ in groups}) > 1:
        return None
    grid_of = [-1] * rows
    for k, (_, members) in enumerate(groups):
        for i in (range(rows) if members is None else members.tolist()):
            grid_of[i] = k
    empty = np.array([[np.inf] * 3, [-np.inf] * 3])
    return [(g.values, g.lo, g.hi, empty if g.negative_box is None else
             np.stack(g.negative_box[:2])) for g, _ in groups], grid_of


def _inside_object(sdf: Grids, local: torch.Tensor) -> torch.Tensor:
    """(B,): the mean over frames and points of the squared depth inside the object of the
    object-frame points ``local`` (B, F, N, 3), by the object's grid (``energy``'s ``sdf``).
    The points inside are found without gradient (``SDFGrid.query_inside``: the grid read
    only near the object's inside), then the grid is read again with it at those only."""
    b, f, n, _ = local.shape
    groups = [(sdf, None)] if isinstance(sdf, SDFGrid) else sdf
    total = local.new_zeros(b)
    for grid, rows in groups:
        mine = local if rows is None else local[rows]
        with torch.no_grad():
            inside = (grid.query_inside(mine) < 0).nonzero(as_tuple=True)
        depth = (-grid.query(mine[inside])).clamp(min=0) ** 2  # (n,)
        owner = inside[0] if rows is None else rows[inside[0]]
        total = total.index_add(0, owner, depth / (f * n))
    return total


def _inside_body(c: Capsules, wp: torch.Tensor, margin: float) -> torch.Tensor:
    """(B,): the mean over frames and points of the squared depth of the object's points
    ``wp`` (B, F, P, 3) inside the capsule body, counted until they are ``margin`` out of
    it. The points within ``margin`` and the capsule that decides each are found without
    gradient (``capsule_sdf_below_and_capsule``: only the capsules near the object); each
    such point's distance to its capsule is then measured with it."""
    b, f, p, _ = wp.shape
    with torch.no_grad():
        d, capsule = capsule_sdf_below_and_capsule(c, wp, margin)
        near = (d < margin).nonzero(as_tuple=True)  # (row, frame, point) indices
    row, frame, _ = near
    k = capsule[near]
    a, ab, r = c.a[row, frame, k], (c.b - c.a)[row, frame, k], c.r[row, frame, k]
    ap = wp[near] - a  # (n, 3)
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    # Below a micrometre from the segment reads as one, so the gradient stays finite.
    dist = (ap - t[:, None] * ab).pow(2).sum(-1).clamp_min(1e-12).sqrt() - r
    return wp.new_zeros(b).index_add(0, row, (margin - dist).clamp(min=0) ** 2 / (f * p))


def _hand_gap(hands: torch.Tensor, wp: torch.Tensor, holding: torch.Tensor, gap: float,
              reach: float) -> torch.Tensor:
    """(B,): the mean over frames of the squared distance beyond ``gap`` from the hands'
    surface points (B, F, M, 3) to the object's points (B, F, P, 3), at their nearest pair,
    in the frames that hold: every frame of a row that ``holding`` (B,) marks, and each frame
    whose nearest pair is within ``reach``. The pair is found without gradient; only its
    distance is measured with it."""
    b, f, p = hands.shape[0], hands.shape[1], wp.shape[2]
    with torch.no_grad():
        near, pair = (body_kernels.nearest_pair(hands, wp) if body_kernels.applies(hands, wp)
                      else _nearest_pair(torch.cdist(hands, wp)))  # (B, F)
        frames = torch.maximum(holding[:, None], (near < reach).to(holding.dtype))
        on = (frames > 0).nonzero(as_tuple=True)  # (row, frame)
    hand, point = pair[on] // p, pair[on] % p
    dist = (hands[on[0], on[1], hand] - wp[on[0], on[1], point]
            ).pow(2).sum(-1).clamp_min(1e-12).sqrt()  # (n,)
    beyond = (dist - gap).clamp(min=0)
    return hands.new_zeros(b).index_add(0, on[0], beyond ** 2 * frames[on] / f)


def _nearest_pair(d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The least of each (B, F)'s distances d (B, F, M, P) and its index into the M x P
    flattened, the first in that order where several are least (as ``d.flatten(-2).min(-1)``
    gives them): by each hand point's least first, which is several times cheaper here
    than a minimum with its index over the M x P."""
    per_hand = d.amin(-1)  # (B, F, M)
    hand = per_hand.argmin(-1, keepdim=True)  # (B, F, 1): the first hand point reaching it
    row = d.gather(2, hand[..., None].expand(-1, -1, 1, d.shape[-1]))[:, :, 0]  # (B, F, P)
    return per_hand.gather(-1, hand)[..., 0], hand[..., 0] * d.shape[-1] + row.argmin(-1)


def skating_energy(m: Motion) -> torch.Tensor:
    """(B,): the mean over frames and feet of the squared slide (m) beyond SKATE_SPEED's in a
    frame, of each foot on the ground (``geometry.foot_steps``, as ``geometry.foot_skating``
    counts it): its gradient holds a planted foot in place."""
    step, down = foot_steps(m)
    slide = (step.pow(2).sum(-1) + 1e-12).sqrt()  # (B, F-1, 2); smooth at no slide
    return ((slide - SKATE_SPEED / FPS).clamp(min=0) ** 2 * down.to(slide.dtype)).mean((1, 2))


def hands_touching(body: CapsuleBody, m: Motion, points: torch.Tensor,
                   scale: torch.Tensor | None = None, capsules: Capsules | None = None
                   ) -> torch.Tensor:
    """(B, F, 2) bool: whether each hand's surface (left, right: its capsule's surface grid)
    comes within CONTACT of the object's points (B, P, 3) in each frame of m (B, F). On the
    CPU without gradient, one loop (``body_kernels.surface_within``) that builds no grid,
    skips a hand farther than CONTACT from the object's bounding sphere and ends a hand's
    search at its first point that near. ``capsules``: m's body's, where already built."""
    hands = GUIDED_CAPSULES[:2]
    c = body.capsules(m.joints, scale) if capsules is None else capsules
    if body_kernels.applies(c.a, c.b, c.r, m.object_rotation, m.object_translation, points):
        pts = points if points.ndim == 3 else points[None]
        return body_kernels.surface_within(c.a, c.b, c.r, m.object_rotation,
                                           m.object_translation, pts, hands, RING_TABLE, CONTACT)
    grid = body.surface_grid(m.joints, only=hands, capsules=c)  # (B, F, 2S, 3)
    near = marker_object_distance(grid, object_points_world(m, points), CONTACT)
    return near.unflatten(-1, (2, -1)).amin(-1) < CONTACT


def floor_lift(body: CapsuleBody, m: Motion, points: torch.Tensor,
               scale: torch.Tensor | None = None, hold: bool = False) -> Motion:
    """m (B, F) with each frame's body raised just onto the floor where its lowest capsule
    point lies below z = 0 (frames above it unchanged), and the object raised with it in the
    frames where a hand touches it (its nearest hand surface point within CONTACT). ``hold``:
    a frame is raised at least as much as the one before it (once lifted, the body does not
    sink back), so the lift adds no downward motion."""
    lift = ground_penetration(body, m, scale)  # (B, F)
    if hold:
        lift = lift.cummax(1).values
    if not bool((lift > 0).any()):
        return m
    touching = hands_touching(body, m, points, scale).any(-1)
    up = torch.zeros_like(m.object_translation)
    up[..., 2] = 1.0
    return Motion(m.joints + (lift[..., None, None] * up[:, :, None]),
                  m.object_rotation,
                  m.object_translation + (lift * touching)[..., None] * up)


def floor_clamp(body: CapsuleBody, m: Motion, scale: torch.Tensor | None = None) -> Motion:
    """m (B, F) with every joint below its ``joint_floor`` height raised to it, the rest
    unchanged: the projection onto the joint heights at which no capsule reaches below the
    floor, so each joint moves towards any position that keeps above it (a true one).
    ``scale``: the bodies' sizes; by default these frames' own, as the window's
    plausibility diagnostics measure them."""
    scale = body.scale(m.joints) if scale is None else scale
    if body_kernels.applies(m.joints, scale):  # the same as one loop
        heights = body_kernels.floor_heights(m.joints, scale, body.joint_floor(
            torch.ones(1, dtype=scale.dtype))[0], body.tables)
        if heights is None:
            return m
        return Motion(torch.cat([m.joints[..., :2], heights[..., None]], -1),
                      m.object_rotation, m.object_translation)
    z = torch.maximum(m.joints[..., 2], body.joint_floor(scale)[:, None])
    # The end segments (the hands past the wrists, the skull) end at a tip, not a joint: a
    # tip below its radius raises its root joint by as much (the segment then tilts up, so
    # the tip rises at least that far).
    c = body.capsules(torch.cat([m.joints[..., :2], z[..., None]], -1), scale)
    ends = [BONE[name] for name in END_SEGMENTS]
    short = (c.r[..., ends] - c.b[..., ends, 2]).clamp(min=0)  # (B, F, 3)
    z = z.index_add(-1, torch.tensor([JOINT[root] for root, _, _ in END_SEGMENTS.values()]),
                    short)
    if torch.equal(z, m.joints[..., 2]):
        return m
    joints = torch.cat([m.joints[..., :2], z[..., None]], -1)
    return Motion(joints, m.object_rotation, m.object_translation)


def push_out(body: CapsuleBody, m: Motion, points: torch.Tensor, margin: float = 0.0,
             iterations: int = 3, scale: torch.Tensor | None = None,
             capsules: Capsules | None = None) -> Motion:
    """m (B, F) with each frame's object moved rigidly (its translation only) out of the
    body: ``iterations`` Gauss-Newton steps on the frame's translation that carry its points
    (B, P, 3) inside the capsule body, or nearer than ``margin`` (m) to its surface, out to
    ``margin`` (the least-squares step over those points, each along its outward normal).
    Frames with no such point keep their translation; with none in any frame, m itself is
    returned. The body is not moved: the pose the forecast gives the hands and arms stays.
    ``capsules``: m's body's, where already built."""
    c = body.capsules(m.joints, scale) if capsules is None else capsules
    t = m.object_translation
    if body_kernels.applies(c.a, c.b, c.r, m.object_rotation, t, points):
        # The same steps as one compiled loop (``model.body_kernels``).
        pts = (points if points.ndim == 3 else points[None])[:, None]  # (B, 1, P, 3)
        pushed = body_kernels.push_out(c.a, c.b, c.r, m.object_rotation, t, pts, margin,
                                       iterations)
        return m if pushed is None else Motion(m.joints, m.object_rotation, pushed)
    moved = False
    eye = torch.eye(3, dtype=t.dtype)
    for _ in range(iterations):
        # Only the capsules that come within the margin of the frame's object: the same
        # depths and normals where it matters (``capsule_sdf_and_normal_below``).
        d, normal = capsule_sdf_and_normal_below(
            c, object_points_world(Motion(m.joints, m.object_rotation, t), points),
            margin)  # (B, F, P)
        short = (margin - d).clamp(min=0)  # how far each point must move out
        if not bool((short > 0).any()):
            break
        active = (short > 0).to(t.dtype)
        jtj = torch.einsum("bfp,bfpi,bfpj->bfij", active, normal, normal)
        # Damped (Levenberg-Marquardt, 1 % of the mean curvature): points pushed from
        # nearly opposite sides (an object between two capsules) leave a direction that no
        # normal constrains, which the plain solve would step along without bound.
        damp = 1e-2 * jtj.diagonal(dim1=-2, dim2=-1).sum(-1) / 3 + 1e-6  # (B, F)
        step = torch.linalg.solve(jtj + damp[..., None, None] * eye,
                                  torch.einsum("bfp,bfpi->bfi", short, normal))
        # No step longer than the deepest point's shortfall: that carries every point out.
        most = short.amax(-1, keepdim=True)  # (B, F, 1)
        step = step * (most / step.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp(max=1)
        t = t + step
        moved = True
    return Motion(m.joints, m.object_rotation, t) if moved else m


def carry_hands(body: CapsuleBody, before: Motion, after: Motion, points: torch.Tensor,
                scale: torch.Tensor | None = None, capsules: Capsules | None = None
                ) -> Motion:
    """``after`` (B, F): ``before`` with its object moved (``push_out``), and now also the
    wrist of each hand that touches the object in ``before`` (the hand's surface within
    CONTACT of the object's points (B, P, 3)) moved as the object moved in that frame, so a
    pushed object takes the hands that hold it along (the hand past the wrist follows its
    wrist). ``after`` itself where no touching hand's object moved. ``capsules``: the body's
    in ``before``, where already built."""
    touching = hands_touching(body, before, points, scale, capsules)  # (B, F, 2): left, right
    move = after.object_translation - before.object_translation  # (B, F, 3)
    if not bool((touching & (move != 0).any(-1, keepdim=True)).any()):
        return after
    wrists = [JOINT["l_wrist"], JOINT["r_wrist"]]
    joints = after.joints.clone()
    joints[:, :, wrists] += touching[..., None].to(move.dtype) * move[:, :, None]
    return Motion(joints, after.object_rotation, after.object_translation)


def push_and_carry(body: CapsuleBody, m: Motion, points: torch.Tensor, c: GuidanceConfig,
                   scale: torch.Tensor | None = None) -> Motion:
    """Guidance's last act under ``c``: the object pushed out of the body (``push_out``, its
    margin and steps) and, with ``c.carry``, the hands that touch it carried along
    (``carry_hands``, of bodies of the sizes ``scale``); ``m`` itself where nothing moved.
    The push sizes the body from m's own frames; the push moves no joint, so without a
    ``scale`` the carry reads the push's capsules."""
    with section("guidance: push out"):
        capsules = body.capsules(m.joints)
        pushed = push_out(body, m, points, c.margin, c.push, capsules=capsules)
    if pushed is not m and c.carry:
        with section("guidance: carry"):
            pushed = carry_hands(body, m, pushed, points, scale,
                                 capsules if scale is None else None)
    return pushed


@dataclass(frozen=True)
class GuidanceConfig:
    """How guidance runs: the terms' weights, the steps it runs at (the corrector's schedule
    up to the original timestep ``max_t``), the Gauss-Newton iterations at each, and whether
    the last guided step also lifts the body onto the floor (``floor_lift``: 0 no, 1 each
    frame as far as it sinks, 2 held from the first frame that sinks, 3 each joint clamped
    to its height, ``floor_clamp``)."""

    # The defaults are the ones the folds chose (docs/physics.md; session 6's screen, then
    # session 9's of the served recipe): the last noise level of the corrector's schedule
    # only (t = 0), two Gauss-Newton steps that would each remove a depth (rate 2), the
    # object's points pushed 1 cm out of the body at 16 times the weight of the other terms,
    # the hand pulled onto the object (weight 4) in every frame where the past ends holding
    # it or the forecast brings a hand within 5 cm of it, each joint clamped above the floor;
    # then (session 21, all four folds) the object pushed rigidly out of the body in three
    # Gauss-Newton steps, the hands that touch it carried along.
    weights: Weights = field(default_factory=lambda: Weights(object_into_body=16.0,
                                                             contact=4.0))
    max_t: int = 0
    iterations: int = 2
    floor: int = 3
    gap: float = 0.0  # m: the contact term pulls a holding hand this near the object
    margin: float = 0.01  # m: the object's points are pushed this far out of the body
    reach: float = 0.05  # m: a frame whose hand is this near the object holds it (``energy``)
    rate: float = 2.0  # the share of the Gauss-Newton step taken (``GuidanceHook.rate``)
    points: int = HOOK_POINTS  # how many of the request's object points the energy sees
    whole_body: int = 0  # 1: every capsule kept out of the object, not only the arms
    push: int = 3  # at the last guided step, this many ``push_out`` iterations (0: none)
    carry: int = 1  # 1: the push moves the wrists of the hands that touch the object with it
    # A blended forecast's windows from this frame on (0-based, of the forecast) get the push
    # (and the carry) once more after the blend (``GuidanceHook.settle``), with this many of
    # the request's object points (of the shape encoder's 256; guidance's own push sees
    # ``points``); 0: every window, 100: none of the direct forecaster's 100 frames. 25 and
    # 256 (session 28, the four folds): the blend's object in the body at 100 frames 0.85 %
    # (1.22 with no settle, 0.96 with 64 points; unblended 0.88), the first window as
    # sampled (docs/generalisation.md).
    settle: int = 25
    settle_points: int = 256

    def __post_init__(self) -> None:
        bad = [f"{k}={getattr(self, k)}" for k, ok in (
            ("max_t", self.max_t >= 0), ("iterations", self.iterations >= 0),
            ("floor", self.floor in (0, 1, 2, 3)), ("points", self.points >= 1),
            ("whole_body", self.whole_body in (0, 1)), ("push", self.push >= 0),
            ("carry", self.carry in (0, 1)),
            ("settle", self.settle >= 0), ("settle_points", self.settle_points >= 1),
            ("gap", self.gap >= 0),
            ("margin", self.margin >= 0), ("reach", self.reach >= 0), ("rate", self.rate > 0))
            if not ok]
        if bad:
            raise ValueError(f"guidance setting out of range: {' '.join(bad)}")

    @staticmethod
    def parse(spec: str | Sequence[str]) -> GuidanceConfig:
        """The default with what ``KEY=VALUE`` words change: a weight's name
        (``contact=2``), ``max_t``, ``iterations``, ``floor`` (0 to 3), ``points``,
        ``whole_body`` (0 or 1), ``push``, ``carry`` (0 or 1), ``settle``, ``settle_points``,
        ``gap``, ``margin`` and
        ``reach`` (m), ``rate``;
        values out of range are refused."""
        words = spec.split() if isinstance(spec, str) else list(spec)
        base = GuidanceConfig()
        weights: dict[str, float] = dataclasses.asdict(base.weights)
        rest: dict[str, Any] = {}
        for w in words:
            key, eq, value = w.partition("=")
            if not eq or not value:
                raise ValueError(f"guidance setting {w!r} is not KEY=VALUE")
            if key in Weights.__dataclass_fields__:
                weights[key] = float(value)
            elif key in _INTS:
                rest[key] = int(value)
            elif key in _FLOATS:
                rest[key] = float(value)
            else:
                raise ValueError(f"unknown guidance setting {key!r}")
        return dataclasses.replace(base, weights=Weights(**weights), **rest)

    def spec(self, full: bool = False) -> str:
        """The words ``parse`` reads back to this config: those that differ from the
        default, or (``full``) every one."""
        base = GuidanceConfig()
        words = [f"{k}={getattr(self.weights, k):g}" for k in Weights.__dataclass_fields__
                 if full or getattr(self.weights, k) != getattr(base.weights, k)]
        words += [f"{k}={int(getattr(self, k))}" for k in _INTS
                  if full or getattr(self, k) != getattr(base, k)]
        words += [f"{k}={getattr(self, k):g}" for k in _FLOATS
                  if full or getattr(self, k) != getattr(base, k)]
        return " ".join(words)


# GuidanceConfig's settings besides the weights, by type, in their order.
_INTS = tuple(f.name for f in dataclasses.fields(GuidanceConfig) if f.type == "int")
_FLOATS = tuple(f.name for f in dataclasses.fields(GuidanceConfig) if f.type == "float")


class _Normalizer(Protocol):
    def normalize(self, x: torch.Tensor) -> torch.Tensor: ...

    def denormalize(self, x: torch.Tensor) -> torch.Tensor: ...


@dataclass
class GuidanceHook:
    """Maps the sampler's x0 estimate (normalised canonical features) to a guided one: the
    ``config``'s energy, Gauss-Newton iterations (each the step that would bring the row's
    energy ``config.rate`` of the way to zero, were it linear, times the fade with noise) and,
    at the last guided step, its floor step and push out of the body."""

    normalize: _Normalizer
    past: Motion  # (B, H) canonical past
    points: torch.Tensor  # (B, P, 3) object points
    sdf: SDFGrid
    steps: frozenset[int]
    config: GuidanceConfig = field(default_factory=GuidanceConfig)
    body: CapsuleBody = field(default_factory=lambda: DEFAULT_BODY)
    applied: list[int] = field(default_factory=list)
    _past_state: tuple[torch.Tensor, torch.Tensor] | None = field(default=None, repr=False)
    # (B, P', 3): the points the settle's push sees (``config.settle_points``; None: ``points``)
    settle_points: torch.Tensor | None = None

    def past_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The body's size (B,) and whether a hand holds the object at the past's last frame
        (B,): computed once per window."""
        if self._past_state is None:
            last = self.past.frame_slice(PAST - 1)
            if body_kernels.applies(self.past.joints, self.points) and self.points.ndim == 3:
                self._past_state = self.body.hand_state(
                    self.past.joints, last.object_rotation[:, 0],
                    last.object_translation[:, 0], self.points, CONTACT)
            else:
                scale = self.body.scale(self.past.joints)
                near = marker_object_distance(
                    self.body.markers(last.joints, scale, only=list(HAND_MARKERS)),
                    object_points_world(last, self.points), CONTACT).amin((-1, -2))  # (B,)
                self._past_state = scale, (near < CONTACT).float()
        return self._past_state

    def due(self, info: StepInfo) -> bool:
        return info.index in self.steps and (self.config.weights.any() or self.lifts(info)
                                             or self.pushes(info))

    def last(self, info: StepInfo) -> bool:
        """Whether this is the last guided step (the sampler counts its steps down)."""
        return info.index == min(self.steps, default=-1)

    def lifts(self, info: StepInfo) -> bool:
        """Whether this step lifts the body onto the floor: the last guided one."""
        return bool(self.config.floor) and self.last(info)

    def pushes(self, info: StepInfo) -> bool:
        """Whether this step pushes the object out of the body: the last guided one."""
        return bool(self.config.push) and self.last(info)

    def __call__(self, x0: torch.Tensor, info: StepInfo) -> Hooked:
        return guide_many([(self, x0, info)])[0]

    def batch_key(self) -> tuple:
        """Hooks that guide together: the same body surface and settings
        (``sampling.BatchedX0Hook``); their objects' grids may differ. (The body by its
        config: hooks may hold bodies of their own.)"""
        return (self.body.config, self.config, self.points.shape[1:])

    @classmethod
    def apply_many(cls, calls: Sequence[tuple[GuidanceHook, torch.Tensor, StepInfo]]
                   ) -> list[Hooked]:
        return guide_many(calls)

    def reference_name(self) -> str | None:
        return None

    def settle(self, m: Motion, first_frame: int) -> Motion:
        """A window's frames (B, F) in the world after the sampler (the blend toward the
        direct forecast, ``model.predictor.Predictor.rollout``), frames ``first_frame`` + 1
        ... of the forecast: the object pushed out of the body once more and the hands that
        touch it carried (guidance's last act, ``push_out`` and ``carry_hands``) from frame
        ``config.settle`` on; ``m`` itself before it or where nothing is inside."""
        if not self.config.push or first_frame < self.config.settle:
            return m
        points = self.points if self.settle_points is None else self.settle_points
        with section("guidance: settle"):
            return push_and_carry(self.body, m, points, self.config)


def guide_many(calls: Sequence[tuple[GuidanceHook, torch.Tensor, StepInfo]]) -> list[Hooked]:
    """Guide several hooks' x0 (e.g. of concurrent requests, each its own object and step)
    as one computation per ``batch_key``: each row's result is the one its hook alone gives
    (each row's energy and step depend on that row only)."""
    out = [Hooked(x0, False) for _, x0, _ in calls]
    groups: dict[tuple, list[int]] = {}
    for k, (h, _, info) in enumerate(calls):
        if h.due(info):
            groups.setdefault(h.batch_key(), []).append(k)
    for members in groups.values():
        for k, result in zip(members, _guide([calls[k] for k in members]), strict=True):
            out[k] = result
    return out


def _chosen(rows: torch.Tensor, new: Motion, old: Motion) -> Motion:
    """The joints and the object's translation of ``new`` (B, F) in the rows (B,) bool
    marks, of ``old`` in the others; ``old``'s rotation (the floor and the push never move
    it)."""
    return Motion(torch.where(rows[:, None, None, None], new.joints, old.joints),
                  old.object_rotation,
                  torch.where(rows[:, None, None], new.object_translation,
                              old.object_translation))


def _placed(features: torch.Tensor, m: Motion) -> torch.Tensor:
    """``features`` (B, F, D) with the joints' and the object translation's features those
    of m (B, F); the rotation's as they were."""
    out = features.clone()
    out[..., :HUMAN_DIMS] = m.joints.flatten(2)
    out[..., TRANSLATION_FEATURES] = m.object_translation
    return out


def _guide(calls: Sequence[tuple[GuidanceHook, torch.Tensor, StepInfo]]) -> list[Hooked]:
    first = calls[0][0]
    c = first.config  # every hook's (their batch key)
    sizes = [x0.shape[0] for _, x0, _ in calls]
    # The share of each row's Gauss-Newton step: the rate times the fade with noise, but
    # the whole rate at the sampler's last step, whose x0 estimate is the forecast (the same
    # for every schedule that ends at t = 0; a one-step one ends at t = T - 1).
    share = per_row(sizes, [c.rate * (1.0 if info.index == 0 else
                                      1 - info.t / info.num_train_timesteps)
                            for h, _, info in calls])
    lift = per_row(sizes, [h.lifts(info) for h, _, info in calls]).bool()
    push = per_row(sizes, [h.pushes(info) for h, _, info in calls]).bool()
    with section("guidance: past state"):
        states = [h.past_state() for h, _, _ in calls]
    scale = joined([st[0] for st in states])
    holding = joined([st[1] for st in states])
    points = joined([h.points for h, _, _ in calls])
    grids: dict[int, tuple[SDFGrid, list[int]]] = {}
    for k, (h, _, _) in enumerate(calls):
        grids.setdefault(id(h.sdf), (h.sdf, []))[1].append(k)
    sdf: Grids = first.sdf
    if len(grids) > 1:
        owner = torch.arange(len(calls)).repeat_interleave(torch.tensor(sizes))
        sdf = [(grid, torch.isin(owner, torch.tensor(ks)).nonzero()[:, 0])
               for grid, ks in grids.values()]
    feats = joined([h.normalize.denormalize(x0) for h, x0, _ in calls])
    fut = feats[:, PAST:].detach()
    moved = torch.zeros(feats.shape[0], dtype=torch.bool)
    for _ in range(c.iterations if c.weights.any() else 0):
        with section("guidance: energy and gradient"):
            e, grad = energy_and_gradient(first.body, fut, points, sdf, holding, c.weights,
                                          scale, c.gap, c.margin, c.reach,
                                          bool(c.whole_body))  # (B,), (B, F, D)
        if not bool((e > 0).any()):  # nothing to lower
            break
        size = e / grad.pow(2).sum((1, 2)).clamp_min(1e-12)  # (B,); 0 where e is
        moved |= size > 0
        fut = fut - (share * size)[:, None, None] * grad
    # The floor and the push move the joints and the object's translation, never its
    # rotation: one Motion for both, and only those features written back.
    m = Motion.from_features(fut) if bool(lift.any() or push.any()) else None
    if bool(lift.any()):
        assert m is not None
        with section("guidance: floor"):
            lifted = (floor_clamp(first.body, m) if c.floor == 3 else
                      floor_lift(first.body, m, points, scale, hold=c.floor == 2))
            if lifted is not m:
                changed = lift & (lifted.joints != m.joints).flatten(1).any(1)
                moved |= changed
                m = _chosen(changed, lifted, m)
                fut = _placed(fut, m)
    if bool(push.any()):
        assert m is not None
        pushed = push_and_carry(first.body, m, points, c, scale)
        if pushed is not m:
            changed = push & (pushed.object_translation != m.object_translation
                              ).flatten(1).any(1)
            moved |= changed
            fut = _placed(fut, _chosen(changed, pushed, m))
    out = []
    start = 0
    for (h, x0, info), n in zip(calls, sizes, strict=True):
        rows = slice(start, start + n)
        start += n
        if not moved[rows].any():  # nothing penetrates, nothing drifts from the hand
            out.append(Hooked(x0, False))
            continue
        guided = h.normalize.normalize(torch.cat([feats[rows, :PAST], fut[rows]], 1))
        new = x0.clone()  # the past frames, and rows that needed nothing, as they were
        new[:, PAST:] = torch.where(moved[rows, None, None], guided[:, PAST:], x0[:, PAST:])
        h.applied.append(info.t)
        out.append(Hooked(new, True))
    return out


@dataclass(frozen=True)
class GuidanceMode:
    """Guidance for one object (its SDF grid), the predictor's ``correction`` argument."""

    sdf: SDFGrid
    config: GuidanceConfig = field(default_factory=GuidanceConfig)

    def hook(self, normalizer: _Normalizer, past: Motion, points: torch.Tensor,
             schedule: Schedule) -> GuidanceHook:
        c = self.config
        steps = scheduled_steps(schedule, until=c.max_t)
        return GuidanceHook(normalizer, past, points[:, :c.points], self.sdf, steps, c,
                            settle_points=points[:, :c.settle_points]
                            if c.settle_points != c.points else None)


@dataclass
class BothHook:
    """The corrector's hook, then guidance's, at each step; the corrections of concurrent
    requests still run as one batched computation (``sampling.BatchedX0Hook``)."""

    correction: CorrectionHook
    guidance: GuidanceHook

    def __call__(self, x0: torch.Tensor, info: StepInfo) -> Hooked:
        return BothHook.apply_many([(self, x0, info)])[0]

    def batch_key(self) -> int:
        return self.correction.batch_key()

    @classmethod
    def apply_many(cls, calls: Sequence[tuple[BothHook, torch.Tensor, StepInfo]]
                   ) -> list[Hooked]:
        firsts = correct_many([(h.correction, x0, info) for h, x0, info in calls])
        seconds = guide_many([(h.guidance, first.x0, info)
                              for (h, _, info), first in zip(calls, firsts, strict=True)])
        return [Hooked(second.x0, first.applied or second.applied)
                for first, second in zip(firsts, seconds, strict=True)]

    def reference_name(self) -> str | None:
        return self.correction.reference_name()

    def settle(self, m: Motion, first_frame: int) -> Motion:
        return self.guidance.settle(m, first_frame)


@dataclass(frozen=True)
class Both:
    """The interaction corrector first, then guidance."""

    correction: CorrectionMode
    guidance: GuidanceMode

    def hook(self, normalizer: _Normalizer, past: Motion, points: torch.Tensor,
             schedule: Schedule) -> BothHook:
        return BothHook(self.correction.hook(normalizer, past, points, schedule),
                        self.guidance.hook(normalizer, past, points, schedule))
