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
bounding a frame's points. Guidance's energy, which is differentiated, is one loop that
computes its gradient with it (``guidance_energy``, checked against autograd's gradient of
the torch formulas in ``tests/test_guidance.py``). ``INTERDIFF_GEOMETRY_KERNELS=false``
serves the torch formulas.
The two agree to float32 rounding (``tests/test_body.py``): these loops measure each capsule
exactly, where the torch code ranks the capsules by dot products first and measures the best
two exactly.

numba compiles each loop at its first call (all of them 8-16 s cold on 2 cores, about 1 s
read from its cache in ``__pycache__`` or ``NUMBA_CACHE_DIR``); the service calls ``warm`` as
it loads, before readiness, and the image compiles them as it is built.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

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


def compiled(*tensors: torch.Tensor) -> bool:
    """Whether a loop that computes its own gradient (``guidance_energy``) may stand in for
    torch: enabled, and every tensor a CPU float32 or float64 tensor, tracked or not."""
    return _ENABLED and all(t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
                            for t in tensors)


def _rows(x: torch.Tensor, lead: tuple[int, ...], shape: tuple[int, ...], dtype: torch.dtype
          ) -> np.ndarray:
    """x broadcast to (*lead, *shape), as a contiguous (L, *shape) array of that float type."""
    return x.detach().to(dtype).expand(*lead, *shape).reshape(-1, *shape).contiguous().numpy()


def _flat(x: torch.Tensor, dtype: torch.dtype, *shape: int) -> np.ndarray:
    """x reshaped to ``shape``, as a contiguous array of that float type."""
    return x.detach().to(dtype).reshape(*shape).contiguous().numpy()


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

# m: the push measures each point's distance to the body up to this far beyond its margin, so
# that the later steps need not measure the points it leaves out (``_push_out``).
_PUSH_SLACK = 0.03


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
    # Each point's distance to the body when last measured (below margin + _PUSH_SLACK; at
    # least that otherwise) plus how far the object had moved by then: the object moves
    # rigidly and the body's distance changes no faster than the point moves, so a point
    # whose bound, less the distance moved since, is not below the margin cannot be nearer
    # than it, and is not measured again.
    bound = np.empty(points.shape[1], dtype=np.float64)
    slack = margin + _PUSH_SLACK
    moved = False
    for f in range(a.shape[0]):
        for k in range(a.shape[1]):
            _segments(a, b, r, f, k, seg, c)
        tx, ty, tz = trans[f, 0], trans[f, 1], trans[f, 2]
        bound[:] = -np.inf
        travelled = 0.0
        for _ in range(iterations):
            for i in range(points.shape[1]):
                px, py, pz = points[f, i, 0], points[f, i, 1], points[f, i, 2]
                world[0, i, 0] = rot[f, 0, 0] * px + rot[f, 0, 1] * py + rot[f, 0, 2] * pz + tx
                world[0, i, 1] = rot[f, 1, 0] * px + rot[f, 1, 1] * py + rot[f, 1, 2] * pz + ty
                world[0, i, 2] = rot[f, 2, 0] * px + rot[f, 2, 1] * py + rot[f, 2, 2] * pz + tz
            n = _near(seg, near, pick, world, 0, slack, c)
            if n == 0:
                break
            # J^T J and J^T r over the points nearer than the margin, each along its normal.
            xx = xy = xz = yy = yz = zz = gx = gy = gz = most = 0.0
            for i in range(points.shape[1]):
                if bound[i] - travelled >= margin + c[7]:
                    continue
                d, ox, oy, oz, _ = _nearest(world[0, i, 0], world[0, i, 1], world[0, i, 2],
                                            near[:n], 0, c, slack)
                bound[i] = d + travelled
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
            travelled += np.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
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


@numba.njit(cache=True, nogil=True)
def _axis(p, lo, hi, n, c):  # pragma: no cover - compiled
    """One coordinate of ``SDFGrid.query``'s lookup: the share of the gradient its clamp into
    [lo, hi] passes (half at a tie, as autograd's), the offset beyond it, the cell and the
    place in it of the clamped coordinate on the grid's n nodes."""
    low = max(p, lo)
    cl = min(low, hi)
    share = ((c[2] if p > lo else c[1] if p == lo else c[0])
             * (c[2] if low < hi else c[1] if low == hi else c[0]))
    uvw = 2 * (cl - lo) / (hi - lo) - c[2]
    pix = ((uvw + c[2]) / 2) * (n - 1)
    i0 = min(max(int(np.floor(pix)), 0), n - 2)
    return share, p - cl, i0, pix - i0


@numba.njit(cache=True, nogil=True)
def _query(vals, lo, hi, x, y, z, c):  # pragma: no cover - compiled
    """``SDFGrid.query`` at one object-frame point: the trilinear value of vals (n, n, n) over
    [lo, hi] at the point clamped into it, plus the distance to it, and that value's gradient
    in the point (as autograd gives it for the torch formula)."""
    n = vals.shape[0]
    sx, ox, ix, fx = _axis(x, lo[0], hi[0], n, c)
    sy, oy, iy, fy = _axis(y, lo[1], hi[1], n, c)
    sz, oz, iz, fz = _axis(z, lo[2], hi[2], n, c)
    v = gx = gy = gz = c[0]
    for dx in range(2):
        wx, ex = (fx, c[2]) if dx else (c[2] - fx, -c[2])
        for dy in range(2):
            wy, ey = (fy, c[2]) if dy else (c[2] - fy, -c[2])
            for dz in range(2):
                wz, ez = (fz, c[2]) if dz else (c[2] - fz, -c[2])
                node = vals[ix + dx, iy + dy, iz + dz]
                v += wx * wy * wz * node
                gx += ex * wy * wz * node
                gy += wx * ey * wz * node
                gz += wx * wy * ez * node
    outside = np.sqrt(ox * ox + oy * oy + oz * oz)
    gx, gy, gz = (sx * gx * (n - 1) / (hi[0] - lo[0]), sy * gy * (n - 1) / (hi[1] - lo[1]),
                  sz * gz * (n - 1) / (hi[2] - lo[2]))
    if outside > c[0]:
        gx, gy, gz = gx + ox / outside, gy + oy / outside, gz + oz / outside
    return v + outside, gx, gy, gz


@numba.njit(cache=True, nogil=True)
def _surface(a, b, r, fi, k, ring, c, fr, out, first):  # pragma: no cover - compiled
    """Frame fi's capsule k's surface points (``CapsuleBody.surface_grid``'s pattern: ``ring``'s
    (R, 3) t, cos, sin, then the two poles) into out[first:first + R + 2], and its ring frame
    into fr (15,): the axis, its length, u, v, w, |u x ref| and whether ref is x (1) or z (0)."""
    ax, ay, az = (b[fi, k, 0] - a[fi, k, 0], b[fi, k, 1] - a[fi, k, 1],
                  b[fi, k, 2] - a[fi, k, 2])
    length = max(np.sqrt(ax * ax + ay * ay + az * az), c[5])
    ux, uy, uz = ax / length, ay / length, az / length
    ref_x = abs(uz) > 0.9
    # u x ref, ref = (0, 0, 1) or (1, 0, 0)
    if ref_x:
        vx, vy, vz = c[0], uz, -uy
    else:
        vx, vy, vz = uy, -ux, c[0]
    vn = max(np.sqrt(vx * vx + vy * vy + vz * vz), c[5])
    vx, vy, vz = vx / vn, vy / vn, vz / vn
    wx, wy, wz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    fr[0], fr[1], fr[2], fr[3] = ax, ay, az, length
    fr[4], fr[5], fr[6] = ux, uy, uz
    fr[7], fr[8], fr[9] = vx, vy, vz
    fr[10], fr[11], fr[12] = wx, wy, wz
    fr[13], fr[14] = vn, c[2] if ref_x else c[0]
    rk = r[fi, k]
    nr = ring.shape[0]
    for s in range(nr):
        t, co, si = ring[s, 0], ring[s, 1], ring[s, 2]
        out[first + s, 0] = (a[fi, k, 0] + t * ax) + rk * (co * vx + si * wx)
        out[first + s, 1] = (a[fi, k, 1] + t * ay) + rk * (co * vy + si * wy)
        out[first + s, 2] = (a[fi, k, 2] + t * az) + rk * (co * vz + si * wz)
    out[first + nr, 0], out[first + nr, 1], out[first + nr, 2] = (
        a[fi, k, 0] - rk * ux, a[fi, k, 1] - rk * uy, a[fi, k, 2] - rk * uz)
    out[first + nr + 1, 0], out[first + nr + 1, 1], out[first + nr + 1, 2] = (
        b[fi, k, 0] + rk * ux, b[fi, k, 1] + rk * uy, b[fi, k, 2] + rk * uz)


