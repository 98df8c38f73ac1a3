"""Norm-optimal ILC (Amann, Owens and Rogers) and its cross-coupled form (after Barton and
Alleyne), on the nominal lifted model, matrix-free.

The lifted model of a trial is the nominal closed-loop process sensitivity P of each axis (the
map from the learned feedforward to the position, through the PI loop), lower-triangular
Toeplitz: ``e_{i+1} = e_i - P (u_{i+1} - u_i)`` on samples 1 ... N, with ``u`` on samples
0 ... N-1 (``stage_env.lifted``'s convention).

``noilc`` (per axis): ``u_{i+1} = u_i + du`` with ``du`` minimising

    w_e ||e_i - P du||^2 + w_du ||du||^2 + w_u ||u_i + du||^2,

that is ``(w_e P^T P + (w_du + w_u) I) du = w_e P^T e_i - w_u u_i``.

``ccnoilc`` (both axes at once): the contour error of the next trial linearised with this
trial's contour direction ``C = (C_x, C_y)`` per sample (as CCILC does), ``eps_{i+1} ~ C_x
e_x,i+1 + C_y e_y,i+1``, and ``du = (du_x, du_y)`` minimising

    w_c ||eps_{i+1}||^2 + w_x ||e_x,i+1||^2 + w_y ||e_y,i+1||^2 + w_du ||du||^2 (+ w_u ||u + du||^2),

whose normal equations couple the axes through ``w_c P_x^T C_x C_y P_y``; with ``w_c = 0`` they
are two ``noilc`` problems.

Both are solved exactly by the two-sweep (Riccati) form of norm-optimal ILC: the update is
the finite-horizon LQ tracking problem on the model's state space (``x_{t+1} = A x_t + B du_t``,
output ``C x_t`` at sample t, ``x_0 = 0``) with the output-error weight of each sample (``w_e``;
for ``ccnoilc`` the 2 x 2 matrix ``diag(w_x, w_y) + w_c c_t c_t^T`` of that sample's contour
direction), so a backward sweep (the Riccati matrix, its feedback gain and the adjoint of the
error) and a forward sweep (the model driven by the optimal input change) give it, in
compiled calls whose cost is linear in the trial length (``_lq_sweep``). The Riccati part
depends on the weights alone; ``noilc``'s weight is the same at every sample, so each
``Process`` keeps its sweeps from trial to trial, while ``ccnoilc``'s follows the measured
contour direction and is swept every trial. No lifted matrix is formed; ``Process.dense`` is
for the tests, which hold the sweep to the dense lifted solution.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import signal

from .feedback import closed_loop
from .gains import NormOptimalWeights
from .model import Model
from .qfilter import iir_rows, q_filter
from .registry import get_scheme

__all__ = ["NormOptimalWeights", "Process", "ccnoilc_update", "input_map", "lifted_factors",
           "nominal_factors", "nominal_processes", "noilc_update", "norm_optimal_update"]

class Process:
    """The lifted process sensitivity ``P`` (N x N) of one axis as an operator, and its state
    space for the sweeps.

    Parameters
    ----------
    b, a : array
        The discrete closed-loop process sensitivity in powers of z^-1 (``b[0] == 0``).
    n : int
        Samples of the learned input (N).
    """

    def __init__(self, b: np.ndarray, a: np.ndarray, n: int) -> None:
        self.b, self.a, self.n = np.asarray(b, float), np.asarray(a, float), int(n)
        m = max(self.a.size, self.b.size)
        # the compiled lfilter's form (``qfilter.iir_rows``): a[0] = 1, b as long as a
        self._b = np.zeros(m)
        self._b[:self.b.size] = self.b / self.a[0]
        self._a = np.zeros(m)
        self._a[:self.a.size] = self.a / self.a[0]
        self._zi = np.zeros((1, m - 1))
        if self._b[0] != 0.0:
            raise ValueError("the process sensitivity must be strictly proper (b[0] == 0)")
        #: ``(A, B, C)``: ``x_{t+1} = A x_t + B u_t``, ``y_t = C x_t`` (controllable canonical
        #: form; no feedthrough, as ``b[0] == 0``)
        # b[1:] and a in descending powers of z are the same transfer function
        a_ss, b_ss, c_ss, _ = signal.tf2ss(self._b[1:], self._a)
        self.ss = (np.ascontiguousarray(a_ss), np.ascontiguousarray(b_ss), np.ascontiguousarray(c_ss))
        self._riccati: dict[tuple[float, float, int], tuple[np.ndarray, np.ndarray]] = {}

    def riccati(self, w_e: float, reg: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The Riccati sweep (``_riccati_loop``) of ``n`` samples of the error weight ``w_e``
        (the same at every sample) and ``reg``: computed once per pair of weights and kept
        (the last ``RICCATI_CACHE``), since it depends on nothing a trial measures."""
        key = (float(w_e), float(reg), int(n))
        if key not in self._riccati:
            if len(self._riccati) >= RICCATI_CACHE:
                del self._riccati[next(iter(self._riccati))]  # the oldest
            self._riccati[key] = _riccati_gains(self.ss, np.full((n, 1, 1), float(w_e)), reg)
        return self._riccati[key]

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """``P u``: the output on samples 1 ... N of the input on samples 0 ... N-1."""
        x = np.zeros((1, self.n + 1))
        x[0, :self.n] = u
        iir_rows(self._b[None], self._a[None], self._zi, x, x, False)
        return x[0, 1:]

    def adjoint(self, v: np.ndarray) -> np.ndarray:
        """``P^T v`` (P is Toeplitz: ``P^T = J P J``)."""
        return self(v[::-1])[::-1]

    def dense(self) -> np.ndarray:
        """The N x N matrix (for tests and short trials)."""
        return np.column_stack([self(col) for col in np.eye(self.n)])


