"""Contour error: exact (nearest point on the whole path) and Koren's linear estimate.

Sign convention: ``eps > 0`` when the point lies on the right of the direction of travel, which
for the counter-clockwise closed paths of this package is *outside* the contour. The direction
``(C_x, C_y)`` is defined so that ``eps * C = p* - y`` (the paper's text after Eq. 9: ``C_x = eps_x / eps``):
it is the unit vector from the point to its nearest point, times ``sign(eps)``; on a smooth
stretch of path it is the left (for CCW paths: inward) normal, whichever side the point is on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .lanes import load8_at, neg8, select_ge8, select_gt8, splat8, sqrt8, store8_at
from .records import Segments
from .trajectory import Circle, Polyline, Square, Trajectory

#: the rings of grid cells the nearest-segment search tries before it turns to the groups of
#: runs (``_scan_groups``): a point within about 2 cells of the path is proven in them, and one
#: further off would search ``(distance / cell)^2`` cells (a point 1 um off a Lissajous figure
#: of 20,000 segments, cells of 0.03 um: some 4,000 cells, 40 us)
RINGS = 2


@dataclass(frozen=True)
class ContourError:
    """Contour error of points ``(..., 2, n)``.

    Attributes
    ----------
    eps : array (..., n)
        Signed contour error [um], positive outside (right of travel).
    direction : array (..., 2, n)
        ``(C_x, C_y)``, unit vectors with ``eps * direction = nearest - points``.
    nearest : array (..., 2, n)
        Nearest point ``p*`` on the path [um].
    """

    eps: np.ndarray
    direction: np.ndarray
    nearest: np.ndarray


def contour_error(path: Trajectory, points: np.ndarray, fast: bool = True) -> ContourError:
    """Exact contour error of ``points`` (shape ``(..., 2, n)``, um) with respect to ``path``.

    The nearest point is searched on the whole path (not near the reference sample), vectorised
    over all points. For circles and squares a compiled kernel evaluates the closed-form nearest
    point, and for polylines (Lissajous figures, sampled paths) a compiled search of the
    segments' grid (``fast=False``: the NumPy path through ``path.nearest``, which they equal).
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim < 2 or pts.shape[-2] != 2:
        raise ValueError(f"points must have shape (..., 2, n), got {pts.shape}")
    if isinstance(path, Circle | Square | Polyline) and fast:
        flat = np.ascontiguousarray(pts.reshape(-1, 2, pts.shape[-1]))
        eps = np.empty((flat.shape[0], flat.shape[2]))
        direction = np.empty_like(flat)
        nearest = np.empty_like(flat)
        if isinstance(path, Circle):
            circle_kernel(path.center_um[0], path.center_um[1], path.radius_um, flat, eps,
                           direction, nearest)
        elif isinstance(path, Polyline):
            polyline_kernel(path.segments, flat, eps, direction, nearest)
        else:
            square_kernel(path.center_um[0], path.center_um[1], path.side_um / 2, flat, eps,
                           direction, nearest)
        return ContourError(eps.reshape(pts.shape[:-2] + pts.shape[-1:]),
                            direction.reshape(pts.shape), nearest.reshape(pts.shape))
    lead = pts.shape[:-2]
    n = pts.shape[-1]
    flat = pts if not lead else pts.reshape(-1, 2, n).transpose(1, 0, 2).reshape(2, -1)
    p_star, normal = path.nearest(flat)
    v = p_star - flat
    dist = np.hypot(v[0], v[1])
    # Right of travel (v along +left normal) -> positive.
    side = np.where(v[0] * normal[0] + v[1] * normal[1] >= 0, 1.0, -1.0)
    eps = side * dist
    if dist.all():
        direction = v / eps
    else:
        safe = np.where(dist > 0, dist, 1.0)
        direction = np.where(dist > 0, v / (side * safe), normal)

    def back(a: np.ndarray) -> np.ndarray:
        if not lead:
            return a
        return a.reshape(2, -1, n).transpose(1, 0, 2).reshape((*lead, 2, n))

    return ContourError(eps=eps.reshape((*lead, n)), direction=back(direction), nearest=back(p_star))


def linear_contour_error(normal: np.ndarray, tracking_error: np.ndarray) -> np.ndarray:
    """Koren's estimate ``eps ~= K_x e_x + K_y e_y`` (paper Eq. 9).

    Parameters
    ----------
    normal : array (2, n)
        ``(K_x, K_y)``: left normal of the reference (``-sin theta, cos theta``).
    tracking_error : array (..., 2, n)
        ``e = r_d - r`` per axis [um].
    """
    return np.einsum("...in,in->...n", tracking_error, normal)


