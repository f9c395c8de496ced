"""The direct long-horizon forecaster: an untrained one forecasts zero velocity, its forecast
lives in the world the past came from, training lowers its error, and the blend with a
rollout hands over from the rollout to it frame by frame."""

import math

import pytest
import torch

from model.data.windows import rotate_z
from model.hoi import JOINT, PAST, Motion
from model.nets.horizon import (
    HorizonConfig,
    HorizonRegressor,
    object_input_dims,
    object_inputs,
    ramp_blend,
)
from model.rotations import rot_z
from model.training.horizon import HorizonTrainConfig, horizon_loss, train_horizon


def _motion(b=3, t=PAST, seed=0):
    g = torch.Generator().manual_seed(seed)
    joints = torch.randn(b, t, 22, 3, generator=g).cumsum(1) * 0.02 + torch.tensor([0, 0, 1.0])
    yaw = torch.rand(b, t, generator=g) * 2 * math.pi
    trans = torch.randn(b, t, 3, generator=g).cumsum(1) * 0.02
    return Motion(joints, rot_z(yaw.reshape(-1)).reshape(b, t, 3, 3), trans)


def test_an_untrained_network_forecasts_zero_velocity_in_the_world_of_the_past():
    past = _motion()
    net = HorizonRegressor(HorizonConfig(frames=50)).eval()
    f = net.forecast(past)
    assert f.frames == 50
    last = past.frame_slice(PAST - 1)
    torch.testing.assert_close(f.joints, last.joints.expand_as(f.joints), atol=1e-5, rtol=0)
    torch.testing.assert_close(f.object_translation,
                               last.object_translation.expand_as(f.object_translation),
                               atol=1e-5, rtol=0)
    torch.testing.assert_close(f.object_rotation,
                               last.object_rotation.expand_as(f.object_rotation),
                               atol=1e-5, rtol=0)


def test_the_object_inputs_on_a_box_at_a_known_pose():
    """A box 0.2 x 0.4 x 0.6 m (its eight corners) turned 90 degrees about x, its centre
    0.5 m above the floor: its extents along its own axes, its lowest and highest point
    0.3 and 0.7 m (0.2 and 0.8 were it not turned), the left wrist 0.2 m above its top
    corner, the right one beyond the clip."""
    half = torch.tensor([0.1, 0.2, 0.3])
    corners = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                            for sz in (-1, 1)], dtype=torch.float32) * half
    joints = torch.zeros(1, PAST, 22, 3)
    joints[:, :, JOINT["l_wrist"]] = torch.tensor([1.1, 0.3, 0.9])
    joints[:, :, JOINT["r_wrist"]] = torch.tensor([5.0, 0.0, 0.0])
    about_x = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # object y -> world z
    past = Motion(joints, about_x.expand(1, PAST, 3, 3).clone(),
                  torch.tensor([1.0, 0.0, 0.5]).expand(1, PAST, 3).clone())
    shape = object_inputs(past, corners[None], 1)
    torch.testing.assert_close(shape, torch.tensor([[0.2, 0.4, 0.6, 0.3, 0.7]]),
                               atol=1e-6, rtol=0)
    both = object_inputs(past, corners[None], 2)
    assert both.shape == (1, object_input_dims(2))
    torch.testing.assert_close(both[:, :5], shape)
    # The turned box's corner nearest the left wrist: (1.1, 0.3, 0.7), 0.2 m below it.
    wrists = both[:, 5:].view(1, PAST, 2)
    torch.testing.assert_close(wrists[..., 0], torch.full((1, PAST), 0.2), atol=1e-6, rtol=0)
    torch.testing.assert_close(wrists[..., 1], torch.full((1, PAST), 1.0), atol=0, rtol=0)


def test_a_forecaster_that_reads_the_object_needs_its_points():
    past = _motion(b=2)
    net = HorizonRegressor(HorizonConfig(frames=25, object_inputs=2)).eval()
    with pytest.raises(AssertionError, match="pass its points"):
        net.forecast(past)
    pts = torch.randn(2, 64, 3) * 0.2
    f = net.forecast(past, points=pts)  # untrained: zero velocity whatever the object
    last = past.frame_slice(PAST - 1)
    torch.testing.assert_close(f.joints, last.joints.expand_as(f.joints), atol=1e-5, rtol=0)


