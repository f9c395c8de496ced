"""Compiled loops (numba) for the capsule body's geometry where no gradient is needed.

The torch formulas in ``model.body`` run a few hundred small operations a call; on the CPU a
served correction's 35 frames x 67 markers x 24 capsules cost far less than the operations'
own overhead (``docs/profile.md``, sections 16 and 17). These loops compute the same
quantities in one pass each. ``CapsuleBody.markers``, ``capsule_sdf``, ``capsule_sdf_below``
(and ``..._and_capsule``: which capsule decides each distance), ``marker_object_distance``
and guidance's searches (``guidance._hand_gap``'s nearest pair, ``guidance.push_out``'s
damped Gauss-Newton steps) use them when they may (``applies``: CPU float tensors that need
no gradient, and the loops not turned off by ``enable``); below a ceiling (what the gate, the
contact tests and the diagnostics ask for) they skip whatever lies beyond it from the sphere
bounding a frame's points. Guidance's energy, which is differentiated, keeps the torch
formulas. ``INTERDIFF_GEOMETRY_KERNELS=false`` serves the torch
formulas.
The two agree to float32 rounding (``tests/test_body.py``): these loops measure each capsule
exactly, where the torch code ranks the capsules by dot products first and measures the best
two exactly.

numba compiles each loop at its first call (1-3 s; cached on disk in ``__pycache__`` or
``NUMBA_CACHE_DIR``); the service calls ``warm`` as it loads, before readiness.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
import torch

_ENABLED = True


def enable(on: bool) -> None:
    """Use the loops where they apply (the default) or always the torch formulas."""
    global _ENABLED
    _ENABLED = on


def applies(*tensors: torch.Tensor) -> bool:
    """Whether the loops may stand in for torch: enabled, and every tensor a CPU float32 or
    float64 tensor that autograd will not track."""
    if not _ENABLED:
        return False
    grad = torch.is_grad_enabled()
    return all(t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
               and not (grad and t.requires_grad) for t in tensors)


def _rows(x: torch.Tensor, lead: tuple[int, ...], shape: tuple[int, ...], dtype: torch.dtype
          ) -> np.ndarray:
    """x broadcast to (*lead, *shape), as a contiguous (L, *shape) array of that float type."""
    return x.detach().to(dtype).expand(*lead, *shape).reshape(-1, *shape).contiguous().numpy()


# The loops' constants, passed in the inputs' float type so that float32 stays float32 (the
# torch formulas' own rounding): 0, 1/2, 1, the clamps of |b - a|^2, of the directions' and
# of the normals' lengths, infinity, and the margin (m) by which a capsule or a point must lie
# beyond a ceiling to be skipped (far above float32's rounding of a body's distances).
_CONSTANTS = (0.0, 0.5, 1.0, 1e-12, 1e-6, 1e-9, np.inf, 1e-5)


@numba.njit(cache=True, nogil=True)
def _segments(a, b, r, f, k, seg, c):  # pragma: no cover - compiled
    """Frame f's capsule k into seg[k] (9,): start, axis b - a, |axis|^2 (clamped), and the
    centre's reach (half the segment plus the radius), which bounds it from below."""
    for i in range(3):
        seg[k, i] = a[f, k, i]
        seg[k, 3 + i] = b[f, k, i] - a[f, k, i]
    sq = seg[k, 3] * seg[k, 3] + seg[k, 4] * seg[k, 4] + seg[k, 5] * seg[k, 5]
    seg[k, 6] = max(sq, c[3])
    seg[k, 7] = c[1] * np.sqrt(sq) + r[f, k]
    seg[k, 8] = r[f, k]


