"""A license-free body surface built from the 22 joints alone: capsules, markers, SDF.

SMPL meshes are licensed, so the default body is a union of capsules, one per bone of the
SMPL kinematic tree plus three end segments (both hands past the wrists and the skull above
the head joint) that close the chain. Radii are per bone, set for an adult of the reference
size and scaled with the skeleton's own size (trunk plus leg length), so a child-sized
skeleton gets a thinner body. 67 markers (the paper's count) sit on the capsule surfaces at
fixed positions along their bones, turned by the body's heading, so they follow the motion.

Shape letters: B batch, J joints (22), K capsules, N query points, M markers (67).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from model import body_kernels
from model.hoi import JOINT, SMPL_PARENTS, heading

# End segments, as (joint, direction joint, length at reference size): the segment starts at
# the joint and continues the bone from the direction joint to it.
END_SEGMENTS = {"l_hand": ("l_wrist", "l_elbow", 0.09), "r_hand": ("r_wrist", "r_elbow", 0.09),
                "skull": ("head", "neck", 0.10)}

# (name, start, end, radius at reference size in m). "end" may name an end segment.
_BONES: tuple[tuple[str, str, str, float], ...] = (
    ("l_pelvis", "pelvis", "l_hip", 0.095), ("r_pelvis", "pelvis", "r_hip", 0.095),
    ("belly", "pelvis", "spine1", 0.11), ("waist", "spine1", "spine2", 0.11),
    ("chest", "spine2", "spine3", 0.12),
    ("l_thigh", "l_hip", "l_knee", 0.07), ("r_thigh", "r_hip", "r_knee", 0.07),
    ("l_shank", "l_knee", "l_ankle", 0.05), ("r_shank", "r_knee", "r_ankle", 0.05),
    ("l_foot", "l_ankle", "l_foot", 0.04), ("r_foot", "r_ankle", "r_foot", 0.04),
    ("neck", "spine3", "neck", 0.055), ("head", "neck", "head", 0.05),
    ("l_collar", "spine3", "l_collar", 0.07), ("r_collar", "spine3", "r_collar", 0.07),
    ("l_shoulder", "l_collar", "l_shoulder", 0.06), ("r_shoulder", "r_collar", "r_shoulder", 0.06),
    ("l_upperarm", "l_shoulder", "l_elbow", 0.045), ("r_upperarm", "r_shoulder", "r_elbow", 0.045),
    ("l_forearm", "l_elbow", "l_wrist", 0.035), ("r_forearm", "r_elbow", "r_wrist", 0.035),
    ("l_hand", "l_wrist", "l_hand", 0.035), ("r_hand", "r_wrist", "r_hand", 0.035),
    ("skull", "head", "skull", 0.095),
)
BONE_NAMES = tuple(b[0] for b in _BONES)
BONE = {n: i for i, n in enumerate(BONE_NAMES)}
DEFAULT_RADII = torch.tensor([b[3] for b in _BONES])
# The skeleton size of the reference adult, in the units of ``skeleton_size`` (metres); the
# mean over the OMOMO training sequences (both subjects), see docs/data-report.md.
REFERENCE_SIZE = 1.52

# Directions in the body frame: forward, left, up (heading-aligned, z up).
_DIR = {"front": (1, 0, 0), "back": (-1, 0, 0), "left": (0, 1, 0), "right": (0, -1, 0),
        "up": (0, 0, 1), "down": (0, 0, -1)}


def _side(prefix: str, out: str) -> str:
    """The outward lateral direction of a left or right limb."""
    return out if prefix == "" else ("left" if prefix == "l_" else "right")


def _marker_table() -> tuple[tuple[str, str, float, tuple[float, float, float]], ...]:
    """(marker name, bone, position along the bone 0..1 (>1: the end cap), direction)."""
    rows: list[tuple[str, str, float, tuple[float, float, float]]] = []

    def add(name: str, bone: str, s: float, *dirs: str) -> None:
        v = np.sum([_DIR[d] for d in dirs], axis=0).astype(float)
        rows.append((name, bone, s, tuple(v / np.linalg.norm(v))))

    add("head_front", "skull", 0.3, "front")
    add("head_back", "skull", 0.3, "back")
    add("head_left", "skull", 0.3, "left")
    add("head_right", "skull", 0.3, "right")
    add("head_top", "skull", 1.01, "up")
    add("neck_front", "neck", 0.6, "front")
    add("neck_back", "neck", 0.6, "back")
    for part, bone, s in (("chest", "chest", 0.5), ("waist", "waist", 0.5),
                          ("belly", "belly", 0.5)):
        add(f"{part}_front", bone, s, "front")
        add(f"{part}_back", bone, s, "back")
    add("chest_left", "chest", 0.6, "left")
    add("chest_right", "chest", 0.6, "right")
    add("sternum", "chest", 1.0, "front")
    add("upper_back", "chest", 1.0, "back")
    add("pelvis_front", "l_pelvis", 0.1, "front")
    add("pelvis_back", "l_pelvis", 0.1, "back")
    for p in ("l_", "r_"):
        out = _side(p, "")
        add(f"{p}hip_side", f"{p}pelvis", 1.0, out)
        add(f"{p}collar_back", f"{p}collar", 0.8, "back")
        add(f"{p}shoulder_top", f"{p}shoulder", 1.0, "up")
        add(f"{p}upperarm_front", f"{p}upperarm", 0.5, "front")
        add(f"{p}upperarm_back", f"{p}upperarm", 0.5, "back")
        add(f"{p}upperarm_out", f"{p}upperarm", 0.5, out)
        add(f"{p}elbow", f"{p}forearm", 0.0, "back")
        add(f"{p}forearm_front", f"{p}forearm", 0.5, "front")
        add(f"{p}forearm_out", f"{p}forearm", 0.5, out)
        add(f"{p}wrist_in", f"{p}hand", 0.0, "left" if p == "r_" else "right")
        add(f"{p}wrist_out", f"{p}hand", 0.0, out)
        add(f"{p}palm", f"{p}hand", 0.6, "left" if p == "r_" else "right")
        add(f"{p}hand_back", f"{p}hand", 0.6, out)
        add(f"{p}hand_front", f"{p}hand", 0.6, "front")
        add(f"{p}fingertips", f"{p}hand", 1.01, "down")
        add(f"{p}thigh_front", f"{p}thigh", 0.5, "front")
        add(f"{p}thigh_out", f"{p}thigh", 0.5, out)
        add(f"{p}thigh_back", f"{p}thigh", 0.5, "back")
        add(f"{p}knee", f"{p}shank", 0.0, "front")
        add(f"{p}shank_front", f"{p}shank", 0.5, "front")
        add(f"{p}shank_back", f"{p}shank", 0.5, "back")
        add(f"{p}ankle_out", f"{p}foot", 0.0, out)
        add(f"{p}heel", f"{p}foot", 0.0, "back")
        add(f"{p}toe", f"{p}foot", 1.01, "front")
    return tuple(rows)


MARKERS = _marker_table()
MOVED = 1e-6  # m: a marker pushed less than this far was on the union's surface already
# The fixed surface pattern of each capsule (``CapsuleBody.surface_grid``): rings at these
# places along the segment, this many points around, and the two poles.
_RING_T = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0])
_RING_ANGLES = torch.arange(8) * (2 * torch.pi / 8)
SURFACE_PER_CAPSULE = len(_RING_T) * len(_RING_ANGLES) + 2
# Each ring point's place along the segment and its angle's cosine and sine (R,): ring by
# ring, as ``surface_grid`` lays them out (computed once, not at every call; guidance's
# compiled energy lays them out the same).
RING_POINTS = (_RING_T.double()[:, None].expand(-1, len(_RING_ANGLES)).reshape(-1),
               *(f(_RING_ANGLES.double()).repeat(len(_RING_T)) for f in (torch.cos, torch.sin)))
RING_TABLE = torch.stack(RING_POINTS, -1)  # (R, 3): each ring point's t, cos, sin (the loops')
MARKER_NAMES = tuple(m[0] for m in MARKERS)
NUM_MARKERS = len(MARKERS)
assert NUM_MARKERS == 67, NUM_MARKERS
HAND_MARKERS = tuple(i for i, m in enumerate(MARKERS)
                     if m[1] in ("l_hand", "r_hand", "l_forearm", "r_forearm")
                     and not m[0].endswith(("_front", "_out", "elbow")))


def skeleton_size(joints: torch.Tensor) -> torch.Tensor:
    """(B, T, J, 3) -> (B,): trunk (pelvis to head) plus mean leg length, mean over frames."""
    def chain(links: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        child, parent = links
        return (joints.index_select(-2, child) - joints.index_select(-2, parent)
                ).norm(dim=-1).sum(-1)

    if joints.ndim == 4 and body_kernels.applies(joints):
        return body_kernels.skeleton_sizes(joints, _LINKS)
    trunk = chain(_CHAINS[0])
    legs = 0.5 * (chain(_CHAINS[1]) + chain(_CHAINS[2]))
    return (trunk + legs).mean(-1)


def _links(*names: str) -> tuple[torch.Tensor, torch.Tensor]:
    """A chain of joints as the index tensors of its links' ends (child, parent)."""
    idx = torch.tensor([JOINT[n] for n in names])
    return idx[1:], idx[:-1]


