"""The interaction diffusion recipe: its config, loss and trainer.

``python -m model train diffusion`` trains on every shared sequence (the shipped model) or,
with ``--fold``, on all but one fold (cross-validation, ``model/training/folds.py``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from model import metrics
from model.body import CapsuleBody
from model.diffusion.preconditioning import denoiser
from model.diffusion.schedule import cosine
from model.diffusion.target import Target
from model.geometry import hand_object_distance
from model.hoi import (
    HUMAN_DIMS,
    PAST,
    ROTATION_FEATURES,
    CanonicalFrame,
    Motion,
    canonical_frame,
    canonical_window,
    from_canonical,
    to_canonical,
)
from model.nets.denoiser import CONFIGS, Condition, InteractionDenoiser
from model.predictor import (
    SHAPE_POINTS,
    Lead,
    Normalizer,
    Predictor,
    history_condition,
    plan_condition,
    subsample_points,
)
from model.training.data import SPEED, TrainingData
from model.training.horizon import cross_fitted
from model.training.trainer import ResumableTrainer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch: int = 64
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 300
    human_weight: float = 1.0
    object_weight: float = 1.0
    future_weight: float = 2.0  # future frames count more than the (known) past ones
    velocity_weight: float = 1.0
    mirror_prob: float = 0.5
    # What is diffused (model/diffusion/target.py): "residual" over a damped constant
    # velocity (damping d per frame), or "absolute" features (the first shipped model).
    target: str = "residual"
    damping: float = 0.93  # human; the damped velocity that forecasts best on its own
    object_damping: float = 0.97  # object (model/tasks/evaluate.py prints both as baselines)
    ema_decay: float = 0.999
    speed_low: float = SPEED[0]  # speed augmentation (``model.training.data.SPEED``)
    speed_high: float = SPEED[1]
    # Metres of Gaussian noise on the past frames, in the world, before the window is framed:
    # the target's past and the reference extrapolated from it get it too (session 13: at
    # 0.01 it would not train, docs/generalisation.md).
    past_noise: float = 0.0
    # Metres of Gaussian noise on the joints and object translation of the past the encoder
    # sees (canonical frame); the diffused target and its reference stay clean.
    condition_noise: float = 0.0
    # Rollout training (off at rollout_weight 0): from step ``rollout_from`` on, each step
    # adds the error of the served point forecast (one DDIM step from zero noise) rolled out
    # over ``rollout_windows`` windows, each window's past the previous window's forecast,
    # gradients through the whole rollout, so the model learns from the pasts it makes
    # itself (the later windows of a 100-frame forecast). The first ``rollout_from`` steps
    # are the plain recipe of that many steps, learning rate included, so a run can resume
    # from one; the rollout phase has its own warm-up and cosine from ``rollout_lr``.
    rollout_weight: float = 0.0
    rollout_from: int = 0
    rollout_windows: int = 2
    rollout_batch: int = 32
    rollout_lr: float = 1e-4
    # For a network with a history (``DenoiserConfig.history``): the share of training
    # windows whose history is hidden (every flag 0), as for a caller who sends only the
    # H frames the model needs.
    history_drop: float = 0.25
    # For a network with a plan (``DenoiserConfig.plan``): each training window is one of the
    # ``plan_windows`` windows of a rollout (the first, or a later one, its past the
    # recording's), its plan the direct forecast of the rollout's first past by a forecaster
    # that has not seen the sequence (``model.training.horizon.cross_fitted``, over
    # ``plan_folds`` folds of the train sequences); the share ``plan_drop`` of windows is
    # shown no plan (every flag 0), as a window past the direct forecast's end is.
    plan_windows: int = 4
    plan_folds: int = 3
    plan_drop: float = 0.2
    plan_steps: int = 1000  # each cross-fitted forecaster's training steps
    eval_every: int = 500
    eval_windows: int = 128
    eval_steps: int = 20
    seed: int = 0


def canonical_features(m: Motion) -> torch.Tensor:
    """World windows (B, H+F) -> canonical features (B, H+F, D), framed by their past."""
    return canonical_window(m).to_features()


def diffusion_loss(pred: torch.Tensor, target: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """Weighted x0 loss: human and object terms, past and future, plus velocity terms.

    The velocity target is the true velocity of the window (the public code compares the
    predicted velocity with zeros, a bug not copied here).
    """
    w = torch.ones(pred.shape[1], device=pred.device)
    w[PAST:] = cfg.future_weight
    w = w / w.mean()

    def term(a: torch.Tensor, b: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        err = (a - b).pow(2)  # (B, T, D)
        human = err[..., :HUMAN_DIMS].mean(-1)
        obj = err[..., HUMAN_DIMS:].mean(-1)
        return ((cfg.human_weight * human + cfg.object_weight * obj) * frames).mean()

    pos = term(pred, target, w)
    vel = term(pred[:, 1:] - pred[:, :-1], target[:, 1:] - target[:, :-1], w[1:])
    return pos + cfg.velocity_weight * vel


class DiffusionTrainer(ResumableTrainer):
    name = "diffusion"

    def __init__(self, data_root: Path, split: dict[str, list[str]], config_name: str,
                 overrides: dict, cfg: TrainConfig, run_dir: Path, ship: Path) -> None:
        self.cfg, self.run_dir, self.ship = cfg, run_dir, ship
        torch.manual_seed(cfg.seed)
        if cfg.rollout_weight and not 0 < cfg.rollout_from < cfg.steps:
            raise ValueError(f"rollout_from must be in (0, steps), got {cfg.rollout_from}")
        self.net_config = dataclasses.replace(CONFIGS[config_name], **overrides)
        c = self.net_config
        if c.plan and (cfg.rollout_weight or c.history):
            raise ValueError("a plan with rollout training or a history: not built")
        long = cfg.rollout_windows if cfg.rollout_weight else cfg.plan_windows if c.plan else 0
        self.data = TrainingData(data_root, split, cfg.seed, cfg.mirror_prob,
                                 (cfg.speed_low, cfg.speed_high), cfg.past_noise, long,
                                 c.context_frames - c.past)
        # For a model with a plan: the direct forecaster of each train sequence's windows.
        self.plans = cross_fitted(data_root, self.data.split["train"], cfg.plan_folds,
                                  cfg.seed, cfg.plan_steps, run_dir / "plans") if c.plan else {}
        feats = canonical_features(self.data.train_windows())
        self.normalizer = Normalizer.fit(feats)
        self.target = Target.fit(cfg.target, feats, PAST, cfg.damping, cfg.object_damping)
        self.config_name = config_name
        self.net = InteractionDenoiser(self.net_config)
        self.schedule = cosine(self.net_config.num_train_timesteps)
        self.denoiser = denoiser(self.net, self.schedule)  # x0 from the net's output
        self.setup_ema()
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.lr,
                                     weight_decay=cfg.weight_decay)
        self.step, self.history, self.seconds = 0, [], 0.0
        log.info("%.2fM parameters", sum(p.numel() for p in self.net.parameters()) / 1e6)

    def batch(self) -> tuple[torch.Tensor, Condition]:
        """(y0 (B, T, D) diffused target, its condition)."""
        c = self.net_config
        if c.plan:
            return self.plan_batch()
        m, pts = self.data.world_batch(self.cfg.batch)
        lead = self.data.lead  # the frames before the past, for the history
        context, m = m.frame_slice(0, lead + PAST), m.frame_slice(lead)
        frame, y0, cond = self.window_condition(m, pts)
        if c.history:
            history = history_condition(context, frame, self.normalizer, c.history,
                                        c.history_stride)
            cond = dataclasses.replace(cond, history=self.dropped(history, self.cfg.history_drop))
        return y0, cond

    def plan_batch(self) -> tuple[torch.Tensor, Condition]:
        """``batch`` for a model with a plan: of random rollouts (the past and
        ``plan_windows`` futures), one window each, at random, with its plan tokens
        (``plan_condition``) of its rollout's direct forecast (``self.plans``)."""
        c = self.net_config
        long, pts, names = self.data.named_batch(self.cfg.batch, long=True)
        direct = self.direct_forecasts(long.frame_slice(0, PAST), names)
        k = torch.randint(0, self.cfg.plan_windows, (len(names),), generator=self.data.gen)
        m = long.frames_at((k * c.future)[:, None] + torch.arange(PAST + c.future))
        frame, y0, cond = self.window_condition(m, pts)
        plan = plan_condition(direct, k * c.future, frame, self.normalizer, c.plan,
                              c.plan_stride)
        return y0, dataclasses.replace(cond, plan=self.dropped(plan, self.cfg.plan_drop))

    def window_condition(self, m: Motion, pts: torch.Tensor
                         ) -> tuple[CanonicalFrame, torch.Tensor, Condition]:
        """World windows (B, H + T) and their objects' points -> the windows' canonical frame
        (of the past), the diffused target y0 (B, T, D) and the condition without extra
        tokens: the normalised (noisy) past, ``SHAPE_POINTS`` of the points, the contact
        inputs if the model reads them."""
        frame = canonical_frame(m.frame_slice(0, PAST))
        x = to_canonical(m, frame).to_features()  # canonical_features(m), its frame kept
        y0 = self.target.encode(x, x[:, :PAST])
        past = self.normalizer.normalize(self.noisy_condition(x[:, :PAST]))
        pts = subsample_points(pts, SHAPE_POINTS, self.data.gen)
        contact = hand_object_distance(m.frame_slice(0, PAST), pts) \
            if self.net_config.contact_inputs else None
        return frame, y0, Condition(past, pts, contact)

    def dropped(self, tokens: torch.Tensor, share: float) -> torch.Tensor:
        """Extra tokens (B, N, D + 1) with each row zeroed (every flag 0: nothing known) with
        probability ``share``, so the model also learns to forecast without them."""
        hide = torch.rand(len(tokens), generator=self.data.gen) < share
        return torch.where(hide[:, None, None], torch.zeros_like(tokens), tokens)

    @torch.no_grad()
    def direct_forecasts(self, past: Motion, names: list[str]) -> Motion:
        """Each row's direct forecast (B, M) of its past (B, H), by the forecaster that has
        not seen its sequence (``self.plans``), rows grouped by forecaster."""
        nets = list({id(self.plans[n]): self.plans[n] for n in names}.values())
        groups = [torch.tensor([i for i, n in enumerate(names) if self.plans[n] is net])
                  for net in nets]
        joined = Motion.concat([net.forecast(past.rows(idx))
                                for net, idx in zip(nets, groups, strict=True)], 0)
        return joined.rows(torch.argsort(torch.cat(groups)))

    def noisy_condition(self, past: torch.Tensor) -> torch.Tensor:
        """The past features (B, H, D) the encoder sees: with ``condition_noise``, Gaussian
        noise of that std (m) on the joints' and the object translation's features."""
        if self.cfg.condition_noise <= 0:
            return past
        noise = self.cfg.condition_noise * torch.randn(past.shape, generator=self.data.gen)
        noise[..., ROTATION_FEATURES] = 0
        return past + noise

    def rolling(self, step: int) -> bool:
        return bool(self.cfg.rollout_weight) and step >= self.cfg.rollout_from

    def lr_at(self, step: int) -> float:
        """Warm-up then cosine to 5 %, over the plain phase (all steps without rollout) and
        again over the rollout phase from ``rollout_lr``."""
        cfg = self.cfg
        lr, start, end, warmup = cfg.lr, 0, cfg.steps, cfg.warmup
        if cfg.rollout_weight:
            if self.rolling(step):
                lr, start, warmup = cfg.rollout_lr, cfg.rollout_from, cfg.warmup // 3
            else:
                end = cfg.rollout_from
        k = step - start
        if k < warmup:
            return lr * (k + 1) / warmup
        p = (k - warmup) / max(1, end - start - warmup)
        return lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))

    def point_forecast(self, past: Motion, points: torch.Tensor) -> Motion:
        """The served point forecast (``Predictor.window`` with one DDIM step at temperature
        0: x0 from zero noise at t = T-1), differentiable: the world past (B, H) -> its F
        world future frames."""
        frame = canonical_frame(Motion(past.joints.detach(), past.object_rotation.detach(),
                                       past.object_translation.detach()))
        past_x = to_canonical(past, frame).to_features()
        target = self.target.bind(past_x)
        contact = hand_object_distance(past, points) if self.net_config.contact_inputs \
            else None
        cond = Condition(self.normalizer.normalize(past_x), points, contact)
        shape = (past_x.shape[0], PAST + self.net_config.future, past_x.shape[-1])
        t = self.schedule.timesteps[-1].repeat(shape[0])
        y0 = self.denoiser(torch.zeros(shape), t, cond)
        future = Motion.from_features(target.denormalize(y0)).frame_slice(PAST)
        return from_canonical(future, frame)

    def rollout_loss(self) -> torch.Tensor:
        """The point forecast rolled out over ``rollout_windows`` windows against the
        recording: squared error of the canonical features (framed by the first past),
        each feature in units of its future residual's std."""
        m, pts = self.data.world_batch(self.cfg.rollout_batch, long=True)
        pts = subsample_points(pts, SHAPE_POINTS, self.data.gen)
        past, parts = m.frame_slice(0, PAST), []
        for _ in range(self.cfg.rollout_windows):
            future = self.point_forecast(past, pts)
            parts.append(future)
            past = past.cat(future).frame_slice(-PAST)
        first = canonical_frame(m.frame_slice(0, PAST))
        pred = to_canonical(Motion.concat(parts, 1), first).to_features()
        true = to_canonical(m.frame_slice(PAST), first).to_features()
        return ((pred - true) / self.target.std).pow(2).mean()

    def train_step(self) -> float:
        self.net.train()
        y0, cond = self.batch()
        i = torch.randint(0, len(self.schedule), (y0.shape[0],), generator=self.data.gen)
        noise = torch.randn(y0.shape, generator=self.data.gen)
        y_t = self.schedule.q_sample(y0, i, noise).float()
        pred = self.denoiser(y_t, self.schedule.timesteps[i], cond)  # x0 estimate
        loss = diffusion_loss(pred, y0, self.cfg)
        if self.rolling(self.step):
            loss = loss + self.cfg.rollout_weight * self.rollout_loss()
        for g in self.opt.param_groups:
            g["lr"] = self.lr_at(self.step)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
        self.opt.step()
        return float(loss.detach())

    def predictor(self) -> Predictor:
        """The EMA weights with this run's normaliser and target, ready to forecast; for a
        model with a plan, with one of its cross-fitted direct forecasters (``self.plans``:
        each was trained on train sequences only, so none has seen a val sequence)."""
        direct = next(iter(self.plans.values())) if self.plans else None
        return Predictor(self.eval_net, self.normalizer, target=self.target, direct=direct)

    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        val = self.data.val
        assert val is not None
        n = min(self.cfg.eval_windows, len(val))
        idx = torch.linspace(0, len(val) - 1, n).long()
        w = val.subset(idx)
        pts = self.data.points_of(val, idx)
        lead = self.data.lead  # the val windows' frames before their past
        plan = Lead(None, 0) if self.plans else None  # the window's own direct forecast
        r = self.predictor().predict_window(w.motion.frame_slice(0, lead + PAST), pts,
                                            steps=self.cfg.eval_steps, ddim=True,
                                            generator=torch.Generator().manual_seed(0),
                                            plan=plan)
        m = metrics.window_metrics(metrics.Forecast(r.future, 1),
                                   w.motion.frame_slice(lead + PAST), pts, CapsuleBody())
        return {k: float(m[k].mean()) for k in ("mpjpe_h", "trans_err", "rot_err")}

    def extra_state(self) -> dict:
        return {"config_name": self.config_name,
                "normalizer": {"mean": self.normalizer.mean, "std": self.normalizer.std},
                "target": self.target.to_dict()}
