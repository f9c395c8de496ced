"""Pasts from the files people have, one function each; every one returns a ``Past``.

All return metres, z up, the 22 SMPL body joints (``forecast.JOINT_NAMES``), the object's
rotation as a quaternion x y z w and its translation, at 30 fps. ``start`` is the first frame
taken and ``frames`` how many (the shipped model reads the last 10 of what it is sent). A file
that is not what its reader expects raises ``PastError`` saying what is wrong.

- ``read_npz``: an ``.npz`` holding ``joints`` (H, 22, 3), ``object_rotation`` (H, 4) and
  ``object_translation`` (H, 3), already in the service's units and axes.
- ``read_omomo``: an InterAct / OMOMO ``.pt`` sequence (T, 591); its 52 bodies are mapped to
  the 22 joints. Read without torch.
- ``read_behave``: a BEHAVE sequence folder (``smpl_fit_all.npz``, ``object_fit_all.npz``)
  with the user's own SMPL-H model files; needs ``smplx`` and torch
  (``pip install 'interdiff-client[behave]'``).
- ``read_joints``: a plain (H, 22, 3) array (or ``.npy``) in a named axis convention, with the
  object's pose given beside it.
"""

from __future__ import annotations

import pickle
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np

from interdiff_client.forecast import NUM_JOINTS, PAST_FRAMES, Past, PastError

# Rotations from a file's axes to the service's z-up frame, by the file's up axis.
TO_Z_UP = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),   # y up, -z forward
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),  # y down (cameras)
}
OMOMO_COLUMNS = 591
# The 52 bodies of InterAct's humanoid.xml, in its order, and for each SMPL joint its body.
OMOMO_BODIES = (
    "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe",
    "Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist",
    *[f"L_{f}{i}" for f in ("Index", "Middle", "Pinky", "Ring", "Thumb") for i in (1, 2, 3)],
    "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist",
    *[f"R_{f}{i}" for f in ("Index", "Middle", "Pinky", "Ring", "Thumb") for i in (1, 2, 3)])
OMOMO_SMPL = tuple(OMOMO_BODIES.index(n) for n in (
    "Pelvis", "L_Hip", "R_Hip", "Torso", "L_Knee", "R_Knee", "Spine", "L_Ankle", "R_Ankle",
    "Chest", "L_Toe", "R_Toe", "Neck", "L_Thorax", "R_Thorax", "Head", "L_Shoulder",
    "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist"))


def _cut(past: Past, start: int, frames: int | None, what: str) -> Past:
    n = len(past)
    if start < 0 or start >= n:
        raise PastError(f"{what}: start {start} is outside its {n} frames")
    end = n if frames is None else start + frames
    if end > n:
        raise PastError(f"{what}: frames {start}..{end - 1} asked, it has {n}")
    return Past(past.joints[start:end], past.object_rotation[start:end],
                past.object_translation[start:end])


def read_npz(path: str | Path, start: int = 0, frames: int | None = None) -> Past:
    """An ``.npz`` with ``joints`` (H, 22, 3), ``object_rotation`` (H, 4, x y z w) and
    ``object_translation`` (H, 3): metres, z up. All H frames unless ``frames`` is given."""
    path = Path(path)
    keys = ("joints", "object_rotation", "object_translation")
    try:
        data = np.load(path, allow_pickle=False)
        missing = [k for k in keys if k not in data.files]
        if missing:
            raise PastError(f"{path.name}: missing array {missing[0]!r} (needs "
                            f"{', '.join(keys)}; it has {', '.join(data.files) or 'none'})")
        arrays = {k: data[k] for k in keys}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        if isinstance(e, PastError):
            raise
        raise PastError(f"{path.name}: not a readable .npz file ({e})") from None
    try:
        past = Past(**arrays)
    except PastError as e:
        raise PastError(f"{path.name}: {e}") from None
    return _cut(past, start, frames, path.name)


# ---- OMOMO .pt, without torch --------------------------------------------------------------

_DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
           "LongStorage": np.int64, "IntStorage": np.int32}


def _rebuild_tensor(storage, offset, size, stride, *_):
    item = storage.itemsize
    return np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size),
                                           strides=tuple(s * item for s in stride)).copy()