@numba.njit(cache=True, nogil=True)
def _nearest(px, py, pz, seg, first, c, below):  # pragma: no cover - compiled
    """The union of the capsules in seg at a point, where it is below ``below`` (inf:
    anywhere): its signed distance, the offset from the deciding capsule's segment to the
    point and that capsule's index in seg (the first measured of several at the same
    distance); ``below``, no offset and ``first`` where no capsule comes that near. Capsule
    ``first`` is measured first; a capsule whose bounding sphere lies beyond the best so far
    (at first ``below``) is skipped."""
    best = below
    ox = oy = oz = c[0]
    which = first
    n = seg.shape[0]
    for j in range(n + 1):
        k = first if j == 0 else j - 1
        if j > 0 and k == first:
            continue
        apx, apy, apz = px - seg[k, 0], py - seg[k, 1], pz - seg[k, 2]
        abx, aby, abz = seg[k, 3], seg[k, 4], seg[k, 5]
        # The centre's distance less the reach bounds this capsule's distance from below.
        cx, cy, cz = apx - c[1] * abx, apy - c[1] * aby, apz - c[1] * abz
        bound = best + seg[k, 7]
        if bound > c[0] and cx * cx + cy * cy + cz * cz >= bound * bound:
            continue
        t = min(max((apx * abx + apy * aby + apz * abz) / seg[k, 6], c[0]), c[2])
        fx, fy, fz = apx - t * abx, apy - t * aby, apz - t * abz
        d = np.sqrt(fx * fx + fy * fy + fz * fz) - seg[k, 8]
        if d < best:
            best, ox, oy, oz, which = d, fx, fy, fz, k
    return best, ox, oy, oz, which


@numba.njit(cache=True, nogil=True)
def _place(a, b, r, cos, sin, bone, s, local, moved, c, out):  # pragma: no cover - compiled
    """Markers of L frames into out (L, M, 3): capsules a, b (L, K, 3), r (L, K); the
    heading's cos, sin (L,); each marker's bone, place along it and body-frame direction;
    the constants c (``_CONSTANTS``)."""
    seg = np.empty((a.shape[1], 9), dtype=a.dtype)
    for f in range(a.shape[0]):
        for k in range(a.shape[1]):
            _segments(a, b, r, f, k, seg, c)
        for i in range(bone.shape[0]):
            k = bone[i]
            # The direction in the world: forward (cos, sin, 0), left (-sin, cos, 0), up.
            dx = local[i, 0] * cos[f] - local[i, 1] * sin[f]
            dy = local[i, 0] * sin[f] + local[i, 1] * cos[f]
            dz = local[i, 2]
            abx, aby, abz = seg[k, 3], seg[k, 4], seg[k, 5]
            n = max(np.sqrt(abx * abx + aby * aby + abz * abz), c[4])
            ux, uy, uz = abx / n, aby / n, abz / n
            if s[i] > c[2]:  # an end cap: beyond the segment's end, along the bone
                wx, wy, wz = ux, uy, uz
            else:
                dot = dx * ux + dy * uy + dz * uz
                wx, wy, wz = dx - dot * ux, dy - dot * uy, dz - dot * uz
                n = max(np.sqrt(wx * wx + wy * wy + wz * wz), c[4])
                wx, wy, wz = wx / n, wy / n, wz / n
            along = min(s[i], c[2])
            px = seg[k, 0] + along * abx + r[f, k] * wx
            py = seg[k, 1] + along * aby + r[f, k] * wy
            pz = seg[k, 2] + along * abz + r[f, k] * wz
            # Inside a neighbouring capsule: onto its surface along its normal, and once more
            # if that moved it by more than ``moved`` (as ``CapsuleBody.markers``).
            for _ in range(2):
                depth, ox, oy, oz, _ = _nearest(px, py, pz, seg, k, c, c[6])
                if depth >= c[0]:
                    break
                n = max(np.sqrt(ox * ox + oy * oy + oz * oz), c[5])
                px, py, pz = px - depth * (ox / n), py - depth * (oy / n), pz - depth * (oz / n)
                if depth >= -moved:
                    break
            out[f, i, 0], out[f, i, 1], out[f, i, 2] = px, py, pz


