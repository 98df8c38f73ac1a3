"""The four control schemes of the paper and their learning laws (SPEC section 3).

- ``pi``: PI feedback alone (no learned input).
- ``ilc``: ``u_{i+1} = Q(u_i + L_e e_i)`` (Eq. 5).
- ``ilc+ccilc``: ``u_{i+1} = Q(u_i + L_e e_i + C L_eps eps_i)`` (Eq. 8 with alpha = 0).
- ``ilc+nlccilc``: ``u_{i+1} = Q(u_i + L_e e_i + (1 + Phi(eps_i)) C L_eps eps_i)`` (Eqs. 8, 10).

Array conventions: a trial of N input samples has errors at samples k = 0 ... N (shape
``(..., N + 1)``) and inputs at k = 0 ... N - 1 (shape ``(..., N)``); axes are the second-to-last
dimension where there are two.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import signal

from .gains import GainSet, NormOptimalWeights
from .plant import FS_HZ

SCHEMES = ("pi", "ilc", "ilc+ccilc", "ilc+nlccilc")
#: the reference laws beside the paper's: norm-optimal ILC and its cross-coupled form
#: (``stage_env.noilc``; their parameters are ``gains.NormOptimalWeights``)
NORM_OPTIMAL = ("noilc", "ccnoilc")
ALL_SCHEMES = SCHEMES + NORM_OPTIMAL
#: scheme codes of the compiled update (``_update_row``) and the fused engine step
SCHEME_CODES = {"ilc": 0, "ilc+ccilc": 1, "ilc+nlccilc": 2}
#: the sample time [s] of the learning function's integral term
TS_S = 1.0 / FS_HZ
#: entries of a gain row (``gain_row``): kp_x, kp_y, kd_x, kd_y, Q cutoff, kp_eps, kd_eps, alpha,
#: delta, ki_x, ki_y; a row of the first 9 only has no integral term
GAIN_ROW = 11


def _iir_pass_loop(b, a, zi, x, out):
    """lfilter (direct form II transposed, a[0] = 1) along the last axis of 2-D ``x``, each row
    starting from the state ``zi * x[row, 0]``; writes ``out``."""
    m = len(zi)
    z = np.empty(m)
    for r in range(x.shape[0]):
        x0 = x[r, 0]
        for i in range(m):
            z[i] = zi[i] * x0
        for k in range(x.shape[1]):
            xk = x[r, k]
            yk = b[0] * xk + z[0]
            for i in range(m - 1):
                z[i] = b[i + 1] * xk + z[i + 1] - a[i + 1] * yk
            z[m - 1] = b[m] * xk - a[m] * yk
            out[r, k] = yk


try:  # pragma: no cover - exercised implicitly
    import numba

    _iir_pass = numba.njit(cache=True, nogil=True)(_iir_pass_loop)
except ImportError:  # pragma: no cover
    _iir_pass = None


def check_scheme(scheme: str) -> str:
    """``scheme`` if it is one of ``ALL_SCHEMES``, else ``ValueError`` naming them."""
    if scheme not in ALL_SCHEMES:
        raise ValueError(f"unknown scheme {scheme!r}; choose one of {', '.join(ALL_SCHEMES)}")
    return scheme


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


def gain_row(g: GainSet) -> np.ndarray:
    """The gain set as the compiled update's row (``GAIN_ROW`` entries)."""
    return np.array([*g.kp, *g.kd, g.q_cutoff_hz, g.kp_eps, g.kd_eps, g.alpha, g.delta_um, *g.ki],
                    dtype=float)


def params_type(scheme: str) -> type:
    """The parameter record of ``scheme``: ``NormOptimalWeights`` for the norm-optimal laws,
    else ``GainSet`` (read one with ``params_type(scheme).from_json`` / ``from_dict``)."""
    return NormOptimalWeights if scheme in NORM_OPTIMAL else GainSet


