"""Rotation conversions in torch: quaternion (x y z w), matrix, 6D (Zhou et al. 2019).

Built on roma, whose quaternions are also x y z w. All functions are batched over any leading
dimensions and differentiable.
"""

from __future__ import annotations

import roma
import torch


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion x y z w (normalised here) -> (..., 3, 3) rotation matrix."""
    return roma.unitquat_to_rotmat(q / q.norm(dim=-1, keepdim=True))


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion x y z w with w >= 0."""
    q = roma.rotmat_to_unitquat(m)
    return q * torch.where(q[..., 3:] < 0, -1.0, 1.0)


def matrix_to_6d(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns of the matrix, column after column."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def sixd_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns (any 6D input is valid)."""
    cols = torch.stack([d6[..., :3], d6[..., 3:]], dim=-1)  # (..., 3, 2)
    return roma.special_gramschmidt(cols)


def nearest_rotation(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3, 3): the rotation nearest m in the Frobenius norm, U diag(1, 1,
    det(U V^T)) V^T of m's SVD (what ``roma.special_procrustes`` gives; its default Horn
    method took 4-5x as long on a window's 25 matrices, its SVD method 2x, for the wrapper
    of its own gradient). A matrix that is not finite gives NaN (the SVD itself would raise),
    as Horn's method does, so that the forecast's own check refuses it."""
    bad = ~torch.isfinite(m).flatten(-2).all(-1)
    finite = bool(not bad.any())
    if not finite:
        m = torch.where(bad[..., None, None], torch.eye(3, dtype=m.dtype), m)
    u, _, vh = torch.linalg.svd(m)
    d = torch.linalg.det(u @ vh)
    r = u @ torch.cat([vh[..., :2, :], d[..., None, None] * vh[..., 2:, :]], -2)
    return r if finite else torch.where(bad[..., None, None], torch.nan, r)


def quat_to_6d(q: torch.Tensor) -> torch.Tensor:
    return matrix_to_6d(quat_to_matrix(q))


def sixd_to_quat(d6: torch.Tensor) -> torch.Tensor:
    return matrix_to_quat(sixd_to_matrix(d6))


def rot_z(angle: torch.Tensor) -> torch.Tensor:
    """(...,) angle in radians -> (..., 3, 3) rotation about +z."""
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(angle), torch.ones_like(angle)
    return torch.stack(
        [torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1),
         torch.stack([zero, zero, one], -1)],
        dim=-2,
    )


def quat_l1(q_pred: torch.Tensor, q_true: torch.Tensor) -> torch.Tensor:
    """Mean absolute quaternion difference over the 4 components, min over the sign of q.

    (..., 4), (..., 4) -> (...). q and -q are the same rotation, so the error takes the nearer.
    """
    d_pos = (q_pred - q_true).abs().mean(-1)
    d_neg = (q_pred + q_true).abs().mean(-1)
    return torch.minimum(d_pos, d_neg)