def _finish(p, q, nrm, out, r, k):
    """Sign, direction and nearest point of point ``p = (px, py)`` with nearest point ``q`` and
    left normal ``nrm``, written at (r, k) of ``out = (eps, direction, nearest)``."""
    px, py = p
    qx, qy = q
    nx, ny = nrm
    out_eps, out_dir, out_near = out
    vx = qx - px
    vy = qy - py
    dist = np.sqrt(vx * vx + vy * vy)
    side = 1.0 if vx * nx + vy * ny >= 0 else -1.0
    e = side * dist
    out_eps[r, k] = e
    if dist > 0:
        out_dir[r, 0, k] = vx / e
        out_dir[r, 1, k] = vy / e
    else:
        out_dir[r, 0, k] = nx
        out_dir[r, 1, k] = ny
    out_near[r, 0, k] = qx
    out_near[r, 1, k] = qy


def _circle_point(cx, cy, radius, pts, out_eps, out_dir, out_near, r, k):
    """Nearest point on the circle of point ``pts[r, :, k]``; writes the outputs at (r, k)."""
    px = pts[r, 0, k]
    py = pts[r, 1, k]
    dx = px - cx
    dy = py - cy
    rho = np.sqrt(dx * dx + dy * dy)
    if rho > 0:
        ux = dx / rho
        uy = dy / rho
    else:
        ux = 1.0
        uy = 0.0
    _finish_c((px, py), (cx + radius * ux, cy + radius * uy), (-ux, -uy),
              (out_eps, out_dir, out_near), r, k)


def _circle_loop(cx, cy, radius, pts, out_eps, out_dir, out_near):
    """The circle's exact contour error of ``pts (M, 2, n)``, point by point."""
    for r in range(pts.shape[0]):
        for k in range(pts.shape[2]):
            _circle_point_c(cx, cy, radius, pts, out_eps, out_dir, out_near, r, k)


def _circle_lanes_loop(cx, cy, radius, pts, out_eps, out_dir, out_near):
    """``_circle_loop`` 8 samples at a time (``lanes.Lanes8``; the last ``n % 8`` one by one):
    the operations of ``_circle_point`` and ``_finish`` lane by lane, in their order, with
    selects for their branches, so the same numbers bit for bit; the two square roots and four
    divisions per point then run 8 wide."""
    zero = splat8(0.0)
    one = splat8(1.0)
    mone = splat8(-1.0)
    vcx = splat8(cx)
    vcy = splat8(cy)
    vr = splat8(radius)
    n = pts.shape[2]
    full = n - n % 8
    for r in range(pts.shape[0]):
        xs, ys = pts[r, 0], pts[r, 1]
        e_out, dx_out, dy_out, qx_out, qy_out = (out_eps[r], out_dir[r, 0], out_dir[r, 1],
                                                 out_near[r, 0], out_near[r, 1])
        for k in range(0, full, 8):
            px = load8_at(xs, k)
            py = load8_at(ys, k)
            dx = px - vcx
            dy = py - vcy
            rho = sqrt8(dx * dx + dy * dy)
            ux = select_gt8(rho, zero, dx / rho, one)
            uy = select_gt8(rho, zero, dy / rho, zero)
            qx = vcx + vr * ux
            qy = vcy + vr * uy
            nx = neg8(ux)
            ny = neg8(uy)
            # _finish
            vx = qx - px
            vy = qy - py
            dist = sqrt8(vx * vx + vy * vy)
            e = select_ge8(vx * nx + vy * ny, zero, one, mone) * dist
            store8_at(e_out, k, e)
            store8_at(dx_out, k, select_gt8(dist, zero, vx / e, nx))
            store8_at(dy_out, k, select_gt8(dist, zero, vy / e, ny))
            store8_at(qx_out, k, qx)
            store8_at(qy_out, k, qy)
        for k in range(full, n):
            _circle_point_c(cx, cy, radius, pts, out_eps, out_dir, out_near, r, k)


def _isclose(a, b):
    return abs(a - b) <= 1e-8 + 1e-5 * abs(b)


