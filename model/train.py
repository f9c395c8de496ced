"""Training of the interaction diffusion model: ``python -m model train diffusion``.

Seeded and resumable: ``runs/<name>/last.pt`` holds the model, optimiser, step and RNG state
and is rewritten at every evaluation; the best model by val MPJPE-H is written to
``--ship`` (default ``checkpoints/diffusion.pt``) with its config, data split, seed, git
commit, training cost and figures inside.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import platform
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from model import metrics
from model.body import CapsuleBody
from model.data import omomo
from model.data.windows import WindowSet, make_windows, mirror, rotate_z, split_of
from model.diffusion.schedule import cosine
from model.hoi import HUMAN_DIMS, PAST, Motion, canonical_window
from model.nets.denoiser import CONFIGS, Condition, InteractionDenoiser
from model.predictor import SHAPE_POINTS, Normalizer, Predictor, subsample_points

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 20000
    batch: int = 64
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: int = 500
    human_weight: float = 1.0
    object_weight: float = 1.0
    future_weight: float = 2.0  # future frames count more than the (known) past ones
    velocity_weight: float = 1.0
    mirror_prob: float = 0.5
    eval_every: int = 1000
    eval_windows: int = 128
    eval_steps: int = 20
    seed: int = 0


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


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


class TrainingData:
    """The OMOMO split, its windows and object points, and augmented batches of them."""

    def __init__(self, data_root: Path, seed: int, mirror_prob: float = 0.5) -> None:
        seqs = omomo.load_all(data_root / "omomo")
        self.split = split_of(seqs)
        train = [s for s in seqs if s.name in self.split["train"]]
        val = [s for s in seqs if s.name in self.split["val"]]
        self.train = make_windows(train, stride=1)
        self.val = make_windows(val, stride=5)
        self.points = omomo.load_all_object_points(data_root / "omomo")
        self.mirror_prob = mirror_prob
        self.gen = torch.Generator().manual_seed(seed)
        log.info("train %d windows (%d sequences), val %d windows (%d sequences)",
                 len(self.train), len(train), len(self.val), len(val))

    def points_of(self, w: WindowSet, idx: torch.Tensor) -> torch.Tensor:
        return torch.stack([self.points[w.object_names[int(i)]] for i in w.object_index[idx]])

    def world_batch(self, batch: int) -> tuple[Motion, torch.Tensor]:
        """Random train windows, rotated about z and mirrored left-right at random."""
        idx = torch.randint(0, len(self.train), (batch,), generator=self.gen)
        w = self.train.subset(idx)
        pts = self.points_of(self.train, idx)
        m = rotate_z(w.motion, torch.rand(len(idx), generator=self.gen) * 2 * math.pi)
        flip = torch.rand(len(idx), generator=self.gen) < self.mirror_prob
        if flip.any():
            mm, mp = mirror(m, pts)
            f4, f3 = flip[:, None, None, None], flip[:, None, None]
            m = Motion(torch.where(f4, mm.joints, m.joints),
                       torch.where(f4, mm.object_rotation, m.object_rotation),
                       torch.where(f3, mm.object_translation, m.object_translation))
            pts = torch.where(f3, mp, pts)
        return m, pts

    def canonical_batch(self, batch: int, points: int) -> tuple[Motion, torch.Tensor]:
        m, pts = self.world_batch(batch)
        return canonical_window(m), subsample_points(pts, points, self.gen)

    def canonical_val(self, points: int) -> tuple[Motion, torch.Tensor]:
        m = self.val.motion
        idx = torch.arange(len(self.val))
        pts = subsample_points(self.points_of(self.val, idx), points,
                               torch.Generator().manual_seed(0))
        return canonical_window(m), pts


class ResumableTrainer:
    """The loop both trainings share: seeded steps, evaluation every ``eval_every`` steps,
    ``run_dir/last.pt`` rewritten for resuming, the best model by ``score_key`` shipped.

    Subclasses set ``net``, ``net_config``, ``opt``, ``data``, ``cfg`` (with ``steps``,
    ``eval_every``, ``seed``), ``run_dir`` and ``ship``, and implement ``train_step`` and
    ``evaluate``; ``extra_state`` adds what their checkpoints need beyond the common part.
    """

    name = "model"
    score_key = ""
    net: torch.nn.Module
    net_config: Any
    opt: torch.optim.Optimizer
    data: TrainingData
    cfg: Any
    run_dir: Path
    ship: Path
    step: int = 0
    best: float = math.inf
    seconds: float = 0.0

    def train_step(self) -> float:
        raise NotImplementedError

    def evaluate(self) -> dict[str, float]:
        raise NotImplementedError

    def extra_state(self) -> dict:
        return {}

    def state(self) -> dict:
        return {"config": self.net_config.to_dict(), "model": self.net.state_dict(),
                "optimizer": self.opt.state_dict(), "step": self.step, "best": self.best,
                "history": self.history, "train_config": dataclasses.asdict(self.cfg),
                "split": self.data.split, "seed": self.cfg.seed, "git_commit": git_commit(),
                "rng": self.data.gen.get_state(), "train_seconds": self.seconds,
                "machine": f"{platform.machine()} {torch.get_num_threads()} threads CPU",
                "data": "OMOMO (InterAct processing), CC BY-NC-SA 4.0: research and "
                        "non-commercial use only; weights inherit that restriction",
                **self.extra_state()}

    def resume(self, path: Path) -> None:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        self.net.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.step, self.best, self.history = ck["step"], ck["best"], ck["history"]
        self.data.gen.set_state(ck["rng"])
        self.seconds = ck.get("train_seconds", 0.0)
        log.info("resumed at step %d (best val %s %.1f)", self.step, self.score_key, self.best)

    def run(self) -> None:
        self.history: list[dict] = getattr(self, "history", [])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        last = self.run_dir / "last.pt"
        if last.exists():
            self.resume(last)
        bar = tqdm(total=self.cfg.steps, initial=self.step, desc=self.name, mininterval=10)
        running = None
        while self.step < self.cfg.steps:
            t0 = time.perf_counter()
            loss = self.train_step()
            self.seconds += time.perf_counter() - t0
            running = loss if running is None else 0.98 * running + 0.02 * loss
            self.step += 1
            bar.update(1)
            if self.step % self.cfg.eval_every == 0 or self.step == self.cfg.steps:
                figures = self.evaluate()
                self.history.append({"step": self.step, "loss": running, **figures})
                log.info("step %d loss %.4f val %s", self.step, running,
                         {k: round(v, 1) for k, v in figures.items()})
                if figures[self.score_key] < self.best:
                    self.best = figures[self.score_key]
                    self.ship.parent.mkdir(parents=True, exist_ok=True)
                    ship = self.state()
                    ship.pop("optimizer")
                    ship.pop("rng")
                    ship["val_figures"] = figures
                    torch.save(ship, self.ship)
                    log.info("new best, shipped to %s", self.ship)
                torch.save(self.state(), last)
        bar.close()


class DiffusionTrainer(ResumableTrainer):
    name = "diffusion"
    score_key = "mpjpe_h"

    def __init__(self, data_root: Path, config_name: str, overrides: dict, cfg: TrainConfig,
                 run_dir: Path, ship: Path) -> None:
        self.cfg, self.run_dir, self.ship = cfg, run_dir, ship
        torch.manual_seed(cfg.seed)
        self.data = TrainingData(data_root, cfg.seed, cfg.mirror_prob)
        self.normalizer = Normalizer.fit(canonical_features(self.data.train.motion))
        self.net_config = dataclasses.replace(CONFIGS[config_name], **overrides)
        self.config_name = config_name
        self.net = InteractionDenoiser(self.net_config)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=cfg.lr,
                                     weight_decay=cfg.weight_decay)
        self.schedule = cosine(self.net_config.num_train_timesteps)
        self.step, self.best, self.history = 0, math.inf, []
        self.seconds = 0.0
        log.info("%.2fM parameters", sum(p.numel() for p in self.net.parameters()) / 1e6)

    def batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        m, pts = self.data.world_batch(self.cfg.batch)
        x0 = self.normalizer.normalize(canonical_features(m))
        return x0, subsample_points(pts, SHAPE_POINTS, self.data.gen)

    def lr_at(self, step: int) -> float:
        if step < self.cfg.warmup:
            return self.cfg.lr * (step + 1) / self.cfg.warmup
        p = (step - self.cfg.warmup) / max(1, self.cfg.steps - self.cfg.warmup)
        return self.cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(p, 1.0))))

    def train_step(self) -> float:
        self.net.train()
        x0, pts = self.batch()
        i = torch.randint(0, len(self.schedule), (x0.shape[0],), generator=self.data.gen)
        noise = torch.randn(x0.shape, generator=self.data.gen)
        x_t = self.schedule.q_sample(x0, i, noise).float()
        pred = self.net(x_t, self.schedule.timesteps[i], Condition(x0[:, :PAST], pts))
        loss = diffusion_loss(pred, x0, self.cfg)
        for g in self.opt.param_groups:
            g["lr"] = self.lr_at(self.step)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
        self.opt.step()
        return float(loss.detach())

    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        n = min(self.cfg.eval_windows, len(self.data.val))
        idx = torch.linspace(0, len(self.data.val) - 1, n).long()
        w = self.data.val.subset(idx)
        pts = self.data.points_of(self.data.val, idx)
        pred = Predictor(self.net, self.normalizer)
        r = pred.predict_window(w.motion.frame_slice(0, PAST), pts, steps=self.cfg.eval_steps,
                                ddim=True, generator=torch.Generator().manual_seed(0))
        m = metrics.window_metrics(metrics.Forecast(r.future, 1), w.motion.frame_slice(PAST),
                                   pts, CapsuleBody())
        return {k: float(m[k].mean()) for k in ("mpjpe_h", "trans_err", "rot_err")}

    def extra_state(self) -> dict:
        return {"config_name": self.config_name,
                "normalizer": {"mean": self.normalizer.mean, "std": self.normalizer.std}}


def _parse(value: str):
    for cast in (int, float):
        try:
            return cast(value)
        except ValueError:
            pass
    return value


def run_training(args) -> None:
    """Split ``KEY=VALUE`` overrides between the network config and the training config."""
    if args.what == "corrector":
        from model.nets.stgnn import CorrectorConfig
        from model.train_corrector import CorrectorTrainConfig, CorrectorTrainer

        net_o, train_o = _split_overrides(args.overrides, CorrectorConfig, CorrectorTrainConfig)
        ship = args.ship if args.ship != Path("checkpoints/diffusion.pt") else \
            Path("checkpoints/corrector.pt")
        CorrectorTrainer(args.data, CorrectorTrainConfig(**train_o), net_o,
                         args.run or Path("runs") / "corrector", ship).run()
        return
    net_over, train_over = _split_overrides(args.overrides, type(CONFIGS[args.config]),
                                            TrainConfig)
    cfg = TrainConfig(**train_over)
    run_dir = args.run or Path("runs") / f"diffusion-{args.config}"
    DiffusionTrainer(args.data, args.config, net_over, cfg, run_dir, args.ship).run()


def _split_overrides(items: list[str], net_cls, train_cls) -> tuple[dict, dict]:
    net_fields = {f.name for f in dataclasses.fields(net_cls)}
    train_fields = {f.name for f in dataclasses.fields(train_cls)}
    net_over, train_over = {}, {}
    for item in items:
        key, _, value = item.partition("=")
        if key in net_fields:
            net_over[key] = _parse(value)
        elif key in train_fields:
            train_over[key] = _parse(value)
        else:
            raise SystemExit(f"unknown override {key!r}")
    return net_over, train_over
