"""A plan (``DenoiserConfig.plan``): the direct forecaster's forecast of the request's past as
extra encoder tokens of every window, where it comes from in training (forecasters that have
not seen the sequence) and in a rollout (made once, none past its end)."""

import dataclasses
import math
from pathlib import Path

import pytest
import torch

import model.predictor as predictor_module
from model.data import procedural
from model.hoi import FEATURE_DIMS, PAST, Motion, canonical_frame, to_canonical
from model.nets.denoiser import CONFIGS, InteractionDenoiser
from model.nets.horizon import HorizonConfig, HorizonRegressor
from model.predictor import Normalizer, Predictor, plan_condition
from model.tasks.train import data_split
from model.training.diffusion import DiffusionTrainer
from model.training.horizon import cross_fitted

TOKENS, STRIDE = 5, 5
CONFIG = dataclasses.replace(CONFIGS["tiny"], plan=TOKENS, plan_stride=STRIDE)


def _motion(frames=PAST + 100, rows=2):
    seqs = [procedural.carry(frames=frames, heading=0.4 * k, start=(k, -k)) for k in range(rows)]
    return Motion.from_sequences(seqs)


def _normalizer():
    return Normalizer(torch.zeros(FEATURE_DIMS), torch.full((FEATURE_DIMS,), 2.0))


def test_plan_tokens_are_the_direct_forecast_over_the_window_and_flag_its_end():
    m = _motion()
    direct = m.frame_slice(PAST)  # 100 frames: a forecast that is the recording itself
    # The third window (forecast frames 51-75), framed by its own past (frames 41-50).
    window_past = m.frame_slice(50, 50 + PAST)
    frame = canonical_frame(window_past)
    p = plan_condition(direct, 50, frame, _normalizer(), TOKENS, STRIDE)
    assert p.shape == (2, TOKENS, FEATURE_DIMS + 1)
    assert torch.equal(p[..., -1], torch.ones(2, TOKENS))
    # Token j is the window's frame 5 j: forecast frame 50 + 5 j, the recording's 59 + 5 j
    # (0-based), in the window's frame, over the normaliser's std of 2.
    want = to_canonical(m.frame_slice(PAST + 50, PAST + 75), frame).to_features()[:, 4::5] / 2
    torch.testing.assert_close(p[..., :-1], want)
    # Frames 91-115: only tokens at 95 and 100 are in the forecast; the rest are zero.
    late = plan_condition(direct, 90, frame, _normalizer(), TOKENS, STRIDE)
    assert late[..., -1].tolist() == [[1, 1, 0, 0, 0]] * 2
    assert torch.equal(late[:, 2:], torch.zeros(2, 3, FEATURE_DIMS + 1))
    torch.testing.assert_close(late[:, :2, :-1], to_canonical(
        m.frame_slice(PAST + 94, PAST + 100, ), frame).to_features()[:, ::5] / 2)
    # One first frame per row: row 0 the first window, row 1 the third.
    rows = plan_condition(direct, torch.tensor([0, 50]), frame, _normalizer(), TOKENS, STRIDE)
    torch.testing.assert_close(rows[1], p[1])
    first = to_canonical(m.frame_slice(PAST, PAST + 25), frame).to_features()[:, 4::5] / 2
    torch.testing.assert_close(rows[0, :, :-1], first[0])


def _direct(offset: float) -> HorizonRegressor:
    """An untrained forecaster (zero velocity) whose forecast is moved ``offset`` m in z, so
    that two of them can be told apart."""
    net = HorizonRegressor(HorizonConfig(frames=100, width=16, blocks=1)).eval()
    with torch.no_grad():  # the first DCT coefficient's basis is 1 / sqrt(100) every frame
        net.out[1].bias.view(-1, FEATURE_DIMS)[0, 2:66:3].fill_(offset * 10)
    return net


