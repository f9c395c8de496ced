"""Object assets: a registered mesh or point cloud, its content id and derived geometry.

The object's frame is the frame of the uploaded coordinates: nothing is re-centred or
rescaled, since callers' object poses refer to that frame. From an asset we derive, by a
deterministic procedure of version ``DERIVATION_VERSION``:

* ``SurfacePoints``: P points on the surface (area-uniform on a mesh; a seeded resample of a
  point cloud), the shape condition of the model and the contact test.
* ``SDFGrid``: signed distance on a regular grid over the padded bounds, queried by batched
  trilinear interpolation in torch (the penetration test).

How the sign is decided. Unsigned distance is exact up to the surface sampling (a KD-tree
over dense surface samples). The inside is found without assuming a watertight mesh: the
grid cells within about one cell of the surface form a shell; cells that the shell encloses
(not reachable from the grid border, a 3D flood fill) are inside. Holes wider than a cell let
the fill leak: such an open object has no enclosed interior and counts as a thin shell. On
the shell itself, a mesh decides the sign by the face normal of the nearest surface sample;
a point cloud has no normals, so its shell cells are outside (distance >= 0) and only the
enclosed interior is negative. The shell is widened by the mean spacing of the surface
samples, so that a sparse but complete scan still encloses its interior.
"""

from __future__ import annotations

import hashlib
import io
import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from model import binary, mesh_files

log = logging.getLogger(__name__)

DERIVATION_VERSION = 1
MAX_COORDINATE_M = 1000.0  # object coordinates, metres
MIN_EXTENT_M = 1e-3  # an object smaller than this in every direction is degenerate
MIN_AREA_M2 = 1e-8
MESH_TYPES = ("obj", "ply", "glb", "stl")
DEFAULT_POINTS = 2048
DEFAULT_SDF_RESOLUTION = 64


class ObjectError(ValueError):
    """An object that cannot be registered: unreadable, empty, degenerate, out of range or
    too large. ``field`` names the part of the upload at fault (``points``, ``file``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


@dataclass(frozen=True)
class ObjectAsset:
    """A registered object: a mesh (vertices + faces) or a bare point cloud (faces None)."""

    object_id: str
    name: str
    vertices: np.ndarray  # (V, 3) float32, the object's own frame
    faces: np.ndarray | None  # (F, 3) int64, or None for a point cloud

    @property
    def kind(self) -> str:
        return "points" if self.faces is None else "mesh"

    @staticmethod
    def from_points(points: np.ndarray, name: str = "") -> ObjectAsset:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 4:
            raise ObjectError("points", f"expected (P >= 4, 3), got {pts.shape}")
        pts32 = _in_range("points", pts)
        return ObjectAsset(content_id(pts32, None), name, pts32, None)

    @staticmethod
    def from_mesh(mesh: trimesh.Trimesh, name: str = "", field: str = "mesh") -> ObjectAsset:
        v = _in_range(field, np.asarray(mesh.vertices, dtype=np.float64))
        f = np.asarray(mesh.faces, dtype=np.int64)
        if len(v) < 3 or len(f) < 1:
            raise ObjectError(field, f"{len(v)} vertices and {len(f)} faces, too few")
        if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
            raise ObjectError(field, f"faces must be triangles indexing the {len(v)} "
                              "vertices")
        if not trimesh.Trimesh(v, f, process=False).area > MIN_AREA_M2:
            raise ObjectError(field, "the mesh has no surface area (degenerate triangles)")
        return ObjectAsset(content_id(v, f), name, v, f)

    @staticmethod
    def from_mesh_bytes(data: bytes, file_type: str, name: str = "",
                        max_vertices: int | None = None) -> ObjectAsset:
        """Parse an OBJ, PLY, GLB or STL upload (scenes are merged into one mesh).

        The file's own counts (vertices, faces, GLB nodes and primitives) are checked against
        the limits before parsing; a parse failure names the format, not the parser's text.
        """
        file_type = file_type.lower().lstrip(".")
        if file_type not in MESH_TYPES:
            raise ObjectError("file", f"type {file_type!r} not one of {', '.join(MESH_TYPES)}")
        refused = None if max_vertices is None else mesh_files.refusal(data, file_type,
                                                                        max_vertices)
        if refused is not None:
            raise ObjectError("file", refused)
        try:
            mesh = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh",
                                process=False)
        except Exception as e:
            log.info("unreadable %s upload: %s: %s", file_type, type(e).__name__, e)
            raise ObjectError("file", f"not a readable {file_type.upper()} mesh") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ObjectError("file", f"no triangles found in the {file_type.upper()} file")
        if max_vertices is not None and len(mesh.vertices) > max_vertices:
            raise ObjectError("file", f"{len(mesh.vertices)} vertices, limit {max_vertices}")
        return ObjectAsset.from_mesh(mesh, name, field="file")

    @staticmethod
    def from_file(path: str | Path, name: str | None = None) -> ObjectAsset:
        path = Path(path)
        if path.suffix == ".npy":
            return ObjectAsset.from_points(np.load(path), name or path.parent.name)
        return ObjectAsset.from_mesh_bytes(path.read_bytes(), path.suffix, name or path.stem)

    def trimesh(self) -> trimesh.Trimesh:
        assert self.faces is not None, "a point cloud has no mesh"
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def bounds(self) -> np.ndarray:
        """(2, 3) min and max corner."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    def to_bytes(self) -> bytes:
        arrays = {"vertices": self.vertices}
        if self.faces is not None:
            arrays["faces"] = self.faces
        return binary.pack(arrays, {"kind": "object_asset", "id": self.object_id,
                                    "name": self.name})

    @staticmethod
    def from_bytes(data: bytes) -> ObjectAsset:
        arrays, meta = binary.unpack(data)
        if meta.get("kind") != "object_asset":
            raise binary.FormatError(f"not an object asset: {meta.get('kind')}")
        return ObjectAsset(meta["id"], meta["name"], arrays["vertices"], arrays.get("faces"))


