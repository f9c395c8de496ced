"""BEHAVE sequences: ``smpl_fit_all.npz`` + ``object_fit_all.npz`` (+ the object's ``.ply``).

BEHAVE stores SMPL-H parameters, not joint positions: ``poses`` (T, 156) axis-angle, of which
the first 66 are the root and the 21 body joints, ``betas`` (T, 10), ``trans`` (T, 3); the
object as ``angles`` (T, 3) axis-angle and ``trans`` (T, 3). Joint positions need the SMPL-H
model files, which are licensed separately: pass their path (a ``SMPLH_<GENDER>.pkl/.npz``
file or the folder holding it). The ``smplx`` package does the forward kinematics.

BEHAVE's world is its first camera's frame, y down; ``Y_DOWN_TO_Z_UP`` turns it z-up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.data import DataError
from model.hoi import FPS, Sequence

Y_DOWN_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _load_npz(path: Path, keys: dict[str, int]) -> dict[str, np.ndarray]:
    try:
        data = np.load(path, allow_pickle=False)
        arrays = {k: np.asarray(data[k], dtype=np.float64) for k in keys}
    except KeyError as e:
        raise DataError(f"{path.name}: missing array {e}") from e
    except Exception as e:
        raise DataError(f"{path.name}: not a readable .npz file ({e})") from e
    t = arrays[next(iter(keys))].shape[0]
    for k, width in keys.items():
        if arrays[k].shape != (t, width):
            raise DataError(f"{path.name}: {k} should be (T, {width}), got {arrays[k].shape}")
        if not np.isfinite(arrays[k]).all():
            raise DataError(f"{path.name}: non-finite values in {k}")
    return arrays


def load_sequence(
    sequence_dir: str | Path,
    smplh_model_path: str | Path | None,
    *,
    gender: str = "male",
    object_name: str | None = None,
) -> Sequence:
    """Read a BEHAVE sequence folder into a z-up Sequence of the 22 SMPL body joints.

    Args:
        sequence_dir: folder holding ``smpl_fit_all.npz`` and ``object_fit_all.npz``.
        smplh_model_path: SMPL-H model file or folder; required (BEHAVE has no joints).
        gender: which SMPL-H model when a folder is given.
        object_name: the object asset's name; defaults to the folder name's object part.
    Raises:
        DataError: without a model path, without ``smplx``, or on malformed files.
    """
    sequence_dir = Path(sequence_dir)
    if smplh_model_path is None or not Path(smplh_model_path).exists():
        raise DataError(
            "BEHAVE stores SMPL-H parameters, not joints: pass the path of the SMPL-H model "
            f"files (licensed separately, https://mano.is.tue.mpg.de); got {smplh_model_path!r}")
    try:
        import smplx
    except ImportError as e:
        raise DataError("reading BEHAVE needs the 'smplx' package: pip install '.[behave]'") from e
    human = _load_npz(sequence_dir / "smpl_fit_all.npz", {"poses": 156, "betas": 10, "trans": 3})
    obj = _load_npz(sequence_dir / "object_fit_all.npz", {"angles": 3, "trans": 3})
    t = human["poses"].shape[0]
    if obj["angles"].shape[0] != t:
        raise DataError(f"{sequence_dir.name}: {t} human frames but "
                        f"{obj['angles'].shape[0]} object frames")
    path = Path(smplh_model_path)
    ext = "npz" if path.suffix == ".npz" or any(path.glob("*.npz")) else "pkl"
    # Only the 22 body joints are used: skip smplx's vertex-picked extra keypoints (face,
    # feet, fingertips), whose vertex ids assume the full 6890-vertex template.
    no_extras = {"vertex_ids": {k: 0 for k in ("nose", "reye", "leye", "rear", "lear")},
                 "use_hands": False, "use_feet_keypoints": False}
    body = smplx.create(str(path), model_type="smplh", gender=gender, use_pca=False,
                        num_betas=10, batch_size=t, ext=ext, **no_extras)
    as_t = lambda a: torch.from_numpy(a).float()  # noqa: E731
    poses = human["poses"]
    with torch.no_grad():
        out = body(global_orient=as_t(poses[:, :3]), body_pose=as_t(poses[:, 3:66]),
                   left_hand_pose=as_t(poses[:, 66:111]), right_hand_pose=as_t(poses[:, 111:156]),
                   betas=as_t(human["betas"]), transl=as_t(human["trans"]))
    from scipy.spatial.transform import Rotation

    c = Y_DOWN_TO_Z_UP
    joints = out.joints[:, :22].double().numpy() @ c.T
    rot = Rotation.from_matrix(c) * Rotation.from_rotvec(obj["angles"])
    parts = sequence_dir.name.split("_")  # e.g. Date01_Sub01_boxlarge_hand
    name = object_name or (parts[2] if len(parts) >= 3 else sequence_dir.name)
    return Sequence(
        joints=torch.from_numpy(joints).float(),
        object_rotation=torch.from_numpy(rot.as_quat()).float(),
        object_translation=torch.from_numpy(obj["trans"] @ c.T).float(),
        object_name=name,
        name=sequence_dir.name,
        fps=FPS,
    )
