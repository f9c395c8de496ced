import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from model import body_kernels, rotations
from model.body import (
    BONE_NAMES,
    MARKER_NAMES,
    NUM_MARKERS,
    CapsuleBody,
    Capsules,
    capsule_sdf,
    capsule_sdf_and_normal,
    capsule_sdf_and_normal_below,
    capsule_sdf_below,
    skeleton_size,
)
from model.data import procedural
from model.hoi import JOINT, Motion


@pytest.fixture
def joints():
    return Motion.from_sequences([procedural.untouched(frames=20)]).joints  # (1, 20, 22, 3)


def _dense_capsule_surface(a, b, r, n=20000, seed=0):
    """Brute force: many points on each capsule's surface, kept if on the union's surface."""
    g = np.random.default_rng(seed)
    pts = []
    for ai, bi, ri in zip(a, b, r, strict=True):
        t = g.uniform(0, 1, n)
        d = g.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        axis = (bi - ai) / np.linalg.norm(bi - ai)
        d_perp = d - (d @ axis)[:, None] * axis
        d_perp /= np.linalg.norm(d_perp, axis=1, keepdims=True)
        pts.append(ai + t[:, None] * (bi - ai) + ri * d_perp)  # cylinder part
        pts.append(ai + ri * d)
        pts.append(bi + ri * d)  # end spheres
    return np.concatenate(pts)


def test_capsule_sdf_matches_brute_force(joints):
    body = CapsuleBody()
    j = joints[:, :1]
    c = body.capsules(j)
    a, b, r = (x[0, 0].double().numpy() for x in (c.a, c.b, c.r))
    surf = _dense_capsule_surface(a, b, r)
    q = np.random.default_rng(1).uniform([-0.6, -0.6, 0], [0.6, 0.6, 1.9], (2000, 3))
    sdf = body.signed_distance(j.double(), torch.from_numpy(q)[None, None])[0, 0].numpy()
    outside = sdf > 0.01
    union_surface = surf[body.signed_distance(j.double(), torch.from_numpy(surf)[None, None])
                         [0, 0].numpy() > -1e-6]
    brute = cKDTree(union_surface).query(q[outside])[0]
    assert np.abs(brute - sdf[outside]).max() < 0.006


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("ceiling", [0.0, 0.01, 0.2])
def test_capsule_sdf_below_is_the_sdf_clipped_at_its_ceiling(joints, ceiling, compiled):
    """Measuring only the capsules near each frame's object gives the plain union SDF
    wherever it is below the ceiling, and the ceiling elsewhere (by the compiled loop and by
    the torch formulas)."""
    body_kernels.enable(compiled)
    try:
        _check_capsule_sdf_below(joints, ceiling)
    finally:
        body_kernels.enable(True)


def _check_capsule_sdf_below(joints, ceiling):
    c = CapsuleBody().capsules(joints)  # (1, 20, K)
    g = torch.Generator().manual_seed(0)
    box = (torch.rand(300, 3, generator=g) - 0.5) * torch.tensor([0.5, 0.4, 0.3])
    # Each frame's box somewhere else: through the chest, at a hand, beside the body, far off.
    centres = torch.stack([torch.tensor([0.0, 0.0, 1.2]), c.b[0, 0, 10], torch.tensor(
        [0.45, 0.0, 1.0]), torch.tensor([4.0, 4.0, 1.0])])[torch.arange(20) % 4]
    pts = (box[None] + centres[:, None])[None]  # (1, 20, 300, 3)
    plain = capsule_sdf(c, pts)
    got = capsule_sdf_below(c, pts, ceiling)
    torch.testing.assert_close(got, plain.clamp(max=ceiling), atol=1e-5, rtol=0)
    assert (plain < 0).any() and (plain[0, 3::4] > ceiling).all()  # inside and far both met
    # Nothing near any capsule: the ceiling everywhere.
    far = capsule_sdf_below(c, pts + 100.0, ceiling)
    assert (far == ceiling).all()