def _in_range(field: str, xyz: np.ndarray) -> np.ndarray:
    """(N, 3) coordinates as float32, each within MAX_COORDINATE_M, with some extent."""
    if not np.isfinite(xyz).all():
        raise ObjectError(field, "non-finite coordinates")
    if np.abs(xyz).max(initial=0.0) > MAX_COORDINATE_M:
        raise ObjectError(field, f"coordinates beyond +-{MAX_COORDINATE_M:g} m (metres, the "
                          "object's own frame)")
    if len(xyz) and float(np.ptp(xyz, axis=0).max()) < MIN_EXTENT_M:
        raise ObjectError(field, f"all points within {MIN_EXTENT_M * 1000:g} mm of each "
                          "other: the object has no extent")
    return xyz.astype(np.float32)


OBJECT_ID_PATTERN = r"^obj_[0-9a-f]{24}$"  # every id content_id makes


def content_id(vertices: np.ndarray, faces: np.ndarray | None) -> str:
    """A content-derived id: the same geometry gives the same id anywhere."""
    h = hashlib.sha256(b"mesh" if faces is not None else b"points")
    h.update(np.ascontiguousarray(vertices, dtype="<f4").tobytes())
    if faces is not None:
        h.update(np.ascontiguousarray(faces, dtype="<i8").tobytes())
    return "obj_" + h.hexdigest()[:24]


def _seed_of(object_id: str) -> int:
    return int(hashlib.sha256(object_id.encode()).hexdigest()[:8], 16)


@dataclass(frozen=True)
class SurfacePoints:
    object_id: str
    points: np.ndarray  # (P, 3) float32, object frame

    def to_bytes(self) -> bytes:
        return binary.pack({"points": self.points},
                           {"kind": "surface_points", "id": self.object_id,
                            "derivation": DERIVATION_VERSION})

    @staticmethod
    def from_bytes(data: bytes) -> SurfacePoints:
        arrays, meta = binary.unpack(data)
        _check(meta, "surface_points")
        return SurfacePoints(meta["id"], arrays["points"])


