"""Training of the interaction corrector on clean data: ``python -m model train corrector``.

Separate from the diffusion model. Losses on the future frames of every reference's forecast:
object rotation and translation, velocity; on the reference a clean window would choose: a
contact term (markers touching the object in the truth stay as close) and a penetration term
(object points inside the capsule body), the two physics terms annealed in over the first
``anneal`` share of the steps. Resumable like the diffusion training.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from model.correction import Corrector, choose_reference, contact_counts
from model.geometry import marker_object_distance, object_points_world
from model.hoi import PAST, Motion
from model.nets.stgnn import CorrectorConfig, InteractionPredictor
from model.training.data import TrainingData
from model.training.trainer import ResumableTrainer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CorrectorTrainConfig:
    steps: int = 3000
    batch: int = 32
    lr: float = 1e-3
    points: int = 64
    velocity_weight: float = 1.0
    contact_weight: float = 1.0
    penetration_weight: float = 1.0
    anneal: float = 0.3
    ema_decay: float = 0.999
    eval_every: int = 500
    seed: int = 0


def corrector_losses(corr: Corrector, m: Motion, pts: torch.Tensor) -> dict[str, torch.Tensor]:
    """The loss terms on canonical windows m (B, H+F) with object points (B, P, 3)."""
    body = corr.body
    markers = body.markers(m.joints)  # (B, T, M, 3), computed once
    rot, trans = corr.predict(m.joints, m.object_rotation[:, :PAST],
                              m.object_translation[:, :PAST], markers)  # (B, N, T, ...)
    f = slice(PAST, None)
    t_true, r_true = m.object_translation[:, None, f], m.object_rotation[:, None, f]
    out = {"translation": (trans[:, :, f] - t_true).norm(dim=-1).mean(),
           "rotation": (rot[:, :, f] - r_true).abs().mean()}
    v_pred = trans[:, :, f][:, :, 1:] - trans[:, :, f][:, :, :-1]
    v_true = t_true[:, :, 1:] - t_true[:, :, :-1]
    out["velocity"] = (v_pred - v_true).norm(dim=-1).mean()
    truth = m.frame_slice(PAST)
    markers = markers[:, PAST:]
    ref = choose_reference(contact_counts(body, truth, pts, markers))
    rows = torch.arange(m.joints.shape[0])
    pred = Motion(truth.joints, rot[rows, ref, f], trans[rows, ref, f])
    wp, wt = object_points_world(pred, pts), object_points_world(truth, pts)
    out["penetration"] = (-body.signed_distance(truth.joints, wp)).clamp(min=0).mean()
    d_pred, d_true = marker_object_distance(markers, wp), marker_object_distance(markers, wt)
    touching = d_true < 0.05
    out["contact"] = ((d_pred - d_true).clamp(min=0) * touching).sum() / touching.sum().clamp(
        min=1)
    out["ref"] = ref
    out["pred_trans"] = trans
    return out


class CorrectorTrainer(ResumableTrainer):
    name = "corrector"

    def __init__(self, data_root: Path, split: dict[str, list[str]], cfg: CorrectorTrainConfig,
                 overrides: dict, run_dir: Path, ship: Path) -> None:
        self.cfg, self.run_dir, self.ship = cfg, run_dir, ship
        torch.manual_seed(cfg.seed)
        self.data = TrainingData(data_root, split, cfg.seed)
        self.net_config = dataclasses.replace(CorrectorConfig(), **overrides)
        self.corr = Corrector(InteractionPredictor(self.net_config))
        self.net = self.corr.net
        self.setup_ema()
        self.eval_corr = Corrector(self.ema.module)  # type: ignore[arg-type]
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.lr, weight_decay=1e-4)
        self.step, self.history, self.seconds = 0, [], 0.0

    def physics_weight(self) -> float:
        return min(1.0, self.step / max(1, self.cfg.anneal * self.cfg.steps))

    def train_step(self) -> float:
        self.corr.net.train()
        m, pts = self.data.canonical_batch(self.cfg.batch, self.cfg.points)
        terms = corrector_losses(self.corr, m, pts)
        c = self.cfg
        loss = (terms["translation"] + terms["rotation"] + c.velocity_weight * terms["velocity"]
                + self.physics_weight() * (c.contact_weight * terms["contact"]
                                           + c.penetration_weight * terms["penetration"]))
        for g in self.opt.param_groups:
            g["lr"] = c.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, self.step / c.steps)))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.corr.net.parameters(), 1.0)
        self.opt.step()
        return float(loss.detach())

    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        """Future object translation error (mm) on val: the chosen reference vs the ground,
        and the zero-velocity forecast (the padding the corrector starts from)."""
        self.eval_corr.net.eval()
        m, pts = self.data.canonical_val(self.cfg.points)
        terms = corrector_losses(self.eval_corr, m, pts)
        t_true = m.object_translation[:, PAST:]
        trans = terms["pred_trans"][:, :, PAST:]
        rows = torch.arange(t_true.shape[0])
        err = lambda p: float((p - t_true).norm(dim=-1).mean() * 1000)  # noqa: E731
        zero = m.object_translation[:, PAST - 1:PAST].expand_as(t_true)
        return {"trans_err_reference": err(trans[rows, terms["ref"]]),
                "trans_err_ground": err(trans[:, 0]), "trans_err_zero_velocity": err(zero),
                "penetration_mm": float(terms["penetration"] * 1000),
                "contact_mm": float(terms["contact"] * 1000)}
