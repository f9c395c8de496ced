"""OMOMO motions as processed by InterAct: one float32 tensor (T, 591) per sequence.

Column layout (see ``shared/data/README.md``): 162:318 the global positions of the 52 bodies
of ``humanoid.xml``; 318:321 object position; 321:325 object quaternion x y z w; 330 object
contact; 331:383 per-body contact in {-1, 0, 1}.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.data import DataError
from model.hoi import FPS, Sequence
from model.objects import ObjectAsset, SDFGrid, sdf_grid

COLUMNS = 591
BODY_NAMES: tuple[str, ...] = (
    "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe",
    "Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist",
    *[f"L_{f}{i}" for f in ("Index", "Middle", "Pinky", "Ring", "Thumb") for i in (1, 2, 3)],
    "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist",
    *[f"R_{f}{i}" for f in ("Index", "Middle", "Pinky", "Ring", "Thumb") for i in (1, 2, 3)],
)
assert len(BODY_NAMES) == 52
# For each SMPL body joint (model.hoi.SMPL_JOINTS order), its body in the 52.
SMPL_FROM_BODY: tuple[int, ...] = tuple(BODY_NAMES.index(n) for n in (
    "Pelvis", "L_Hip", "R_Hip", "Torso", "L_Knee", "R_Knee", "Spine", "L_Ankle", "R_Ankle",
    "Chest", "L_Toe", "R_Toe", "Neck", "L_Thorax", "R_Thorax", "Head", "L_Shoulder",
    "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist",
))
LEFT_HAND = tuple(range(BODY_NAMES.index("L_Wrist"), BODY_NAMES.index("R_Thorax")))
RIGHT_HAND = tuple(range(BODY_NAMES.index("R_Wrist"), 52))


def object_name_of(path: Path) -> str:
    """``sub2_largetable_003.pt`` -> ``largetable``."""
    parts = path.stem.split("_")
    if len(parts) < 3:
        raise DataError(f"{path.name}: expected <subject>_<object>_<index>.pt")
    return "_".join(parts[1:-1])


def load_sequence(path: str | Path) -> Sequence:
    """Read one InterAct OMOMO ``.pt`` file.

    Returns a Sequence with the 22 SMPL body joints, the object pose, the object contact flag
    and, in ``extras["joint_contact"]`` (T, 22), per-joint contact (wrists include fingers).
    Raises DataError on a file that is unreadable, of the wrong shape or not finite.
    """
    path = Path(path)
    try:
        x = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise DataError(f"{path.name}: not a readable torch tensor file ({e})") from e
    if not isinstance(x, torch.Tensor):
        raise DataError(f"{path.name}: expected a tensor, got {type(x).__name__}")
    x = x.detach().float()
    if x.ndim != 2 or x.shape[1] != COLUMNS:
        raise DataError(f"{path.name}: expected shape (T, {COLUMNS}), got {tuple(x.shape)}")
    if x.shape[0] < 2:
        raise DataError(f"{path.name}: {x.shape[0]} frames, need at least 2")
    used = torch.cat([x[:, 162:325], x[:, 330:383]], 1)
    if not torch.isfinite(used).all():
        bad = int((~torch.isfinite(used)).any(1).nonzero()[0])
        raise DataError(f"{path.name}: non-finite values (first at frame {bad})")
    bodies = x[:, 162:318].reshape(-1, 52, 3)
    body_contact = x[:, 331:383] > 0.5
    joint_contact = body_contact[:, list(SMPL_FROM_BODY)].clone()
    joint_contact[:, -2] |= body_contact[:, list(LEFT_HAND)].any(1)
    joint_contact[:, -1] |= body_contact[:, list(RIGHT_HAND)].any(1)
    return Sequence(
        joints=bodies[:, list(SMPL_FROM_BODY)].contiguous(),
        object_rotation=x[:, 321:325].contiguous(),
        object_translation=x[:, 318:321].contiguous(),
        object_name=object_name_of(path),
        contact=x[:, 330] > 0.5,
        name=path.stem,
        fps=FPS,
        extras={"joint_contact": joint_contact},
    )


def load_object_points(root: str | Path, name: str) -> np.ndarray:
    """The (340, 3) surface points of an OMOMO object, in the object's own frame."""
    path = Path(root) / "objects" / name / "sample_points.npy"
    pts = np.load(path)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise DataError(f"{path}: expected finite (P, 3) points, got {pts.shape}")
    return pts.astype(np.float32)


def load_all_object_points(root: str | Path) -> dict[str, torch.Tensor]:
    """Every object's surface points under ``root/objects``, by name."""
    names = sorted(p.name for p in (Path(root) / "objects").iterdir() if p.is_dir())
    return {n: torch.from_numpy(load_object_points(root, n)) for n in names}


def object_mesh_path(root: str | Path, name: str) -> Path | None:
    p = Path(root) / "objects" / name / f"{name}.obj"
    return p if p.exists() else None


def object_sdfs(root: str | Path, resolution: int) -> dict[str, SDFGrid]:
    """Every object's SDF grid, by name, derived as the service derives a registered
    object's: from its mesh, or, for an object that has only surface points, from them (as
    for a registered point cloud)."""
    out = {}
    for name in sorted(p.name for p in (Path(root) / "objects").iterdir() if p.is_dir()):
        mesh = object_mesh_path(root, name)
        asset = ObjectAsset.from_file(mesh) if mesh is not None else \
            ObjectAsset.from_points(load_object_points(root, name), name)
        out[name] = sdf_grid(asset, resolution)
    return out


def load_all(root: str | Path) -> list[Sequence]:
    """Every sequence under ``root/sequences``, sorted by name."""
    files = sorted((Path(root) / "sequences").glob("*.pt"))
    return [load_sequence(f) for f in files]
