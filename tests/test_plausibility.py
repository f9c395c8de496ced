"""Plausibility measures on constructed cases with known answers (issue 11): the body inside
an object by its SDF grid, the object inside the body, the ground, foot skating."""

import numpy as np
import pytest
import torch
import trimesh

from model import body_kernels
from model.body import BONE, SURFACE_PER_CAPSULE, BodyConfig, CapsuleBody, surface_capsule
from model.data import procedural
from model.geometry import (
    FOOT_CONTACT_HEIGHT,
    body_into_object,
    foot_skating,
    ground_penetration,
    object_into_body,
)
from model.hoi import FPS, JOINT, Motion
from model.objects import ObjectAsset, SDFGrid, sdf_grid

BODY = CapsuleBody(BodyConfig(scale_with_size=False))  # the reference radii, exactly
HALF = 0.25  # m: half the side of the test cube


@pytest.fixture(scope="module")
def cube():
    return sdf_grid(ObjectAsset.from_mesh(trimesh.creation.box((2 * HALF,) * 3)), resolution=48)


def _pose(frames: int = 2) -> torch.Tensor:
    """One standing pose held still for ``frames`` frames: (1, T, J, 3)."""
    first = Motion.from_sequences([procedural.untouched(frames=1)]).joints
    return first.expand(1, frames, -1, -1).clone()


def _placed(joints: torch.Tensor, at: torch.Tensor) -> Motion:
    """The cube (identity rotation) centred on ``at`` (3,) in every frame."""
    b, t = joints.shape[:2]
    return Motion(joints, torch.eye(3).expand(b, t, 3, 3).clone(), at.expand(b, t, 3).clone())


