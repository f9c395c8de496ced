import math

import pytest
import torch

from model.data import procedural
from model.diffusion import sampling
from model.diffusion.schedule import cosine, respace
from model.hoi import FEATURE_DIMS, FUTURE, PAST, Motion
from model.nets.denoiser import CONFIGS, Condition, InteractionDenoiser
from model.predictor import Normalizer, Predictor, paced, seamed
from model.training.diffusion import TrainConfig, canonical_features, diffusion_loss
from tests.spies import record_window_pasts

STEP_COUNTS = [1000, 250, 100, 50, 20, 7, 1]


@pytest.mark.parametrize("steps", STEP_COUNTS)
def test_schedule_invariants(steps):
    full = cosine(1000)
    s = respace(full, steps)
    assert len(s) == steps
    assert (s.alpha_bar[1:] < s.alpha_bar[:-1]).all()
    assert 0 < float(s.alpha_bar[-1]) and float(s.alpha_bar[0]) <= 1
    assert int(s.timesteps[-1]) == 999
    torch.testing.assert_close(s.alpha_bar, full.alpha_bar[s.timesteps])
    assert ((s.betas > 0) & (s.betas < 1)).all()
    # The respaced chain's products of (1 - beta) reproduce alpha_bar at the kept steps.
    torch.testing.assert_close(torch.cumprod(1 - s.betas, 0), s.alpha_bar)


