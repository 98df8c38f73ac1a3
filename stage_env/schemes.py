"""The four control schemes of the paper and their learning laws (paper Eqs. 5-10;
README, Model and assumptions).

- ``pi``: PI feedback alone (no learned input).
- ``ilc``: ``u_{i+1} = Q(u_i + L_e e_i)`` (Eq. 5).
- ``ilc+ccilc``: ``u_{i+1} = Q(u_i + L_e e_i + C L_eps eps_i)`` (Eq. 8 with alpha = 0).
- ``ilc+nlccilc``: ``u_{i+1} = Q(u_i + L_e e_i + (1 + Phi(eps_i)) C L_eps eps_i)`` (Eqs. 8, 10).

Array conventions: a trial of N input samples has errors at samples k = 0 ... N (shape
``(..., N + 1)``) and inputs at k = 0 ... N - 1 (shape ``(..., N)``); axes are the second-to-last
dimension where there are two.
"""

from __future__ import annotations

import numba
import numpy as np

from .gains import GainSet
from .lanes import abs8, load8_at, select_gt8, splat8, store8_at
from .params import (
    ALPHA,
    DELTA_UM,
    KD_EPS,
    KD_X,
    KI_X,
    KP_EPS,
    KP_X,
    gain_row,
)
from .plant import FS_HZ
from .qfilter import check_length, filtfilt_row, q_filter
from .registry import get_scheme

#: the sample time [s] of the learning function's integral term
TS_S = 1.0 / FS_HZ
def nonlinear_gain(eps: np.ndarray, alpha, delta_um) -> np.ndarray:
    """``Phi(eps) = alpha (1 - delta / |eps|)`` for ``|eps| > delta``, else 0 (Eq. 10).

    Computed as ``alpha * max(0, 1 - delta / max(|eps|, delta))``, the same numbers without a
    division by zero (for delta = 0: alpha wherever eps != 0).
    """
    a = np.abs(eps)
    if np.all(np.asarray(delta_um) > 0):
        return alpha * np.maximum(0.0, 1.0 - delta_um / np.maximum(a, delta_um))
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = alpha * (1.0 - delta_um / a)
    return np.where(a > delta_um, phi, 0.0)


def pd_lead(e: np.ndarray, kp: np.ndarray | float, kd: np.ndarray | float) -> np.ndarray:
    """PD learning function with one-sample lead: ``kp e(k+1) + kd (e(k+1) - e(k))``.

    ``e`` has N + 1 samples along the last axis; the result has N (k = 0 ... N - 1).
    """
    return (kp + kd) * e[..., 1:] - kd * e[..., :-1]


def integral_lead(e: np.ndarray, ki: np.ndarray | float, ts_s: float = TS_S) -> np.ndarray:
    """The learning function's integral term with one-sample lead: ``ki Ts sum_{j=1}^{k+1}
    e(j)`` (``ki`` in V/(um s), ``Ts = ts_s`` the sample time); ``e`` has N + 1 samples, the
    result N."""
    return (ki * ts_s) * np.cumsum(e[..., 1:], axis=-1)


def learning_response(w_rad: np.ndarray, kp: float, kd: float, ki: float = 0.0,
                      ts_s: float = TS_S) -> np.ndarray:
    """The frequency response of ``pd_lead`` + ``integral_lead``, ``L(e^jw) = (kp + kd) z - kd
    + ki Ts z / (1 - z^-1)`` with ``z = e^jw`` (``w_rad`` in rad/sample; the integral term is
    singular at w = 0)."""
    z = np.exp(1j * np.asarray(w_rad, dtype=float))
    out = (kp + kd) * z - kd
    if ki:
        out = out + (ki * ts_s) * z / (1.0 - 1.0 / z)
    return out




def _update_row(code, g, u, e, eps, direction, ts, out):
    """Paper Eqs. 5, 8, 10 for one run before Q: ``out (2, N)`` from ``u (2, N)``, ``e (2, N+1)``,
    ``eps (N+1)``, ``direction (2, N+1)`` and the gain row ``g`` (``params.GAIN_COLUMNS``; 9
    entries: no integral term); ``code``: the scheme's (``registry.Scheme.code``: 0 the error
    alone, 1 with the contour error's PD term, 2 with its nonlinear gain). The operations of
    ``learning_update`` (and ``EnvBatch._update``), in their order, so the same numbers
    bit for bit. The nonlinear gain's samples (a division
    each) go 8 at a time where the lanes exist (``_cc_lanes``, compiled): the same operations
    lane by lane, so the same numbers."""
    n = u.shape[1]
    for a in range(2):
        kp = g[KP_X + a]
        kd = g[KD_X + a]
        kpkd = kp + kd
        for j in range(n):
            out[a, j] = kpkd * e[a, j + 1] - kd * e[a, j] + u[a, j]
        if g.shape[0] > KI_X and g[KI_X + a] != 0.0:
            ki_ts = g[KI_X + a] * ts
            s = 0.0
            for j in range(n):
                s += e[a, j + 1]
                out[a, j] += ki_ts * s
    if code == 0:
        return
    ckp = g[KP_EPS]
    ckd = g[KD_EPS]
    cc = ckp + ckd
    alpha = g[ALPHA]
    delta = g[DELTA_UM]
    full = 0
    if code == 2 and delta > 0.0 and _cc_lanes is not None:  # None: the scalar loop (a test)
        full = n - n % 8
        _cc_lanes(cc, ckd, alpha, delta, eps, direction, out, full)
    for j in range(full, n):
        s = cc * eps[j + 1] - ckd * eps[j]
        if code == 2:
            ae = abs(eps[j + 1])
            if delta > 0.0:
                phi = alpha * max(0.0, 1.0 - delta / max(ae, delta))
            else:
                phi = alpha * (1.0 - delta / ae) if ae > delta else 0.0
            s = s * (1.0 + phi)
        out[0, j] += direction[0, j + 1] * s
        out[1, j] += direction[1, j + 1] * s