def array_to_gains(row: np.ndarray, scheme: str, q_order: int) -> GainSet:
    """The GainSet of one gain row (unused terms of the scheme set to 0; a row of 9 entries has
    ``ki = 0``).

    Rows from ``envs.engine.actions_to_array`` and ``gain_row`` are valid by construction
    (finite, >= 0, cutoff in range), so the value type's checks are skipped for them.
    """
    r = row.tolist()
    kp_eps, kd_eps, alpha = (r[5], r[6], r[7]) if scheme != "ilc" else (0.0, 0.0, 0.0)
    if scheme == "ilc+ccilc":
        alpha = 0.0
    g = object.__new__(GainSet)
    ki = (r[9], r[10]) if len(r) > 9 else (0.0, 0.0)
    for name, value in (("kp", (r[0], r[1])), ("kd", (r[2], r[3])), ("ki", ki), ("kp_eps", kp_eps),
                        ("kd_eps", kd_eps), ("alpha", alpha), ("delta_um", r[8]),
                        ("q_cutoff_hz", r[4]), ("q_order", int(q_order)), ("tuning", None)):
        object.__setattr__(g, name, value)
    return g


class ZeroPhaseLowpass:
    """Zero-phase Butterworth low-pass Q, run forward and backward.

    Exactly ``scipy.signal.filtfilt(b, a, x, padtype=padtype)`` with ``b, a =
    scipy.signal.butter(order, cutoff_hz, fs=fs_hz)`` (``butter_lowpass_batch``, equal to
    rounding) (``padlen = 3 * max(len(a),
    len(b))``, initial states ``lfilter_zi`` scaled by the first sample of each pass), written as
    a chain of linear maps so that the adjoint (``apply_adjoint``, needed by the matrix-free
    analysis) is exact too.

    The default padding is ``"even"`` (mirror), not SciPy's default ``"odd"``: both keep
    constants exactly, but the odd (point-reflected) extension makes the lifted Q expansive at the
    trial's ends (||Q||_2 = 1.32 at 1.5 kHz and 1.99 at 500 Hz for 500 samples, against 1.01 and
    1.003 with even padding), and that edge gain alone drives ||M||_2 above 1 and the error
    growth of the learning runs. ``padtype="odd"`` remains available.

    Parameters
    ----------
    cutoff_hz : float
        -3 dB point of each pass (so -6 dB for the forward-backward filter).
    order : int
        Butterworth order of each pass.
    padtype : {"even", "odd"}
        Extension at both ends of the trial before filtering.
    """

    def __init__(
        self, cutoff_hz: float, order: int, fs_hz: float = FS_HZ, padtype: str = "even"
    ) -> None:
        if padtype not in ("even", "odd"):
            raise ValueError(f"padtype must be 'even' or 'odd', got {padtype!r}")
        self.padtype = padtype
        self.cutoff_hz, self.order, self.fs_hz = float(cutoff_hz), int(order), fs_hz
        # the one Butterworth design of the package (SciPy's butter and lfilter_zi, compiled:
        # every learning path filters with the same coefficients)
        b, a, zi = butter_lowpass_batch(np.array([self.cutoff_hz]), self.order, fs_hz)
        self.b, self.a, self.zi = b[0], a[0], zi[0]
        self.padlen = 3 * max(len(self.a), len(self.b))

    def _ext(self, x: np.ndarray) -> np.ndarray:
        p = self.padlen
        if self.padtype == "even":
            left = x[..., p:0:-1]
            right = x[..., -2 : -p - 2 : -1]
        else:
            left = 2 * x[..., :1] - x[..., p:0:-1]
            right = 2 * x[..., -1:] - x[..., -2 : -p - 2 : -1]
        return np.concatenate([left, x, right], axis=-1)

    def _ext_adjoint(self, w: np.ndarray, n: int) -> np.ndarray:
        p = self.padlen
        x = w[..., p : p + n].copy()
        sign = 1.0 if self.padtype == "even" else -1.0
        if self.padtype == "odd":
            x[..., 0] += 2 * w[..., :p].sum(axis=-1)
            x[..., -1] += 2 * w[..., p + n :].sum(axis=-1)
        x[..., p:0:-1] += sign * w[..., :p]
        x[..., -2 : -p - 2 : -1] += sign * w[..., p + n :]
        return x

    def _pass(self, x: np.ndarray) -> np.ndarray:
        """lfilter with initial state ``zi * x[0]`` (a linear map of x)."""
        if _iir_pass is not None:
            flat = np.ascontiguousarray(x.reshape(-1, x.shape[-1]))
            out = np.empty_like(flat)
            _iir_pass(self.b, self.a, self.zi, flat, out)
            return out.reshape(x.shape)
        zi = self.zi * x[..., :1]
        return signal.lfilter(self.b, self.a, x, axis=-1, zi=zi)[0]

    def _pass_adjoint(self, w: np.ndarray) -> np.ndarray:
        # F^T w = J F J w; (g e0^T)^T w = e0 <g, w>, g = zero-input response to zi.
        rev = np.ascontiguousarray(w[..., ::-1])
        if _iir_pass is not None:
            flat = rev.reshape(-1, rev.shape[-1])
            out = np.empty_like(flat)
            _iir_pass(self.b, self.a, np.zeros_like(self.zi), flat, out)
            out = out.reshape(w.shape)[..., ::-1].copy()
        else:
            out = signal.lfilter(self.b, self.a, rev, axis=-1)[..., ::-1].copy()
        g = self._zero_input_response(w.shape[-1])
        out[..., 0] += w[..., : g.shape[0]] @ g
        return out

    @lru_cache(maxsize=8)  # noqa: B019 - a handful of lengths per filter
    def _zero_input_response(self, n: int) -> np.ndarray:
        """The zero-input response to ``zi``, cut where it has decayed below 1e-250: its tail
        would be subnormal numbers, which make the products of ``_pass_adjoint`` some 50 times
        slower on long trials (0.6 ms of a 20,000-sample dot product) and add nothing."""
        g = signal.lfilter(self.b, self.a, np.zeros(n), zi=self.zi)[0]
        big = np.flatnonzero(np.abs(g) >= 1e-250)
        return g[: big[-1] + 1 if big.size else 0].copy()

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Filter along the last axis (length must exceed ``padlen``)."""
        y = self._pass(self._ext(x))
        y = self._pass(y[..., ::-1])[..., ::-1]
        p = self.padlen
        return y[..., p:-p]

    def apply_adjoint(self, w: np.ndarray) -> np.ndarray:
        """The transpose of ``apply`` along the last axis."""
        n = w.shape[-1]
        p = self.padlen
        z = np.zeros((*w.shape[:-1], n + 2 * p))
        z[..., p:-p] = w
        z = self._pass_adjoint(z[..., ::-1])[..., ::-1]
        z = self._pass_adjoint(z)
        return self._ext_adjoint(z, n)

    def frequency_response(self, w_rad: np.ndarray) -> np.ndarray:
        """|H(e^jw)|^2: the (real, zero-phase) response of the forward-backward filter."""
        _, h = signal.freqz(self.b, self.a, worN=w_rad)
        return np.abs(h) ** 2


def _butter_rows_loop(fc, order, fs, b, a, zi):
    """``scipy.signal.butter(order, fc[r], fs=fs)`` and ``lfilter_zi`` for each r, in scalar
    loops: analog prototype poles, pre-warped cutoff, bilinear transform, DC gain 1."""
    n = order
    poles = np.empty(n, dtype=np.complex128)
    poly = np.empty(n + 1, dtype=np.complex128)
    lhs = np.empty((n, n))
    rhs = np.empty(n)
    binom = np.empty(n + 1)
    binom[0] = 1.0
    for i in range(1, n + 1):
        binom[i] = binom[i - 1] * (n - i + 1) / i
    for r in range(fc.shape[0]):
        # scipy: Wn = 2 fc / fs, pre-warped with an internal sample rate of 2
        warped = 4.0 * np.tan(np.pi * (2.0 * fc[r] / fs) / 2.0)
        den = 1.0 + 0.0j
        for j in range(n):
            m = -n + 1 + 2 * j
            pa = warped * (-np.exp(1j * np.pi * m / (2 * n)))
            den *= 4.0 - pa
            poles[j] = (4.0 + pa) / (4.0 - pa)
        k = warped**n / den.real
        poly[0] = 1.0
        for i in range(1, n + 1):
            poly[i] = 0.0
        for j in range(n):
            for i in range(j + 1, 0, -1):
                poly[i] = poly[i] - poles[j] * poly[i - 1]
        for i in range(n + 1):
            a[r, i] = poly[i].real
            b[r, i] = k * binom[i]
        # lfilter_zi: (I - A^T) zi = b[1:] - a[1:] b[0], A the companion matrix of a
        for i in range(n):
            for j in range(n):
                lhs[i, j] = 1.0 if i == j else 0.0
        for i in range(n):
            lhs[i, 0] += a[r, i + 1]  # -(A^T)[i, 0] = a[i + 1]
            if i + 1 < n:
                lhs[i, i + 1] -= 1.0  # -(A^T)[i, i + 1] = -1
            rhs[i] = b[r, i + 1] - a[r, i + 1] * b[r, 0]
        # Gaussian elimination with partial pivoting
        for c in range(n):
            p = c
            for i in range(c + 1, n):
                if abs(lhs[i, c]) > abs(lhs[p, c]):
                    p = i
            if p != c:
                for j in range(n):
                    t = lhs[c, j]
                    lhs[c, j] = lhs[p, j]
                    lhs[p, j] = t
                t = rhs[c]
                rhs[c] = rhs[p]
                rhs[p] = t
            for i in range(c + 1, n):
                f = lhs[i, c] / lhs[c, c]
                for j in range(c, n):
                    lhs[i, j] -= f * lhs[c, j]
                rhs[i] -= f * rhs[c]
        for i in range(n - 1, -1, -1):
            t = rhs[i]
            for j in range(i + 1, n):
                t -= lhs[i, j] * zi[r, j]
            zi[r, i] = t / lhs[i, i]


try:  # pragma: no cover - exercised implicitly
    import numba

    _butter_rows = numba.njit(cache=True, nogil=True)(_butter_rows_loop)
except ImportError:  # pragma: no cover
    _butter_rows = _butter_rows_loop


def check_cutoffs(cutoff_hz: np.ndarray, fs_hz: float = FS_HZ) -> None:
    """Raise ``ValueError`` unless every cutoff lies in (0, fs/2) Hz (NaN does not)."""
    c = np.asarray(cutoff_hz)
    if c.size and not (c.min() > 0 and c.max() < fs_hz / 2):  # NaN fails both
        raise ValueError(f"cutoff_hz must lie in (0, {fs_hz / 2:g}) Hz, got {cutoff_hz}")


def butter_lowpass_batch(
    cutoff_hz: np.ndarray, order: int, fs_hz: float = FS_HZ
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Digital Butterworth low-passes for many cutoffs at once (``scipy.signal.butter`` and
    ``lfilter_zi``, compiled).

    The same design as SciPy's: analog prototype poles, pre-warped cutoff, bilinear transform,
    DC gain 1. Used where every run of a batch has its own Q cutoff (the Gymnasium environments),
    so that no per-run Python call is needed. Agrees with SciPy to rounding (high orders at low
    cutoffs are ill-conditioned in both).

    Parameters
    ----------
    cutoff_hz : array (R,)
        -3 dB frequencies, each in (0, fs/2) [Hz].
    order : int

    Returns
    -------
    b, a : arrays (R, order + 1)
        Numerator and denominator (``a[:, 0] = 1``).
    zi : array (R, order)
        ``lfilter_zi`` of each filter (steady state for a unit step).
    """
    fc = np.ascontiguousarray(cutoff_hz, dtype=float).reshape(-1)
    check_cutoffs(fc, fs_hz)
    n = int(order)
    b = np.empty((fc.size, n + 1))
    a = np.empty((fc.size, n + 1))
    zi = np.empty((fc.size, n))
    _butter_rows(fc, n, float(fs_hz), b, a, zi)
    return b, a, zi