def place_markers(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, yaw: torch.Tensor,
                  bone: torch.Tensor, s: torch.Tensor, local: torch.Tensor, moved: float
                  ) -> torch.Tensor:
    """``CapsuleBody.markers`` as one loop: capsules a, b (..., K, 3), r (..., K), the
    heading (...,), the markers' bones (M,), places (M,) and directions (M, 3) ->
    (..., M, 3)."""
    lead, k, dtype = a.shape[:-2], a.shape[-2], a.dtype
    rad = _rows(r, lead, (k,), dtype)
    out = np.empty((rad.shape[0], bone.shape[0], 3), dtype=rad.dtype)
    c = np.array(_CONSTANTS, dtype=rad.dtype)
    _place(_rows(a, lead, (k, 3), dtype), _rows(b, lead, (k, 3), dtype), rad,
           _rows(yaw.cos(), lead, (), dtype), _rows(yaw.sin(), lead, (), dtype),
           bone.numpy().astype(np.int64), s.to(dtype).numpy(), local.to(dtype).numpy(),
           c[0] + moved, c, out)
    return torch.from_numpy(out).reshape(*lead, bone.shape[0], 3)


@numba.njit(cache=True, nogil=True)
def _sphere(p, f):  # pragma: no cover - compiled
    """Frame f's points p (L, N, 3): the centre of their bounding box and the radius of the
    sphere about it that holds them all."""
    lo_x = hi_x = p[f, 0, 0]
    lo_y = hi_y = p[f, 0, 1]
    lo_z = hi_z = p[f, 0, 2]
    for i in range(1, p.shape[1]):
        lo_x, hi_x = min(lo_x, p[f, i, 0]), max(hi_x, p[f, i, 0])
        lo_y, hi_y = min(lo_y, p[f, i, 1]), max(hi_y, p[f, i, 1])
        lo_z, hi_z = min(lo_z, p[f, i, 2]), max(hi_z, p[f, i, 2])
    cx, cy, cz = (lo_x + hi_x) / 2, (lo_y + hi_y) / 2, (lo_z + hi_z) / 2
    far = 0.0
    for i in range(p.shape[1]):
        dx, dy, dz = p[f, i, 0] - cx, p[f, i, 1] - cy, p[f, i, 2] - cz
        far = max(far, dx * dx + dy * dy + dz * dz)
    return cx, cy, cz, np.sqrt(far)


@numba.njit(cache=True, nogil=True)
def _near(seg, near, pick, points, f, ceiling, c):  # pragma: no cover - compiled
    """Into near, the capsules of seg that come within ``ceiling`` of the sphere bounding
    frame f's points (L, N, 3), and into pick their indices in seg; returns how many."""
    cx, cy, cz, reach = _sphere(points, f)
    n = 0
    for k in range(seg.shape[0]):
        if _nearest(cx, cy, cz, seg[k:k + 1], 0, c, c[6])[0] - reach < ceiling + c[7]:
            near[n] = seg[k]
            pick[n] = k
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _union_sdf(a, b, r, points, ceiling, c, out, which):  # pragma: no cover - compiled
    """out (L, N): the union of frame l's capsules (a, b (L, K, 3), r (L, K)) at its points
    (L, N, 3), each capsule measured exactly (the bounding spheres skip the far ones), values
    above ``ceiling`` read as it; which (L, N): the index of the capsule that decides each (0
    where none comes below the ceiling). Below an infinite ceiling, a capsule that lies
    farther than the ceiling from the sphere bounding the frame's points is not measured: it
    cannot decide a value below it."""
    seg = np.empty((a.shape[1], 9), dtype=a.dtype)
    near = np.empty((a.shape[1], 9), dtype=a.dtype)
    pick = np.arange(a.shape[1])
    for f in range(a.shape[0]):
        for k in range(a.shape[1]):
            _segments(a, b, r, f, k, seg, c)
        use = seg
        if ceiling < c[6]:
            use = near[:_near(seg, near, pick, points, f, ceiling, c)]
        for i in range(points.shape[1]):
            if use.shape[0] == 0:
                out[f, i], which[f, i] = ceiling, 0
            else:
                d, _, _, _, k = _nearest(points[f, i, 0], points[f, i, 1], points[f, i, 2],
                                         use, 0, c, ceiling)
                out[f, i], which[f, i] = min(d, ceiling), pick[k] if d < ceiling else 0


