"""Frame, sequence and window types of a human-object interaction, and canonicalisation.

Shape letters: B batch, T frames, J joints (22), P points. Units: metres, z up, 30 fps.
A frame is 22 SMPL body-joint positions plus the object's rotation and translation (the pose
of the object's own frame in the world). Rotations are quaternions x y z w in these types,
6D inside the networks.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

from model import rotations

FPS = 30
PAST = 10  # H
FUTURE = 25  # F
WINDOW = PAST + FUTURE

SMPL_JOINTS: tuple[str, ...] = (
    "pelvis", "l_hip", "r_hip", "spine1", "l_knee", "r_knee", "spine2", "l_ankle", "r_ankle",
    "spine3", "l_foot", "r_foot", "neck", "l_collar", "r_collar", "head", "l_shoulder",
    "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
)
NUM_JOINTS = len(SMPL_JOINTS)
JOINT = {name: i for i, name in enumerate(SMPL_JOINTS)}
# Parent of each joint in the SMPL kinematic tree (-1 for the root).
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
)
# Left-right mirror: each joint's counterpart (itself on the midline).
SMPL_MIRROR: tuple[int, ...] = tuple(
    JOINT[n.replace("l_", "#").replace("r_", "l_").replace("#", "r_")] for n in SMPL_JOINTS
)

# Per-frame feature layout inside the networks: joints, object 6D rotation, object translation.
HUMAN_DIMS = NUM_JOINTS * 3
OBJECT_DIMS = 9
FEATURE_DIMS = HUMAN_DIMS + OBJECT_DIMS
ROTATION_FEATURES = slice(HUMAN_DIMS, HUMAN_DIMS + 6)  # the object's 6D rotation
TRANSLATION_FEATURES = slice(HUMAN_DIMS + 6, FEATURE_DIMS)  # the object's translation


@dataclass(frozen=True)
class Sequence:
    """A recorded or predicted interaction.

    Attributes:
        joints: (T, J, 3) joint positions, SMPL body-joint order unless ``joint_layout`` says
            otherwise.
        object_rotation: (T, 4) quaternion x y z w of the object frame.
        object_translation: (T, 3) position of the object frame's origin.
        object_name: which object asset the pose refers to.
        contact: optional (T,) bool, the object touched by the human.
        name: the sequence's name (file stem).
        fps: frames per second.
        joint_layout: "smpl22" for the model's layout; other loaders say their own.
    """

    joints: torch.Tensor
    object_rotation: torch.Tensor
    object_translation: torch.Tensor
    object_name: str
    contact: torch.Tensor | None = None
    name: str = ""
    fps: int = FPS
    joint_layout: str = "smpl22"
    extras: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = self.joints.shape[0]
        assert self.joints.ndim == 3 and self.joints.shape[-1] == 3, self.joints.shape
        assert self.object_rotation.shape == (t, 4), self.object_rotation.shape
        assert self.object_translation.shape == (t, 3), self.object_translation.shape
        assert self.contact is None or self.contact.shape == (t,), self.contact.shape

    def __len__(self) -> int:
        return int(self.joints.shape[0])

    def slice(self, start: int, stop: int) -> Sequence:
        return replace(
            self,
            joints=self.joints[start:stop],
            object_rotation=self.object_rotation[start:stop],
            object_translation=self.object_translation[start:stop],
            contact=None if self.contact is None else self.contact[start:stop],
            extras={k: v[start:stop] for k, v in self.extras.items()},
        )


@dataclass(frozen=True)
class Motion:
    """A batch of interaction frames as tensors, the unit that models and metrics work on.

    joints (B, T, J, 3); object_rotation (B, T, 3, 3) matrices; object_translation (B, T, 3).
    """

    joints: torch.Tensor
    object_rotation: torch.Tensor
    object_translation: torch.Tensor

    def __post_init__(self) -> None:
        b, t = self.joints.shape[:2]
        assert self.joints.shape[2:] == (NUM_JOINTS, 3), self.joints.shape
        assert self.object_rotation.shape == (b, t, 3, 3), self.object_rotation.shape
        assert self.object_translation.shape == (b, t, 3), self.object_translation.shape

    @staticmethod
    def from_sequences(seqs: list[Sequence]) -> Motion:
        return Motion(
            joints=torch.stack([s.joints for s in seqs]).float(),
            object_rotation=rotations.quat_to_matrix(
                torch.stack([s.object_rotation for s in seqs]).float()),
            object_translation=torch.stack([s.object_translation for s in seqs]).float(),
        )

    @property
    def frames(self) -> int:
        return int(self.joints.shape[1])

    def frame_slice(self, start: int, stop: int | None = None) -> Motion:
        return Motion(self.joints[:, start:stop], self.object_rotation[:, start:stop],
                      self.object_translation[:, start:stop])

    def rows(self, index: torch.Tensor) -> Motion:
        """The batch rows ``index`` (indices or a mask) selects, in its order."""
        return Motion(self.joints[index], self.object_rotation[index],
                      self.object_translation[index])

    def frames_at(self, at: torch.Tensor) -> Motion:
        """(B, N) frame indices -> (B, N): row b's frames ``at[b]``."""
        rows = torch.arange(at.shape[0])[:, None]
        return Motion(self.joints[rows, at], self.object_rotation[rows, at],
                      self.object_translation[rows, at])

    def cat(self, other: Motion) -> Motion:
        """Concatenate in time."""
        return Motion.concat([self, other], 1)

    @staticmethod
    def concat(parts: list[Motion], dim: int) -> Motion:
        """Concatenate motions in time (``dim`` 1) or batch (``dim`` 0), in one copy."""
        assert dim in (0, 1), dim
        return Motion(torch.cat([p.joints for p in parts], dim),
                      torch.cat([p.object_rotation for p in parts], dim),
                      torch.cat([p.object_translation for p in parts], dim))

    def repeat(self, n: int) -> Motion:
        """Repeat each batch element n times (B -> B*n, element-major)."""
        return Motion(self.joints.repeat_interleave(n, 0),
                      self.object_rotation.repeat_interleave(n, 0),
                      self.object_translation.repeat_interleave(n, 0))

    def object_quat(self) -> torch.Tensor:
        return rotations.matrix_to_quat(self.object_rotation)

    def to_features(self) -> torch.Tensor:
        """(B, T, FEATURE_DIMS): joints flattened, object 6D rotation, object translation."""
        b, t = self.joints.shape[:2]
        return torch.cat([
            self.joints.reshape(b, t, HUMAN_DIMS),
            rotations.matrix_to_6d(self.object_rotation),
            self.object_translation,
        ], dim=-1)

    @staticmethod
    def from_features(x: torch.Tensor) -> Motion:
        b, t, d = x.shape
        assert d == FEATURE_DIMS, x.shape
        return Motion(
            joints=x[..., :HUMAN_DIMS].reshape(b, t, NUM_JOINTS, 3),
            object_rotation=rotations.sixd_to_matrix(x[..., ROTATION_FEATURES]),
            object_translation=x[..., TRANSLATION_FEATURES],
        )


