"""A longer past (``DenoiserConfig.history``): the earlier frames a model reads, where they
come from in training, evaluation and a rollout, and what it does when they are unknown."""

import dataclasses
import math
from pathlib import Path

import torch

from model.data import omomo, procedural
from model.data.windows import make_windows
from model.hoi import FEATURE_DIMS, PAST, Motion, canonical_frame, to_canonical
from model.nets.denoiser import CONFIGS, InteractionDenoiser
from model.predictor import Normalizer, Predictor, history_condition
from model.tasks.train import data_split
from model.training.data import TrainingData
from tests.spies import record_window_pasts

TOKENS, STRIDE = 3, 4  # history tokens, frames between them
CONFIG = dataclasses.replace(CONFIGS["tiny"], history=TOKENS, history_stride=STRIDE)
LEAD = TOKENS * STRIDE


def _motion(frames=PAST + LEAD + 30, rows=2):
    seqs = [procedural.carry(frames=frames, heading=0.4 * k, start=(k, -k)) for k in range(rows)]
    return Motion.from_sequences(seqs)


def _normalizer():
    return Normalizer(torch.zeros(FEATURE_DIMS), torch.full((FEATURE_DIMS,), 2.0))


def test_history_tokens_are_the_earlier_frames_in_the_past_frame_and_flag_the_unknown():
    m = _motion()
    context = m.frame_slice(0, LEAD + PAST)
    past = context.frame_slice(LEAD)
    frame = canonical_frame(past)
    h = history_condition(context, frame, _normalizer(), TOKENS, STRIDE)
    assert h.shape == (2, TOKENS, FEATURE_DIMS + 1)
    assert torch.equal(h[..., -1], torch.ones(2, TOKENS))
    # Token k (oldest first) is frame LEAD - STRIDE * (TOKENS - k) of the context, framed by the
    # past: its features over the normaliser's std of 2.
    want = to_canonical(context.frame_slice(0, LEAD), frame).to_features()[:, ::STRIDE] / 2
    torch.testing.assert_close(h[..., :-1], want)
    # A context that reaches back only 2 STRIDE frames: the oldest token is unknown, zero.
    short = context.frame_slice(LEAD - 2 * STRIDE)
    hs = history_condition(short, frame, _normalizer(), TOKENS, STRIDE)
    assert torch.equal(hs[:, 0], torch.zeros(2, FEATURE_DIMS + 1))
    torch.testing.assert_close(hs[:, 1:], h[:, 1:])
    # NaN frames (before a recording's start) are unknown as well, in the rows that have them.
    nan = Motion(context.joints.clone(), context.object_rotation.clone(),
                 context.object_translation.clone())
    nan.joints[1, :STRIDE + 1] = math.nan
    hn = history_condition(nan, frame, _normalizer(), TOKENS, STRIDE)
    assert hn[..., -1].tolist() == [[1, 1, 1], [0, 0, 1]]
    assert torch.isfinite(hn).all() and torch.equal(hn[0], h[0])


def test_windows_with_a_lead_carry_the_frames_before_them(data_root):
    seqs = omomo.load_all(data_root / "omomo")[:2]
    plain = make_windows(seqs, stride=7, length=35)
    led = make_windows(seqs, stride=7, length=35, lead=20)
    assert len(led) == len(plain)
    assert torch.equal(led.motion.frame_slice(20).joints, plain.motion.joints)
    # The second window of a sequence starts 7 frames in: 13 NaN frames, then the recording.
    first = Motion.from_sequences([seqs[0]])
    assert torch.isnan(led.motion.joints[1, :13]).all()
    assert torch.equal(led.motion.joints[1, 13:20], first.joints[0, :7])
    assert not led.contact[1, :13].any()


def test_a_lead_batch_is_recorded_from_its_past_on(data_root):
    split = data_split(data_root, 4, 0)
    split = {"train": split["train"][:4], "val": split["val"][:1]}
    data = TrainingData(data_root, split, seed=0, speed=(0.8, 1.25), lead=LEAD)
    m, pts = data.world_batch(64)
    assert m.frames == LEAD + 35 and pts.shape[0] == 64
    assert torch.isfinite(m.joints[:, LEAD:]).all()
    known = torch.isfinite(m.joints[:, :LEAD]).all(-1).all(-1)  # (B, LEAD)
    # Unknown frames only before a recording's start: a prefix of each window's lead.
    assert torch.equal(known, known.cummax(1).values)
    assert known.all(1).float().mean() > 0.5