def _square_loop(cx, cy, h, pts, out_eps, out_dir, out_near):
    for r in range(pts.shape[0]):
        for k in range(pts.shape[2]):
            px = pts[r, 0, k]
            py = pts[r, 1, k]
            dx = px - cx
            dy = py - cy
            ax = abs(dx)
            ay = abs(dy)
            if ax > h or ay > h:
                qx = min(max(dx, -h), h)
                qy = min(max(dy, -h), h)
            elif (h - ax) <= (h - ay):
                qx = h if dx >= 0 else -h
                qy = dy
            else:
                qx = dx
                qy = h if dy >= 0 else -h
            nx = -np.sign(qx) if _isclose_c(abs(qx), h) else 0.0
            ny = -np.sign(qy) if _isclose_c(abs(qy), h) else 0.0
            nn = np.sqrt(nx * nx + ny * ny)
            _finish_c((px, py), (qx + cx, qy + cy), (nx / nn, ny / nn), (out_eps, out_dir, out_near),
                      r, k)


def _segment_d2(g: Segments, i, px, py):
    """Squared distance from ``(px, py)`` to segment ``i`` of ``g``, and the segment's
    parameter ``t`` in [0, 1] of the nearest point (``Polyline.nearest``'s arithmetic)."""
    ax = g.vertex[i, 0]
    ay = g.vertex[i, 1]
    sx = g.step[i, 0]
    sy = g.step[i, 1]
    t = ((px - ax) * sx + (py - ay) * sy) * g.inv_len2[i]
    t = min(max(t, 0.0), 1.0)
    dx = px - (ax + t * sx)
    dy = py - (ay + t * sy)
    return dx * dx + dy * dy, t


def _scan_run(g: Segments, j, px, py, bi, best):
    """The best ``(segment, squared distance)`` after run ``j`` of ``g``, from ``(bi, best)``
    (ties: the lowest index); a run whose box is further than ``best`` is passed over."""
    b = g.run_box[j]
    dx = max(b[0] - px, 0.0, px - b[2])
    dy = max(b[1] - py, 0.0, py - b[3])
    if dx * dx + dy * dy > best:
        return bi, best
    first = j * g.run
    for i in range(first, min(first + g.run, g.vertex.shape[0])):
        d2, _ = _segment_d2_c(g, i, px, py)
        if d2 < best or (d2 == best and i < bi):
            best = d2
            bi = i
    return bi, best


def _scan_cell(g: Segments, c, px, py, bi, best):
    """``_scan_run`` over the runs listed in grid cell ``c``."""
    for q in range(g.grid_start[c], g.grid_start[c + 1]):
        bi, best = _scan_run_c(g, g.grid_runs[q], px, py, bi, best)
    return bi, best


def _box_d2(b, px, py):
    """Squared distance from ``(px, py)`` to the box ``b`` (x min, y min, x max, y max)."""
    dx = max(b[0] - px, 0.0, px - b[2])
    dy = max(b[1] - py, 0.0, py - b[3])
    return dx * dx + dy * dy


def _scan_groups(g: Segments, px, py, bi, best):
    """The segment nearest to ``(px, py)``, from ``(bi, best)``, over every group of runs: the
    runs of the group of nearest box first (a near bound), then those of every group and run
    whose box is not further than the best so far (ties: the lowest index, as ``_scan_run``)."""
    groups = g.group_box.shape[0]
    runs = g.run_box.shape[0]
    near = 0
    near_d2 = np.inf
    for k in range(groups):
        d2 = _box_d2_c(g.group_box[k], px, py)
        if d2 < near_d2:
            near_d2 = d2
            near = k
    for k in range(groups + 1):
        q = near if k == 0 else k - 1
        if k > 0 and (q == near or _box_d2_c(g.group_box[q], px, py) > best):
            continue
        for j in range(q * g.group, min((q + 1) * g.group, runs)):
            bi, best = _scan_run_c(g, j, px, py, bi, best)
    return bi