def _block_diagonal(px: Process, py: Process):
    """The two axes' state spaces as one (``A``, ``B`` (nx, 2), ``C`` (2, nx))."""
    (ax, bx, cx), (ay, by, cy) = px.ss, py.ss
    nx, ny = ax.shape[0], ay.shape[0]
    a = np.zeros((nx + ny, nx + ny))
    a[:nx, :nx], a[nx:, nx:] = ax, ay
    b = np.zeros((nx + ny, 2))
    b[:nx, 0], b[nx:, 1] = bx[:, 0], by[:, 0]
    c = np.zeros((2, nx + ny))
    c[0, :nx], c[1, nx:] = cx[0], cy[0]
    return a, b, c


def _ct_w_loop(c, w_t, cw):
    """``C^T W_t`` into ``cw (nx, m)`` (``c (m, nx)``, ``w_t (m, m)``): the error's weight at
    one sample, which the Riccati sweep and the adjoint sweep both read."""
    for i in range(c.shape[1]):
        for j in range(c.shape[0]):
            acc = 0.0
            for k in range(c.shape[0]):
                acc += c[k, i] * w_t[k, j]
            cw[i, j] = acc


_ct_w = numba.njit(cache=True, nogil=True, inline="always")(_ct_w_loop)


def _riccati_loop(a, b, c, w, reg, gain, ginv):
    """The backward Riccati sweep of ``_lq_sweep`` (what does not depend on the trial's input
    or error): the gains ``K_t`` into ``gain (N, m, nx)`` and ``G^-1`` into ``ginv (N, m, m)``
    (``G = reg I + B^T S B``), for the model ``x_{t+1} = A x_t + B du_t``, ``y_t = C x_t``
    and the error weights ``w (N, m, m)`` on samples 1 ... N (row t - 1); ``m`` is 1 or 2.
    ``S_t`` is the cost-to-go's matrix (``x^T S x - 2 s^T x``), ``K_t = G^-1 B^T S A``, and
    ``S_t = A^T S A - (B^T S A)^T K_t + C^T W_t C``. Written out in loops: the matrices are a few
    states wide."""
    n = w.shape[0]
    nx = a.shape[0]
    m = b.shape[1]
    S = np.zeros((nx, nx))
    sa = np.empty((nx, nx))  # S A
    sb = np.empty((nx, m))  # S B
    bsa = np.empty((m, nx))  # B^T S A
    g = np.empty((m, m))
    cw = np.empty((nx, m))  # C^T W_t
    s_new = np.empty((nx, nx))
    for t in range(n, -1, -1):
        if t < n:  # the gain of du_t against the cost-to-go from t + 1 (S)
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for k in range(nx):
                        acc += S[i, k] * a[k, j]
                    sa[i, j] = acc
                for j in range(m):
                    acc = 0.0
                    for k in range(nx):
                        acc += S[i, k] * b[k, j]
                    sb[i, j] = acc
            for i in range(m):
                for j in range(nx):
                    acc = 0.0
                    for k in range(nx):
                        acc += b[k, i] * sa[k, j]
                    bsa[i, j] = acc
                for j in range(m):
                    acc = reg if i == j else 0.0
                    for k in range(nx):
                        acc += b[k, i] * sb[k, j]
                    g[i, j] = acc
            if m == 1:
                ginv[t, 0, 0] = 1.0 / g[0, 0]
            else:
                det = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]
                ginv[t, 0, 0], ginv[t, 1, 1] = g[1, 1] / det, g[0, 0] / det
                ginv[t, 0, 1], ginv[t, 1, 0] = -g[0, 1] / det, -g[1, 0] / det
            for i in range(m):
                for j in range(nx):
                    acc = 0.0
                    for k in range(m):
                        acc += ginv[t, i, k] * bsa[k, j]
                    gain[t, i, j] = acc
            # S_t = A^T S A - (B^T S A)^T K
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for k in range(nx):
                        acc += a[k, i] * sa[k, j]
                    for k in range(m):
                        acc -= bsa[k, i] * gain[t, k, j]
                    s_new[i, j] = acc
            for i in range(nx):
                for j in range(i, nx):
                    S[i, j] = S[j, i] = 0.5 * (s_new[i, j] + s_new[j, i])
        if t >= 1:  # the error's cost at sample t: C^T W_t C
            _ct_w(c, w[t - 1], cw)
            for i in range(nx):
                for j in range(nx):
                    acc = 0.0
                    for k in range(m):
                        acc += cw[i, k] * c[k, j]
                    S[i, j] += acc


