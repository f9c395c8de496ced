"""The pieces of the recipe that generalises: the residual target, the EMA that is shipped,
folds by whole sequence, the speed augmentation, and the consensus sample."""

import math

import pytest
import torch

from model.__main__ import main
from model.consensus import medoid, sample_means
from model.diffusion.target import Target
from model.hoi import FEATURE_DIMS, HUMAN_DIMS, PAST, WINDOW, Motion, resample
from model.predictor import Predictor
from model.training.folds import blocked_folds, fold_split


def _windows(n=6, t=WINDOW, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, t, FEATURE_DIMS, generator=g).cumsum(1) * 0.01


@pytest.mark.parametrize("kind", ["absolute", "residual"])
def test_target_round_trips_exactly(kind):
    x = _windows()
    target = Target.fit(kind, x, PAST, damping=0.9, object_damping=0.97)
    y = target.encode(x, x[:, :PAST])
    torch.testing.assert_close(target.decode(y, x[:, :PAST]), x, rtol=0, atol=1e-6)
    bound = target.bind(x[:, :PAST])
    torch.testing.assert_close(bound.denormalize(bound.normalize(x)), x, rtol=0, atol=1e-6)
    restored = Target.from_dict(target.to_dict())
    assert restored.kind == kind and torch.equal(restored.encode(x, x[:, :PAST]), y)


def test_residual_reference_is_the_damped_velocity():
    x = _windows(2)
    t = Target.fit("residual", x, PAST, damping=0.5, object_damping=1.0)
    ref = t.reference(x[:, :PAST], WINDOW)
    assert torch.equal(ref[:, :PAST], x[:, :PAST])  # the known past is its own reference
    v = x[:, PAST - 1] - x[:, PAST - 2]
    # Human: d + d^2 = 0.75 velocities after two frames; object undamped: 2 velocities.
    torch.testing.assert_close(ref[:, PAST + 1, :HUMAN_DIMS],
                               x[:, PAST - 1, :HUMAN_DIMS] + 0.75 * v[:, :HUMAN_DIMS])
    torch.testing.assert_close(ref[:, PAST + 1, HUMAN_DIMS:],
                               x[:, PAST - 1, HUMAN_DIMS:] + 2 * v[:, HUMAN_DIMS:])
    # A still person is the zero residual.
    still = x[:, PAST - 1:PAST].expand(-1, WINDOW, -1)
    assert t.encode(still, still[:, :PAST]).abs().max() == 0


def test_blocked_folds_hold_whole_sequences_in_recording_order():
    names, objects = [], []
    for obj, n in (("box", 7), ("chair", 4), ("table", 9)):
        for i in range(n):
            names.append(f"sub1_{obj}_{i:03d}")
            objects.append(obj)
    folds = blocked_folds(names, objects, 3)
    assert sorted(sum(folds, [])) == sorted(names)  # every sequence in exactly one fold
    for a in range(3):
        for b in range(a + 1, 3):
            assert not set(folds[a]) & set(folds[b])
    for obj, n in (("box", 7), ("chair", 4), ("table", 9)):
        assert f"sub1_{obj}_{n - 1:03d}" in folds[-1]  # the last take of every object
        idx = [int(x[-3:]) for x in folds[1] if f"_{obj}_" in x]
        assert idx == list(range(min(idx), max(idx) + 1))  # contiguous runs, not interleaved
    for k in range(3):
        split = fold_split(names, objects, 3, k)
        assert not set(split["train"]) & set(split["val"])
        assert set(split["train"]) | set(split["val"]) == set(names)
    with pytest.raises(ValueError):
        blocked_folds(names, objects, 5)  # chair has only 4 takes


