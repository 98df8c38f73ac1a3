"""Window metrics of trials: one routine for the true and one for the measured signals of a
trial, compiled, which every path of the learning engine calls.

All metrics are over the task's measurement window (samples ``lo ... hi - 1``), except the worst
values that judge divergence (the whole trial). Every value is capped at ``METRIC_CAP`` and a
window holding a non-finite sample gives the cap, so no NaN or inf leaves the engine.
"""

from __future__ import annotations

import numba
import numpy as np

from .lanes import abs8, lane, load8_at, select_ge8, select_gt8, splat8

#: A run is declared diverged when a tracking error exceeds this [um] (the stage's stroke is
#: 40 um), an input exceeds ``DIVERGENCE_LIMIT_V``, or a signal is not finite.
DIVERGENCE_LIMIT_UM = 100.0
DIVERGENCE_LIMIT_V = 1.0e4
#: Metrics of diverged trials are capped here so that no inf or NaN leaves the engine.
METRIC_CAP = 1.0e6

_inline = numba.njit(cache=True, nogil=True, inline="always")
_compiled = numba.njit(cache=True, nogil=True)


def _worst(ref, x, w, diff):
    """The largest of ``w`` and ``|ref - x|`` (``diff``) or ``|x|`` over a row, NaN and inf
    counting as inf: 8 samples at a time (a maximum does not depend on the order), the last
    ``n % 8`` one by one."""
    n = x.shape[0]
    full = n - n % 8
    if full > 0:
        inf = splat8(np.inf)
        m = splat8(w)
        for j in range(0, full, 8):
            v = abs8(load8_at(ref, j) - load8_at(x, j)) if diff else abs8(load8_at(x, j))
            v = select_ge8(v, v, v, inf)  # NaN -> inf (v >= v is false only for NaN)
            m = select_gt8(v, m, v, m)
        for t in range(8):
            w = max(w, lane(m, t))
    for j in range(full, n):
        v = abs(ref[j] - x[j]) if diff else abs(x[j])
        if not v <= w:  # NaN too
            w = v if np.isfinite(v) else np.inf
    return w


def _rms(s, width, bad):
    """The RMS of a window's sum of squares ``s`` over ``width`` samples, capped at
    ``METRIC_CAP``; ``bad`` (a non-finite sample) or a non-finite sum gives the cap."""
    if bad or not np.isfinite(s):
        return METRIC_CAP
    return min(np.sqrt(s / width), METRIC_CAP)


def _rms_max(x, lo, hi):
    """RMS and max |x| of ``x[lo:hi]``, capped at ``METRIC_CAP``; a non-finite sample gives the
    cap for both."""
    s = 0.0
    mx = 0.0
    bad = False
    for t in range(lo, hi):
        v = x[t]
        bad = bad or not np.isfinite(v)
        s += v * v
        mx = max(mx, abs(v))
    return _rms_c(s, hi - lo, bad), (METRIC_CAP if bad else min(mx, METRIC_CAP))


def _trial_metrics(ref, pos, eps_w, volt, lo, hi, row, out):
    """Trial ``row``'s true window metrics into ``out`` (``records.Outputs``): contour RMS and
    max of ``eps_w (W,)``, tracking RMS per axis of ``pos (2, N + 1)`` over samples
    ``lo ... hi - 1``, and the worst |tracking error| and |voltage| over the whole trial. The
    three sums run in one loop (three independent chains of additions, each in its order:
    ``_rms_max``'s numbers)."""
    width = hi - lo
    s = 0.0
    mx = 0.0
    bad = False
    st0 = 0.0
    st1 = 0.0
    r0, r1, p0, p1 = ref[0], ref[1], pos[0], pos[1]
    for i in range(width):
        v = eps_w[i]
        bad = bad or not np.isfinite(v)
        s += v * v
        mx = max(mx, abs(v))
        d0 = r0[lo + i] - p0[lo + i]
        st0 += d0 * d0
        d1 = r1[lo + i] - p1[lo + i]
        st1 += d1 * d1
    out.contour_rms_um[row] = _rms_c(s, width, bad)
    out.contour_max_um[row] = METRIC_CAP if bad else min(mx, METRIC_CAP)
    out.tracking_rms_um[row, 0] = _rms_c(st0, width, False)
    out.tracking_rms_um[row, 1] = _rms_c(st1, width, False)
    we = 0.0
    wu = 0.0
    for a in range(2):
        we = _worst_c(ref[a], pos[a], we, True)
        wu = _worst_c(volt[a], volt[a], wu, False)
    out.worst_tracking_um[row] = we
    out.worst_voltage_v[row] = wu


