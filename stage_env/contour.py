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
from .trajectory import Circle, Square, Trajectory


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
    point (``fast=False``: the NumPy path through ``path.nearest``, which it equals).
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim < 2 or pts.shape[-2] != 2:
        raise ValueError(f"points must have shape (..., 2, n), got {pts.shape}")
    if isinstance(path, Circle | Square) and fast:
        flat = np.ascontiguousarray(pts.reshape(-1, 2, pts.shape[-1]))
        eps = np.empty((flat.shape[0], flat.shape[2]))
        direction = np.empty_like(flat)
        nearest = np.empty_like(flat)
        if isinstance(path, Circle):
            circle_kernel(path.center_um[0], path.center_um[1], path.radius_um, flat, eps,
                           direction, nearest)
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


_finish_c = numba.njit(cache=True, inline="always")(_finish)
_isclose_c = numba.njit(cache=True, inline="always")(_isclose)
_circle_point_c = numba.njit(cache=True, inline="always")(_circle_point)
circle_kernel = numba.njit(cache=True, nogil=True)(_circle_loop)
# for strided points (a window of a longer record), which LLVM does not vectorise by itself:
# twice as fast there; on contiguous rows the plain loop is as fast
circle_lanes_kernel = numba.njit(cache=True, nogil=True)(_circle_lanes_loop)
square_kernel = numba.njit(cache=True, nogil=True)(_square_loop)