def _adjoint_loop(a, b, c, w, gain, ginv, w_u, u, r, du):
    """The rest of ``_lq_sweep`` from ``_riccati_loop``'s ``gain`` and ``ginv``: backward, the
    adjoint ``s_t`` (``s_t = A^T s - K_t^T q_t + C^T W_t r_t``) and the feedforward ``k_t =
    G^-1 q_t`` with ``q_t = B^T s - w_u u_t``; forward, ``du_t = k_t - K_t x_t``. ``r`` on
    samples 1 ... N (column t - 1), ``u`` and ``du (m, N)`` on 0 ... N-1."""
    n = r.shape[1]
    nx = a.shape[0]
    m = b.shape[1]
    ff = np.empty((n, m))
    s = np.zeros(nx)
    q = np.empty(m)
    cw = np.empty((nx, m))  # C^T W_t
    v_new = np.empty(nx)
    for t in range(n, -1, -1):
        if t < n:
            for i in range(m):
                acc = -w_u * u[i, t]
                for k in range(nx):
                    acc += b[k, i] * s[k]
                q[i] = acc
            for i in range(m):
                acc = 0.0
                for k in range(m):
                    acc += ginv[t, i, k] * q[k]
                ff[t, i] = acc
            for i in range(nx):
                acc = 0.0
                for k in range(nx):
                    acc += a[k, i] * s[k]
                for k in range(m):
                    acc -= gain[t, k, i] * q[k]
                v_new[i] = acc
            for i in range(nx):
                s[i] = v_new[i]
        if t >= 1:  # the error's cost at sample t: C^T W_t r_t
            _ct_w(c, w[t - 1], cw)
            for i in range(nx):
                acc = 0.0
                for k in range(m):
                    acc += cw[i, k] * r[k, t - 1]
                s[i] += acc
    x = np.zeros(nx)
    x2 = np.empty(nx)
    d = np.empty(m)
    for t in range(n):
        for i in range(m):
            acc = ff[t, i]
            for k in range(nx):
                acc -= gain[t, i, k] * x[k]
            d[i] = acc
            du[i, t] = acc
        for i in range(nx):
            acc = 0.0
            for k in range(nx):
                acc += a[i, k] * x[k]
            for k in range(m):
                acc += b[i, k] * d[k]
            x2[i] = acc
        x[:] = x2


