"""The batched engine behind the Gymnasium environments: R agent learning runs and their R ILC
baseline runs, advanced in lockstep with common random numbers.

One engine serves the single environments (R = 1) and the native vector environments (R =
``num_envs``), so both compute exactly the same arithmetic row by row.

Action mapping
--------------
The action is a vector in [-1, 1]^d; component j maps to a physical gain by one of two scales
(t = (a + 1) / 2 in [0, 1]):

- ``log1p`` (gains that may be zero): ``g = s ((1 + hi / s)^t - 1)``: a = -1 gives exactly 0,
  a = 1 gives ``hi``; logarithmic above the knee ``s``, linear below it.
- ``log``: ``g = lo (hi / lo)^t``.

=====  =============  ===========  =====  ======  ========  =========================
index  gain           unit         scale  knee s  range     schemes
=====  =============  ===========  =====  ======  ========  =========================
0      kp (x)         V/um         log1p  0.01    0 ... 20  all
1      kp (y)         V/um         log1p  0.01    0 ... 20  all
2      kd (x)         V/um         log1p  0.01    0 ... 20  all
3      kd (y)         V/um         log1p  0.01    0 ... 20  all
4      q_cutoff_hz    Hz           log            100 ...   all
                                                  5000
5      kp_eps         V/um         log1p  0.01    0 ... 50  ilc+ccilc, ilc+nlccilc
6      kd_eps         V/um         log1p  0.01    0 ... 50  ilc+ccilc, ilc+nlccilc
7      alpha          1            log1p  0.01    0 ... 10  ilc+nlccilc
8      delta_um       um           log            1e-4 ...  ilc+nlccilc
                                                  1
=====  =============  ===========  =====  ======  ========  =========================

``d`` is 5 for ``ilc``, 7 for ``ilc+ccilc`` and 9 for ``ilc+nlccilc``; ``q_order`` and the
integral learning gains ``ki`` (an extension of the paper's law, ``GainSet.ki``) are the task's
(its default gains for the scheme), not part of the action.

Observation
-----------
Features of the last trial, from what a real stage would measure (the gauge readings), over the
task's measurement window; logarithms are base 10 of values in um, floored at 1e-8 um; every
entry is clipped to [-10, 10], so the observation is finite even after divergence.

=======  ==========================================================================
index    feature
=======  ==========================================================================
0        log10 measured contour RMS [um]
1        log10 measured contour max [um]
2        log10 measured tracking RMS, x [um]
3        log10 measured tracking RMS, y [um]
4        log10 (measured contour RMS / noise floor)
5 ... 8  log10 RMS of the measured contour error in the bands 0-500 Hz, 500-1500 Hz,
         1500-4000 Hz and 4000-10000 Hz [um]
9        iteration / iterations_per_run (0 at the PI-only first trial)
10 ...   the previous action (zeros at the first trial of a run)
=======  ==========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..contour import contour_error
from ..gains import GainSet
from ..schemes import (
    GAIN_ROW,
    SCHEME_CODES,
    butter_lowpass_batch,
    check_cutoffs,
    check_scheme,
    filtfilt_rows,
    gain_row,
    integral_lead,
    nonlinear_gain,
)
from ..score import trial_score
from ..seeding import pcg64_spawn_array
from ..simulate import (
    DIVERGENCE_LIMIT_UM,
    DIVERGENCE_LIMIT_V,
    METRIC_CAP,
    NoiseStream,
    Simulator,
    noise_floor,
)
from ..tasks import Task, load_task
from ..trajectory import Circle, Square
from .fused import (
    PATH_CIRCLE,
    PATH_SQUARE,
    _metrics_kernel,
    clip_actions,
    finish_step,
    fused_step,
)

#: Names of the action components, in order (the first ``d`` are used).
ACTION_NAMES = ("kp_x", "kp_y", "kd_x", "kd_y", "q_cutoff_hz", "kp_eps", "kd_eps", "alpha", "delta_um")
#: Names of a gain row's columns (``actions_to_array``): the actions', then the integral gains
GAIN_NAMES = (*ACTION_NAMES, "ki_x", "ki_y")
#: Scale, knee / low end, high end of each component (see the module docstring).
ACTION_SCALES = (
    ("log1p", 0.01, 20.0), ("log1p", 0.01, 20.0), ("log1p", 0.01, 20.0), ("log1p", 0.01, 20.0),
    ("log", 100.0, 5000.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 50.0), ("log1p", 0.01, 10.0),
    ("log", 1.0e-4, 1.0),
)
ACTION_DIMS = {"ilc": 5, "ilc+ccilc": 7, "ilc+nlccilc": 9}
#: the highest Q cutoff the engine applies, as a fraction of the sample rate (see ``step``)
Q_MAX_NYQUIST_FRACTION = 0.45
BANDS_HZ = ((0.0, 500.0), (500.0, 1500.0), (1500.0, 4000.0), (4000.0, 10000.0))
OBS_BASE = 10
#: The observation's band features (log10 of the measured contour error's RMS in BANDS_HZ).
OBS_BANDS = slice(5, 9)
OBS_CLIP = 10.0
LOG_FLOOR_UM = 1.0e-8
REWARDS = ("baseline", "contour")


def action_dim(scheme: str) -> int:
    check_scheme(scheme)
    if scheme not in ACTION_DIMS:
        raise ValueError(f"scheme {scheme!r} has no learning gains; choose one of {list(ACTION_DIMS)}")
    return ACTION_DIMS[scheme]


_LO = np.array([lo for _, lo, _ in ACTION_SCALES])
_IS_LOG1P = np.array([kind == "log1p" for kind, _, _ in ACTION_SCALES])
_RATE = np.array([np.log1p(hi / lo) if kind == "log1p" else np.log(hi / lo)
                  for kind, lo, hi in ACTION_SCALES])


def actions_to_array(actions: np.ndarray, ki: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Gain rows ``(R, GAIN_ROW)`` (``schemes.gain_row``: the columns ``ACTION_NAMES``, then
    ``ki_x, ki_y``) of actions ``(R, d)`` in [-1, 1]; the action components beyond d are 0
    (delta_um: 0.01, unused); ``ki``: the integral learning gains of every row (not an action:
    the task's default for the scheme)."""
    a = np.asarray(actions, dtype=float)
    d = a.shape[1]
    out = np.zeros((a.shape[0], GAIN_ROW))
    out[:, 8] = 0.01
    out[:, 9:11] = ki
    x = 0.5 * (np.minimum(np.maximum(a, -1.0), 1.0) + 1.0) * _RATE[:d]
    out[:, :d] = _LO[:d] * np.where(_IS_LOG1P[:d], np.expm1(x), np.exp(x))
    return out


