"""Identification of each axis's model from measured data (``stage-ilc identify``).

Two kinds of data, CSV with a header line:

- a measured **frequency response** in um/V: columns ``freq_hz, x_re, x_im, y_re, y_im``, or
  ``freq_hz, x_mag, x_phase_deg, y_mag, y_phase_deg``;
- a **swept-sine time record** at the sample rate: columns ``t_s, u_x_v, u_y_v, x_um, y_um``
  (input voltage and gauge reading of each axis, as the paper's 1-1500 Hz sweep). Its frequency
  response is the H1 estimate ``S_uy / S_uu`` of Welch's method (``scipy.signal.csd``,
  ``scipy.signal.welch``; Hann windows of ``NPERSEG`` samples, half overlap), divided by the
  zero-order hold's response ``e^{-j pi f / fs} sinc(f / fs)`` (the record's input is held
  between samples), so that what is fitted is the continuous model; bins whose coherence
  (``scipy.signal.coherence``) is below ``MIN_COHERENCE`` are left out.
- a **periodic excitation through the loop** (``stage-ilc excite``, ``stage_env.excite``):
  columns ``t_s, r_x_v, r_y_v, u_x_v, u_y_v, x_um, y_um`` (the excitation, the plant input and
  the gauge reading). The period is read from ``r`` (the shortest shift that repeats it); the
  first period (the loop's transient) and a last partial one are left out. At each axis's lines
  (the bins where its ``r`` is not zero) the response is the ratio of the periods' mean spectra
  ``mean Y / mean U`` (``periodic_response``), and its standard deviation ``sigma`` that of the
  periods' scatter ``Y_p - G U_p``; it is the **sampled** response of the held input, and the
  fit is of the ZOH-sampled model exactly (``zoh_response``). From this kind ``identify`` also
  writes the ``[uncertainty]`` the data support (``identified_uncertainty``).

Each axis is fitted over a band (default 1-100 Hz, where the paper found its second-order model
valid) with an all-pole continuous transfer function ``b0 / (s^n + a_{n-1} s^{n-1} + ... +
a0)`` of order n (default 2: the paper's ``theta0 / (s^2 + theta2 s + theta1)``), by the
Sanathanan-Koerner iteration: linear least squares on ``D(jw) H - b0`` weighted by the previous
iterate's ``1 / |D(jw)|``, which converges to the fit of the relative error ``|H - G| / |H|``
(``scipy.linalg.lstsq``; ``ITERATIONS`` passes), then refined by nonlinear least squares of
that relative error itself (``scipy.optimize.least_squares``): the iteration's fixed point is
biased by about the noise level, the refinement is not. The fit error reported is the RMS of
``|H - G| / |H|`` over the band's points.

How well the parameters themselves are determined depends on the band: the fit matches the
data in the band, and the paper's model (poles near 200 Hz and 1.3 kHz) is nearly flat from 1 to
100 Hz, so from that band alone only its static gain ``theta0 / theta1`` is sharp; a band up to
the sweep's top (``--band 1,1500``) recovers all three.

**The order** is the user's choice (``--order``): 2 for the paper's model, plus 2 for every
resonance inside the band (a peak in the Bode plot of the data): the paper's stage with its
2 kHz mode is of order 4 up to 5 kHz. ``identify`` prints each fit's error beside the noise's
share of it (the RMS of ``sigma / |G|``); a fit error well above that share says that the order
is too low. From a periodic record ``--order auto`` takes the lowest of 2, 4, 6, 8 whose fit
error is at most ``AUTO_TOLERANCE`` times the record's spread (noise or distortion, whichever
is larger at each line: ``spread_share``) on both axes (``auto_order``).

**The uncertainty** ``W`` written from a periodic record (``stage_env.uncertainty``): at each
line of the band, the bound ``b = |G_data / G_fit - 1| + COVERAGE_Z max(sigma / |G_fit|, d)``
on the truth's relative difference from the fit, ``d`` the distortion's share of the nearest
``DETECTION_NEAR`` detection lines (the bins neither axis excites: what the gauges read there
beyond the noise is the stage's nonlinearity); ``mode_min_hz`` is the band's top (nothing is known
above what was measured: an unmodelled mode may sit anywhere there), and ``relative_error`` the
least value with ``b <= W`` at every line (``W`` rises toward ``mode_min_hz``, so a line near the
top needs less of it). Coverage: a line's estimate error is near circular complex Gaussian of
standard deviation ``sigma`` (averaged over the periods), so ``b`` covers it with probability
``1 - exp(-COVERAGE_Z^2)`` = 1 - 1.2e-4 at each line and at least ``1 - L exp(-COVERAGE_Z^2)``
over the band's ``L`` lines jointly (90 % for 800 lines). The class's edges that the design rule
simulates lie inside ``W``: ``gain_range`` is ``1 -+ relative_error``, ``pole_range`` the widest
scale ``1 -+ d`` whose fitted model stays within ``W`` of the fit at every line (a resonance in
the model makes it narrow), and ``coupling`` the larger of the two directions' measured static
coupling (each axis's gauge at the other axis's lines, less its own model's share), plus
``COVERAGE_Z`` standard errors. What the record cannot show: an amplitude-dependent gain (the
hysteresis's mean effect at the experiment's amplitude is in the fit; a path of another
amplitude sees a slightly different one) and anything above the band.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import linalg, optimize, signal

from .uncertainty import Uncertainty

#: Sanathanan-Koerner passes (the first is Levy's unweighted fit)
ITERATIONS = 20
#: Welch segment length of the swept-sine estimate [samples]
NPERSEG = 4096
#: bins of a swept-sine estimate whose coherence is below this are not fitted
MIN_COHERENCE = 0.9
#: standard deviations a line's bound adds to the data's difference from the fit (the module
#: docstring: the per-line coverage is ``1 - exp(-COVERAGE_Z^2)``)
COVERAGE_Z = 3.0
#: detection lines whose distortion share a line's bound uses (the nearest ones)
DETECTION_NEAR = 4
#: the unmodelled mode's damping written to ``[uncertainty]`` (the default class's: a flexure's
#: lightest)
MODE_DAMPING = 0.01
FRF_COLUMNS = (("freq_hz", "x_re", "x_im", "y_re", "y_im"),
               ("freq_hz", "x_mag", "x_phase_deg", "y_mag", "y_phase_deg"))
SWEEP_COLUMNS = ("t_s", "u_x_v", "u_y_v", "x_um", "y_um")
EXCITE_COLUMNS = ("t_s", "r_x_v", "r_y_v", "u_x_v", "u_y_v", "x_um", "y_um")


@dataclass(frozen=True)
class Response:
    """A measured frequency response: ``f_hz (F,)`` and the response of x and y ``h (2, F)``
    [um/V] (NaN where an axis is not measured). From a periodic record also: its standard
    deviation ``sigma (2, F)``; the sample rate ``fs_hz`` (``h`` is then the sampled response of
    a held input); the axis each line excites ``axis (F,)``; and the periods' mean spectra of
    the inputs ``u (2, F)`` and the gauges ``y (2, F)`` at every line (for the coupling). ``None``
    for the other kinds (``h`` is then continuous)."""

    f_hz: np.ndarray
    h: np.ndarray
    sigma: np.ndarray | None = None
    fs_hz: float | None = None
    axis: np.ndarray | None = None
    u: np.ndarray | None = None
    y: np.ndarray | None = None
    #: the nonlinear distortion's share of the response at each line ``(2, F)`` (relative), from
    #: the detection lines nearest it; ``None`` where the record has no detection lines
    distortion: np.ndarray | None = None


@dataclass(frozen=True)
class AxisFit:
    """One axis's fitted model ``num / den`` (descending powers of s, um/V) and its error."""

    num: np.ndarray
    den: np.ndarray
    fit_error: float  # RMS relative error over the band
    points: int  # frequencies in the band

    def theta(self) -> tuple[float, float, float]:
        """``(theta0, theta1, theta2)`` of a second-order fit."""
        if len(self.den) != 3:
            raise ValueError("theta is the second-order form; this fit is of order "
                             f"{len(self.den) - 1}")
        return float(self.num[-1]), float(self.den[2]), float(self.den[1])