@dataclass(frozen=True)
class SDFGrid:
    """Signed distance sampled at the nodes of a regular grid spanning [lo, hi]."""

    object_id: str
    values: np.ndarray  # (R, R, R) float32, indexed [ix, iy, iz]
    lo: np.ndarray  # (3,)
    hi: np.ndarray  # (3,)

    @property
    def resolution(self) -> int:
        return int(self.values.shape[0])

    @property
    def cell(self) -> float:
        return float(np.max((self.hi - self.lo) / (self.resolution - 1)))

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """Trilinear signed distance at (..., 3) object-frame points -> (...).

        Outside the grid, the distance to the grid box is added to the value at the nearest
        grid point, so far points stay positive. Differentiable in the points.
        """
        lo = torch.as_tensor(self.lo, dtype=points.dtype, device=points.device)
        hi = torch.as_tensor(self.hi, dtype=points.dtype, device=points.device)
        clamped = torch.minimum(torch.maximum(points, lo), hi)
        outside = (points - clamped).norm(dim=-1)
        grid = torch.as_tensor(self.values, dtype=points.dtype, device=points.device)
        grid = grid.permute(2, 1, 0)[None, None]  # (1, 1, Z, Y, X) for grid_sample
        uvw = 2 * (clamped - lo) / (hi - lo) - 1
        flat = uvw.reshape(1, -1, 1, 1, 3)
        v = torch.nn.functional.grid_sample(grid, flat, mode="bilinear", align_corners=True)
        return v.reshape(points.shape[:-1]) + outside

    @cached_property
    def negative_box(self) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """The object-frame box (lo, hi) outside which ``query`` reads nothing below zero,
        and whether it lies inside the grid's border; None when no node is below zero.

        A trilinear value is a weighted mean of its cell's eight nodes, so it is negative
        only in a cell with a negative node: the box spans the negative nodes widened by one
        cell. A point beyond the grid reads its nearest grid point's value plus a positive
        distance, so it is negative only if that grid point lies in the box."""
        neg = np.argwhere(self.values < 0)
        if not len(neg):
            return None
        top = self.resolution - 1
        first, last = neg.min(0) - 1, neg.max(0) + 1
        step = (self.hi - self.lo).astype(np.float64) / top
        # A thousandth of a cell more on each side: a point on the box's face by rounding.
        lo = self.lo + (np.maximum(first, 0) - 1e-3) * step
        hi = self.lo + (np.minimum(last, top) + 1e-3) * step
        return lo, hi, bool((first > 0).all() and (last < top).all())

    def query_inside(self, points: torch.Tensor) -> torch.Tensor:
        """``query``'s value where it is below zero, 0 elsewhere (...): what the inside
        measures read (the depth and whether a point is inside), equal to
        ``query(points).clamp(max=0)`` but read from the grid only at the points in
        ``negative_box`` (in a body's surface near an object, a few in a hundred)."""
        out = points.new_zeros(points.shape[:-1])
        box = self.negative_box
        if box is None:
            return out
        lo, hi = (torch.as_tensor(x, dtype=points.dtype, device=points.device)
                  for x in (self.lo, self.hi))
        blo, bhi = (torch.as_tensor(x, dtype=points.dtype, device=points.device)
                    for x in box[:2])
        clamped = torch.minimum(torch.maximum(points, lo), hi)  # where ``query`` reads
        maybe = ((clamped >= blo) & (clamped <= bhi)).all(-1).nonzero(as_tuple=True)
        if not maybe[0].numel():
            return out
        return out.index_put(maybe, self.query(points[maybe]).clamp(max=0))

    def to_bytes(self) -> bytes:
        return binary.pack({"values": self.values, "lo": self.lo, "hi": self.hi},
                           {"kind": "sdf_grid", "id": self.object_id,
                            "derivation": DERIVATION_VERSION})

    @staticmethod
    def from_bytes(data: bytes) -> SDFGrid:
        arrays, meta = binary.unpack(data)
        _check(meta, "sdf_grid")
        return SDFGrid(meta["id"], arrays["values"], arrays["lo"], arrays["hi"])