_riccati = numba.njit(cache=True, nogil=True)(_riccati_loop)
_adjoint = numba.njit(cache=True, nogil=True)(_adjoint_loop)


def _riccati_gains(ss, w: np.ndarray, reg: float) -> tuple[np.ndarray, np.ndarray]:
    """``_riccati_loop``'s ``(gain, ginv)`` of the state space ``ss = (A, B, C)``."""
    a, b, _ = ss
    n, m = w.shape[0], b.shape[1]
    gain, ginv = np.empty((n, m, a.shape[0])), np.empty((n, m, m))
    _riccati(*ss, w, reg, gain, ginv)
    return gain, ginv


def _lq_sweep(ss, w: np.ndarray, reg: float, w_u: float, u: np.ndarray, r: np.ndarray,
              riccati: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The input change ``du (m, N)`` minimising ``sum_t (r_t - y_t)^T W_t (r_t - y_t) + reg
    |du_t|^2 + 2 w_u u_t^T du_t`` (``reg = w_du + w_u``; the norm-optimal cost less its
    constant) for the model ``ss = (A, B, C)``: ``x_{t+1} = A x_t + B du_t``, ``y_t = C x_t``,
    ``x_0 = 0``; ``r`` and ``w (N, m, m)`` on samples 1 ... N (column / row t - 1), ``u`` on
    0 ... N-1; ``m`` is 1 or 2. The backward Riccati sweep (``_riccati_loop``; ``riccati``, if
    given, is its result for these weights) and the adjoint and forward sweeps
    (``_adjoint_loop``)."""
    gain, ginv = _riccati_gains(ss, w, reg) if riccati is None else riccati
    du = np.empty(r.shape)
    _adjoint(*ss, w, gain, ginv, w_u, np.ascontiguousarray(u, dtype=float),
             np.ascontiguousarray(r, dtype=float), du)
    return du


#: how many weights' Riccati sweeps each ``Process`` keeps (``noilc_update``): a batch of
#: learning runs with as many weights steps them all once per iteration
RICCATI_CACHE = 64


def noilc_update(p: Process, u: np.ndarray, e: np.ndarray, w: NormOptimalWeights) -> np.ndarray:
    """``u_{i+1}`` of one axis from this trial's input ``u`` (N,) and error ``e`` (N,) on
    samples 1 ... N. The Riccati sweep depends on the weights alone (the error weight is the
    same at every sample), so ``p`` keeps it for the next trial (``Process.riccati``): the
    adjoint and forward sweeps are a third of the cost."""
    n = u.shape[-1]
    weight = np.full((n, 1, 1), w.w_e)
    du = _lq_sweep(p.ss, weight, w.w_du + w.w_u, w.w_u, u.reshape(1, n), e.reshape(1, n),
                   p.riccati(w.w_e, w.w_du + w.w_u, n))
    return u + du[0]


def ccnoilc_update(px: Process, py: Process, u: np.ndarray, e: np.ndarray, c: np.ndarray,
                   w: NormOptimalWeights) -> np.ndarray:
    """``u_{i+1}`` ``(2, N)`` from this trial's input ``u`` (2, N), error ``e`` (2, N) and
    contour direction ``c`` (2, N), all on samples 1 ... N (``u`` on 0 ... N-1)."""
    c = np.asarray(c, dtype=float)
    weight = w.w_c * np.einsum("it,jt->tij", c, c)  # W_t = diag(w_x, w_y) + w_c c_t c_t^T
    weight[:, 0, 0] += w.w_x
    weight[:, 1, 1] += w.w_y
    return u + _lq_sweep(_block_diagonal(px, py), weight, w.w_du + w.w_u, w.w_u, u, e)


def norm_optimal_update(scheme: str, processes: tuple[Process, Process], u: np.ndarray,
                        e: np.ndarray, direction: np.ndarray | None, w: NormOptimalWeights,
                        fs_hz: float, period: float) -> np.ndarray:
    """The next learned input ``(2, N)`` of the norm-optimal ``scheme`` (``noilc_update`` per
    axis; cross-coupled, ``ccnoilc_update`` with the contour direction ``direction``) from this trial's
    input ``u`` and error ``e`` (samples 1 ... N), through ``w``'s zero-phase Q filter (the
    trial's end extended by the path's ``period`` in samples, ``qfilter``)."""
    px, py = processes
    if not get_scheme(scheme).cross_coupled:
        nxt = np.stack([noilc_update(px, u[0], e[0], w), noilc_update(py, u[1], e[1], w)])
    else:
        nxt = ccnoilc_update(px, py, u, e, direction, w)
    return (q_filter(w.q_cutoff_hz, w.q_order, fs_hz, period).apply(nxt) if w.q_cutoff_hz > 0
            else nxt)


#: the longest trial (samples per axis) whose lifted input map ``lifted_factors`` forms
#: densely (as ``lifted.analyze``'s dense route: an eigenvalue problem of 2N x 2N at most)
DENSE_MAX = 1000


def input_map(px: Process, py: Process, scheme: str, w: NormOptimalWeights, q=None,
              direction: np.ndarray | None = None) -> list[np.ndarray]:
    """The nominal lifted map of the learned input from trial to trial, ``u_{i+1} = T u_i +
    const``, as dense matrices: per axis ``T = Q w_du G^-1`` (N x N) for ``noilc``, one 2N x 2N
    for ``ccnoilc`` with the contour direction ``direction`` (2, N) on samples 1 ... N (the
    reference's). ``G`` is the normal equations' matrix (module docstring); ``w_du G^-1 x`` is
    the update of input ``x`` from the error ``-P x`` it causes, so each column is one sweep.
    ``q``: the zero-phase Q filter (``qfilter.ZeroPhaseLowpass``), or None."""
    n = px.n
    eye = np.eye(n)
    if not get_scheme(scheme).cross_coupled:
        maps = [np.column_stack([noilc_update(p, col, -p(col), w) for col in eye]) for p in (px, py)]
        return [q.apply(m.T).T if q is not None else m for m in maps]
    cols = []
    for k in range(2 * n):
        x = np.zeros((2, n))
        x.flat[k] = 1.0
        cols.append(ccnoilc_update(px, py, x, -np.stack([px(x[0]), py(x[1])]), direction, w))
    s = np.stack(cols, axis=-1)  # (2, N, 2N): axis, sample, column
    if q is not None:
        s = q.apply(s.transpose(0, 2, 1)).transpose(0, 2, 1)
    return [s.reshape(2 * n, 2 * n)]


def lifted_factors(px: Process, py: Process, scheme: str, w: NormOptimalWeights, q=None,
                   direction: np.ndarray | None = None) -> dict[str, float | None]:
    """The exact finite-trial factors of ``input_map`` on the nominal model: ``norm2_lifted``
    (its largest singular value: below 1, the learned input converges monotonically in the
    2-norm) and ``rho_lifted`` (its spectral radius: below 1, it converges), the largest over
    the axes; both None above ``DENSE_MAX`` samples per axis."""
    if px.n > DENSE_MAX:
        return {"norm2_lifted": None, "rho_lifted": None}
    maps = input_map(px, py, scheme, w, q, direction)
    return {"norm2_lifted": max(float(np.linalg.norm(m, 2)) for m in maps),
            "rho_lifted": max(float(np.abs(np.linalg.eigvals(m)).max()) for m in maps)}


def nominal_processes(model: Model) -> tuple[Process, Process]:
    """The lifted nominal process sensitivity of each axis of ``model`` (its PI loop)."""
    px, py = (Process(*closed_loop(ax, model.feedback)["process"], model.n)
              for ax in model.nominal_axes)
    return px, py


def nominal_factors(model: Model, scheme: str, w: NormOptimalWeights) -> dict[str, float | None]:
    """``lifted_factors`` of ``model``'s nominal axes with ``w``'s Q filter and, for ``ccnoilc``,
    the reference's contour direction."""
    q = q_filter(w.q_cutoff_hz, w.q_order, model.fs_hz, model.q_period) if w.q_cutoff_hz > 0 else None
    return lifted_factors(*nominal_processes(model), scheme, w, q, model.normal[:, 1:])
