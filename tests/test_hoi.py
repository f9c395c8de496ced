import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from model import rotations
from model.data import procedural
from model.hoi import JOINT, Motion, canonical_frame, from_canonical, heading, to_canonical

quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)


@settings(max_examples=60, deadline=None)
@given(quats)
def test_quat_matrix_round_trip_matches_scipy(q):
    q = torch.tensor(q, dtype=torch.float64)
    m = rotations.quat_to_matrix(q)
    ref = Rotation.from_quat(q.numpy()).as_matrix()
    np.testing.assert_allclose(m.numpy(), ref, atol=1e-9)
    back = rotations.matrix_to_quat(m)
    assert rotations.quat_l1(back, q / q.norm()) < 1e-9


@settings(max_examples=60, deadline=None)
@given(quats)
def test_6d_round_trip(q):
    m = rotations.quat_to_matrix(torch.tensor(q, dtype=torch.float64))
    torch.testing.assert_close(rotations.sixd_to_matrix(rotations.matrix_to_6d(m)), m)


def test_6d_of_any_input_is_a_rotation():
    m = rotations.sixd_to_matrix(torch.randn(100, 6, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64).expand(100, 3, 3)
    torch.testing.assert_close(m @ m.transpose(1, 2), eye)
    torch.testing.assert_close(torch.linalg.det(m), torch.ones(100, dtype=torch.float64))


def test_nearest_rotation_is_the_special_procrustes_answer():
    """Blends of two rotations, arbitrary matrices and reflections: a rotation (orthonormal,
    det 1), the one Horn's method gives (roma's, another algorithm), no farther from the
    matrix than any of 2,000 random rotations, and a rotation scaled is that rotation."""
    import roma

    g = torch.Generator().manual_seed(0)
    a, b = (torch.from_numpy(Rotation.random(200, random_state=s).as_matrix()) for s in (1, 2))
    w = torch.rand(200, 1, 1, generator=g, dtype=torch.float64)
    # A reflection with distinct singular values (for a pure one every axis's flip is as near)
    reflect = torch.diag(torch.tensor([1.0, 0.8, -0.5], dtype=torch.float64))
    m = torch.cat([a + w * (b - a), torch.randn(200, 3, 3, generator=g, dtype=torch.float64),
                   a @ reflect])
    r = rotations.nearest_rotation(m)
    eye = torch.eye(3, dtype=torch.float64).expand(len(m), 3, 3)
    torch.testing.assert_close(r @ r.transpose(1, 2), eye)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(len(m), dtype=torch.float64))
    torch.testing.assert_close(r, roma.special_procrustes(m, method="horn"), atol=1e-9, rtol=0)
    others = torch.from_numpy(Rotation.random(2000, random_state=3).as_matrix())
    best = (m[:, None] - others[None]).flatten(2).norm(dim=-1).amin(1)
    assert ((m - r).flatten(1).norm(dim=-1) <= best + 1e-12).all()
    torch.testing.assert_close(rotations.nearest_rotation(2.5 * a), a)
    # A matrix that is not finite gives NaN, and leaves the others as they are.
    m[3, 1, 2], m[7, 0, 0] = float("nan"), float("inf")
    got = rotations.nearest_rotation(m)
    assert got[[3, 7]].isnan().all() and torch.isfinite(got[:3]).all()
    torch.testing.assert_close(got[:3], r[:3])


def test_quat_l1_ignores_sign():
    q = torch.tensor([0.1, 0.2, 0.3, 0.9])
    assert rotations.quat_l1(q, -q) == 0


def _walk(heading_angle=0.7, start=(1.5, -2.0)):
    s = procedural.carry(frames=35, heading=heading_angle, start=start)
    return Motion.from_sequences([s]).repeat(1)


def test_heading_of_procedural_walker():
    m = _walk(heading_angle=0.7)
    assert torch.allclose(heading(m.joints[0, 0]), torch.tensor(0.7), atol=1e-5)


def test_canonical_frame_puts_pelvis_on_origin_facing_x():
    m = _walk()
    frame = canonical_frame(m.frame_slice(0, 10))
    c = to_canonical(m, frame)
    pelvis = c.joints[0, 9, JOINT["pelvis"]]
    assert pelvis[:2].abs().max() < 1e-5
    assert pelvis[2] > 0.5  # height is kept
    assert abs(float(heading(c.joints[0, 9]))) < 1e-5


def test_canonicalise_then_restore_is_identity():
    g = torch.Generator().manual_seed(0)
    m = Motion(torch.randn(4, 35, 22, 3, generator=g),
               rotations.sixd_to_matrix(torch.randn(4, 35, 6, generator=g)),
               torch.randn(4, 35, 3, generator=g))
    frame = canonical_frame(m.frame_slice(0, 10))
    back = from_canonical(to_canonical(m, frame), frame)
    for a, b in ((back.joints, m.joints), (back.object_rotation, m.object_rotation),
                 (back.object_translation, m.object_translation)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("angle", [0.0, math.pi / 2, -2.5])
def test_canonical_form_is_invariant_to_world_placement(angle):
    a = to_canonical(_walk(0.0, (0.0, 0.0)), canonical_frame(_walk(0.0, (0.0, 0.0))))
    m = _walk(angle, (3.0, 1.0))
    b = to_canonical(m, canonical_frame(m))
    torch.testing.assert_close(a.joints, b.joints, atol=1e-4, rtol=0)
    torch.testing.assert_close(a.object_translation, b.object_translation, atol=1e-4, rtol=0)


def test_features_round_trip():
    m = _walk()
    back = Motion.from_features(m.to_features())
    torch.testing.assert_close(back.joints, m.joints)
    torch.testing.assert_close(back.object_rotation, m.object_rotation, atol=1e-5, rtol=0)