def test_cosine_matches_its_formula():
    s = cosine(1000)
    f = lambda t: math.cos((t / 1000 + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    for t in (0, 10, 500, 900):
        assert math.isclose(float(s.alpha_bar[t]), f(t + 1) / f(0), rel_tol=1e-6)
    assert respace(s, 50) is respace(s, 50)  # immutable and cached; the base is untouched
    assert len(s) == 1000


def test_respace_rejects_bad_counts():
    with pytest.raises(ValueError):
        respace(cosine(), 0)
    with pytest.raises(ValueError):
        respace(cosine(), 1001)


def _tiny():
    torch.manual_seed(0)
    return InteractionDenoiser(CONFIGS["tiny"]).eval()


def _cond(b=2):
    g = torch.Generator().manual_seed(1)
    return Condition(torch.randn(b, PAST, FEATURE_DIMS, generator=g),
                     torch.randn(b, 64, 3, generator=g))


@pytest.mark.parametrize("ddim", [False, True])
@pytest.mark.parametrize("steps", [1000, 50, 20, 1])
def test_sampler_contract(steps, ddim):
    net, cond = _tiny(), _cond()
    shape = (2, PAST + FUTURE, FEATURE_DIMS)
    calls = []

    def hook(x0, info):
        calls.append(info.t)
        return sampling.Hooked(x0 + 0.0, True)

    with torch.no_grad():
        a = sampling.sample(net, respace(cosine(), steps), cond, shape,
                            torch.Generator().manual_seed(7), ddim=ddim, x0_hook=hook)
        b = sampling.sample(net, respace(cosine(), steps), cond, shape,
                            torch.Generator().manual_seed(7), ddim=ddim)
        c = sampling.sample(net, respace(cosine(), steps), cond, shape,
                            torch.Generator().manual_seed(8), ddim=ddim)
    assert a.x0.shape == shape and torch.isfinite(a.x0).all()
    torch.testing.assert_close(a.x0, b.x0)  # deterministic under a seed
    assert not torch.allclose(a.x0, c.x0)
    assert calls == respace(cosine(), steps).timesteps.flip(0).tolist()
    assert a.hook_steps == calls


def test_hook_at_selected_steps_only():
    net, cond = _tiny(), _cond()
    sched = respace(cosine(), 50)

    def hook(x0, info):
        return sampling.Hooked(x0 * 1.0, info.t < 500)

    with torch.no_grad():
        out = sampling.sample(net, sched, cond, (2, PAST + FUTURE, FEATURE_DIMS),
                              torch.Generator().manual_seed(0), x0_hook=hook)
    assert out.hook_steps and all(t < 500 for t in out.hook_steps)
    assert len(out.hook_steps) == int((sched.timesteps < 500).sum())


def test_encoder_computed_once_per_window():
    net, cond = _tiny(), _cond()
    count = {"encode": 0}
    original = net.encode

    def counting(c):
        count["encode"] += 1
        return original(c)

    net.encode = counting
    with torch.no_grad():
        sampling.sample(net, respace(cosine(), 20), cond, (2, PAST + FUTURE, FEATURE_DIMS))
    assert count["encode"] == 1


def _procedural_windows(n=4):
    seqs = [procedural.carry(frames=PAST + FUTURE, heading=0.3 * k, start=(k, -k))
            for k in range(n)]
    return Motion.from_sequences(seqs)


def test_tiny_model_overfits_a_handful_of_windows():
    torch.manual_seed(0)
    m = _procedural_windows()
    feats = canonical_features(m)
    norm = Normalizer.fit(feats)
    x0 = norm.normalize(feats)
    pts = torch.randn(1, 64, 3).expand(x0.shape[0], -1, -1)
    net = InteractionDenoiser(CONFIGS["tiny"])
    sched = cosine()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    cfg = TrainConfig()
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(300):
        i = torch.randint(0, 1000, (x0.shape[0],), generator=g)
        x_t = sched.q_sample(x0, i, torch.randn(x0.shape, generator=g)).float()
        loss = diffusion_loss(net(x_t, i, Condition(x0[:, :PAST], pts)), x0, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.25 * first and last < 0.5, (first, last)


def _predictor():
    torch.manual_seed(0)
    feats = canonical_features(_procedural_windows())
    return Predictor(InteractionDenoiser(CONFIGS["tiny"]), Normalizer.fit(feats))


def test_rollout_horizon_and_joins():
    pred = _predictor()
    m = _procedural_windows(2)
    pts = torch.randn(2, 64, 3)
    pasts = record_window_pasts(pred)
    windows = list(pred.rollout(m.frame_slice(0, PAST), pts, 60, samples=3, steps=5))
    assert [w.future.frames for w in windows] == [25, 25, 10]
    assert [w.first_frame for w in windows] == [0, 25, 50]
    assert all(w.future.joints.shape[0] == 6 for w in windows)  # B * S, element-major
    # Each window's past is the last 10 frames generated before it: the joins are seamless.
    torch.testing.assert_close(pasts[0].joints, m.frame_slice(0, PAST).joints)
    torch.testing.assert_close(pasts[1].joints, windows[0].future.joints[:, -PAST:])
    torch.testing.assert_close(pasts[2].joints, windows[1].future.joints[:, -PAST:])


def test_a_seamed_window_starts_where_its_past_was_going_and_ends_as_forecast():
    """A past moving 1 cm a frame along x and a window that starts 10 cm off (then moves 2 cm
    a frame): seamed, its first frame is the past's next constant-velocity step, the offset
    fades linearly to a tenth of it at the last of 10 frames, and the rotation is untouched."""
    b, f = 2, 10
    k = torch.arange(PAST, dtype=torch.float32)[None, :, None]
    step = torch.tensor([0.01, 0.0, 0.0])
    past = Motion(torch.zeros(b, PAST, 22, 3) + (k * step)[:, :, None],
                  torch.eye(3).expand(b, PAST, 3, 3), (k * step + 1.0).expand(b, -1, -1))
    last = (PAST - 1) * 0.01
    kf = torch.arange(f, dtype=torch.float32)[None, :, None]
    jump = torch.tensor([last + 0.10, 0.0, 0.0]) + kf * torch.tensor([0.02, 0.0, 0.0])
    rot = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.3, 0], [0.3, 0, 0], [0, 0, 0]]))
    future = Motion(torch.zeros(b, f, 22, 3) + jump[:, :, None], rot.expand(b, f, 3, 3),
                    (jump + 1.0).expand(b, -1, -1))
    out = seamed(past, future)
    expected_first = last + 0.01  # the past's next step
    torch.testing.assert_close(out.joints[:, 0, :, 0], torch.full((b, 22), expected_first))
    torch.testing.assert_close(out.object_translation[:, 0, 0],
                               torch.full((b,), 1.0 + expected_first))
    offset = expected_first - (last + 0.10)  # -9 cm
    for t in range(f):
        torch.testing.assert_close(out.joints[:, t, :, 0],
                                   future.joints[:, t, :, 0] + (1 - t / f) * offset)
    torch.testing.assert_close(out.joints[..., 1:], future.joints[..., 1:])
    assert out.object_rotation is future.object_rotation


def test_rollout_seams_only_the_windows_from_their_frame_on():
    pred = _predictor()
    m = _procedural_windows(1)
    pts = torch.randn(1, 64, 3)
    kw = dict(samples=1, steps=2, ddim=True, temperature=0.0)
    plain = [w.future for w in pred.rollout(m.frame_slice(0, PAST), pts, 75, **kw)]
    seamed_ = [w.future for w in pred.rollout(m.frame_slice(0, PAST), pts, 75, seam_from=50,
                                              **kw)]
    for a, b in zip(plain[:2], seamed_[:2], strict=True):
        torch.testing.assert_close(a.joints, b.joints)  # before frame 50: as forecast
    j = seamed_[1].joints
    torch.testing.assert_close(seamed_[2].joints[:, 0], 2 * j[:, -1] - j[:, -2])


