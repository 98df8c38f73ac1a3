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

Both are solved by conjugate gradients (``scipy.sparse.linalg.cg``) on the normal equations
(symmetric positive definite for ``w_du + w_u > 0``), with ``P`` and ``P^T`` applied by
filtering (``scipy.signal.lfilter``; ``P^T = J P J`` for the reversal J) and preconditioned by
the equations' circulant approximation inverted by FFT (small ``w_du`` makes them
ill-conditioned; the preconditioner keeps the iterations few): no lifted matrix is formed, and
the cost is about linear in the trial length per CG step.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
from scipy import signal
from scipy.sparse.linalg import LinearOperator, cg

from .gains import NormOptimalWeights
from .schemes import _iir2_c, _iir_pass

__all__ = ["NormOptimalWeights", "Process", "ccnoilc_update", "noilc_update"]

#: relative residual at which conjugate gradients stop
CG_RTOL = 1e-12


class Process:
    """The lifted process sensitivity ``P`` (N x N) of one axis as an operator.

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
        # the compiled lfilter's form (``schemes._iir_pass_loop``): a[0] = 1, b as long as a
        self._b = np.zeros(m)
        self._b[:self.b.size] = self.b / self.a[0]
        self._a = np.zeros(m)
        self._a[:self.a.size] = self.a / self.a[0]
        self._zi = np.zeros(m - 1)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """``P u``: the output on samples 1 ... N of the input on samples 0 ... N-1."""
        x = np.zeros((1, self.n + 1))
        x[0, :self.n] = u
        _iir_pass(self._b, self._a, self._zi, x, x)
        return x[0, 1:]

    def adjoint(self, v: np.ndarray) -> np.ndarray:
        """``P^T v`` (P is Toeplitz: ``P^T = J P J``)."""
        return self(v[::-1])[::-1]

    @cached_property
    def gain2(self) -> np.ndarray:
        """``|P|^2`` at the ``rfft`` bins of an ``N``-sample signal (the circulant approximation
        of P, for the preconditioner)."""
        w = 2 * np.pi * np.fft.rfftfreq(self.n)
        return np.abs(signal.freqz(self.b, self.a, worN=w)[1]) ** 2

    def dense(self) -> np.ndarray:
        """The N x N matrix (for tests and short trials)."""
        return np.column_stack([self(col) for col in np.eye(self.n)])


def _pair_coefficients(px: Process, py: Process):
    """The two axes' filters as rows ``(2, m + 1)`` of one order (b padded with zeros), for the
    compiled two-row filter ``lifted._iir2_loop``; None where the orders differ."""
    if px._a.size != py._a.size:
        return None
    return np.stack([px._b, py._b]), np.stack([px._a, py._a])


def _pair(px: Process, py: Process):
    """``(P x, P^T v)`` of both axes at once (rows of ``(2, N)``): one compiled call each where
    the axes' filters have one order, else ``Process``' own filtering per axis."""
    coef = _pair_coefficients(px, py)
    n = px.n
    if coef is None:
        return (lambda x: np.stack([px(x[0]), py(x[1])]),
                lambda v: np.stack([px.adjoint(v[0]), py.adjoint(v[1])]))
    b, a = coef
    zi = np.zeros((2, b.shape[1] - 1))

    def forward(x):
        ext = np.zeros((2, n + 1))
        ext[:, :n] = x
        _iir2_c(b, a, zi, ext, ext, False)
        return ext[:, 1:]

    def adjoint(v):  # P^T = J P J: the filter run backward over (0, v)
        ext = np.zeros((2, n + 1))
        ext[:, 1:] = v
        _iir2_c(b, a, zi, ext, ext, True)
        return ext[:, :n]

    return forward, adjoint


def _circulant_inverse(diag: list[np.ndarray], n: int):
    """The preconditioner of the normal equations: their circulant approximation inverted per
    axis by FFT (``diag``: per axis the approximation's spectrum ``w |P|^2 + w_du + w_u`` at the
    ``rfft`` bins of ``n`` samples; Chan's preconditioner for Toeplitz systems), all axes in one
    FFT pair."""
    inv = 1.0 / np.stack(diag)
    k = len(diag)

    def apply(x):
        return np.fft.irfft(np.fft.rfft(x.reshape(k, n), axis=-1) * inv, n, axis=-1).ravel()

    return LinearOperator((n * k, n * k), matvec=apply, dtype=float)


def _solve(apply, rhs: np.ndarray, precond=None) -> np.ndarray:
    n = rhs.size
    op = LinearOperator((n, n), matvec=apply, dtype=float)
    x, info = cg(op, rhs, rtol=CG_RTOL, atol=0.0, maxiter=10 * n, M=precond)
    if info != 0:
        raise RuntimeError(f"conjugate gradients did not converge ({info} iterations)")
    return x


def noilc_update(p: Process, u: np.ndarray, e: np.ndarray, w: NormOptimalWeights) -> np.ndarray:
    """``u_{i+1}`` of one axis from this trial's input ``u`` (N,) and error ``e`` (N,) on
    samples 1 ... N."""
    reg = w.w_du + w.w_u
    rhs = w.w_e * p.adjoint(e) - w.w_u * u
    pre = _circulant_inverse([w.w_e * p.gain2 + reg], p.n)
    return u + _solve(lambda x: w.w_e * p.adjoint(p(x)) + reg * x, rhs, pre)


def ccnoilc_update(px: Process, py: Process, u: np.ndarray, e: np.ndarray, c: np.ndarray,
                   w: NormOptimalWeights) -> np.ndarray:
    """``u_{i+1}`` ``(2, N)`` from this trial's input ``u`` (2, N), error ``e`` (2, N) and
    contour direction ``c`` (2, N), all on samples 1 ... N (``u`` on 0 ... N-1)."""
    n = u.shape[-1]
    fwd, adj = _pair(px, py)
    reg = w.w_du + w.w_u
    we = np.array([[w.w_x], [w.w_y]])
    eps = c[0] * e[0] + c[1] * e[1]
    rhs = (adj(we * e + w.w_c * c * eps) - w.w_u * u).ravel()

    def apply(x):
        y = fwd(x.reshape(2, n))
        lin = c[0] * y[0] + c[1] * y[1]
        return adj(we * y + w.w_c * c * lin).ravel() + reg * x

    pre = _circulant_inverse([(w.w_x + w.w_c * float(np.mean(c[0] ** 2))) * px.gain2 + reg,
                              (w.w_y + w.w_c * float(np.mean(c[1] ** 2))) * py.gain2 + reg], n)
    return u + _solve(apply, rhs, pre).reshape(2, n)