def test_resample_speed():
    x = _windows(2, 44)
    m = Motion.from_features(x)
    same = resample(m, torch.ones(2), WINDOW)
    torch.testing.assert_close(same.joints, m.joints[:, :WINDOW])
    fast = resample(m, torch.full((2,), 1.25), WINDOW)  # frame 4 sits at position 5
    torch.testing.assert_close(fast.joints[:, 4], m.joints[:, 5])
    slow = resample(m, torch.full((2,), 0.5), WINDOW)  # halfway between frames 0 and 1
    torch.testing.assert_close(slow.object_translation[:, 1],
                               (m.object_translation[:, 0] + m.object_translation[:, 1]) / 2)
    det = torch.linalg.det(fast.object_rotation)
    torch.testing.assert_close(det, torch.ones_like(det))


def test_medoid_on_a_constructed_example():
    # Five samples offset along x by 3, 0, 10, 2, 1 cm: the middle one (2 cm) is the medoid
    # (summed distances 12 against 13 for 1 cm and 3 cm), and it is not sample 0.
    offsets = torch.tensor([3.0, 0.0, 10.0, 2.0, 1.0]) / 100
    joints = torch.zeros(5, 4, 22, 3)
    joints[..., 0] += offsets[:, None, None]
    trans = torch.zeros(5, 4, 3)
    trans[..., 0] += offsets[:, None]
    rot = torch.eye(3).expand(5, 4, 3, 3)
    assert medoid(Motion(joints, rot, trans)) == 3
    assert medoid(Motion(joints[:1], rot[:1], trans[:1])) == 0


def test_sample_means_average_positions_and_give_the_rotation_between():
    # Two forecasts of two samples each: joints 0 and 4 cm along x average to 2 cm, and
    # object yaws of +0.2 and -0.2 rad to the identity (the rotation nearest their mean).
    joints = torch.zeros(4, 3, 22, 3)
    joints[1, ..., 0] = 0.04
    joints[2:, ..., 2] = 1.0  # the second forecast: both samples at 1 m height
    yaw = torch.tensor([0.2, -0.2, 0.0, 0.0])
    rot = torch.zeros(4, 3, 3, 3)
    rot[:, :, 0, 0], rot[:, :, 0, 1] = yaw.cos()[:, None], -yaw.sin()[:, None]
    rot[:, :, 1, 0], rot[:, :, 1, 1] = yaw.sin()[:, None], yaw.cos()[:, None]
    rot[:, :, 2, 2] = 1.0
    trans = torch.zeros(4, 3, 3)
    trans[0, :, 1] = 0.1
    mean = sample_means(Motion(joints, rot, trans), 2)
    assert mean.joints.shape == (2, 3, 22, 3)
    torch.testing.assert_close(mean.joints[0, ..., 0], torch.full((3, 22), 0.02))
    torch.testing.assert_close(mean.joints[1, ..., 2], torch.ones(3, 22))
    torch.testing.assert_close(mean.object_rotation, torch.eye(3).expand(2, 3, 3, 3))
    torch.testing.assert_close(mean.object_translation[0, :, 1], torch.full((3,), 0.05))


def test_the_ema_weights_are_saved_and_served(data_root, tmp_path):
    main(["--data", str(data_root), "train", "diffusion", "--config", "tiny", "--run",
          str(tmp_path / "run"), "--ship", str(tmp_path / "ship.pt"), "--folds", "4", "--fold",
          "3", "steps=6", "eval_every=3", "batch=4", "eval_windows=4", "eval_steps=2",
          "ema_decay=0.5", "lr=0.01", "warmup=1"])
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    ship = torch.load(tmp_path / "ship.pt", weights_only=False)
    ema = {k[len("module."):]: v for k, v in last["ema"].items() if k.startswith("module.")}
    raw = last["raw_model"]
    assert any(not torch.equal(ema[k], raw[k]) for k in raw)  # the average is not the last
    for k in raw:
        assert torch.equal(ship["model"][k], ema[k])
    served = Predictor.load(tmp_path / "ship.pt")
    for k, v in served.net.state_dict().items():
        assert torch.equal(v, ema[k])
    assert served.target.kind == "residual"
    assert not set(ship["split"]["train"]) & set(ship["split"]["val"])
    assert "mpjpe_h" in ship["val_figures"] and math.isfinite(ship["val_figures"]["mpjpe_h"])