@pytest.mark.parametrize("compiled", [True, False])
def test_the_capsule_below_the_ceiling_is_the_one_that_decides_the_distance(joints, compiled):
    """``capsule_sdf_below_and_capsule``: wherever the value is below the ceiling, the named
    capsule's own distance is that value (by the compiled loop and by the torch formulas),
    on the crossed bodies with points all around them."""
    from model.body import capsule_sdf_below_and_capsule

    body = CapsuleBody()
    j = _crossed(joints)
    g = torch.Generator().manual_seed(6)
    near = j[:, :, torch.randint(0, 22, (200,), generator=g)]
    points = near + 0.15 * (2 * torch.rand(near.shape, generator=g) - 1)
    # Every other frame, the points in a 16 cm box at the left hand instead (most capsules
    # then lie beyond the ceiling of the whole set and go unmeasured).
    hand = j[:, 1::2, JOINT["l_wrist"]][:, :, None]
    points[:, 1::2] = hand + 0.08 * (2 * torch.rand(points[:, 1::2].shape, generator=g) - 1)
    c = body.capsules(j)
    body_kernels.enable(compiled)
    try:
        d, k = capsule_sdf_below_and_capsule(c, points, 0.02)
    finally:
        body_kernels.enable(True)
    below = d < 0.02
    assert below.float().mean() > 0.2 and (d < 0).any() and (~below).any()
    own = Capsules(c.a[..., None, :, :].expand(*k.shape, -1, -1).gather(
                       -2, k[..., None, None].expand(*k.shape, 1, 3)),
                   c.b[..., None, :, :].expand(*k.shape, -1, -1).gather(
                       -2, k[..., None, None].expand(*k.shape, 1, 3)),
                   c.r[..., None, :].expand(*k.shape, -1).gather(-1, k[..., None]))
    mine = capsule_sdf(Capsules(own.a.double(), own.b.double(), own.r.double()),
                       points.double()[..., None, :])[..., 0]  # each point to its capsule
    torch.testing.assert_close(mine[below], d[below].double(), atol=2e-5, rtol=0)
    exact = capsule_sdf(body.capsules(j.double()), points.double())
    torch.testing.assert_close(d.double(), exact.clamp(max=0.02), atol=2e-5, rtol=0)

def _direct_sdf_and_normal(c, pts):
    """The least distance and its capsule's outward normal, by each capsule's offset from
    the point (the direct formula; capsules (..., K), points (..., N, 3))."""
    ab = c.b - c.a
    ap = pts[..., :, None, :] - c.a[..., None, :, :]  # (..., N, K, 3)
    t = ((ap * ab[..., None, :, :]).sum(-1) / (ab * ab).sum(-1)[..., None, :]).clamp(0, 1)
    offset = ap - t[..., None] * ab[..., None, :, :]
    d = offset.norm(dim=-1) - c.r[..., None, :]
    best = d.argmin(-1)
    off = offset.gather(-2, best[..., None, None].expand(*best.shape, 1, 3))[..., 0, :]
    return d.gather(-1, best[..., None])[..., 0], off / off.norm(dim=-1, keepdim=True)


def test_capsule_sdf_and_normal_is_the_nearest_capsule_by_the_direct_formula(joints):
    """The union SDF and normal equal, per point, those of the capsule with the least
    distance measured directly (offset from the segment, float64): on the body's capsules
    with points all around it, and where two capsules are the same (an exact tie)."""
    c = CapsuleBody().capsules(joints[:, :3].double())  # (1, 3, K)
    g = torch.Generator().manual_seed(2)
    pts = (torch.rand(1, 3, 500, 3, generator=g, dtype=torch.float64) - 0.5) \
        * torch.tensor([1.2, 1.2, 2.0], dtype=torch.float64) + torch.tensor(
            [0.0, 0.0, 1.0], dtype=torch.float64)
    want, want_normal = _direct_sdf_and_normal(c, pts)
    got, normal = capsule_sdf_and_normal(c, pts)
    torch.testing.assert_close(got, want, atol=1e-9, rtol=0)
    torch.testing.assert_close(normal, want_normal, atol=1e-9, rtol=0)
    assert (got < 0).any() and (got > 0).any()
    # The first capsule twice: every point's two best are a tie at the same distance.
    twice = Capsules(torch.cat([c.a[..., :1, :], c.a], -2), torch.cat([c.b[..., :1, :], c.b], -2),
                     torch.cat([c.r[..., :1], c.r], -1))
    again, normal_again = capsule_sdf_and_normal(twice, pts)
    torch.testing.assert_close(again, want, atol=1e-9, rtol=0)
    torch.testing.assert_close(normal_again, normal, atol=1e-9, rtol=0)