@numba.njit(cache=True, nogil=True)
def _posed(rot, trans, points, fi, row, wp):  # pragma: no cover - compiled
    """Row ``row``'s object points (B, P, 3) posed by frame fi's rotation rot (L, 3, 3) and
    translation trans (L, 3) into wp[0] (``object_points_world``)."""
    for i in range(points.shape[1]):
        for j in range(3):
            wp[0, i, j] = (rot[fi, j, 0] * points[row, i, 0] + rot[fi, j, 1] * points[row, i, 1]
                           + rot[fi, j, 2] * points[row, i, 2]) + trans[fi, j]


@numba.njit(cache=True, nogil=True)
def _surface_within(a, b, r, rot, trans, points, frames, only, ring, distance, c, out
                    ):  # pragma: no cover - compiled
    """out (L, A): for each of L = B x ``frames`` frames and each capsule of ``only`` (A,),
    whether one of its surface points (``_surface``) lies within ``distance`` of one of the
    object's points (B, P, 3) posed by rot (L, 3, 3), trans (L, 3): the first such pair
    ends the search; a capsule farther than ``distance`` from the sphere bounding the posed
    points is not searched, nor an object point farther than that from the capsule."""
    np_, ns = points.shape[1], ring.shape[0] + 2
    seg = np.empty((a.shape[1], 9), dtype=a.dtype)
    wp = np.empty((1, np_, 3), dtype=a.dtype)
    pts = np.empty((ns, 3), dtype=a.dtype)
    fr = np.empty(15, dtype=a.dtype)
    within = distance * distance
    for fi in range(a.shape[0]):
        _posed(rot, trans, points, fi, fi // frames, wp)
        cx, cy, cz, reach = _sphere(wp, 0)
        for ai in range(only.shape[0]):
            k = only[ai]
            out[fi, ai] = False
            _segments(a, b, r, fi, k, seg, c)
            if _nearest(cx, cy, cz, seg[k:k + 1], 0, c, c[6])[0] - reach >= distance + c[7]:
                continue
            _surface(a, b, r, fi, k, ring, c, fr, pts, 0)
            for j in range(np_):
                # The surface points lie on the capsule: none is nearer to an object point
                # outside it than the capsule itself.
                if _nearest(wp[0, j, 0], wp[0, j, 1], wp[0, j, 2], seg[k:k + 1], 0, c,
                            c[6])[0] >= distance + c[7]:
                    continue
                for s in range(ns):
                    dx, dy, dz = pts[s, 0] - wp[0, j, 0], pts[s, 1] - wp[0, j, 1], \
                        pts[s, 2] - wp[0, j, 2]
                    if dx * dx + dy * dy + dz * dz < within:
                        out[fi, ai] = True
                        break
                if out[fi, ai]:
                    break


def surface_within(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, rotation: torch.Tensor,
                   translation: torch.Tensor, points: torch.Tensor, only: Sequence[int],
                   ring: torch.Tensor, distance: float) -> torch.Tensor:
    """Whether (B, F, A) bool some point of each capsule of ``only``'s surface
    (``CapsuleBody.surface_grid``'s, ``ring`` (R, 3) then the poles) lies within
    ``distance`` (m) of one of the object's points (B, P, 3) posed by rotation (B, F, 3, 3)
    and translation (B, F, 3), for capsules a, b (B, F, K, 3), r (B, F, K): what
    ``marker_object_distance`` of each capsule's surface grid, least over its points, tells
    against ``distance``, without the grid, the search ended at the first such pair."""
    bsz, f, k = a.shape[:3]
    dtype = translation.dtype
    c = np.array(_CONSTANTS, dtype=np.float32 if dtype == torch.float32 else np.float64)
    out = np.empty((bsz * f, len(only)), dtype=np.bool_)
    _surface_within(_flat(a, dtype, -1, k, 3), _flat(b, dtype, -1, k, 3),
                    _flat(r, dtype, -1, k), _flat(rotation, dtype, -1, 3, 3),
                    _flat(translation, dtype, -1, 3),
                    _flat(points.expand(bsz, -1, -1), dtype, bsz, -1, 3), f,
                    np.asarray(only, dtype=np.int64), _flat(ring, dtype, -1, 3),
                    c[0] + distance, c, out)
    return torch.from_numpy(out).reshape(bsz, f, len(only))


@numba.njit(cache=True, nogil=True)
def _body_inside(a, b, r, rot, trans, ring, vals, lo, hi, box, sphere, hand, c, depth, count,
                 hands):  # pragma: no cover - compiled
    """For each of L frames: the deepest of the capsules' surface points (``_surface``)
    inside the object (its SDF grid vals (n, n, n) over [lo, hi], read as ``SDFGrid.query``
    reads it, only at points whose clamp into the grid lies in box (2, 3), the grid's
    negative part) into depth (L,), how many lie inside into count (L,), and how many of them
    are on a capsule that ``hand`` (K,) marks into hands (L,). The object's pose rot (L, 3,
    3), trans (L, 3); a capsule farther than sphere (4,: the object-frame centre and radius of
    a ball holding box) from the ball is not sampled: none of its points can read below 0."""
    ns = ring.shape[0] + 2
    seg = np.empty((a.shape[1], 9), dtype=a.dtype)
    pts = np.empty((ns, 3), dtype=a.dtype)
    fr = np.empty(15, dtype=a.dtype)
    for fi in range(a.shape[0]):
        depth[fi], count[fi], hands[fi] = c[0], 0, 0
        cx = (rot[fi, 0, 0] * sphere[0] + rot[fi, 0, 1] * sphere[1]
              + rot[fi, 0, 2] * sphere[2]) + trans[fi, 0]
        cy = (rot[fi, 1, 0] * sphere[0] + rot[fi, 1, 1] * sphere[1]
              + rot[fi, 1, 2] * sphere[2]) + trans[fi, 1]
        cz = (rot[fi, 2, 0] * sphere[0] + rot[fi, 2, 1] * sphere[1]
              + rot[fi, 2, 2] * sphere[2]) + trans[fi, 2]
        for k in range(a.shape[1]):
            _segments(a, b, r, fi, k, seg, c)
            if _nearest(cx, cy, cz, seg[k:k + 1], 0, c, c[6])[0] >= sphere[3] + c[7]:
                continue
            _surface(a, b, r, fi, k, ring, c, fr, pts, 0)
            for s in range(ns):
                px, py, pz = pts[s, 0] - trans[fi, 0], pts[s, 1] - trans[fi, 1], \
                    pts[s, 2] - trans[fi, 2]
                x = rot[fi, 0, 0] * px + rot[fi, 1, 0] * py + rot[fi, 2, 0] * pz  # R^T (p - t)
                y = rot[fi, 0, 1] * px + rot[fi, 1, 1] * py + rot[fi, 2, 1] * pz
                z = rot[fi, 0, 2] * px + rot[fi, 1, 2] * py + rot[fi, 2, 2] * pz
                qx, qy, qz = (min(max(x, lo[0]), hi[0]), min(max(y, lo[1]), hi[1]),
                              min(max(z, lo[2]), hi[2]))
                if not (box[0, 0] <= qx <= box[1, 0] and box[0, 1] <= qy <= box[1, 1]
                        and box[0, 2] <= qz <= box[1, 2]):
                    continue
                v = _query(vals, lo, hi, x, y, z, c)[0]
                if v < c[0]:
                    count[fi] += 1
                    hands[fi] += hand[k]
                    depth[fi] = max(depth[fi], -v)


def body_inside(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, rotation: torch.Tensor,
                translation: torch.Tensor, ring: torch.Tensor, grid: tuple[np.ndarray, ...],
                sphere: tuple[np.ndarray, float], hand: Sequence[int]
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``model.geometry.body_into_object``'s reading of the body's surface points (each
    capsule's ``CapsuleBody.surface_grid`` pattern, ``ring`` (R, 3) then the poles) in the
    object's SDF grid, without the grid of points: capsules a, b (B, F, K, 3), r (B, F, K),
    the object's pose (B, F, 3, 3), (B, F, 3), ``grid`` (values (n, n, n), lo, hi, the box
    (2, 3) outside which the grid reads nothing below zero), ``sphere`` (the object-frame
    centre and radius of a ball holding the box), ``hand``: the hand capsules' indices ->
    the deepest point inside (B, F; m, 0 when none is), how many points are inside and how
    many of them on the hands (B, F)."""
    bsz, f, k = a.shape[:3]
    dtype = translation.dtype
    nd = np.float32 if dtype == torch.float32 else np.float64
    c = np.array(_CONSTANTS, dtype=nd)
    vals, lo, hi, box = (np.asarray(x, dtype=nd) for x in grid)
    marks = np.zeros(k, dtype=np.int64)
    marks[list(hand)] = 1
    depth = np.empty(bsz * f, dtype=nd)
    count, hands = np.empty(bsz * f, dtype=np.int64), np.empty(bsz * f, dtype=np.int64)
    _body_inside(_flat(a, dtype, -1, k, 3), _flat(b, dtype, -1, k, 3), _flat(r, dtype, -1, k),
                 _flat(rotation, dtype, -1, 3, 3), _flat(translation, dtype, -1, 3),
                 _flat(ring, dtype, -1, 3), vals, lo, hi, box,
                 np.array([*sphere[0], sphere[1]], dtype=nd), marks, c, depth, count, hands)
    return (torch.from_numpy(depth).reshape(bsz, f), torch.from_numpy(count).reshape(bsz, f),
            torch.from_numpy(hands).reshape(bsz, f))


@numba.njit(cache=True, nogil=True)
def _hold(last_rot, last_trans, last_wrists, rot, trans, wrists, points, radius, carry, c,
          out_rot, out_trans):  # pragma: no cover - compiled
    """``model.geometry.hold_until_touched`` with the wrists' distance, row by row: the
    object's points (B, P, 3) posed once at the past's last pose last_rot (B, 3, 3),
    last_trans (B, 3); the first frame whose wrists (B, F, 2, 3) come within ``radius`` of
    them (frame 0 if the last past frame's wrists (B, 2, 3) already are; the search of each
    wrist ends at its first such point); before it the object held, from it on the forecast's
    pose rot (B, F, 3, 3), trans (B, F, 3), ``carry``: moved as the forecast moves it from the
    frame before, starting from the held pose."""
    bsz, f, np_ = rot.shape[0], rot.shape[1], points.shape[1]
    wp = np.empty((1, np_, 3), dtype=rot.dtype)
    ref = np.empty((3, 3), dtype=rot.dtype)
    for bi in range(bsz):
        _posed(last_rot, last_trans, points, bi, bi, wp)
        cx, cy, cz, reach = _sphere(wp, 0)
        first = -1
        for t in range(-1, f):
            for h in range(2):
                x, y, z = ((last_wrists[bi, h, 0], last_wrists[bi, h, 1], last_wrists[bi, h, 2])
                           if t < 0 else (wrists[bi, t, h, 0], wrists[bi, t, h, 1],
                                          wrists[bi, t, h, 2]))
                dx, dy, dz = x - cx, y - cy, z - cz
                if np.sqrt(dx * dx + dy * dy + dz * dz) - reach >= radius + c[7]:
                    continue  # the ball around the points lies beyond the radius
                for j in range(np_):
                    dx, dy, dz = x - wp[0, j, 0], y - wp[0, j, 1], z - wp[0, j, 2]
                    if np.sqrt(dx * dx + dy * dy + dz * dz) < radius:
                        first = max(t, 0)
                        break
                if first >= 0:
                    break
            if first >= 0:
                break
        if first < 0:  # never touched: held throughout
            first = f
        if carry and first < f:  # ref^T (the pose the frame before the touch) @ the held one
            for i in range(3):
                for j in range(3):
                    v = c[0]
                    for k in range(3):
                        v += (last_rot[bi, k, i] if first == 0 else rot[bi, first - 1, k, i]) \
                            * last_rot[bi, k, j]
                    ref[i, j] = v
        for t in range(f):
            for i in range(3):
                if t < first:
                    for j in range(3):
                        out_rot[bi, t, i, j] = last_rot[bi, i, j]
                    out_trans[bi, t, i] = last_trans[bi, i]
                elif carry:
                    for j in range(3):
                        out_rot[bi, t, i, j] = (rot[bi, t, i, 0] * ref[0, j]
                                                + rot[bi, t, i, 1] * ref[1, j]
                                                + rot[bi, t, i, 2] * ref[2, j])
                    before = (last_trans[bi, i] if first == 0 else trans[bi, first - 1, i])
                    out_trans[bi, t, i] = trans[bi, t, i] - before + last_trans[bi, i]
                else:
                    for j in range(3):
                        out_rot[bi, t, i, j] = rot[bi, t, i, j]
                    out_trans[bi, t, i] = trans[bi, t, i]


def hold(last_rotation: torch.Tensor, last_translation: torch.Tensor,
         last_wrists: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
         wrists: torch.Tensor, points: torch.Tensor, radius: float, carry: bool
         ) -> tuple[torch.Tensor, torch.Tensor]:
    """The held object's rotation (B, F, 3, 3) and translation (B, F, 3) (``_hold``): the past's
    last pose (B, 3, 3), (B, 3) and wrists (B, 2, 3), the forecast's pose and wrists (B, F, 2,
    3), the object's points (B, P, 3)."""
    bsz, f = rotation.shape[:2]
    dtype = translation.dtype
    c = np.array(_CONSTANTS, dtype=np.float32 if dtype == torch.float32 else np.float64)
    out_rot = np.empty((bsz, f, 3, 3), dtype=c.dtype)
    out_trans = np.empty((bsz, f, 3), dtype=c.dtype)
    _hold(_flat(last_rotation, dtype, bsz, 3, 3), _flat(last_translation, dtype, bsz, 3),
          _flat(last_wrists, dtype, bsz, 2, 3), _flat(rotation, dtype, bsz, f, 3, 3),
          _flat(translation, dtype, bsz, f, 3), _flat(wrists, dtype, bsz, f, 2, 3),
          _flat(points.expand(bsz, -1, -1), dtype, bsz, -1, 3), c[0] + radius, bool(carry), c,
          out_rot, out_trans)
    return torch.from_numpy(out_rot), torch.from_numpy(out_trans)


@numba.njit(cache=True, nogil=True)
def _energy(a, b, r, rot, trans, points, frames, only, ring, vals, lo, hi, box, grid_of,
            holding, w, margin, gap, reach, contact, c, e, ga, gb, gr, grot, gtrans
            ):  # pragma: no cover - compiled
    """``model.guidance.energy``'s four terms and their gradient in the capsules (a, b (L, K,
    3), r (L, K)) and the object's pose (rot (L, 3, 3), trans (L, 3)) of L = B x ``frames``
    frames: the energy of each of the B rows into e, the gradients into ga, gb, gr, grot and
    gtrans. points (B, P, 3): each row's object points; only (A,): the capsules whose surface
    points (``ring``'s (R, 3) t, cos, sin, then the two poles) are kept out of the object, the
    two hands first; vals, lo, hi: the object grids (G, n, n, n), (G, 3), (G, 3); box (G, 2,
    3): each one's negative box (lo above hi: none below zero); row b's grid grid_of[b] (-1:
    none); holding (B,); w: the weights of body into object, object into body, ground,
    contact; ``contact``: whether the contact term is measured at all."""
    nl, nk = a.shape[0], a.shape[1]
    np_ = points.shape[1]
    nr = ring.shape[0]
    ns = nr + 2
    na = only.shape[0]
    nn = na * ns
    dt = a.dtype
    seg = np.empty((nk, 9), dtype=dt)
    near = np.empty((nk, 9), dtype=dt)
    pick = np.arange(nk)
    wp = np.empty((1, np_, 3), dtype=dt)
    arm = np.empty((nn, 3), dtype=dt)
    garm = np.empty((nn, 3), dtype=dt)
    frame = np.empty((na, 15), dtype=dt)  # axis, length, u, v, w, |u x ref|, ref is x (0/1)
    gq = np.empty(3, dtype=dt)
    lower = np.empty((2, np_), dtype=dt)  # the contact term's bounds (below)
    for fi in range(nl):
        row = fi // frames
        _posed(rot, trans, points, fi, row, wp)
        # Ground: each capsule's depth below the floor.
        if w[2] != c[0]:
            for k in range(nk):
                za, zb = a[fi, k, 2], b[fi, k, 2]
                below = r[fi, k] - min(za, zb)
                if below > c[0]:
                    e[row] += w[2] * below * below / (frames * nk)
                    h = 2 * w[2] * below / (frames * nk)
                    gr[fi, k] += h
                    if za < zb:
                        ga[fi, k, 2] -= h
                    elif zb < za:
                        gb[fi, k, 2] -= h
                    else:
                        ga[fi, k, 2] -= h / 2
                        gb[fi, k, 2] -= h / 2
        # The arms' surface points (``CapsuleBody.surface_grid``).
        for ai in range(na):
            _surface(a, b, r, fi, only[ai], ring, c, frame[ai], arm, ai * ns)
        garm[:] = c[0]
        # Body into object: the arms' points inside the object by its grid.
        g = grid_of[row]
        if w[0] != c[0] and g >= 0 and box[g, 0, 0] <= box[g, 1, 0]:
            for n in range(nn):
                dx, dy, dz = arm[n, 0] - trans[fi, 0], arm[n, 1] - trans[fi, 1], \
                    arm[n, 2] - trans[fi, 2]
                lx = rot[fi, 0, 0] * dx + rot[fi, 1, 0] * dy + rot[fi, 2, 0] * dz
                ly = rot[fi, 0, 1] * dx + rot[fi, 1, 1] * dy + rot[fi, 2, 1] * dz
                lz = rot[fi, 0, 2] * dx + rot[fi, 1, 2] * dy + rot[fi, 2, 2] * dz
                # Only a point whose clamped place lies in the grid's negative box can read
                # below zero (``SDFGrid.negative_box``).
                lp = (lx, ly, lz)
                inside = True
                for i in range(3):
                    cl = min(max(lp[i], lo[g, i]), hi[g, i])
                    inside = inside and box[g, 0, i] <= cl <= box[g, 1, i]
                if not inside:
                    continue
                q, qx, qy, qz = _query(vals[g], lo[g], hi[g], lx, ly, lz, c)
                if q < c[0]:
                    e[row] += w[0] * q * q / (frames * nn)
                    h = 2 * w[0] * q / (frames * nn)  # dE/dq
                    gl = (h * qx, h * qy, h * qz)
                    d = (dx, dy, dz)
                    for j in range(3):
                        back = rot[fi, j, 0] * gl[0] + rot[fi, j, 1] * gl[1] + rot[fi, j, 2] * gl[2]
                        garm[n, j] += back
                        gtrans[fi, j] -= back
                        for i in range(3):
                            grot[fi, j, i] += d[j] * gl[i]
        # Object into body: the object's points within ``margin`` of the capsules.
        if w[1] != c[0]:
            for k in range(nk):
                _segments(a, b, r, fi, k, seg, c)
            use = near[:_near(seg, near, pick, wp, 0, margin, c)]
            if use.shape[0]:
                for i in range(np_):
                    d, fx, fy, fz, kk = _nearest(wp[0, i, 0], wp[0, i, 1], wp[0, i, 2], use, 0,
                                                 c, margin)
                    if not d < margin:
                        continue
                    k = pick[kk]
                    sq = fx * fx + fy * fy + fz * fz
                    dist = np.sqrt(max(sq, c[3])) - r[fi, k]
                    gap_ = margin - dist
                    if not gap_ > c[0]:
                        continue
                    e[row] += w[1] * gap_ * gap_ / (frames * np_)
                    h = 2 * w[1] * gap_ / (frames * np_)  # -dE/d dist
                    gr[fi, k] += h
                    if sq > c[3]:
                        nd = np.sqrt(sq)
                        apx, apy, apz = (wp[0, i, 0] - a[fi, k, 0], wp[0, i, 1] - a[fi, k, 1],
                                         wp[0, i, 2] - a[fi, k, 2])
                        ab = (b[fi, k, 0] - a[fi, k, 0], b[fi, k, 1] - a[fi, k, 1],
                              b[fi, k, 2] - a[fi, k, 2])
                        t = min(max((apx * ab[0] + apy * ab[1] + apz * ab[2])
                                    / max(ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2], c[3]),
                                    c[0]), c[2])
                        fv = (fx, fy, fz)
                        for j in range(3):
                            gf = -h * fv[j] / nd
                            ga[fi, k, j] -= (c[2] - t) * gf
                            gb[fi, k, j] -= t * gf
                            gq[j] = gf
                        for j in range(3):
                            gtrans[fi, j] += gq[j]
                            for m in range(3):
                                grot[fi, j, m] += gq[j] * points[row, i, m]
        # Contact: the hands' nearest point to the object, pulled within ``gap``.
        if contact:
            # The nearest pair of a hand's surface point (hand point hn = h ns + s) and an
            # object point j, the first in (hn, j) order where several are as near. Every
            # surface point of hand h lies on its capsule, so an object point's distance to
            # it is at least |its distance to the segment - the radius| (the distance to a
            # segment changes no faster than the point moves), less a margin over rounding:
            # lower[h, j]. The hand and point of the least bound are measured first; then
            # only the pairs whose bound is below the best so far.
            first_h = first_j = 0
            for h in range(2):
                _segments(a, b, r, fi, only[h], seg, c)
                for j in range(np_):
                    d = _nearest(wp[0, j, 0], wp[0, j, 1], wp[0, j, 2],
                                 seg[only[h]:only[h] + 1], 0, c, c[6])[0]
                    lower[h, j] = max(abs(d) - c[7], c[0])
                    if lower[h, j] < lower[first_h, first_j]:
                        first_h, first_j = h, j
            best, hi_, pj = c[6], 0, 0
            for step in range(2 * np_ + 1):
                if step == 0:
                    h, j = first_h, first_j
                else:
                    h, j = (step - 1) // np_, (step - 1) % np_
                    if (h == first_h and j == first_j) or lower[h, j] * lower[h, j] >= best:
                        continue
                for s in range(ns):
                    hn = h * ns + s
                    dx, dy, dz = arm[hn, 0] - wp[0, j, 0], arm[hn, 1] - wp[0, j, 1], \
                        arm[hn, 2] - wp[0, j, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < best or (d2 == best and (hn < hi_ or (hn == hi_ and j < pj))):
                        best, hi_, pj = d2, hn, j
            weight = max(holding[row], c[2] if np.sqrt(best) < reach else c[0])
            if weight > c[0]:
                dx, dy, dz = arm[hi_, 0] - wp[0, pj, 0], arm[hi_, 1] - wp[0, pj, 1], \
                    arm[hi_, 2] - wp[0, pj, 2]
                sq = dx * dx + dy * dy + dz * dz
                dist = np.sqrt(max(sq, c[3]))
                beyond = max(dist - gap, c[0])
                e[row] += w[3] * beyond * beyond * weight / frames
                if beyond > c[0] and sq > c[3]:
                    h = 2 * w[3] * beyond * weight / frames
                    dv = (dx, dy, dz)
                    for j in range(3):
                        gh = h * dv[j] / dist
                        garm[hi_, j] += gh
                        gtrans[fi, j] -= gh
                        for m in range(3):
                            grot[fi, j, m] -= gh * points[row, pj, m]
        # Back through the surface points to their capsules.
        for ai in range(na):
            k = only[ai]
            fr = frame[ai]
            ux, uy, uz = fr[4], fr[5], fr[6]
            vx, vy, vz = fr[7], fr[8], fr[9]
            wx, wy, wz = fr[10], fr[11], fr[12]
            rk = r[fi, k]
            gux = guy = guz = gvx = gvy = gvz = gwx = gwy = gwz = c[0]
            for s in range(ns):
                n = ai * ns + s
                g0, g1, g2 = garm[n, 0], garm[n, 1], garm[n, 2]
                if g0 == c[0] and g1 == c[0] and g2 == c[0]:
                    continue
                if s < nr:
                    t, co, si = ring[s, 0], ring[s, 1], ring[s, 2]
                    ga[fi, k, 0] += (c[2] - t) * g0
                    ga[fi, k, 1] += (c[2] - t) * g1
                    ga[fi, k, 2] += (c[2] - t) * g2
                    gb[fi, k, 0] += t * g0
                    gb[fi, k, 1] += t * g1
                    gb[fi, k, 2] += t * g2
                    gr[fi, k] += (g0 * (co * vx + si * wx) + g1 * (co * vy + si * wy)
                                 + g2 * (co * vz + si * wz))
                    gvx += rk * co * g0
                    gvy += rk * co * g1
                    gvz += rk * co * g2
                    gwx += rk * si * g0
                    gwy += rk * si * g1
                    gwz += rk * si * g2
                else:
                    sign = -c[2] if s == nr else c[2]
                    if s == nr:
                        ga[fi, k, 0] += g0
                        ga[fi, k, 1] += g1
                        ga[fi, k, 2] += g2
                    else:
                        gb[fi, k, 0] += g0
                        gb[fi, k, 1] += g1
                        gb[fi, k, 2] += g2
                    gr[fi, k] += sign * (g0 * ux + g1 * uy + g2 * uz)
                    gux += sign * rk * g0
                    guy += sign * rk * g1
                    guz += sign * rk * g2
            # w = u x v
            gux += vy * gwz - vz * gwy
            guy += vz * gwx - vx * gwz
            guz += vx * gwy - vy * gwx
            gvx += gwy * uz - gwz * uy
            gvy += gwz * ux - gwx * uz
            gvz += gwx * uy - gwy * ux
            # v = (u x ref) / |u x ref|
            vn = fr[13]
            proj = vx * gvx + vy * gvy + vz * gvz if vn > c[5] else c[0]
            grx, gry, grz = (gvx - vx * proj) / vn, (gvy - vy * proj) / vn, (gvz - vz * proj) / vn
            if fr[14] > c[0]:  # ref = (1, 0, 0): ref x g = (0, -g_z, g_y)
                guy -= grz
                guz += gry
            else:  # ref = (0, 0, 1): ref x g = (-g_y, g_x, 0)
                gux -= gry
                guy += grx
            # u = axis / |axis|
            length = fr[3]
            proj = ux * gux + uy * guy + uz * guz if length > c[5] else c[0]
            gax, gay, gaz = (gux - ux * proj) / length, (guy - uy * proj) / length, \
                (guz - uz * proj) / length
            ga[fi, k, 0] -= gax
            ga[fi, k, 1] -= gay
            ga[fi, k, 2] -= gaz
            gb[fi, k, 0] += gax
            gb[fi, k, 1] += gay
            gb[fi, k, 2] += gaz


def guidance_energy(a: torch.Tensor, b: torch.Tensor, r: torch.Tensor, rotation: torch.Tensor,
                    translation: torch.Tensor, points: torch.Tensor, only: Sequence[int],
                    ring: torch.Tensor, grids: Sequence[tuple[np.ndarray, ...]],
                    grid_of: Sequence[int], holding: torch.Tensor, weights: Sequence[float],
                    margin: float, gap: float, reach: float, contact: bool
                    ) -> tuple[torch.Tensor, ...]:
    """``model.guidance.energy``'s body-into-object, object-into-body, ground and contact
    terms as one loop, with their gradient: capsules a, b (B, F, K, 3), r (B, F, K), the
    object's pose (B, F, 3, 3), (B, F, 3), its points (B, P, 3), the capsules ``only`` whose
    surface points (``ring`` (R, 3), then the poles) are kept out of the object (the hands
    first), the object grids (values (n, n, n), lo, hi, the negative box (2, 3) or an empty one;
    one resolution) and each row's index into them,
    ``holding`` (B,), the four weights -> the energy (B,) and its gradient in a, b, r, the
    rotation and the translation (each of its input's shape)."""
    bsz, f, k = a.shape[:3]
    dtype = translation.dtype
    pose = tuple(_flat(x, dtype, -1, *shape) for x, shape in (
        (a, (k, 3)), (b, (k, 3)), (r, (k,)), (rotation, (3, 3)), (translation, (3,))))
    e, grads = _energy_arrays(pose, bsz, f, points, only, ring, grids, grid_of, holding,
                              weights, margin, gap, reach, contact)
    return (torch.from_numpy(e), *(torch.from_numpy(g).reshape(x.shape) for g, x in
                                   zip(grads, (a, b, r, rotation, translation), strict=True)))


def _energy_arrays(pose: tuple[np.ndarray, ...], bsz: int, f: int, points: torch.Tensor,
                   only: Sequence[int], ring: torch.Tensor,
                   grids: Sequence[tuple[np.ndarray, ...]], grid_of: Sequence[int],
                   holding: torch.Tensor, weights: Sequence[float], margin: float, gap: float,
                   reach: float, contact: bool
                   ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """``guidance_energy`` on the capsules and pose as arrays (a, b (L, K, 3), r (L, K),
    rotation (L, 3, 3), translation (L, 3), L = B x F): the energy (B,) and its gradient in
    each, as arrays of the same shapes."""
    a = pose[0]
    k, nd = a.shape[1], a.dtype
    dtype = torch.float32 if nd == np.float32 else torch.float64
    # One grid (the common case) is viewed, not copied.
    vals, lo, hi, box = (np.asarray(grids[0][i], dtype=nd)[None] if len(grids) == 1 else
                         np.stack([g[i] for g in grids]).astype(nd) for i in range(4))
    c = np.array(_CONSTANTS, dtype=nd)
    e = np.zeros(bsz, dtype=nd)
    grads = (np.zeros((bsz * f, k, 3), dtype=nd), np.zeros((bsz * f, k, 3), dtype=nd),
             np.zeros((bsz * f, k), dtype=nd), np.zeros((bsz * f, 3, 3), dtype=nd),
             np.zeros((bsz * f, 3), dtype=nd))
    ga, gb, gr, grot, gtrans = grads
    _energy(a, pose[1], pose[2], pose[3], pose[4], _flat(points, dtype, bsz, -1, 3), f,
            np.asarray(only, dtype=np.int64), _flat(ring, dtype, -1, 3), vals, lo, hi, box,
            np.asarray(grid_of, dtype=np.int64), _flat(holding, dtype, bsz),
            np.asarray(weights, dtype=nd), c[0] + margin, c[0] + gap, c[0] + reach,
            bool(contact), c, e, ga, gb, gr, grot, gtrans)
    return e, grads


@numba.njit(cache=True, nogil=True)
def _frame_capsules(x, fi, s, start, end, tip_root, tip_towards, tip_length, radii, c, a, b, r,
                    tip):  # pragma: no cover - compiled
    """Frame fi's capsules from its joints x[fi, :66] (22 x 3) as ``CapsuleBody.capsules``
    builds them for a body of size s (a capsule k runs from joint start[k] to end[k], a
    joint or, from 22 on, the tip of end segment end[k] - 22: tip_length[i] x the size
    beyond its root joint tip_root[i], away from tip_towards[i]): into a, b (L, K, 3), r (L,
    K); tip (L, T, 4): each tip's direction and the length it was divided by."""
    nj = 22
    for ti in range(tip_root.shape[0]):
        p, q = 3 * tip_root[ti], 3 * tip_towards[ti]
        dx, dy, dz = (x[fi, p] - x[fi, q], x[fi, p + 1] - x[fi, q + 1],
                      x[fi, p + 2] - x[fi, q + 2])
        n = max(np.sqrt(dx * dx + dy * dy + dz * dz), c[4])
        tip[fi, ti, 0], tip[fi, ti, 1], tip[fi, ti, 2] = dx / n, dy / n, dz / n
        tip[fi, ti, 3] = n
    for k in range(start.shape[0]):
        e = end[k]
        for i in range(3):
            a[fi, k, i] = x[fi, 3 * start[k] + i]
            if e < nj:
                b[fi, k, i] = x[fi, 3 * e + i]
            else:
                ti = e - nj
                b[fi, k, i] = x[fi, 3 * tip_root[ti] + i] + tip[fi, ti, i] * (
                    tip_length[ti] * s)
        r[fi, k] = radii[k] * s


@numba.njit(cache=True, nogil=True)
def _floor_heights(x, frames, scale, floor, tip_root, tip_towards, tip_length, tip_radius, c,
                   z):  # pragma: no cover - compiled
    """z (L, 22): ``model.guidance.floor_clamp``'s joint heights of L = B x ``frames`` frames
    of joints x (L, 66), bodies of sizes scale (B,): each joint raised to its floor height
    (floor (22,) x the size), then each end segment's root raised by as much as its tip
    (``_frame_capsules``'s, from the raised joints) lies below its radius (tip_radius x the
    size); returns whether any height changed."""
    changed = False
    for fi in range(x.shape[0]):
        s = scale[fi // frames]
        for j in range(22):
            z[fi, j] = max(x[fi, 3 * j + 2], floor[j] * s)
        for ti in range(tip_root.shape[0]):
            p, q = tip_root[ti], tip_towards[ti]
            dx, dy, dz = (x[fi, 3 * p] - x[fi, 3 * q], x[fi, 3 * p + 1] - x[fi, 3 * q + 1],
                          z[fi, p] - z[fi, q])
            n = max(np.sqrt(dx * dx + dy * dy + dz * dz), c[4])
            tip = z[fi, p] + dz / n * (tip_length[ti] * s)
            z[fi, p] += max(tip_radius[ti] * s - tip, c[0])
        for j in range(22):
            changed = changed or z[fi, j] != x[fi, 3 * j + 2]
    return changed


def floor_heights(joints: torch.Tensor, scale: torch.Tensor, floor: torch.Tensor,
                  tables: tuple[np.ndarray, ...]) -> torch.Tensor | None:
    """``model.guidance.floor_clamp``'s joint heights as one loop: joints (B, F, 22, 3), the
    bodies' sizes (B,), each joint's floor height at the reference size (22,) and the body's
    ``tables`` -> the heights (B, F, 22), or None where none changed."""
    bsz, f = joints.shape[:2]
    dtype = joints.dtype
    nd = np.float32 if dtype == torch.float32 else np.float64
    start, end, tip_root, tip_towards, tip_length, radii = tables
    # Each end segment's radius: that of the capsule that ends at its tip.
    tip_radius = np.array([radii[list(end).index(22 + i)] for i in range(tip_root.shape[0])],
                          dtype=nd)
    z = np.empty((bsz * f, 22), nd)
    changed = _floor_heights(_flat(joints, dtype, bsz * f, 66), f, _flat(scale, dtype, bsz),
                             _flat(floor, dtype, 22), tip_root, tip_towards,
                             tip_length.astype(nd), tip_radius, np.array(_CONSTANTS, dtype=nd), z)
    return torch.from_numpy(z).reshape(bsz, f, 22) if changed else None


@numba.njit(cache=True, nogil=True)
def _capsules(x, frames, scale, start, end, tip_root, tip_towards, tip_length, radii, c, a, b,
              r, tip):  # pragma: no cover - compiled
    """``_frame_capsules`` of L = B x ``frames`` frames of joints x (L, 66), bodies of sizes
    scale (B,)."""
    for fi in range(x.shape[0]):
        _frame_capsules(x, fi, scale[fi // frames], start, end, tip_root, tip_towards,
                        tip_length, radii, c, a, b, r, tip)


@numba.njit(cache=True, nogil=True)
def _sizes(x, frames, child, parent, weight, out):  # pragma: no cover - compiled
    """out (B,): ``model.body.skeleton_size`` of B bodies of ``frames`` frames of joints x
    (L, 66): the mean over frames of the links' lengths (from joint parent[i] to child[i]),
    each times weight[i]."""
    for row in range(out.shape[0]):
        total = 0.0
        for fi in range(row * frames, (row + 1) * frames):
            size = 0.0
            for i in range(child.shape[0]):
                p, q = 3 * child[i], 3 * parent[i]
                dx, dy, dz = (x[fi, p] - x[fi, q], x[fi, p + 1] - x[fi, q + 1],
                              x[fi, p + 2] - x[fi, q + 2])
                size += weight[i] * np.sqrt(dx * dx + dy * dy + dz * dz)
            total += size
        out[row] = total / frames


def capsules(joints: torch.Tensor, scale: torch.Tensor, tables: tuple[np.ndarray, ...]
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``model.body.CapsuleBody.capsules`` as one loop: joints (B, F, 22, 3), the bodies'
    sizes (B,) and the body's ``tables`` -> a, b (B, F, K, 3), r (B, F, K)."""
    bsz, f = joints.shape[:2]
    dtype = joints.dtype
    nd = np.float32 if dtype == torch.float32 else np.float64
    start, end, tip_root, tip_towards, tip_length, radii = tables
    k, n = start.shape[0], bsz * f
    a, b, r = np.empty((n, k, 3), nd), np.empty((n, k, 3), nd), np.empty((n, k), nd)
    _capsules(_flat(joints, dtype, n, 66), f, _flat(scale, dtype, bsz), start, end, tip_root,
              tip_towards, tip_length.astype(nd), radii.astype(nd),
              np.array(_CONSTANTS, dtype=nd), a, b, r,
              np.empty((n, tip_root.shape[0], 4), nd))
    return (torch.from_numpy(a).reshape(bsz, f, k, 3), torch.from_numpy(b).reshape(bsz, f, k, 3),
            torch.from_numpy(r).reshape(bsz, f, k))


def skeleton_sizes(joints: torch.Tensor, links: tuple[np.ndarray, ...]) -> torch.Tensor:
    """``model.body.skeleton_size`` as one loop: joints (B, F, 22, 3) and the links (child,
    parent, weight) -> (B,)."""
    bsz, f = joints.shape[:2]
    dtype = joints.dtype
    out = np.empty(bsz, np.float32 if dtype == torch.float32 else np.float64)
    child, parent, weight = links
    _sizes(_flat(joints, dtype, bsz * f, 66), f, child, parent, weight.astype(out.dtype), out)
    return torch.from_numpy(out)


@numba.njit(cache=True, nogil=True)
def _hand_state(x, frames, child, parent, weight, reference, start, end, tip_root,
                tip_towards, tip_length, radii, bone, s, local, moved, left, right, rot,
                trans, points, contact, c, scale, holding):  # pragma: no cover - compiled
    """For each of B pasts of ``frames`` frames of joints x (B x frames, 66): the body's size
    (``_sizes`` / ``reference``, or 1 where ``reference`` is 0) into scale (B,), and into
    holding (B,) 1 where a hand marker (``_place`` of the markers bone, s, local; the heading
    from the hips' and shoulders' joints left, right (2,)) of the last frame comes within
    ``contact`` of the object's points (B, P, 3) posed at rot (B, 3, 3), trans (B, 3), else
    0."""
    nk, nt = start.shape[0], tip_root.shape[0]
    a, b = np.empty((1, nk, 3), dtype=x.dtype), np.empty((1, nk, 3), dtype=x.dtype)
    r = np.empty((1, nk), dtype=x.dtype)
    tip = np.empty((1, nt, 4), dtype=x.dtype)
    last = np.empty((1, 66), dtype=x.dtype)
    cos, sin = np.empty(1, dtype=x.dtype), np.empty(1, dtype=x.dtype)
    out = np.empty((1, bone.shape[0], 3), dtype=x.dtype)
    size = np.empty(1, dtype=x.dtype)
    wp = np.empty((1, points.shape[1], 3), dtype=x.dtype)
    reach = contact * contact
    for row in range(scale.shape[0]):
        if reference > c[0]:
            _sizes(x[row * frames:(row + 1) * frames], frames, child, parent, weight, size)
            scale[row] = size[0] / reference
        else:
            scale[row] = c[2]
        last[0] = x[(row + 1) * frames - 1]
        _frame_capsules(last, 0, scale[row], start, end, tip_root, tip_towards, tip_length,
                        radii, c, a, b, r, tip)
        # The heading (``model.hoi.heading``): forward = across x up, across from right to
        # left over the hips and shoulders.
        ax = ay = c[0]
        for i in range(2):
            ax += last[0, 3 * left[i]] - last[0, 3 * right[i]]
            ay += last[0, 3 * left[i] + 1] - last[0, 3 * right[i] + 1]
        yaw = np.arctan2(-ax, ay)
        cos[0], sin[0] = np.cos(yaw), np.sin(yaw)
        _place(a, b, r, cos, sin, bone, s, local, moved, c, out)
        holding[row] = c[0]
        _posed(rot, trans, points, row, row, wp)
        for j in range(points.shape[1]):
            for m in range(bone.shape[0]):
                dx, dy, dz = out[0, m, 0] - wp[0, j, 0], out[0, m, 1] - wp[0, j, 1], \
                    out[0, m, 2] - wp[0, j, 2]
                if dx * dx + dy * dy + dz * dz < reach:
                    holding[row] = c[2]
                    break
            if holding[row] > c[0]:
                break


def hand_state(joints: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
               points: torch.Tensor, links: tuple[np.ndarray, ...], reference: float,
               tables: tuple[np.ndarray, ...], markers: tuple[torch.Tensor, ...],
               heading_joints: tuple[Sequence[int], Sequence[int]], moved: float,
               contact: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``model.guidance.GuidanceHook.past_state`` as one loop: pasts' joints (B, H, 22, 3),
    the object's pose in their last frame (B, 3, 3), (B, 3) and its points (B, P, 3), the
    skeleton's links and the reference size (0: bodies not scaled), the body's capsule
    ``tables``, the hand ``markers``' bones, places and directions, the joints whose left
    minus right gives the heading, ``MOVED`` and the contact distance -> each body's size
    (B,) and 1.0 where a hand marker of the last frame lies nearer than ``contact`` to the
    posed points, else 0.0 (B,)."""
    bsz, f = joints.shape[:2]
    dtype = joints.dtype
    nd = np.float32 if dtype == torch.float32 else np.float64
    child, parent, weight = links
    start, end, tip_root, tip_towards, tip_length, radii = tables
    bone, s, local = markers
    c = np.array(_CONSTANTS, dtype=nd)
    scale, holding = np.empty(bsz, nd), np.empty(bsz, nd)
    _hand_state(_flat(joints, dtype, bsz * f, 66), f, child, parent, weight.astype(nd),
                c[0] + reference, start, end, tip_root, tip_towards, tip_length.astype(nd),
                radii.astype(nd), bone.numpy().astype(np.int64), s.to(dtype).numpy(),
                local.to(dtype).numpy(), c[0] + moved,
                np.asarray(heading_joints[0], dtype=np.int64),
                np.asarray(heading_joints[1], dtype=np.int64), _flat(rotation, dtype, bsz, 3, 3),
                _flat(translation, dtype, bsz, 3), _flat(points, dtype, bsz, -1, 3),
                c[0] + contact, c, scale, holding)
    return torch.from_numpy(scale), torch.from_numpy(holding)


@numba.njit(cache=True, nogil=True)
def _pose(x, frames, scale, start, end, tip_root, tip_towards, tip_length, radii, c, a, b, r,
          rot, trans, tip):  # pragma: no cover - compiled
    """The capsules (``_frame_capsules``) and the object's pose of L = B x ``frames`` frames
    of features x (L, D) (the 22 joints, the object's 6D rotation, its translation;
    ``model.hoi.Motion``) of bodies of sizes scale (B,), the rotation by
    ``rotations.sixd_to_matrix`` (Gram-Schmidt): into a, b (L, K, 3), r (L, K), rot (L, 3,
    3), trans (L, 3); tip (L, T, 4): each tip's direction and the length it was divided by,
    for ``_pose_backward``."""
    nj = 22
    for fi in range(x.shape[0]):
        _frame_capsules(x, fi, scale[fi // frames], start, end, tip_root, tip_towards,
                        tip_length, radii, c, a, b, r, tip)
        o = 3 * nj
        x1, y1, z1 = x[fi, o], x[fi, o + 1], x[fi, o + 2]
        n1 = np.sqrt(x1 * x1 + y1 * y1 + z1 * z1)
        x1, y1, z1 = x1 / n1, y1 / n1, z1 / n1
        x2, y2, z2 = x[fi, o + 3], x[fi, o + 4], x[fi, o + 5]
        dot = x1 * x2 + y1 * y2 + z1 * z2
        x2, y2, z2 = x2 - dot * x1, y2 - dot * y1, z2 - dot * z1
        n2 = np.sqrt(x2 * x2 + y2 * y2 + z2 * z2)
        x2, y2, z2 = x2 / n2, y2 / n2, z2 / n2
        col = ((x1, y1, z1), (x2, y2, z2),
               (y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2))
        for j in range(3):
            for i in range(3):
                rot[fi, i, j] = col[j][i]
            trans[fi, j] = x[fi, o + 6 + j]


@numba.njit(cache=True, nogil=True)
def _pose_backward(x, frames, scale, start, end, tip_root, tip_towards, tip_length, c, rot,
                   tip, ga, gb, grot, gtrans, gx):  # pragma: no cover - compiled
    """The gradient in the features gx (L, D) of one whose gradients in the capsules' ends
    ga, gb (L, K, 3) and the object's pose grot (L, 3, 3), gtrans (L, 3) are given, back
    through ``_pose`` (the radii depend on the sizes only, which are not differentiated)."""
    nj = 22
    nt = tip_root.shape[0]
    gt = np.empty((nt, 3), dtype=x.dtype)
    for fi in range(x.shape[0]):
        s = scale[fi // frames]
        gx[fi, :] = c[0]
        gt[:] = c[0]
        for k in range(start.shape[0]):
            e = end[k]
            for i in range(3):
                gx[fi, 3 * start[k] + i] += ga[fi, k, i]
                if e < nj:
                    gx[fi, 3 * e + i] += gb[fi, k, i]
                else:
                    gt[e - nj, i] += gb[fi, k, i]
        for ti in range(nt):
            p, q = 3 * tip_root[ti], 3 * tip_towards[ti]
            m = tip_length[ti] * s
            ux, uy, uz, n = tip[fi, ti, 0], tip[fi, ti, 1], tip[fi, ti, 2], tip[fi, ti, 3]
            gux, guy, guz = m * gt[ti, 0], m * gt[ti, 1], m * gt[ti, 2]
            # d / max(|d|, eps): the normalisation's Jacobian, or a plain division when clamped
            proj = ux * gux + uy * guy + uz * guz if n > c[4] else c[0]
            gd = ((gux - ux * proj) / n, (guy - uy * proj) / n, (guz - uz * proj) / n)
            for i in range(3):
                gx[fi, p + i] += gt[ti, i] + gd[i]
                gx[fi, q + i] -= gd[i]
        # Gram-Schmidt: x = a1 / |a1|, y = (a2 - (x.a2) x) / |.|, z = x cross y.
        o = 3 * nj
        x1, y1, z1 = rot[fi, 0, 0], rot[fi, 1, 0], rot[fi, 2, 0]
        x2, y2, z2 = rot[fi, 0, 1], rot[fi, 1, 1], rot[fi, 2, 1]
        gz = (grot[fi, 0, 2], grot[fi, 1, 2], grot[fi, 2, 2])
        # z = u x v: du += v x gz, dv += gz x u
        g1 = [grot[fi, 0, 0] + (y2 * gz[2] - z2 * gz[1]),
              grot[fi, 1, 0] + (z2 * gz[0] - x2 * gz[2]),
              grot[fi, 2, 0] + (x2 * gz[1] - y2 * gz[0])]
        g2 = (grot[fi, 0, 1] + (gz[1] * z1 - gz[2] * y1),
              grot[fi, 1, 1] + (gz[2] * x1 - gz[0] * z1),
              grot[fi, 2, 1] + (gz[0] * y1 - gz[1] * x1))
        a1x, a1y, a1z = x[fi, o], x[fi, o + 1], x[fi, o + 2]
        a2x, a2y, a2z = x[fi, o + 3], x[fi, o + 4], x[fi, o + 5]
        n1 = np.sqrt(a1x * a1x + a1y * a1y + a1z * a1z)
        dot = x1 * a2x + y1 * a2y + z1 * a2z
        px, py, pz = a2x - dot * x1, a2y - dot * y1, a2z - dot * z1
        n2 = np.sqrt(px * px + py * py + pz * pz)
        # y = p / |p|
        proj = x2 * g2[0] + y2 * g2[1] + z2 * g2[2]
        gp = ((g2[0] - x2 * proj) / n2, (g2[1] - y2 * proj) / n2, (g2[2] - z2 * proj) / n2)
        # p = a2 - (x.a2) x
        xp = x1 * gp[0] + y1 * gp[1] + z1 * gp[2]
        gx[fi, o + 3], gx[fi, o + 4], gx[fi, o + 5] = (gp[0] - x1 * xp, gp[1] - y1 * xp,
                                                       gp[2] - z1 * xp)
        g1[0] -= dot * gp[0] + xp * a2x
        g1[1] -= dot * gp[1] + xp * a2y
        g1[2] -= dot * gp[2] + xp * a2z
        # x = a1 / |a1|
        proj = x1 * g1[0] + y1 * g1[1] + z1 * g1[2]
        gx[fi, o], gx[fi, o + 1], gx[fi, o + 2] = ((g1[0] - x1 * proj) / n1,
                                                   (g1[1] - y1 * proj) / n1,
                                                   (g1[2] - z1 * proj) / n1)
        for j in range(3):
            gx[fi, o + 6 + j] = gtrans[fi, j]


def guidance_energy_features(features: torch.Tensor, scale: torch.Tensor,
                             body: tuple[np.ndarray, ...], points: torch.Tensor,
                             only: Sequence[int], ring: torch.Tensor,
                             grids: Sequence[tuple[np.ndarray, ...]], grid_of: Sequence[int],
                             holding: torch.Tensor, weights: Sequence[float], margin: float,
                             gap: float, reach: float, contact: bool
                             ) -> tuple[torch.Tensor, torch.Tensor]:
    """``guidance_energy`` of future frames given as features (B, F, D) (the 22 joints, the
    object's 6D rotation, its translation) of bodies of sizes ``scale`` (B,), and its
    gradient in those features, with no torch operation between: the capsules and the
    rotation built by one loop (``_pose``), the energy's, and the gradient taken back
    through the first by a third (``_pose_backward``). ``body``: the capsule body's tables
    (``model.body.CapsuleBody.tables``: start, end, tip root, tip towards, tip length,
    radii). -> the energy (B,), its gradient (B, F, D)."""
    bsz, f, d = features.shape
    dtype = features.dtype
    nd = np.float32 if dtype == torch.float32 else np.float64
    start, end, tip_root, tip_towards, tip_length, radii = body
    k, nt, n = start.shape[0], tip_root.shape[0], bsz * f
    x = _flat(features, dtype, n, d)
    s = _flat(scale, dtype, bsz)
    c = np.array(_CONSTANTS, dtype=nd)
    tl, rad = tip_length.astype(nd), radii.astype(nd)
    pose = (np.empty((n, k, 3), nd), np.empty((n, k, 3), nd), np.empty((n, k), nd),
            np.empty((n, 3, 3), nd), np.empty((n, 3), nd))
    tip = np.empty((n, nt, 4), nd)
    _pose(x, f, s, start, end, tip_root, tip_towards, tl, rad, c, pose[0], pose[1], pose[2],
          pose[3], pose[4], tip)
    e, (ga, gb, _, grot, gtrans) = _energy_arrays(pose, bsz, f, points, only, ring, grids,
                                                  grid_of, holding, weights, margin, gap,
                                                  reach, contact)
    gx = np.empty_like(x)
    _pose_backward(x, f, s, start, end, tip_root, tip_towards, tl, c, pose[3], tip, ga, gb,
                   grot, gtrans, gx)
    return torch.from_numpy(e), torch.from_numpy(gx).reshape(bsz, f, d)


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
    surface_within(a[None], b[None], r[None], torch.eye(3).expand(1, 1, 3, 3),
                   torch.zeros(1, 1, 3), points, [0, 1], torch.zeros(1, 3), 0.05)
    push_out(a, b, r, torch.eye(3)[None], torch.zeros(1, 3), points, 0.01, 2)
    tables = (np.array([0, 1]), np.array([1, 22]), np.array([1]), np.array([0]),
              np.array([0.1], dtype=np.float32), np.array([0.05, 0.05], dtype=np.float32))
    grid = (np.linspace(-1, 1, 8, dtype=np.float32).reshape(2, 2, 2), np.zeros(3), np.ones(3),
            np.array([[0.0] * 3, [1.0] * 3]))
    guidance_energy(a[None], b[None], r[None], torch.eye(3).expand(1, 1, 3, 3),
                    torch.zeros(1, 1, 3), points, [0, 1], torch.zeros(1, 3), [grid], [0],
                    torch.ones(1), (1.0, 1.0, 1.0, 1.0), 0.01, 0.0, 0.05, True)
    body_inside(a[None], b[None], r[None], torch.eye(3).expand(1, 1, 3, 3),
                torch.zeros(1, 1, 3), torch.zeros(1, 3), grid, (np.zeros(3), 1.0), [0])
    for carry in (True, False):
        hold(torch.eye(3)[None], torch.zeros(1, 3), torch.zeros(1, 2, 3),
             torch.eye(3).expand(1, 2, 3, 3), torch.zeros(1, 2, 3), torch.zeros(1, 2, 2, 3),
             points, 0.2, carry)
    capsules(torch.zeros(1, 1, 22, 3), torch.ones(1), tables)
    floor_heights(torch.zeros(1, 1, 22, 3), torch.ones(1), torch.zeros(22), tables)
    skeleton_sizes(torch.zeros(1, 1, 22, 3), (np.array([1]), np.array([0]), np.ones(1)))
    hand_state(torch.zeros(1, 2, 22, 3), torch.eye(3)[None], torch.zeros(1, 3), points,
               (np.array([1]), np.array([0]), np.ones(1)), 1.0, tables,
               (torch.tensor([0]), torch.tensor([0.5]), torch.tensor([[1.0, 0.0, 0.0]])),
               ([1, 16], [2, 17]), 1e-6, 0.02)
    features = torch.zeros(1, 1, 75)
    features[..., 66:72] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    guidance_energy_features(features, torch.ones(1), tables, points, [0, 1],
                             torch.zeros(1, 3), [grid], [0], torch.ones(1),
                             (1.0, 1.0, 1.0, 1.0), 0.01, 0.0, 0.05, True)
    return time.perf_counter() - t0