def test_hand_object_distance_on_a_constructed_case():
    from model.geometry import HAND_REACH, hand_object_distance
    from model.hoi import JOINT

    joints = torch.zeros(1, 2, 22, 3)
    joints[0, :, JOINT["l_wrist"]] = torch.tensor([0.3, 0.0, 1.0])  # 10 cm from the point
    joints[0, :, JOINT["r_wrist"]] = torch.tensor([5.0, 0.0, 1.0])  # far: clipped
    points = torch.tensor([[[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]])  # (1, P, 3), object frame
    m = Motion(joints, torch.eye(3).expand(1, 2, 3, 3), torch.tensor([[0.0, 0.0, 1.0]] * 2)[None])
    d = hand_object_distance(m, points)
    torch.testing.assert_close(d[0, :, 0], torch.full((2,), 0.1))
    torch.testing.assert_close(d[0, :, 1], torch.full((2,), HAND_REACH))


def test_a_contact_model_refuses_a_condition_without_contact():
    import dataclasses

    from model.nets.denoiser import CONFIGS, Condition, InteractionDenoiser

    net = InteractionDenoiser(dataclasses.replace(CONFIGS["tiny"], contact_inputs=2))
    past, pts = torch.zeros(1, PAST, FEATURE_DIMS), torch.zeros(1, 16, 3)
    assert net.encode(Condition(past, pts, torch.zeros(1, PAST, 2))).shape == (1, PAST, 32)
    with pytest.raises(AssertionError, match="contact"):
        net.encode(Condition(past, pts))


class _Oracle:
    """A 'network' that outputs a given tensor, to test the output parameterisation."""

    def __init__(self, out):
        self.out, self.config = out, type("C", (), {"output": "v"})()

    def encode(self, condition):
        return None

    def decode(self, x_t, t, memory):
        return self.out


def test_v_output_recovers_x0_from_the_true_v_and_copies_x_t_at_low_noise():
    from model.diffusion.preconditioning import Preconditioned, denoiser
    from model.diffusion.schedule import cosine

    schedule = cosine(1000)
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(3, WINDOW, 5, generator=g), torch.randn(3, WINDOW, 5, generator=g)
    t = torch.tensor([0, 400, 999])
    ab = schedule.alpha_bar[t].float()[:, None, None]
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * noise
    v = ab.sqrt() * noise - (1 - ab).sqrt() * x0
    net = Preconditioned(_Oracle(v), schedule)
    torch.testing.assert_close(net.decode(x_t, t, None), x0, rtol=0, atol=1e-5)
    # Whatever the network says (100 here), at t = 0 the estimate stays near x_t: off by
    # about sqrt(1 - ab_0) * 100 = 0.64, where a direct x0 output would be off by 100.
    wild = Preconditioned(_Oracle(torch.full_like(x0, 100.0)), schedule)
    gap = (wild.decode(x_t, torch.zeros(3, dtype=torch.long), None) - x_t).abs().max()
    assert gap < 0.7
    plain = _Oracle(v)
    plain.config.output = "x0"
    assert denoiser(plain, schedule) is plain


def test_temperature_zero_ddim_is_deterministic_and_temperature_one_is_the_default():
    from model.diffusion import sampling
    from model.diffusion.schedule import cosine, respace
    from model.nets.denoiser import CONFIGS, Condition, InteractionDenoiser

    torch.manual_seed(0)
    net = InteractionDenoiser(CONFIGS["tiny"]).eval()
    schedule = respace(cosine(1000), 8)
    cond = Condition(torch.randn(2, PAST, FEATURE_DIMS), torch.randn(2, 16, 3))
    shape = (2, WINDOW, FEATURE_DIMS)

    def run(seed, **kw):
        with torch.no_grad():
            return sampling.sample(net, schedule, cond, shape,
                                   torch.Generator().manual_seed(seed), **kw).x0

    assert torch.equal(run(1, ddim=True, temperature=0.0), run(2, ddim=True, temperature=0.0))
    assert not torch.equal(run(1), run(2))
    assert torch.equal(run(1), run(1, temperature=1.0))