def read_data(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies [Hz] ``(F,)`` and the frequency response of x and y ``(2, F)`` [um/V] of a
    CSV file of any kind (``read_response``'s ``f_hz`` and ``h``)."""
    r = read_response(path)
    return r.f_hz, r.h


def read_response(path: str | Path) -> Response:
    """The frequency response of a CSV file of any kind (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"data file {str(path)!r} does not exist")
    with path.open() as fh:
        header = tuple(c.strip() for c in fh.readline().strip().split(","))
        try:
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{path}: not numeric CSV ({exc})") from None
    kinds = (*FRF_COLUMNS, SWEEP_COLUMNS, EXCITE_COLUMNS)
    if header not in kinds:
        raise ValueError(f"{path}: the header must be one of "
                         + "; ".join(",".join(c) for c in kinds)
                         + f", got {','.join(header)!r}")
    if data.shape[1] != len(header) or data.shape[0] < 4:
        raise ValueError(f"{path}: expected {len(header)} columns and at least 4 rows, got "
                         f"{data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: NaN or infinite values")
    if header == EXCITE_COLUMNS:
        return periodic_response(data[:, 0], data[:, 1:3].T, data[:, 3:5].T, data[:, 5:7].T)
    if header == SWEEP_COLUMNS:
        return Response(*sweep_response(data[:, 0], data[:, 1:3].T, data[:, 3:5].T))
    f = data[:, 0]
    if header == FRF_COLUMNS[0]:
        h = np.stack([data[:, 1] + 1j * data[:, 2], data[:, 3] + 1j * data[:, 4]])
    else:
        h = np.stack([data[:, 1] * np.exp(1j * np.deg2rad(data[:, 2])),
                      data[:, 3] * np.exp(1j * np.deg2rad(data[:, 4]))])
    if np.any(f <= 0):
        raise ValueError(f"{path}: frequencies must be > 0 Hz")
    return Response(f, h)


def _sample_rate(t_s: np.ndarray) -> float:
    dt = np.diff(t_s)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * np.mean(dt):
        raise ValueError("t_s must increase by the same step (a record at the sample rate)")
    return 1.0 / float(np.mean(dt))


def record_period(r: np.ndarray) -> int:
    """The shortest shift ``p`` that repeats the excitation ``r (2, N)`` (``r[:, p:] ==
    r[:, :-p]`` to 1e-9 of its peak) with at least 3 periods in the record; ``ValueError``
    where there is none."""
    n = r.shape[1]
    tol = 1e-9 * max(float(np.max(np.abs(r))), 1e-300)
    # shifts at which the first samples recur, then the whole record checked at each
    head = min(8, n)
    win = np.lib.stride_tricks.sliding_window_view(r, head, axis=1)[:, 1:]
    cand = np.flatnonzero(np.all(np.abs(win - r[:, None, :head]) <= tol, axis=(0, 2))) + 1
    for p in cand:
        if 3 * p > n:
            break
        if np.all(np.abs(r[:, p:] - r[:, :-p]) <= tol):
            return int(p)
    raise ValueError("the excitation (r_x_v, r_y_v) does not repeat with at least 3 periods in "
                     "the record: a periodic record is one multisine period after another")


def periodic_response(t_s: np.ndarray, r_v: np.ndarray, u_v: np.ndarray, y_um: np.ndarray
                      ) -> Response:
    """The response at each axis's lines of a periodic record (``r_v``, ``u_v``, ``y_um`` of
    shape ``(2, n)`` at ``t_s``; the module docstring)."""
    fs = _sample_rate(t_s)
    p = record_period(r_v)
    periods = r_v.shape[1] // p - 1  # the first is the loop's transient
    if periods < 2:
        raise ValueError("the record holds fewer than 3 whole periods of its excitation")

    def spectra(x):  # (2, periods, p // 2 + 1)
        return np.fft.rfft(x[:, p: p * (periods + 1)].reshape(2, periods, p), axis=2)

    R, U, Y = spectra(r_v), spectra(u_v), spectra(y_um)
    mag = np.abs(R[:, 0])
    excited = mag > 1e-9 * mag.max(axis=1, keepdims=True)
    excited[:, 0] = False
    if np.any(excited[0] & excited[1]):
        raise ValueError("the two axes' excitations share lines: each line must excite one axis "
                         "(a zippered multisine, as stage-ilc excite writes)")
    bins = np.flatnonzero(excited[0] | excited[1])
    axis = np.where(excited[0, bins], 0, 1)
    ymean = Y.mean(axis=1)
    um, ym = U.mean(axis=1)[:, bins], ymean[:, bins]
    h = np.full((2, len(bins)), np.nan + 0j)
    sigma = np.full((2, len(bins)), np.nan)
    for a in range(2):
        on = axis == a
        g = ym[a, on] / um[a, on]
        h[a, on] = g
        e = Y[a][:, bins[on]] - g * U[a][:, bins[on]]
        sigma[a, on] = np.sqrt(np.sum(np.abs(e) ** 2, axis=0) / (periods - 1)
                               / (periods * np.abs(um[a, on]) ** 2))
    # detection lines: bins inside the excited range that neither axis excites; what a gauge
    # reads there (beyond the noise) is the stage's nonlinear distortion
    det = np.setdiff1d(np.arange(bins[0], bins[-1] + 1), bins)
    distortion = None
    if len(det) >= DETECTION_NEAR:
        distortion = np.full((2, len(bins)), np.nan)
        for a in range(2):
            own = bins[axis == a]
            near = own[np.abs(own[None, :] - det[:, None]).argmin(axis=1)]
            share = np.abs(ymean[a, det]) / np.abs(ymean[a, near])
            # at each line, the RMS share of the DETECTION_NEAR detection lines nearest it
            idx = np.argsort(np.abs(det[None, :] - own[:, None]), axis=1)[:, :DETECTION_NEAR]
            distortion[a, axis == a] = np.sqrt(np.mean(share[idx] ** 2, axis=1))
    return Response(bins * fs / p, h, sigma, fs, axis, um, ym, distortion)


def sweep_response(t_s: np.ndarray, u_v: np.ndarray, y_um: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The H1 estimate ``S_uy / S_uu`` of each axis from a time record (``u_v``, ``y_um`` of
    shape ``(2, n)``, uniformly sampled at ``t_s``); returns ``(f_hz, h)`` without DC, NaN at
    bins of low coherence."""
    fs = _sample_rate(t_s)
    nper = min(NPERSEG, len(t_s))
    out = []
    for a in range(2):
        f, puu = signal.welch(u_v[a], fs=fs, nperseg=nper)
        _, puy = signal.csd(u_v[a], y_um[a], fs=fs, nperseg=nper)
        _, coh = signal.coherence(u_v[a], y_um[a], fs=fs, nperseg=nper)
        h = puy / np.where(puu > 0, puu, np.inf)
        # bins the sweep hardly excites (gauge noise dominates) are left out of the fit
        out.append(np.where(coh >= MIN_COHERENCE, h, np.nan))
    keep = f > 0
    f = f[keep]
    # the record is of a sampled input held between samples: divide out the zero-order hold's
    # response (half a sample of delay and the sinc droop), so the fit is of the continuous model
    zoh = np.exp(-1j * np.pi * f / fs) * np.sinc(f / fs)
    return f, np.stack(out)[:, keep] / zoh


def zoh_response(num: np.ndarray, den: np.ndarray, f_hz: np.ndarray, fs_hz: float) -> np.ndarray:
    """The sampled response at ``f_hz`` of the all-pole model ``num / den`` (``num`` one
    coefficient; descending powers of s) driven through a zero-order hold at ``fs_hz``: with
    the poles ``p_i`` (distinct, not 0) and residues ``r_i`` of the model, ``sum_i r_i
    (e^{p_i T} - 1) / (p_i (z - e^{p_i T}))`` at ``z = e^{j 2 pi f T}`` (the ZOH equivalent of
    each ``r_i / (s - p_i)``; exact, and well conditioned where the polynomial's coefficients
    span many decades)."""
    poles = np.roots(den)
    res = num[-1] / den[0] / np.array([np.prod(pi - np.delete(poles, i))
                                       for i, pi in enumerate(poles)])
    ts = 1.0 / fs_hz
    e = np.exp(poles * ts)
    z = np.exp(2j * np.pi * np.asarray(f_hz) * ts)
    return np.sum(res * (e - 1) / poles / (z[:, None] - e), axis=1)


def response(fit: AxisFit, f_hz: np.ndarray, fs_hz: float | None = None) -> np.ndarray:
    """The fit's continuous response at ``f_hz``, or with ``fs_hz`` its ZOH-sampled one."""
    if fs_hz is not None:
        return zoh_response(fit.num, fit.den, f_hz, fs_hz)
    s = 2j * np.pi * np.asarray(f_hz)
    return np.polyval(fit.num, s) / np.polyval(fit.den, s)


def fit_axis(f_hz: np.ndarray, h: np.ndarray, band_hz: tuple[float, float] = (1.0, 100.0),
             order: int = 2, fs_hz: float | None = None) -> AxisFit:
    """Fit ``b0 / (s^n + ... + a0)`` to ``h`` at ``f_hz`` within ``band_hz`` (see the module
    docstring); with ``fs_hz``, ``h`` is the sampled response of a held input and the fit is of
    the model's ZOH-sampled response (``zoh_response``)."""
    if isinstance(order, bool) or not isinstance(order, int) or not 1 <= order <= 8:
        raise ValueError(f"--order must be a whole number 1 ... 8, got {order!r}")
    lo, hi = band_hz
    sel = (f_hz >= lo) & (f_hz <= hi) & np.isfinite(h) & (np.abs(h) > 0)
    if sel.sum() < order + 2:
        raise ValueError(f"the band {lo:g}-{hi:g} Hz holds {int(sel.sum())} usable frequencies; "
                         f"an order-{order} fit needs at least {order + 2}")
    f = f_hz[sel]
    s = 2j * np.pi * f
    hh = h[sel]
    # the iteration fits the continuous model: a sampled response is first divided by the hold's
    # response (its image within about 1 % below fs / 4); the refinement then fits it exactly
    hc = hh if fs_hz is None else hh / (np.exp(-1j * np.pi * f / fs_hz) * np.sinc(f / fs_hz))
    weight = np.ones(len(s))
    powers = np.stack([s**k for k in range(order)], axis=1)  # a0 ... a_{n-1}
    for _ in range(ITERATIONS):
        # D(s) H - b0 = 0  ->  [H s^k ... , -1] [a; b0] = -H s^n
        A = np.concatenate([hc[:, None] * powers, -np.ones((len(s), 1))], axis=1) * weight[:, None]
        rhs = -hc * s**order * weight
        A_r = np.concatenate([A.real, A.imag])
        rhs_r = np.concatenate([rhs.real, rhs.imag])
        scale = np.maximum(np.linalg.norm(A_r, axis=0), 1e-300)  # columns span many decades
        x = linalg.lstsq(A_r / scale, rhs_r)[0] / scale
        den = np.concatenate([[1.0], x[:order][::-1]])
        weight = 1.0 / np.maximum(np.abs(np.polyval(den, s)), 1e-300)
    # refine: least squares of the relative error itself (scipy.optimize.least_squares,
    # Levenberg-Marquardt), in log coefficients where all are > 0 (every stable all-pole fit)
    p0 = np.concatenate([[x[order]], den[1:]])
    logs = bool(np.all(p0 > 0))

    def model(p):
        q = np.exp(p) if logs else p
        num, den = q[:1], np.concatenate([[1.0], q[1:]])
        if fs_hz is None:
            return num[0] / np.polyval(den, s)
        return zoh_response(num, den, f, fs_hz)

    def residual(p):
        r = (hh - model(p)) / hh
        return np.concatenate([r.real, r.imag])

    sol = optimize.least_squares(residual, np.log(p0) if logs else p0, method="lm")
    q = np.exp(sol.x) if logs else sol.x
    num, den = q[:1], np.concatenate([[1.0], q[1:]])
    err = float(np.sqrt(np.mean(np.abs((hh - model(sol.x)) / hh) ** 2)))
    return AxisFit(num, den, err, int(sel.sum()))


#: ``--order auto``: the orders tried, lowest first, and how far a fit's error may lie above the
#: record's spread (noise and distortion) for its order to be taken
AUTO_ORDERS = (2, 4, 6, 8)
AUTO_TOLERANCE = 1.5


def _line_spread(resp: Response, a: int, on: np.ndarray, mag: np.ndarray,
                 distortion: bool = True) -> np.ndarray:
    """At axis ``a``'s lines ``on``, what no model order can fit, relative to the response's
    magnitude ``mag`` there: the noise's share ``sigma / mag``, or (``distortion``) the larger
    of it and the distortion's share of the nearest detection lines."""
    share = resp.sigma[a, on] / mag
    if distortion and resp.distortion is not None:
        share = np.maximum(share, resp.distortion[a, on])
    return share


def spread_share(resp: Response, a: int, band_hz: tuple[float, float],
                 distortion: bool = True) -> float:
    """The RMS over the band's lines of axis ``a`` of ``_line_spread`` against the data's
    magnitude: what no model order can fit (the noise's share alone without ``distortion``)."""
    on = (resp.f_hz >= band_hz[0]) & (resp.f_hz <= band_hz[1]) & np.isfinite(resp.h[a])
    share = _line_spread(resp, a, on, np.abs(resp.h[a, on]), distortion)
    return float(np.sqrt(np.mean(share**2)))


def auto_order(resp: Response, band_hz: tuple[float, float]) -> tuple[AxisFit, AxisFit]:
    """The fits of the lowest order of ``AUTO_ORDERS`` whose fit error is at most
    ``AUTO_TOLERANCE`` times the record's spread (``spread_share``) on both axes: a higher order
    would fit the noise. A periodic record only (the others carry no spread); ``ValueError``
    where no order of them fits that well."""
    if resp.sigma is None:
        raise ValueError("--order auto needs a periodic record (stage-ilc excite's columns): "
                         "the other kinds carry no spread to judge a fit by; give --order N")
    tried = []
    for order in AUTO_ORDERS:
        fits = tuple(fit_axis(resp.f_hz, resp.h[a], band_hz, order, resp.fs_hz) for a in range(2))
        ratios = [fit.fit_error / max(spread_share(resp, a, band_hz), 1e-12)
                  for a, fit in enumerate(fits)]
        if max(ratios) <= AUTO_TOLERANCE:
            return fits
        tried.append(f"order {order}: {max(ratios):.3g}x")
    raise ValueError("--order auto: no order of 2-8 fits within "
                     f"{AUTO_TOLERANCE:g}x the record's spread ({', '.join(tried)}); narrow the "
                     "band or give --order N")


def modes_hz(fit: AxisFit) -> list[tuple[float, float]]:
    """The fit's lightly damped pole pairs (damping below 0.3) as ``(frequency [Hz],
    damping)``, lowest first: the resonances the model holds."""
    out = []
    for p in np.roots(fit.den):
        if p.imag > 0:
            wn = abs(p)
            z = -p.real / wn
            if z < 0.3:
                out.append((float(wn / (2 * np.pi)), float(z)))
    return sorted(out)


@dataclass(frozen=True)
class IdentifiedClass:
    """What a periodic record supports beside the fits: the ``uncertainty`` (the module
    docstring) and, per axis, its lines in the band ``f_hz`` with the bound ``bound`` there
    (for the plot), and the measured ``coupling`` ``(x gauge from y, y gauge from x)`` with
    standard errors ``coupling_se``."""

    uncertainty: Uncertainty
    f_hz: tuple[np.ndarray, np.ndarray]
    bound: tuple[np.ndarray, np.ndarray]
    coupling: tuple[float, float]
    coupling_se: tuple[float, float]


def _round_up(v: float, digits: int = 2) -> float:
    """``v`` rounded up to ``digits`` significant digits (0 stays 0)."""
    if v <= 0:
        return 0.0
    e = 10.0 ** (np.floor(np.log10(v)) - digits + 1)
    return float(f"{np.ceil(v / e - 1e-9) * e:.{digits + 1}g}")


def _round_down(v: float, digits: int = 3) -> float:
    """``v`` (> 0) rounded down to ``digits`` significant digits."""
    e = 10.0 ** (np.floor(np.log10(v)) - digits + 1)
    return float(np.floor(v / e + 1e-9) * e)


def identified_uncertainty(resp: Response, fits: tuple[AxisFit, AxisFit],
                           band_hz: tuple[float, float]) -> IdentifiedClass:
    """The ``[uncertainty]`` a periodic record supports for ``fits`` over ``band_hz`` (the
    module docstring)."""
    if resp.sigma is None or resp.axis is None:
        raise ValueError("the uncertainty is identified from a periodic record (stage-ilc "
                         "excite's columns); this data has no spread to bound it with")
    top = float(min(band_hz[1], resp.f_hz.max()))
    mode = Uncertainty(relative_error=0.0, mode_min_hz=top, mode_damping=MODE_DAMPING)
    fs = resp.fs_hz
    band = (resp.f_hz >= band_hz[0]) & (resp.f_hz <= band_hz[1])
    freqs, bounds, need = [], [], 0.0
    for a, fit in enumerate(fits):
        on = band & (resp.axis == a) & np.isfinite(resp.h[a])
        f = resp.f_hz[on]
        g = response(fit, f, fs)
        b = np.abs(resp.h[a, on] / g - 1) + COVERAGE_Z * _line_spread(resp, a, on, np.abs(g))
        freqs.append(f)
        bounds.append(b)
        need = max(need, float(np.max(b - mode.weight(f))))
    re = _round_up(need)
    # the edges that the design rule simulates, inside W: gain within 1 -+ re, the widest pole
    # scale whose fitted model stays within W of the fit at every line
    fitted = [(fit, f, response(fit, f), re + mode.weight(f))
              for fit, f in zip(fits, freqs, strict=True)]
    pole = 0.0
    for d in re * 0.5 ** np.arange(16):
        if all(np.all(np.abs(response(fit, f / p) / g - 1) <= w)
               for fit, f, g, w in fitted for p in (1 - d, 1 + d)):
            pole = float(d)
            break
    coupling, coupling_se = [], []
    for a in range(2):  # gauge a at the other axis's lines, less its own model's share
        o = 1 - a
        on = band & (resp.axis == o)
        g_own = response(fits[a], resp.f_hz[on], fs)
        c = ((resp.y[a, on] - g_own * resp.u[a, on]) / resp.y[o, on]).real
        med = float(np.median(c))
        se = float(1.2533 * 1.4826 * np.median(np.abs(c - med)) / np.sqrt(len(c)))
        coupling.append(med)
        coupling_se.append(se)
    cpl = _round_up(max(abs(c) + COVERAGE_Z * e for c, e in zip(coupling, coupling_se,
                                                                  strict=True)))
    if re >= 1.0 or cpl >= 0.5:
        raise ValueError(f"the data bound the truth's difference from the fit by {re:.3g} and "
                         f"its coupling by {cpl:.3g}: no usable class (a relative error of 1 "
                         "or more, a coupling of 0.5 or more); narrow the band, raise the order "
                         "or record more periods")
    unc = Uncertainty(relative_error=re, mode_min_hz=_round_down(top), mode_damping=MODE_DAMPING,
                      gain_range=(1.0 / (1.0 + re), 1.0 + re),
                      pole_range=(1.0 - pole, 1.0 + pole), coupling=cpl)
    return IdentifiedClass(unc, tuple(freqs), tuple(bounds), tuple(coupling), tuple(coupling_se))


def uncertainty_toml(ic: IdentifiedClass) -> str:
    """The ``[uncertainty]`` section of a task file for an identified class."""
    u = ic.uncertainty
    cx, cy = ic.coupling
    sx, sy = ic.coupling_se
    return "\n".join([
        f"# identified by stage-ilc identify: the data's bound on |P_truth / P_fit - 1| "
        f"(difference from the fit + {COVERAGE_Z:g} x the larger of sigma and the distortion at "
        f"each line, coverage 1 - exp(-{COVERAGE_Z:g}^2) per line for the noise) below the "
        "band's top",
        "[uncertainty]",
        f"relative_error = {u.relative_error:.6g}",
        f"mode_min_hz = {u.mode_min_hz:.6g}  # the band's top: nothing is known above it",
        f"mode_damping = {u.mode_damping:.6g}",
        f"gain_range = [{u.gain_range[0]:.6g}, {u.gain_range[1]:.6g}]",
        f"pole_range = [{u.pole_range[0]:.6g}, {u.pole_range[1]:.6g}]",
        f"coupling = {u.coupling:.6g}  # measured: x from y {cx:.3g} (se {sx:.2g}), y from x "
        f"{cy:.3g} (se {sy:.2g})",
    ]) + "\n"


def nominal_toml(fits: tuple[AxisFit, AxisFit]) -> str:
    """The ``[nominal]`` section of a task file for the fits (the second-order form as
    ``theta0, theta1, theta2``; other orders as ``num, den``)."""
    lines = ["# fitted by stage-ilc identify (stage_env/identify.py)"]
    for axis, fit in zip(("x", "y"), fits, strict=True):
        lines.append(f"[nominal.{axis}]  # fit error {fit.fit_error:.2%} RMS over {fit.points} "
                     "frequencies")
        if len(fit.den) == 3:
            t0, t1, t2 = fit.theta()
            lines += [f"theta0 = {t0:.10g}", f"theta1 = {t1:.10g}", f"theta2 = {t2:.10g}"]
        else:
            lines += ["num = [" + ", ".join(f"{v:.10g}" for v in fit.num) + "]",
                      "den = [" + ", ".join(f"{v:.10g}" for v in fit.den) + "]"]
    return "\n".join(lines) + "\n"


def bode_png(f_hz: np.ndarray, h: np.ndarray, fits: tuple[AxisFit, AxisFit],
             band_hz: tuple[float, float], fs_hz: float | None = None,
             identified: IdentifiedClass | None = None) -> bytes:
    """A Bode plot (magnitude and phase per axis) of the data against the fits (sampled
    responses where ``fs_hz`` is given), as PNG bytes; with ``identified`` also the band
    ``|G_fit| (1 -+ W)`` and a third row: each line's bound on ``|P / G_fit - 1|`` against
    ``W``."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = 2 if identified is None else 3
    fig, ax = plt.subplots(rows, 2, figsize=(10, 3 * rows), sharex=True)
    for a, (name, fit) in enumerate(zip(("x", "y"), fits, strict=True)):
        on = np.isfinite(h[a])
        fa = f_hz[on]
        g = response(fit, fa, fs_hz)
        ax[0, a].loglog(fa, np.abs(h[a, on]), ".", ms=3, label="data")
        ax[0, a].loglog(fa, np.abs(g), "-", label=f"fit (order {len(fit.den) - 1})")
        ax[1, a].semilogx(fa, np.rad2deg(np.unwrap(np.angle(h[a, on]))), ".", ms=3)
        ax[1, a].semilogx(fa, np.rad2deg(np.unwrap(np.angle(g))), "-")
        if identified is not None:
            w = identified.uncertainty.weight(fa)
            inb = (fa >= band_hz[0]) & (fa <= band_hz[1])
            ax[0, a].fill_between(fa[inb], (np.abs(g) * np.maximum(1 - w, 1e-3))[inb],
                                  (np.abs(g) * (1 + w))[inb], color="C2", alpha=0.25,
                                  label="|fit| (1 -+ W)")
            fb = identified.f_hz[a]
            ax[2, a].loglog(fb, identified.bound[a], ".", ms=3,
                            label=f"data: |G/fit - 1| + {COVERAGE_Z:g} max(sigma, distortion)")
            ax[2, a].loglog(fb, identified.uncertainty.weight(fb), "-", label="W")
            ax[2, a].set_ylabel("relative error")
            ax[2, a].legend()
        for row in ax[:2, a]:
            row.axvspan(*band_hz, color="0.9", zorder=0)
        ax[0, a].set_title(f"{name} axis: fit error {fit.fit_error:.2%} in the band (shaded)")
        ax[0, a].set_ylabel("|G| [um/V]")
        ax[1, a].set_ylabel("phase [deg]")
        ax[-1, a].set_xlabel("frequency [Hz]")
        ax[0, a].legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