def test_a_plan_model_reads_one_direct_forecast_of_the_request_in_every_window(monkeypatch):
    torch.manual_seed(0)
    pred = Predictor(InteractionDenoiser(CONFIG), _normalizer(), direct=_direct(0.3))
    m = _motion()
    past, pts = m.frame_slice(0, PAST), torch.randn(2, 64, 3) * 0.2
    seen = []

    def spy(direct, first_frame, *args):
        tokens = plan_condition(direct, first_frame, *args)
        seen.append((direct, first_frame, tokens))
        return tokens

    monkeypatch.setattr(predictor_module, "plan_condition", spy)
    futures = [w.future for w in pred.rollout(past, pts, 125, samples=2, steps=2, ddim=True,
                                              temperature=0)]
    assert len(futures) == 5
    # Every window's tokens read the same forecast: the direct forecaster's of the request's
    # past (not held), one per sample, from the window's first frame; none after frame 100.
    assert [f for _, f, _ in seen] == [0, 25, 50, 75, 100]
    made = pred.direct.forecast(past).repeat(2)
    for direct, _, _ in seen:
        torch.testing.assert_close(direct.joints, made.joints)
    assert torch.equal(seen[-1][2], torch.zeros(4, TOKENS, FEATURE_DIMS + 1))
    assert all(bool(t[..., -1].all()) for _, _, t in seen[:4])
    # The plan changes the forecast: another direct forecast, another first window.
    other = Predictor(pred.network, _normalizer(), direct=_direct(-0.3))
    again = next(other.rollout(past, pts, 25, samples=2, steps=2, ddim=True, temperature=0))
    assert (again.future.joints - futures[0].joints).abs().max() > 1e-4


def test_a_plan_model_needs_the_direct_forecaster():
    pred = Predictor(InteractionDenoiser(CONFIG), _normalizer())
    with pytest.raises(ValueError, match="plan needs the direct forecaster"):
        next(pred.rollout(_motion().frame_slice(0, PAST), torch.randn(2, 64, 3), 25))


def test_a_traced_plan_model_forecasts_as_the_eager_one():
    torch.manual_seed(0)
    net = InteractionDenoiser(CONFIG)
    eager = Predictor(net, _normalizer(), direct=_direct(0.2))
    traced = Predictor(net, _normalizer(), traced=True, direct=_direct(0.2))
    m = _motion().frame_slice(0, PAST)
    pts = torch.randn(2, 64, 3) * 0.2
    kw = {"samples": 2, "steps": 4, "seed": 3}
    a = Motion.concat([w.future for w in eager.rollout(m, pts, 60, **kw)], 1)
    b = Motion.concat([w.future for w in traced.rollout(m, pts, 60, **kw)], 1)
    torch.testing.assert_close(b.joints, a.joints, atol=1e-4, rtol=0)


def test_cross_fitted_forecasters_never_forecast_a_sequence_they_trained_on(data_root,
                                                                            tmp_path):
    names = data_split(data_root, None, None)["train"]
    nets = cross_fitted(data_root, names, 3, seed=0, steps=2, cache=tmp_path)
    assert set(nets) == set(names) and len({id(n) for n in nets.values()}) == 3
    for name, net in nets.items():
        assert name in net.meta["held_out"] and name not in net.meta["train"]
        assert sorted(net.meta["held_out"] + net.meta["train"]) == sorted(names)
    # A resumed run reads them back; a cache made for other sequences is refused.
    again = cross_fitted(data_root, names, 3, seed=0, steps=2, cache=tmp_path)
    for name in names:
        for k, v in nets[name].state_dict().items():
            assert torch.equal(again[name].state_dict()[k], v)
    with pytest.raises(AssertionError, match="other sequences"):
        cross_fitted(data_root, names[1:], 3, seed=0, steps=2, cache=tmp_path)


def test_training_rows_are_forecast_by_the_forecaster_of_their_sequence():
    a, b = _direct(0.5), _direct(-0.5)
    trainer = DiffusionTrainer.__new__(DiffusionTrainer)
    trainer.plans = {"x": a, "y": b}
    past = _motion(rows=3).frame_slice(0, PAST)
    out = trainer.direct_forecasts(past, ["y", "x", "y"])
    for row, net in ((0, b), (1, a), (2, b)):
        one = Motion(past.joints[row:row + 1], past.object_rotation[row:row + 1],
                     past.object_translation[row:row + 1])
        torch.testing.assert_close(out.joints[row:row + 1], net.forecast(one).joints)
    # The two forecasters are told apart: 1 m apart in z, every joint and frame.
    one = past.frame_slice(0, PAST)
    dz = a.forecast(one).joints[..., 2] - b.forecast(one).joints[..., 2]
    torch.testing.assert_close(dz, torch.ones_like(dz), atol=1e-5, rtol=0)