# ``skeleton_size``'s chains: the trunk, the left leg, the right leg. (Index tensors made
# once: indexing by a list converts it at every call, a tenth of a forecast's guidance.)
_CHAINS = (_links("pelvis", "spine1", "spine2", "spine3", "neck", "head"),
           _links("l_hip", "l_knee", "l_ankle"), _links("r_hip", "r_knee", "r_ankle"))
# The same links for the compiled loop (``body_kernels.skeleton_sizes``): child, parent, and
# each link's weight (the trunk's 1, each leg's a half).
_LINKS = (torch.cat([c for c, _ in _CHAINS]).numpy(), torch.cat([p for _, p in _CHAINS]).numpy(),
          np.concatenate([np.full(len(c), w) for (c, _), w in zip(_CHAINS, (1.0, 0.5, 0.5),
                                                                  strict=True)]))


@dataclass(frozen=True)
class BodyConfig:
    radii: tuple[float, ...] = tuple(DEFAULT_RADII.tolist())
    reference_size: float = REFERENCE_SIZE
    scale_with_size: bool = True


@dataclass(frozen=True)
class Capsules:
    """K capsules per frame: segment ends a, b (..., K, 3) and radius r (..., K)."""

    a: torch.Tensor
    b: torch.Tensor
    r: torch.Tensor