def _even_extend(x, p, ext):
    """The even extension of a row ``x`` (N,) by ``p`` samples on each side into
    ``ext[:N + 2 p]`` (``padtype="even"``: x[p] ... x[1], x, x[N - 2] ... x[N - 1 - p]); the
    one copy of it that every compiled zero-phase filter of the package uses."""
    n = x.shape[0]
    for k in range(p):
        ext[k] = x[p - k]
        ext[p + n + k] = x[n - 2 - k]
    for k in range(n):
        ext[p + k] = x[k]


def _biquad(b0, b1, b2, a1, a2, x, z0, z1):
    """One sample of a second-order section in direct form II transposed (a0 = 1), input ``x``,
    state ``(z0, z1)``: returns ``(y, z0', z1')`` with the arithmetic of ``_filtfilt_row`` for
    m = 2, in its order. Generic: floats, or ``lanes.Lanes8`` vectors of 8 rows at a time."""
    y = b0 * x + z0
    return y, b1 * x + z1 - a1 * y, b2 * x - a2 * y


def _filtfilt_row(b, a, zi, p, x, ext, z, out):
    """``scipy.signal.filtfilt(b, a, x, padtype="even", padlen=p)`` of one row ``x`` into ``out``:
    even extension, forward pass from ``zi * first``, backward pass from ``zi * last``, trim
    (``ext``: scratch of at least ``len(x) + 2 p``; ``z``: scratch of ``len(zi)``)."""
    n = x.shape[0]
    m = zi.shape[0]
    ln = n + 2 * p
    _even_extend_c(x, p, ext)
    for direction in range(2):
        start = ln - 1 if direction == 1 else 0
        x0 = ext[start]
        for i in range(m):
            z[i] = zi[i] * x0
        for j in range(ln):
            k = ln - 1 - j if direction == 1 else j
            xk = ext[k]
            yk = b[0] * xk + z[0]
            for i in range(m - 1):
                z[i] = b[i + 1] * xk + z[i + 1] - a[i + 1] * yk
            z[m - 1] = b[m] * xk - a[m] * yk
            ext[k] = yk
    for k in range(n):
        out[k] = ext[p + k]


