"""The training commands: seeded, resumable, and their checkpoints carry what they claim."""

import pytest
import torch

from model.__main__ import main
from model.correction import Corrector
from model.predictor import Predictor


def _train(data_root, what, run, ship, steps, extra=()):
    main(["--data", str(data_root), "train", what, "--run", str(run), "--ship", str(ship),
          "--folds", "4", "--fold", "0",
          *(["--config", "tiny"] if what == "diffusion" else []),
          f"steps={steps}", "eval_every=2", "batch=4", *extra])


def test_diffusion_training_resumes_exactly(data_root, tmp_path):
    _train(data_root, "diffusion", tmp_path / "a", tmp_path / "a.pt", 4, ["eval_windows=8"])
    _train(data_root, "diffusion", tmp_path / "b", tmp_path / "b.pt", 2, ["eval_windows=8"])
    _train(data_root, "diffusion", tmp_path / "b", tmp_path / "b.pt", 4, ["eval_windows=8"])
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k])
    shipped = torch.load(tmp_path / "a.pt", weights_only=False)
    for key in ("config", "split", "seed", "git_commit", "val_figures", "train_seconds", "data"):
        assert key in shipped, key
    assert not set(shipped["split"]["train"]) & set(shipped["split"]["val"])
    assert "CC BY-NC-SA" in shipped["data"]
    assert Predictor.load(tmp_path / "a.pt").net.config.width == 32


def test_corrector_training_ships_a_loadable_checkpoint(data_root, tmp_path):
    _train(data_root, "corrector", tmp_path / "c", tmp_path / "c.pt", 2,
           ["hidden=16", "blocks=1"])
    corr = Corrector.load(tmp_path / "c.pt")
    assert corr.net.config.hidden == 16 and "trans_err_reference" in corr.meta["val_figures"]


def test_shipped_checkpoints_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "checkpoints"
    pred = Predictor.load(root / "diffusion.pt")
    # Trained on every shared sequence, for the step count cross-validation chose, with the
    # cross-validated figures of its recipe inside.
    assert pred.meta["config_name"] == "default" and pred.target.kind == "residual"
    assert len(pred.meta["split"]["train"]) == 45 and pred.meta["split"]["val"] == []
    assert pred.meta["step"] == pred.meta["train_config"]["steps"]
    served = "physics guidance [ddim, temperature 0, hold 20 cm], 25 frames, 1 sample"
    cv = pred.meta["crossval"]["figures"][served]  # the served path's held-out figures
    assert cv["mpjpe_h/cv"] < 1.0  # beats constant velocity on held-out takes
    assert "raw_model" not in pred.meta and "ema" not in pred.meta
    corr = Corrector.load(root / "corrector.pt")
    assert corr.meta["step"] > 0 and len(corr.meta["split"]["train"]) == 45
    for f in root.glob("*.pt"):
        assert f.stat().st_size < 50 * 1024 * 1024


def test_crossval_writes_the_table_and_annotate_stores_it(data_root, tmp_path, monkeypatch):
    import json

    monkeypatch.chdir(tmp_path)  # runs/ and the report land here
    out = tmp_path / "cv.md"
    main(["--data", str(data_root), "crossval", "--name", "t", "--folds", "2", "--config",
          "tiny", "--horizon", "25", "--samples", "1", "2", "--steps", "3", "--stride", "120",
          "--out", str(out), "steps=2", "eval_every=2", "batch=4", "eval_windows=4",
          "eval_steps=2"])
    report = json.loads(out.with_suffix(".json").read_text())
    assert len(report["folds"]) == 2
    held = [set(f["held_out"]) for f in report["folds"]]
    assert not held[0] & held[1] and len(held[0] | held[1]) == 45
    for i in range(2):  # each fold's model never saw its held-out takes
        ck = torch.load(tmp_path / "runs" / "crossval" / "t" / f"fold{i}" / "diffusion.pt",
                        weights_only=False)
        assert not set(ck["split"]["train"]) & held[i]
        assert set(ck["split"]["train"]) | held[i] == held[0] | held[1]
    row = "diffusion without correction, 25 frames, 1 sample"
    mean, std = report["mean_std"][row]["mpjpe_h"]
    per_fold = [f["rows"][row]["mpjpe_h"] for f in report["folds"]]
    assert abs(mean - sum(per_fold) / 2) < 1e-6 and std >= 0
    assert row in out.read_text() and "consensus of 2" in out.read_text()
    # The same fold models under the deterministic sampler, blended toward a direct
    # forecaster trained per fold: read back, not retrained, and its rows named apart, so
    # that both tables can go into one checkpoint.
    point = tmp_path / "cv-ddim0.md"
    main(["--data", str(data_root), "crossval", "--name", "t", "--folds", "2", "--config",
          "tiny", "--horizon", "25", "--samples", "1", "--steps", "3", "--stride", "120",
          "--sampler", "ddim", "--temperature", "0", "--blend", "--direct-train", "steps=3",
          "batch=4", "warmup=1", "width=16", "--out", str(point), "steps=2",
          "eval_every=2", "batch=4", "eval_windows=4", "eval_steps=2"])
    for i in range(2):  # each fold's direct forecaster never saw its held-out takes either
        direct = torch.load(tmp_path / "runs" / "crossval" / "t" / f"fold{i}" / "horizon.pt",
                            weights_only=False)
        assert not set(direct["split"]["train"]) & held[i] and direct["config"]["width"] == 16
    point_row = ("diffusion without correction [ddim, temperature 0, blended with the direct "
                 "forecast], 25 frames, 1 sample")
    point_mean = json.loads(point.with_suffix(".json").read_text())["mean_std"][point_row]
    ship = tmp_path / "runs" / "crossval" / "t" / "fold0" / "diffusion.pt"
    main(["annotate", str(ship), "--crossval", str(out.with_suffix(".json")),
          str(point.with_suffix(".json"))])
    figures = Predictor.load(ship).meta["crossval"]["figures"]
    assert figures[row]["mpjpe_h"] == mean
    assert figures[point_row]["mpjpe_h"] == point_mean["mpjpe_h"][0]


