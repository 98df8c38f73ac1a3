"""Contour error: exact (nearest point on the whole path) and Koren's linear estimate.

Sign convention: ``eps > 0`` when the point lies on the right of the direction of travel, which
for the counter-clockwise closed paths of this package is *outside* the contour. The direction
``(C_x, C_y)`` is defined so that ``eps * C = p* - y`` (SPEC section 3: ``C_x = eps_x / eps``):
it is the unit vector from the point to its nearest point, times ``sign(eps)``; on a smooth
stretch of path it is the left (for CCW paths: inward) normal, whichever side the point is on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .trajectory import Trajectory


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


def contour_error(path: Trajectory, points: np.ndarray) -> ContourError:
    """Exact contour error of ``points`` (shape ``(..., 2, n)``, um) with respect to ``path``.

    The nearest point is searched on the whole path (not near the reference sample), vectorised
    over all points.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim < 2 or pts.shape[-2] != 2:
        raise ValueError(f"points must have shape (..., 2, n), got {pts.shape}")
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
    """Koren's estimate ``eps ~= K_x e_x + K_y e_y`` (SPEC Eq. 9).

    Parameters
    ----------
    normal : array (2, n)
        ``(K_x, K_y)``: left normal of the reference (``-sin theta, cos theta``).
    tracking_error : array (..., 2, n)
        ``e = r_d - r`` per axis [um].
    """
    return np.einsum("...in,in->...n", tracking_error, normal)