def _filtfilt_rows_loop(b, a, zi, padlen, x, out):
    """Zero-phase filtering of each row of ``x`` (R, N) with its own filter (rows of b, a, zi)
    and pad length (``_filtfilt_row`` row by row: ``scipy.signal.filtfilt(..., padtype="even")``)."""
    rows, n = x.shape
    pmax = 0
    for r in range(rows):
        if padlen[r] > pmax:
            pmax = padlen[r]
    ext = np.empty(n + 2 * pmax)
    z = np.empty(zi.shape[1])
    for r in range(rows):
        _filtfilt_row_c(b[r], a[r], zi[r], padlen[r], x[r], ext, z, out[r])


def _update_row(scheme, g, u, e, eps, direction, ts, out):
    """SPEC Eqs. 5, 8, 10 for one run before Q: ``out (2, N)`` from ``u (2, N)``, ``e (2, N+1)``,
    ``eps (N+1)``, ``direction (2, N+1)`` and the gain row ``g`` (``GAIN_ROW``: kp_x, kp_y,
    kd_x, kd_y, Q cutoff, kp_eps, kd_eps, alpha, delta, ki_x, ki_y; 9 entries: no integral
    term); ``scheme``: 0 ``ilc``, 1 ``ilc+ccilc``, 2 ``ilc+nlccilc``. The operations of
    ``learning_update`` (and ``StageEngine._update``), in their order, so the same numbers
    bit for bit. The nonlinear gain's samples (a division
    each) go 8 at a time where the lanes exist (``_cc_lanes``, compiled): the same operations
    lane by lane, so the same numbers."""
    n = u.shape[1]
    for a in range(2):
        kp = g[a]
        kd = g[2 + a]
        kpkd = kp + kd
        for j in range(n):
            out[a, j] = kpkd * e[a, j + 1] - kd * e[a, j] + u[a, j]
        if g.shape[0] > 9 and g[9 + a] != 0.0:
            ki_ts = g[9 + a] * ts
            s = 0.0
            for j in range(n):
                s += e[a, j + 1]
                out[a, j] += ki_ts * s
    if scheme == 0:
        return
    ckp = g[5]
    ckd = g[6]
    cc = ckp + ckd
    alpha = g[7]
    delta = g[8]
    full = 0
    if scheme == 2 and delta > 0.0 and _cc_lanes is not None:
        full = n - n % 8
        _cc_lanes(cc, ckd, alpha, delta, eps, direction, out, full)
    for j in range(full, n):
        s = cc * eps[j + 1] - ckd * eps[j]
        if scheme == 2:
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