def test_a_forecast_turns_with_its_past():
    """Canonical in, canonical out: a past turned about z gives the same forecast turned."""
    net = HorizonRegressor(HorizonConfig(frames=25))
    torch.nn.init.normal_(net.out[1].weight, std=0.05)  # not zero velocity any more
    net.eval()
    past = _motion(b=2)
    angle = torch.tensor([0.7, -2.1])
    turned = net.forecast(rotate_z(past, angle))
    expected = rotate_z(net.forecast(past), angle)
    torch.testing.assert_close(turned.joints, expected.joints, atol=1e-4, rtol=0)
    torch.testing.assert_close(turned.object_translation, expected.object_translation,
                               atol=1e-4, rtol=0)


def test_horizon_loss_is_the_mean_joint_distance_on_a_known_offset():
    future = torch.zeros(2, 4, 75)
    pred = future.clone()
    pred[..., 0:66:3] += 0.03  # every joint 3 cm off along x
    assert math.isclose(float(horizon_loss(pred, future, 0.1)), 0.03, rel_tol=1e-5)
    pred[..., 72] += 0.04  # the object 4 cm off
    assert math.isclose(float(horizon_loss(pred, future, 0.1)), 0.07, rel_tol=1e-5)
    # Weighted by frame: only the last of 4 frames off by 3 cm, weights 0.4 / 0.8 / 1.2 / 1.6
    # (t / 4, mean 1): 1.6 x 0.03 over the 4 frames; equal weights give the plain loss.
    pred = future.clone()
    pred[:, 3, 0:66:3] += 0.03
    ramp = torch.tensor([0.4, 0.8, 1.2, 1.6])
    assert math.isclose(float(horizon_loss(pred, future, 0.1, ramp)), 1.6 * 0.03 / 4,
                        rel_tol=1e-5)
    assert math.isclose(float(horizon_loss(pred, future, 0.1, torch.ones(4))),
                        float(horizon_loss(pred, future, 0.1)), rel_tol=1e-6)


def test_the_ramp_blend_hands_over_from_the_rollout_to_the_direct_forecast():
    rollout, direct = _motion(b=2, t=4, seed=1), _motion(b=2, t=4, seed=2)
    m = ramp_blend(rollout, direct)
    for t, w in enumerate((0.25, 0.5, 0.75, 1.0)):  # the direct forecast's weight t / T
        torch.testing.assert_close(m.joints[:, t], (1 - w) * rollout.joints[:, t]
                                   + w * direct.joints[:, t])
        torch.testing.assert_close(m.object_translation[:, t],
                                   (1 - w) * rollout.object_translation[:, t]
                                   + w * direct.object_translation[:, t])
    torch.testing.assert_close(m.object_rotation[:, -1], direct.object_rotation[:, -1],
                               atol=1e-5, rtol=0)
    r = m.object_rotation
    torch.testing.assert_close(r @ r.transpose(-1, -2), torch.eye(3).expand_as(r), atol=1e-5,
                               rtol=0)


def test_training_lowers_the_error_on_the_train_sequences(data_root):
    from model.data import omomo
    from model.data.windows import make_windows

    names = sorted(p.stem for p in (data_root / "omomo" / "sequences").glob("*.pt"))[:2]
    seqs = [s for s in omomo.load_all(data_root / "omomo") if s.name in names]
    w = make_windows(seqs, stride=25, length=PAST + 25).motion
    past, fut = w.frame_slice(0, PAST), w.frame_slice(PAST)
    untrained = HorizonRegressor(HorizonConfig(frames=25)).eval()
    net = train_horizon(data_root, {"train": names}, HorizonConfig(frames=25, width=64),
                        HorizonTrainConfig(steps=150, batch=32, warmup=20, ema_decay=0.9))

    def error(n):
        return float((n.forecast(past).joints - fut.joints).norm(dim=-1).mean())
    assert error(net) < 0.8 * error(untrained)


def _blending_predictor(frames=50):
    from model.nets.denoiser import CONFIGS, InteractionDenoiser
    from model.predictor import Normalizer, Predictor

    torch.manual_seed(0)
    net = InteractionDenoiser(CONFIGS["tiny"])
    d = net.config.features
    direct = HorizonRegressor(HorizonConfig(frames=frames))
    torch.nn.init.normal_(direct.out[1].weight, std=0.05)  # a forecast that moves
    return Predictor(net, Normalizer(torch.zeros(d), torch.ones(d)), direct=direct)


