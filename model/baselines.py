"""Sanity forecasters that every learned model must beat: zero and constant velocity."""

from __future__ import annotations

import torch

from model.hoi import Motion


def zero_velocity(past: Motion, future: int) -> Motion:
    """Repeat the last past frame for ``future`` frames."""
    last = past.frame_slice(-1)
    return Motion(last.joints.expand(-1, future, -1, -1).clone(),
                  last.object_rotation.expand(-1, future, -1, -1).clone(),
                  last.object_translation.expand(-1, future, -1).clone())


def constant_velocity(past: Motion, future: int) -> Motion:
    """Continue the last frame-to-frame velocity (and the object's angular velocity)."""
    k = torch.arange(1, future + 1, dtype=past.joints.dtype)
    dj = past.joints[:, -1] - past.joints[:, -2]  # (B, J, 3)
    dt = past.object_translation[:, -1] - past.object_translation[:, -2]
    joints = past.joints[:, -1:] + k[None, :, None, None] * dj[:, None]
    trans = past.object_translation[:, -1:] + k[None, :, None] * dt[:, None]
    step = past.object_rotation[:, -1] @ past.object_rotation[:, -2].transpose(-1, -2)
    rots, r = [], past.object_rotation[:, -1]
    for _ in range(future):
        r = step @ r
        rots.append(r)
    return Motion(joints, torch.stack(rots, 1), trans)


def damped_velocity(past: Motion, future: int, damping: float, object_damping: float
                    ) -> Motion:
    """Continue the last velocity of the joints and of the object's position, damped per
    frame by ``damping`` and ``object_damping`` (close to the reference that the residual
    target diffuses over); the object keeps its last rotation."""
    k = torch.arange(1, future + 1, dtype=past.joints.dtype)
    reach = torch.cumsum(damping ** k, 0)  # (F,)
    reach_o = torch.cumsum(object_damping ** k, 0)
    dj = past.joints[:, -1] - past.joints[:, -2]
    dt = past.object_translation[:, -1] - past.object_translation[:, -2]
    last = zero_velocity(past, future)
    return Motion(last.joints + reach[None, :, None, None] * dj[:, None], last.object_rotation,
                  last.object_translation + reach_o[None, :, None] * dt[:, None])