class _TensorUnpickler(pickle.Unpickler):
    """Reads what ``torch.save`` wrote for a plain tensor, and nothing else: only the names a
    tensor's pickle uses may be looked up, so a file cannot run code."""

    def __init__(self, file, archive: zipfile.ZipFile, prefix: str) -> None:
        super().__init__(file)
        self.archive, self.prefix = archive, prefix

    def find_class(self, module: str, name: str):
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_tensor"):
            return _rebuild_tensor
        if module == "torch" and name in _DTYPES:
            return name
        if module == "collections" and name == "OrderedDict":
            return OrderedDict
        raise pickle.UnpicklingError(f"{module}.{name} is not part of a tensor file")

    def persistent_load(self, pid):
        _, dtype, key, _location, _numel = pid
        raw = self.archive.read(f"{self.prefix}/data/{key}")
        return np.frombuffer(raw, dtype=_DTYPES[dtype])


def load_tensor_file(path: Path) -> np.ndarray:
    """The one tensor of a ``torch.save`` file as a numpy array (little-endian files)."""
    with zipfile.ZipFile(path) as z:
        pkl = next((n for n in z.namelist() if n.endswith("/data.pkl")), None)
        if pkl is None:
            raise ValueError("no data.pkl inside")
        prefix = pkl[: -len("/data.pkl")]
        order = f"{prefix}/byteorder"
        if order in z.namelist() and z.read(order).strip() != b"little":
            raise ValueError("big-endian tensor files are not supported")
        with z.open(pkl) as f:
            out = _TensorUnpickler(f, z, prefix).load()
    if not isinstance(out, np.ndarray):
        raise ValueError(f"expected one tensor, found {type(out).__name__}")
    return out


def read_omomo(path: str | Path, start: int = 0, frames: int | None = PAST_FRAMES) -> Past:
    """An InterAct / OMOMO sequence (``<subject>_<object>_<index>.pt``, one (T, 591) tensor;
    z up, metres, 30 fps): the 22 SMPL joints from its 52 bodies (columns 162:318), the
    object's position (318:321) and rotation (321:325, x y z w). ``frames`` from ``start``
    (all the rest with ``frames=None``)."""
    path = Path(path)
    try:
        x = load_tensor_file(path).astype(np.float64)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, pickle.UnpicklingError,
            EOFError) as e:
        raise PastError(f"{path.name}: not a readable torch tensor file ({e})") from None
    if x.ndim != 2 or x.shape[1] != OMOMO_COLUMNS:
        raise PastError(f"{path.name}: expected shape (T, {OMOMO_COLUMNS}), got {x.shape}")
    bodies = x[:, 162:318].reshape(-1, 52, 3)
    try:
        past = Past(bodies[:, list(OMOMO_SMPL)], x[:, 321:325], x[:, 318:321])
    except PastError as e:
        raise PastError(f"{path.name}: {e}") from None
    return _cut(past, start, frames, path.name)


# ---- plain arrays and BEHAVE ---------------------------------------------------------------

def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of x y z w quaternions (..., 4)."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz],
                    -1)


def _matrix_quat(m: np.ndarray) -> np.ndarray:
    """A proper rotation matrix (3, 3) -> quaternion x y z w (for the fixed axis changes)."""
    w = np.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    if w > 1e-6:
        return np.array([(m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w),
                         (m[1, 0] - m[0, 1]) / (4 * w), w])
    i = int(np.argmax(np.diag(m)))  # a half turn: the axis is the largest diagonal
    axis = np.sqrt(np.clip((np.diag(m) + 1) / 2, 0, None))
    j, k = (i + 1) % 3, (i + 2) % 3
    axis[j] = np.copysign(axis[j], m[i, j] + m[j, i])
    axis[k] = np.copysign(axis[k], m[i, k] + m[k, i])
    return np.array([*axis, 0.0])


def rotvec_quat(v: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3) -> quaternions x y z w (..., 4)."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    small = angle < 1e-12
    axis = np.where(small, 0.0, v / np.where(small, 1.0, angle))
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], -1)


