"""The evaluation's guidance variants: each object's windows run with that object's SDF grid,
and the rows come back in window order (element-major: window i's samples at i*S ... i*S+S-1)."""

import torch

from model.hoi import Motion
from model.tasks import evaluate


def test_per_object_variant_runs_each_object_with_its_grid_and_keeps_window_order(
        monkeypatch):
    names = ["box", "chair", "box", "lamp", "chair", "box"]
    b, s, h = len(names), 3, 4
    ids = torch.arange(b, dtype=torch.float32)
    past = Motion(ids[:, None, None, None].expand(b, 10, 22, 3).clone(),
                  torch.eye(3).expand(b, 10, 3, 3).clone(), torch.zeros(b, 10, 3))
    grids = {n: f"grid of {n}" for n in set(names)}
    seen = []

    def fake_forecast(pred, sub, pts, horizon, samples, steps, seed, correction=None,
                      sampler=None):
        seen.append((correction, sub.joints[:, 0, 0, 0].tolist()))
        n = sub.joints.shape[0]
        window = sub.joints[:, :1, :1, :1].repeat_interleave(samples, 0)  # element-major
        sample = torch.arange(samples, dtype=torch.float32).repeat(n)[:, None, None, None]
        joints = torch.cat([window, sample, torch.zeros_like(window)], -1)
        joints = joints.expand(n * samples, horizon, 22, 3)
        return Motion(joints, torch.eye(3).expand(n * samples, horizon, 3, 3),
                      torch.zeros(n * samples, horizon, 3))

    monkeypatch.setattr(evaluate, "forecast_diffusion", fake_forecast)
    mode = evaluate.PerObject(lambda grid: ("mode", grid))
    out = evaluate.forecast_variant(None, past, torch.zeros(b, 5, 3), names, h, s, 50, 0,
                                    mode, grids)
    # Each object's windows went together, with that object's grid.
    assert sorted((c[1], w) for c, w in seen) == [
        ("grid of box", [0.0, 2.0, 5.0]), ("grid of chair", [1.0, 4.0]),
        ("grid of lamp", [3.0])]
    # Row i*S + k holds window i's sample k.
    expect_window = torch.arange(b).repeat_interleave(s).float()
    expect_sample = torch.arange(s).repeat(b).float()
    assert torch.equal(out.joints[:, 0, 0, 0], expect_window)
    assert torch.equal(out.joints[:, 0, 0, 1], expect_sample)


def test_deterministic_ddim_rows_are_named_and_all_samples_agree(data_root, tmp_path):
    """DDIM at temperature 0 draws no noise, so every sample of a window is the same
    forecast: best of 2 equals 1 sample; the default DDPM's two samples differ."""
    import pytest

    from model.data import omomo
    from model.predictor import Predictor
    from tests.servers import tiny_checkpoint

    pred = Predictor.load(tiny_checkpoint(tmp_path / "tiny.pt"))
    seqs = [s for s in omomo.load_all(data_root / "omomo")][:1]
    points = omomo.load_all_object_points(data_root / "omomo")

    def table(sampler):
        return evaluate.evaluate_sequences(pred, {"diffusion": None}, seqs, points, [25],
                                           [1, 2], 3, stride=60, sampler=sampler)

    ddim = table(evaluate.Sampler(ddim=True, temperature=0.0))
    name = "diffusion without correction [ddim, temperature 0], 25 frames"
    one, best = ddim[f"{name}, 1 sample"], ddim[f"{name}, 2 samples"]
    assert one["mpjpe_h"] == pytest.approx(best["mpjpe_h"], abs=1e-6)
    # Identical samples: their average is each of them.
    mean = ddim[f"{name}, mean of 2"]
    assert mean["mpjpe_h"] == pytest.approx(one["mpjpe_h"], abs=1e-5)
    assert mean["trans_err"] == pytest.approx(one["trans_err"], abs=1e-5)
    ddpm = table(None)
    plain = "diffusion without correction, 25 frames"
    assert ddpm[f"{plain}, 2 samples"]["mpjpe_h"] < ddpm[f"{plain}, 1 sample"]["mpjpe_h"]
    with pytest.raises(ValueError):
        evaluate.Sampler.parse("euler", 1.0)