def test_a_blended_rollout_is_the_ramp_blend_of_the_rollout_and_the_direct_forecast():
    """Over the direct forecaster's N frames a blended rollout is the plain one blended frame
    by frame (t / N), each window sampled from the rollout's own past; the window that ends
    the blend hands its blended frames on as the next past (frame N is the direct forecast's)."""
    from tests.spies import record_window_pasts

    pred = _blending_predictor(frames=50)
    past, pts = _motion(b=2, seed=3), torch.randn(2, 64, 3)
    kw = dict(samples=1, steps=2, ddim=True, temperature=0.0)
    plain = Motion.concat([w.future for w in pred.rollout(past, pts, 75, **kw)], 1)
    pasts = record_window_pasts(pred)
    windows = list(pred.rollout(past, pts, 75, blend=True, **kw))
    blended = Motion.concat([w.future for w in windows], 1)
    expected = ramp_blend(plain.frame_slice(0, 50), pred.direct.forecast(past, 50))
    torch.testing.assert_close(blended.frame_slice(0, 50).joints, expected.joints)
    torch.testing.assert_close(blended.frame_slice(0, 50).object_translation,
                               expected.object_translation)
    torch.testing.assert_close(blended.joints[:, 49], pred.direct.forecast(past, 50).joints[:, -1])
    # Window 1 read the rollout's own frames; window 2 (after the blend) the blended ones.
    torch.testing.assert_close(pasts[1].joints, plain.joints[:, 15:25])
    torch.testing.assert_close(pasts[2].joints, blended.joints[:, 40:50])
    assert not torch.allclose(blended.joints[:, 50:], plain.joints[:, 50:])


def test_a_blended_rollout_keeps_an_untouched_object_still_under_the_hold():
    """The hold applies to the direct forecast too: an object five metres from every hand
    stays at its last pose through the blend and after it, which the direct forecast alone
    (and so the blend without the hold) moves."""
    pred = _blending_predictor(frames=50)
    past, pts = _motion(b=2, seed=4), torch.randn(2, 64, 3) * 0.1
    past = Motion(past.joints, past.object_rotation,
                  past.object_translation + torch.tensor([5.0, 0, 0]))
    kw = dict(samples=2, steps=2, ddim=True, temperature=0.0, blend=True)
    last = past.frame_slice(PAST - 1)

    def objects(hold):
        ws = Motion.concat([w.future for w in pred.rollout(past, pts, 75, hold=hold, **kw)], 1)
        return ws.object_translation, ws.object_rotation
    t, r = objects(0.5)
    torch.testing.assert_close(t, last.object_translation.repeat_interleave(2, 0).expand_as(t),
                               atol=1e-5, rtol=0)
    torch.testing.assert_close(r, last.object_rotation.repeat_interleave(2, 0).expand_as(r),
                               atol=1e-5, rtol=0)
    moved, _ = objects(0.0)
    assert (moved - last.object_translation.repeat_interleave(2, 0)).abs().max() > 1e-3


def test_a_blend_needs_the_direct_forecaster_of_whole_windows():
    import pytest

    pred = _blending_predictor()
    pred.direct = None
    with pytest.raises(ValueError, match="direct forecaster"):
        next(pred.rollout(_motion(b=1), torch.randn(1, 64, 3), 25, blend=True))
    with pytest.raises(ValueError, match="a multiple of the window"):
        type(pred)(pred.network, pred.normalizer, direct=HorizonRegressor(HorizonConfig(
            frames=60)))


def test_a_saved_forecaster_loads_with_the_same_forecast_and_its_record(tmp_path):
    net = HorizonRegressor(HorizonConfig(frames=25, width=32, blocks=1))
    torch.nn.init.normal_(net.out[1].weight, std=0.05)
    net.eval()
    net.save(tmp_path / "h.pt", seed=7, split={"train": ["a"]})
    back = HorizonRegressor.load(tmp_path / "h.pt")
    assert back.config == net.config and back.meta == {"seed": 7, "split": {"train": ["a"]}}
    past = _motion(b=2)
    torch.testing.assert_close(back.forecast(past).joints, net.forecast(past).joints)
