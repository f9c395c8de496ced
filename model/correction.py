"""Interaction correction: reference systems, the schedule, the gate, the reference choice,
the blend, and the x0 hook that plugs them into the sampler (paper section 3.2).

Reference systems: node 0 is the ground (the window's canonical frame); node 1 + m is body
marker m, with its origin on the marker and its axes turned by the body's heading at each
frame, so an object carried while the person turns keeps a constant pose in it.

Thresholds. The public code uses epsilon1 = 0.002 (penetration) and epsilon2 = 0.02 m
(contact) for the SMPL surface. Our capsule body with OMOMO's 340-point object clouds puts
true contacts at a median 22 mm and a 90th percentile of 49 mm from the nearest marker
(``docs/data-report.md``), so contact here means within ``CONTACT = 0.05`` m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import torch

from model import rotations
from model.body import (
    HAND_MARKERS,
    MARKER_NAMES,
    CapsuleBody,
    Capsules,
    capsule_sdf_below,
)
from model.diffusion.sampling import Hooked, StepInfo
from model.diffusion.schedule import Schedule
from model.geometry import marker_object_distance, object_points_world
from model.hoi import HUMAN_DIMS, PAST, Motion, heading
from model.nets.stgnn import OBJ_CHANNELS, CorrectorConfig, InteractionPredictor
from model.nets.tracing import frozen_trace
from model.timing import section

EPSILON1 = 0.002  # m: mean penetration depth of object points below which a sample is fine
CONTACT = 0.05  # m: a marker this close to the object's points is in contact
NODE_NAMES = ("ground", *MARKER_NAMES)
HOOK_POINTS = 64


@dataclass(frozen=True)
class Frames:
    """Reference systems over a window: each node's origin (B, N, T, 3) and the heading turn
    (B, T, 3, 3) that every marker's system shares (the ground's, node 0, is not turned)."""

    origin: torch.Tensor
    turn: torch.Tensor

    def frames(self, t: slice) -> Frames:
        return Frames(self.origin[:, :, t], self.turn[:, t])

    def rotation(self, nodes: torch.Tensor | None = None) -> torch.Tensor:
        """Every node's rotation (B, N, T, 3, 3); with ``nodes`` (B,), each row's one
        (B, T, 3, 3)."""
        b, t = self.turn.shape[:2]
        eye = torch.eye(3, dtype=self.turn.dtype)
        if nodes is not None:
            return torch.where((nodes > 0)[:, None, None, None], self.turn, eye)
        markers = self.origin.shape[1] - 1
        return torch.cat([eye.expand(b, 1, t, 3, 3),
                          self.turn[:, None].expand(b, markers, t, 3, 3)], 1)


def reference_frames(joints: torch.Tensor, body: CapsuleBody,
                     markers: torch.Tensor | None = None) -> Frames:
    """(B, T, J, 3) canonical joints -> the ground and the 67 marker reference systems.

    ``markers`` (B, T, M, 3), when the caller has them, saves computing them again.
    """
    b, t = joints.shape[:2]
    markers = (body.markers(joints) if markers is None else markers).transpose(1, 2)
    origin = torch.cat([markers.new_zeros(b, 1, t, 3), markers], 1)
    return Frames(origin, rotations.rot_z(heading(joints)))


def to_reference(rot: torch.Tensor, trans: torch.Tensor, f: Frames
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Object pose (B, T, 3, 3), (B, T, 3) -> in every reference (B, N, T, 3, 3), (B, N, T, 3).

    The markers' systems share one rotation, so the object's rotation in them is computed
    once (the nodes' rotations are an expanded view of it)."""
    back = f.turn.transpose(-1, -2)
    turned = back @ rot  # (B, T, 3, 3): the rotation in every marker's system
    markers = f.origin.shape[1] - 1
    rel_rot = torch.cat([rot[:, None], turned[:, None].expand(-1, markers, -1, -1, -1)], 1)
    d = trans[:, None] - f.origin  # (B, N, T, 3)
    rel_trans = torch.cat([d[:, :1], (back[:, None] @ d[:, 1:, ..., None])[..., 0]], 1)
    return rel_rot, rel_trans