@pytest.mark.parametrize("ceiling", [0.0, 0.01, 0.2])
def test_capsule_sdf_and_normal_below_is_the_direct_formula_below_its_ceiling(joints, ceiling):
    """Measuring only the capsules near each frame's object gives, wherever the distance is
    below the ceiling, the distance and normal of the nearest capsule by the direct formula
    (float64), and at least the ceiling elsewhere: each frame's box through the chest, at a
    hand, beside the body, far off."""
    c = CapsuleBody().capsules(joints.double())  # (1, 20, K)
    g = torch.Generator().manual_seed(0)
    box = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) \
        * torch.tensor([0.5, 0.4, 0.3], dtype=torch.float64)
    f64 = torch.float64
    centres = torch.stack([torch.tensor([0.0, 0.0, 1.2], dtype=f64), c.b[0, 0, 10], torch.tensor(
        [0.45, 0.0, 1.0], dtype=f64), torch.tensor([4.0, 4.0, 1.0], dtype=f64)])[
        torch.arange(20) % 4]
    pts = (box[None] + centres[:, None])[None]  # (1, 20, 300, 3)
    want, want_normal = _direct_sdf_and_normal(c, pts)
    got, normal = capsule_sdf_and_normal_below(c, pts, ceiling)
    below = want < ceiling
    assert below.any() and (want < 0).any() and (want[0, 3::4] > ceiling).all()
    torch.testing.assert_close(got[below], want[below], atol=1e-9, rtol=0)
    torch.testing.assert_close(normal[below], want_normal[below], atol=1e-9, rtol=0)
    assert (got[~below] >= ceiling).all()
    assert (capsule_sdf_and_normal_below(c, pts + 100.0, ceiling)[0] == math.inf).all()


def test_capsule_sdf_and_normal_below_with_one_capsule_near():
    """A set of points near one capsule of two (the other far off): that capsule's distance
    and normal (the ranking of two still has two to rank)."""
    c = Capsules(torch.tensor([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]),
                 torch.tensor([[0.0, 0.0, 1.0], [5.0, 0.0, 1.0]]), torch.tensor([0.1, 0.1]))
    pts = torch.tensor([[0.05, 0.0, 0.5], [0.0, 0.15, 0.2]])  # 5 cm inside, 5 cm out
    d, normal = capsule_sdf_and_normal_below(c, pts, 0.1)
    torch.testing.assert_close(d, torch.tensor([-0.05, 0.05]))
    torch.testing.assert_close(normal, torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))


def test_sdf_gradient_flows_to_joints(joints):
    j = joints[:, :2].clone().requires_grad_(True)
    p = torch.tensor([[[[0.3, 0.0, 1.0]]]]).expand(1, 2, 1, 3)
    CapsuleBody().signed_distance(j, p).sum().backward()
    assert torch.isfinite(j.grad).all() and j.grad.abs().sum() > 0


def test_markers_on_surface_and_rigid(joints):
    body = CapsuleBody()
    assert NUM_MARKERS == 67 and len(set(MARKER_NAMES)) == 67
    m = body.markers(joints)
    assert m.shape == (1, 20, 67, 3)
    # On the body's surface; where two capsules meet in a crevice, a marker may stay up to
    # 1.5 cm inside the neighbour (its own capsule's surface), never outside the body.
    sd = body.signed_distance(joints, m)
    assert sd.max() < 1e-4 and sd.min() > -0.015
    assert (sd.abs() < 1e-3).float().mean() > 0.95
    # Stable under motion: a rigidly moved body carries its markers rigidly.
    r = rotations.rot_z(torch.tensor(1.1))
    moved = joints @ r.T + torch.tensor([2.0, -1.0, 0.0])
    torch.testing.assert_close(body.markers(moved), m @ r.T + torch.tensor([2.0, -1.0, 0.0]),
                               atol=1e-5, rtol=0)


