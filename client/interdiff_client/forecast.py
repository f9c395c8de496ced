"""What goes in and comes out, as numpy arrays: a ``Past``, the ``Window`` a stream yields,
the whole ``Forecast``.

Units and axes are the service's: metres, z up (the floor at z = 0), 30 frames per second,
the 22 SMPL body joints in ``JOINT_NAMES`` order, the object's pose as a quaternion
(x, y, z, w) and a translation of its own frame in the world. Shape letters: S samples,
F future frames, H past frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

FPS = 30
PAST_FRAMES = 10  # the shipped model reads the last 10 frames of a past (limits.context_frames)
JOINT_NAMES = ("pelvis", "l_hip", "r_hip", "spine1", "l_knee", "r_knee", "spine2", "l_ankle",
               "r_ankle", "spine3", "l_foot", "r_foot", "neck", "l_collar", "r_collar", "head",
               "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist")
NUM_JOINTS = len(JOINT_NAMES)
# Joint index pairs drawn as bones (the SMPL kinematic tree).
BONES = ((0, 1), (0, 2), (0, 3), (1, 4), (2, 5), (3, 6), (4, 7), (5, 8), (6, 9), (7, 10),
         (8, 11), (9, 12), (9, 13), (9, 14), (12, 15), (13, 16), (14, 17), (16, 18), (17, 19),
         (18, 20), (19, 21))


class PastError(ValueError):
    """A past (or a file read as one) that is not what the service takes; says what is
    wrong."""


@dataclass(frozen=True)
class Past:
    """H >= 10 observed frames (the shipped model reads the last 10).

    Attributes:
        joints: (H, 22, 3) joint positions, metres, z up.
        object_rotation: (H, 4) quaternions x y z w.
        object_translation: (H, 3) object positions, metres.
    """

    joints: np.ndarray
    object_rotation: np.ndarray
    object_translation: np.ndarray

    def __post_init__(self) -> None:
        j = np.asarray(self.joints, dtype=np.float64)
        r = np.asarray(self.object_rotation, dtype=np.float64)
        t = np.asarray(self.object_translation, dtype=np.float64)
        for name, a, tail in (("joints", j, (NUM_JOINTS, 3)), ("object_rotation", r, (4,)),
                              ("object_translation", t, (3,))):
            if a.ndim != 1 + len(tail) or a.shape[1:] != tail:
                want = " x ".join(("H", *map(str, tail)))
                raise PastError(f"{name}: expected {want}, got {' x '.join(map(str, a.shape))}")
            if not np.isfinite(a).all():
                raise PastError(f"{name}: holds NaN or infinite values")
        if not len(j) == len(r) == len(t):
            raise PastError(f"joints, object_rotation and object_translation have "
                            f"{len(j)}, {len(r)} and {len(t)} frames: they must agree")
        if len(j) < PAST_FRAMES:
            raise PastError(f"joints: {len(j)} frames; the service needs at least "
                            f"{PAST_FRAMES}")
        object.__setattr__(self, "joints", j)
        object.__setattr__(self, "object_rotation", r)
        object.__setattr__(self, "object_translation", t)

    def __len__(self) -> int:
        return len(self.joints)

    def last(self, frames: int = PAST_FRAMES) -> Past:
        return Past(self.joints[-frames:], self.object_rotation[-frames:],
                    self.object_translation[-frames:])

    def to_json(self) -> dict[str, list]:
        return {"joints": self.joints.tolist(), "object_rotation": self.object_rotation.tolist(),
                "object_translation": self.object_translation.tolist()}


def _frames_arrays(frames: list[list[dict]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[sample][frame] JSON frames -> (S, F, 22, 3), (S, F, 4), (S, F, 3)."""
    j = np.array([[f["joints"] for f in s] for s in frames], dtype=np.float64)
    r = np.array([[f["object_rotation"] for f in s] for s in frames], dtype=np.float64)
    t = np.array([[f["object_translation"] for f in s] for s in frames], dtype=np.float64)
    s, n = len(frames), len(frames[0]) if frames else 0
    return j.reshape(s, n, NUM_JOINTS, 3), r.reshape(s, n, 4), t.reshape(s, n, 3)