class CapsuleBody:
    """The default body surface. All methods take joints (B, T, J, 3) in metres, z up."""

    def __init__(self, config: BodyConfig | None = None) -> None:
        self.config = config or BodyConfig()
        self._radii = torch.tensor(self.config.radii, dtype=torch.float32)
        assert self._radii.shape == (len(_BONES),)
        self._start = [JOINT[b[1]] for b in _BONES]
        # Capsule ends index the joints followed by the end segments' tips.
        tips = list(END_SEGMENTS)
        self._end = [JOINT[b[2]] if b[2] in JOINT else len(JOINT) + tips.index(b[2])
                     for b in _BONES]
        self._tip_root = [JOINT[root] for root, _, _ in END_SEGMENTS.values()]
        self._tip_towards = [JOINT[towards] for _, towards, _ in END_SEGMENTS.values()]
        self._tip_length = torch.tensor([length for _, _, length in END_SEGMENTS.values()])
        # The capsules' construction as arrays, for the compiled loops that build them
        # (``body_kernels.capsules`` and the like): start, end, tip root, tip towards, tip
        # length, radius at the reference size.
        self.tables = (*(np.asarray(i, dtype=np.int64) for i in (
            self._start, self._end, self._tip_root, self._tip_towards)),
            self._tip_length.numpy(), self._radii.numpy())
        # The same indices as tensors, for the torch formulas (made once, not at every call).
        self._start_idx, self._end_idx, self._tip_root_idx, self._tip_towards_idx = (
            torch.from_numpy(i) for i in self.tables[:4])
        # The marker table as tensors: each marker's bone, place along it, direction.
        self._marker_bone = torch.tensor([BONE[m[1]] for m in MARKERS])
        self._marker_s = torch.tensor([m[2] for m in MARKERS])
        self._marker_dir = torch.tensor([m[3] for m in MARKERS])
        self._marker_tables: dict[tuple[int, ...],
                                  tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        # Each joint's largest radius over the capsules that end at it (``joint_floor``).
        height = [0.0] * len(JOINT)
        for start, end, r in zip(self._start, self._end, self._radii.tolist(), strict=True):
            for j in (start, end):
                if j < len(JOINT):
                    height[j] = max(height[j], r)
        self._joint_floor = torch.tensor(height, dtype=torch.float32)

    def scale(self, joints: torch.Tensor) -> torch.Tensor:
        """(B, T, J, 3) -> (B,): each body's size relative to the reference adult (1 when
        the config does not scale), from the mean skeleton over the frames given."""
        if not self.config.scale_with_size:
            return joints.new_ones(joints.shape[0])
        return skeleton_size(joints) / self.config.reference_size

    def capsules(self, joints: torch.Tensor, scale: torch.Tensor | None = None) -> Capsules:
        """(B, T, J, 3) -> capsules with a, b (B, T, K, 3) and r (B, T, K).

        ``scale`` (B,): the bodies' sizes (``scale``), when known from other frames (a
        forecast's past); by default from these joints.
        """
        assert joints.ndim == 4 and joints.shape[-2:] == (22, 3), joints.shape
        rows, frames = joints.shape[:2]
        scale = self.scale(joints) if scale is None else scale
        if body_kernels.applies(joints, scale):
            return Capsules(*body_kernels.capsules(joints, scale, self.tables))
        scale = scale[:, None].expand(rows, frames)
        root = joints.index_select(-2, self._tip_root_idx)
        d = root - joints.index_select(-2, self._tip_towards_idx)
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        tips = root + d * (self._tip_length.to(joints) * scale[..., None])[..., None]
        ends = torch.cat([joints, tips], -2)
        r = self._radii.to(joints) * scale[..., None]
        return Capsules(joints.index_select(-2, self._start_idx),
                        ends.index_select(-2, self._end_idx), r)

    def joint_floor(self, scale: torch.Tensor) -> torch.Tensor:
        """(B,) body sizes -> (B, J): the lowest height of each joint at which no capsule
        that ends at it reaches below z = 0 (its largest radius). The end segments' tips
        are not joints, and are left out."""
        return scale[:, None] * self._joint_floor.to(scale)

    def signed_distance(self, joints: torch.Tensor, points: torch.Tensor,
                        scale: torch.Tensor | None = None, *,
                        capsules: Capsules | None = None) -> torch.Tensor:
        """Signed distance of points (B, T, N, 3) to the body of joints (B, T, J, 3) -> (B, T, N).

        Negative inside. The union of capsules: the minimum over capsules of the distance to
        each capsule's segment minus its radius, exact outside the body; differentiable.
        ``scale``: as for ``capsules``; ``capsules``: these joints' capsules, when known.
        """
        c = self.capsules(joints, scale) if capsules is None else capsules
        return capsule_sdf(c, points)

    def markers(self, joints: torch.Tensor, scale: torch.Tensor | None = None, *,
                capsules: Capsules | None = None,
                only: list[int] | None = None) -> torch.Tensor:
        """(B, T, J, 3) -> (B, T, M, 3) marker positions on the body surface (``scale`` and
        ``capsules``: as for ``signed_distance``; ``only``: these markers, in this order,
        each as the whole set would place it)."""
        c = self.capsules(joints, scale) if capsules is None else capsules
        yaw = heading(joints)  # (B, T)
        bone, s, local = self._marker_table(only)
        if body_kernels.applies(joints, c.a, c.b, c.r):
            return body_kernels.place_markers(c.a, c.b, c.r, yaw, bone, s, local, MOVED)
        fwd = torch.stack([yaw.cos(), yaw.sin(), torch.zeros_like(yaw)], -1)
        up = torch.zeros_like(fwd)
        up[..., 2] = 1.0
        left = torch.linalg.cross(up, fwd)
        bone = bone.to(joints.device)
        s = s.to(joints)
        local = local.to(joints)
        d = (local[:, 0, None] * fwd[..., None, :] + local[:, 1, None] * left[..., None, :]
             + local[:, 2, None] * up[..., None, :])  # (B, T, M, 3)
        a, b, r = c.a[..., bone, :], c.b[..., bone, :], c.r[..., bone]
        axis = b - a
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        cap = s > 1.0  # end-cap markers sit beyond the segment's end, along the bone
        perp = d - (d * axis).sum(-1, keepdim=True) * axis
        perp = perp / perp.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        direction = torch.where(cap[:, None], axis, perp)
        base = a + s.clamp(max=1.0)[:, None] * (b - a)
        m = base + r[..., None] * direction
        # A marker that falls inside a neighbouring capsule moves onto that capsule's surface
        # along its normal, and once more if that put it inside another. A marker the first
        # pass leaves alone (or moves by less than a micrometre: it sat on its own capsule's
        # surface, within rounding) lies outside every capsule, so the second pass looks only
        # at the markers the first one moved.
        depth, normal = capsule_sdf_and_normal(c, m)
        m = m - depth.clamp(max=0.0)[..., None] * normal
        moved = (depth < -MOVED).nonzero(as_tuple=True)  # index tensors over (B, T, M)
        if moved[0].numel():
            bt = moved[:-1]
            sub = Capsules(c.a[bt], c.b[bt], c.r[bt])  # (n, K, ...): each moved marker's body
            depth, normal = capsule_sdf_and_normal(sub, m[moved][:, None])
            m = m.index_put(moved, m[moved] - depth[:, 0].clamp(max=0.0)[:, None] * normal[:, 0])
        return m

    def hand_state(self, joints: torch.Tensor, rotation: torch.Tensor,
                   translation: torch.Tensor, points: torch.Tensor, distance: float
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pasts' joints (B, H, J, 3) and their object's pose in the last frame (B, 3, 3), (B,
        3) with its points (B, P, 3), as one compiled loop (``body_kernels.hand_state``; CPU
        tensors without gradient): each body's size (B,; ``scale``) and 1.0 where a hand
        marker (``HAND_MARKERS``) of the last frame lies nearer than ``distance`` (m) to a
        posed point, else 0.0 (B,)."""
        reference = self.config.reference_size if self.config.scale_with_size else 0.0
        return body_kernels.hand_state(
            joints, rotation, translation, points, _LINKS, reference, self.tables,
            self._marker_table(list(HAND_MARKERS)),
            ([JOINT["l_hip"], JOINT["l_shoulder"]], [JOINT["r_hip"], JOINT["r_shoulder"]]),
            MOVED, distance)

    def _marker_table(self, only: list[int] | None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The markers' bones, places and directions, of ``only`` (kept per subset: indexing
        by a list converts it at every call)."""
        if only is None:
            return self._marker_bone, self._marker_s, self._marker_dir
        key = tuple(only)
        table = self._marker_tables.get(key)
        if table is None:
            pick = torch.tensor(key, dtype=torch.long)
            table = self._marker_tables[key] = (self._marker_bone[pick], self._marker_s[pick],
                                                self._marker_dir[pick])
        return table

    def surface_grid(self, joints: torch.Tensor, scale: torch.Tensor | None = None,
                     only: list[int] | None = None, *,
                     capsules: Capsules | None = None) -> torch.Tensor:
        """(B, T, J, 3) -> (B, T, K * SURFACE_PER_CAPSULE, 3): a fixed pattern of points on
        every capsule's surface (rings along the segment, and each end's pole), capsule by
        capsule in ``BONE_NAMES`` order, so ``surface_capsule`` names each point's capsule
        (``only``: these capsules' points, in this order; ``scale`` and ``capsules``: as for
        ``signed_distance``). Points of one capsule may lie inside a neighbour (where
        capsules overlap)."""
        c = self.capsules(joints, scale) if capsules is None else capsules
        if only is not None:
            c = Capsules(c.a[..., only, :], c.b[..., only, :], c.r[..., only])
        axis = c.b - c.a
        u = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-9)  # (B, T, K, 3)
        # Any direction not along the bone gives the ring's frame.
        ref = torch.zeros_like(u)
        ref[..., 2] = 1.0
        ref = torch.where((u[..., 2:].abs() > 0.9), torch.roll(ref, 1, -1), ref)
        v = torch.linalg.cross(u, ref)
        v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        w = torch.linalg.cross(u, v)
        t, cos, sin = (x.to(joints) for x in RING_POINTS)  # (R,)
        radial = cos[:, None] * v[..., None, :] + sin[:, None] * w[..., None, :]
        rings = (c.a[..., None, :] + t[:, None] * axis[..., None, :]
                 + c.r[..., None, None] * radial)  # (B, T, K, R, 3)
        poles = torch.stack([c.a - c.r[..., None] * u, c.b + c.r[..., None] * u], -2)
        pts = torch.cat([rings, poles], -2)  # (B, T, K, S, 3)
        return pts.reshape(*pts.shape[:2], -1, 3)

    def surface_samples(self, joints: torch.Tensor, count: int,
                        generator: torch.Generator | None = None) -> torch.Tensor:
        """``count`` points on the body surface of one frame (J, 3) -> (count, 3)."""
        c = self.capsules(joints[None, None])
        a, b, r = c.a[0, 0], c.b[0, 0], c.r[0, 0]
        want, count = count, 3 * count  # about half of the raw samples lie inside other capsules
        length = (b - a).norm(dim=-1)
        area = 2 * torch.pi * r * length + 4 * torch.pi * r**2
        k = torch.multinomial(area / area.sum(), count, replacement=True, generator=generator)
        dirs = torch.randn(count, 3, generator=generator)
        dirs = dirs / dirs.norm(dim=-1, keepdim=True)
        # A point of the capsule surface: the nearest segment point plus r along the normal.
        axis = (b - a)[k] / length[k, None].clamp_min(1e-6)
        along = (dirs * axis).sum(-1, keepdim=True)
        cyl = torch.rand(count, generator=generator) < (2 * length[k] / (2 * length[k] + 4 * r[k]))
        normal = torch.where(cyl[:, None], dirs - along * axis, dirs)
        normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        t = torch.where(cyl, torch.rand(count, generator=generator), (along[:, 0] > 0).float())
        pts = a[k] + t[:, None] * (b - a)[k] + r[k, None] * normal
        keep = capsule_sdf(Capsules(a, b, r), pts) > -1e-4
        return pts[keep][:want]

    def mesh(self, joints: torch.Tensor) -> trimesh.Trimesh:
        """A triangle mesh of one frame (J, 3), for viewing."""
        c = self.capsules(joints[None, None].detach().double())
        parts = []
        for a, b, r in zip(c.a[0, 0].numpy(), c.b[0, 0].numpy(), c.r[0, 0].numpy(), strict=True):
            length = float(np.linalg.norm(b - a))
            cap = trimesh.creation.capsule(height=max(length, 1e-4), radius=float(r), count=[8, 8])
            transform = trimesh.geometry.align_vectors([0, 0, 1], (b - a) / max(length, 1e-6))
            transform[:3, 3] = (a + b) / 2
            parts.append(cap.apply_transform(transform))
        mesh = trimesh.util.concatenate(parts)
        assert isinstance(mesh, trimesh.Trimesh)
        return mesh


def _segments(c: Capsules, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each point's nearest position along each capsule's segment, t in [0, 1], and its
    distance to the segment: capsules (..., K, *), points (..., N, 3) -> (..., N, K) twice.

    By dot products (two batched matrix products) rather than by the (..., N, K, 3) offsets,
    which is 2-3x cheaper; the coordinates are taken relative to the first capsule's start so
    that the squared terms stay small (rounding: below a micrometre for bodies); distances
    below a micrometre read as one, which keeps the gradient finite on the segment itself.
    """
    lead, n, k = points.shape[:-2], points.shape[-2], c.a.shape[-2]
    origin = c.a[..., :1, :]
    a = (c.a - origin).expand(*lead, k, 3).reshape(-1, k, 3)
    ab = (c.b - c.a).expand(*lead, k, 3).reshape(-1, k, 3)
    p = (points - origin).reshape(-1, n, 3)
    proj = torch.bmm(p, ab.transpose(1, 2)) - (a * ab).sum(-1)[:, None]  # (L, N, K): ap . ab
    ab2 = (ab * ab).sum(-1).clamp_min(1e-12)[:, None]
    t = (proj / ab2).clamp(0.0, 1.0)
    ap2 = ((p * p).sum(-1)[:, :, None] - 2 * torch.bmm(p, a.transpose(1, 2))
           + (a * a).sum(-1)[:, None])  # |p - a|^2
    sq = ap2 - t * (2 * proj - t * ab2)  # |p - a - t ab|^2
    return t.reshape(*lead, n, k), sq.clamp_min(1e-12).sqrt().reshape(*lead, n, k)


def capsule_sdf_and_normal(c: Capsules, points: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Union SDF (..., N) at points (..., N, 3) and the outward normal (..., N, 3) of the
    capsule that decides it (no autograd needed).

    ``_segments`` ranks the capsules; the two best are measured again exactly (by their
    offsets), so that a near tie is decided as precisely as the direct formula would.
    """
    _, length = _segments(c, points)
    best = (length - c.r[..., None, :]).topk(2, dim=-1, largest=False).indices  # (..., N, 2)
    shape = (*points.shape[:-1], c.a.shape[-2], 3)
    idx = best[..., None].expand(*best.shape, 3)
    a = c.a[..., None, :, :].expand(shape).gather(-2, idx)  # (..., N, 2, 3)
    ab = (c.b - c.a)[..., None, :, :].expand(shape).gather(-2, idx)
    r = c.r[..., None, :].expand(shape[:-1]).gather(-1, best)  # (..., N, 2)
    ap = points[..., None, :] - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    offset = ap - t[..., None] * ab  # from each segment to the point
    d = offset.norm(dim=-1) - r
    k = d.argmin(dim=-1, keepdim=True)  # (..., N, 1)
    off = offset.gather(-2, k[..., None].expand(*k.shape, 3)).squeeze(-2)
    normal = off / off.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return d.gather(-1, k).squeeze(-1), normal


def capsule_sdf(c: Capsules, points: torch.Tensor) -> torch.Tensor:
    """Union-of-capsules signed distance: capsules (..., K, *), points (..., N, 3) -> (..., N)."""
    if body_kernels.applies(c.a, c.b, c.r, points):
        return body_kernels.union_sdf(c.a, c.b, c.r, points)
    _, length = _segments(c, points)
    return (length - c.r[..., None, :]).amin(-1)


def capsules_near(c: Capsules, centre: torch.Tensor, radius: torch.Tensor | float
                  ) -> torch.Tensor:
    """(..., K) bool: which capsules come within ``radius`` (m; a number, or (...,)) of the
    sphere's ``centre`` (..., 3), i.e. may hold a point of that sphere."""
    _, to_centre = _segments(c, centre[..., None, :])  # (..., 1, K)
    radius = torch.as_tensor(radius, dtype=centre.dtype)
    return to_centre[..., 0, :] - c.r < radius[..., None]


def capsule_sdf_below(c: Capsules, points: torch.Tensor, ceiling: float = 0.0) -> torch.Tensor:
    """``capsule_sdf`` clipped from above at ``ceiling`` (m): min(SDF, ceiling) (..., N), for
    measures that only look below it (what lies inside the body, or nearer than ``ceiling``).

    Each set of points (one frame's object) is bounded by a sphere, and only the capsules
    that come within ``ceiling`` of that sphere are measured (those of the hands that hold
    it, not the 24 of the body), padded to the most any set needs; a skipped capsule is
    farther than ``ceiling`` from every point, so it cannot decide a value below it. No
    gradient is meant to flow (the measures are diagnostics).
    """
    return capsule_sdf_below_and_capsule(c, points, ceiling)[0]


def capsule_sdf_below_and_capsule(c: Capsules, points: torch.Tensor, ceiling: float = 0.0
                                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``capsule_sdf_below``'s values (..., N) and, for each, the index (..., N) into the K
    capsules of the capsule that decides it (any where the value is ``ceiling``)."""
    if body_kernels.applies(c.a, c.b, c.r, points):
        return body_kernels.union_sdf_and_capsule(c.a, c.b, c.r, points, ceiling)
    lead, n = points.shape[:-2], points.shape[-2]
    near = _near_capsules(c, points, ceiling)
    if near is None:
        return (points.new_full((*lead, n), ceiling),
                torch.zeros((*lead, n), dtype=torch.long, device=points.device))
    p, sub, valid, pick = near
    _, length = _segments(sub, p)  # (L, N, K')
    d, best = (length - sub.r[:, None]).masked_fill(~valid[:, None], ceiling).min(-1)
    capsule = pick.gather(-1, best)  # (L, N): back to the K capsules' indices
    return d.clamp(max=ceiling).reshape(*lead, n), capsule.reshape(*lead, n)


def capsule_sdf_and_normal_below(c: Capsules, points: torch.Tensor, ceiling: float = 0.0
                                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``capsule_sdf_and_normal`` (..., N) and (..., N, 3) where the distance is below
    ``ceiling`` (m), measured only against the capsules that come that near each set of
    points (as ``capsule_sdf_below``): there the same values as ``capsule_sdf_and_normal``
    (the capsule that decides a point below ``ceiling`` is always among those measured);
    elsewhere a distance of at least ``ceiling`` (+inf where no capsule comes near the set)
    and a normal not meant to be used."""
    lead, n = points.shape[:-2], points.shape[-2]
    near = _near_capsules(c, points, ceiling, least=2)  # the two that it ranks
    if near is None:
        return points.new_full((*lead, n), math.inf), torch.zeros_like(points)
    p, sub, valid, _ = near
    # A capsule padded in where a set has fewer near ones than the widest: of radius -inf, so
    # no point's distance to it (+inf) is ever the least.
    sub = Capsules(sub.a, sub.b, sub.r.masked_fill(~valid, -math.inf))
    d, normal = capsule_sdf_and_normal(sub, p)
    return d.reshape(*lead, n), normal.reshape(*lead, n, 3)


def _near_capsules(c: Capsules, points: torch.Tensor, ceiling: float, least: int = 1
                   ) -> tuple[torch.Tensor, Capsules, torch.Tensor, torch.Tensor] | None:
    """For each set of points (..., N, 3) (one frame's object), bounded by a sphere, the
    capsules that come within ``ceiling`` of that sphere (those of the hands that hold it, not
    the 24 of the body), padded to the most any set needs: the points (L, N, 3), those
    capsules (L, K'), which of them are near (L, K') and their indices into the K (L, K');
    None where no set has any; at least ``least`` capsules (or all K), near or not. A
    capsule left out is farther than ``ceiling`` from every point of its set, so it cannot
    decide a distance below it."""
    lead, n, k = points.shape[:-2], points.shape[-2], c.a.shape[-2]
    rows = math.prod(lead)
    p = points.reshape(rows, n, 3)
    a = c.a.expand(*lead, k, 3).reshape(rows, k, 3)
    b = c.b.expand(*lead, k, 3).reshape(rows, k, 3)
    r = c.r.expand(*lead, k).reshape(rows, k)
    centre = p.mean(1, keepdim=True)  # (L, 1, 3)
    reach = (p - centre).pow(2).sum(-1).amax(-1).sqrt()  # (L,): the sphere's radius
    near = capsules_near(Capsules(a, b, r), centre[:, 0], reach + ceiling)  # (L, K)
    width = int(near.sum(-1).max()) if rows else 0
    if width == 0:
        return None
    width = min(k, max(width, least))
    pick = near.to(torch.int8).argsort(dim=-1, descending=True, stable=True)[:, :width]  # (L, K')
    sub = Capsules(a.gather(1, pick[..., None].expand(-1, -1, 3)),
                   b.gather(1, pick[..., None].expand(-1, -1, 3)), r.gather(-1, pick))
    return p, sub, near.gather(-1, pick), pick


def surface_capsule() -> torch.Tensor:
    """(K * SURFACE_PER_CAPSULE,) the capsule index of each ``surface_grid`` point."""
    return torch.arange(len(_BONES)).repeat_interleave(SURFACE_PER_CAPSULE)


PARENTS = SMPL_PARENTS  # re-exported for viewers that draw the skeleton