def test_paced_future_on_a_known_motion():
    # Joints and object moving at a constant 3 cm a frame after a still past: at pace 0.5,
    # frame k of the future lies where the forecast was at time k / 2 (1.5 cm a frame), and
    # at pace 1 it is the future itself.
    b, f = 2, FUTURE
    step = torch.tensor([0.03, 0.0, 0.0])
    k = torch.arange(1, f + 1, dtype=torch.float32)[None, :, None]
    future = Motion(torch.zeros(b, f, 22, 3) + (k * step)[:, :, None],
                    torch.eye(3).expand(b, f, 3, 3), torch.ones(b, f, 3) + k * step)
    past = Motion(torch.zeros(b, PAST, 22, 3), torch.eye(3).expand(b, PAST, 3, 3),
                  torch.ones(b, PAST, 3))
    same = paced(past, future, 1.0)
    torch.testing.assert_close(same.joints, future.joints)
    torch.testing.assert_close(same.object_translation, future.object_translation)
    slow = paced(past, future, 0.5)
    torch.testing.assert_close(slow.joints, torch.zeros(b, f, 22, 3) + (k * step / 2)[:, :, None])
    torch.testing.assert_close(slow.object_translation, torch.ones(b, f, 3) + k * step / 2)
    torch.testing.assert_close(slow.object_rotation, future.object_rotation)


def test_a_paced_rollout_slows_the_later_windows_only():
    pred = _predictor()
    m = _procedural_windows(2)
    past, pts = m.frame_slice(0, PAST), torch.randn(2, 64, 3)
    kw = {"steps": 1, "ddim": True, "temperature": 0.0}
    plain = list(pred.rollout(past, pts, 75, **kw))
    slow = list(pred.rollout(past, pts, 75, pace=0.5, **kw))
    torch.testing.assert_close(slow[0].future.joints, plain[0].future.joints)  # as forecast
    # Each later window is the forecast from the (slowed) frames before it, played at half
    # speed: its motion from the last frame before it is the first half of the plain one's.
    for k in (1, 2):
        before = Motion.concat([past] + [w.future for w in slow[:k]], 1)
        fresh = pred.predict_window(before, pts, **kw).future
        torch.testing.assert_close(slow[k].future.joints,
                                   paced(before, fresh, 0.5).joints)
    # The second window follows the same (unpaced) first one in both: it is the plain
    # forecast's second window at half speed, and it differs from it.
    torch.testing.assert_close(slow[1].future.joints,
                               paced(plain[0].future, plain[1].future, 0.5).joints)
    assert (slow[1].future.joints - plain[1].future.joints).abs().max() > 1e-3
    with pytest.raises(ValueError):
        next(pred.rollout(past, pts, 75, pace=0.0, **kw))