def _cc_lanes_loop(cc, ckd, alpha, delta, eps, direction, out, full):
    """The cross-coupled terms of ``_update_row`` (``ilc+nlccilc``, ``delta > 0``) for samples
    ``0 ... full - 1`` (a multiple of 8), 8 at a time (``lanes.Lanes8``): each ``max(a, b)`` as
    Numba's (``b if b > a else a``), every operation in the scalar loop's order."""
    vcc, vckd, va, vd = splat8(cc), splat8(ckd), splat8(alpha), splat8(delta)
    one = splat8(1.0)
    zero = splat8(0.0)
    x0, x1, d0, d1 = out[0], out[1], direction[0], direction[1]
    for j in range(0, full, 8):
        e1 = load8_at(eps, j + 1)
        s = vcc * e1 - vckd * load8_at(eps, j)
        ae = abs8(e1)
        w = one - vd / select_gt8(vd, ae, vd, ae)
        s = s * (one + va * select_gt8(w, zero, w, zero))
        store8_at(x0, j, load8_at(x0, j) + load8_at(d0, j + 1) * s)
        store8_at(x1, j, load8_at(x1, j) + load8_at(d1, j + 1) * s)


def _learning_update_loop(code, g, rows, ts, qf, out):
    """``learning_update`` of every run (``rows = (u, e, eps, direction)``, each with a leading
    axis of runs) with one gain row ``g`` and one Q filter ``qf = (b, a, zi, ends)``
    (``qfilter.q_ends``): ``_update_row``, then ``qfilter.filtfilt_row`` per axis."""
    u, e, eps, direction = rows
    b, a, zi, ends = qf
    n = u.shape[2]
    v = np.empty((2, n))
    ext = np.empty(n + ends[0] + ends[1])
    z = np.empty(zi.shape[0])
    for r in range(u.shape[0]):
        update_row(code, g, u[r], e[r], eps[r], direction[r], ts, v)
        for ax in range(2):
            filtfilt_row(b, a, zi, ends, v[ax], ext, z, out[r, ax])


_cc_lanes = numba.njit(cache=True, nogil=True)(_cc_lanes_loop)
#: ``update_row(code, g, u, e, eps, direction, ts, out)``: one run's update before Q, compiled
update_row = numba.njit(cache=True, nogil=True)(_update_row)
_learning_update_c = numba.njit(cache=True, nogil=True)(_learning_update_loop)


def learning_update(
    scheme: str,
    gains: GainSet,
    u: np.ndarray,
    e: np.ndarray,
    eps: np.ndarray,
    direction: np.ndarray,
    fast: bool = True,
    fs_hz: float = FS_HZ,
    period: float = 0.0,
) -> np.ndarray:
    """The next trial's learned input (paper Eqs. 5, 7, 8, 10).

    Parameters
    ----------
    scheme : str
        A registered scheme (``registry``) of the PD-type family, or the feedback alone.
    gains : GainSet
    u : array (..., 2, N)
        This trial's learned input [V].
    e : array (..., 2, N + 1)
        Measured tracking error ``r_d - r`` [um].
    eps : array (..., N + 1)
        Contour error [um] (exact or linear estimate).
    direction : array (..., 2, N + 1)
        ``(C_x, C_y)`` per sample.
    fast : bool
        One compiled call (default) or the NumPy operations (the reference path); the same
        numbers.
    fs_hz : float
        The sample rate (the Q filter's cutoff and the integral term's sample time).
    period : float
        The path's period in samples: Q extends the trial's end by it (``qfilter``; 0 mirrors
        the end).

    Returns
    -------
    array (..., 2, N)
        ``u_{i+1}`` [V]; zeros for ``pi``.
    """
    law = get_scheme(scheme)
    if not law.learns:
        return np.zeros_like(u)
    if law.norm_optimal:
        raise ValueError(f"{scheme} is a norm-optimal law (stage_env.noilc), not a PD-type update")
    q = q_filter(gains.q_cutoff_hz, gains.q_order, fs_hz, float(period))
    ts = 1.0 / fs_hz
    if fast and u.ndim in (2, 3):
        # one compiled call: the same operations in the same order (bit for bit)
        check_length(u.shape[-1], q.ends)
        lead = u.shape[:-2]
        n = u.shape[-1]

        def rows(x, m):
            # (runs, ...) rows of x, broadcast over the runs if it has fewer leading axes
            if x.shape[:-m] != lead:
                x = np.broadcast_to(x, (*lead, *x.shape[-m:]))
            return np.ascontiguousarray(x, dtype=float).reshape(-1, *x.shape[-m:])

        g = gain_row(gains)
        out = np.empty((int(np.prod(lead, dtype=np.int64)), 2, n))
        _learning_update_c(law.code, g,
                           (rows(u, 2), rows(e, 2), rows(eps, 1), rows(direction, 2)), ts,
                           (q.b, q.a, q.zi, q.ends), out)
        return out.reshape(u.shape)
    kp = np.asarray(gains.kp)[:, None]
    kd = np.asarray(gains.kd)[:, None]
    v = u + pd_lead(e, kp, kd)
    if any(gains.ki):
        v = v + integral_lead(e, np.asarray(gains.ki)[:, None], ts)
    if law.cross_coupled:
        s = pd_lead(eps, gains.kp_eps, gains.kd_eps)
        if law.nonlinear:
            s = s * (1.0 + nonlinear_gain(eps[..., 1:], gains.alpha, gains.delta_um))
        v = v + direction[..., 1:] * s[..., None, :]
    return q.apply(v)