def test_hand_markers_are_at_the_hands(joints):
    body = CapsuleBody()
    m = body.markers(joints)[0, 0]
    j = joints[0, 0]
    palm = MARKER_NAMES.index("l_palm")
    assert (m[palm] - j[20]).norm() < 0.1  # l_wrist
    assert m[MARKER_NAMES.index("head_top"), 2] > j[15, 2]


def test_radii_scale_with_skeleton(joints):
    body = CapsuleBody()
    small = joints * 0.6
    assert math.isclose(float(skeleton_size(small)), 0.6 * float(skeleton_size(joints)),
                        rel_tol=1e-5)
    torch.testing.assert_close(body.capsules(small).r, 0.6 * body.capsules(joints).r)


def test_surface_samples_and_mesh(joints):
    body = CapsuleBody()
    pts = body.surface_samples(joints[0, 0], 1000, torch.Generator().manual_seed(0))
    assert pts.shape == (1000, 3)
    assert body.signed_distance(joints[:, :1], pts[None, None]).abs().max() < 1e-4
    mesh = body.mesh(joints[0, 0])
    assert len(mesh.faces) > 1000 and mesh.bounds[1][2] > 1.6


def test_a_subset_of_markers_is_placed_as_in_the_whole_set(joints):
    body = CapsuleBody()
    only = [3, 40, 12, 66]
    torch.testing.assert_close(body.markers(joints, only=only), body.markers(joints)[:, :, only])


def _torch_markers(body, joints, **kw):
    """The markers by the torch formulas (the compiled loops off)."""
    body_kernels.enable(False)
    try:
        return body.markers(joints, **kw)
    finally:
        body_kernels.enable(True)


