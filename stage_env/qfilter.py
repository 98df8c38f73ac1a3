"""The learning laws' Q filter: a zero-phase Butterworth low-pass run forward and backward over a
finite trial, and the extension of the trial at its two ends (README, Model and assumptions).

The extension (``ends = (left, right, period)``, ``q_ends``)
-------------------------------------------------------------
A forward-backward filter on a finite trial needs the signal past both of its ends. Before the
first sample the stage is at rest, and the trial is mirrored (``left`` samples, ``x[left] ...
x[1]``, SciPy's ``padtype="even"``, which keeps constants and, unlike the point reflection, does
not make the lifted Q expansive at the edge). Past the last sample a repeating path continues:
the signal is extended by the path's own period ``T`` (in samples, exact, so possibly
fractional): ``x[N + j] = x(N + j - m T)``, with ``m >= 1`` the fewest periods that bring the
point back inside the trial, read between samples by cubic Lagrange interpolation on the four
nearest samples of the trial (exactly ``x[N + j - m T]`` for a whole ``T``), for ``j = 0 ...
right - 1``; ``right`` is long enough for the filter's slowest pole to decay to ``TAIL_TOL``
(``tail_length``), so that the backward pass enters the trial as it would from an endless
repetition of the path. (The mirrored end, ``period = 0``, remains for signals
that do not repeat; on a repeating path its edge, where the mirror meets a path that goes on, is
where the converged error of the PD laws sat: the last ~2 ms of the window on a 200 Hz circle.)
A trial of one period extends from its own start. The extension is linear, so the lifted Q
(``ZeroPhaseLowpass.apply`` on identity columns, ``apply_adjoint``) is the operator that runs.

Kernels (compiled with Numba; each with its plain-Python loop beside it, ``*_loop``, which the
tests hold it to): ``extend`` / ``extend_adjoint`` (the extension; ``tail_point``, where it
reads), ``biquad`` and ``quartic`` (one sample of a second- and a fourth-order filter, the
steps of ``iir_rows`` for those orders, written generically so that the fused step's 8-lane
filter runs them on vectors), ``iir_rows`` (lfilter of rows, forward or backward, any order:
the one IIR recursion), ``filtfilt_row`` (one row, the whole zero-phase filter),
``butter_rows`` (``scipy.signal.butter`` and ``lfilter_zi`` for many cutoffs) and
``tail_length``.
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np
from scipy import signal

from .plant import FS_HZ

#: the extension's tail: the backward pass enters the trial after the slowest pole of the filter
#: has decayed to this fraction (a learned input of volts is then off by nanovolts, some 1e-4 nm
#: of position, far below any gauge)
TAIL_TOL = 1e-8

#: whether the learning engine, the lifted analysis and the norm-optimal laws extend the trial's
#: end by the path's period (``Simulator.q_period``) or mirror it. The periodic end is built and
#: tested (tests/test_qfilter.py); it stays off until the default gains and every table that
#: depends on them are redesigned for it (issue 29's notes: on ``circle-200hz`` it takes the
#: defaults' ranked score from 33 nm to 3.6 nm, with Q of order 4 at 800 Hz)
PERIODIC_END = True

#: the highest Q cutoff the laws apply, as a fraction of the sample rate (the environments cap
#: their action there, ``params.cap_cutoffs``; the design rules and tuners search below it)
Q_MAX_NYQUIST_FRACTION = 0.45

_inline = numba.njit(cache=True, nogil=True, inline="always")
_compiled = numba.njit(cache=True, nogil=True)


def _pad_length_loop(order):
    """The mirrored extension's length before the trial, ``3 (order + 1)`` (SciPy's ``padlen``)."""
    return 3 * (order + 1)


pad_length = _compiled(_pad_length_loop)


def _tail_length_loop(cutoff_hz, order, fs_hz):
    """The samples after which the slowest pole of the digital Butterworth low-pass of
    ``order`` at ``cutoff_hz`` (``scipy.signal.butter``: pre-warped, bilinear) has decayed to
    ``TAIL_TOL``, and at least ``pad_length(order)``."""
    n = order
    warped = 4.0 * np.tan(np.pi * (2.0 * cutoff_hz / fs_hz) / 2.0)
    slowest = 0.0
    for j in range(n):
        m = -n + 1 + 2 * j
        pa = warped * (-np.exp(1j * np.pi * m / (2 * n)))
        r = abs((4.0 + pa) / (4.0 - pa))
        if r > slowest:
            slowest = r
    length = 3 * (n + 1)
    if slowest > 0.0:
        need = int(np.ceil(np.log(TAIL_TOL) / np.log(slowest)))
        if need > length:
            length = need
    return length


tail_length = _compiled(_tail_length_loop)


def q_ends(order: int, cutoff_hz: float, fs_hz: float, period: float) -> tuple[int, int, float]:
    """The extension of a trial for Q (module docstring): ``(left, right, period)``; ``period``
    [samples, may be fractional] 0 mirrors the end too (``right = left``)."""
    left = int(pad_length(int(order)))
    if period <= 0:
        return (left, left, 0.0)
    return (left, int(tail_length(float(cutoff_hz), int(order), float(fs_hz))), float(period))


def _tail_point_loop(n, j, period):
    """Where the extension's sample ``N + j`` reads the trial of ``n`` samples: the first of the
    four interpolation nodes and the weights of the cubic Lagrange interpolation at ``N + j - m
    period`` (``m >= 1`` the fewest periods that bring it to at most ``n - 1``)."""
    s = n + j - period
    while s > n - 1:
        s -= period
    i = int(np.floor(s)) - 1
    if i < 0:
        i = 0
    if i > n - 4:
        i = n - 4
    t = s - i
    w0 = -(t - 1.0) * (t - 2.0) * (t - 3.0) / 6.0
    w1 = t * (t - 2.0) * (t - 3.0) / 2.0
    w2 = -t * (t - 1.0) * (t - 3.0) / 2.0
    w3 = t * (t - 1.0) * (t - 2.0) / 6.0
    return i, w0, w1, w2, w3


tail_point = _inline(_tail_point_loop)


def check_length(n: int, ends) -> None:
    """Raise ``ValueError`` unless a trial of ``n`` samples can carry the extension ``ends``:
    longer than the mirrored part before it (and after it, where the end is mirrored), at least
    the four samples of the interpolation, and at least one period (to half a sample)."""
    left, right, period = ends
    if n <= max(left, 3) or (not period and n <= right + 1):
        raise ValueError(f"a trial of {n} samples is too short for Q's extension {tuple(ends)}")
    if period > n + 0.5:
        raise ValueError(f"a trial of {n} samples is shorter than its period {period:g}")


def _extend_loop(x, ends, ext):
    """The extension of a row ``x (N,)`` into ``ext[:left + N + right]`` (module docstring)."""
    left, right, period = ends
    n = x.shape[0]
    for k in range(left):
        ext[k] = x[left - k]
    for k in range(n):
        ext[left + k] = x[k]
    if period > 0.0:
        for k in range(right):
            i, w0, w1, w2, w3 = tail_point(n, k, period)
            ext[left + n + k] = w0 * x[i] + w1 * x[i + 1] + w2 * x[i + 2] + w3 * x[i + 3]
    else:
        for k in range(right):
            ext[left + n + k] = x[n - 2 - k]


def _extend_adjoint_loop(w, ends, out):
    """The transpose of ``extend``: ``out (N,)`` from ``w (left + N + right,)``."""
    left, right, period = ends
    n = out.shape[0]
    for k in range(n):
        out[k] = w[left + k]
    for k in range(left):
        out[left - k] += w[k]
    if period > 0.0:
        for k in range(right):
            i, w0, w1, w2, w3 = tail_point(n, k, period)
            v = w[left + n + k]
            out[i] += w0 * v
            out[i + 1] += w1 * v
            out[i + 2] += w2 * v
            out[i + 3] += w3 * v
    else:
        for k in range(right):
            out[n - 2 - k] += w[left + n + k]


extend = _inline(_extend_loop)
extend_adjoint = _inline(_extend_adjoint_loop)


def _biquad_loop(b0, b1, b2, a1, a2, x, z0, z1):
    """One sample of a second-order section in direct form II transposed (a0 = 1), input ``x``,
    state ``(z0, z1)``: returns ``(y, z0', z1')`` with the arithmetic of ``iir_rows`` for order
    2, in its order. Generic: floats, or ``lanes.Lanes8`` vectors of 8 rows at a time."""
    y = b0 * x + z0
    return y, b1 * x + z1 - a1 * y, b2 * x - a2 * y


biquad = _inline(_biquad_loop)


def _quartic_loop(b, a, x, z):
    """One sample of a fourth-order filter in direct form II transposed (a0 = 1): numerator
    ``b = (b0, ..., b4)``, denominator ``a = (a1, ..., a4)``, input ``x``, state ``z = (z0, ...,
    z3)``; returns ``(y, z')`` with the arithmetic of ``iir_rows`` for order 4, in its order.
    Generic like ``biquad``."""
    y = b[0] * x + z[0]
    return y, (b[1] * x + z[1] - a[0] * y, b[2] * x + z[2] - a[1] * y,
               b[3] * x + z[3] - a[2] * y, b[4] * x - a[3] * y)


quartic = _inline(_quartic_loop)


def _iir_rows_loop(b, a, zi, x, out, backward):
    """lfilter (direct form II transposed, a[0] = 1) of each row of ``x (R, L)``, row r with
    ``b[r], a[r]`` from the state ``zi[r] * x[r, first]`` (zeros: from rest), run forward or
    (``backward``) from the last sample to the first; writes ``out`` (may be ``x``). Two rows
    of second order run interleaved (two independent dependency chains, about twice the speed
    of one after the other; and of third order, the closed loops of second-order axes), with the
    same arithmetic, so the same numbers."""
    rows, ln = x.shape
    m = b.shape[1] - 1
    f = ln - 1 if backward else 0
    if m == 2 and rows == 2:
        p0, p1, p2, q1, q2 = b[0, 0], b[0, 1], b[0, 2], a[0, 1], a[0, 2]
        r0, r1, r2, s1, s2 = b[1, 0], b[1, 1], b[1, 2], a[1, 1], a[1, 2]
        u0, u1 = zi[0, 0] * x[0, f], zi[0, 1] * x[0, f]
        w0, w1 = zi[1, 0] * x[1, f], zi[1, 1] * x[1, f]
        for j in range(ln):
            k = ln - 1 - j if backward else j
            ya, u0, u1 = biquad(p0, p1, p2, q1, q2, x[0, k], u0, u1)
            yb, w0, w1 = biquad(r0, r1, r2, s1, s2, x[1, k], w0, w1)
            out[0, k] = ya
            out[1, k] = yb
        return
    if m == 3 and rows == 2:  # the closed loops of second-order axes with PI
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
        return
    z = np.empty(m)
    for r in range(rows):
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


iir_rows = _compiled(_iir_rows_loop)


def _filtfilt_row_loop(b, a, zi, ends, x, ext, z, out):
    """The zero-phase filter of one row ``x (N,)`` into ``out``: the extension ``ends``, the
    forward pass from ``zi * first``, the backward pass from ``zi * last``, the trim (``ext``:
    scratch of at least ``left + N + right``; ``z``: scratch of ``len(zi)``). With mirrored ends
    ``scipy.signal.filtfilt(b, a, x, padtype="even", padlen=left)``."""
    n = x.shape[0]
    m = zi.shape[0]
    left, right, _ = ends
    ln = left + n + right
    extend(x, ends, ext)
    for direction in range(2):
        start = ln - 1 if direction == 1 else 0
        x0 = ext[start]
        if m == 4:  # the same steps with the state in registers (about 2x faster)
            num, den = (b[0], b[1], b[2], b[3], b[4]), (a[1], a[2], a[3], a[4])
            s4 = (zi[0] * x0, zi[1] * x0, zi[2] * x0, zi[3] * x0)
            for j in range(ln):
                k = ln - 1 - j if direction == 1 else j
                ext[k], s4 = quartic(num, den, ext[k], s4)
            continue
        if m == 2:
            z0, z1 = zi[0] * x0, zi[1] * x0
            for j in range(ln):
                k = ln - 1 - j if direction == 1 else j
                ext[k], z0, z1 = biquad(b[0], b[1], b[2], a[1], a[2], ext[k], z0, z1)
            continue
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
        out[k] = ext[left + k]


filtfilt_row = _compiled(_filtfilt_row_loop)


def _filtfilt_rows_loop(b, a, zi, ends, x, out):
    """``filtfilt_row`` of each row of ``x (R, N)`` with its own filter (rows of b, a, zi) and
    extension (rows of ``ends (R, 3)``)."""
    rows, n = x.shape
    longest = 0
    for r in range(rows):
        if int(ends[r, 0] + ends[r, 1]) > longest:
            longest = int(ends[r, 0] + ends[r, 1])
    ext = np.empty(n + longest)
    z = np.empty(zi.shape[1])
    for r in range(rows):
        filtfilt_row(b[r], a[r], zi[r], (int(ends[r, 0]), int(ends[r, 1]), ends[r, 2]), x[r], ext,
                     z, out[r])


_filtfilt_rows = _compiled(_filtfilt_rows_loop)


def filtfilt_rows(b: np.ndarray, a: np.ndarray, zi: np.ndarray, x: np.ndarray,
                  ends: np.ndarray | None = None) -> np.ndarray:
    """``ZeroPhaseLowpass.apply`` for rows that each have their own filter.

    Parameters
    ----------
    b, a : arrays (R, m + 1)
        Filter coefficients per row (``a[:, 0] = 1``; a lower order may be zero-padded).
    zi : array (R, m)
        ``lfilter_zi`` per row.
    x : array (R, N)
    ends : array (R, 3), optional
        The extension per row (``q_ends``: left, right, period; default: mirrored, ``3 (m + 1)``
        at both ends).
    """
    x = np.ascontiguousarray(x, dtype=float)
    rows, n = x.shape
    if ends is None:
        p = int(pad_length(b.shape[1] - 1))
        ends = np.tile([p, p, 0], (rows, 1))
    ends = np.ascontiguousarray(ends, dtype=float)
    for row in ends:
        check_length(n, row)
    out = np.empty_like(x)
    _filtfilt_rows(np.ascontiguousarray(b), np.ascontiguousarray(a), np.ascontiguousarray(zi),
                   ends, x, out)
    return out


class ZeroPhaseLowpass:
    """Zero-phase Butterworth low-pass Q, run forward and backward over an extended trial.

    With ``period=0`` exactly ``scipy.signal.filtfilt(b, a, x, padtype=padtype)`` with ``b, a =
    scipy.signal.butter(order, cutoff_hz, fs=fs_hz)`` (``padlen = 3 (order + 1)``, initial
    states ``lfilter_zi`` scaled by the first sample of each pass); with ``period > 0`` the
    trial's end is extended by that period (module docstring). Written as a chain of linear
    maps, so that the adjoint (``apply_adjoint``, needed by the matrix-free analysis) is exact.

    Parameters
    ----------
    cutoff_hz : float
        -3 dB point of each pass (so -6 dB for the forward-backward filter).
    order : int
        Butterworth order of each pass.
    fs_hz : float
        Sample rate.
    padtype : {"even", "odd"}
        Extension before the trial (and after it where ``period`` is 0); ``"odd"`` (SciPy's
        default, the point reflection) makes the lifted Q expansive at the ends (||Q||_2 = 1.32
        at 1.5 kHz and 1.99 at 500 Hz for 500 samples, against 1.01 and 1.003 mirrored) and is
        kept for comparison only.
    period : float
        The path's period in samples, exact (may be fractional; 0: mirror the end too).
    """

    def __init__(self, cutoff_hz: float, order: int, fs_hz: float = FS_HZ,
                 padtype: str = "even", period: float = 0.0) -> None:
        if padtype not in ("even", "odd"):
            raise ValueError(f"padtype must be 'even' or 'odd', got {padtype!r}")
        if padtype == "odd" and period:
            raise ValueError("the periodic end is defined with the mirrored start (padtype='even')")
        self.padtype = padtype
        self.cutoff_hz, self.order, self.fs_hz = float(cutoff_hz), int(order), fs_hz
        b, a, zi = butter_lowpass_batch(np.array([self.cutoff_hz]), self.order, fs_hz)
        self.b, self.a, self.zi = b[0], a[0], zi[0]
        self.ends = q_ends(self.order, self.cutoff_hz, fs_hz, float(period))
        self.period = self.ends[2]

    @property
    def extended(self) -> int:
        """Samples the extension adds (``left + right``)."""
        return self.ends[0] + self.ends[1]

    def _ext(self, x: np.ndarray) -> np.ndarray:
        left, right, _ = self.ends
        n = x.shape[-1]
        if self.padtype == "even":  # the kernels' extension (``extend``), row by row
            flat = np.ascontiguousarray(x, dtype=float).reshape(-1, n)
            out = np.empty((flat.shape[0], n + left + right))
            for r in range(flat.shape[0]):
                extend(flat[r], self.ends, out[r])
            return out.reshape(*x.shape[:-1], n + left + right)
        head = 2 * x[..., :1] - x[..., left:0:-1]
        tail = 2 * x[..., -1:] - x[..., -2: -right - 2: -1]
        return np.concatenate([head, x, tail], axis=-1)

    def _ext_adjoint(self, w: np.ndarray, n: int) -> np.ndarray:
        left, right, _ = self.ends
        if self.padtype == "even":
            flat = np.ascontiguousarray(w, dtype=float).reshape(-1, w.shape[-1])
            out = np.empty((flat.shape[0], n))
            for r in range(flat.shape[0]):
                extend_adjoint(flat[r], self.ends, out[r])
            return out.reshape(*w.shape[:-1], n)
        x = w[..., left: left + n].copy()
        head, tail = w[..., :left], w[..., left + n:]
        x[..., 0] += 2 * head.sum(axis=-1)
        x[..., -1] += 2 * tail.sum(axis=-1)
        x[..., left:0:-1] -= head
        x[..., -2: -right - 2: -1] -= tail
        return x

    def _pass(self, x: np.ndarray) -> np.ndarray:
        """lfilter with initial state ``zi * x[0]`` (a linear map of x)."""
        flat = np.ascontiguousarray(x.reshape(-1, x.shape[-1]))
        out = np.empty_like(flat)
        rows = flat.shape[0]
        iir_rows(np.tile(self.b, (rows, 1)), np.tile(self.a, (rows, 1)),
                 np.tile(self.zi, (rows, 1)), flat, out, False)
        return out.reshape(x.shape)

    def _pass_adjoint(self, w: np.ndarray) -> np.ndarray:
        # F^T w = J F0 J w + e0 <g, w>: F0 the pass from rest, g its zero-input response to zi
        rev = np.ascontiguousarray(w[..., ::-1]).reshape(-1, w.shape[-1])
        out = np.empty_like(rev)
        rows = rev.shape[0]
        iir_rows(np.tile(self.b, (rows, 1)), np.tile(self.a, (rows, 1)),
                 np.zeros((rows, len(self.zi))), rev, out, False)
        out = out.reshape(w.shape)[..., ::-1].copy()
        g = self.zero_input_response(w.shape[-1])
        out[..., 0] += w[..., : g.shape[0]] @ g
        return out

    @lru_cache(maxsize=8)  # noqa: B019 - a handful of lengths per filter
    def zero_input_response(self, n: int) -> np.ndarray:
        """The zero-input response to ``zi``, cut where it has decayed below 1e-250: its tail
        would be subnormal numbers, which make the products of the adjoint some 50 times slower
        on long trials (0.6 ms of a 20,000-sample dot product) and add nothing."""
        g = signal.lfilter(self.b, self.a, np.zeros(n), zi=self.zi)[0]
        big = np.flatnonzero(np.abs(g) >= 1e-250)
        return g[: big[-1] + 1 if big.size else 0].copy()

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Filter along the last axis (longer than the mirrored extension; at least a period)."""
        n = x.shape[-1]
        check_length(n, self.ends)
        y = self._pass(self._ext(x))
        y = self._pass(y[..., ::-1])[..., ::-1]
        return y[..., self.ends[0]: self.ends[0] + n]

    def apply_adjoint(self, w: np.ndarray) -> np.ndarray:
        """The transpose of ``apply`` along the last axis."""
        n = w.shape[-1]
        left = self.ends[0]
        z = np.zeros((*w.shape[:-1], n + self.extended))
        z[..., left: left + n] = w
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


butter_rows = _compiled(_butter_rows_loop)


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
    butter_rows(fc, n, float(fs_hz), b, a, zi)
    return b, a, zi


@lru_cache(maxsize=64)
def q_filter(cutoff_hz: float, order: int, fs_hz: float = FS_HZ, period: float = 0.0
             ) -> ZeroPhaseLowpass:
    """A cached Q filter (``period``: the path's exact period in samples, 0 for mirrored ends)."""
    return ZeroPhaseLowpass(cutoff_hz, order, fs_hz, period=period)