def test_a_history_model_reads_the_longer_past_in_every_window_of_a_rollout():
    torch.manual_seed(0)
    pred = Predictor(InteractionDenoiser(CONFIG), _normalizer())
    assert pred.context_frames == LEAD + PAST
    m = _motion()
    pts = torch.randn(2, 64, 3) * 0.2
    pasts = record_window_pasts(pred)
    long_past = m.frame_slice(0, LEAD + PAST)
    futures = [w.future for w in pred.rollout(long_past, pts, 50, steps=2, ddim=True,
                                              temperature=0)]
    # The second window reads the last LEAD + H frames of the past and the first window.
    joined = long_past.cat(futures[0])
    torch.testing.assert_close(pasts[1].joints, joined.joints[:, -(LEAD + PAST):])
    # The history changes the forecast; a past of H frames and one whose earlier frames are
    # all NaN (unknown) give the same one.
    short = [w.future for w in pred.rollout(long_past.frame_slice(LEAD), pts, 25, steps=2,
                                            ddim=True, temperature=0)]
    assert (short[0].joints - futures[0].joints).abs().max() > 1e-4
    unknown = Motion(long_past.joints.clone(), long_past.object_rotation.clone(),
                     long_past.object_translation.clone())
    unknown.joints[:, :LEAD] = math.nan
    blank = [w.future for w in pred.rollout(unknown, pts, 25, steps=2, ddim=True,
                                            temperature=0)]
    torch.testing.assert_close(blank[0].joints, short[0].joints, rtol=0, atol=1e-6)


def test_a_traced_history_model_forecasts_as_the_eager_one():
    torch.manual_seed(0)
    net = InteractionDenoiser(CONFIG)
    eager, traced = Predictor(net, _normalizer()), Predictor(net, _normalizer(), traced=True)
    m = _motion().frame_slice(0, LEAD + PAST)
    pts = torch.randn(2, 64, 3) * 0.2
    kw = {"samples": 2, "steps": 4, "seed": 3}
    a = Motion.concat([w.future for w in eager.rollout(m, pts, 40, **kw)], 1)
    b = Motion.concat([w.future for w in traced.rollout(m, pts, 40, **kw)], 1)
    torch.testing.assert_close(b.joints, a.joints, atol=1e-4, rtol=0)


def test_a_history_model_trains_and_evaluates_on_the_shared_data(data_root, tmp_path,
                                                                 monkeypatch):
    from model.__main__ import main
    from model.tasks.evaluate import evaluate

    main(["--data", str(data_root), "train", "diffusion", "--config", "tiny", "--run",
          str(tmp_path / "run"), "--ship", str(tmp_path / "ship.pt"), "--folds", "4", "--fold",
          "3", "steps=4", "eval_every=2", "batch=4", "eval_windows=4", "eval_steps=2",
          f"history={TOKENS}", f"history_stride={STRIDE}"])
    served = Predictor.load(tmp_path / "ship.pt")
    assert served.network.config.history == TOKENS and served.context_frames == LEAD + PAST
    seen, window = [], Predictor.window

    def spy(self, past, points, **kw):
        seen.append(torch.isfinite(past.joints).all(-1).all(-1).sum(1))  # known frames
        return window(self, past, points, **kw)

    monkeypatch.setattr(Predictor, "window", spy)
    rows = evaluate(data_root, tmp_path / "ship.pt", "fold:3", [25], [1], 2, stride=200,
                    sdf_resolution=0)
    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "diffusion.pt"
    plain = evaluate(data_root, shipped, "fold:3", [25], [1], 2, stride=200,
                     sdf_resolution=0, variants=())
    # The windows a plain model is evaluated on: the baselines' figures are the same.
    assert rows["constant velocity, 25 frames"] == plain["constant velocity, 25 frames"]
    assert math.isfinite(rows["diffusion without correction, 25 frames, 1 sample"]["mpjpe_h"])
    # Evaluation gives the model the frames before each window's past: all LEAD of them
    # where the recording has them (a window that starts at a take's first frame has none).
    known = torch.cat(seen)
    assert int(known.max()) == LEAD + PAST and int(known.min()) == PAST


def test_the_service_keeps_the_past_frames_a_history_model_reads(tmp_path):
    import numpy as np

    from service.engine import Engine, PredictParams
    from service.settings import Settings

    engine = Engine(Settings(redis_url=None, object_dir=tmp_path / "objects"))
    try:
        past = (np.random.default_rng(0).normal(size=(40, 22, 3)),
                np.tile([0.0, 0, 0, 1], (40, 1)), np.zeros((40, 3)))
        assert engine.validate(PredictParams("box", *past)).joints.shape[0] == PAST
        engine.predictor = Predictor(InteractionDenoiser(CONFIG), _normalizer())
        kept = engine.validate(PredictParams("box", *past)).joints
        np.testing.assert_array_equal(kept, past[0][-(LEAD + PAST):])
        short = engine.validate(PredictParams("box", *(a[-PAST - 2:] for a in past))).joints
        assert short.shape[0] == PAST + 2  # all of a shorter past
    finally:
        engine.close()