def _learning_update_loop(scheme, g, rows, ts, qf, out):
    """``learning_update`` of every run (``rows = (u, e, eps, direction)``, each with a leading
    axis of runs) with one gain row ``g`` and one Q filter ``qf = (b, a, zi, pad length p)``:
    ``_update_row``, then ``_filtfilt_row`` per axis."""
    u, e, eps, direction = rows
    b, a, zi, p = qf
    n = u.shape[2]
    v = np.empty((2, n))
    ext = np.empty(n + 2 * p)
    z = np.empty(zi.shape[0])
    for r in range(u.shape[0]):
        _update_row_c(scheme, g, u[r], e[r], eps[r], direction[r], ts, v)
        for ax in range(2):
            _filtfilt_row_c(b, a, zi, p, v[ax], ext, z, out[r, ax])


try:  # pragma: no cover - exercised implicitly
    import numba

    _even_extend_c = numba.njit(cache=True, nogil=True, inline="always")(_even_extend)
    _biquad_c = numba.njit(cache=True, nogil=True, inline="always")(_biquad)
    _filtfilt_row_c = numba.njit(cache=True, nogil=True)(_filtfilt_row)
    _filtfilt_rows = numba.njit(cache=True, nogil=True)(_filtfilt_rows_loop)
    try:
        from .lanes import abs8, load8_at, select_gt8, splat8, store8_at

        _cc_lanes = numba.njit(cache=True, nogil=True)(_cc_lanes_loop)
    except ImportError:  # pragma: no cover - an llvmlite without vector types
        _cc_lanes = None
    _update_row_c = numba.njit(cache=True, nogil=True)(_update_row)
    _learning_update_c = numba.njit(cache=True, nogil=True)(_learning_update_loop)
