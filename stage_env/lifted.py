"""The lifted system and the convergence numbers of a scheme with a gain set (paper section III.C).

Lifted per axis (Eq. 12): ``R = P U + d`` with P the lower-triangular Toeplitz matrix of the
Markov parameters p_1 ... p_N of the *nominal* closed-loop process sensitivity G / (1 + C G)
(the learned input is a feedforward at the plant input), U = [u(0) ... u(N-1)],
R = [r(1) ... r(N)]. With E = R_d - R and the linear contour estimate eps = K_x E_x + K_y E_y,
the update of ``schemes.learning_update`` becomes ``U_{i+1} = M U_i + D`` (Eq. 18), with::

    M11 = Q (I - (L_e + N C_x L_eps K_x) P_x)      M12 = -Q N C_x L_eps K_y P_y
    M21 = -Q N C_y L_eps K_x P_x                    M22 = Q (I - (L_e + N C_y L_eps K_y) P_y)

(the order of the factors follows from substituting E and eps into Eq. 8: the diagonal N, C, K
do not commute with the Toeplitz P, L). K and C are taken at the reference (C = K: the
linearisation about the path), N = I + diag(Phi) with 0 <= Phi <= alpha.

Numbers returned by ``analyze`` (plain floats, or None where not computed or not resolved):

- ``rho``: spectral radius of M at N = I (Eq. 19: convergence iff rho < 1);
- ``rho_upper_gain``: spectral radius at N = (1 + alpha) I;
- ``rho_bound``, ``rho_upper_gain_bound`` (matrix-free route, only where ARPACK could not
  resolve the radius, which is then None): the upper bound of ``rho_bound``, the smallest
  exponentially weighted 2-norm ``||D M D^-1||_2``, ``D = diag(gamma^t)``, over a few gamma
  (``*_bound_gamma``); a certificate accepts either number below 1 (``below_one``);
- ``norm2``: ||M||_2 at N = I (< 1 guarantees monotonic convergence of U in the 2-norm);
- ``norm2_robust``: a bound on ||M(N)||_2 valid for *every* diagonal N between I and
  (1 + alpha) I. M is affine in N: M(N) = M(N_mid) - Q Delta B with N_mid = (1 + alpha/2) I,
  ||Delta|| <= alpha/2 and B = C L_eps [K_x P_x, K_y P_y], so
  ``||M(N)|| <= ||M(N_mid)|| + alpha/2 ||Q|| ||B||`` (and ||C w|| = ||w|| because C is a unit
  vector per sample);
- ``freq_bound``: per axis, ``sup_w |Q(e^jw) (1 - L_e(e^jw) P(e^jw))|``, the long-trial
  frequency-domain bound of the per-axis loop (the CCILC term is time-varying and is covered by
  the lifted numbers; ``freq_bound_contour`` gives the same bound for the error along the path
  normal, where the learning gain is L_e + (1 + alpha) L_eps).

Routes: ``dense`` forms M and calls LAPACK (small N); ``matrix-free`` applies M and M^T as
filters (O(N) each) and uses ARPACK (scipy.sparse.linalg ``eigs`` on ``M^RHO_POWER`` for the
radius, ``eigsh`` on Gram operators for the norms), with a residual check. ``route="auto"``
picks dense for N <= 100 samples per axis, matrix-free with the dense route as its fallback
(where ARPACK leaves a number unresolved) up to 1000, matrix-free above. Above ``ARPACK_HUGE``
unknowns (2N > 32,000: trials longer than 0.8 s) the matrix-free route bounds the radius first
(``rho_bound``) and runs Arnoldi only where the bound does not certify; its norms are computed to
``ARPACK_TOL_HUGE`` (1e-6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy import linalg, signal
from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs, eigsh

from .design import default_params
from .feedback import closed_loop, markov_parameters
from .gains import GainSet, NormOptimalWeights
from .model import Model
from .qfilter import extend, extend_adjoint, iir_rows, q_filter
from .registry import get_scheme
from .schemes import learning_response
from .tasks import Task

#: ``route="auto"``: the dense route up to ``DENSE_ONLY_SAMPLES`` samples per axis (M of 200 x
#: 200 costs milliseconds); up to ``DENSE_MAX_SAMPLES`` the matrix-free one, with the dense one
#: where ARPACK leaves a number unresolved (on circle-200hz, 500 samples, the dense eigenvalues
#: of M take 1.2 s each and Arnoldi 0.1 s, to 1e-14); above, matrix-free only
DENSE_ONLY_SAMPLES = 100
DENSE_MAX_SAMPLES = 1000
#: ``route="dense"`` asked for by name: refused above this many samples per axis (M of 8000 x
#: 8000 doubles is 512 MB and its eigenvalues take minutes; circle-5hz's 16000 would be 8 GB)
DENSE_LIMIT_SAMPLES = 4000
#: the note of a lazy result (``norms="if_stable"``) whose radius fails: not a failure of ARPACK
LAZY_NOTE = "norms not computed"
ARPACK_TOL = 1e-10
#: above this dimension of M, ``rho`` and the norms are computed to ARPACK_TOL_LARGE (the
#: norms' Gram operators have clustered tops too: ||Q|| has many singular values near 1); for
#: ``rho``: at 16,000 (circle-5hz)
#: ARPACK needs more than 6 min per radius at 1e-10 and 31 s at 1e-8, while different Krylov
#: settings already scatter rho by about 1e-3 there (the spectrum's top is a tight cluster next
#: to 1), so the tighter tolerance buys nothing
ARPACK_LARGE = 12000
ARPACK_TOL_LARGE = 1e-8
#: ... and with at most this many restarts: a number ARPACK cannot resolve in them is reported
#: as not converged (rho: not certified; a norm: None with a note), not waited for
ARPACK_MAXITER_LARGE = 200
#: restarts ARPACK may take before the number is reported as not converged
ARPACK_MAXITER = 2000
#: above this dimension of M (a 1 s trial at 20 kHz is 40,000), ``rho`` is not attempted by
#: Arnoldi unless its weighted-norm bound fails to certify: at 40,000 unknowns Arnoldi did not
#: converge in 200 restarts in any run (about 100 s lost each time), while the bound takes
#: seconds; the norms are computed to ARPACK_TOL_HUGE with 4 Ritz values
ARPACK_HUGE = 32000
ARPACK_TOL_HUGE = 1e-6


def _matvec_loop(loop, gains, q, v, out):
    """``LiftedSystem.matvec`` in one compiled call: the same operations in the same order, so
    the same numbers bit for bit (a test checks). ``loop = (bp, ap)``, ``(2, m)``: the closed
    loops' lfilter coefficients; ``gains = (kp, kd, ki_ts, cc, kpe, kde, cphi, k, c)``: the
    learning gains per axis, whether cross-coupled, its gains and nonlinear factor, and the
    directions ``k, c (2, N)``; ``q = (qb, qa, qzi, ends)``: Q (``qb, qa (2, mq + 1)``, ``qzi
    (2, mq)``, the same filter on both rows) and its extension (``qfilter.q_ends``); ``v, out
    (2, N)``."""
    bp, ap = loop
    kp, kd, ki_ts, cc, kpe, kde, cphi, k, c = gains
    qb, qa, qzi, ends = q
    n = v.shape[1]
    ext = np.empty((2, n + 1))
    for a in range(2):
        for t in range(n):
            ext[a, t] = v[a, t]
        ext[a, n] = 0.0
    iir_rows(bp, ap, np.zeros((2, bp.shape[1] - 1)), ext, ext, False)
    pv = ext[:, 1:]
    w = np.empty((2, n))
    for a in range(2):
        g1 = kp[a] + kd[a]
        if ki_ts[a] == 0.0:
            w[a, 0] = v[a, 0] - (g1 * pv[a, 0] - kd[a] * 0.0)
            for t in range(1, n):
                w[a, t] = v[a, t] - (g1 * pv[a, t] - kd[a] * pv[a, t - 1])
        else:  # the integral term (``LiftedSystem.pid``)
            acc = 0.0
            prev = 0.0
            for t in range(n):
                acc += pv[a, t]
                w[a, t] = v[a, t] - ((g1 * pv[a, t] - kd[a] * prev) + ki_ts[a] * acc)
                prev = pv[a, t]
    if cc:
        s = np.empty(n)
        for t in range(n):
            s[t] = k[0, t] * pv[0, t] + k[1, t] * pv[1, t]
        g1 = kpe + kde
        prev = 0.0
        for t in range(n):
            st = g1 * s[t] - kde * prev
            prev = s[t]
            for a in range(2):
                w[a, t] = w[a, t] - cphi * c[a, t] * st
    # Q: extension, forward pass, backward pass, trim (``qfilter.filtfilt_row``)
    left = ends[0]
    qext = np.empty((2, n + ends[0] + ends[1]))
    for a in range(2):
        extend(w[a], ends, qext[a])
    iir_rows(qb, qa, qzi, qext, qext, False)
    iir_rows(qb, qa, qzi, qext, qext, True)
    for a in range(2):
        for t in range(n):
            out[a, t] = qext[a, left + t]


def _rmatvec_loop(loop, gains, q, w, out):
    """``LiftedSystem.rmatvec`` in one compiled call: the operations of ``rmatvec_numpy`` in
    their order, except the two inner products of Q's adjoint with its zero-input response
    ``g0``, summed here in order rather than by BLAS (so equal to rounding, about 1e-16
    relative, not necessarily bit for bit; M^T enters only the norms and the weighted-norm
    bound, never Arnoldi's radius). ``w, out (2, N)``; ``q = (qb, qa, g0, ends)``; the rest as
    ``_matvec_loop``."""
    bp, ap = loop
    kp, kd, ki_ts, cc, kpe, kde, cphi, k, c = gains
    qb, qa, g0, ends = q
    n = w.shape[1]
    left = ends[0]
    ln = n + ends[0] + ends[1]
    ng = g0.shape[0]
    zq = np.zeros((2, qb.shape[1] - 1))
    z = np.zeros((2, ln))
    for r in range(2):
        for t in range(n):
            z[r, left + t] = w[r, t]
    # first adjoint pass (on the reversed padded rows, reversed back): a forward lfilter from
    # rest, plus the zero-input response's inner product at the last sample
    acc = np.zeros(2)
    for r in range(2):
        for j in range(ng):
            acc[r] += z[r, ln - 1 - j] * g0[j]
    iir_rows(qb, qa, zq, z, z, False)
    for r in range(2):
        z[r, ln - 1] += acc[r]
    # second adjoint pass: a backward lfilter from rest, plus the inner product at sample 0
    for r in range(2):
        acc[r] = 0.0
        for j in range(ng):
            acc[r] += z[r, j] * g0[j]
    iir_rows(qb, qa, zq, z, z, True)
    a = np.empty((2, n))
    for r in range(2):
        z[r, 0] += acc[r]
        extend_adjoint(z[r], ends, a[r])
    g = np.empty((2, n))
    for r in range(2):
        g1 = kp[r] + kd[r]
        for t in range(n - 1):
            g[r, t] = g1 * a[r, t] - kd[r] * a[r, t + 1]
        g[r, n - 1] = g1 * a[r, n - 1] - kd[r] * 0.0
        if ki_ts[r] != 0.0:  # the integral term's adjoint: a sum from the end
            acc = 0.0
            for t in range(n - 1, -1, -1):
                acc += a[r, t]
                g[r, t] = g[r, t] + ki_ts[r] * acc
    if cc:
        tt = np.empty(n)
        for t in range(n):
            tt[t] = -cphi * (c[0, t] * a[0, t] + c[1, t] * a[1, t])
        g1 = kpe + kde
        for t in range(n):
            nxt = tt[t + 1] if t + 1 < n else 0.0
            st = g1 * tt[t] - kde * nxt
            for r in range(2):
                g[r, t] = g[r, t] - k[r, t] * st
    ext = np.empty((2, n + 1))
    for r in range(2):
        for t in range(n):
            ext[r, t] = g[r, n - 1 - t]
        ext[r, n] = 0.0
    iir_rows(bp, ap, np.zeros((2, bp.shape[1] - 1)), ext, ext, False)
    for r in range(2):
        for t in range(n):
            out[r, t] = a[r, t] - ext[r, n - t]


def _shift_down(v: np.ndarray) -> np.ndarray:
    out = np.empty_like(v)
    out[..., 0] = 0.0
    out[..., 1:] = v[..., :-1]
    return out


def _shift_up(v: np.ndarray) -> np.ndarray:
    out = np.empty_like(v)
    out[..., -1] = 0.0
    out[..., :-1] = v[..., 1:]
    return out


@dataclass
class LiftedSystem:
    """Lifted operators of a task, scheme and gain set on the nominal model.

    Parameters
    ----------
    model : Model
        Supplies the trial length, the reference normal and the nominal axes.
    scheme : str
    gains : GainSet
    phi : float
        N = (1 + phi) I (0 for N = I).
    """

    model: Model
    scheme: str
    gains: GainSet
    phi: float = 0.0

    def __post_init__(self) -> None:
        self.law = get_scheme(self.scheme)
        self.n = self.model.n
        self.cl = [closed_loop(ax, self.model.feedback)["process"] for ax in self.model.nominal_axes]
        self.q = q_filter(self.gains.q_cutoff_hz, self.gains.q_order, self.model.fs_hz,
                          self.model.q_period)
        self.k = self.model.normal[:, 1:]  # lifted index i <-> sample i + 1
        self.c = self.k
        self.cc = self.law.cross_coupled
        self.kp = np.asarray(self.gains.kp, dtype=float)
        self.kd = np.asarray(self.gains.kd, dtype=float)
        self.ki_ts = np.asarray(self.gains.ki, dtype=float) * self.model.ts_s
        # the compiled M v / M^T v (``_matvec_loop``, ``_rmatvec_loop``) need an even-padded
        # Q and closed loops of one lfilter width with a[0] = 1
        widths = {len(b) for b, _ in self.cl} | {len(a) for _, a in self.cl}
        self._compiled = (self.q.padtype == "even" and len(widths) == 1
                          and all(a[0] == 1.0 for _, a in self.cl))
        if self._compiled:
            g = self.gains
            self._bp = np.array([b for b, _ in self.cl], dtype=float)
            self._ap = np.array([a for _, a in self.cl], dtype=float)
            self._gain_args = (self.kp, self.kd, self.ki_ts, self.cc, float(g.kp_eps), float(g.kd_eps),
                               1.0 + self.phi, np.ascontiguousarray(self.k),
                               np.ascontiguousarray(self.c))
            self._qb2, self._qa2 = np.tile(self.q.b, (2, 1)), np.tile(self.q.a, (2, 1))
            self._qzi2 = np.tile(self.q.zi, (2, 1))

    # --- building blocks (vectors along the last axis, length N) --------------------------------
    def p(self, v: np.ndarray, axis: int) -> np.ndarray:
        b, a = self.cl[axis]
        ext = np.concatenate([v, np.zeros((*v.shape[:-1], 1))], axis=-1)
        return signal.lfilter(b, a, ext, axis=-1)[..., 1:]

    def p_t(self, w: np.ndarray, axis: int) -> np.ndarray:
        return self.p(w[..., ::-1], axis)[..., ::-1]

    @staticmethod
    def pd(v: np.ndarray, kp, kd) -> np.ndarray:
        return (kp + kd) * v - kd * _shift_down(v)

    @staticmethod
    def pd_t(v: np.ndarray, kp, kd) -> np.ndarray:
        return (kp + kd) * v - kd * _shift_up(v)

    def pid(self, v: np.ndarray) -> np.ndarray:
        """L_e of both axes on lifted signals ``v (2, N)``: the PD terms and, where ``ki`` is
        not 0, the integral term ``ki Ts cumsum(v)`` (``schemes.integral_lead``)."""
        out = self.pd(v, self.kp[:, None], self.kd[:, None])
        if self.ki_ts.any():
            out = out + self.ki_ts[:, None] * np.cumsum(v, axis=-1)
        return out

    def pid_t(self, v: np.ndarray) -> np.ndarray:
        """The adjoint of ``pid``."""
        out = self.pd_t(v, self.kp[:, None], self.kd[:, None])
        if self.ki_ts.any():
            out = out + self.ki_ts[:, None] * np.cumsum(v[..., ::-1], axis=-1)[..., ::-1]
        return out

    def matvec(self, v: np.ndarray) -> np.ndarray:
        """M v for v = [U_x; U_y] (length 2N): one compiled call (``_matvec_loop``) where Numba
        is installed and Q is even-padded, else ``matvec_numpy``; the same numbers."""
        if not self._compiled:
            return self.matvec_numpy(v)
        out = np.empty((2, self.n))
        v = np.ascontiguousarray(np.asarray(v, dtype=float).reshape(2, self.n))
        _matvec_c((self._bp, self._ap), self._gain_args,
                  (self._qb2, self._qa2, self._qzi2, self.q.ends), v, out)
        return out.ravel()

    def matvec_numpy(self, v: np.ndarray) -> np.ndarray:
        """M v by NumPy and SciPy filter calls (the reference of ``matvec``)."""
        n = self.n
        v = np.asarray(v, dtype=float).reshape(2, n)
        pv = np.stack([self.p(v[0], 0), self.p(v[1], 1)])
        w = v - self.pid(pv)
        if self.cc:
            s = self.pd(np.sum(self.k * pv, axis=0), self.gains.kp_eps, self.gains.kd_eps)
            w = w - (1.0 + self.phi) * self.c * s
        return self.q.apply(w).ravel()

    def rmatvec(self, w: np.ndarray) -> np.ndarray:
        """M^T w: one compiled call (``_rmatvec_loop``) where ``matvec`` is compiled, else
        ``rmatvec_numpy`` (equal to rounding)."""
        if not self._compiled:
            return self.rmatvec_numpy(w)
        out = np.empty((2, self.n))
        w = np.ascontiguousarray(np.asarray(w, dtype=float).reshape(2, self.n))
        g0 = self.q.zero_input_response(self.n + self.q.extended)
        _rmatvec_c((self._bp, self._ap), self._gain_args, (self._qb2, self._qa2, g0, self.q.ends),
                   w, out)
        return out.ravel()

    def rmatvec_numpy(self, w: np.ndarray) -> np.ndarray:
        """M^T w by NumPy and SciPy filter calls (the reference of ``rmatvec``)."""
        n = self.n
        a = self.q.apply_adjoint(np.asarray(w, dtype=float).reshape(2, n))
        g = self.pid_t(a)
        if self.cc:
            t = -(1.0 + self.phi) * np.sum(self.c * a, axis=0)
            s = self.pd_t(t, self.gains.kp_eps, self.gains.kd_eps)
            g = g - self.k * s
        out = a - np.stack([self.p_t(g[0], 0), self.p_t(g[1], 1)])
        return out.ravel()

    def operator(self) -> LinearOperator:
        m = 2 * self.n
        return LinearOperator((m, m), matvec=self.matvec, rmatvec=self.rmatvec, dtype=float)

    # --- dense matrices -------------------------------------------------------------------------
    def P_dense(self, axis: int) -> np.ndarray:
        h = markov_parameters(*self.cl[axis], self.n + 1)
        return linalg.toeplitz(h[1:], np.zeros(self.n))

    def Q_dense(self) -> np.ndarray:
        """Q's lifted matrix: the filter applied to identity columns (padding included)."""
        return self.q.apply(np.eye(self.n)).T

    def L_dense(self, kp: float, kd: float, ki_ts: float = 0.0) -> np.ndarray:
        n = self.n
        out = (kp + kd) * np.eye(n) - kd * np.eye(n, k=-1)
        if ki_ts:
            out += ki_ts * np.tril(np.ones((n, n)))
        return out

    def M_dense(self) -> np.ndarray:
        n = self.n
        Q = self.Q_dense()
        P = [self.P_dense(0), self.P_dense(1)]
        I = np.eye(n)
        Le = [self.L_dense(self.kp[a], self.kd[a], self.ki_ts[a]) for a in range(2)]
        M = np.zeros((2 * n, 2 * n))
        if not self.law.learns:
            return M
        Leps = self.L_dense(self.gains.kp_eps, self.gains.kd_eps) if self.cc else np.zeros((n, n))
        NC = [(1.0 + self.phi) * self.c[a][:, None] for a in range(2)]
        for i in range(2):
            for j in range(2):
                blk = -(NC[i] * (Leps * self.k[j][None, :])) @ P[j]
                if i == j:
                    blk += I - Le[i] @ P[i]
                M[i * n : (i + 1) * n, j * n : (j + 1) * n] = Q @ blk
        return M


_matvec_c = numba.njit(cache=True, nogil=True)(_matvec_loop)
_rmatvec_c = numba.njit(cache=True, nogil=True)(_rmatvec_loop)


def _with_phi(ls: LiftedSystem, phi: float) -> LiftedSystem:
    return LiftedSystem(ls.model, ls.scheme, ls.gains, phi)


def _v0(n: int) -> np.ndarray:
    """A fixed ARPACK start vector, so that the same inputs give the same numbers (ARPACK's own
    start is random, and the top of these spectra is clustered and ill-conditioned)."""
    return np.random.default_rng(0).standard_normal(n)


def _arpack_settings(n: int) -> tuple[float, int]:
    """ARPACK's tolerance and restart limit for an operator of dimension n."""
    if n > ARPACK_HUGE:
        return ARPACK_TOL_HUGE, ARPACK_MAXITER_LARGE
    return (ARPACK_TOL_LARGE, ARPACK_MAXITER_LARGE) if n > ARPACK_LARGE else (ARPACK_TOL, ARPACK_MAXITER)


#: ``rho`` is computed by Arnoldi on ``M^RHO_POWER`` (whose eigenvalues are those of M to that
#: power, so the same largest modulus): the top of M's spectrum is a tight cluster next to 1,
#: where Arnoldi on M itself needs thousands of restarted steps, each orthogonalised against the
#: whole basis (ARPACK's own dense work was 4.8 s of 5.5 s at 8,000 unknowns); on M^4 the
#: cluster spreads by four times its gaps and the products with M (O(N) filters) are cheap, so
#: one radius takes a fraction of the time (benchmarks/README.md). The radius returned is the
#: Rayleigh quotient of the Ritz vector on M itself, with the residual checked on M; where that
#: check fails (eigenvalues of M whose powers coincide), Arnoldi runs on M itself.
RHO_POWER = 4
#: Ritz values and Krylov basis size of the radius (on ``M^RHO_POWER``)
RHO_K = 16
RHO_NCV = 80


def _rho_matrix_free(ls: LiftedSystem, power: int = RHO_POWER) -> float:
    """Spectral radius of M by ARPACK ``eigs`` on ``M^power`` (see ``RHO_POWER``), with the
    eigenpair's residual on M checked against 1e-6 relative."""
    n = 2 * ls.n
    matvec = ls.matvec

    def mv(v: np.ndarray) -> np.ndarray:
        for _ in range(power):
            v = matvec(v)
        return v

    op = LinearOperator((n, n), matvec=mv, dtype=float)
    try:
        # Several eigenvalues at once: the dominant ones come in conjugate pairs of equal
        # modulus and in tight clusters, where k = 1 stalls.
        k = min(RHO_K, n - 2)
        tol, maxiter = _arpack_settings(n)
        vals, vecs = eigs(op, k=k, which="LM", tol=tol, maxiter=maxiter, v0=_v0(n),
                          ncv=min(n - 1, max(RHO_NCV, 2 * k + 1)))
    except ArpackNoConvergence as exc:  # pragma: no cover - reported, not hidden
        raise RuntimeError(f"ARPACK did not converge on rho ({exc})") from None
    x = vecs[:, int(np.argmax(np.abs(vals)))]
    mx = matvec(x.real) + 1j * matvec(x.imag)
    lam = np.vdot(x, mx) / np.vdot(x, x)
    res = np.linalg.norm(mx - lam * x) / np.linalg.norm(x)
    if not res <= 1e-6 * max(abs(lam), 1e-12):
        if power > 1:
            # two eigenvalues of M with one power (lambda and -lambda for power 2 or 4) make
            # the Ritz vector of M^power a mix of their eigenvectors: Arnoldi on M decides
            return _rho_matrix_free(ls, 1)
        raise RuntimeError(f"rho eigenpair residual {res:.2e} too large")
    return float(abs(lam))


def _norm2_matrix_free(op: LinearOperator, size: int | None = None, k: int | None = None) -> float:
    """Largest singular value by Lanczos (``eigsh``) on ``A^T A`` (or ``A A^T``, the smaller),
    ``k`` eigenvalues at once (default 6, since the top of the plain spectrum is clustered near
    1; 4 above ARPACK_HUGE; the weighted norms of ``rho_bound``, whose top stands apart, take 2).
    ``size``: the dimension whose ARPACK settings apply (default the Gram operator's; the
    factors of a bound on M take M's)."""
    m, n = op.shape
    if n <= m:
        gram = LinearOperator((n, n), matvec=lambda v: op.rmatvec(op.matvec(v)), dtype=float)
    else:
        gram = LinearOperator((m, m), matvec=lambda v: op.matvec(op.rmatvec(v)), dtype=float)
    dim = size or gram.shape[0]
    if k is None:
        k = 4 if dim > ARPACK_HUGE else 6
    k = min(k, gram.shape[0] - 1)
    try:
        tol, maxiter = _arpack_settings(dim)
        vals, vecs = eigsh(gram, k=k, which="LA", tol=tol, maxiter=maxiter,
                           v0=_v0(gram.shape[0]),
                           ncv=min(gram.shape[0], 120 if k >= 6 else 100 if k >= 4 else 40))
    except ArpackNoConvergence as exc:  # pragma: no cover - reported, not hidden
        raise RuntimeError(f"ARPACK did not converge on norm2 ({exc})") from None
    i = int(np.argmax(vals))
    lam, x = vals[i], vecs[:, i]
    res = np.linalg.norm(gram.matvec(x) - lam * x)
    if res > 1e-6 * max(abs(lam), 1e-12):
        raise RuntimeError(f"norm2 eigenpair residual {res:.2e} too large")
    return float(np.sqrt(max(lam, 0.0)))


def _b_operator(ls: LiftedSystem) -> LinearOperator:
    """B = L_eps [K_x P_x, K_y P_y] (N x 2N); ||C B|| = ||B||."""
    n = ls.n
    g = ls.gains

    def mv(v):
        v = np.asarray(v, dtype=float).reshape(2, n)
        s = ls.k[0] * ls.p(v[0], 0) + ls.k[1] * ls.p(v[1], 1)
        return ls.pd(s, g.kp_eps, g.kd_eps)

    def rmv(w):
        t = ls.pd_t(np.ravel(w).astype(float), g.kp_eps, g.kd_eps)
        return np.concatenate([ls.p_t(ls.k[0] * t, 0), ls.p_t(ls.k[1] * t, 1)])

    return LinearOperator((n, 2 * n), matvec=mv, rmatvec=rmv, dtype=float)


#: the exponential weights gamma that ``rho_bound`` may try, largest first (the first is next
#: to the plain 2-norm, gamma = 1); it starts at RHO_BOUND_START and walks towards the side
#: where the bound falls, until it rises again
RHO_BOUND_GAMMAS = (0.9999, 0.999, 0.997, 0.995, 0.99, 0.98)
RHO_BOUND_START = 0.995
#: Ritz values per weighted norm: its top stands apart from the rest (at 40,000 unknowns two
#: take 200 products where six take 5,000)
RHO_BOUND_K = 2


def _weighted(op: LinearOperator, n: int, gamma: float) -> LinearOperator:
    """D M D^-1 with D = diag(gamma^t), t = 0 ... n - 1 on each axis (M acts on [U_x; U_y]).

    Its transpose is D^-1 M^T D. Every filter in M is applied to a weighted vector, so the
    rounding error of each sample stays relative to its neighbours' size: the causal factors
    (P, L, the forward pass of Q) see their tails shrink by gamma^j, the backward pass of Q sees
    its tail grow by gamma^-j, which its own decay (the Butterworth poles, |p| < gamma) outruns.
    """
    d = np.tile(gamma ** np.arange(n, dtype=float), 2)
    return LinearOperator(
        op.shape,
        matvec=lambda v: op.matvec(np.ravel(v) / d) * d,
        rmatvec=lambda w: op.rmatvec(np.ravel(w) * d) / d,
        dtype=float,
    )


def rho_bound(ls: LiftedSystem, gammas=RHO_BOUND_GAMMAS, start=RHO_BOUND_START
              ) -> tuple[float, float | None]:
    """An upper bound on rho(M) that stays computable where the eigenvalue problem does not.

    ``rho(M) = rho(D M D^-1) <= ||D M D^-1||_2`` for every invertible D. With
    ``D = diag(gamma^t)`` this is the exponentially weighted ("lambda") norm of ILC theory: for
    gamma < 1 it discounts the slow causal tail of the closed loop (the PI integrator), which
    makes the plain ||M||_2 exceed 1 at low frequencies while the eigenvalues stay inside the
    unit circle. Each norm is a symmetric Lanczos problem (``eigsh`` on the weighted Gram
    operator, ``RHO_BOUND_K`` Ritz values), well conditioned even where the spectrum of the
    non-normal M is not: on long trials (circle-5hz, 16,000 unknowns) ARPACK's Arnoldi on M
    itself may not converge at all, while each weighted norm takes about a second.

    The search: ``gammas`` sorted from largest to smallest, start at ``start`` (or the nearest
    entry), try both neighbours, then keep walking to the side where the bound fell until it
    rises again (or the list ends, or ``gamma^n`` would underflow below 1e-200); a norm that
    does not converge is passed over.

    Returns
    -------
    (bound, gamma)
        The smallest ``||D M D^-1||_2`` found and its gamma; ``(inf, None)`` when no norm
        converged.
    """
    op = ls.operator()
    grid = sorted({float(g) for g in gammas}, reverse=True)
    grid = [g for g in grid if g ** ls.n >= 1e-200]
    if not grid:
        return float("inf"), None
    cache: dict[int, float] = {}

    def value(i: int) -> float:
        if i not in cache:
            try:
                cache[i] = _norm2_matrix_free(_weighted(op, ls.n, grid[i]), k=RHO_BOUND_K)
            except RuntimeError:
                cache[i] = np.inf
        return cache[i]

    i0 = int(np.argmin([abs(g - start) for g in grid]))
    best = i0
    for step in (-1, 1):  # towards larger gamma, then towards smaller
        i = i0 + step
        while 0 <= i < len(grid):
            v = value(i)
            if v < value(best):
                best = i
            elif np.isfinite(v) or not np.isfinite(value(best)):
                break
            i += step
        if best != i0:  # it fell on this side: the other side is not walked
            break
    if value(best) == np.inf:
        return float("inf"), None
    return float(value(best)), grid[best]


def _q_operator(ls: LiftedSystem) -> LinearOperator:
    n = ls.n
    return LinearOperator(
        (n, n),
        matvec=lambda v: ls.q.apply(np.ravel(v)),
        rmatvec=lambda w: ls.q.apply_adjoint(np.ravel(w)),
        dtype=float,
    )


def freq_bounds(ls: LiftedSystem, points: int = 4096) -> tuple[list[float], list[float]]:
    """Per-axis ``sup_w |Q (1 - L P)|`` for L = L_e, and for L = L_e + (1 + alpha) L_eps."""
    w = np.linspace(0.0, np.pi, points)
    if ls.ki_ts.any():  # the integral term is singular at DC, where L P has a finite limit
        w[0] = 1e-9
    qmag = ls.q.frequency_response(w)
    g = ls.gains
    out, out_c = [], []
    alpha = g.alpha if ls.law.nonlinear else 0.0
    for a in range(2):
        _, pw = signal.freqz(*ls.cl[a], worN=w)
        le = learning_response(w, ls.kp[a], ls.kd[a], g.ki[a], ls.model.ts_s)
        leps = learning_response(w, g.kp_eps, g.kd_eps) if ls.cc else 0.0
        out.append(float(np.max(np.abs(qmag * (1 - le * pw)))))
        out_c.append(float(np.max(np.abs(qmag * (1 - (le + (1 + alpha) * leps) * pw)))))
    return out, out_c


def below_one(res: dict, key: str = "rho", limit: float = 1.0) -> bool:
    """Whether ``res[key]`` (a spectral radius of ``analyze``'s result), or where ARPACK could
    not resolve it its weighted-norm bound ``res[key + "_bound"]``, is below 1 (or, with
    ``limit < 1``, at most ``limit``)."""
    v = res.get(key)
    if v is None:
        v = res.get(key + "_bound")
    return v is not None and (v < 1.0 if limit >= 1.0 else v <= limit)


def radius_text(res: dict, key: str, fmt: str = ".4f") -> str:
    """``res[key]`` formatted, or where ARPACK did not resolve it ``"<= bound (bound)"``, else
    ``"n/a"`` (for a result of ``analyze`` or a certificate)."""
    if res.get(key) is not None:
        return format(res[key], fmt)
    b = res.get(key + "_bound")
    return f"<= {b:{fmt}} (bound)" if b is not None else "n/a"


def analyze(
    task: Model | Task | str,
    scheme: str = "ilc+nlccilc",
    gains: GainSet | None = None,
    route: str = "auto",
    norms: bool | str = True,
) -> dict:
    """Convergence numbers of ``scheme`` with ``gains`` on the task's nominal model.

    For a gain set of the iteration-varying law (``decay_iteration`` > 0) they are the constant
    law's: each iteration's map ``(1 - g_i) I + g_i M`` is then a contraction in any norm in
    which ``M`` is one (``gains``' module docstring), so the constant law's certificate is the
    iteration-varying law's.

    Parameters
    ----------
    task : Model, Task or str
        The task's model (``Model.of`` of a task, a registered name or a TOML path).
    gains : GainSet, optional
        Default: the scheme's defaults (``design.default_params``).
    route : {"auto", "dense", "matrix-free"}
        ``auto``: dense up to ``DENSE_ONLY_SAMPLES`` per axis, matrix-free above
        ``DENSE_MAX_SAMPLES``, and between them matrix-free unless ARPACK leaves a number
        unresolved (then dense). ``dense`` is refused above ``DENSE_LIMIT_SAMPLES``.
    norms : bool or "if_stable"
        Compute ``norm2`` and ``norm2_robust`` (default ``True``). ``"if_stable"``, matrix-free
        route: only when ``rho < 1`` and ``rho_upper_gain < 1`` (else None; ``rho_upper_gain`` is
        not computed either when ``rho >= 1``): what a certificate needs, at a fraction of the
        cost on long trials for gain sets that fail it. The dense route computes everything.

    Returns
    -------
    dict
        ``rho``, ``rho_upper_gain``, ``norm2``, ``norm2_robust``, ``freq_bound`` [x, y],
        ``freq_bound_contour`` [x, y], ``size`` (the dimension 2N of M), ``route``; on the
        matrix-free route ``notes`` where a number was bounded or not resolved, and
        ``<key>_bound`` / ``<key>_bound_gamma`` for a radius given as its weighted-norm bound.
    """
    model = Model.of(task)
    law = get_scheme(scheme)
    gains = gains or default_params(model.task, scheme)
    route = _route(model, route)
    if route == "auto":  # matrix-free unless ARPACK leaves a number unresolved: then the exact one
        res = analyze(model, scheme, gains, "matrix-free", norms)
        if not [n for n in res.get("notes", []) if not n.startswith(LAZY_NOTE)]:
            return res
        route = "dense"
    ls = LiftedSystem(model, scheme, gains)
    alpha = gains.alpha if law.nonlinear else 0.0
    fb, fbc = freq_bounds(ls)
    out: dict = {"size": 2 * model.n, "route": route, "freq_bound": fb, "freq_bound_contour": fbc}
    if not law.learns:
        out.update(rho=0.0, rho_upper_gain=0.0, norm2=0.0, norm2_robust=0.0)
        return out
    hi = _with_phi(ls, alpha)
    mid = _with_phi(ls, alpha / 2)
    if route == "dense":
        _dense_numbers(ls, hi, mid, alpha, out)
    elif not _matrix_free_numbers(ls, hi, mid, alpha, norms == "if_stable", out):
        return out  # "if_stable": the radius condition fails, no norms
    if alpha == 0:
        out["rho_upper_gain"] = out["rho"]
        out["norm2_robust"] = out["norm2"]
    return out


def analyze_norm_optimal(task: Model | Task | str, scheme: str = "noilc",
                         weights: NormOptimalWeights | None = None) -> dict:
    """Convergence numbers of a norm-optimal law (``noilc``, ``ccnoilc``) with ``weights``
    (default: the task's designed weights): its input map's contraction per frequency on the
    nominal model and its robust peaks under the task's uncertainty class
    (``design.norm_optimal_peaks``, long-trial approximation from the window's fundamental up),
    whether they pass the design rule's test (``robust_monotone``), and the lifted input map's
    exact ``norm2_lifted`` and ``rho_lifted`` on the nominal model (``noilc.nominal_factors``;
    None above ``noilc.DENSE_MAX`` samples per axis).

    Returns
    -------
    dict
        ``weights`` (as JSON), ``contraction``, ``robust_peak``, ``robust_peak_all``,
        ``robust_monotone``, ``norm2_lifted``, ``rho_lifted`` and ``samples`` (per axis).
    """
    from .design import norm_optimal_holds, norm_optimal_peaks
    from .noilc import nominal_factors

    if not get_scheme(scheme).norm_optimal:
        raise ValueError(f"analyze_norm_optimal is for the norm-optimal schemes, not {scheme!r}")
    task = Model.of(task).task
    weights = weights or default_params(task, scheme)
    model = Model.of(task.with_nominal_truth())
    peaks = norm_optimal_peaks(model, scheme, weights)
    return {"weights": weights.to_dict(), **peaks, "robust_monotone": norm_optimal_holds(peaks),
            **nominal_factors(model, scheme, weights), "samples": model.n}


def _route(model: Model, route: str) -> str:
    """``route`` checked, and resolved by ``model``'s size where it can be: "dense",
    "matrix-free", or "auto" between ``DENSE_ONLY_SAMPLES`` and ``DENSE_MAX_SAMPLES``."""
    if route not in ("auto", "dense", "matrix-free"):
        raise ValueError(f"route must be 'auto', 'dense' or 'matrix-free', got {route!r}")
    if route == "dense" and model.n > DENSE_LIMIT_SAMPLES:
        raise ValueError(f"route 'dense' builds M of {2 * model.n} x {2 * model.n} ({model.n} samples "
                         f"per axis, at most {DENSE_LIMIT_SAMPLES}); use route 'matrix-free' or 'auto'")
    if route == "auto" and model.n <= DENSE_ONLY_SAMPLES:
        return "dense"
    if route == "auto" and model.n > DENSE_MAX_SAMPLES:
        return "matrix-free"
    return route


def _dense_numbers(ls: LiftedSystem, hi: LiftedSystem, mid: LiftedSystem, alpha: float,
                   out: dict) -> None:
    """``analyze``'s numbers by dense LAPACK into ``out``: ``rho`` and ``norm2`` of M, and
    with the nonlinear gain (``alpha > 0``) ``rho_upper_gain`` (M at ``Phi = alpha``, ``hi``)
    and ``norm2_robust`` (``||M(alpha / 2)|| + alpha / 2 ||Q|| ||B||``, ``mid``)."""
    M = ls.M_dense()
    out["rho"] = float(np.max(np.abs(np.linalg.eigvals(M))))
    out["norm2"] = float(np.linalg.norm(M, 2))
    if alpha > 0:
        Mh = hi.M_dense()
        out["rho_upper_gain"] = float(np.max(np.abs(np.linalg.eigvals(Mh))))
        nm = float(np.linalg.norm(mid.M_dense(), 2))
        qn = float(np.linalg.norm(ls.Q_dense(), 2))
        B = np.column_stack([_b_operator(ls).matvec(e) for e in np.eye(2 * ls.n)])
        bn = float(np.linalg.norm(B, 2))
        out["norm2_robust"] = nm + alpha / 2 * qn * bn


def _matrix_free_numbers(ls: LiftedSystem, hi: LiftedSystem, mid: LiftedSystem, alpha: float,
                         lazy: bool, out: dict) -> bool:
    """``analyze``'s numbers by ARPACK into ``out`` (``_dense_numbers``' numbers; a radius
    ARPACK does not resolve is given by its weighted-norm bound, ``_radius``; a norm it does
    not resolve is None with a note). ``lazy``: no ``rho_upper_gain`` where ``rho >= 1`` and
    no norms where either radius is not below 1; returns False where it stopped there."""
    notes: list[str] = []
    _radius(ls, "rho", out, notes)
    if alpha > 0:
        if lazy and not below_one(out, "rho"):
            out["rho_upper_gain"] = None
        else:
            _radius(hi, "rho_upper_gain", out, notes)
    else:
        out["rho_upper_gain"] = out["rho"]
        for k in ("_bound", "_bound_gamma"):
            if "rho" + k in out:
                out["rho_upper_gain" + k] = out["rho" + k]
    stable = below_one(out, "rho") and below_one(out, "rho_upper_gain")
    if lazy and not stable:
        out["norm2"] = out["norm2_robust"] = None
        out["notes"] = notes + [LAZY_NOTE + ": the spectral radius condition fails"]
        return False
    size = 2 * ls.n
    out["norm2"] = _norm_or_none(ls.operator(), size, "norm2", notes)
    if alpha > 0:
        nm = _norm_or_none(mid.operator(), size, "norm2_robust", notes)
        # ||Q||: its top singular value (1.0065, the even padding's boundary bump) stands
        # apart from a cluster at 1 (the passband), so two Ritz values resolve it in
        # tens of products where six (the plain norm's setting) ran into the cluster: 44 s
        # at square, and no convergence in 200 restarts at circle-5hz
        qn = (_norm_or_none(_q_operator(ls), size, "norm2_robust (Q)", notes, k=2)
              if nm is not None else None)
        bn = (_norm_or_none(_b_operator(ls), size, "norm2_robust (B)", notes)
              if qn is not None else None)
        out["norm2_robust"] = nm + alpha / 2 * qn * bn if bn is not None else None
    if notes:
        out["notes"] = notes
    return True


def _radius(lsys: LiftedSystem, key: str, out: dict, notes: list[str]) -> None:
    """``out[key]``: the spectral radius of ``lsys``'s M by ARPACK, else (no convergence: a
    long trial's tight, non-normal top of the spectrum) None with its weighted-norm bound in
    ``out[key + "_bound"]`` and a note; above ``ARPACK_HUGE`` unknowns the bound first, and
    Arnoldi only where the bound does not certify."""
    def bounded(bound, why):
        b, gamma = bound
        out[key] = None
        if gamma is None:  # no weighted norm converged either
            out[key + "_bound"] = out[key + "_bound_gamma"] = None
            notes.append(f"{key}: {why}; its weighted-norm bound did not converge either")
            return
        out[key + "_bound"] = b
        out[key + "_bound_gamma"] = gamma
        notes.append(f"{key}: {why}; bounded by the exponentially weighted norm "
                     f"||D M D^-1||_2 = {b:.6f} (D = diag({gamma}^t))")

    pre = None
    if 2 * lsys.n > ARPACK_HUGE:
        pre = rho_bound(lsys)
        if pre[1] is not None and pre[0] < 1.0:
            bounded(pre, f"not computed by Arnoldi above {ARPACK_HUGE} unknowns (it "
                         f"does not converge there)")
            return
    try:
        out[key] = _rho_matrix_free(lsys)
    except RuntimeError as exc:
        bounded(pre if pre is not None else rho_bound(lsys), str(exc))


def _norm_or_none(op, size: int, what: str, notes: list[str], k=None) -> float | None:
    """The 2-norm of ``op`` (``size`` unknowns) by ARPACK, or None with a note where it does
    not resolve it (not guessed); every factor with M's settings."""
    try:
        return _norm2_matrix_free(op, size, k)
    except RuntimeError as exc:
        notes.append(f"{what}: {exc}")
        return None