def _crossed(joints):
    """Three bodies: the walk, the same with every joint jittered by up to 4 cm, and one whose
    left wrist (hence the hand's end segment) is pulled into the chest and right knee into
    the other thigh, so markers fall inside neighbouring capsules and are moved out."""
    g = torch.Generator().manual_seed(5)
    jitter = joints + 0.04 * (2 * torch.rand(joints.shape, generator=g) - 1)
    crossed = joints.clone()
    crossed[..., JOINT["l_wrist"], :] = 0.5 * (joints[..., JOINT["spine3"], :]
                                              + joints[..., JOINT["spine2"], :])
    crossed[..., JOINT["r_knee"], :] = joints[..., JOINT["l_knee"], :] + \
        torch.tensor([0.0, 0.03, 0.05])
    return torch.cat([joints, jitter, crossed])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_markers_are_the_torch_formulas(joints, dtype):
    body = CapsuleBody()
    j = _crossed(joints).to(dtype)
    assert body_kernels.applies(j)
    fast, slow = body.markers(j), _torch_markers(body, j)
    assert fast.shape == slow.shape == (3, 20, 67, 3) and fast.dtype == dtype
    atol = 2e-6 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(fast, slow, atol=atol, rtol=0)
    only = [3, 40, 12, 66]
    torch.testing.assert_close(body.markers(j, only=only), slow[:, :, only], atol=atol, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_capsules_and_sizes_are_the_torch_formulas(joints, dtype):
    """``CapsuleBody.capsules`` and ``scale`` where no gradient is asked for run compiled
    loops (``body_kernels.capsules``, ``skeleton_sizes``): the torch formulas' ends, radii
    and sizes to float rounding, for bodies of three sizes, each size given or from the
    joints, with an end segment whose direction is degenerate (the left wrist on its elbow)."""
    body = CapsuleBody()
    j = torch.cat([_crossed(joints), 0.6 * joints]).to(dtype)  # (4, 20, 22, 3)
    j[3, 0, JOINT["l_wrist"]] = j[3, 0, JOINT["l_elbow"]]  # a hand's direction of length 0
    given = torch.tensor([1.0, 0.9, 1.2, 0.6], dtype=dtype)
    got = [(body.scale(j), body.capsules(j), body.capsules(j, given))]
    body_kernels.enable(False)
    try:
        want = [(body.scale(j), body.capsules(j), body.capsules(j, given))]
    finally:
        body_kernels.enable(True)
    atol = 2e-6 if dtype == torch.float32 else 1e-12
    (size, free, fixed), (size_, free_, fixed_) = got[0], want[0]
    torch.testing.assert_close(size, size_, atol=atol, rtol=0)
    assert float((size_[:3] - size_[3]).abs().min()) > 0.1  # the sizes differ
    for c, c_ in ((free, free_), (fixed, fixed_)):
        for x, x_ in ((c.a, c_.a), (c.b, c_.b), (c.r, c_.r)):
            assert x.shape == x_.shape and x.dtype == dtype
            torch.testing.assert_close(x, x_, atol=atol, rtol=0)
    torch.testing.assert_close(fixed.r[:, 0], body.capsules(j[:1], given[:1]).r[0, 0] *
                               given[:, None] / given[0], atol=atol, rtol=0)


def test_the_compiled_markers_move_markers_out_of_a_neighbour(joints):
    """The crossed body's left hand lies in its chest: some of the hand's markers leave
    their own capsule's surface (moved out by the loop) and all lie on or outside the union."""
    body = CapsuleBody()
    j = _crossed(joints)[2:]
    hand = [i for i, n in enumerate(MARKER_NAMES) if n in ("l_palm", "l_hand_back",
                                                            "l_hand_front", "l_wrist_in",
                                                            "l_wrist_out")]
    m = body.markers(j)[:, :, hand]
    c = body.capsules(j)
    own = BONE_NAMES.index("l_hand")
    on_own = capsule_sdf(Capsules(c.a[..., own:own + 1, :], c.b[..., own:own + 1, :],
                                  c.r[..., own:own + 1]), m)
    assert on_own.abs().max() > 0.005  # moved off the hand's own surface
    assert body.signed_distance(j, m).min() > -1e-4  # not inside any capsule


def test_markers_that_need_a_gradient_take_the_torch_formulas(joints):
    body = CapsuleBody()
    j = joints.clone().requires_grad_(True)
    assert not body_kernels.applies(j)
    m = body.markers(j)
    m.sum().backward()
    assert j.grad is not None and torch.isfinite(j.grad).all() and j.grad.abs().sum() > 0
    with torch.no_grad():
        assert body_kernels.applies(j)
        torch.testing.assert_close(body.markers(j), m.detach(), atol=2e-6, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_union_sdf_is_the_torch_formula(joints, dtype):
    """Points around and inside the bodies (each within 20 cm of a joint along every axis),
    one capsule set per frame, and one set broadcast over the frames' points."""
    body = CapsuleBody()
    j = _crossed(joints).to(dtype)
    g = torch.Generator().manual_seed(2)
    near = j[:, :, torch.randint(0, 22, (300,), generator=g)]
    points = near + 0.2 * (2 * torch.rand(near.shape, generator=g, dtype=dtype) - 1)
    c = body.capsules(j)
    body_kernels.enable(False)
    try:
        slow = capsule_sdf(c, points)
        first = Capsules(c.a[:, :1], c.b[:, :1], c.r[:, :1])
        slow_broadcast = capsule_sdf(first, points)
        exact = capsule_sdf(body.capsules(j.double()), points.double())  # float64
    finally:
        body_kernels.enable(True)
    fast = capsule_sdf(c, points)
    assert (slow < 0).float().mean() > 0.05 and (slow > 0).float().mean() > 0.5
    # The loop measures each capsule directly: to float32 rounding of the float64 formula;
    # the torch path's dot products (|p - a|^2 expanded) are off by up to ~1e-5 m in float32.
    atol = 2e-6 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(fast.double(), exact, atol=atol, rtol=0)
    torch.testing.assert_close(fast, slow, atol=2e-5 if dtype == torch.float32 else 1e-9,
                               rtol=0)
    torch.testing.assert_close(capsule_sdf(first, points), slow_broadcast, atol=2e-5, rtol=0)


def test_the_compiled_nearest_point_distance_is_the_least_distance():
    """Against the direct formula in float64; ``torch.cdist`` (the torch path), which
    measures by |x|^2 + |y|^2 - 2 x.y, is off by up to about 1e-5 m at these sizes."""
    from model.geometry import marker_object_distance

    g = torch.Generator().manual_seed(1)
    markers, points = torch.rand(3, 7, 67, 3, generator=g), torch.rand(3, 7, 64, 3, generator=g)

    def direct(x, y):
        return (x.double()[..., :, None, :] - y.double()[..., None, :, :]).norm(dim=-1).amin(-1)

    assert body_kernels.applies(markers, points)
    fast = marker_object_distance(markers, points)
    torch.testing.assert_close(fast.double(), direct(markers, points), atol=1e-6, rtol=0)
    torch.testing.assert_close(fast, torch.cdist(markers, points).amin(-1), atol=3e-5, rtol=0)
    one = points[:1, :1]  # broadcast over rows and frames
    torch.testing.assert_close(marker_object_distance(markers, one).double(),
                               direct(markers, one.expand(3, 7, 64, 3)), atol=1e-6, rtol=0)


@pytest.mark.parametrize("compiled", [True, False])
def test_the_nearest_point_distance_below_a_ceiling_is_the_distance_clipped(compiled):
    """With a ceiling, each distance is min(distance, ceiling), also where whole frames'
    points lie far from every marker (the loop skips those markers) or straddle them."""
    from model.geometry import marker_object_distance

    g = torch.Generator().manual_seed(3)
    markers = torch.rand(2, 6, 67, 3, generator=g)
    points = 0.3 * torch.rand(2, 6, 64, 3, generator=g)
    # Frames with the points moved: beside the markers, at their edge, two metres off.
    points = points + torch.tensor([[0.0, 0, 0], [0.5, 0.5, 0.5], [1.1, 0, 0],
                                    [2.0, 2.0, 2.0], [0.9, 0.9, 0.0], [-0.2, 0, 0]])[None, :, None]
    # And a frame whose points lie on a sphere with markers just outside it, beside them:
    # outside the points' bounding sphere, yet nearer than the ceiling.
    on = torch.nn.functional.normalize(torch.randn(64, 3, generator=g), dim=-1)
    points[:, 5] = 0.2 * on
    markers[:, 5] = (0.21 + 0.05 * torch.rand(67, 1, generator=g)) * on.repeat(2, 1)[:67]
    direct = (markers.double()[..., :, None, :] - points.double()[..., None, :, :]) \
        .norm(dim=-1).amin(-1)
    assert ((direct[:, 5] < 0.05) & (direct[:, 5] > 0.0)).float().mean() > 0.5
    body_kernels.enable(compiled)
    try:
        for ceiling in (0.0, 0.05, 0.3):
            got = marker_object_distance(markers, points, ceiling=ceiling)
            torch.testing.assert_close(got.double(), direct.clamp(max=ceiling),
                                       atol=3e-5 if not compiled else 1e-6, rtol=0)
            assert (got <= ceiling).all()
    finally:
        body_kernels.enable(True)
    d = direct.clamp(max=0.05)
    assert (d < 0.05).any() and (d == 0.05).any() and (direct[:, 3] > 0.05).all()


def test_warm_compiles_every_loop_for_float32(tmp_path):
    """In a fresh process, ``body_kernels.warm`` leaves every compiled loop with a float32
    signature, so the service's first request compiles nothing. With an empty numba cache:
    loops read from a cache leave the helpers that only other loops call without signatures
    of their own (the callers' code holds them). The session's own compile of the loops
    (``tests.servers.compile_geometry_loops``) is that process where it found the cache empty
    (a fresh clone: CI); otherwise a process with an empty cache of its own runs it."""
    import os
    import subprocess
    import sys

    from tests.servers import WARM_CHECK, compile_geometry_loops

    out = compile_geometry_loops()
    if out is None:
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
        out = subprocess.run([sys.executable, "-c", WARM_CHECK], capture_output=True,
                             text=True, timeout=300, check=True, env=env).stdout
    count, cold = out.split(maxsplit=1)
    assert int(count) >= 5 and cold.strip() == "[]", out