@numba.njit(cache=True, nogil=True)
def _nearest_point(x, y, ceiling, c, out):  # pragma: no cover - compiled
    """out (L, M): each point of x (L, M, 3)'s distance to the nearest of y (L, P, 3), values
    above ``ceiling`` read as it (a point farther than it from the sphere bounding y's points
    is not measured against them)."""
    for f in range(x.shape[0]):
        pruned = ceiling < c[6]
        if pruned:
            cx, cy, cz, reach = _sphere(y, f)
        for i in range(x.shape[1]):
            if pruned:
                dx, dy, dz = x[f, i, 0] - cx, x[f, i, 1] - cy, x[f, i, 2] - cz
                if np.sqrt(dx * dx + dy * dy + dz * dz) - reach >= ceiling + c[7]:
                    out[f, i] = ceiling
                    continue
            best = c[6]
            for j in range(y.shape[1]):
                dx, dy, dz = x[f, i, 0] - y[f, j, 0], x[f, i, 1] - y[f, j, 1], \
                    x[f, i, 2] - y[f, j, 2]
                best = min(best, dx * dx + dy * dy + dz * dz)
            out[f, i] = min(np.sqrt(best), ceiling)


def union_sdf(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, points: torch.Tensor,
              ceiling: float = math.inf) -> torch.Tensor:
    """``model.body.capsule_sdf`` as one loop: capsules a, b (..., K, 3), r (..., K), points
    (..., N, 3) -> (..., N); with a ``ceiling`` (m), ``capsule_sdf_below``: min(SDF, ceiling),
    only the capsules that come that near each set of points measured."""
    return union_sdf_and_capsule(a, b, r, points, ceiling)[0]


