"""Training of the direct long-horizon forecaster (``model.nets.horizon``).

A minute on one CPU thread (1,000 steps of 128 windows), so no resume: the loss is the
forecast's own error (MPJPE of the joints and the object's translation error, in metres, and
the object's 6D rotation), on windows of the past and ``frames`` future frames cut from the
split's train sequences with the diffusion recipe's augmentation (speed 0.8x to 1.25x,
rotation about z, mirroring). The weights kept are an exponential moving average started at
the initial weights, without the warm-up of ``model.training.trainer.ema_model``: at 1,000
steps of decay 0.999 a third of the average is still the initial, zero-output network, a
shrinkage towards zero velocity that the folds preferred (``docs/generalisation.md``).
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from model.data import omomo
from model.hoi import (
    FUTURE,
    HUMAN_DIMS,
    PAST,
    ROTATION_FEATURES,
    TRANSLATION_FEATURES,
    canonical_window,
)
from model.nets.horizon import HorizonConfig, HorizonRegressor, object_inputs, ramp_weights
from model.training.data import SPEED, TrainingData
from model.training.folds import blocked_folds

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HorizonTrainConfig:
    steps: int = 1000
    batch: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 200
    ema_decay: float = 0.999
    rotation_weight: float = 0.1
    # Each future frame t's error weighted by t / frames (the ramp blend's share of the
    # direct forecast, ``model.nets.horizon.ramp_weights``), normalised to mean 1, so the
    # frames the blend takes from it count most. False (served): every frame alike.
    ramp_loss: bool = False
    seed: int = 0


def horizon_loss(pred: torch.Tensor, future: torch.Tensor, rotation_weight: float,
                 frame_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean joint distance + mean object-translation distance (m) + ``rotation_weight`` x the
    mean absolute error of the object's 6D rotation; features as ``Motion.to_features``.
    ``frame_weights`` (T,), mean 1: each future frame's share of the means (None: equal)."""
    joints = (pred[..., :HUMAN_DIMS] - future[..., :HUMAN_DIMS]).unflatten(-1, (-1, 3))
    trans = pred[..., TRANSLATION_FEATURES] - future[..., TRANSLATION_FEATURES]
    rot = pred[..., ROTATION_FEATURES] - future[..., ROTATION_FEATURES]
    if frame_weights is None:  # (the served recipe's loss exactly as it was written)
        return joints.norm(dim=-1).mean() + trans.norm(dim=-1).mean() \
            + rotation_weight * rot.abs().mean()
    per_frame = joints.norm(dim=-1).mean(-1) + trans.norm(dim=-1) \
        + rotation_weight * rot.abs().mean(-1)  # (B, T)
    return (per_frame * frame_weights).mean()


def train_horizon(data_root: Path, split: dict[str, list[str]],
                  net_config: HorizonConfig | None = None,
                  cfg: HorizonTrainConfig | None = None) -> HorizonRegressor:
    """The EMA network after ``cfg.steps`` steps on ``split["train"]``, in eval mode."""
    net_config, cfg = net_config or HorizonConfig(), cfg or HorizonTrainConfig()
    assert net_config.frames % FUTURE == 0, f"windows are cut in futures of {FUTURE} frames"
    torch.manual_seed(cfg.seed)
    data = TrainingData(data_root, {"train": split["train"], "val": []}, cfg.seed, speed=SPEED,
                        rollout_windows=net_config.frames // FUTURE)
    net = HorizonRegressor(net_config)
    ema = copy.deepcopy(net).eval()
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: min(1.0, (i + 1) / cfg.warmup)
                                              * 0.5 * (1 + math.cos(math.pi * i / cfg.steps)))
    long = net_config.frames > FUTURE  # longer than one window: the long windows
    weights = None
    if cfg.ramp_loss:
        ramp = ramp_weights(0, net_config.frames, net_config.frames)
        weights = ramp / ramp.mean()
    for i in range(cfg.steps):
        m, pts = data.world_batch(cfg.batch, long=long)
        c = canonical_window(m)
        x = c.to_features()
        objects = object_inputs(c.frame_slice(0, PAST), pts, net_config.object_inputs)
        loss = horizon_loss(net(x[:, :PAST], objects), x[:, PAST:], cfg.rotation_weight,
                            weights)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            for e, p in zip(ema.parameters(), net.parameters(), strict=True):
                e.lerp_(p, 1 - cfg.ema_decay)
        if i % 250 == 0 or i == cfg.steps - 1:
            log.info("horizon step %d loss %.4f", i, loss.item())
    return ema


def cross_fitted(data_root: Path, names: list[str], folds: int, seed: int, steps: int = 1000,
                 cache: Path | None = None) -> dict[str, HorizonRegressor]:
    """Direct forecasters (the served recipe, ``train_horizon``) that have not seen the
    sequence they forecast: ``names`` cut into ``folds`` blocked folds
    (``model.training.folds``), one forecaster trained on all but each fold, and each name
    mapped to the one its fold was held out of. So a model trained on their forecasts of its
    training sequences (the diffusion model's plan, ``DenoiserConfig.plan``) sees forecasts
    as far off as a served one's, not ones that remember the sequence. ``cache``: a folder
    where each forecaster is saved once made and read back after (a resumed run)."""
    objects = [omomo.object_name_of(Path(n + ".pt")) for n in names]
    out: dict[str, HorizonRegressor] = {}
    for i, held in enumerate(blocked_folds(names, objects, folds)):
        path = cache / f"plan_{i}.pt" if cache is not None else None
        if path is not None and path.exists():
            net = HorizonRegressor.load(path)
            assert (net.meta.get("held_out"), net.meta.get("steps")) == (held, steps), \
                f"{path} was made for other sequences or steps"
        else:
            train = sorted(set(names) - set(held))
            net = train_horizon(data_root, {"train": train},
                                cfg=HorizonTrainConfig(steps=steps, seed=seed))
            net.meta = {"held_out": held, "train": train, "seed": seed, "steps": steps}
            if path is not None:
                net.save(path, **net.meta)
        out.update({n: net for n in held})
    return out
