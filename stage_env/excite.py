"""The identification experiment on the simulated stage (``stage-ilc excite``): what a user does
on the real stage before ``stage-ilc identify``.

Both axes are excited **through the loop**: the task's PI holds the stage at the path's start
point and a periodic multisine ``r`` is added at each plant input, where the learned feedforward
enters. The record holds ``r``, the plant input ``u`` (PI plus ``r``) and the gauges' reading
``y`` (the truth plant with its coupling and hysteresis, the task's gauge noise and input
disturbance), one row per sample: the CSV columns ``EXCITE_COLUMNS``.

The multisine (Pintelon and Schoukens, *System Identification: A Frequency Domain Approach*,
ch. 2-3):

- period ``period_samples(fs_hz)``: a power of two near ``fs_hz / LINE_SPACING_HZ`` (4096 at
  20 kHz: lines 4.88 Hz apart); ``periods`` whole periods, the first of them the loop's
  transient (``identify`` leaves it out);
- its lines are the DFT bins of the period within ``band_hz``, taken in turn by x and y
  (**zippered**: each line excites one axis only, so the other axis's response at that line is
  the coupling's alone and never biases an axis's own estimate);
- random phases (``seed``), so the crest factor is about 3-4 and the hysteresis's distortion
  spreads over the lines as noise-like scatter rather than a bias at a few;
- amplitudes ``1 / |S|`` (``S = 1 / (1 + C P)``, the nominal axis and the task's PI), so that
  the **plant input** ``u = S r`` has lines of one amplitude, its RMS per axis ``rms_v``. The
  hysteresis's distortion, of about the same size at every line, is then a like share of each
  line's input. (Lines shaped for a flat response ``y`` instead put little input at low
  frequencies, where the distortion then dominates: on ``circle-200hz``, 17-94 % from the
  linear response below 500 Hz against 1-5 % with a flat input; the gauge noise's share is
  the other way round, and a flat input leaves it at 2-7 % only in the band's top octave.)

The estimate ``identify`` makes from the record (``identify.periodic_response``) is the ratio of
the periods' mean spectra of ``y`` and ``u`` at each axis's lines; in closed loop it is
consistent (the gauge noise enters ``u`` through the PI, but its mean over periods falls as
``1 / sqrt(periods)``), and the periods' spread gives each line's standard deviation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from .feedback import closed_loop
from .records import TrialIO
from .seeding import NoiseStream
from .simulate import Simulator
from .tasks import Task
from .trial import run_trials

#: The lines' spacing the period aims at [Hz]: 5 Hz resolves a mode of damping 0.02 at 2 kHz
#: (half-power width 2 z f = 80 Hz) with 16 lines and keeps a period near 0.2 s.
LINE_SPACING_HZ = 5.0
#: Every ``DETECTION``-th bin of the band is a detection line, excited on neither axis: what the
#: gauges read there beyond the noise is the stage's nonlinear distortion (``identify``)
DETECTION = 8
#: Default input RMS per axis [V]: a tenth of the voltage a 5 um circle takes on the paper's
#: stage (33 V), so the hysteresis (a loop about 1.2 V wide) is a few per cent of the input.
RMS_V = 10.0
#: Default length of the record [s] (whole periods: the nearest count, at least 3).
SECONDS = 10.0
EXCITE_COLUMNS = ("t_s", "r_x_v", "r_y_v", "u_x_v", "u_y_v", "x_um", "y_um")


def period_samples(fs_hz: float) -> int:
    """The multisine's period [samples]: the power of two nearest ``fs_hz / LINE_SPACING_HZ``."""
    return int(2 ** round(np.log2(fs_hz / LINE_SPACING_HZ)))


def default_band(fs_hz: float) -> tuple[float, float]:
    """The band excited by default [Hz]: from the first line to a quarter of the sample rate
    (5 kHz at 20 kHz), below which the sampled response of the continuous model is its ZOH
    image within about 1 % (``identify`` fits the sampled response exactly)."""
    return LINE_SPACING_HZ * 0.5, fs_hz / 4.0


@dataclass(frozen=True)
class Excitation:
    """A record of the experiment: ``t_s (N,)`` [s]; excitation ``r_v``, plant input ``u_v``
    [V] and gauge reading ``y_um`` [um], each ``(2, N)``; the multisine's ``period`` [samples]
    and each axis's excited bins ``lines`` (``(x bins, y bins)`` of the period's DFT)."""

    t_s: np.ndarray
    r_v: np.ndarray
    u_v: np.ndarray
    y_um: np.ndarray
    period: int
    lines: tuple[np.ndarray, np.ndarray]

    def csv_text(self) -> str:
        """The record as CSV text with the header ``EXCITE_COLUMNS`` (what ``identify``
        reads)."""
        import io

        buf = io.StringIO()
        np.savetxt(buf, np.c_[self.t_s, self.r_v.T, self.u_v.T, self.y_um.T], delimiter=",",
                   fmt="%.12g", header=",".join(EXCITE_COLUMNS), comments="")
        return buf.getvalue()


