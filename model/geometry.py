"""Contact and penetration between the body and an object, batched in torch.

Shape letters: B batch, T frames, M markers, P object points.
"""

from __future__ import annotations

import torch

from model.body import CapsuleBody
from model.hoi import JOINT, Motion
from model.objects import SDFGrid

CONTACT_THRESHOLD = 0.02  # m: a marker this close to the object's points touches it


def object_points_world(m: Motion, points: torch.Tensor) -> torch.Tensor:
    """Object-frame points (P, 3) or (B, P, 3) posed by m -> (B, T, P, 3) world points."""
    if points.ndim == 2:
        points = points[None].expand(m.joints.shape[0], -1, -1)
    return (torch.einsum("btij,bpj->btpi", m.object_rotation, points)
            + m.object_translation[:, :, None])


def marker_object_distance(markers: torch.Tensor, object_points: torch.Tensor) -> torch.Tensor:
    """Each marker's distance to the nearest object point: (B,T,M,3), (B,T,P,3) -> (B,T,M)."""
    return torch.cdist(markers, object_points).min(dim=-1).values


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
    return marker_object_distance(wrists, object_points_world(m, points)).clamp(max=HAND_REACH)
