import torch
import trimesh

from model import baselines, metrics, rotations
from model.body import CapsuleBody
from model.data import procedural
from model.geometry import contact_state, markers_inside_object, object_points_inside_body
from model.hoi import PAST, Motion
from model.objects import ObjectAsset, sdf_grid

BODY = CapsuleBody()


def _carry():
    s = procedural.carry(frames=35)
    pts = torch.from_numpy(procedural.box_points((0.3, 0.33, 0.3)))
    return Motion.from_sequences([s]), pts


def test_perfect_forecast_scores_zero():
    m, pts = _carry()
    fut = m.frame_slice(PAST)
    out = metrics.window_metrics(metrics.Forecast(fut, 1), fut, pts[None], BODY)
    for k in ("mpjpe_h", "trans_err", "rot_err", "mpjpe_o", "contact_floating"):
        assert out[k].abs().max() < 1e-3, k


def test_units_are_millimetres_and_floating_detected():
    m, pts = _carry()
    fut = m.frame_slice(PAST)
    shifted = Motion(fut.joints + torch.tensor([0.0, 0.0, 0.1]), fut.object_rotation,
                     fut.object_translation + torch.tensor([0.0, 0.6, 0.0]))
    out = metrics.window_metrics(metrics.Forecast(shifted, 1), fut, pts[None], BODY)
    assert abs(float(out["mpjpe_h"]) - 100.0) < 1e-2
    assert abs(float(out["trans_err"]) - 600.0) < 1e-2
    assert abs(float(out["mpjpe_o"]) - 600.0) < 1e-2
    assert float(out["contact_floating"]) == 100.0  # truth holds the box, prediction floats


def test_rotation_error_ignores_quaternion_sign():
    m, pts = _carry()
    fut = m.frame_slice(PAST)
    flipped = rotations.quat_to_matrix(-fut.object_quat())
    out = metrics.window_metrics(
        metrics.Forecast(Motion(fut.joints, flipped, fut.object_translation), 1), fut,
        pts[None], BODY)
    assert float(out["rot_err"]) < 1e-3


def test_best_of_many_takes_the_best_sample():
    m, pts = _carry()
    fut = m.frame_slice(PAST)
    bad = Motion(fut.joints + 0.5, fut.object_rotation, fut.object_translation)
    both = Motion(torch.cat([bad.joints, fut.joints]), torch.cat([bad.object_rotation,
                  fut.object_rotation]), torch.cat([bad.object_translation,
                                                     fut.object_translation]))
    per = metrics.window_metrics(metrics.Forecast(both, 2), fut, pts[None], BODY)
    assert per["mpjpe_h"].shape == (1, 2)
    assert float(metrics.best_of_many(per)["mpjpe_h"][0]) < 1e-3


def test_baselines_exact_on_their_own_motions():
    m, _ = _carry()  # constant walking speed, constant object velocity
    past, fut = m.frame_slice(0, PAST), m.frame_slice(PAST)
    cv = baselines.constant_velocity(past, 25)
    torch.testing.assert_close(cv.object_translation, fut.object_translation, atol=1e-4, rtol=0)
    static = Motion(past.joints[:, -1:].expand(-1, 35, -1, -1), past.object_rotation[:, -1:]
                    .expand(-1, 35, -1, -1), past.object_translation[:, -1:].expand(-1, 35, -1))
    zv = baselines.zero_velocity(static.frame_slice(0, PAST), 25)
    torch.testing.assert_close(zv.joints, static.frame_slice(PAST).joints)


def test_constant_velocity_continues_rotation():
    angles = torch.arange(12) * 0.1
    rot = rotations.rot_z(angles)[None]
    m = Motion(torch.zeros(1, 12, 22, 3), rot, torch.zeros(1, 12, 3))
    cv = baselines.constant_velocity(m.frame_slice(0, 10), 2)
    torch.testing.assert_close(cv.object_rotation, rot[:, 10:], atol=1e-5, rtol=0)


def test_contact_and_penetration_on_procedural_scenes():
    m, pts = _carry()
    _, touching = contact_state(BODY, m, pts)
    assert touching.any(-1).all()  # a carried box touches the hands in every frame
    u = procedural.untouched(frames=10)
    mu = Motion.from_sequences([u])
    _, touching_u = contact_state(BODY, mu, torch.from_numpy(procedural.box_points((.4, .4, .4))))
    assert not touching_u.any()
    assert object_points_inside_body(BODY, m, pts).float().mean() < 0.02
    # A box moved into the torso is mostly inside the body, and markers inside the box.
    inside = Motion(m.joints, m.object_rotation, m.joints[:, :, 3] * 1.0)
    assert object_points_inside_body(BODY, inside, pts * 0.3).float().mean() > 0.5
    import trimesh
    grid = sdf_grid(ObjectAsset.from_mesh(trimesh.creation.box((0.3, 0.33, 0.3))), 32)
    assert (markers_inside_object(BODY, inside, grid) < 0).any()
    assert not (markers_inside_object(BODY, mu, grid) < 0).any()


def test_plausibility_metrics_on_a_sunk_forecast():
    """A forecast sunk so that the body's lowest point is 3 cm below the floor reads 30 mm of
    ground penetration; with the object's SDF grid far from the body, nothing is inside it."""
    m, pts = _carry()
    truth = m.frame_slice(PAST)
    body = CapsuleBody()
    c = body.capsules(truth.joints)
    lowest = (torch.minimum(c.a[..., 2], c.b[..., 2]) - c.r).amin(-1)  # (B, F)
    sunk = truth.joints.clone()
    sunk[..., 2] -= lowest[..., None] + 0.03
    far = truth.object_translation + 10.0
    pred = Motion(sunk, truth.object_rotation, far)
    sdf = sdf_grid(ObjectAsset.from_mesh(trimesh.creation.box((0.3, 0.33, 0.3))), resolution=24)
    out = metrics.window_metrics(metrics.Forecast(pred, 1), truth, pts[None], body,
                                 sdfs=[sdf] * truth.joints.shape[0])
    torch.testing.assert_close(out["ground"], torch.full_like(out["ground"], 30.0), atol=1e-3,
                               rtol=0)
    assert (out["hand_inside"] == 0).all() and (out["body_depth"] == 0).all()
    assert (out["pene_depth"] == 0).all()  # the object is far from the body
    assert set(metrics.NAMES) <= out.keys() and set(metrics.SDF_NAMES) <= out.keys()