def test_crossval_reuses_a_committed_report_of_the_same_command_only(data_root, tmp_path,
                                                                     monkeypatch):
    """runs/ is per machine: ``--reuse`` reads the folds of a committed report instead of
    training them again, and refuses the report of any other command."""
    import json

    import pytest

    cmd = ["--data", str(data_root), "crossval", "--name", "t", "--folds", "2", "--config",
           "tiny", "--horizon", "25", "--samples", "1", "--steps", "3", "--stride", "120"]
    recipe = ["steps=2", "eval_every=2", "batch=4", "eval_windows=4", "eval_steps=2"]
    (tmp_path / "a").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    main([*cmd, "--only", "0", "1", "--out", str(tmp_path / "first.md"), *recipe])
    first = json.loads((tmp_path / "first.json").read_text())
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "b")  # another machine: no runs/
    main([*cmd, "--reuse", str(tmp_path / "first.json"), "--out", str(tmp_path / "again.md"),
          *recipe])
    assert not (tmp_path / "b" / "runs").exists()  # nothing was trained or evaluated
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["folds"] == first["folds"] and again["mean_std"] == first["mean_std"]
    with pytest.raises(SystemExit, match="another command"):
        main([*cmd, "--reuse", str(tmp_path / "first.json"), "--out", str(tmp_path / "x.md"),
              "steps=3", *recipe[1:]])


def test_the_benchmark_times_the_shipped_network():
    """``python -m model bench --configs shipped`` builds the network the shipped checkpoint
    serves (its named config with the training command's overrides), not the named default."""
    from pathlib import Path

    from model.nets.denoiser import CONFIGS
    from model.tasks.bench import network_config

    shipped = Predictor.load(Path(__file__).resolve().parents[1] / "checkpoints" / "diffusion.pt")
    assert network_config("shipped") == shipped.net.config
    assert network_config("default") is CONFIGS["default"]


def test_condition_noise_reaches_the_encoder_only(data_root, tmp_path):
    from model.hoi import HUMAN_DIMS, ROTATION_FEATURES, TRANSLATION_FEATURES
    from model.tasks.train import data_split
    from model.training.diffusion import DiffusionTrainer, TrainConfig

    split = data_split(data_root, 4, 0)
    split = {"train": split["train"][:2], "val": split["val"][:1]}

    def batch(noise: float):
        cfg = TrainConfig(batch=256, condition_noise=noise)
        t = DiffusionTrainer(data_root, split, "tiny", {}, cfg, tmp_path / "r", tmp_path / "s")
        y0, cond = t.batch()
        return y0, t.normalizer.denormalize(cond.past)

    y_clean, past_clean = batch(0.0)
    y_noisy, past_noisy = batch(0.02)
    assert torch.equal(y_clean, y_noisy)  # the diffused target (and its reference): clean
    diff = past_noisy - past_clean
    assert diff[..., ROTATION_FEATURES].abs().max() < 1e-5  # the object's rotation untouched
    for dims in (slice(0, HUMAN_DIMS), TRANSLATION_FEATURES):
        assert abs(diff[..., dims].std().item() - 0.02) < 0.002  # the asked std, in metres


def _rollout_trainer(data_root, tmp_path, **cfg):
    from model.tasks.train import data_split
    from model.training.diffusion import DiffusionTrainer, TrainConfig

    split = data_split(data_root, 4, 0)
    split = {"train": split["train"][:3], "val": split["val"][:1]}
    return DiffusionTrainer(data_root, split, "tiny", {}, TrainConfig(**cfg),
                            tmp_path / "r", tmp_path / "s")