def test_surface_grid_lies_on_each_capsule():
    j = _pose()
    pts = BODY.surface_grid(j)
    c = BODY.capsules(j)
    assert pts.shape == (1, 2, len(BONE) * SURFACE_PER_CAPSULE, 3)
    k = surface_capsule()
    a, b, r = c.a[:, :, k], c.b[:, :, k], c.r[:, :, k]
    t = (((pts - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1)).clamp(0, 1)
    dist = (pts - a - t[..., None] * (b - a)).norm(dim=-1)
    torch.testing.assert_close(dist, r, atol=1e-5, rtol=0)  # each point on its own capsule


def _fingertip(joints: torch.Tensor) -> torch.Tensor:
    """(3,): the pole at the far end of the left hand's capsule in the first frame."""
    c = BODY.capsules(joints)
    hand = BONE["l_hand"]
    a, b = c.a[0, 0, hand], c.b[0, 0, hand]
    return b + c.r[0, 0, hand] * (b - a) / (b - a).norm()


def _by_torch_and_loop(*args) -> tuple[tuple, tuple]:
    """``body_into_object(*args)`` by the torch formulas (the loops off) and as served."""
    body_kernels.enable(False)
    try:
        want = body_into_object(*args)
    finally:
        body_kernels.enable(True)
    return want, body_into_object(*args)


def test_body_into_object_known_depths(cube):
    j = _pose()
    pole = _fingertip(j)
    # The cube centred on the fingertip: that pole is HALF deep, so is the deepest point.
    depth, share, hand_share = body_into_object(BODY, _placed(j, pole), cube)
    torch.testing.assert_close(depth, torch.full_like(depth, HALF), atol=cube.cell, rtol=0)
    assert (hand_share >= 0.5).all() and (share > 0).all() and (share < 0.2).all()
    # Far from the body: nothing inside.
    depth, share, hand_share = body_into_object(BODY, _placed(j, torch.tensor([9.0, 9, 9])),
                                                cube)
    assert (depth == 0).all() and (share == 0).all() and (hand_share == 0).all()


@pytest.mark.parametrize("compiled", [False, True])
def test_body_into_object_sampling_only_near_capsules_gives_the_whole_surface_figures(
        cube, compiled):
    """Sampling only the capsules that reach the object's grid gives what every capsule's
    surface points give: the cube through the chest, at a hand, beside the body, far off; by
    the torch formulas exactly, by the compiled loop (``body_kernels.body_inside``, which
    reads the grid by its own arithmetic) to float32 rounding."""
    body_kernels.enable(compiled)
    try:
        _check_sampling_only_near_capsules(cube, 1e-7 if compiled else 0.0)
    finally:
        body_kernels.enable(True)


def _check_sampling_only_near_capsules(cube, atol: float) -> None:
    j = _pose(frames=4)
    c = BODY.capsules(j)
    at = torch.stack([c.a[0, 0, BONE["chest"]], c.b[0, 0, BONE["l_hand"]],
                      torch.tensor([0.5, 0.0, 1.0]), torch.tensor([6.0, 0.0, 1.0])])
    m = Motion(j, torch.eye(3).expand(1, 4, 3, 3).clone(), at[None].clone())
    pts = BODY.surface_grid(j)  # every capsule's points: the plain formula
    d = cube.query(pts - at[None, :, None])
    hands = torch.isin(surface_capsule(), torch.tensor([BONE["l_hand"], BONE["r_hand"]]))
    depth, share, hand_share = body_into_object(BODY, m, cube)
    torch.testing.assert_close(depth, (-d).clamp(min=0).amax(-1), atol=atol, rtol=0)
    torch.testing.assert_close(share, (d < 0).float().mean(-1), atol=0, rtol=0)
    torch.testing.assert_close(hand_share, (d[..., hands] < 0).float().mean(-1), atol=0, rtol=0)
    assert (share[0, :2] > 0).all() and (hand_share[0, 1] > 0) and share[0, 3] == 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_compiled_body_into_object_is_the_torch_formulas(data_root, dtype):
    """A real take's body against the large box's grid from its mesh, the box put through
    the chest, at each hand, at the pelvis, beside the body and far off in turn (and a grid
    whose inside reaches its border, read through the ball around the whole grid): the loop
    gives the torch formulas' depth and counts (float64 to 1e-9; float32 to 1e-6 m, a count
    off by at most one point whose value rounds across zero)."""
    from model.data import omomo

    seq = omomo.load_sequence(data_root / "omomo/sequences/sub8_largebox_000.pt")
    m = Motion.from_sequences([seq]).frame_slice(60, 84)  # (1, 24)
    mesh = trimesh.load(data_root / "omomo/objects/largebox/largebox.obj", force="mesh")
    box = sdf_grid(ObjectAsset.from_mesh(mesh), resolution=32)
    through = SDFGrid(box.object_id, box.values - 0.15, box.lo, box.hi)  # inside at the border
    assert box.negative_box[2] and not through.negative_box[2]
    c = BODY.capsules(m.joints)
    spots = torch.stack([c.a[0, :, BONE["chest"]], c.b[0, :, BONE["l_hand"]],
                         c.b[0, :, BONE["r_hand"]], m.joints[0, :, JOINT["pelvis"]],
                         m.joints[0, :, JOINT["pelvis"]] + torch.tensor([0.4, 0.0, 0.0]),
                         torch.full((24, 3), 7.0)], 1)[torch.arange(24), torch.arange(24) % 6]
    placed = Motion(m.joints.to(dtype), m.object_rotation.to(dtype), spots[None].to(dtype))
    exact = dtype == torch.float64
    for grid in (box, through):
        want, got = _by_torch_and_loop(BODY, placed, grid)
        torch.testing.assert_close(got[0], want[0], atol=1e-9 if exact else 1e-6, rtol=0)
        # The shares as counts of points (the torch formulas give them in float32).
        for share, of in ((1, len(BONE)), (2, 2)):
            points = of * SURFACE_PER_CAPSULE
            off = ((got[share].double() - want[share].double()) * points).round().abs()
            assert off.max() <= (0 if exact else 1)
        # The cases are met: hands inside, the body inside elsewhere, nothing far off.
        assert (want[2] > 0).sum() >= 4 and (want[1] > 0).sum() >= 10
        assert (want[0][0, 5::6] == 0).all()


def test_points_beyond_a_grid_whose_inside_reaches_its_border_are_read_by_the_loop():
    """A grid (4 nodes a side over the unit cube) whose only inside node is a corner: a point
    beyond that corner, farther from the negative box's centre than the ball around the box,
    still reads inside (the corner's value plus its distance out); the loop, like the torch
    formulas, then looks from the ball around the whole grid."""
    values = np.ones((4, 4, 4), dtype=np.float32)
    values[3, 3, 3] = -0.5
    grid = SDFGrid("corner", values, np.zeros(3, np.float32), np.ones(3, np.float32))
    assert not grid.negative_box[2]
    j = _pose()
    m = _placed(j, _fingertip(j) - torch.tensor([1.2, 1.2, 1.2]))  # its pole at (1.2, 1.2, 1.2)
    want, got = _by_torch_and_loop(BODY, m, grid)
    assert (want[0] > 0.1).all() and (want[2] > 0).all()  # the pole reads -0.15
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, atol=1e-6, rtol=0)