def resample(m: Motion, speed: torch.Tensor, frames: int) -> Motion:
    """Play windows (B, T) at ``speed`` (B,) times their recorded rate: ``frames`` frames at
    positions 0, s, 2s, ... (linear interpolation; rotations re-orthonormalised)."""
    b, t = m.joints.shape[:2]
    pos = torch.arange(frames, dtype=torch.float32)[None] * speed[:, None]  # (B, frames)
    assert float(pos.max()) <= t - 1 + 1e-4, "window too short for this speed"
    i0 = pos.floor().long().clamp(max=t - 1)
    i1 = (i0 + 1).clamp(max=t - 1)
    f = (pos - i0)[..., None]  # (B, frames, 1)
    rows = torch.arange(b)[:, None]

    def lerp(x: torch.Tensor) -> torch.Tensor:
        fx = f.reshape(*f.shape, *([1] * (x.ndim - 3)))
        return x[rows, i0] * (1 - fx) + x[rows, i1] * fx

    rot = rotations.sixd_to_matrix(rotations.matrix_to_6d(lerp(m.object_rotation)))
    return Motion(lerp(m.joints), rot, lerp(m.object_translation))


def blend(a: Motion, b: Motion, weight: torch.Tensor) -> Motion:
    """``a`` + ``weight`` (T,) x (``b`` - ``a``), frame by frame (``a`` may be one frame,
    (B, 1), for every frame of ``b``): joints and the object's translation blended, the
    object's rotation the one nearest the blended matrix."""
    w4, w3 = weight[None, :, None, None], weight[None, :, None]
    return Motion(a.joints + w4 * (b.joints - a.joints),
                  rotations.nearest_rotation(a.object_rotation
                                             + w4 * (b.object_rotation - a.object_rotation)),
                  a.object_translation + w3 * (b.object_translation - a.object_translation))


@dataclass(frozen=True)
class CanonicalFrame:
    """The person-fixed frame of a window: origin (B, 3) with z = 0, heading yaw (B,)."""

    origin: torch.Tensor
    yaw: torch.Tensor

    def rotation(self) -> torch.Tensor:
        """(B, 3, 3): world -> canonical rotation (about z by -yaw)."""
        return rotations.rot_z(-self.yaw)


def heading(joints: torch.Tensor) -> torch.Tensor:
    """(..., J, 3) -> (...,) yaw of the facing direction (hips and shoulders, z up)."""
    across = (joints[..., JOINT["l_hip"], :] - joints[..., JOINT["r_hip"], :]
              + joints[..., JOINT["l_shoulder"], :] - joints[..., JOINT["r_shoulder"], :])
    up = torch.zeros_like(across)
    up[..., 2] = 1.0
    forward = torch.linalg.cross(across, up)  # left x up = forward, for a z-up body
    return torch.atan2(forward[..., 1], forward[..., 0])


def canonical_frame(past: Motion) -> CanonicalFrame:
    """The frame of the last past frame: its pelvis on the origin in x-y, heading along +x."""
    last = past.joints[:, -1]  # (B, J, 3)
    origin = last[:, JOINT["pelvis"]].clone()
    origin[:, 2] = 0.0
    return CanonicalFrame(origin=origin, yaw=heading(last))


def to_canonical(m: Motion, frame: CanonicalFrame) -> Motion:
    r = frame.rotation()  # (B, 3, 3)
    o = frame.origin[:, None]  # (B, 1, 3)
    return Motion(
        joints=torch.einsum("bij,btkj->btki", r, m.joints - o[:, :, None]),
        object_rotation=torch.einsum("bij,btjk->btik", r, m.object_rotation),
        object_translation=torch.einsum("bij,btj->bti", r, m.object_translation - o),
    )


def canonical_window(m: Motion) -> Motion:
    """A window (B, H+F) moved to the canonical frame of its own H past frames."""
    return to_canonical(m, canonical_frame(m.frame_slice(0, PAST)))


def from_canonical(m: Motion, frame: CanonicalFrame) -> Motion:
    """The exact inverse of ``to_canonical``."""
    rt = frame.rotation().transpose(1, 2)
    o = frame.origin[:, None]
    return Motion(
        joints=torch.einsum("bij,btkj->btki", rt, m.joints) + o[:, :, None],
        object_rotation=torch.einsum("bij,btjk->btik", rt, m.object_rotation),
        object_translation=torch.einsum("bij,btj->bti", rt, m.object_translation) + o,
    )
