"""An object nobody touches stays still (``model.geometry.hold_until_touched``), on a
constructed case whose answer is worked out by hand: an object forecast to slide 0.1 m and
turn 10 degrees per frame, and wrists that come within reach only at frame 2."""

import math

import pytest
import torch

from model.geometry import HAND_JOINTS, hold_until_touched
from model.hoi import JOINT, Motion

POINTS = torch.zeros(1, 1, 3)  # the object is one surface point at its origin


def rz(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def motion(wrist_x: list[float], obj_x: list[float], obj_deg: list[float]) -> Motion:
    t = len(wrist_x)
    joints = torch.zeros(1, t, 22, 3)
    for j in HAND_JOINTS:
        joints[0, :, JOINT[j], 0] = torch.tensor(wrist_x)
    trans = torch.zeros(1, t, 3)
    trans[0, :, 0] = torch.tensor(obj_x)
    return Motion(joints, torch.stack([rz(d) for d in obj_deg])[None], trans)


PAST = motion([-1.0], [1.0], [0.0])  # wrists 2 m from the object, which stands at x = 1
FORECAST_X = [1.1, 1.2, 1.3, 1.4, 1.5]  # the forecast slides it 0.1 m a frame ...
FORECAST_DEG = [10.0, 20.0, 30.0, 40.0, 50.0]  # ... and turns it 10 degrees a frame
# The wrists reach 0.15 m from the held object at frame 2 (within 0.2 m, not within 0.1 m).
REACHING = motion([-1.0, -0.5, 0.85, 0.9, 0.95], FORECAST_X, FORECAST_DEG)


def test_untouched_object_is_held_for_every_frame():
    far = motion([-1.0] * 5, FORECAST_X, FORECAST_DEG)
    out = hold_until_touched(PAST, far, POINTS, 0.2)
    assert torch.allclose(out.object_translation[0, :, 0], torch.ones(5))
    assert torch.allclose(out.object_rotation, torch.eye(3).expand(1, 5, 3, 3))
    assert torch.equal(out.joints, far.joints)


def test_touched_object_moves_on_from_where_it_was_held():
    out = hold_until_touched(PAST, REACHING, POINTS, 0.2)
    # Held for frames 0-1; from frame 2 the forecast's own step (0.1 m, 10 degrees a frame,
    # counted from frame 1) is applied to the held pose: no jump.
    assert torch.allclose(out.object_translation[0, :, 0],
                          torch.tensor([1.0, 1.0, 1.1, 1.2, 1.3]), atol=1e-6)
    for frame, deg in enumerate([0.0, 0.0, 10.0, 20.0, 30.0]):
        assert torch.allclose(out.object_rotation[0, frame], rz(deg), atol=1e-6)
    assert torch.equal(out.joints, REACHING.joints)


def test_without_carry_the_object_takes_the_forecast_pose_at_the_touch():
    out = hold_until_touched(PAST, REACHING, POINTS, 0.2, carry=False)
    assert torch.allclose(out.object_translation[0, :, 0],
                          torch.tensor([1.0, 1.0, 1.3, 1.4, 1.5]), atol=1e-6)


@pytest.mark.parametrize("radius", [0.1, 0.0])
def test_smaller_radius_or_zero(radius):
    out = hold_until_touched(PAST, REACHING, POINTS, radius)
    if radius == 0:  # off: the forecast itself
        assert out is REACHING
    else:  # 0.1 m: first reached at frame 4 (0.05 m)
        assert torch.allclose(out.object_translation[0, :, 0],
                              torch.tensor([1.0, 1.0, 1.0, 1.0, 1.1]), atol=1e-6)


def test_object_in_hand_at_the_end_of_the_past_is_free():
    holding = motion([0.9], [1.0], [0.0])  # the wrist 0.1 m from it in the last past frame
    out = hold_until_touched(holding, motion([-1.0] * 5, FORECAST_X, FORECAST_DEG), POINTS,
                             0.2)
    assert torch.allclose(out.object_translation[0, :, 0], torch.tensor(FORECAST_X))


def test_the_distance_decides_what_counts_as_a_touch():
    # A distance that puts the hand 1 m from the object in every frame: never touched, held.
    far = hold_until_touched(PAST, REACHING, POINTS, 0.2,
                             distance=lambda m, p: torch.ones(m.joints.shape[0], m.frames, 2))
    assert torch.allclose(far.object_translation[0, :, 0], torch.ones(5))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_compiled_hold_is_the_torch_formulas(data_root, dtype):
    """A real take's forecast-shaped windows (the box held in some, far in others, the
    wrists near it at the past's end in some), every radius up to the wrists' reach and both
    ways of carrying: the loop (``body_kernels.hold``) gives the torch formulas' poses
    (float64 to 1e-12, float32 to 1e-6), and the cases all occur."""
    from model import body_kernels
    from model.data import omomo

    seq = omomo.load_sequence(data_root / "omomo/sequences/sub8_largebox_000.pt")
    pts = omomo.load_all_object_points(data_root / "omomo")["largebox"][None].to(dtype)
    m = Motion.from_sequences([seq])
    m = Motion(m.joints.to(dtype), m.object_rotation.to(dtype), m.object_translation.to(dtype))
    starts = range(0, m.frames - 40, 23)
    cut = lambda a, b: Motion.concat([m.frame_slice(s + a, s + b) for s in starts], 0)  # noqa: E731
    past, future = cut(0, 10), cut(10, 35)
    far = Motion(future.joints, future.object_rotation, future.object_translation + 3.0)
    # The person gone after the past (only the past's last wrists can touch the object) ...
    gone = Motion(future.joints + 3.0, future.object_rotation, future.object_translation)
    # ... and the object held a little aside, so that the moving wrists reach it later.
    aside = [Motion(past.joints, past.object_rotation, past.object_translation
                    + torch.tensor(d, dtype=dtype)) for d in ([0.3, 0, 0], [0, -0.3, 0])]
    firsts = set()
    for radius in (0.05, 0.2, 0.5, 1.0):
        for carry in (True, False):
            for p, fut in ((past, future), (past, far), (past, gone),
                           *((a, future) for a in aside)):
                body_kernels.enable(False)
                try:
                    want = hold_until_touched(p, fut, pts, radius, carry)
                finally:
                    body_kernels.enable(True)
                got = hold_until_touched(p, fut, pts, radius, carry)
                tol = 1e-12 if dtype == torch.float64 else 1e-6
                torch.testing.assert_close(got.object_rotation, want.object_rotation,
                                           atol=tol, rtol=0)
                torch.testing.assert_close(got.object_translation, want.object_translation,
                                           atol=tol, rtol=0)
                assert got.joints is fut.joints
                held = (want.object_translation == p.object_translation[:, -1:]).all(-1)
                firsts.update(int(h.sum()) for h in held)
    assert 0 in firsts and 25 in firsts and len(firsts - {0, 25}) >= 3  # touched mid-window
