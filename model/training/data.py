"""The training data of both models: a split's windows and object points, and augmented
batches of them (rotation about z, left-right mirroring, speed, noise on the past), and
optionally longer windows of several futures for rollout training."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import torch

from model.data import omomo
from model.data.windows import WindowSet, make_windows, mirror, rotate_z
from model.hoi import FUTURE, PAST, WINDOW, Motion, canonical_window, resample
from model.predictor import subsample_points

log = logging.getLogger(__name__)

MAX_SPEED = 1.25  # the fastest speed augmentation; train windows are this much longer
# The recipes' speed augmentation (the diffusion model's and the direct forecaster's):
# windows played 0.8x to 1.25x their recorded speed.
SPEED = (0.8, MAX_SPEED)


class TrainingData:
    """Windows of the named train (and optional val) sequences, with augmented batches.

    Args:
        split: {"train": names, "val": names}; an empty val list trains on everything.
        speed: (low, high) range of the speed augmentation; (1, 1) turns it off.
        past_noise: std (m) of Gaussian noise added to the past joints and object translation.
        rollout_windows: with 2 or more, ``world_batch(long=True)`` also gives windows of the
            past and that many futures (H + n F frames), for rollout training.
        lead: with more than 0, ``world_batch`` gives windows with this many frames
            before the past (``lead + H + F``), NaN where they fall before the recording's
            start, for a model with a longer past; every window's past and future are
            recorded frames.
    """

    def __init__(self, data_root: Path, split: dict[str, list[str]], seed: int,
                 mirror_prob: float = 0.5, speed: tuple[float, float] = (1.0, 1.0),
                 past_noise: float = 0.0, rollout_windows: int = 0, lead: int = 0) -> None:
        seqs = omomo.load_all(data_root / "omomo")
        known = {s.name for s in seqs}
        missing = (set(split["train"]) | set(split.get("val", []))) - known
        if missing:
            raise ValueError(f"sequences not in {data_root}: {sorted(missing)}")
        if set(split["train"]) & set(split.get("val", [])):
            raise ValueError("train and val share sequences")
        self.split = {"train": sorted(split["train"]), "val": sorted(split.get("val", []))}
        train = [s for s in seqs if s.name in self.split["train"]]
        val = [s for s in seqs if s.name in self.split["val"]]
        assert 1 / MAX_SPEED - 1e-6 <= speed[0] <= speed[1] <= MAX_SPEED, speed
        self.speed, self.past_noise = speed, past_noise
        self.train = make_windows(train, stride=1, length=self.span_of(WINDOW))
        self.long_frames = PAST + rollout_windows * FUTURE if rollout_windows > 1 else 0
        self.long = make_windows(train, stride=1, length=self.span_of(self.long_frames)) \
            if self.long_frames else None
        assert not (lead and rollout_windows), "rollout training with a lead: not built"
        self.lead = lead
        # The recorded frames before a window's past that the lead may need at the fastest
        # speed: the windows are cut that much earlier (NaN before the recording's start).
        early = self.span_of(lead + 1) - 1
        self.with_lead = make_windows(
            train, stride=1, length=self.span_of(lead + WINDOW) - early, lead=early) \
            if lead else None
        # Val windows carry the lead's frames before their past too (NaN before a start).
        self.val = make_windows(val, stride=5, lead=lead) if val else None
        self.points = omomo.load_all_object_points(data_root / "omomo")
        self.mirror_prob = mirror_prob
        self.gen = torch.Generator().manual_seed(seed)
        log.info("train %d windows (%d sequences), val %d windows (%d sequences)",
                 len(self.train), len(train), len(self.val) if self.val else 0, len(val))

    def span_of(self, frames: int) -> int:
        """The recorded frames a window of ``frames`` frames is cut from (longer with the
        speed augmentation, which may play it up to MAX_SPEED times faster)."""
        return math.ceil((frames - 1) * MAX_SPEED) + 1 if self.speed != (1.0, 1.0) else frames

    def points_of(self, w: WindowSet, idx: torch.Tensor) -> torch.Tensor:
        return torch.stack([self.points[w.object_names[int(i)]] for i in w.object_index[idx]])

    def train_windows(self) -> Motion:
        """Every train window at its recorded speed (B, H+F), for the normaliser's statistics."""
        return self.train.motion.frame_slice(0, WINDOW)

    def world_batch(self, batch: int, long: bool = False) -> tuple[Motion, torch.Tensor]:
        """Random train windows (B, H+F; ``long``: B, H + n F; with a lead: B, lead + H + F),
        at a random speed, rotated about z and mirrored left-right at random, with noise on
        the past."""
        m, pts, _ = self.named_batch(batch, long)
        return m, pts

    def named_batch(self, batch: int, long: bool = False
                    ) -> tuple[Motion, torch.Tensor, list[str]]:
        """``world_batch`` and the name of each window's sequence."""
        g = self.gen
        windows, frames = (self.long, self.long_frames) if long else (self.train, WINDOW)
        if self.with_lead is not None:
            windows, frames = self.with_lead, self.lead + WINDOW
        assert windows is not None, "no long windows: rollout_windows was not set"
        idx = torch.randint(0, len(windows), (batch,), generator=g)
        speed = None
        if self.speed != (1.0, 1.0):
            lo, hi = math.log(self.speed[0]), math.log(self.speed[1])
            speed = torch.exp(lo + (hi - lo) * torch.rand(batch, generator=g))
        if self.with_lead is not None:
            idx, speed = self.recorded_past(windows, idx, speed, batch)
        w = windows.subset(idx)
        pts = self.points_of(windows, idx)
        m = w.motion
        if speed is not None:
            m = resample(m, speed, frames)
        m = rotate_z(m, torch.rand(len(idx), generator=g) * 2 * math.pi)
        flip = torch.rand(len(idx), generator=g) < self.mirror_prob
        if flip.any():
            mm, mp = mirror(m, pts)
            f4, f3 = flip[:, None, None, None], flip[:, None, None]
            m = Motion(torch.where(f4, mm.joints, m.joints),
                       torch.where(f4, mm.object_rotation, m.object_rotation),
                       torch.where(f3, mm.object_translation, m.object_translation))
            pts = torch.where(f3, mp, pts)
        if self.past_noise > 0:
            joints, trans = m.joints.clone(), m.object_translation.clone()
            p = slice(self.lead, self.lead + PAST)
            joints[:, p] += self.past_noise * torch.randn(joints[:, p].shape, generator=g)
            trans[:, p] += self.past_noise * torch.randn(trans[:, p].shape, generator=g)
            m = Motion(joints, m.object_rotation, trans)
        names = [windows.sequence_names[int(i)] for i in windows.sequence_index[idx]]
        return m, pts, names

    def recorded_past(self, windows: WindowSet, idx: torch.Tensor, speed: torch.Tensor | None,
                      batch: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Of drawn windows with a lead (and their speeds), ``batch`` whose past and future
        are all recorded frames at their speed (a window cut before a recording's start
        begins in NaN frames), drawing more as needed."""
        g = self.gen
        keep_idx, keep_speed, have = [], [], 0
        while True:
            s = speed if speed is not None else torch.ones(len(idx))
            first = torch.floor(self.lead * s).long()  # the past's first recorded frame
            ok = torch.isfinite(windows.motion.object_translation[idx, first, 0])
            keep_idx.append(idx[ok])
            keep_speed.append(s[ok])
            have += int(ok.sum())
            if have >= batch:
                break
            idx = torch.randint(0, len(windows), (batch,), generator=g)
            if speed is not None:
                speed = speed[torch.randint(0, batch, (batch,), generator=g)]
        out = torch.cat(keep_idx)[:batch]
        return out, torch.cat(keep_speed)[:batch] if speed is not None else None

    def canonical_batch(self, batch: int, points: int) -> tuple[Motion, torch.Tensor]:
        m, pts = self.world_batch(batch)
        return canonical_window(m), subsample_points(pts, points, self.gen)

    def canonical_val(self, points: int) -> tuple[Motion, torch.Tensor]:
        assert self.val is not None, "no val sequences in this split"
        m = self.val.motion.frame_slice(self.lead)
        idx = torch.arange(len(self.val))
        pts = subsample_points(self.points_of(self.val, idx), points,
                               torch.Generator().manual_seed(0))
        return canonical_window(m), pts