def test_rollout_training_trains_the_served_point_forecast(data_root, tmp_path):
    """What the rollout loss differentiates is the forecast the service gives: one DDIM step
    at temperature 0, window after window, each past the previous window's last frames."""
    from model.hoi import FUTURE, PAST
    from model.predictor import SHAPE_POINTS, subsample_points

    t = _rollout_trainer(data_root, tmp_path, steps=10, rollout_weight=1.0, rollout_from=5,
                         rollout_windows=2)
    for p in t.net.parameters():  # an untrained net's output is near its mean; spread it
        p.data.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    t.ema.module.load_state_dict(t.net.state_dict())
    m, pts = t.data.world_batch(3, long=True)
    assert m.frames == PAST + 2 * FUTURE
    pts = subsample_points(pts, SHAPE_POINTS, torch.Generator().manual_seed(0))
    past = m.frame_slice(0, PAST)
    first = t.point_forecast(past, pts)
    second = t.point_forecast(past.cat(first).frame_slice(-PAST), pts)
    served = list(t.predictor().rollout(past, pts, 2 * FUTURE, steps=1, ddim=True,
                                        temperature=0.0))
    torch.testing.assert_close(first.joints, served[0].future.joints, atol=1e-5, rtol=0)
    torch.testing.assert_close(second.joints, served[1].future.joints, atol=1e-5, rtol=0)
    torch.testing.assert_close(second.object_translation,
                               served[1].future.object_translation, atol=1e-5, rtol=0)
    assert (first.joints - past.joints[:, -1:]).abs().max() > 1e-3  # not a still forecast
    # gradients reach the network through both windows
    t.net.zero_grad()
    t.rollout_loss().backward()
    grads = [p.grad for p in t.net.parameters()]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0


def test_rollout_phase_leaves_the_plain_recipe_of_its_first_steps_alone(data_root, tmp_path):
    """Steps before ``rollout_from`` have the learning rate of the plain recipe of that many
    steps (so a rollout run can resume from a plain run's checkpoint); the rollout phase
    warms up again from ``rollout_lr`` and decays."""
    plain = _rollout_trainer(data_root, tmp_path, steps=600, warmup=300)
    ro = _rollout_trainer(data_root, tmp_path, steps=900, warmup=300, rollout_weight=1.0,
                          rollout_from=600, rollout_lr=1e-4)
    assert [ro.lr_at(s) for s in range(600)] == [plain.lr_at(s) for s in range(600)]
    assert not ro.rolling(599) and ro.rolling(600)
    assert ro.lr_at(600) == 1e-4 / 100  # a warm-up of warmup // 3 steps
    assert abs(ro.lr_at(699) - 1e-4) < 1e-12
    assert abs(ro.lr_at(899) - 0.05e-4) < 1e-7
    with pytest.raises(ValueError, match="rollout_from"):
        _rollout_trainer(data_root, tmp_path, steps=600, rollout_weight=1.0, rollout_from=600)


def test_a_rollout_recipe_started_from_the_plain_run_is_that_recipe_from_scratch(
        data_root, tmp_path, monkeypatch):
    """``crossval --start-from NAME`` begins each fold at recipe NAME's finished run: with a
    rollout phase after the plain steps, the weights are those of the rollout recipe trained
    from nothing (what the report's command claims)."""
    monkeypatch.chdir(tmp_path)
    cmd = ["--data", str(data_root), "crossval", "--folds", "4", "--only", "0", "--config",
           "tiny", "--horizon", "25", "--samples", "1", "--steps", "1", "--stride", "400",
           "--variants", "diffusion"]
    recipe = ["eval_every=2", "batch=4", "eval_windows=4", "eval_steps=2", "warmup=3"]
    rollout = ["steps=4", "rollout_from=2", "rollout_weight=1", "rollout_batch=2", *recipe]
    main([*cmd, "--name", "plain", "steps=2", *recipe])
    main([*cmd, "--name", "ro", "--start-from", "plain", *rollout])
    main([*cmd, "--name", "scratch", *rollout])
    runs = tmp_path / "runs" / "crossval"
    resumed = torch.load(runs / "ro" / "fold0" / "diffusion" / "last.pt", weights_only=False)
    scratch = torch.load(runs / "scratch" / "fold0" / "diffusion" / "last.pt",
                         weights_only=False)
    plain = torch.load(runs / "plain" / "fold0" / "diffusion" / "last.pt", weights_only=False)
    assert resumed["step"] == scratch["step"] == 4 and plain["step"] == 2
    for k in scratch["model"]:
        torch.testing.assert_close(resumed["model"][k], scratch["model"][k])
    assert any(not torch.equal(plain["model"][k], scratch["model"][k]) for k in plain["model"])
    with pytest.raises(SystemExit, match="missing"):
        main([*cmd, "--name", "other", "--start-from", "nothing", *rollout])