def gains_to_array(g: GainSet) -> np.ndarray:
    """The gain row of ``g`` (``schemes.gain_row``)."""
    return gain_row(g)


def array_to_gains(row: np.ndarray, scheme: str, q_order: int) -> GainSet:
    """The GainSet of one gain row (unused terms of the scheme set to 0; a row of 9 entries has
    ``ki = 0``).

    Rows from ``actions_to_array`` are valid by construction (finite, >= 0, cutoff in
    100 ... 5000 Hz), so the value type's checks are skipped for them (this runs every step).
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


def gains_to_action_vector(g: GainSet, scheme: str) -> np.ndarray:
    """The action (float32, shape (d,)) that maps to ``g``; raises if a gain is out of range."""
    d = action_dim(scheme)
    vals = gains_to_array(g)
    out = np.empty(d)
    for j in range(d):
        kind, lo, hi = ACTION_SCALES[j]
        v = vals[j]
        low = 0.0 if kind == "log1p" else lo
        if not low <= v <= hi * (1 + 1e-12):
            raise ValueError(
                f"gain {ACTION_NAMES[j]} = {v:g} is outside the action range [{low:g}, {hi:g}]"
            )
        t = np.log1p(v / lo) / np.log1p(hi / lo) if kind == "log1p" else np.log(v / lo) / np.log(hi / lo)
        out[j] = 2.0 * t - 1.0
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def check_actions(actions, num: int, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate a batch of actions ``(num, d)``: NaN/inf raise ``ValueError`` naming the action;
    values outside [-1, 1] are clipped. Returns (clipped actions, clipped flags)."""
    try:
        a = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be a numeric array of shape ({d},), got {actions!r}") from None
    if num == 1 and a.shape == (d,):
        a = a[None]
    if a.shape != (num, d):
        want = f"({d},)" if num == 1 else f"({num}, {d})"
        raise ValueError(f"action must have shape {want}, got {np.shape(actions)}")
    if clip_actions is not None:  # the checks and the clipping in one compiled call
        out, clipped = np.empty(a.shape), np.empty(num, dtype=bool)
        if clip_actions(a, out, clipped):
            return out, clipped
    if not np.isfinite(a).all():
        raise ValueError(f"action contains NaN or inf: {np.asarray(actions).tolist()}")
    clipped = ((a < -1.0) | (a > 1.0)).any(axis=1)
    return np.minimum(np.maximum(a, -1.0), 1.0), clipped  # np.clip's numbers, a third of its time