except ImportError:  # pragma: no cover
    _even_extend_c = _even_extend
    _biquad_c = _biquad
    _filtfilt_row_c = _filtfilt_row
    _filtfilt_rows = _filtfilt_rows_loop
    _cc_lanes = None
    _update_row_c = _update_row
    _learning_update_c = None


def _iir2_loop(b, a, zi, x, out, backward):
    """lfilter (direct form II transposed, a[0] = 1) of the two rows of ``x (2, L)`` at once, row
    r with ``b[r], a[r]`` from the state ``zi[r] * x[r, first]``, run forward or (``backward``)
    from the last sample to the first; writes ``out`` (may be ``x``). The two recursions are
    interleaved (two independent dependency chains, about twice the speed of one row after the
    other), each with the arithmetic of ``schemes._iir_pass_loop``, so the same numbers."""
    ln = x.shape[1]
    m = b.shape[1] - 1
    f = ln - 1 if backward else 0
    if m == 2:
        p0, p1, p2, q1, q2 = b[0, 0], b[0, 1], b[0, 2], a[0, 1], a[0, 2]
        r0, r1, r2, s1, s2 = b[1, 0], b[1, 1], b[1, 2], a[1, 1], a[1, 2]
        u0, u1 = zi[0, 0] * x[0, f], zi[0, 1] * x[0, f]
        w0, w1 = zi[1, 0] * x[1, f], zi[1, 1] * x[1, f]
        for j in range(ln):
            k = ln - 1 - j if backward else j
            xa = x[0, k]
            xb = x[1, k]
            ya, u0, u1 = _biquad_c(p0, p1, p2, q1, q2, xa, u0, u1)
            yb, w0, w1 = _biquad_c(r0, r1, r2, s1, s2, xb, w0, w1)
            out[0, k] = ya
            out[1, k] = yb
    elif m == 3:
        p0, p1, p2, p3, q1, q2, q3 = b[0, 0], b[0, 1], b[0, 2], b[0, 3], a[0, 1], a[0, 2], a[0, 3]
        r0, r1, r2, r3, s1, s2, s3 = b[1, 0], b[1, 1], b[1, 2], b[1, 3], a[1, 1], a[1, 2], a[1, 3]
        u0, u1, u2 = zi[0, 0] * x[0, f], zi[0, 1] * x[0, f], zi[0, 2] * x[0, f]
        w0, w1, w2 = zi[1, 0] * x[1, f], zi[1, 1] * x[1, f], zi[1, 2] * x[1, f]
        for j in range(ln):
            k = ln - 1 - j if backward else j
            xa = x[0, k]
            xb = x[1, k]
            ya = p0 * xa + u0
            yb = r0 * xb + w0
            u0 = p1 * xa + u1 - q1 * ya
            w0 = r1 * xb + w1 - s1 * yb
            u1 = p2 * xa + u2 - q2 * ya
            w1 = r2 * xb + w2 - s2 * yb
            u2 = p3 * xa - q3 * ya
            w2 = r3 * xb - s3 * yb
            out[0, k] = ya
            out[1, k] = yb
    else:
        z = np.empty(m)
        for r in range(2):
            x0 = x[r, f]
            for i in range(m):
                z[i] = zi[r, i] * x0
            for j in range(ln):
                k = ln - 1 - j if backward else j
                xk = x[r, k]
                yk = b[r, 0] * xk + z[0]
                for i in range(m - 1):
                    z[i] = b[r, i + 1] * xk + z[i + 1] - a[r, i + 1] * yk
                z[m - 1] = b[r, m] * xk - a[r, m] * yk
                out[r, k] = yk