def _nearest_segment(g: Segments, px, py):
    """The segment of ``g`` nearest to the finite point ``(px, py)`` (ties: the lowest index).

    The grid's cells are searched ring by ring around the point's cell (the runs of segments
    they list, each passed over where its box is further than the best so far) until the best
    squared distance is below that to every cell not searched yet, which proves it. A point
    further from the grid than the grid's size, or not proven within ``RINGS`` rings, is found
    by ``_scan_groups`` instead."""
    best = np.inf
    bi = 0
    nx = g.grid_nx
    ny = g.grid_ny
    fx = (px - g.grid_x0) / g.grid_cell
    fy = (py - g.grid_y0) / g.grid_cell
    if not (-nx <= fx <= 2 * nx and -ny <= fy <= 2 * ny):
        return _scan_groups_c(g, px, py, bi, best)
    ix = int(np.floor(fx))
    iy = int(np.floor(fy))
    r = max(0, -ix, ix - (nx - 1), -iy, iy - (ny - 1))  # the first ring that meets the grid
    while True:
        if r == 0:
            bi, best = _scan_cell_c(g, iy * nx + ix, px, py, bi, best)
        else:
            for jy in range(max(iy - r, 0), min(iy + r, ny - 1) + 1):
                step = 1 if jy == iy - r or jy == iy + r else 2 * r
                for jx in range(ix - r, ix + r + 1, step):
                    if 0 <= jx < nx:
                        bi, best = _scan_cell_c(g, jy * nx + jx, px, py, bi, best)
        left = ix - r <= 0
        right = ix + r >= nx - 1
        low = iy - r <= 0
        high = iy + r >= ny - 1
        if left and right and low and high:
            return bi
        bound = np.inf  # the distance to the nearest cell not searched yet
        if not left:
            bound = min(bound, px - (g.grid_x0 + (ix - r) * g.grid_cell))
        if not right:
            bound = min(bound, g.grid_x0 + (ix + r + 1) * g.grid_cell - px)
        if not low:
            bound = min(bound, py - (g.grid_y0 + (iy - r) * g.grid_cell))
        if not high:
            bound = min(bound, g.grid_y0 + (iy + r + 1) * g.grid_cell - py)
        if best < bound * bound:
            return bi
        r += 1
        if r > RINGS:
            return _scan_groups_c(g, px, py, bi, best)


def _polyline_loop(g, pts, out_eps, out_dir, out_near):
    """The polyline's exact contour error of ``pts (M, 2, n)``, point by point: the nearest
    segment (``_nearest_segment``), then ``Polyline.nearest``'s point and normal; a point that
    is not finite gets NaN."""
    m = g.vertex.shape[0]
    for r in range(pts.shape[0]):
        for k in range(pts.shape[2]):
            px = pts[r, 0, k]
            py = pts[r, 1, k]
            if not (np.isfinite(px) and np.isfinite(py)):
                out_eps[r, k] = np.nan
                for a in range(2):
                    out_dir[r, a, k] = np.nan
                    out_near[r, a, k] = np.nan
                continue
            i = _nearest_segment_c(g, px, py)
            _, t = _segment_d2_c(g, i, px, py)
            tx = g.tangent[i, 0]
            ty = g.tangent[i, 1]
            if t <= 0.0:
                tx += g.tangent[(i - 1) % m, 0]
                ty += g.tangent[(i - 1) % m, 1]
            if t >= 1.0:
                tx += g.tangent[(i + 1) % m, 0]
                ty += g.tangent[(i + 1) % m, 1]
            size = np.sqrt(tx * tx + ty * ty)
            if size < 1e-9:  # the path turns back on itself: the segment's own tangent
                tx = g.tangent[i, 0]
                ty = g.tangent[i, 1]
                size = 1.0
            tx /= size
            ty /= size
            q = (g.vertex[i, 0] + t * g.step[i, 0], g.vertex[i, 1] + t * g.step[i, 1])
            _finish_c((px, py), q, (-ty, tx), (out_eps, out_dir, out_near), r, k)


_finish_c = numba.njit(cache=True, inline="always")(_finish)
_segment_d2_c = numba.njit(cache=True, inline="always")(_segment_d2)
_scan_run_c = numba.njit(cache=True, inline="always")(_scan_run)
_scan_cell_c = numba.njit(cache=True, inline="always")(_scan_cell)
_box_d2_c = numba.njit(cache=True, inline="always")(_box_d2)
# inlined although a point near the path never reaches it: a call that takes the segments'
# record, even one not made, costs every point of the kernel about 100 ns (the record's arrays
# are reference-counted around each inlined search), 2-3x the whole search on a coarse path
_scan_groups_c = numba.njit(cache=True, inline="always")(_scan_groups)
_nearest_segment_c = numba.njit(cache=True, inline="always")(_nearest_segment)
polyline_kernel = numba.njit(cache=True, nogil=True)(_polyline_loop)
_isclose_c = numba.njit(cache=True, inline="always")(_isclose)
_circle_point_c = numba.njit(cache=True, inline="always")(_circle_point)
circle_kernel = numba.njit(cache=True, nogil=True)(_circle_loop)
# for strided points (a window of a longer record), which LLVM does not vectorise by itself:
# twice as fast there; on contiguous rows the plain loop is as fast
circle_lanes_kernel = numba.njit(cache=True, nogil=True)(_circle_lanes_loop)
square_kernel = numba.njit(cache=True, nogil=True)(_square_loop)