def _surface_distance(samples: np.ndarray, nodes: np.ndarray, resolution: int, lo: np.ndarray,
                      hi: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each grid node to the nearest surface sample, and that sample's index.

    Exact (to the sampling) within 4 cells of the surface; farther nodes, where a KD-tree
    query is slow, take the nearest near node's distance plus the way there (an upper bound
    that is tight away from the surface and never affects the sign).
    """
    near_band = 4 * cell
    dist, nearest = cKDTree(samples).query(nodes, distance_upper_bound=near_band, workers=-1)
    far = ~np.isfinite(dist)
    if far.any():
        shape = (resolution,) * 3
        spacing = (hi - lo) / (resolution - 1)
        gap, idx = ndimage.distance_transform_edt(far.reshape(shape), sampling=spacing,
                                                  return_indices=True)
        flat = np.ravel_multi_index(tuple(idx.reshape(3, -1)), shape)
        dist = np.where(far, gap.reshape(-1) + dist[flat].clip(max=near_band), dist)
        nearest = np.where(far, nearest[flat], nearest)
    return dist, nearest


def _check(meta: dict, kind: str) -> None:
    if meta.get("kind") != kind:
        raise binary.FormatError(f"expected {kind}, got {meta.get('kind')}")
    if meta.get("derivation") != DERIVATION_VERSION:
        raise binary.FormatError(
            f"derivation version {meta.get('derivation')}, expected {DERIVATION_VERSION}")


def surface_points(asset: ObjectAsset, count: int = DEFAULT_POINTS) -> SurfacePoints:
    """P surface points, deterministic for the asset: area-uniform on a mesh."""
    seed = _seed_of(asset.object_id)
    if asset.faces is not None:
        pts, _ = trimesh.sample.sample_surface(asset.trimesh(), count, seed=seed)
    else:
        rng = np.random.default_rng(seed)
        n = len(asset.vertices)
        idx = rng.permutation(n)[:count] if n >= count else np.concatenate(
            [np.arange(n), rng.integers(0, n, count - n)])
        pts = asset.vertices[np.sort(idx)]
    return SurfacePoints(asset.object_id, np.asarray(pts, dtype=np.float32))


def sdf_grid(asset: ObjectAsset, resolution: int = DEFAULT_SDF_RESOLUTION,
             dense_samples: int = 100_000) -> SDFGrid:
    """Signed distance on a resolution^3 grid over the padded bounds (see module doc)."""
    b = asset.bounds().astype(np.float64)
    pad = 0.1 * float(np.max(b[1] - b[0])) + 0.02
    lo, hi = b[0] - pad, b[1] + pad
    axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    cell = float(np.max((hi - lo) / (resolution - 1)))
    if asset.faces is not None:
        mesh = asset.trimesh()
        samples, face_idx = trimesh.sample.sample_surface(
            mesh, dense_samples, seed=_seed_of(asset.object_id))
        samples = np.concatenate([samples, mesh.vertices])
        normals = np.concatenate([mesh.face_normals[face_idx], mesh.vertex_normals])
    else:
        samples, normals = asset.vertices.astype(np.float64), None
    # The shell must close between grid nodes and between surface samples alike.
    spacing = float(np.mean(cKDTree(samples).query(samples, k=2)[0][:, 1]))
    shell_width = 0.9 * cell + spacing
    dist, nearest = _surface_distance(samples, nodes, resolution, lo, hi, cell)
    shell = (dist < shell_width).reshape((resolution,) * 3)
    interior = ndimage.binary_fill_holes(shell) & ~shell
    sign = np.where(interior.reshape(-1), -1.0, 1.0)
    if normals is not None:
        on_shell = shell.reshape(-1)
        facing = np.einsum("ij,ij->i", nodes[on_shell] - samples[nearest[on_shell]],
                           normals[nearest[on_shell]])
        sign[on_shell] = np.where(facing < 0, -1.0, 1.0)
    values = (sign * dist).reshape((resolution,) * 3).astype(np.float32)
    return SDFGrid(asset.object_id, values, lo.astype(np.float32), hi.astype(np.float32))