def test_the_in_training_val_of_a_plan_model_reads_a_plan(data_root, tmp_path):
    """The learning curve of a plan model is its figure with the plan (made by one of its
    cross-fitted forecasters from each val window's past), not with every token hidden: a
    forecaster 1 m off moves it, and no forecaster that trained on a val sequence is used."""
    from model.training.diffusion import TrainConfig

    split = data_split(data_root, 4, 3)
    split = {"train": split["train"][:3], "val": split["val"][:1]}
    cfg = TrainConfig(batch=4, eval_windows=4, eval_steps=2, plan_steps=2)
    torch.manual_seed(0)
    t = DiffusionTrainer(data_root, split, "tiny", {"plan": TOKENS, "plan_stride": STRIDE},
                         cfg, tmp_path / "run", tmp_path / "ship.pt")
    assert not set(split["val"]) & {n for net in t.plans.values() for n in net.meta["train"]}
    assert t.predictor().direct is next(iter(t.plans.values()))
    near = t.evaluate()["mpjpe_h"]
    t.plans = {n: _direct(1.0) for n in t.plans}
    assert abs(t.evaluate()["mpjpe_h"] - near) > 1e-4


def test_a_plan_model_trains_resumes_and_serves(data_root, tmp_path):
    from model.__main__ import main

    args = ["--data", str(data_root), "train", "diffusion", "--config", "tiny", "--run",
            str(tmp_path / "run"), "--ship", str(tmp_path / "ship.pt"), "--folds", "4",
            "--fold", "3", "eval_every=2", "batch=4", "eval_windows=4", "eval_steps=2",
            f"plan={TOKENS}", f"plan_stride={STRIDE}", "plan_steps=2"]
    main([*args, "steps=2"])
    plans = sorted((tmp_path / "run" / "plans").glob("plan_*.pt"))
    assert len(plans) == 3
    made = [p.stat().st_mtime_ns for p in plans]
    main([*args, "steps=4"])  # resumes: the forecasters are read back, not trained again
    assert [p.stat().st_mtime_ns for p in plans] == made
    held = set(data_split(data_root, 4, 3)["val"])
    for p in plans:
        record = HorizonRegressor.load(p).meta
        assert not held & (set(record["train"]) | set(record["held_out"]))
    served = Predictor.load(tmp_path / "ship.pt", direct=plans[0])
    assert served.network.config.plan == TOKENS
    m = _motion().frame_slice(0, PAST)
    f = Motion.concat([w.future for w in served.rollout(m, torch.randn(2, 64, 3) * 0.2, 50,
                                                         steps=2, ddim=True)], 1)
    assert f.frames == 50 and torch.isfinite(f.joints).all()
    # Evaluation reads the direct forecaster a plan needs, and says so when it is missing;
    # crossval trains one for each fold of a plan model as for a blend.
    from model.tasks.crossval import has_plan
    from model.tasks.evaluate import evaluate

    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "diffusion.pt"
    assert has_plan(tmp_path / "ship.pt") and not has_plan(shipped)

    rows = evaluate(data_root, tmp_path / "ship.pt", "fold:3", [25], [1], 2, stride=200,
                    sdf_resolution=0, direct=plans[0])
    assert math.isfinite(rows["diffusion without correction, 25 frames, 1 sample"]["mpjpe_h"])
    with pytest.raises(SystemExit, match="plan needs the direct forecaster"):
        evaluate(data_root, tmp_path / "ship.pt", "fold:3", [25], [1], 2, stride=200,
                 sdf_resolution=0)


def test_the_service_refuses_a_plan_model_without_the_direct_forecaster(tmp_path):
    from service.engine import Engine
    from service.settings import Settings

    ship = tmp_path / "diffusion.pt"
    torch.save({"config": CONFIG.to_dict(), "model": InteractionDenoiser(CONFIG).state_dict(),
                "normalizer": {"mean": torch.zeros(FEATURE_DIMS),
                               "std": torch.ones(FEATURE_DIMS)}}, ship)
    engine = Engine(Settings(diffusion_checkpoint=ship, horizon_checkpoint=tmp_path / "no.pt",
                             redis_url=None, object_dir=tmp_path / "objects",
                             geometry_kernels=False))
    try:
        assert engine.load(batcher_thread=False) is False
        assert "reads a plan" in engine.load_error and "no.pt" in engine.load_error
    finally:
        engine.close()