def band_tables(width: int, fs_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tables of the band features over a window of ``width`` samples at ``fs_hz``.

    Returns
    -------
    weights : ndarray, shape (width // 2 + 1, len(BANDS_HZ))
        1 where ``rfft`` bin k lies in band b (``lo <= f_k < hi``), else 0 (the reference path's
        FFT bands).
    dft : ndarray, shape (2, (width - 1) // 2, nbins)
        cos and sin of ``2 pi k s / width`` for s = 1 ... (width - 1) // 2 and the nbins bins
        that lie in a band (the fused kernel's folded direct DFT, ``fused._band_rms``).
    bins : ndarray of int64, shape (2, nbins)
        Those bins' indices k and their bands.
    """
    freqs = np.fft.rfftfreq(width, 1.0 / fs_hz)
    weights = np.stack([(freqs >= lo) & (freqs < hi) for lo, hi in BANDS_HZ]).T.astype(float)
    bins, band_of = np.nonzero(weights)
    phase = 2.0 * np.pi * np.outer(np.arange(1, (width - 1) // 2 + 1), bins) / width
    return weights, np.stack([np.cos(phase), np.sin(phase)]), np.stack([bins, band_of]).astype(np.int64)


@dataclass
class StepResult:
    """What one engine step (or run start) returns, per run (arrays of leading size R)."""

    obs: np.ndarray
    reward: np.ndarray
    diverged: np.ndarray
    saturated: np.ndarray
    contour_rms_um: np.ndarray
    contour_max_um: np.ndarray
    contour_rms_measured_um: np.ndarray
    tracking_rms_um: np.ndarray
    baseline_contour_rms_um: np.ndarray
    iteration: np.ndarray
    #: the baseline's true tracking RMS (R, 2), and the score of agent and baseline (R,) [um]
    baseline_tracking_rms_um: np.ndarray
    score_um: np.ndarray
    baseline_score_um: np.ndarray


class StageEngine:
    """R agent runs of ``scheme`` and R baseline runs of ``ilc`` with the task's default gains.

    Run r of the agent and run r of the baseline see the same gauge noise and disturbance at
    every iteration (one noise stream per run seed, drawn once and applied to both).

    Parameters
    ----------
    task : Task or str
    scheme : {"ilc", "ilc+ccilc", "ilc+nlccilc"}
    num_runs : int
    iterations_per_run : int
    reward : {"baseline", "contour"}
        ``baseline``: ``log(baseline score / agent score)``, the per-trial score of
        ``stage_env.score`` (true contour and tracking RMS, the task's tracking weight);
        ``contour``: ``-log(agent true contour RMS / 1 um)``.
    fast : bool
        Advance a step in one compiled, threaded call (``fused.fused_step``; default, for circle
        and square paths) or by the separate batch calls of the reference path (``False``).
        Both give the same numbers (to 1e-12).
    """

    def __init__(self, task: Task | str, scheme: str, num_runs: int, iterations_per_run: int,
                 reward: str = "baseline", fast: bool = True) -> None:
        self.sim = sim = Simulator(task)
        self.task = sim.task
        self.scheme = scheme
        self.d = action_dim(scheme)
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; choose one of {', '.join(REWARDS)}")
        self.reward_mode = reward
        if isinstance(iterations_per_run, bool) or not isinstance(iterations_per_run, int) \
                or iterations_per_run < 1:
            raise ValueError(f"iterations_per_run must be a whole number >= 1, got {iterations_per_run!r}")
        self.iterations_per_run = iterations_per_run
        self.R = int(num_runs)
        self.q_order = self.task.gains_for(scheme).q_order
        self.baseline_gains = self.task.gains_for("ilc")
        #: the baseline's gain row (the fused step's plain-ILC update reads kp, kd and ki)
        self._base_row = gains_to_array(self.baseline_gains)
        #: the agent's integral learning gains (the task's for the scheme; not an action)
        self.ki = self.task.gains_for(scheme).ki
        self.noise_floor_um = noise_floor(sim)
        R, n = self.R, sim.n
        self.u = np.zeros((R, 2, n))
        self.u_base = np.zeros((R, 2, n))
        self.iteration = np.zeros(R, dtype=np.int64)
        self.diverged = np.zeros(R, dtype=bool)
        self.base_diverged = np.zeros(R, dtype=bool)
        self.prev_action = np.zeros((R, self.d))
        self.seeds = np.zeros(R, dtype=np.int64)
        self.rngs: list[NoiseStream | None] = [None] * R
        # last trial's measured tracking error, contour error and direction (agent), and the
        # baseline's measured tracking error
        self._e = np.zeros((R, 2, n + 1))
        self._eps = np.zeros((R, n + 1))
        self._dir = np.zeros((R, 2, n + 1))
        self._e_base = np.zeros((R, 2, n + 1))
        self.last: StepResult | None = None
        # the agent's last true position over the measurement window (what render draws)
        self.last_position = np.zeros((R, 2, sim.measure.stop - sim.measure.start))
        # (true contour RMS, baseline's) of each iteration of the current run, run i's first
        # _hist_len[i] rows (an array that doubles when full: no per-run Python list appends)
        self._hist = np.zeros((R, 32, 2))
        self._hist_len = np.zeros(R, dtype=np.int64)
        m = sim.measure
        self._band_weights, self._dft, self._bins = band_tables(m.stop - m.start, sim.path.fs_hz)
        self._lohi = (m.start, m.stop)
        self._base_q = butter_lowpass_batch(np.array([self.baseline_gains.q_cutoff_hz]),
                                            self.baseline_gains.q_order, sim.fs_hz)
        self._q_width = max(self.q_order, self.baseline_gains.q_order)
        kp_b, kd_b = np.asarray(self.baseline_gains.kp), np.asarray(self.baseline_gains.kd)
        self._base_kpkd = (kp_b + kd_b)[:, None]
        self._base_kd = kd_b[:, None]
        self.obs_dim = OBS_BASE + self.d
        self._arange = np.arange(self.R)
        path = sim.path
        if isinstance(path, Circle):
            self._path = (PATH_CIRCLE, float(path.center_um[0]), float(path.center_um[1]),
                          float(path.radius_um))
        elif isinstance(path, Square):
            self._path = (PATH_SQUARE, float(path.center_um[0]), float(path.center_um[1]),
                          float(path.side_um) / 2)
        else:
            self._path = None
        self.fast = bool(fast) and fused_step is not None and self._path is not None
        if self.fast:
            # the PCG64 states of each run's two noise streams (gauge noise, disturbance) as
            # words, (R, 2, 4) uint64 (stage_env.seeding.pcg64_spawn_array): the kernel draws
            # NumPy's numbers from them and writes them back
            self._pcg = np.zeros((R, 2, 4), dtype=np.uint64)

    # --- runs ----------------------------------------------------------------------------------
    def start(self, idx: np.ndarray, seeds: np.ndarray) -> StepResult:
        """Start new runs ``idx`` with noise seeds ``seeds``: simulate their PI-only first trial
        (the same for agent and baseline). Returns the result of all R runs (others unchanged)."""
        idx = np.asarray(idx, dtype=np.int64)
        sim = self.sim
        seeds = [int(s) for s in seeds]
        if len(seeds) != len(idx):
            raise ValueError(f"start got {len(seeds)} seeds for {len(idx)} runs")
        if self.fast:
            # NoiseStream(seed)'s generator states, for the batch at once (NumPy's exactly);
            # the kernel draws from them (self.rngs stays None: the reference path's)
            self._pcg[idx] = pcg64_spawn_array(seeds)
        else:
            for i, s in zip(idx.tolist(), seeds, strict=True):
                self.rngs[i] = NoiseStream(s)
        self.seeds[idx] = seeds
        self.u[idx] = 0.0
        self.u_base[idx] = 0.0
        self.iteration[idx] = 0
        self.diverged[idx] = False
        self.base_diverged[idx] = False
        self.prev_action[idx] = 0.0
        k = len(idx)
        if self.fast:
            # the fused step from a zero learning state is the PI-only trial (the update of
            # zeros is exactly zero), for agent and baseline alike; it writes the new state
            for arr in (self._e, self._e_base, self._eps, self._dir):
                arr[idx] = 0.0
            g = np.zeros((k, GAIN_ROW))
            g[:, 4] = self.baseline_gains.q_cutoff_hz
            g[:, 8] = 1.0
            no = np.zeros(k, dtype=bool)
            self._hist_len[idx] = 0
            return self._finish(idx, self.prev_action[idx], self._run_fused(idx, g, no, no), True)
        else:
            noise, dist = sim.draw_noise([self.rngs[i] for i in idx])
            rec = sim.trial(self.u[idx], noise, dist)
            pos, meas = rec.position, rec.measured
            ce = contour_error(sim.path, meas)
            lo, hi = self._lohi
            eps_true = contour_error(sim.path, pos[..., lo:hi]).eps
            met, _, _ = self._metrics(pos, meas, rec.voltage, rec.saturated, eps_true, ce.eps)
            met["baseline_tracking_rms_um"] = met["tracking_rms_um"]  # the same trial
            e = sim.reference - meas
            self._e[idx] = e
            self._e_base[idx] = e
            self._eps[idx] = ce.eps
            self._dir[idx] = ce.direction
            self.last_position[idx] = pos[..., lo:hi]
        res = self.last if self.last is not None else self._result_template()
        self._write(res, idx, met, met["contour_rms_um"], np.zeros(k, dtype=bool))
        self._hist_len[idx] = 0
        self._record(idx, met["contour_rms_um"], met["contour_rms_um"])
        res.reward[idx] = 0.0
        self.last = res
        return res

    def step(self, idx: np.ndarray, actions: np.ndarray, gains: np.ndarray | None = None) -> StepResult:
        """One learning iteration of runs ``idx`` with clipped actions ``(len(idx), d)``
        (``gains``: their gain rows, ``actions_to_array(actions, self.ki)``, if already known)."""
        idx = np.asarray(idx, dtype=np.int64)
        k = len(idx)
        # all runs (the usual case): slices, so that reads are views
        sel = slice(None) if k == self.R and (k == 1 or (idx == self._arange).all()) else idx
        g = actions_to_array(actions, self.ki) if gains is None else gains.copy()
        if self.scheme == "ilc":
            g[:, 5:8] = 0.0
        elif self.scheme == "ilc+ccilc":
            g[:, 7] = 0.0
        # the action map's cutoffs reach 5 kHz; at sample rates below 11.1 kHz the top of that
        # range is held at 0.45 fs, below Nyquist (at 20 kHz nothing changes)
        np.minimum(g[:, 4], Q_MAX_NYQUIST_FRACTION * self.sim.fs_hz, out=g[:, 4])
        was = self.diverged[sel].copy()
        base_was = self.base_diverged[sel].copy()
        if self.fast and not was.any() and not base_was.any():
            # the usual case (no frozen run): the step's end compiled too (finish_step)
            return self._finish(idx, actions, self._run_fused(idx, g, was, base_was), False)
        if self.fast:
            met, base_rms, base_div = self._step_fused(idx, g, was, base_was)
        else:
            met, base_rms, base_div = self._step_reference(idx, sel, g, was, base_was)
        prev = self.last
        if was.any() and prev is not None:  # frozen (diverged) runs keep their last metrics
            # (those the result keeps; the observation's other features are the new trial's)
            for key in ("contour_rms_um", "contour_max_um", "contour_rms_measured_um",
                        "tracking_rms_um"):
                met[key][was] = getattr(prev, key)[idx[was]]
        if base_was.any() and prev is not None:
            base_rms[base_was] = prev.baseline_contour_rms_um[idx[base_was]]
            met["baseline_tracking_rms_um"][base_was] = prev.baseline_tracking_rms_um[idx[base_was]]
        div = was | met["diverged"]
        base_div = base_was | base_div
        self.diverged[sel] = div
        self.base_diverged[sel] = base_div
        if div.any():
            self.u[idx[div]] = 0.0
        if base_div.any():
            self.u_base[idx[base_div]] = 0.0
        self.iteration[sel] += 1
        self.prev_action[sel] = actions
        res = self.last if self.last is not None else self._result_template()
        self._write(res, sel, met, base_rms, div)
        self._record(idx, met["contour_rms_um"], base_rms)
        self.last = res
        return res

    def history(self, run: int) -> np.ndarray:
        """``(iterations so far + 1, 2)``: true contour RMS [um] of run ``run``'s agent and of its
        ILC baseline at each iteration of its current run (row 0: the PI-only first trial)."""
        return self._hist[run, : self._hist_len[run]].copy()

    def _record(self, idx: np.ndarray, rms: np.ndarray, base_rms: np.ndarray) -> None:
        """Append one iteration's (rms, base_rms) to the history of runs ``idx``."""
        pos = self._hist_len[idx]
        if pos.max() >= self._hist.shape[1]:
            self._grow_history()
        self._hist[idx, pos, 0] = rms
        self._hist[idx, pos, 1] = base_rms
        self._hist_len[idx] = pos + 1

    def _grow_history(self) -> None:
        grown = np.zeros((self.R, 2 * self._hist.shape[1], 2))
        grown[:, : self._hist.shape[1]] = self._hist
        self._hist = grown

    def _step_fused(self, idx, g, was, base_was) -> tuple[dict, np.ndarray, np.ndarray]:
        """The step's trials, metrics and learning-state updates in one ``fused_step`` call."""
        return self._collect(*self._run_fused(idx, g, was, base_was))

    def _finish(self, idx: np.ndarray, actions: np.ndarray, raw: tuple, starting: bool) -> StepResult:
        """The end of a step of runs ``idx`` none of which was frozen, in one compiled call
        (``fused.finish_step``: what ``_collect``, the rest of ``step``, ``_write`` and ``_record``
        do, the same operations), or of their PI-only first trial (``starting``: reward 0, no
        divergence judged); ``raw``: ``_run_fused``'s outputs."""
        rms_t, max_t, worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, bands = raw
        res = self.last if self.last is not None else self._result_template()
        actions = np.ascontiguousarray(actions, dtype=np.float64)

        def finish() -> bool:
            return finish_step(
                idx, rms_t, worst_e, worst_u, sat, max_t, rms_m, max_m, trk, trk_m, bands,
                actions, starting, DIVERGENCE_LIMIT_UM, DIVERGENCE_LIMIT_V, LOG_FLOOR_UM,
                float(self.noise_floor_um), self.iterations_per_run, OBS_CLIP, self.diverged,
                self.base_diverged, self.iteration, self.prev_action, self.u, self.u_base,
                self._hist, self._hist_len, res.obs, res.diverged, res.saturated,
                res.contour_rms_um, res.contour_max_um, res.contour_rms_measured_um,
                res.tracking_rms_um, res.baseline_contour_rms_um, res.iteration,
            )

        if not finish():  # a history full: nothing written yet; grown, the call reads the new one
            self._grow_history()
            finish()
        k = len(idx)
        self._scores(res, idx, rms_t[:k], trk[:k], rms_t[k:], trk[k:])
        res.reward[idx] = 0.0 if starting else self._reward(
            res.score_um[idx], res.baseline_score_um[idx], rms_t[:k])
        self.last = res
        return res

    def _scores(self, res: StepResult, idx, rms, trk, base_rms, base_trk) -> None:
        """The baseline's tracking and both scores (``stage_env.score.trial_score``) into
        ``res`` (rows ``idx``)."""
        w = self.task.score.tracking_weight
        res.baseline_tracking_rms_um[idx] = base_trk
        res.score_um[idx] = trial_score(rms, trk, w)
        res.baseline_score_um[idx] = trial_score(base_rms, base_trk, w)

    def _run_fused(self, idx, g, was, base_was) -> tuple[np.ndarray, ...]:
        """``fused_step`` on runs ``idx``: its raw outputs (rows :k the agent's, k: the
        baseline's, where two k)."""
        sim = self.sim
        k = len(idx)
        lo, hi = self._lohi
        check_cutoffs(g[:, 4], sim.fs_hz)
        bq, aq, zq = self._base_q
        rms_t, max_t, worst_e, worst_u = (np.empty(2 * k) for _ in range(4))
        sat = np.empty(2 * k, dtype=np.bool_)
        rms_m, max_m = np.empty(k), np.empty(k)
        trk, trk_m = np.empty((2 * k, 2)), np.empty((k, 2))  # trk: agent rows, then baseline
        bands = np.empty((k, len(BANDS_HZ)))
        nz = self.task.noise
        kind, cx, cy, size = self._path
        fused_step(
            sim._A, sim._B, sim._C, sim._cpl, sim._c0, sim._c1, sim._ulim, sim._hyst, sim._x0,
            sim._uf0, sim.reference, kind, cx, cy, size, lo, hi, idx, SCHEME_CODES[self.scheme],
            np.ascontiguousarray(g), self.q_order, float(sim.fs_hz), self._base_row, bq[0], aq[0],
            zq[0], 3 * (self.baseline_gains.q_order + 1), was, base_was, self._pcg,
            float(nz.measurement_std_um), float(nz.disturbance_std_v), self.u,
            self.u_base, self._e, self._eps, self._dir, self._e_base, self.last_position, rms_t,
            max_t, worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, self._dft, self._bins, bands,
        )
        return rms_t, max_t, worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, bands

    def _collect(self, rms_t, max_t, worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, bands
                 ) -> tuple[dict, np.ndarray, np.ndarray]:
        """The metrics dict of the agent's k trials (rows :k of the 2k-row arrays; with the
        baseline's true tracking RMS, rows k:), and the baseline's true contour RMS and
        divergence flags (rows k:)."""
        k = rms_m.shape[0]
        diverged = ~((worst_e <= DIVERGENCE_LIMIT_UM) & (worst_u <= DIVERGENCE_LIMIT_V))
        out = {
            "contour_rms_um": rms_t[:k],
            "contour_max_um": max_t[:k],
            "contour_rms_measured_um": rms_m,
            "contour_max_measured_um": max_m,
            "tracking_rms_um": trk[:k],
            "baseline_tracking_rms_um": trk[k:],
            "tracking_rms_measured_um": trk_m,
            "saturated": np.asarray(sat[:k], dtype=bool).copy(),
            "diverged": diverged[:k],
            "bands": bands,
        }
        return out, rms_t[k:], diverged[k:]

    def _step_reference(self, idx, sel, g, was, base_was) -> tuple[dict, np.ndarray, np.ndarray]:
        """The step by separate batch calls (update, Q, noise, trial, contour, metrics)."""
        sim = self.sim
        k = len(idx)
        n = sim.n
        u_all = np.empty((2 * k, 2, n))
        self._update(self.u[sel], self._e[sel], self._eps[sel], self._dir[sel], g,
                     self.u_base[sel], self._e_base[sel], u_all)
        if was.any():
            u_all[:k][was] = 0.0
        if base_was.any():
            u_all[k:][base_was] = 0.0
        noise, dist = sim.draw_noise([self.rngs[i] for i in idx])
        noise2 = np.empty((2 * k, 2, n + 1))
        noise2[:k] = noise
        noise2[k:] = noise
        dist2 = np.empty((2 * k, 2, n))
        dist2[:k] = dist
        dist2[k:] = dist
        rec = sim.trial(u_all, noise2, dist2)
        pos, meas = rec.position, rec.measured
        ce = contour_error(sim.path, meas[:k])
        lo, hi = self._lohi
        eps_true = contour_error(sim.path, pos[..., lo:hi]).eps
        met, base_rms, base_div = self._metrics(pos, meas[:k], rec.voltage, rec.saturated, eps_true,
                                                ce.eps)
        self.u[sel] = u_all[:k]
        self.u_base[sel] = u_all[k:]
        e = sim.reference - meas
        if was.any():
            keep = ~was
            upd = idx[keep]
            self._e[upd] = e[:k][keep]
            self._eps[upd] = ce.eps[keep]
            self._dir[upd] = ce.direction[keep]
            self.last_position[upd] = pos[:k, :, lo:hi][keep]
        else:
            self._e[sel] = e[:k]
            self._eps[sel] = ce.eps
            self._dir[sel] = ce.direction
            self.last_position[sel] = pos[:k, :, lo:hi]
        if base_was.any():
            self._e_base[idx[~base_was]] = e[k:][~base_was]
        else:
            self._e_base[sel] = e[k:]
        return met, base_rms, base_div

    # --- pieces --------------------------------------------------------------------------------
    def _update(self, u, e, eps, direction, g, u_base, e_base, out) -> None:
        """SPEC Eqs. 5, 8, 10 with per-run gains (rows of ``g``) for the agent's runs, and plain
        ILC with the baseline gains for the baseline runs, Q filtered in one compiled call;
        writes ``out`` (2k, 2, N): agent runs first."""
        k = u.shape[0]
        kp = g[:, 0:2, None]
        kd = g[:, 2:4, None]
        v = out[:k]
        np.multiply(kp + kd, e[..., 1:], out=v)
        v -= kd * e[..., :-1]
        v += u
        if g.shape[1] > 9 and (g[:, 9:11] != 0.0).any():  # the integral term
            v += integral_lead(e, g[:, 9:11, None], self.sim.ts_s)
        if self.scheme != "ilc":
            with np.errstate(invalid="ignore", over="ignore"):  # diverged runs: zeroed below
                s = (g[:, 5:6] + g[:, 6:7]) * eps[:, 1:] - g[:, 6:7] * eps[:, :-1]
                if self.scheme == "ilc+nlccilc":
                    s = s * (1.0 + nonlinear_gain(eps[:, 1:], g[:, 7:8], g[:, 8:9]))
                v += direction[..., 1:] * s[:, None, :]
        vb = out[k:]
        np.multiply(self._base_kpkd, e_base[..., 1:], out=vb)
        vb -= self._base_kd * e_base[..., :-1]
        vb += u_base
        if any(self.baseline_gains.ki):
            vb += integral_lead(e_base, np.asarray(self.baseline_gains.ki)[:, None],
                                self.sim.ts_s)
        b, a, zi = butter_lowpass_batch(g[:, 4], self.q_order, self.sim.fs_hz)
        m = self._q_width
        rows = 4 * k
        bb = np.zeros((rows, m + 1))
        aa = np.zeros((rows, m + 1))
        zz = np.zeros((rows, m))
        n_a = self.q_order
        bb[: 2 * k, : n_a + 1] = np.repeat(b, 2, axis=0)
        aa[: 2 * k, : n_a + 1] = np.repeat(a, 2, axis=0)
        zz[: 2 * k, :n_a] = np.repeat(zi, 2, axis=0)
        bq, aq, zq = self._base_q
        n_b = self.baseline_gains.q_order
        bb[2 * k :, : n_b + 1] = bq
        aa[2 * k :, : n_b + 1] = aq
        zz[2 * k :, :n_b] = zq
        padlen = np.empty(rows, dtype=np.int64)
        padlen[: 2 * k] = 3 * (n_a + 1)
        padlen[2 * k :] = 3 * (n_b + 1)
        flat = out.reshape(rows, -1)
        flat[:] = filtfilt_rows(bb, aa, zz, flat, padlen)

    def _metrics(self, pos, meas, volt, sat, eps_true_w, eps_meas) -> tuple[dict, np.ndarray, np.ndarray]:
        """Window metrics of a batch: the agent's trials (the first ``len(meas)`` rows) in a
        dict, and the true contour RMS and divergence flags of the remaining (baseline) rows.
        ``eps_true_w``: true contour error over the window only (all rows); ``eps_meas``:
        measured contour error of the agent's trials, whole trial."""
        lo, hi = self._lohi
        k = meas.shape[0]
        rows = pos.shape[0]
        rms_t, max_t, worst_e, worst_u = (np.empty(rows) for _ in range(4))
        rms_m, max_m = np.empty(k), np.empty(k)
        trk, trk_m = np.empty((rows, 2)), np.empty((k, 2))
        _metrics_kernel(self.sim.reference, np.ascontiguousarray(pos), np.ascontiguousarray(meas),
                        np.ascontiguousarray(volt), np.ascontiguousarray(eps_true_w),
                        np.ascontiguousarray(eps_meas), lo, hi, rms_t, max_t, worst_e, worst_u,
                        rms_m, max_m, trk, trk_m)
        return self._collect(rms_t, max_t, worst_e, worst_u, sat, rms_m, max_m, trk, trk_m,
                             self._bands(eps_meas[:, lo:hi]))

    def _bands(self, em: np.ndarray) -> np.ndarray:
        """RMS of the measured contour error ``em`` (k, window) in ``BANDS_HZ`` (k, 4) by NumPy's
        FFT (the fused kernel's ``_band_rms`` computes the same by a direct DFT); values beyond
        +-``METRIC_CAP`` (and NaN) count as the cap, and so the bands are finite."""
        if not (np.abs(em) <= METRIC_CAP).all():
            em = np.clip(np.nan_to_num(em, nan=METRIC_CAP), -METRIC_CAP, METRIC_CAP)
        spec = np.fft.rfft(em, axis=-1)
        power = spec.real**2 + spec.imag**2
        power[:, 1:] *= 2.0  # one-sided
        return np.minimum(np.sqrt(power @ self._band_weights) / em.shape[-1], METRIC_CAP)

    def _result_template(self) -> StepResult:
        R = self.R
        z = np.zeros(R)
        return StepResult(
            obs=np.zeros((R, self.obs_dim), dtype=np.float32), reward=z.copy(),
            diverged=np.zeros(R, dtype=bool), saturated=np.zeros(R, dtype=bool),
            contour_rms_um=z.copy(), contour_max_um=z.copy(), contour_rms_measured_um=z.copy(),
            tracking_rms_um=np.zeros((R, 2)), baseline_contour_rms_um=z.copy(),
            iteration=np.zeros(R, dtype=np.int64), baseline_tracking_rms_um=np.zeros((R, 2)),
            score_um=z.copy(), baseline_score_um=z.copy(),
        )

    def _reward(self, score: np.ndarray, base_score: np.ndarray, rms: np.ndarray) -> np.ndarray:
        """The reward of the agent's score [um] beside its baseline's (``baseline``), or of its
        true contour RMS ``rms`` [um] alone (``contour``)."""
        if self.reward_mode == "baseline":
            return np.log(np.maximum(base_score, LOG_FLOOR_UM) / np.maximum(score, LOG_FLOOR_UM))
        return -np.log(np.maximum(rms, LOG_FLOOR_UM))

    def _write(self, res: StepResult, idx, met, base_rms, div) -> None:
        rms = met["contour_rms_um"]
        self._scores(res, idx, rms, met["tracking_rms_um"], base_rms, met["baseline_tracking_rms_um"])
        res.reward[idx] = self._reward(res.score_um[idx], res.baseline_score_um[idx], rms)
        res.diverged[idx] = div
        res.saturated[idx] = met["saturated"]
        res.contour_rms_um[idx] = rms
        res.contour_max_um[idx] = met["contour_max_um"]
        res.contour_rms_measured_um[idx] = met["contour_rms_measured_um"]
        res.tracking_rms_um[idx] = met["tracking_rms_um"]
        res.baseline_contour_rms_um[idx] = base_rms
        res.iteration[idx] = self.iteration[idx]
        k = len(rms)
        obs = np.empty((k, self.obs_dim))
        # the logged features (0 ... 8) in one log10 call
        obs[:, 0] = met["contour_rms_measured_um"]
        obs[:, 1] = met["contour_max_measured_um"]
        obs[:, 2:4] = met["tracking_rms_measured_um"]
        obs[:, 4] = met["contour_rms_measured_um"] / max(self.noise_floor_um, LOG_FLOOR_UM)
        obs[:, OBS_BANDS] = met["bands"]
        np.log10(np.maximum(obs[:, :9], LOG_FLOOR_UM), out=obs[:, :9])
        obs[:, 9] = self.iteration[idx] / self.iterations_per_run
        obs[:, OBS_BASE:] = self.prev_action[idx]
        # every input is finite (metrics are capped), so clipping is all that is needed
        np.minimum(obs, OBS_CLIP, out=obs)
        np.maximum(obs, -OBS_CLIP, out=obs)
        res.obs[idx] = obs


def make_task(task: Task | str, measurement_std_um: float | None = None,
              disturbance_std_v: float | None = None, truth: dict | None = None) -> Task:
    """The task with the environment's noise and truth-plant overrides applied."""
    t = load_task(task)
    noise = {}
    if measurement_std_um is not None:
        noise["measurement_std_um"] = measurement_std_um
    if disturbance_std_v is not None:
        noise["disturbance_std_v"] = disturbance_std_v
    if truth is not None and not isinstance(truth, dict):
        raise ValueError(f"truth must be a dict of truth-plant overrides, got {truth!r}")
    if noise or truth:
        t = t.with_overrides(**({"noise": noise} if noise else {}), **({"truth": truth} if truth else {}))
    return t
