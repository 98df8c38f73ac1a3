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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import linalg, optimize, signal

#: Sanathanan-Koerner passes (the first is Levy's unweighted fit)
ITERATIONS = 20
#: Welch segment length of the swept-sine estimate [samples]
NPERSEG = 4096
#: bins of a swept-sine estimate whose coherence is below this are not fitted
MIN_COHERENCE = 0.9
FRF_COLUMNS = (("freq_hz", "x_re", "x_im", "y_re", "y_im"),
               ("freq_hz", "x_mag", "x_phase_deg", "y_mag", "y_phase_deg"))
SWEEP_COLUMNS = ("t_s", "u_x_v", "u_y_v", "x_um", "y_um")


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
    CSV file of either kind (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"data file {str(path)!r} does not exist")
    with path.open() as fh:
        header = tuple(c.strip() for c in fh.readline().strip().split(","))
        try:
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{path}: not numeric CSV ({exc})") from None
    if header not in (*FRF_COLUMNS, SWEEP_COLUMNS):
        raise ValueError(f"{path}: the header must be one of "
                         + "; ".join(",".join(c) for c in (*FRF_COLUMNS, SWEEP_COLUMNS))
                         + f", got {','.join(header)!r}")
    if data.shape[1] != 5 or data.shape[0] < 4:
        raise ValueError(f"{path}: expected 5 columns and at least 4 rows, got {data.shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: NaN or infinite values")
    if header == SWEEP_COLUMNS:
        return sweep_response(data[:, 0], data[:, 1:3].T, data[:, 3:5].T)
    f = data[:, 0]
    if header == FRF_COLUMNS[0]:
        h = np.stack([data[:, 1] + 1j * data[:, 2], data[:, 3] + 1j * data[:, 4]])
    else:
        h = np.stack([data[:, 1] * np.exp(1j * np.deg2rad(data[:, 2])),
                      data[:, 3] * np.exp(1j * np.deg2rad(data[:, 4]))])
    if np.any(f <= 0):
        raise ValueError(f"{path}: frequencies must be > 0 Hz")
    return f, h


def sweep_response(t_s: np.ndarray, u_v: np.ndarray, y_um: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The H1 estimate ``S_uy / S_uu`` of each axis from a time record (``u_v``, ``y_um`` of
    shape ``(2, n)``, uniformly sampled at ``t_s``); returns ``(f_hz, h)`` without DC, NaN at
    bins of low coherence."""
    dt = np.diff(t_s)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * np.mean(dt):
        raise ValueError("t_s must increase by the same step (a record at the sample rate)")
    fs = 1.0 / float(np.mean(dt))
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


def fit_axis(f_hz: np.ndarray, h: np.ndarray, band_hz: tuple[float, float] = (1.0, 100.0),
             order: int = 2) -> AxisFit:
    """Fit ``b0 / (s^n + ... + a0)`` to ``h`` at ``f_hz`` within ``band_hz`` (see the module
    docstring)."""
    if isinstance(order, bool) or not isinstance(order, int) or not 1 <= order <= 8:
        raise ValueError(f"--order must be a whole number 1 ... 8, got {order!r}")
    lo, hi = band_hz
    sel = (f_hz >= lo) & (f_hz <= hi) & np.isfinite(h) & (np.abs(h) > 0)
    if sel.sum() < order + 2:
        raise ValueError(f"the band {lo:g}-{hi:g} Hz holds {int(sel.sum())} usable frequencies; "
                         f"an order-{order} fit needs at least {order + 2}")
    s = 2j * np.pi * f_hz[sel]
    hh = h[sel]
    weight = np.ones(len(s))
    powers = np.stack([s**k for k in range(order)], axis=1)  # a0 ... a_{n-1}
    for _ in range(ITERATIONS):
        # D(s) H - b0 = 0  ->  [H s^k ... , -1] [a; b0] = -H s^n
        A = np.concatenate([hh[:, None] * powers, -np.ones((len(s), 1))], axis=1) * weight[:, None]
        rhs = -hh * s**order * weight
        A_r = np.concatenate([A.real, A.imag])
        rhs_r = np.concatenate([rhs.real, rhs.imag])
        x = linalg.lstsq(A_r, rhs_r)[0]
        den = np.concatenate([[1.0], x[:order][::-1]])
        weight = 1.0 / np.maximum(np.abs(np.polyval(den, s)), 1e-300)
    # refine: least squares of the relative error itself (scipy.optimize.least_squares,
    # Levenberg-Marquardt), in log coefficients where all are > 0 (every stable all-pole fit)
    p0 = np.concatenate([[x[order]], den[1:]])
    logs = bool(np.all(p0 > 0))

    def residual(p):
        q = np.exp(p) if logs else p
        r = (hh - q[0] / np.polyval(np.concatenate([[1.0], q[1:]]), s)) / hh
        return np.concatenate([r.real, r.imag])

    sol = optimize.least_squares(residual, np.log(p0) if logs else p0, method="lm")
    q = np.exp(sol.x) if logs else sol.x
    num, den = q[:1], np.concatenate([[1.0], q[1:]])
    g = num[0] / np.polyval(den, s)
    err = float(np.sqrt(np.mean(np.abs((hh - g) / hh) ** 2)))
    return AxisFit(num, den, err, int(sel.sum()))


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
             band_hz: tuple[float, float]) -> bytes:
    """A Bode plot (magnitude and phase per axis) of the data against the fits, as PNG bytes."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    s = 2j * np.pi * f_hz
    for a, (name, fit) in enumerate(zip(("x", "y"), fits, strict=True)):
        g = np.polyval(fit.num, s) / np.polyval(fit.den, s)
        ax[0, a].loglog(f_hz, np.abs(h[a]), ".", ms=3, label="data")
        ax[0, a].loglog(f_hz, np.abs(g), "-", label=f"fit (order {len(fit.den) - 1})")
        ax[1, a].semilogx(f_hz, np.rad2deg(np.unwrap(np.angle(h[a]))), ".", ms=3)
        ax[1, a].semilogx(f_hz, np.rad2deg(np.unwrap(np.angle(g))), "-")
        for row in ax[:, a]:
            row.axvspan(*band_hz, color="0.9", zorder=0)
        ax[0, a].set_title(f"{name} axis: fit error {fit.fit_error:.2%} in the band (shaded)")
        ax[0, a].set_ylabel("|G| [um/V]")
        ax[1, a].set_ylabel("phase [deg]")
        ax[1, a].set_xlabel("frequency [Hz]")
        ax[0, a].legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