def union_sdf_and_capsule(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor,
                          points: torch.Tensor, ceiling: float = math.inf
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """``union_sdf``'s values (..., N) and the index (..., N) into the K capsules of the one
    that decides each (0 where the value is the ceiling): ``capsule_sdf_below_and_capsule``."""
    lead = torch.broadcast_shapes(a.shape[:-2], points.shape[:-2])
    k, n, dtype = a.shape[-2], points.shape[-2], points.dtype
    pts = _rows(points, lead, (n, 3), dtype)
    out = np.empty(pts.shape[:2], dtype=pts.dtype)
    which = np.empty(pts.shape[:2], dtype=np.int64)
    c = np.array(_CONSTANTS, dtype=pts.dtype)
    _union_sdf(_rows(a, lead, (k, 3), dtype), _rows(b, lead, (k, 3), dtype),
               _rows(r, lead, (k,), dtype), pts, c[0] + ceiling, c, out, which)
    return torch.from_numpy(out).reshape(*lead, n), torch.from_numpy(which).reshape(*lead, n)


def nearest_point_distance(x: torch.Tensor, y: torch.Tensor, ceiling: float = math.inf
                           ) -> torch.Tensor:
    """Each point of x (..., M, 3)'s distance to the nearest point of y (..., P, 3) ->
    (..., M): ``torch.cdist(x, y).amin(-1)`` as one loop; with a ``ceiling`` (m), that
    clipped from above (``.clamp(max=ceiling)``), the points of x farther than it from y's
    bounding sphere not measured."""
    lead = torch.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    m, p = x.shape[-2], y.shape[-2]
    dtype = torch.promote_types(x.dtype, y.dtype)
    xs, ys = _rows(x, lead, (m, 3), dtype), _rows(y, lead, (p, 3), dtype)
    out = np.empty(xs.shape[:2], dtype=xs.dtype)
    c = np.array(_CONSTANTS, dtype=xs.dtype)
    _nearest_point(xs, ys, c[0] + ceiling, c, out)
    return torch.from_numpy(out).reshape(*lead, m)



@numba.njit(cache=True, nogil=True)
def _nearest_pair(x, y, out, which):  # pragma: no cover - compiled
    """out (L,): the least distance between a point of x (L, M, 3) and one of y (L, P, 3);
    which (L,): that pair's index m * P + p, the first in that order of several as near."""
    for f in range(x.shape[0]):
        best, at = np.inf, 0
        for i in range(x.shape[1]):
            for j in range(y.shape[1]):
                dx, dy, dz = x[f, i, 0] - y[f, j, 0], x[f, i, 1] - y[f, j, 1], \
                    x[f, i, 2] - y[f, j, 2]
                d = dx * dx + dy * dy + dz * dz
                if d < best:
                    best, at = d, i * y.shape[1] + j
        out[f], which[f] = np.sqrt(best), at


def nearest_pair(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest pair of points between x (..., M, 3) and y (..., P, 3): its distance (...)
    and its index (...) into the M x P flattened, as ``torch.cdist(x, y).flatten(-2).min(-1)``
    gives them (measured directly, not by cdist's expansion)."""
    lead = torch.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    m, p = x.shape[-2], y.shape[-2]
    dtype = torch.promote_types(x.dtype, y.dtype)
    xs, ys = _rows(x, lead, (m, 3), dtype), _rows(y, lead, (p, 3), dtype)
    out = np.empty(xs.shape[0], dtype=xs.dtype)
    which = np.empty(xs.shape[0], dtype=np.int64)
    _nearest_pair(xs, ys, out, which)
    return torch.from_numpy(out).reshape(lead), torch.from_numpy(which).reshape(lead)

@numba.njit(cache=True, nogil=True)
def _push_out(a, b, r, rot, trans, points, margin, iterations, c, out):  # pragma: no cover
    """out (L, 3): frame l's object translation after up to ``iterations`` damped
    Gauss-Newton steps that carry its points (L, P, 3, in the object's frame; rotation rot
    (L, 3, 3), translation trans (L, 3)) out of its capsules to ``margin``, as
    ``model.guidance.push_out`` does; returns whether any frame moved. The 3 x 3 systems are
    solved in float64 (Cramer's rule); the step is taken in the inputs' float type."""
    seg = np.empty((a.shape[1], 9), dtype=a.dtype)
    near = np.empty((a.shape[1], 9), dtype=a.dtype)
    world = np.empty((1, points.shape[1], 3), dtype=a.dtype)
    pick = np.empty(a.shape[1], dtype=np.int64)
    step = np.empty(3, dtype=a.dtype)
    moved = False
    for f in range(a.shape[0]):
        for k in range(a.shape[1]):
            _segments(a, b, r, f, k, seg, c)
        tx, ty, tz = trans[f, 0], trans[f, 1], trans[f, 2]
        for _ in range(iterations):
            for i in range(points.shape[1]):
                px, py, pz = points[f, i, 0], points[f, i, 1], points[f, i, 2]
                world[0, i, 0] = rot[f, 0, 0] * px + rot[f, 0, 1] * py + rot[f, 0, 2] * pz + tx
                world[0, i, 1] = rot[f, 1, 0] * px + rot[f, 1, 1] * py + rot[f, 1, 2] * pz + ty
                world[0, i, 2] = rot[f, 2, 0] * px + rot[f, 2, 1] * py + rot[f, 2, 2] * pz + tz
            n = _near(seg, near, pick, world, 0, margin, c)
            if n == 0:
                break
            # J^T J and J^T r over the points nearer than the margin, each along its normal.
            xx = xy = xz = yy = yz = zz = gx = gy = gz = most = 0.0
            for i in range(points.shape[1]):
                d, ox, oy, oz, _ = _nearest(world[0, i, 0], world[0, i, 1], world[0, i, 2],
                                            near[:n], 0, c, margin)
                short = margin - d
                if not short > c[0]:
                    continue
                length = max(np.sqrt(ox * ox + oy * oy + oz * oz), c[5])
                nx, ny, nz = ox / length, oy / length, oz / length
                xx += nx * nx
                xy += nx * ny
                xz += nx * nz
                yy += ny * ny
                yz += ny * nz
                zz += nz * nz
                gx += short * nx
                gy += short * ny
                gz += short * nz
                most = max(most, short)
            if most == 0.0:
                break
            damp = 1e-2 * (xx + yy + zz) / 3 + 1e-6
            xx, yy, zz = xx + damp, yy + damp, zz + damp
            det = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz)
            sx = (gx * (yy * zz - yz * yz) - xy * (gy * zz - yz * gz)
                  + xz * (gy * yz - yy * gz)) / det
            sy = (xx * (gy * zz - yz * gz) - gx * (xy * zz - yz * xz)
                  + xz * (xy * gz - gy * xz)) / det
            sz = (xx * (yy * gz - gy * yz) - xy * (xy * gz - gy * xz)
                  + gx * (xy * yz - yy * xz)) / det
            # No step longer than the deepest point's shortfall.
            scale = min(most / max(np.sqrt(sx * sx + sy * sy + sz * sz), 1e-12), 1.0)
            step[0], step[1], step[2] = sx * scale, sy * scale, sz * scale  # to the float type
            tx, ty, tz = tx + step[0], ty + step[1], tz + step[2]
            moved = True
        out[f, 0], out[f, 1], out[f, 2] = tx, ty, tz
    return moved


def push_out(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, rotation: torch.Tensor,
             translation: torch.Tensor, points: torch.Tensor, margin: float, iterations: int
             ) -> torch.Tensor | None:
    """``model.guidance.push_out``'s translations as one loop: capsules a, b (..., K, 3), r
    (..., K), the object's pose (..., 3, 3), (..., 3) and its points (..., P, 3) -> the new
    translations (..., 3), or None where no frame moved."""
    lead = torch.broadcast_shapes(a.shape[:-2], translation.shape[:-1])
    k, p, dtype = a.shape[-2], points.shape[-2], translation.dtype
    out = np.empty((math.prod(lead), 3), dtype=np.float32 if dtype == torch.float32
                   else np.float64)
    c = np.array(_CONSTANTS, dtype=out.dtype)
    moved = _push_out(_rows(a, lead, (k, 3), dtype), _rows(b, lead, (k, 3), dtype),
                      _rows(r, lead, (k,), dtype), _rows(rotation, lead, (3, 3), dtype),
                      _rows(translation, lead, (3,), dtype), _rows(points, lead, (p, 3), dtype),
                      c[0] + margin, iterations, c, out)
    return torch.from_numpy(out).reshape(*lead, 3) if moved else None


def warm() -> float:
    """Compile every loop for float32 inputs, as served (or load it from numba's cache), so
    that no request pays for it: each one called once on a tiny body and object. Returns the
    seconds it took."""
    t0 = time.perf_counter()
    a, b = torch.zeros(1, 2, 3), torch.tensor([[[0.0, 0.0, 0.5], [0.0, 0.3, 0.5]]])
    r = torch.full((1, 2), 0.05)
    points = torch.tensor([[[0.0, 0.0, 0.2], [0.0, 0.1, 0.4], [0.5, 0.5, 0.5]]])
    place_markers(a, b, r, torch.zeros(1), torch.tensor([0, 1]), torch.tensor([0.5, 1.2]),
                  torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), 0.01)
    for ceiling in (math.inf, 0.0):
        union_sdf_and_capsule(a, b, r, points, ceiling)
        nearest_point_distance(points, points, ceiling)
    nearest_pair(points, points)
    push_out(a, b, r, torch.eye(3)[None], torch.zeros(1, 3), points, 0.01, 2)
    return time.perf_counter() - t0