def _measured_metrics(ref, meas, eps_m, volt, lo, hi, j, out):
    """Run ``j``'s measured window metrics into ``out``: contour RMS and max of the measured
    contour error ``eps_m (N + 1,)``, tracking RMS of ``meas (2, N + 1)`` per axis, and the RMS and
    peak of the voltage ``volt (2, N)``. Both axes in one loop (independent sums, each in its
    order)."""
    width = hi - lo
    out.contour_rms_measured_um[j], out.contour_max_measured_um[j] = _rms_max_c(eps_m, lo, hi)
    sm0 = sm1 = su0 = su1 = pu0 = pu1 = 0.0
    bu0 = bu1 = False
    r0, r1, m0, m1, u0, u1 = ref[0], ref[1], meas[0], meas[1], volt[0], volt[1]
    for t in range(lo, hi):
        d0 = r0[t] - m0[t]
        sm0 += d0 * d0
        w0 = u0[t]
        bu0 = bu0 or not np.isfinite(w0)
        su0 += w0 * w0
        pu0 = max(pu0, abs(w0))
        d1 = r1[t] - m1[t]
        sm1 += d1 * d1
        w1 = u1[t]
        bu1 = bu1 or not np.isfinite(w1)
        su1 += w1 * w1
        pu1 = max(pu1, abs(w1))
    out.tracking_rms_measured_um[j, 0] = _rms_c(sm0, width, False)
    out.tracking_rms_measured_um[j, 1] = _rms_c(sm1, width, False)
    out.input_rms_v[j, 0] = _rms_c(su0, width, bu0)
    out.input_rms_v[j, 1] = _rms_c(su1, width, bu1)
    out.input_peak_v[j, 0] = METRIC_CAP if bu0 else min(pu0, METRIC_CAP)
    out.input_peak_v[j, 1] = METRIC_CAP if bu1 else min(pu1, METRIC_CAP)


def _update_rms(new, old):
    """``(RMS of new - old, RMS of new)`` over all samples of ``new, old (2, N)`` [V]: the size
    of a learning update's change of the learned input and of the input it gave, each capped at
    ``METRIC_CAP`` (a non-finite sample gives the cap)."""
    sd = 0.0
    sn = 0.0
    bad = False
    m = new.shape[0] * new.shape[1]
    for a in range(new.shape[0]):
        for t in range(new.shape[1]):
            v = new[a, t]
            d = v - old[a, t]
            bad = bad or not np.isfinite(d)
            sd += d * d
            sn += v * v
    return _rms_c(sd, m, bad), _rms_c(sn, m, bad)