@dataclass(frozen=True)
class Window:
    """One rollout window as it arrives: its frames of every sample and its diagnostics.

    Attributes:
        index: the window's number (0, 1, ...).
        first_frame: where its first frame sits in the whole forecast.
        joints: (S, n, 22, 3); object_rotation: (S, n, 4); object_translation: (S, n, 3).
        diagnostics: the service's per-window diagnostics (``corrected_steps``,
            ``reference``, ``compute_seconds``, ``plausibility`` [sample], ...).
    """

    index: int
    first_frame: int
    joints: np.ndarray
    object_rotation: np.ndarray
    object_translation: np.ndarray
    diagnostics: dict[str, Any]

    @property
    def frames(self) -> int:
        return int(self.joints.shape[1])

    @staticmethod
    def from_json(msg: dict) -> Window:
        j, r, t = _frames_arrays(msg["frames"])
        return Window(int(msg["index"]), int(msg["first_frame"]), j, r, t, msg["diagnostics"])


@dataclass(frozen=True)
class Forecast:
    """The whole forecast.

    Attributes:
        joints: (S, F, 22, 3); object_rotation: (S, F, 4); object_translation: (S, F, 3).
        windows: each window's diagnostics, in order.
        summary: the service's summary (``seed``, ``samples``, ``consensus_sample``,
            ``correction_mode``, ``model``, ...).
        past: the past it continues, when known (exports draw it in grey).
        object_id: the registered object it moves.
    """

    joints: np.ndarray
    object_rotation: np.ndarray
    object_translation: np.ndarray
    windows: list[dict[str, Any]]
    summary: dict[str, Any]
    past: Past | None = None
    object_id: str = ""

    @property
    def samples(self) -> int:
        return int(self.joints.shape[0])

    @property
    def frames(self) -> int:
        return int(self.joints.shape[1])

    @property
    def consensus(self) -> int:
        """The index of the sample the service marks as the consensus (the medoid)."""
        return int(self.summary.get("consensus_sample", 0))

    def sample(self, s: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One sample's (F, 22, 3), (F, 4), (F, 3); the consensus sample by default."""
        s = self.consensus if s is None else s
        return self.joints[s], self.object_rotation[s], self.object_translation[s]

    @staticmethod
    def from_windows(windows: list[Window], summary: dict, past: Past | None = None,
                     object_id: str = "") -> Forecast:
        if not windows:
            raise ValueError("a forecast needs at least one window")
        return Forecast(np.concatenate([w.joints for w in windows], 1),
                        np.concatenate([w.object_rotation for w in windows], 1),
                        np.concatenate([w.object_translation for w in windows], 1),
                        [w.diagnostics for w in windows], summary, past,
                        object_id or summary.get("object_id", ""))

    @staticmethod
    def from_json(body: dict, past: Past | None = None) -> Forecast:
        j, r, t = _frames_arrays(body["frames"])
        return Forecast(j, r, t, body["windows"], body["summary"], past,
                        body["summary"].get("object_id", ""))

    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` (arrays, and the windows and summary as JSON text)."""
        import json

        arrays: dict[str, Any] = {"joints": self.joints, "object_rotation": self.object_rotation,
                                  "object_translation": self.object_translation,
                                  "windows": np.array(json.dumps(self.windows)),
                                  "summary": np.array(json.dumps(self.summary)),
                                  "object_id": np.array(self.object_id)}
        if self.past is not None:
            arrays.update(past_joints=self.past.joints,
                          past_object_rotation=self.past.object_rotation,
                          past_object_translation=self.past.object_translation)
        path = Path(path)
        np.savez_compressed(path, **arrays)
        return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")

    @staticmethod
    def load(path: str | Path) -> Forecast:
        import json

        try:
            d = np.load(path, allow_pickle=False)
            past = None
            if "past_joints" in d:
                past = Past(d["past_joints"], d["past_object_rotation"],
                            d["past_object_translation"])
            return Forecast(d["joints"], d["object_rotation"], d["object_translation"],
                            json.loads(str(d["windows"])), json.loads(str(d["summary"])), past,
                            str(d["object_id"]))
        except KeyError as e:
            raise ValueError(f"{path}: not a forecast file (missing {e})") from None