def to_z_up(up: str, joints: np.ndarray, rotation: np.ndarray, translation: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, object quaternions and translations from a frame with ``up`` ("z", "y" or
    "-y") up into the service's z-up frame."""
    if up not in TO_Z_UP:
        raise PastError(f"up: expected one of {sorted(TO_Z_UP)}, got {up!r}")
    c = TO_Z_UP[up]
    q = np.broadcast_to(_matrix_quat(c), np.shape(rotation))
    return joints @ c.T, _quat_mul(q, rotation), translation @ c.T


def read_joints(joints: np.ndarray | str | Path, object_rotation, object_translation,
                up: str = "z", units: str = "m") -> Past:
    """A plain (H, 22, 3) joint array (SMPL joint order) or its ``.npy`` file, with the
    object's pose beside it: ``object_rotation`` (H, 4) quaternions x y z w and
    ``object_translation`` (H, 3), in the same axes and units as the joints.

    Args:
        up: the array's up axis: "z" (the service's), "y" (y up, the usual graphics and
            AMASS-export convention) or "-y" (y down, camera frames such as BEHAVE's).
        units: "m", "cm" or "mm" for the joints and translations.
    """
    if isinstance(joints, (str, Path)):
        try:
            joints = np.load(joints, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise PastError(f"{Path(joints).name}: not a readable .npy file ({e})") from None
    scale = {"m": 1.0, "cm": 0.01, "mm": 0.001}.get(units)
    if scale is None:
        raise PastError(f"units: expected 'm', 'cm' or 'mm', got {units!r}")
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (NUM_JOINTS, 3):
        raise PastError(f"joints: expected H x {NUM_JOINTS} x 3, got {j.shape}")
    r = np.asarray(object_rotation, dtype=np.float64)
    t = np.asarray(object_translation, dtype=np.float64)
    if r.shape != (len(j), 4):
        raise PastError(f"object_rotation: expected {len(j)} x 4, got {r.shape}")
    if t.shape != (len(j), 3):
        raise PastError(f"object_translation: expected {len(j)} x 3, got {t.shape}")
    return Past(*to_z_up(up, j * scale, r, t * scale))


def _behave_npz(path: Path, widths: dict[str, int]) -> dict[str, np.ndarray]:
    try:
        data = np.load(path, allow_pickle=False)
        missing = [k for k in widths if k not in data.files]
        if missing:
            raise PastError(f"{path.name}: missing array {missing[0]!r}")
        out = {k: np.asarray(data[k], dtype=np.float64) for k in widths}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        if isinstance(e, PastError):
            raise
        raise PastError(f"{path.name}: not a readable .npz file ({e})") from None
    for k, w in widths.items():
        if out[k].ndim != 2 or out[k].shape[1] != w:
            raise PastError(f"{path.name}: {k} should be (T, {w}), got {out[k].shape}")
    return out


def read_behave(sequence_dir: str | Path, smplh_model_path: str | Path, start: int = 0,
                frames: int | None = PAST_FRAMES, gender: str = "male") -> Past:
    """A BEHAVE sequence folder: ``smpl_fit_all.npz`` (SMPL-H ``poses`` (T, 156), ``betas``,
    ``trans``) and ``object_fit_all.npz`` (``angles`` axis-angle, ``trans``), in BEHAVE's
    camera frame (y down), turned z up. The joints need the SMPL-H model files, which are
    licensed separately (https://mano.is.tue.mpg.de): ``smplh_model_path`` is a
    ``SMPLH_<GENDER>`` ``.pkl`` / ``.npz`` file or the folder holding it."""
    seq = Path(sequence_dir)
    model = Path(smplh_model_path) if smplh_model_path else None
    if model is None or not model.exists():
        raise PastError("BEHAVE stores SMPL-H parameters, not joints: give the path of your "
                        f"SMPL-H model files (got {smplh_model_path!r})")
    try:
        import smplx
        import torch
    except ImportError:
        raise PastError("reading BEHAVE needs smplx and torch: "
                        "pip install 'interdiff-client[behave]'") from None
    human = _behave_npz(seq / "smpl_fit_all.npz", {"poses": 156, "betas": 10, "trans": 3})
    obj = _behave_npz(seq / "object_fit_all.npz", {"angles": 3, "trans": 3})
    t = len(human["poses"])
    if len(obj["angles"]) != t:
        raise PastError(f"{seq.name}: {t} human frames but {len(obj['angles'])} object frames")
    ext = "npz" if model.suffix == ".npz" or any(model.glob("*.npz")) else "pkl"
    # Only the 22 body joints are read: no vertex-picked extra keypoints.
    body = smplx.create(str(model), model_type="smplh", gender=gender, use_pca=False,
                        num_betas=10, batch_size=t, ext=ext, use_hands=False,
                        use_feet_keypoints=False,
                        vertex_ids={k: 0 for k in ("nose", "reye", "leye", "rear", "lear")})
    p = torch.from_numpy(human["poses"]).float()
    with torch.no_grad():
        out = body(global_orient=p[:, :3], body_pose=p[:, 3:66], left_hand_pose=p[:, 66:111],
                   right_hand_pose=p[:, 111:156],
                   betas=torch.from_numpy(human["betas"]).float(),
                   transl=torch.from_numpy(human["trans"]).float())
    joints = out.joints[:, :NUM_JOINTS].double().numpy()
    past = Past(*to_z_up("-y", joints, rotvec_quat(obj["angles"]), obj["trans"]))
    return _cut(past, start, frames, seq.name)
