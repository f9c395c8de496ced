"""The resumable training loop both models share, with an exponential moving average.

Seeded and resumable: ``run_dir/last.pt`` holds the model, its EMA, the optimiser, the step
and the RNG state, rewritten every ``eval_every`` steps (and at the end). The EMA weights are
what is evaluated and what is shipped (OMOMO's and CHOIS's trainers sample from an EMA too).
No checkpoint is picked by a val figure: the run ships its final EMA weights to ``ship``
after the configured number of steps (fixed by cross-validation), with its config, data split,
seed, git commit, training cost and the figures of its last evaluation (when the split has
val sequences) inside.
"""

from __future__ import annotations

import dataclasses
import logging
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import torch
from torch.optim.swa_utils import AveragedModel
from tqdm import tqdm

from model.training.data import TrainingData

log = logging.getLogger(__name__)

DATA_LICENCE = ("OMOMO (InterAct processing), CC BY-NC-SA 4.0: research and non-commercial "
                "use only; weights inherit that restriction")


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def ema_model(net: torch.nn.Module, decay: float) -> AveragedModel:
    """An EMA of ``net``'s weights; the decay ramps up as min(decay, (1 + n) / (10 + n)) so
    early averages are not dominated by the random initialisation."""

    def avg(averaged: torch.Tensor, current: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        d = min(decay, (1 + float(n)) / (10 + float(n)))
        return averaged * d + current * (1 - d)

    return AveragedModel(net, avg_fn=avg, use_buffers=True)


class ResumableTrainer:
    """Seeded steps, an EMA, evaluation every ``eval_every`` steps, resume from ``last.pt``.

    Subclasses set ``net``, ``net_config``, ``opt``, ``data``, ``cfg`` (with ``steps``,
    ``eval_every``, ``seed``, ``ema_decay``), ``run_dir`` and ``ship``, and implement
    ``train_step`` and ``evaluate`` (which reads ``self.ema.module``); ``extra_state`` adds
    what their checkpoints need beyond the common part.
    """

    name = "model"
    net: torch.nn.Module
    net_config: Any
    opt: torch.optim.Optimizer
    data: TrainingData
    cfg: Any
    run_dir: Path
    ship: Path
    step: int = 0
    seconds: float = 0.0
    # Stored in the checkpoint as they are: e.g. the cross-validated figures of the recipe.
    annotations: dict = {}

    def setup_ema(self) -> None:
        self.ema = ema_model(self.net, self.cfg.ema_decay)

    @property
    def eval_net(self) -> torch.nn.Module:
        """The weights that are evaluated and shipped: the EMA's."""
        return self.ema.module

    def train_step(self) -> float:
        raise NotImplementedError

    def evaluate(self) -> dict[str, float]:
        raise NotImplementedError

    def extra_state(self) -> dict:
        return {}

    def state(self) -> dict:
        return {"config": self.net_config.to_dict(), "model": self.eval_net.state_dict(),
                "raw_model": self.net.state_dict(), "ema": self.ema.state_dict(),
                "optimizer": self.opt.state_dict(), "step": self.step,
                "history": self.history, "train_config": dataclasses.asdict(self.cfg),
                "split": self.data.split, "seed": self.cfg.seed, "git_commit": self.commit,
                "rng": self.data.gen.get_state(), "torch_rng": torch.get_rng_state(),
                "train_seconds": self.seconds,
                "machine": f"{platform.machine()} {torch.get_num_threads()} threads CPU",
                "data": DATA_LICENCE, **self.annotations, **self.extra_state()}

    def resume(self, path: Path) -> None:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        self.net.load_state_dict(ck["raw_model"])
        self.ema.load_state_dict(ck["ema"])
        self.opt.load_state_dict(ck["optimizer"])
        self.step, self.history = ck["step"], ck["history"]
        self.data.gen.set_state(ck["rng"])
        torch.set_rng_state(ck["torch_rng"])
        self.seconds = ck.get("train_seconds", 0.0)
        log.info("resumed at step %d", self.step)

    def run(self) -> None:
        self.commit = git_commit()  # the code this run started from
        self.history: list[dict] = getattr(self, "history", [])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        last = self.run_dir / "last.pt"
        if last.exists():
            self.resume(last)
        bar = tqdm(total=self.cfg.steps, initial=self.step, desc=self.name, mininterval=10)
        running, figures = None, {}
        while self.step < self.cfg.steps:
            t0 = time.perf_counter()
            loss = self.train_step()
            self.ema.update_parameters(self.net)
            self.seconds += time.perf_counter() - t0
            running = loss if running is None else 0.98 * running + 0.02 * loss
            self.step += 1
            bar.update(1)
            if self.step % self.cfg.eval_every == 0 or self.step == self.cfg.steps:
                figures = self.evaluate() if self.data.val is not None else {}
                self.history.append({"step": self.step, "loss": running, **figures})
                log.info("step %d loss %.4f val %s", self.step, running,
                         {k: round(v, 1) for k, v in figures.items()})
                torch.save(self.state(), last)
        bar.close()
        self.save_ship(figures or (self.history[-1] if self.history else {}))

    def save_ship(self, figures: dict) -> None:
        ship = self.state()
        for k in ("optimizer", "rng", "torch_rng", "raw_model", "ema"):
            ship.pop(k)
        ship["val_figures"] = {k: v for k, v in figures.items() if k not in ("step", "loss")}
        self.ship.parent.mkdir(parents=True, exist_ok=True)
        torch.save(ship, self.ship)
        log.info("shipped the EMA weights of step %d to %s", self.step, self.ship)