def _band_rms(x, dft, bins, out):
    """The RMS of ``x`` (the window, ``n`` samples) in each band (``out (nbands,)``) from a
    direct DFT of the bins the bands hold (``bins (2, nbins)``: bin k, its band), folded: the
    samples s and n - s enter bin k's real part with one cosine and its imaginary part with one
    sine, ``dft (2, (n - 1) // 2, nbins)`` (cos, sin of 2 pi k s / n for s = 1 ... (n - 1) // 2),
    and the accumulators run over the bins, so the loop vectorises. NumPy's ``rfft`` gives the
    same values to rounding (tests). A value beyond +-``METRIC_CAP`` (or NaN) counts as the cap,
    and a band's RMS is capped likewise: finite always."""
    n = x.shape[0]
    h = dft.shape[1]
    nb = dft.shape[2]
    xc = np.empty(n)
    for s in range(n):
        v = x[s]
        if not v <= METRIC_CAP:  # NaN too
            v = METRIC_CAP
        elif v < -METRIC_CAP:
            v = -METRIC_CAP
        xc[s] = v
    re = np.empty(nb)
    im = np.zeros(nb)
    for b in range(nb):
        re[b] = xc[0]
    if n % 2 == 0:  # the middle sample: cos(pi k) = (-1)^k, sin(pi k) = 0
        for b in range(nb):
            re[b] += xc[n // 2] if bins[0, b] % 2 == 0 else -xc[n // 2]
    for s in range(h):
        a = xc[s + 1] + xc[n - 1 - s]
        d = xc[s + 1] - xc[n - 1 - s]
        for b in range(nb):
            re[b] += a * dft[0, s, b]
            im[b] += d * dft[1, s, b]
    out[:] = 0.0
    for b in range(nb):
        out[bins[1, b]] += (1.0 if bins[0, b] == 0 else 2.0) * (re[b] * re[b] + im[b] * im[b])
    for i in range(out.shape[0]):
        out[i] = min(np.sqrt(out[i]) / n, METRIC_CAP)


_worst_c = _inline(_worst)
_rms_c = _inline(_rms)
_rms_max_c = _inline(_rms_max)
trial_metrics_kernel = _inline(_trial_metrics)
measured_metrics_kernel = _inline(_measured_metrics)
band_rms_kernel = _compiled(_band_rms)
update_rms_kernel = _compiled(_update_rms)


def _metrics_rows(path, y, meas, volt, eps_w, eps_m, out):
    """Window metrics of a batch into ``out`` (``records.Outputs``): the true ones of every
    trial (rows of ``y (T, 2, N + 1)``, ``volt (T, 2, N)``, ``eps_w (T, W)``: the true contour
    error over the window) and the measured ones of the first ``k`` (``meas (k, 2, N + 1)``,
    ``eps_m (k, N + 1)``), with their band RMS where ``path`` has band tables."""
    for row in range(y.shape[0]):
        trial_metrics_kernel(path.ref, y[row], eps_w[row], volt[row], path.lo, path.hi, row, out)
    for j in range(meas.shape[0]):
        measured_metrics_kernel(path.ref, meas[j], eps_m[j], volt[j], path.lo, path.hi, j, out)
        if path.bins.shape[1] > 0:
            band_rms_kernel(eps_m[j, path.lo:path.hi], path.dft, path.bins, out.band_rms_um[j])


metrics_rows = _compiled(_metrics_rows)


def band_tables(width: int, fs_hz: float, bands_hz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tables of band features over a window of ``width`` samples at ``fs_hz``.

    Returns
    -------
    weights : ndarray, shape (width // 2 + 1, len(bands_hz))
        1 where ``rfft`` bin k lies in band b (``lo <= f_k < hi``), else 0.
    dft : ndarray, shape (2, (width - 1) // 2, nbins)
        cos and sin of ``2 pi k s / width`` for s = 1 ... (width - 1) // 2 and the nbins bins
        that lie in a band (``_band_rms``'s folded direct DFT).
    bins : ndarray of int64, shape (2, nbins)
        Those bins' indices k and their bands.
    """
    freqs = np.fft.rfftfreq(width, 1.0 / fs_hz)
    weights = np.zeros((freqs.size, len(bands_hz)))
    for b, (lo, hi) in enumerate(bands_hz):
        weights[:, b] = (freqs >= lo) & (freqs < hi)
    bins, band_of = np.nonzero(weights)
    phase = 2.0 * np.pi * np.outer(np.arange(1, (width - 1) // 2 + 1), bins) / width
    return (weights, np.ascontiguousarray(np.stack([np.cos(phase), np.sin(phase)])),
            np.stack([bins, band_of]).astype(np.int64))