_iir2_c = numba.njit(cache=True, nogil=True)(_iir2_loop)


def filtfilt_rows(
    b: np.ndarray, a: np.ndarray, zi: np.ndarray, x: np.ndarray, padlen: np.ndarray | None = None
) -> np.ndarray:
    """``ZeroPhaseLowpass.apply`` (even padding) for rows that each have their own filter.

    Parameters
    ----------
    b, a : arrays (R, m + 1)
        Filter coefficients per row (``a[:, 0] = 1``; a lower order may be zero-padded).
    zi : array (R, m)
        ``lfilter_zi`` per row.
    x : array (R, N)
    padlen : int array (R,), optional
        Extension length per row (default ``3 (m + 1)``, as SciPy).
    """
    x = np.ascontiguousarray(x, dtype=float)
    rows = x.shape[0]
    if padlen is None:
        padlen = np.full(rows, 3 * b.shape[1], dtype=np.int64)
    padlen = np.ascontiguousarray(padlen, dtype=np.int64)
    if (padlen >= x.shape[1]).any():
        raise ValueError(f"rows of {x.shape[1]} samples are too short for pad length {padlen.max()}")
    out = np.empty_like(x)
    _filtfilt_rows(np.ascontiguousarray(b), np.ascontiguousarray(a), np.ascontiguousarray(zi),
                   padlen, x, out)
    return out


@lru_cache(maxsize=64)
def q_filter(cutoff_hz: float, order: int, fs_hz: float = FS_HZ) -> ZeroPhaseLowpass:
    """A cached Q filter."""
    return ZeroPhaseLowpass(cutoff_hz, order, fs_hz)


def learning_update(
    scheme: str,
    gains: GainSet,
    u: np.ndarray,
    e: np.ndarray,
    eps: np.ndarray,
    direction: np.ndarray,
    fast: bool = True,
    fs_hz: float = FS_HZ,
) -> np.ndarray:
    """The next trial's learned input (SPEC Eqs. 5, 7, 8, 10).

    Parameters
    ----------
    scheme : str
        One of ``SCHEMES``.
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
        One compiled call (default, where Numba is installed) or the NumPy operations (the
        reference path); the same numbers.
    fs_hz : float
        The sample rate (the Q filter's cutoff and the integral term's sample time).

    Returns
    -------
    array (..., 2, N)
        ``u_{i+1}`` [V]; zeros for ``pi``.
    """
    check_scheme(scheme)
    if scheme == "pi":
        return np.zeros_like(u)
    if scheme in NORM_OPTIMAL:
        raise ValueError(f"{scheme} is a norm-optimal law (stage_env.noilc), not a PD-type update")
    q = q_filter(gains.q_cutoff_hz, gains.q_order, fs_hz)
    ts = 1.0 / fs_hz
    if fast and _learning_update_c is not None and u.ndim in (2, 3) and u.shape[-1] > q.padlen \
            and q.padtype == "even":
        # one compiled call: the same operations in the same order (bit for bit)
        lead = u.shape[:-2]
        n = u.shape[-1]

        def rows(x, m):
            # (runs, ...) rows of x, broadcast over the runs if it has fewer leading axes
            if x.shape[:-m] != lead:
                x = np.broadcast_to(x, (*lead, *x.shape[-m:]))
            return np.ascontiguousarray(x, dtype=float).reshape(-1, *x.shape[-m:])

        g = gain_row(gains)
        out = np.empty((int(np.prod(lead, dtype=np.int64)), 2, n))
        _learning_update_c(SCHEME_CODES[scheme], g,
                           (rows(u, 2), rows(e, 2), rows(eps, 1), rows(direction, 2)), ts,
                           (q.b, q.a, q.zi, q.padlen), out)
        return out.reshape(u.shape)
    kp = np.asarray(gains.kp)[:, None]
    kd = np.asarray(gains.kd)[:, None]
    v = u + pd_lead(e, kp, kd)
    if any(gains.ki):
        v = v + integral_lead(e, np.asarray(gains.ki)[:, None], ts)
    if scheme != "ilc":
        s = pd_lead(eps, gains.kp_eps, gains.kd_eps)
        if scheme == "ilc+nlccilc":
            s = s * (1.0 + nonlinear_gain(eps[..., 1:], gains.alpha, gains.delta_um))
        v = v + direction[..., 1:] * s[..., None, :]
    return q.apply(v)