def test_object_into_body_known_depth():
    j = _pose()
    c = BODY.capsules(j)
    chest = BONE["chest"]
    mid = 0.5 * (c.a[0, 0, chest] + c.b[0, 0, chest])  # on the chest capsule's segment
    # Object points: one on the segment (as deep as the union is there), one far outside.
    pts = torch.stack([torch.zeros(3), torch.tensor([5.0, 0, 0])])[None]
    depth, share = object_into_body(BODY, _placed(j, mid), pts)
    expected = -BODY.signed_distance(j[:, :1], mid.view(1, 1, 1, 3))[0, 0, 0]
    assert expected >= c.r[0, 0, chest] - 1e-6  # at least the chest's radius deep
    torch.testing.assert_close(depth[0, 0], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(share, torch.full_like(share, 0.5))


def test_ground_penetration_of_a_body_through_the_floor():
    j = _pose()
    c = BODY.capsules(j)
    lowest = (torch.minimum(c.a[..., 2], c.b[..., 2]) - c.r).amin(-1)  # (1, T)
    raised = j.clone()
    raised[..., 2] -= lowest[..., None] - 0.01  # the lowest point 1 cm above the floor
    assert (ground_penetration(BODY, Motion(raised, torch.eye(3).expand(1, 2, 3, 3),
                                            torch.zeros(1, 2, 3))) == 0).all()
    sunk = j.clone()
    sunk[..., 2] -= lowest[..., None] + 0.05  # the lowest point 5 cm below the floor
    got = ground_penetration(BODY, Motion(sunk, torch.eye(3).expand(1, 2, 3, 3),
                                          torch.zeros(1, 2, 3)))
    torch.testing.assert_close(got, torch.full_like(got, 0.05), atol=1e-6, rtol=0)


def test_foot_skating():
    j = _pose(frames=10)
    feet = [JOINT["l_foot"], JOINT["r_foot"]]
    moving = j.clone()
    moving[..., feet, 2] = FOOT_CONTACT_HEIGHT - 0.02  # both feet on the ground
    still = moving.clone()
    moving[:, :, feet, 0] += torch.arange(10.0)[:, None] * 0.05  # 1.5 m/s at 30 fps
    lifted = moving.clone()
    lifted[..., feet, 2] = 0.3
    eye, zero = torch.eye(3).expand(1, 10, 3, 3), torch.zeros(1, 10, 3)
    assert foot_skating(Motion(moving, eye, zero), 30.0).item() == 1.0
    assert foot_skating(Motion(still, eye, zero), 30.0).item() == 0.0
    assert foot_skating(Motion(lifted, eye, zero), 30.0).item() == 0.0  # not on the ground


def test_one_window_plausibility_builds_the_body_once_with_the_same_answers(cube):
    """``plausibility`` shares one set of capsules and the object's world points between its
    measures: each answer equals the measure computed on its own, and the cube held on the
    fingertip reads HALF deep and in hand contact while the far one reads nothing."""
    from model.geometry import plausibility

    j = _pose().expand(2, -1, -1, -1).clone()
    c = BODY.capsules(j)
    hand = BONE["l_hand"]
    pole = c.b[0, 0, hand] + c.r[0, 0, hand] * (c.b[0, 0, hand] - c.a[0, 0, hand]) / (
        c.b[0, 0, hand] - c.a[0, 0, hand]).norm()
    m = Motion(j, torch.eye(3).expand(2, 2, 3, 3).clone(),
               torch.stack([pole, torch.tensor([9.0, 9, 9])])[:, None].expand(2, 2, 3).clone())
    surface = torch.tensor(trimesh.creation.box((2 * HALF,) * 3).sample(200, seed=0),
                           dtype=torch.float32)
    pts = torch.cat([surface, torch.zeros(1, 3)]).expand(2, -1, -1)  # and one on the fingertip
    p = plausibility(BODY, m, pts, cube, contact=0.1)
    depth, _, hand_share = body_into_object(BODY, m, cube)
    torch.testing.assert_close(p.body_depth, depth.amax(-1), atol=0, rtol=0)
    torch.testing.assert_close(p.hand_inside, hand_share.mean(-1), atol=0, rtol=0)
    odepth, oshare = object_into_body(BODY, m, pts)
    torch.testing.assert_close(p.object_depth, odepth.amax(-1), atol=0, rtol=0)
    torch.testing.assert_close(p.object_inside, oshare.mean(-1), atol=0, rtol=0)
    torch.testing.assert_close(p.ground, ground_penetration(BODY, m).amax(-1), atol=0, rtol=0)
    assert abs(float(p.body_depth[0]) - HALF) <= cube.cell and float(p.body_depth[1]) == 0
    assert int(p.contact_marker[0]) >= 0 and int(p.contact_marker[1]) == -1
    torch.testing.assert_close(p.foot_skating, foot_skating(m, FPS), atol=0, rtol=0)
