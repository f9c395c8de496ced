"""A small generator of simple, physically valid interactions, for tests only.

A stylised walker (22 SMPL joints, facing +x at heading 0) and a box: ``carry`` holds the box
between the palms at chest height, ``push`` slides it on the ground with both palms on its
back face, ``untouched`` walks past a box that stays still. Positions in metres, z up.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import trimesh

from model import rotations
from model.hoi import FPS, JOINT, Sequence

_REST = {
    "pelvis": (0, 0, 0.95), "l_hip": (0, 0.09, 0.88), "r_hip": (0, -0.09, 0.88),
    "spine1": (0, 0, 1.05), "l_knee": (0.01, 0.09, 0.50), "r_knee": (0.01, -0.09, 0.50),
    "spine2": (0, 0, 1.18), "l_ankle": (0, 0.09, 0.08), "r_ankle": (0, -0.09, 0.08),
    "spine3": (0, 0, 1.24), "l_foot": (0.12, 0.09, 0.02), "r_foot": (0.12, -0.09, 0.02),
    "neck": (0, 0, 1.45), "l_collar": (0, 0.07, 1.38), "r_collar": (0, -0.07, 1.38),
    "head": (0.02, 0, 1.55), "l_shoulder": (0, 0.18, 1.40), "r_shoulder": (0, -0.18, 1.40),
    "l_elbow": (0, 0.20, 1.12), "r_elbow": (0, -0.20, 1.12),
    "l_wrist": (0, 0.20, 0.88), "r_wrist": (0, -0.20, 0.88),
}
REST = torch.tensor([_REST[n] for n in JOINT], dtype=torch.float32)  # (22, 3)
HAND_RADIUS = 0.035  # the capsule body's hand radius at the reference size


def box_points(size: tuple[float, float, float], count: int = 512, seed: int = 0) -> np.ndarray:
    """Surface points of a box centred on its own origin."""
    pts, _ = trimesh.sample.sample_surface(trimesh.creation.box(size), count, seed=seed)
    return pts.astype(np.float32)


def _walk(frames: int, speed: float, heading: float, start: tuple[float, float],
          arm_swing: bool) -> torch.Tensor:
    """(T, 22, 3) a walker in the body frame moved along its heading."""
    t = torch.arange(frames, dtype=torch.float32) / FPS
    phase = 2 * math.pi * 1.6 * t  # 1.6 strides per second
    j = REST.expand(frames, -1, -1).clone()
    for side, sign in (("l", 1.0), ("r", -1.0)):
        swing = 0.18 * sign * torch.sin(phase)
        j[:, JOINT[f"{side}_knee"], 0] += 0.5 * swing
        j[:, JOINT[f"{side}_ankle"], 0] += swing
        j[:, JOINT[f"{side}_foot"], 0] += swing
        lift = 0.05 * torch.clamp(sign * torch.cos(phase), min=0)
        j[:, JOINT[f"{side}_ankle"], 2] += lift
        j[:, JOINT[f"{side}_foot"], 2] += lift
        if arm_swing:
            j[:, JOINT[f"{side}_elbow"], 0] -= 0.3 * swing
            j[:, JOINT[f"{side}_wrist"], 0] -= 0.6 * swing
    j[..., 0] += (speed * t)[:, None]
    r = rotations.rot_z(torch.tensor(heading))
    j = j @ r.T
    j[..., 0] += start[0]
    j[..., 1] += start[1]
    return j


def _sequence(name: str, joints: torch.Tensor, obj_rot: torch.Tensor, obj_trans: torch.Tensor,
              contact: bool) -> Sequence:
    t = joints.shape[0]
    return Sequence(joints=joints, object_rotation=rotations.matrix_to_quat(obj_rot),
                    object_translation=obj_trans, object_name=f"{name}_box",
                    contact=torch.full((t,), contact), name=name)


def carry(frames: int = 60, speed: float = 0.8, heading: float = 0.0,
          start: tuple[float, float] = (0.0, 0.0), box=(0.3, 0.33, 0.3)) -> Sequence:
    """Walk while holding a box between the palms at chest height."""
    j = _walk(frames, speed, heading, start, arm_swing=False)
    half = box[1] / 2 + HAND_RADIUS
    r = rotations.rot_z(torch.tensor(heading))
    for side, sign in (("l", 1.0), ("r", -1.0)):
        j[:, JOINT[f"{side}_elbow"]] = j[:, JOINT["pelvis"]] + torch.tensor(
            [0.15, sign * half, 0.17]) @ r.T
        j[:, JOINT[f"{side}_wrist"]] = j[:, JOINT["pelvis"]] + torch.tensor(
            [0.33, sign * half, 0.17]) @ r.T
    centre = j[:, JOINT["pelvis"]] + torch.tensor([0.33 + 0.04, 0.0, 0.17]) @ r.T
    return _sequence("carry", j, r.expand(frames, -1, -1), centre, contact=True)


def push(frames: int = 60, speed: float = 0.5, heading: float = 0.0,
         start: tuple[float, float] = (0.0, 0.0), box=(0.4, 0.5, 0.6)) -> Sequence:
    """Slide a box on the ground with both palms on its back face."""
    j = _walk(frames, speed, heading, start, arm_swing=False)
    r = rotations.rot_z(torch.tensor(heading))
    for side, sign in (("l", 1.0), ("r", -1.0)):
        j[:, JOINT[f"{side}_elbow"]] = j[:, JOINT["pelvis"]] + torch.tensor(
            [0.25, sign * 0.18, 0.10]) @ r.T
        j[:, JOINT[f"{side}_wrist"]] = j[:, JOINT["pelvis"]] + torch.tensor(
            [0.45, sign * 0.18, 0.05]) @ r.T
    # Back face just past the hands' capsule tips (the hand segment is 9 cm long).
    back = 0.45 + 0.09 + HAND_RADIUS
    centre = j[:, JOINT["pelvis"]] + torch.tensor([back + box[0] / 2, 0.0, 0.0]) @ r.T
    centre[:, 2] = box[2] / 2  # resting on the floor
    return _sequence("push", j, r.expand(frames, -1, -1), centre, contact=True)


def untouched(frames: int = 60, speed: float = 0.8, heading: float = 0.0,
              start: tuple[float, float] = (0.0, 0.0), box=(0.4, 0.4, 0.4)) -> Sequence:
    """Walk past a box that stays on the floor, a metre to the side."""
    j = _walk(frames, speed, heading, start, arm_swing=True)
    r = rotations.rot_z(torch.tensor(heading))
    centre = torch.tensor([start[0], start[1], box[2] / 2]) + torch.tensor([1.0, 1.0, 0.0]) @ r.T
    return _sequence("untouched", j, torch.eye(3).expand(frames, -1, -1),
                     centre.expand(frames, -1).clone(), contact=False)