def _sensitivity(sim: Simulator, a: int, f_hz: np.ndarray) -> np.ndarray:
    """``S = 1 / (1 + C P) = 1 - T`` of the nominal axis ``a`` with the task's PI at ``f_hz``
    (``T``, the complementary sensitivity of ``feedback.closed_loop``)."""
    b, den = closed_loop(sim.nominal_axes[a], sim.task.feedback, sim.fs_hz)["complementary"]
    return 1.0 - signal.freqz(b, den, worN=2 * np.pi * np.asarray(f_hz) / sim.fs_hz)[1]


def multisine(sim: Simulator, band_hz: tuple[float, float], rms_v: float, periods: int,
              seed: int) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], int]:
    """The excitation ``(2, periods * period)`` [V], each axis's bins and the period (the
    module docstring)."""
    n_p = period_samples(sim.fs_hz)
    k = np.arange(1, n_p // 2)
    f = k * sim.fs_hz / n_p
    bins = k[(f >= band_hz[0]) & (f <= band_hz[1])]
    if len(bins) < 8:
        raise ValueError(f"the band {band_hz[0]:g}-{band_hz[1]:g} Hz holds {len(bins)} lines "
                         f"{sim.fs_hz / n_p:.3g} Hz apart; give a band of at least 8")
    excited = bins[np.arange(len(bins)) % DETECTION != DETECTION - 1]
    lines = (excited[0::2], excited[1::2])
    rng = np.random.default_rng(seed)
    r = np.zeros((2, n_p))
    for a in range(2):
        kb = lines[a]
        spec = np.zeros(n_p // 2 + 1, dtype=complex)
        spec[kb] = np.exp(2j * np.pi * rng.random(len(kb)))  # the input u's lines
        scale = rms_v / np.sqrt(np.mean(np.fft.irfft(spec, n_p) ** 2))
        spec[kb] /= _sensitivity(sim, a, kb * sim.fs_hz / n_p)  # r = u / S
        r[a] = scale * np.fft.irfft(spec, n_p)
    return np.tile(r, periods), lines, n_p


def excite(task: Task | str, seconds: float = SECONDS, band_hz: tuple[float, float] | None = None,
           rms_v: float = RMS_V, seed: int = 0) -> Excitation:
    """Run the experiment on ``task``'s truth plant (the module docstring): ``seconds`` of
    record (whole periods, at least 3), lines in ``band_hz`` (default ``default_band``),
    input RMS ``rms_v`` per axis, phases and noise of ``seed``. ``ValueError`` for a band
    outside ``(0, fs / 2)``, a non-positive RMS or a record of fewer than 3 periods; and where
    the plant input reaches the truth's voltage limit (a saturated record is not linear)."""
    sim = Simulator(task)
    fs = sim.fs_hz
    band_hz = default_band(fs) if band_hz is None else tuple(float(v) for v in band_hz)
    if not (0 < band_hz[0] < band_hz[1] < fs / 2):
        raise ValueError(f"--band must satisfy 0 < LO < HI < fs / 2 = {fs / 2:g} Hz, got "
                         f"{band_hz[0]:g},{band_hz[1]:g}")
    if not (np.isfinite(rms_v) and rms_v > 0):
        raise ValueError(f"--rms-v must be a number > 0, got {rms_v!r}")
    if not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"--seconds must be a number > 0, got {seconds!r}")
    n_p = period_samples(fs)
    periods = int(round(seconds * fs / n_p))
    if periods < 3:
        raise ValueError(f"--seconds {seconds:g} holds {periods} periods of {n_p / fs:.3g} s; "
                         "the record needs at least 3 (the first is the loop's transient)")
    r, lines, n_p = multisine(sim, band_hz, rms_v, periods, seed)
    n = r.shape[1]
    hold = sim.reference[:, :1]
    nz = sim.task.noise
    stream = NoiseStream(int(seed))
    noise = nz.measurement_std_um * stream.measurement.standard_normal((1, 2, n + 1))
    dist = (nz.disturbance_std_v * stream.disturbance.standard_normal((1, 2, n))
            if nz.disturbance_std_v > 0 else np.zeros((0, 2, n)))
    y = np.empty((1, 2, n + 1))
    u = np.empty((1, 2, n))
    sat = np.zeros(1, dtype=np.bool_)
    ref = np.ascontiguousarray(np.repeat(hold, n + 1, axis=1))
    run_trials(sim.plant, ref, TrialIO(np.ascontiguousarray(r[None]), noise, dist, y, u, sat),
               sim.fast)
    limit = sim.task.truth.voltage_limit_v
    if sat[0]:
        raise ValueError(f"the plant input reached the stage's {limit:g} V limit during the "
                         f"experiment (hold voltage {np.abs(sim.plant.uf0).max():.3g} V, input "
                         f"RMS {rms_v:g} V); lower --rms-v")
    # the gauges read the position relative to the hold point, as a measurement would
    measured = (y + noise)[0, :, :n] - hold
    return Excitation(np.arange(n) / fs, r, u[0] - sim.plant.uf0[:, None], measured, n_p, lines)