def test_canonical_frame_invisible_to_callers():
    pred = _predictor()
    m = _procedural_windows(1)
    pts = torch.randn(1, 64, 3)
    past = m.frame_slice(0, PAST)
    angle = torch.tensor(1.3)
    r = torch.tensor([[angle.cos(), -angle.sin(), 0.0], [angle.sin(), angle.cos(), 0.0],
                      [0.0, 0.0, 1.0]])
    shift = torch.tensor([4.0, -2.0, 0.0])
    moved = Motion(past.joints @ r.T + shift, r @ past.object_rotation,
                   past.object_translation @ r.T + shift)
    a = pred.predict_window(past, pts, steps=5, generator=torch.Generator().manual_seed(3))
    b = pred.predict_window(moved, pts, steps=5, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(b.future.joints, a.future.joints @ r.T + shift, atol=1e-4,
                               rtol=0)
    torch.testing.assert_close(b.future.object_rotation, r @ a.future.object_rotation,
                               atol=1e-4, rtol=0)
    torch.testing.assert_close(b.future.object_translation,
                               a.future.object_translation @ r.T + shift, atol=1e-4, rtol=0)


def test_qna_option_is_local_and_trains():
    import dataclasses

    from model.nets.denoiser import QnABlock

    blk = QnABlock(width=16, heads=2, window=5, feedforward=32, dropout=0.0).eval()
    x = torch.randn(1, 35, 16)
    y = blk(x)
    x2 = x.clone()
    x2[0, 30] += 10.0  # a change far from frame 5 ...
    torch.testing.assert_close(blk(x2)[0, :25], y[0, :25])  # ... leaves frames 0-24 alone
    assert not torch.allclose(blk(x2)[0, 28:33], y[0, 28:33])
    cfg = dataclasses.replace(CONFIGS["tiny"], decoder_layers=2, qna_layers=1)
    net = InteractionDenoiser(cfg)
    cond = _cond()
    out = net(torch.randn(2, PAST + FUTURE, FEATURE_DIMS), torch.tensor([5, 500]), cond)
    out.square().mean().backward()
    assert out.shape == (2, PAST + FUTURE, FEATURE_DIMS)
    assert net.qna[0].query.grad is not None


@pytest.mark.parametrize("shipped", [False, True])
def test_traced_decoder_gives_the_same_forecast(shipped):
    """The service runs the decoder as a frozen TorchScript graph; the forecast is the eager
    one to rounding, for batch sizes other than the one it was traced at."""
    from pathlib import Path

    if shipped:
        path = Path(__file__).resolve().parents[1] / "checkpoints" / "diffusion.pt"
        eager, traced = Predictor.load(path), Predictor.load(path, traced=True)
    else:
        pred = _predictor()
        eager = pred
        traced = Predictor(pred.network, pred.normalizer, traced=True)
    m = _procedural_windows(2)
    pts = torch.randn(2, 64, 3) * 0.2
    kw = {"samples": 3, "steps": 8, "seed": 5}
    a = Motion.concat([w.future for w in eager.rollout(m.frame_slice(0, PAST), pts, 40, **kw)], 1)
    b = Motion.concat([w.future for w in traced.rollout(m.frame_slice(0, PAST), pts, 40, **kw)],
                      1)
    assert a.joints.shape == (6, 40, 22, 3)
    torch.testing.assert_close(b.joints, a.joints, atol=1e-4, rtol=0)
    torch.testing.assert_close(b.object_translation, a.object_translation, atol=1e-4, rtol=0)


@pytest.mark.parametrize("traced", [False, True])
def test_conditions_encoded_together_are_each_encoded_alone(traced):
    """``encode_many`` (the windows of concurrent requests, ``sampling.memories``) gives each
    condition its own ``encode``, to rounding: windows of 1, 5 and 3 rows, of objects with
    different point counts, eager and traced as served."""
    pred = _predictor()
    net = Predictor(pred.network, pred.normalizer, traced=traced).net
    g = torch.Generator().manual_seed(3)
    conds = [Condition(torch.randn(b, PAST, FEATURE_DIMS, generator=g),
                       torch.randn(b, p, 3, generator=g))
             for b, p in ((1, 64), (5, 48), (3, 64))]
    with torch.no_grad():
        together = net.encode_many(conds)
        for c, m in zip(conds, together, strict=True):
            torch.testing.assert_close(m, net.encode(c), atol=1e-5, rtol=1e-5)
        assert not torch.equal(together[0][0], together[2][0])  # each row its own


def test_an_objects_shape_embedding_is_computed_once_and_is_each_rows_own(monkeypatch):
    """The predictor keeps each object's shape embedding: every row's is the one the
    PointNet gives that row alone, the memory the encoder makes from it is the one it makes
    from the points (bit for bit), a second window of the same object does not run the
    PointNet again, and no more than SHAPE_CACHE objects are kept."""
    import model.predictor as predictor_module

    pred = _predictor()
    net = pred.network
    g = torch.Generator().manual_seed(3)
    objects = torch.randn(3, 64, 3, generator=g) * 0.2
    rows = objects[[0, 1, 1, 2, 0]]
    with torch.no_grad():
        got = pred.shape_embedding(rows)
        for k in range(len(rows)):
            assert torch.equal(got[k], net.shape(rows[k:k + 1])[0])
        past = torch.randn(1, PAST, FEATURE_DIMS, generator=g)
        assert torch.equal(net.encode(Condition(past, rows[:1], shape=got[:1])),
                           net.encode(Condition(past, rows[:1])))
        calls = []
        monkeypatch.setattr(net.shape, "forward", lambda p: calls.append(p) or torch.zeros(1))
        pred.shape_embedding(objects)  # all three already known
        assert calls == []
        monkeypatch.setattr(predictor_module, "SHAPE_CACHE", 2)
        pred.shape_embedding(torch.randn(1, 64, 3, generator=g))  # a fourth: one is dropped
        assert len(calls) == 1 and len(pred._shapes) == 2
