"""The skeleton dataset of Wan et al. (the paper's second dataset): ``.data`` pickles.

Each file holds ``[[joints (T, 63), contact (T+1,), object pose (T+1, 7), keypoints (T,12,3)]]``,
y-up, metres, 30 fps. The object pose of frame t places the frame-0 key points at frame t
(pose 0 is the identity), so the object's own frame is its placement in frame 0 and its
"shape" is the 12 key points of frame 0. The last pose and contact entries have no joints.

Its 21 joints are a Kinect-style skeleton, not SMPL's 22: the sequence keeps that layout
(``joint_layout = "skeleton21"``). ``to_smpl22`` maps the 15 joints that have an SMPL
counterpart and marks the other 7 SMPL joints missing (NaN and a mask); the shipped model is
trained on SMPL-layout data only and refuses a partial skeleton rather than guess the rest.
The pickle is the dataset's own format; load only files you trust.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch

from model.data import DataError
from model.hoi import FPS, JOINT, NUM_JOINTS, Sequence

LAYOUT = "skeleton21"
SKELETON_JOINTS: tuple[str, ...] = (
    "pelvis", "spine", "spine_chest", "neck", "head",
    "a_shoulder", "a_elbow", "a_wrist", "a_hand",
    "b_shoulder", "b_elbow", "b_wrist", "b_hand",
    "a_hip", "a_knee", "a_ankle",
    "b_hip", "b_knee", "b_ankle", "a_foot", "b_foot",
)
# Side "a" is the person's left, "b" the right: with a = left, (left hip - right hip) x up
# points where the feet point (checked on both sample sequences, mean cosine 0.98).
TO_SMPL: dict[str, str] = {
    "pelvis": "pelvis", "neck": "neck", "head": "head",
    "a_shoulder": "l_shoulder", "a_elbow": "l_elbow", "a_wrist": "l_wrist",
    "b_shoulder": "r_shoulder", "b_elbow": "r_elbow", "b_wrist": "r_wrist",
    "a_hip": "l_hip", "a_knee": "l_knee", "a_ankle": "l_ankle",
    "b_hip": "r_hip", "b_knee": "r_knee", "b_ankle": "r_ankle",
}
# y-up to z-up: a rotation of +90 degrees about x, (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def load_sequence(path: str | Path) -> Sequence:
    """Read one ``.data`` file into a z-up Sequence with the dataset's own 21-joint layout.

    ``extras["object_keypoints"]`` (T, 12, 3) holds the key points in the world; the
    object's own-frame key points are those of frame 0.
    """
    from scipy.spatial.transform import Rotation

    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)  # noqa: S301 - the dataset's own format
        joints, contact, pose, keypoints = (np.asarray(a, dtype=np.float64) for a in data[0])
    except Exception as e:
        raise DataError(f"{path.name}: not a skeleton-dataset pickle ({e})") from e
    t = joints.shape[0]
    if joints.shape != (t, 63) or contact.shape != (t + 1,) or pose.shape != (t + 1, 7) \
            or keypoints.shape != (t, 12, 3):
        raise DataError(
            f"{path.name}: expected joints (T, 63), contact (T+1,), pose (T+1, 7), key points "
            f"(T, 12, 3); got {joints.shape}, {contact.shape}, {pose.shape}, {keypoints.shape}")
    for name, a in (("joints", joints), ("pose", pose), ("keypoints", keypoints)):
        if not np.isfinite(a).all():
            raise DataError(f"{path.name}: non-finite values in {name}")
    c = Y_UP_TO_Z_UP
    rot = Rotation.from_matrix(c) * Rotation.from_quat(pose[:t, 3:]) * Rotation.from_matrix(c.T)
    return Sequence(
        joints=torch.from_numpy(joints.reshape(t, 21, 3) @ c.T).float(),
        object_rotation=torch.from_numpy(rot.as_quat()).float(),
        object_translation=torch.from_numpy(pose[:t, :3] @ c.T).float(),
        object_name=f"{path.stem}_object",
        contact=torch.from_numpy(contact[:t] > 0.5),
        name=path.stem,
        fps=FPS,
        joint_layout=LAYOUT,
        extras={"object_keypoints": torch.from_numpy(keypoints @ c.T).float()},
    )


def object_points(seq: Sequence) -> np.ndarray:
    """The (12, 3) key points in the object's own (frame-0, z-up) frame."""
    return seq.extras["object_keypoints"][0].numpy()


def to_smpl22(seq: Sequence) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, 22, 3) joints in SMPL order, NaN where SMPL has no counterpart, and the (22,) mask."""
    if seq.joint_layout != LAYOUT:
        raise DataError(f"{seq.name}: layout {seq.joint_layout}, expected {LAYOUT}")
    out = torch.full((len(seq), NUM_JOINTS, 3), float("nan"))
    mask = torch.zeros(NUM_JOINTS, dtype=torch.bool)
    for src, dst in TO_SMPL.items():
        out[:, JOINT[dst]] = seq.joints[:, SKELETON_JOINTS.index(src)]
        mask[JOINT[dst]] = True
    return out, mask