def from_reference(rel_rot: torch.Tensor, rel_trans: torch.Tensor, f: Frames,
                   nodes: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of ``to_reference``, node by node; with ``nodes`` (B,), each row's pose
    (B, T, 3, 3), (B, T, 3) in its one node's system."""
    rot = f.rotation(nodes)
    origin = f.origin if nodes is None else f.origin[torch.arange(len(nodes)), nodes]
    return rot @ rel_rot, (rot @ rel_trans[..., None])[..., 0] + origin


class Corrector:
    """The trained interaction predictor with the body it was trained with; ``traced``: the
    network run as a frozen TorchScript graph (``model.nets.tracing``), as the service does."""

    def __init__(self, net: InteractionPredictor, body: CapsuleBody | None = None,
                 meta: dict | None = None, *, traced: bool = False) -> None:
        self.net = net.eval()
        self.body = body or CapsuleBody()
        self.meta = meta or {}
        c = net.config
        self._forward = frozen_trace(net, (torch.zeros(2, c.nodes, c.frames, OBJ_CHANNELS),
                                           torch.zeros(2, c.nodes, c.frames, 3))) \
            if traced else net

    @staticmethod
    def load(path, *, traced: bool = False) -> Corrector:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        net = InteractionPredictor(CorrectorConfig(**ck["config"]))
        net.load_state_dict(ck["model"])
        meta = {k: v for k, v in ck.items() if k not in ("model", "optimizer")}
        return Corrector(net, meta=meta, traced=traced)

    def predict(self, joints: torch.Tensor, past_rot: torch.Tensor, past_trans: torch.Tensor,
                markers: torch.Tensor | None = None, nodes: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every node's forecast of the object, back in the canonical frame.

        Args:
            joints: (B, T, J, 3) the human over the whole window (past and current estimate).
            past_rot, past_trans: (B, H, 3, 3), (B, H, 3) the past object motion.
            markers: (B, T, M, 3) the body's markers, when the caller has them.
            nodes: (B,) one node per row: return only its forecast.
        Returns:
            (B, N, T, 3, 3) rotations and (B, N, T, 3) translations; with ``nodes``,
            (B, T, 3, 3) and (B, T, 3).
        """
        t = joints.shape[1]
        f = reference_frames(joints, self.body, markers)
        h = past_rot.shape[1]
        rr, rt = to_reference(past_rot, past_trans, f.frames(slice(None, h)))  # (B, N, H, ...)
        pad = t - h
        rr = torch.cat([rr, rr[:, :, -1:].expand(-1, -1, pad, -1, -1)], 2)
        rt = torch.cat([rt, rt[:, :, -1:].expand(-1, -1, pad, -1)], 2)
        x = torch.cat([rotations.matrix_to_6d(rr), rt], -1)  # (B, N, T, 9)
        y = self._forward(x, f.origin)
        if nodes is not None:
            y = y[torch.arange(y.shape[0]), nodes]
        return from_reference(rotations.sixd_to_matrix(y[..., :6]), y[..., 6:], f, nodes)


def scheduled_steps(schedule: Schedule, every: int | None = None, until: int | None = None
                    ) -> frozenset[int]:
    """Schedule step indices at which to correct: the original timesteps 0, T/20, ..., T/2
    (11 of 1000; ``until``: up to that one instead of T/2), each mapped to the step of the
    nearest noise level of this schedule."""
    t_max = schedule.num_train_timesteps
    every = every or t_max // 20
    targets = range(0, (t_max // 2 if until is None else until) + 1, every)
    ts = schedule.timesteps.double()
    return frozenset(int((ts - tgt).abs().argmin()) for tgt in targets)


def second_half_steps(schedule: Schedule) -> frozenset[int]:
    """Every step of the second half of the process (the ablation without the schedule)."""
    half = schedule.num_train_timesteps // 2
    return frozenset(i for i, t in enumerate(schedule.timesteps.tolist()) if t <= half)


def contact_counts(body: CapsuleBody, m: Motion, points: torch.Tensor,
                   markers: torch.Tensor | None = None,
                   distance: torch.Tensor | None = None) -> torch.Tensor:
    """(B, M): in how many frames of m each marker is within CONTACT of the object.
    ``markers`` (B, T, M, 3), or their ``distance`` to the object (B, T, M): when known."""
    if distance is None:
        markers = body.markers(m.joints) if markers is None else markers
        distance = marker_object_distance(markers, object_points_world(m, points), CONTACT)
    return (distance < CONTACT).sum(1)


def choose_reference(counts: torch.Tensor) -> torch.Tensor:
    """(B, M) contact counts -> (B,) node index: the marker most often in contact (hand
    markers win ties and get half a frame's credit), or 0, the ground, if none touches."""
    score = counts.float()
    score[:, list(HAND_MARKERS)] += 0.5 * (counts[:, list(HAND_MARKERS)] > 0)
    best = score.argmax(1)
    return torch.where(counts.amax(1) > 0, best + 1, torch.zeros_like(best))


def plausible(body: CapsuleBody, m: Motion, points: torch.Tensor, eps1: float = EPSILON1,
              eps2: float = CONTACT, markers: torch.Tensor | None = None,
              scale: torch.Tensor | None = None, distance: torch.Tensor | None = None,
              capsules: Capsules | None = None, world: torch.Tensor | None = None
              ) -> torch.Tensor:
    """(B,) bool: penetration below eps1 and, in every frame, some marker within eps2.
    ``markers`` (B, T, M, 3) or their ``distance`` to the object (B, T, M; it may read
    eps2 wherever it is more, ``marker_object_distance``'s ceiling), ``scale`` (B,),
    the body's size, its ``capsules`` and the object's points placed by m (``world``,
    B, T, P, 3): when the caller has them."""
    wp = object_points_world(m, points) if world is None else world
    c = body.capsules(m.joints, scale) if capsules is None else capsules
    depth = -capsule_sdf_below(c, wp).mean((1, 2))  # only what lies inside counts
    if distance is None:
        markers = body.markers(m.joints, scale) if markers is None else markers
        distance = marker_object_distance(markers, wp, eps2)
    return (depth < eps1) & (distance.amin(-1) < eps2).all(1)


def blend(x0: torch.Tensor, corrected: torch.Tensor, t: float | torch.Tensor,
          t_max: int) -> torch.Tensor:
    """x0 <- x0 * t/T + corrected * (1 - t/T); t a number or a tensor broadcasting to x0."""
    w = t / t_max
    return x0 * w + corrected * (1 - w)


class _Normalizer(Protocol):
    def normalize(self, x: torch.Tensor) -> torch.Tensor: ...

    def denormalize(self, x: torch.Tensor) -> torch.Tensor: ...


@dataclass
class CorrectionHook:
    """Maps the sampler's x0 estimate (normalised canonical features) to a corrected one.

    Variants for the ablation: ``relative=False`` uses the ground only; ``gate=False`` with
    ``steps=second_half_steps(...)`` corrects every step of the second half.
    """

    corrector: Corrector
    normalize: _Normalizer
    past: Motion  # (B, H) canonical past, B = windows x samples
    points: torch.Tensor  # (B, P, 3)
    steps: frozenset[int]
    gate: bool = True
    relative: bool = True
    applied: list[int] = field(default_factory=list)
    references: list[int] = field(default_factory=list)
    _scale: torch.Tensor | None = field(default=None, repr=False)

    def scale(self) -> torch.Tensor:
        """The body's size (B,) as the past shows it, computed once (the estimate's own
        bones are only an estimate)."""
        if self._scale is None:
            self._scale = self.corrector.body.scale(self.past.joints)
        return self._scale

    def __call__(self, x0: torch.Tensor, info: StepInfo) -> Hooked:
        return correct_many([(self, x0, info)])[0]

    def batch_key(self) -> int:
        """Hooks of one corrector correct together (``sampling.BatchedX0Hook``)."""
        return id(self.corrector)

    @classmethod
    def apply_many(cls, calls: Sequence[tuple[CorrectionHook, torch.Tensor, StepInfo]]
                   ) -> list[Hooked]:
        return correct_many(calls)

    def reference_name(self) -> str | None:
        if not self.references:
            return None
        return NODE_NAMES[max(set(self.references), key=self.references.count)]


def per_row(sizes: Sequence[int], values: Sequence[float]) -> torch.Tensor:
    """One value per batched call -> one per row (R,) float: each repeated over its call's
    ``sizes`` rows."""
    if len(sizes) == 1:
        return torch.full((sizes[0],), float(values[0]))
    return torch.cat([torch.full((n,), float(v)) for n, v in zip(sizes, values, strict=True)])


def joined(parts: list[torch.Tensor]) -> torch.Tensor:
    """Batched calls' rows in one tensor: the one call's own where there is one (for
    reading, never written)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def correct_many(calls: Sequence[tuple[CorrectionHook, torch.Tensor, StepInfo]]
                 ) -> list[Hooked]:
    """Apply several hooks (e.g. of concurrent requests) in one batched computation.

    Each call is (hook, x0 (B_i, T, D), step info); the hooks must share the corrector and
    the normaliser. Returns each call's x0, not applied where nothing was corrected (not a
    scheduled step, or every sample already plausible).
    """
    unchanged = [Hooked(x0, False) for _, x0, _ in calls]
    due = [k for k, (h, _, info) in enumerate(calls) if info.index in h.steps]
    if not due:
        return unchanged
    hooks = [calls[k][0] for k in due]
    assert all(h.corrector is hooks[0].corrector for h in hooks), \
        "batched hooks must share the corrector"
    body = hooks[0].corrector.body
    sizes = [calls[k][1].shape[0] for k in due]
    # Each hook's own map (a residual target is bound to its pasts) to features and back.
    feats = joined([calls[k][0].normalize.denormalize(calls[k][1]) for k in due])
    gate = per_row(sizes, [h.gate for h in hooks]).bool()
    relative = per_row(sizes, [h.relative for h in hooks]).bool()
    # The blend's weight fades with the noise level, but the sampler's last step (index 0,
    # whose x0 estimate is the forecast) takes the whole correction, as at t = 0, also where
    # a one-step schedule ends at t = T - 1 (as guidance does, ``guidance._guide``).
    t_rows = per_row(sizes, [0 if calls[k][2].index == 0 else calls[k][2].t for k in due])
    t_max = calls[due[0]][2].num_train_timesteps
    points = joined([h.points for h in hooks])
    past = hooks[0].past if len(hooks) == 1 else Motion.concat([h.past for h in hooks], 0)
    scale = joined([h.scale() for h in hooks])
    fut = Motion.from_features(feats[:, PAST:])
    # Only the future is estimated; the body's size is the past's. The past's markers are
    # measured with the future's, in one call (its cost is in its number of operations,
    # not in the frames).
    with section("correction: body and markers"):
        window = torch.cat([past.joints, fut.joints], 1)
        capsules = body.capsules(window, scale)
        every = body.markers(window, capsules=capsules)  # (R, H + F, M, 3)
        markers = every[:, PAST:]
        capsules = Capsules(capsules.a[:, PAST:], capsules.b[:, PAST:], capsules.r[:, PAST:])
        world = object_points_world(fut, points)
        # The gate and the reference choice only ask which markers are within CONTACT.
        distance = marker_object_distance(markers, world, ceiling=CONTACT)
    with section("correction: gate"):
        todo = ~gate | ~plausible(body, fut, points, scale=scale, distance=distance,
                                  capsules=capsules, world=world)
        if not todo.any():
            return unchanged
    with section("correction: corrector"):
        ref = torch.where(relative, choose_reference(contact_counts(body, fut, points,
                                                                    distance=distance)), 0)
        rot, trans = hooks[0].corrector.predict(window, past.object_rotation,
                                                past.object_translation, every, nodes=ref)
    with section("correction: blend"):
        corrected = torch.cat([rotations.matrix_to_6d(rot), trans], -1)
        obj = slice(HUMAN_DIMS, None)
        mixed = blend(feats[:, PAST:, obj], corrected[:, PAST:], t_rows[:, None, None], t_max)
        new = feats.clone()
        new[:, PAST:, obj] = torch.where(todo[:, None, None], mixed, feats[:, PAST:, obj])
    out = list(unchanged)
    start = 0
    for k, h, n in zip(due, hooks, sizes, strict=True):
        rows_todo = todo[start:start + n]
        if rows_todo.any():
            h.applied.append(calls[k][2].t)
            h.references = ref[start:start + n][rows_todo].tolist()
            out[k] = Hooked(h.normalize.normalize(new[start:start + n]), True)
        start += n
    return out


@dataclass(frozen=True)
class CorrectionMode:
    """How to correct: the full method, or an ablation (``relative``/``scheduled`` off)."""

    corrector: Corrector
    relative: bool = True
    scheduled: bool = True  # False: every second-half step, and no gate
    # The schedule's noise levels up to this original timestep (``scheduled_steps``' until;
    # None: up to T/2, the paper's 11 of 1000).
    max_t: int | None = None

    def hook(self, normalizer: _Normalizer, past: Motion, points: torch.Tensor,
             schedule: Schedule) -> CorrectionHook:
        steps = (scheduled_steps(schedule, until=self.max_t) if self.scheduled
                 else second_half_steps(schedule))
        # The points are a random subset already; 64 of them suffice for contact and
        # penetration tests and keep the hook cheap.
        return CorrectionHook(self.corrector, normalizer, past, points[:, :HOOK_POINTS], steps,
                              gate=self.scheduled, relative=self.relative)
