"""Default learning gains designed from a task's nominal model, with a robustness margin.

A task file without a ``[gains.<scheme>]`` table gets the gains of this rule (``design_gains``);
the named tasks' tables hold what the rule gives for them (a test checks), so every default has
the same reason.

The rule
--------
In the long-trial (frequency-domain) approximation of ILC with learning function L, Q filter Q
and nominal process sensitivity P (feedforward to position through the PI loop), the error left
after i trials at a harmonic w of the path is

    e_i = e_inf + T^i (e_0 - e_inf),   T = Q (1 - L P),   e_inf = e_0 (1 - Q) / (1 - T),

with e_0 the error of the PI-only trial. Among the candidates of ``CANDIDATES`` (PD gains and the
integral term as multiples of the feedback's kp and ki, and Q cutoffs), the rule keeps those that
converge monotonically for every plant of the uncertainty class below, with a margin,

    |Q(w)| (|1 - L P(w)| + W(f) |L P(w)|) <= 1 - MARGIN    for every frequency,

and ranks them by their predicted error after ``score.iteration`` trials (harmonics of the
nominal PI-only trial, both axes), together with the gauge noise the learning feeds back
(``sigma^2 mean_w |P Q L / (1 - T)|^2``). The ``SIMULATED`` best-predicted are run on the
nominal model (``simulated_score``), and the rule returns the one of least ranked score among
those that hold and never score worse than the PI-only trial there and that hold, with their
cross-coupled splits, on the class's edges too (``Uncertainty.edges``: by default the nominal
model at gain x0.85 / x1 / x1.2 and poles x0.9 / x1 / x1.1 of both axes, 2 % coupling, no
noise; 8 plants), its choice then refined (``_PDRule.refine``: a compass search in the
tuners' search box of the worst PD scheme's ``simulated_score``, within the condition and
holding on the edges). Where none does, it simulates the best-predicted candidates of the low Q
cutoffs ``FALLBACK_Q_CUTOFFS_HZ`` (100-400 Hz) that it has not simulated, and where none does
then either, it returns the first that passes on the nominal model. Where none
of the candidates it simulated stays below the PI-only trial in every trial on the nominal
model (a path faster than learning within the condition follows, a trial of one period from
rest), it accepts a transient above that trial only from a candidate that holds, with its
splits, and ranks below the PI trial on the nominal model and on every edge; where none does,
the defaults learn nothing (``no_learning``; ``evaluate`` says so): that happens on 47 of the
285 swept tasks, none a path the PI loop follows; on the 42 of the rule before the refinement,
the least-bad candidate it would otherwise return ranked 0.67-4.1x the PI trial on the truth
plant, median 1.11x, above 1x on 30 of them (benchmarks/README.md). The edges are simulated
because the frequency-domain condition and
the nominal run do not see a transient that an edge plant shows: the error spirals toward
``e_inf`` (``T`` is complex), dips below it near iteration 30 and settles 1.1-1.7x above that
dip (class sweep, benchmarks/README.md). A task whose PI does not stabilise an axis at one of
the edges gets no defaults from either rule (``check_class_feedback``: one line naming the
edge). The norm-optimal rule (``design_weights``) simulates the nominal model only: its edge
runs would cost a third of a sweep task's time, and in the class sweep its weights miss only
where the truth plant's voltage limit saturates the learned input (2 of 285 tasks; both hold
without the limit).

The uncertainty class ``W(f)`` is the task's (``stage_env.uncertainty``: a task file's
``[uncertainty]`` table; without one, the class the named tasks were designed for [assumed]: a
relative plant error of 0.2 at every frequency, gain within -15 % ... +20 % and poles within
+-10 % per axis, coupling up to 2 %, plus the multiplicative error of one unmodelled
unit-DC-gain mode of damping 0.01 at or above 1.5 kHz). The default gains must hold on every
truth plant of that class; what ``W`` covers on the named tasks' stage, and where the edge runs
are the check instead, is in the README's assumptions.

Why the integral term
---------------------
With integral PI feedback P vanishes at DC with a phase of +90 degrees (``P ~ (1 - z^-1) /
(ki_fb Ts)``), so for every PD law ``|1 - L P| > 1`` at low frequencies: the monotone condition
cannot hold there, and the learning of a finite trial converges (rho < 1) only because the
low-frequency error travels, trial after trial, toward the trial's end and leaves it. That wave
is why learning "climbs back": on ``circle-200hz`` (noise-free, truth = nominal) the paper's PD
defaults reach 15 nm at iteration 20, 231 nm at 60 (the wave in the last period) and 16 nm at
150. The integral term gives ``L P -> ki / ki_fb`` at DC, inside the unit circle, and the rule's
gains satisfy the monotone condition at every frequency.

For the cross-coupled schemes the rule splits the designed L between the axes and the contour
error: ``L_e = L / (1 + CC_SHARE s)`` and ``L_eps = CC_SHARE L_pd / (1 + CC_SHARE s)``, with s
the largest contour level (1 for ``ilc+ccilc``, ``1 + alpha`` for ``ilc+nlccilc``), so that
across the path, where both act, the learning is the designed one, and along it a fraction.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import weakref
from dataclasses import dataclass

import numba
import numpy as np
from scipy import signal

from .feedback import closed_loop, loop_pole_radius
from .gains import GainSet, NormOptimalWeights
from .model import Model
from .params import ALPHA as ALPHA_COL
from .params import (
    COL,
    KD_EPS,
    KD_X,
    KI_X,
    KP_EPS,
    KP_X,
    Q_CUTOFF_HZ,
    array_to_gains,
    gain_row,
    params_to_search,
    search_to_params,
)
from .pattern import compass_search
from .plant import TruthPlant, discretise_truth
from .qfilter import Q_MAX_NYQUIST_FRACTION
from .registry import get_scheme, scheme_names
from .schemes import learning_response
from .score import HOLD_RATIO, ScoreSpec, judge, trial_score
from .simulate import LearningRun, Simulator, metrics_dict, noise_floor
from .tasks import Task
from .uncertainty import Uncertainty

#: the robust monotone condition's margin below 1
MARGIN = 0.02
#: the candidates: kp, kd as multiples of the feedback's kp; ki as a multiple of its ki; Q cutoff
#: and Q order (with ``qfilter.PERIODIC_END`` a fourth-order Q at 600-800 Hz holds the robust
#: condition on ``circle-200hz`` and leaves 5-10x less error than second order at 1200 Hz). kd
#: reaches 24 because the process sensitivity rolls off like a second-order plant above the
#: loop's crossover: a large derivative term keeps ``L P`` near 1 up to Q's cutoff, and the
#: fourth-order Q's steep edge keeps ``|Q| W |L P|`` small at the unmodelled mode. The grid's
#: choice has kd 12-16 on the named tasks (interior points: 24 passes the condition and loses),
#: which halves the ranked score on ``square`` against kd <= 5 (truth plant, seeds 101-103:
#: 9.2 -> 5.0 nm) and lowers it by a quarter on ``circle-200hz`` (3.6 -> 2.6 nm)
CANDIDATES = {
    "kp": (0.5, 1.0, 2.0, 4.0),
    "kd": (0.0, 2.0, 5.0, 8.0, 12.0, 16.0, 24.0),
    "ki": (0.05, 0.1, 1.0 / 6.0, 1.0 / 3.0),
    "q_cutoff_hz": (100.0, 150.0, 250.0, 400.0, 600.0, 800.0, 1200.0, 1800.0),
    "q_order": (2, 4),
}
#: how many of the best-predicted candidates the rule simulates on the nominal model (with the
#: task's gauge noise, ``score.horizon`` iterations) before it chooses: the frequency-domain
#: prediction does not see the start-of-trial transient that the integral term carries along the
#: trial, trial after trial (a wave that crosses the window some 20-60 iterations in and sets the
#: ranked score), nor a first learned trial worse than PI's (on ``circle-200hz`` 6 of the 8
#: best-predicted gain sets score up to 1.6x the PI trial in their first iterations; with 16
#: the rule finds one that does not, and of a better ranked score: 2.54 nm on the truth plant)
SIMULATED = 16
#: how many candidates of each pass, at most, the rule checks further, as their cross-coupled
#: splits and on the class's edges (the first ones that hold for plain ILC): the split's contour
#: learning speeds the first iterations, and on a one-period trial at the class's corner the
#: split's error dips at iteration 30 below where it settles (1.2x above it at 200), which
#: ``holds`` calls a climb
CHECKED_PER_PASS = 4
#: the class's edges (``Uncertainty.edges``: gain, pole scale of both axes, with
#: ``Uncertainty.coupling``) are where the rule's choice must hold too, simulated without gauge
#: noise: the nominal model alone passes gains whose error, on a truth plant at the class's
#: edge, dips at iteration 30 below where it settles (1.1-1.7x above it at 200; class sweep,
#: benchmarks/README.md), a transient that neither the frequency-domain condition nor the nominal
#: run shows. The corners and the middles of the edges: on a circle near the loop's crossover the
#: worst plant is not always a corner
#: the Q cutoffs [Hz] whose best-predicted candidates the rule simulates next where none of the
#: ``SIMULATED`` best of ``CANDIDATES`` both holds and stays below the PI trial on the nominal
#: model: a stage sampled at 5 kHz, or a trial of one period from rest, leaves one candidate of
#: 600-1800 Hz within the robust condition, whose error climbs after iteration 30; with a cutoff
#: of 400 Hz it does not (the class sweep, benchmarks/README.md). The main grid holds them too:
#: on a noise-free drawn stage (``drawn-eca505ccf299``) the best PD gains have a 100 Hz Q, 0.3x
#: the ranked score of the best at 600 Hz, which the prediction ranks below the higher cutoffs
FALLBACK_Q_CUTOFFS_HZ = (100.0, 150.0, 250.0, 400.0)
#: the refinement of the grid's choice (``_PDRule.refine``): a compass search in the tuners'
#: search box (``params.search_to_params``; per-axis kp and kd, ki, the Q cutoff), first step
#: ``REFINE_STEP`` (box units: about x1.5 on kp and kd, x1.3 on ki and the cutoff), halved to
#: ``REFINE_MIN_STEP`` (about x1.05), at most ``REFINE_ROUNDS`` rounds of ``2 d = 12`` gain sets
#: simulated side by side on the nominal model. The grid's factors of 1.3-2 leave the optimum
#: between its points: on the first 30 stages of the class sweep's draw the grid's choice ranked
#: a median 1.8x the best PD gains a 200-trial search found for the stage (docs/reachable), most
#: of it a Q cutoff between two of the grid's (800 against 990 Hz) and per-axis gains
REFINE_STEP = 0.1
REFINE_MIN_STEP = 0.012
REFINE_ROUNDS = 8
REFINE_TRIES = 3
#: the climb the refinement allows (a score at the horizon at most this multiple of the score
#: at the iteration): on the nominal model, and on each edge where the grid's choice climbs less
#: (else that choice's climb there): half the judge's ``score.HOLD_RATIO`` (1.1), since its moves
#: end where holding ends on the plants it simulates, and a truth plant between them climbs
#: further (``drawn-eca505ccf299``: 1.105 on the judge's seeds with 1.1 on the edges)
REFINE_HOLD_RATIO = 1.05
#: the significant digits of the refined gains (the box's float32 map gives 699.9999999999997
#: for 700; three digits are finer than the search's last step)
REFINE_DIGITS = 3
#: the factors a refinement step's learning gains are scaled by where the step breaks the
#: robust condition (``_PDRule.refine``), the largest that meets it taken
REFINE_SCALES = np.linspace(1.0, 0.5, 11)
#: the share of the designed PD learning given to the contour error (cross-coupled schemes)
CC_SHARE = 0.1
#: the nonlinear gain's height and threshold of the designed ``ilc+nlccilc`` gains
ALPHA = 0.5
DELTA_UM = 0.01
#: the norm-optimal rule's Q order
Q_ORDER = 2
@dataclass(frozen=True)
class Design:
    """The rule's choice: the gains and the numbers it was chosen by."""

    gains: GainSet
    robust_peak: float  # max_w |Q| (|1 - L P| + W |L P|)
    predicted_um: float  # the predicted error (see the module docstring)
    candidates: int  # how many candidates met the robust condition
    learns: bool = True  # False: the gains are ``no_learning``'s (no candidate paid on the class)


def contour_levels(scheme: str, alpha: float) -> tuple[float, ...]:
    """The levels s of the contour learning that a scheme's condition is checked at: 0 (along
    the path, ``L_e`` alone), and for the cross-coupled schemes 1 and ``1 + alpha`` (across it,
    ``L_e + s L_eps``, at both ends of the nonlinear gain)."""
    law = get_scheme(scheme)
    if not law.cross_coupled:
        return (0.0,)
    return (0.0, 1.0) if not law.nonlinear or alpha == 0.0 else (0.0, 1.0, 1.0 + alpha)


class RobustCondition:
    """The robust monotone condition of one nominal model, for many gain sets at once.

    ``peaks(rows, scheme, q_order)`` gives ``max_w |Q| (|1 - L P| + W |L P|)`` over the task's
    ``Uncertainty.grid`` (``W``: its ``Uncertainty.weight``), both axes and the scheme's
    ``contour_levels``, for gain rows ``(R, GAIN_ROW)`` (``params.gain_row``): the condition
    holds where it is at most ``1 - MARGIN``.
    ``|Q|`` is the zero-phase filter's ``|H|^2`` of the digital Butterworth low-pass,
    ``1 / (1 + (tan(w/2) / tan(pi f_c / f_s))^(2 n))`` (what ``scipy.signal.butter`` designs).

    Parameters
    ----------
    model : Model
        Its nominal axes, feedback, sample rate and the task's uncertainty class are read.
    step : int
        1 (default): the whole grid; more: the subset ``Uncertainty.condition_grid(fs, step)``,
        whose peak is at most the whole grid's (a quick first check, not the condition).
    """

    def __init__(self, model: Model, step: int = 1) -> None:
        self.fs_hz = float(model.fs_hz)
        unc = model.task.uncertainty
        self.grid = unc.grid(self.fs_hz) if step == 1 else unc.condition_grid(self.fs_hz, step)
        self.weight = unc.weight(self.grid * self.fs_hz / (2 * np.pi))
        self.tan_half = np.tan(self.grid / 2)
        z = np.exp(1j * self.grid)
        p = np.array(process_response(model, self.grid))  # (2, G)
        # L P = kp (z P) + kd ((z - 1) P) + ki (Ts z / (1 - z^-1) P), per axis: (2, 3, G)
        ts = 1.0 / self.fs_hz
        self.basis = np.stack([z * p, (z - 1) * p, ts * z / (1.0 - 1.0 / z) * p], axis=1)

    def peaks(self, rows: np.ndarray, scheme: str, q_order: int) -> np.ndarray:
        """The condition's peak of each gain row, shape ``(R,)``."""
        rows = np.atleast_2d(np.asarray(rows, dtype=float))
        tc = np.tan(np.pi * rows[:, COL["q_cutoff_hz"]] / self.fs_hz)
        q = 1.0 / (1.0 + (self.tan_half[None, :] / tc[:, None]) ** (2 * q_order))  # (R, G)
        law = get_scheme(scheme)
        if not law.cross_coupled:
            levels = np.zeros((len(rows), 1))
        elif not law.nonlinear:
            levels = np.tile([0.0, 1.0], (len(rows), 1))
        else:
            levels = np.stack([np.zeros(len(rows)), np.ones(len(rows)), 1.0 + rows[:, COL["alpha"]]], axis=1)
        peak = np.zeros(len(rows))
        for ax in range(2):
            kp = rows[:, COL["kp_x"] + ax, None] + levels * rows[:, COL["kp_eps"], None]  # (R, L)
            kd = rows[:, COL["kd_x"] + ax, None] + levels * rows[:, COL["kd_eps"], None]
            ki = np.broadcast_to(rows[:, COL["ki_x"] + ax, None], kp.shape)
            b = self.basis[ax]
            lp = (kp[..., None] * b[0] + kd[..., None] * b[1] + ki[..., None] * b[2])  # (R, L, G)
            c = q[:, None, :] * (np.abs(1.0 - lp) + self.weight * np.abs(lp))
            peak = np.maximum(peak, c.max(axis=(1, 2)))
        return peak

    def peaks_until(self, rows: np.ndarray, scheme: str, q_order: int, limit: float
                    ) -> np.ndarray:
        """``peaks`` compiled, each row's scan stopped at the first frequency where the peak
        passes ``limit``: the peak where it is at most ``limit``, else a value above ``limit``
        (enough to decide the condition; the RL tuner's map checks many rows a step). Equal to
        ``peaks`` to rounding where the row meets ``limit`` (a test holds it there)."""
        rows = np.ascontiguousarray(np.atleast_2d(np.asarray(rows, dtype=float)))
        code = get_scheme(scheme).code
        out = np.empty(len(rows))
        _peaks_until(rows, self.basis, self.weight, self.tan_half, self.fs_hz, int(q_order), code,
                     float(limit), out)
        return out


@numba.njit(cache=True, nogil=True)
def _peaks_until(rows, basis, weight, tan_half, fs_hz, q_order, code, limit, out):
    """``RobustCondition.peaks_until``'s loop: per row, Q's ``|H|^2`` and ``|Q| (|1 - L P| + W
    |L P|)`` at each frequency, both axes and the scheme's contour levels (``code``: 0 ``ilc``,
    1 ``ilc+ccilc``, 2 ``ilc+nlccilc``), stopped once above ``limit``."""
    n_grid = tan_half.shape[0]
    th = np.empty(n_grid)  # tan(w/2)^(2 n): Q's |H|^2 is 1 / (1 + th / tan(pi f_c / f_s)^(2 n))
    for g in range(n_grid):
        th[g] = tan_half[g] ** (2 * q_order)
    levels = np.empty(3)
    n_levels = 1 if code == 0 else (2 if code == 1 else 3)
    for r in range(rows.shape[0]):
        row = rows[r]
        tcp = np.tan(np.pi * row[Q_CUTOFF_HZ] / fs_hz) ** (2 * q_order)
        levels[0] = 0.0
        levels[1] = 1.0
        levels[2] = 1.0 + row[ALPHA_COL]
        peak = 0.0
        for g in range(n_grid):
            q = 1.0 / (1.0 + th[g] / tcp)
            w = weight[g]
            for ax in range(2):
                b0, b1, b2 = basis[ax, 0, g], basis[ax, 1, g], basis[ax, 2, g]
                ki = row[KI_X + ax]
                for lv in range(n_levels):
                    kp = row[KP_X + ax] + levels[lv] * row[KP_EPS]
                    kd = row[KD_X + ax] + levels[lv] * row[KD_EPS]
                    re = kp * b0.real + kd * b1.real + ki * b2.real
                    im = kp * b0.imag + kd * b1.imag + ki * b2.imag
                    c = q * (np.sqrt((1.0 - re) ** 2 + im * im) + w * np.sqrt(re * re + im * im))
                    if c > peak:
                        peak = c
            if peak > limit:
                break
        out[r] = peak


def robust_peak(model: Model, scheme: str, gains: GainSet) -> float:
    """``max_w |Q| (|1 - L P| + W |L P|)`` of ``gains`` on ``model``'s nominal axes, over both
    axes and the scheme's ``contour_levels`` (``RobustCondition``):
    the rule's robust monotone condition (see the module docstring) holds when this is at most
    ``1 - MARGIN``. The tuners keep to the same condition, so that what they return holds on
    the same class of truth plants as the defaults."""
    return float(RobustCondition(model).peaks(gain_row(gains), scheme, gains.q_order)[0])


def process_response(model: Model, w_rad: np.ndarray) -> list[np.ndarray]:
    """The nominal process sensitivity P of each axis at ``w_rad`` [rad/sample]."""
    out = []
    for axis in model.nominal_axes:
        pb, pa = closed_loop(axis, model.feedback)["process"]
        out.append(signal.freqz(pb, pa, worN=w_rad)[1])
    return out


def pi_harmonics(model: Model, nominal: Simulator) -> tuple[np.ndarray, np.ndarray]:
    """The harmonics ``w_h`` [rad/sample] (0 < w < pi) of the PI-only trial's error over
    ``model``'s window, simulated on ``nominal`` (its nominal model), and their amplitudes
    ``e0 (2, H)``."""
    rec = nominal.trial(np.zeros((1, 2, model.n)))
    m = model.measure
    e = model.reference[:, m] - rec.position[0][:, m]
    spec = np.fft.rfft(e, axis=-1) / e.shape[-1]
    w_h = 2 * np.pi * np.arange(spec.shape[-1]) / e.shape[-1]
    keep = (w_h > 0) & (w_h < np.pi)
    return w_h[keep], spec[:, keep]


def _q_response(cutoff_hz: float, fs_hz: float, w_rad: np.ndarray, order: int = Q_ORDER
                ) -> np.ndarray:
    """``|H|^2`` of the zero-phase Butterworth Q of ``order`` at ``w_rad``."""
    b, a = signal.butter(order, cutoff_hz, fs=fs_hz)
    return np.abs(signal.freqz(b, a, worN=w_rad)[1]) ** 2


def predicted_error(e0: np.ndarray, q: tuple, lp: list, sigma: float, iteration: int) -> float:
    """The rule's predicted error (module docstring) after ``iteration`` trials: the PI-only
    harmonics ``e0 (2, H)`` through ``T = Q (1 - L P)``, and the gauge noise ``sigma`` the
    learning feeds back; ``q = (Q at the harmonics, Q on the condition's grid)``, ``lp``: per
    axis ``(L P at the harmonics, L P on that grid)``."""
    q_h, q_grid = q
    err2 = 0.0
    for ax, (lp_h, lp_grid) in enumerate(lp):
        t_grid = q_grid * (1 - lp_grid)
        err2 += sigma**2 * float(np.mean(np.abs(q_grid * lp_grid / (1 - t_grid)) ** 2))
        t_h = q_h * (1 - lp_h)
        e_inf = e0[ax] * (1 - q_h) / (1 - t_h)
        e_i = e_inf + t_h**iteration * (e0[ax] - e_inf)
        err2 += 2.0 * float(np.sum(np.abs(e_i) ** 2))  # one-sided spectrum
    return float(np.sqrt(err2))


def simulated_score(nominal, scheme: str, params) -> tuple[bool, bool, float]:
    """Whether ``params`` fail to hold, whether a trial after the first scores worse than the
    PI-only first trial (``score.judge``'s history: learning that leaves the stage worse than no
    learning, for a while), and their ranked score (the worst trial from ``score.iteration`` to
    ``score.horizon``) on ``nominal``, a ``Simulator`` whose truth plant is the task's nominal
    model, with the task's gauge noise (seed 0): what the rule can know of the transient before
    it chooses. Sorting by it puts the candidates that hold first, and of those the ones that
    never do worse than PI (a diverged run: ``(True, True, inf)``)."""
    return _run_scores(nominal, scheme, params)[:3]


def _run_scores(sim: Simulator, scheme: str, params) -> tuple[bool, bool, float, float, float]:
    """``simulated_score`` of ``params`` on ``sim``, and the score of the run's PI-only first
    trial (``pi_trial_score``'s, bit for bit: the same seed's first trial; inf where the run
    diverged)."""
    return _run_scores_many(sim, scheme, [params])[0]


#: what ``_run_scores_many`` reports for a run it stopped (``stop_above``): a key no candidate
#: below the bound has
STOPPED = (False, False, float("inf"), float("inf"), float("inf"))


def _run_scores_many(sim: Simulator, scheme: str, params: list, hold_ratio: float = HOLD_RATIO,
                     stop_above: float | None = None) -> list[tuple[bool, bool, float, float, float]]:
    """``_run_scores`` of every entry of ``params``, simulated side by side as the runs of one
    learning run (all of seed 0, each with its own gains: the same numbers as one at a time,
    since each run's arithmetic is its own), one batch per Q order, ``holds`` judged with
    ``hold_ratio`` (``score.judge``'s; the judge's own ``score.HOLD_RATIO`` by default). Each
    entry ends with the score at the horizon over the score at the iteration (the climb; inf
    where the run diverged).

    ``stop_above`` (PD gain sets only): a run whose ranked score cannot be below it (a trial from
    ``score.iteration`` on scores at least that: the ranked score is the worst of them) stops
    there and is reported as ``STOPPED``; a search that only asks which runs beat a score
    skips the rest of their simulation. The runs that finish have the same numbers."""
    out: list = [None] * len(params)
    groups: dict = {}
    for i, p in enumerate(params):
        groups.setdefault(0 if get_scheme(scheme).norm_optimal else p.q_order, []).append(i)
    spec = sim.model.task.score
    floor = noise_floor(sim)
    for idx in groups.values():
        sets = [params[i] for i in idx]
        if stop_above is None:
            metrics = LearningRun(sim, scheme, [0] * len(idx)).iterate(lambda _, sets=sets: sets,
                                                                     spec.horizon)
            runs = [{k: v[:, r:r + 1] for k, v in metrics.items()} for r in range(len(idx))]
        else:
            runs = _stopping_runs(sim, scheme, sets, stop_above)
        for m, i in zip(runs, idx, strict=True):
            if m is None:
                out[i] = STOPPED
                continue
            if bool(m["diverged"][-1].any()):
                out[i] = (True, True, float("inf"), float("inf"), float("inf"))
                continue
            j = judge(m, spec, floor, hold_ratio)
            history = np.asarray(j["score_history_um"])
            out[i] = (not j["holds"], bool(history[1:].max() > history[0]), float(j["score_um"]),
                      float(history[0]), j["score_at_horizon_um"] / j["score_at_iteration_um"])
    return out


def _stopping_runs(sim: Simulator, scheme: str, sets: list[GainSet], stop_above: float
                   ) -> list[dict | None]:
    """The metrics (``RunHistory.metrics``, one run each, to ``score.horizon``) of PD gain sets
    ``sets`` of one Q order run side by side from seed 0, as ``LearningRun.iterate`` gives them;
    None for a run stopped once a trial from ``score.iteration`` on scores ``stop_above`` or more
    (``score.trial_score``; a diverged run's capped metrics among them). The runs left step on
    alone (``LearningEngine.step`` of their indices): the same numbers."""
    spec = sim.model.task.score
    run = LearningRun(sim, scheme, [0] * len(sets))
    eng = run.engine
    rows = np.stack([gain_row(g) for g in sets])
    active = np.arange(len(sets), dtype=np.int64)
    hist: list[dict[str, list]] = [{} for _ in sets]
    stopped = np.zeros(len(sets), dtype=bool)
    for it in range(spec.horizon + 1):
        out = (eng.start(active, [0] * len(active)) if it == 0
               else eng.step(active, rows[active], sets[0].q_order))
        met = metrics_dict(out, len(active), eng.flags[0, active].copy())
        for r, i in enumerate(active.tolist()):
            for k, v in met.items():
                hist[i].setdefault(k, []).append(v[r])
        if it < spec.iteration:
            continue
        stop = trial_score(met["contour_rms_um"], met["tracking_rms_um"], spec.tracking_weight) >= stop_above
        if stop.any():
            stopped[active[stop]] = True
            active = active[~stop]
            if len(active) == 0:
                break
    return [None if stopped[i] else {k: np.array(v)[:, None] for k, v in hist[i].items()}
            for i in range(len(sets))]


def _choose(nominal: Simulator, scheme: str, ranked: list) -> int:
    """The index of the rule's choice in ``ranked`` (candidates sorted by predicted error, their
    parameters last in each entry): the first without ``SIMULATED``, else the one of least
    ``simulated_score`` among the ``SIMULATED`` first (those that hold and never score worse
    than the PI trial first; the earlier of equals), simulated on ``nominal`` (a simulator of
    the nominal model)."""
    if not SIMULATED:
        return 0
    scores = [r[:3] for r in _run_scores_many(nominal, scheme, [e[-1] for e in ranked[:SIMULATED]])]
    return min(range(len(scores)), key=lambda i: (scores[i], i))


def design_ilc(model: Model, iteration: int = 30) -> Design:
    """The rule for plain ILC on ``model``'s nominal axes: the candidates that meet the robust
    condition, ranked by the predicted error after ``iteration`` trials; of the ``SIMULATED``
    best, the one of least ``simulated_score`` on the nominal model (those that hold and never
    score worse than the PI trial first), whose cross-coupled splits (``split_gains``) do the
    same (``_splits_pass``) and which holds, with its splits, on ``edge_simulators`` (at most
    ``CHECKED_PER_PASS`` candidates checked a pass), refined by ``_PDRule.refine``. Where none
    of them passes, the rule simulates the ``SIMULATED`` best-predicted candidates of the
    cutoffs ``FALLBACK_Q_CUTOFFS_HZ`` it has not simulated yet, and chooses among all it
    simulated by the same order; where none passes then either, the first
    whose splits pass on the nominal model, else the first by ``simulated_score``. Where none it
    simulated stays below the PI trial in every trial on the nominal model, the first (of at most
    ``CHECKED_PER_PASS``) that holds and ranks below the PI trial (``pi_trial_score``) there and,
    with its splits, on every edge (``_pays_on``); where none does, ``no_learning``'s gains
    (``Design.learns`` False).

    Raises
    ------
    ValueError
        No candidate meets the robust condition, or the task's PI does not stabilise an axis at
        one of its class's edges (``check_class_feedback``).
    """
    rule = _PDRule.of(model, iteration)
    edges = edge_simulators(model.task)
    simulated: list = []  # (simulated_score, index, entry), in the order the rule prefers
    checked: dict[int, tuple[bool, bool]] = {}  # index -> (its splits pass, it holds on the edges)
    met: set = set()  # the candidates that met the condition, by gain row and order
    done: set = set()  # those simulated
    choice = None
    for cutoffs in (CANDIDATES["q_cutoff_hz"], FALLBACK_Q_CUTOFFS_HZ):
        ranked, _ = rule.ranked(cutoffs)
        met |= {_candidate_key(e[-1]) for e in ranked}
        batch = [e for e in ranked if _candidate_key(e[-1]) not in done][:SIMULATED]
        done |= {_candidate_key(e[-1]) for e in batch}
        scores = _run_scores_many(rule.nominal, "ilc", [entry[-1] for entry in batch])
        simulated += [(score[:3], len(simulated) + i, entry)
                      for i, (score, entry) in enumerate(zip(scores, batch, strict=True))]
        simulated.sort(key=lambda s: (s[0], s[1]))
        choice = _first_that_holds(rule.nominal, edges, simulated, checked)
        if choice is not None:
            choice = rule.refine(choice, edges)
            break
    if not simulated:
        raise ValueError(f"task {model.task.name!r}: no default-gain candidate meets the robust "
                         "convergence condition; give [gains] in the task file")
    if choice is None and simulated[0][0][:2] == (False, False):
        # some pass on the nominal model, none holds on the class's edges: the first whose
        # splits pass, else the first by simulated_score
        passing = [entry for _, i, entry in simulated if checked.get(i, (False,))[0]]
        choice = passing[0] if passing else simulated[0][2]
    if choice is None:  # none stays below the PI trial in every trial on the nominal model: a
        # transient above it is accepted where the ranked score pays on the whole class
        pi_score = pi_trial_score(rule.nominal)
        pays = [entry for (fails, _, score), _, entry in simulated if not fails and score < pi_score]
        for entry in pays[:CHECKED_PER_PASS]:
            if all(_pays_on(edges, sch, split_gains(entry[-1], sch)) for sch in scheme_names("pd")):
                choice = entry
                break
    if choice is None:  # learning would leave the stage worse than no learning somewhere in
        # the class, or not hold: the PI trial's error stays (``predicted_error`` with L = 0)
        idle = no_learning(model.fs_hz)
        peak = float(rule.condition.peaks(gain_row(idle)[None], "ilc", idle.q_order)[0])
        return Design(idle, peak, float(np.sqrt(2.0 * np.sum(np.abs(rule.e0) ** 2))), len(met),
                      learns=False)
    pred, peak, g = choice
    return Design(g, peak, pred, len(met))


def _candidate_key(g: GainSet) -> tuple:
    """A grid candidate's identity: its gain row and Q order."""
    return (gain_row(g).tobytes(), g.q_order)


@dataclass(frozen=True)
class _PDRule:
    """What ``design_ilc`` ranks its candidates by, computed once per model: the nominal
    simulator, the PI trial's harmonics ``w_h`` and error ``e0`` (``pi_harmonics``), the
    process sensitivity on the condition's grid and at the harmonics, the gauge noise, the robust
    condition, and the iteration the prediction is made for."""

    model: Model
    nominal: Simulator
    w_h: np.ndarray
    e0: np.ndarray
    grid: np.ndarray
    p_grid: list
    p_h: list
    sigma: float
    condition: RobustCondition
    iteration: int

    @classmethod
    def of(cls, model: Model, iteration: int) -> _PDRule:
        nominal = Simulator(model.task.with_nominal_truth())
        w_h, e0 = pi_harmonics(model, nominal)
        grid = model.task.uncertainty.grid(model.fs_hz)
        return cls(model, nominal, w_h, e0, grid, process_response(model, grid),
                   process_response(model, w_h), model.task.noise.measurement_std_um,
                   RobustCondition(model),  # the condition the tuners keep to too
                   iteration)

    def ranked(self, cutoffs: tuple[float, ...]) -> tuple[list, int]:
        """The candidates of ``CANDIDATES`` with the Q cutoffs ``cutoffs`` that meet the robust
        condition, as ``(predicted error, peak, gains)`` by predicted error (stable), and how
        many met it."""
        fs, fb = self.model.fs_hz, self.model.feedback
        grid, w_h = self.grid, self.w_h
        ranked, n_ok = [], 0
        for order in CANDIDATES["q_order"]:
            cands = [GainSet(kp=(kp_r * fb.kp,) * 2, kd=(kd_r * fb.kp,) * 2, ki=(ki_r * fb.ki,) * 2,
                             kp_eps=0.0, kd_eps=0.0, alpha=0.0, delta_um=DELTA_UM, q_cutoff_hz=fq,
                             q_order=order)
                     for fq in cutoffs if fq < Q_MAX_NYQUIST_FRACTION * fs
                     for kp_r, kd_r, ki_r in itertools.product(CANDIDATES["kp"], CANDIDATES["kd"],
                                                               CANDIDATES["ki"])]
            if not cands:
                continue
            peaks = self.condition.peaks(np.array([gain_row(g) for g in cands]), "ilc", order)
            # Q's response per cutoff, once (the candidates of a cutoff share it)
            q_of = {fq: (_q_response(fq, fs, grid, order), _q_response(fq, fs, w_h, order))
                    for fq in {g.q_cutoff_hz for g in cands}}
            for g, peak in zip(cands, peaks, strict=True):
                if peak > 1.0 - MARGIN:
                    continue
                n_ok += 1
                q_grid, q_h = q_of[g.q_cutoff_hz]
                ranked.append((self.predict(g, (q_h, q_grid)), float(peak), g))
        ranked.sort(key=lambda r: r[0])  # stable: the first of equal predictions
        return ranked, n_ok

    def predict(self, g: GainSet, q: tuple | None = None) -> float:
        """``predicted_error`` of ``g`` (per-axis kp and kd, ``g.ki``, its Q); ``q``: its Q at
        the harmonics and on the condition's grid, where already computed."""
        fs, ts = self.model.fs_hz, self.model.ts_s
        if q is None:
            q = (_q_response(g.q_cutoff_hz, fs, self.w_h, g.q_order),
                 _q_response(g.q_cutoff_hz, fs, self.grid, g.q_order))
        lp = [(learning_response(self.w_h, g.kp[ax], g.kd[ax], g.ki[ax], ts) * self.p_h[ax],
               learning_response(self.grid, g.kp[ax], g.kd[ax], g.ki[ax], ts) * self.p_grid[ax])
              for ax in range(2)]
        return predicted_error(self.e0, q, lp, self.sigma, self.iteration)

    def refine(self, entry: tuple, edges: list[Simulator]) -> tuple:
        """The grid's choice ``entry`` (``(predicted error, peak, gains)``, which passes every
        check of ``_first_that_holds``) refined by a compass search (``pattern.compass_search``,
        ``REFINE_STEP`` ... ``REFINE_MIN_STEP``, ``REFINE_ROUNDS``) of ``simulated_score`` on the
        nominal model in the tuners' search box, its Q order kept, every point within the robust
        condition; of the points it moved to, the last (best) one whose splits pass and that
        holds, with them, on ``edges`` (at most ``CHECKED_PER_PASS`` checked, the best first), as
        an entry; ``entry`` where none passes or none improves on it."""
        g0 = entry[-1]
        fb, fs, order = self.model.feedback, self.model.fs_hz, g0.q_order
        limit = 1.0 - MARGIN

        def gains(z: np.ndarray) -> GainSet:
            return rounded_in_box(search_to_params(z, "ilc", fb.ki, fs, order, fb.kp), fb, fs)

        active: list[Simulator] = []  # the edges on which a point of this search failed
        current: list = []  # the key of the point the search is at

        def meets(sets: list[GainSet]) -> np.ndarray:
            # the condition for every PD scheme: with per-axis gains the splits' contour levels
            # do not give back plain ILC's L on both axes
            ok = np.ones(len(sets), dtype=bool)
            for sch in scheme_names("pd"):
                rows = np.array([gain_row(split_gains(g, sch)) for g in sets])
                ok &= self.condition.peaks(rows, sch, order) <= limit
            return ok

        def score(zs: np.ndarray) -> list:
            # the worst simulated_score of the PD schemes (their splits), a tuple's max; the
            # splits are simulated only for points whose ilc score beats the current point's,
            # and every run stops once it cannot (the search asks only which points beat it)
            sets = [gains(z) for z in zs]
            ok = [int(i) for i in np.flatnonzero(meets(sets))]
            out: list = [(True, True, float("inf"))] * len(sets)
            bound = current[-1][2] if current and not any(current[-1][:2]) else None
            for sch in scheme_names("pd"):
                ok = [i for i in ok if not current or out[i] < current[-1]] if sch != "ilc" else ok
                if not ok:
                    break
                runs = _run_scores_many(self.nominal, sch, [split_gains(sets[i], sch) for i in ok],
                                        REFINE_HOLD_RATIO, bound)
                for i, s in zip(ok, runs, strict=True):
                    out[i] = s[:3] if sch == "ilc" else max(out[i], s[:3])
            if not current:  # compass_search's first call: the start alone
                current.append(out[0])
            return out

        start: dict[int, float] = {}  # the start's climb on each edge

        def accept(z: np.ndarray, key) -> bool:  # holds on every edge, those failed before first
            g = gains(z)
            for sim in active + [e for e in edges if e not in active]:
                if id(sim) not in start:
                    start[id(sim)] = _run_scores(sim, "ilc", g0)[4]
                limit = max(REFINE_HOLD_RATIO, min(start[id(sim)], HOLD_RATIO))
                if _run_scores_many(sim, "ilc", [g], limit)[0][0]:
                    if sim not in active:
                        active.append(sim)
                    return False
            current.append(key)
            return True

        def project(zs: np.ndarray) -> np.ndarray:
            # a point beyond the condition: its learning gains (kp, kd, ki) scaled by the largest
            # of ``REFINE_SCALES`` that meets it (a cutoff raised with the gains lowered)
            sets = [gains(z) for z in zs]
            rows = np.array([gain_row(g) for g in sets])
            out = zs.copy()
            bad = np.flatnonzero(~meets(sets))
            if len(bad) == 0:
                return out
            cols = [COL[c] for c in ("kp_x", "kp_y", "kd_x", "kd_y", "ki_x", "ki_y")]
            scaled = np.repeat(rows[bad], len(REFINE_SCALES), axis=0)
            scaled[:, cols] *= np.tile(REFINE_SCALES, len(bad))[:, None]
            ok = (self.condition.peaks(scaled, "ilc", order) <= limit).reshape(len(bad), -1)
            for k, i in enumerate(bad):
                for j in np.flatnonzero(ok[k]):  # the largest scale that meets it for every scheme
                    g = array_to_gains(scaled[k * len(REFINE_SCALES) + int(j)], "ilc", order)
                    if meets([g])[0]:
                        out[i] = params_to_search(g, "ilc", fb.ki, fb.kp)
                        break
            return out

        try:
            z0 = params_to_search(g0, "ilc", fb.ki, fb.kp)
        except ValueError:  # outside the search box: the grid's choice stays
            return entry
        path = compass_search(score, z0, REFINE_STEP, REFINE_MIN_STEP, REFINE_ROUNDS,
                              project=project, accept=accept, tries=REFINE_TRIES)

        def passes(k: int) -> bool:
            g = gains(path[k][0])
            return (not any(path[k][1][:2]) and _splits_pass(self.nominal, g)
                    and all(_holds_on(edges, sch, split_gains(g, sch)) for sch in scheme_names("pd")))

        # the furthest point of the path that passes, by bisection (the start passes: the
        # points nearer the condition's boundary are the ones that fail on an edge)
        lo, hi, checks = 0, len(path), 0
        while hi - lo > 1 and checks < CHECKED_PER_PASS:
            mid = (lo + hi) // 2 if checks else hi - 1  # the best point first
            checks += 1
            if passes(mid):
                lo = mid
            else:
                hi = mid
        if lo == 0:
            return entry
        g = gains(path[lo][0])
        peak = float(self.condition.peaks(gain_row(g)[None], "ilc", order)[0])
        return (self.predict(g), peak, g)


def rounded_in_box(g: GainSet, fb, fs_hz: float, digits: int = REFINE_DIGITS) -> GainSet:
    """``g`` (a point of the tuners' search box, ``params.search_to_params``) with its gains and
    Q cutoff to ``digits`` significant digits, the cutoff within ``fs_hz``'s cap, still in the
    box: a value that rounding takes past the box's top edge is rounded down instead (a
    default outside the box is no action of the environment). ``fb``: the task's feedback."""
    v = (*g.kp, *g.kd, *g.ki, g.q_cutoff_hz)
    r = [float(f"{x:.{digits}g}") for x in v]

    def rounded(r: list) -> GainSet:
        return g.replace(kp=(r[0], r[1]), kd=(r[2], r[3]), ki=(r[4], r[5]),
                         q_cutoff_hz=min(r[6], Q_MAX_NYQUIST_FRACTION * fs_hz))

    try:
        params_to_search(rounded(r), "ilc", fb.ki, fb.kp)
    except ValueError:
        r = [_round_down(x, digits) if y > x else y for x, y in zip(v, r, strict=True)]
    return rounded(r)


def _round_down(x: float, digits: int) -> float:
    """``x >= 0`` to ``digits`` significant digits, rounded toward zero (not past ``x``)."""
    if x <= 0.0:
        return x
    e = math.floor(math.log10(x)) - digits + 1
    r = float(f"{math.floor(x / 10.0**e) * 10.0**e:.{digits}g}")
    return r if r <= x else float(f"{(math.floor(x / 10.0**e) - 1) * 10.0**e:.{digits}g}")


def _first_that_holds(nominal: Simulator, edges: list[Simulator], simulated: list,
                      checked: dict[int, tuple[bool, bool]]):
    """Of ``simulated`` (in the rule's order), the first entry that holds and never scores worse
    than the PI trial on the nominal model, whose splits do the same (``_splits_pass``) and
    which holds, with its splits, on ``edges``; at most ``CHECKED_PER_PASS`` entries not in
    ``checked`` are checked (and added to it). None where none passes."""
    new_checks = 0
    for (fails, worse, _), i, entry in simulated:
        if fails or worse:
            return None  # the rest fail too (the order puts those that pass first)
        if i not in checked:
            if new_checks >= CHECKED_PER_PASS:
                return None
            new_checks += 1
            splits = _splits_pass(nominal, entry[-1])
            checked[i] = (splits, splits and all(
                _holds_on(edges, sch, split_gains(entry[-1], sch)) for sch in scheme_names("pd")))
        if checked[i][1]:
            return entry
    return None


def pi_trial_score(sim: Simulator) -> float:
    """The score of the PI-only first trial on ``sim`` (seed 0; with ``simulated_score``'s
    common random numbers, its runs' first trial): what no learning gives."""
    h = LearningRun(sim, "pi", [0]).history(None, 0)
    return float(h.judge(ScoreSpec(1, 1))["score_history_um"][0])


def no_learning(fs_hz: float) -> GainSet:
    """A gain set that learns nothing (every learning gain 0; its Q cutoff, which no learned
    input reaches, within ``fs_hz``'s cap): the rule's answer where no candidate it simulates
    beats the PI trial on the nominal model and the class's edges (``learns``)."""
    return PI_UNUSED.replace(q_cutoff_hz=min(PI_UNUSED.q_cutoff_hz, 0.4 * fs_hz))


def learns(g: GainSet) -> bool:
    """Whether ``g`` has a learning gain that is not 0 (``no_learning``'s sets have none)."""
    return any(v != 0.0 for v in (*g.kp, *g.kd, *g.ki, g.kp_eps, g.kd_eps))


def check_class_feedback(task: Task) -> None:
    """Raise ``ValueError`` (one line, naming the edge) where ``task``'s PI does not stabilise an
    axis at one of its class's edges (``Uncertainty.edges``): no learning holds on a class whose
    feedback loop diverges in it, so neither rule designs for it."""
    fb = task.feedback
    for gain, pole in task.uncertainty.edges:
        axes = discretise_truth(TruthPlant(gain_scale_x=gain, gain_scale_y=gain, pole_scale_x=pole,
                                           pole_scale_y=pole), task.nominal, fb.fs_hz)
        for a, axis in zip("xy", axes, strict=True):
            radius = loop_pole_radius(axis, fb)
            if radius >= 1.0:
                raise ValueError(
                    f"task {task.name!r}: the PI (kp {fb.kp:g}, ki {fb.ki:g}) does not stabilise the "
                    f"{a} axis at the class's edge (gain x{gain:g}, poles x{pole:g}: a closed-loop pole "
                    f"at |z| = {radius:.4f}), so no default gains hold on the class; lower "
                    "feedback.kp or feedback.ki, or give [gains] in the task file")


def edge_simulators(task: Task) -> list[Simulator]:
    """Simulators of ``task``'s nominal model perturbed to each of its class's edges
    (``Uncertainty.edges``, both axes, with ``Uncertainty.coupling``), without gauge noise or
    disturbance (``check_class_feedback`` first)."""
    check_class_feedback(task)
    nominal = task.with_nominal_truth()
    quiet = {"measurement_std_um": 0.0, "disturbance_std_v": 0.0}
    return [Simulator(nominal.with_overrides(
        truth={"preset": "nominal", "gain_scale_x": gain, "gain_scale_y": gain, "pole_scale_x": pole,
               "pole_scale_y": pole, "coupling": task.uncertainty.coupling}, noise=quiet))
            for gain, pole in task.uncertainty.edges]


def _pays_on(sims: list[Simulator], scheme: str, params) -> bool:
    """Whether ``scheme`` with ``params`` holds on every simulator of ``sims`` and its ranked
    score there is below that simulator's PI trial (``_run_scores``)."""
    for sim in sims:
        fails, _, score, pi_score = _run_scores(sim, scheme, params)[:4]
        if fails or score >= pi_score:
            return False
    return True


def _holds_on(sims: list[Simulator], scheme: str, params) -> bool:
    """Whether ``scheme`` with ``params`` holds on every simulator of ``sims``
    (``simulated_score``)."""
    return all(not simulated_score(sim, scheme, params)[0] for sim in sims)


def _splits_pass(nominal: Simulator, g: GainSet) -> bool:
    """Whether the cross-coupled splits of ``g`` (``split_gains``) hold and never score worse
    than the PI trial on ``nominal`` (``simulated_score``), as ``g`` does for plain ILC."""
    for scheme in scheme_names("pd"):
        if not get_scheme(scheme).cross_coupled:
            continue
        fails, worse, _ = simulated_score(nominal, scheme, split_gains(g, scheme))
        if fails or worse:
            return False
    return True


def design_gains(model: Model, scheme: str, iteration: int = 30) -> GainSet:
    """The designed default gains of ``scheme`` (``ilc``, ``ilc+ccilc``, ``ilc+nlccilc``)."""
    return split_gains(design_ilc(model, iteration).gains, scheme)


def split_gains(g: GainSet, scheme: str) -> GainSet:
    """The designed ``ilc`` gains ``g`` as the gains of ``scheme``: for the cross-coupled schemes
    ``CC_SHARE`` of the PD learning goes to the contour error (see the module's docstring)."""
    law = get_scheme(scheme)
    if not law.cross_coupled:
        return g
    alpha = ALPHA if law.nonlinear else 0.0
    s = 1.0 + alpha
    f = 1.0 / (1.0 + CC_SHARE * s)
    return g.replace(kp=tuple(f * v for v in g.kp), kd=tuple(f * v for v in g.kd),
                     ki=tuple(f * v for v in g.ki), kp_eps=CC_SHARE * f * g.kp[0],
                     kd_eps=CC_SHARE * f * g.kd[0], alpha=alpha)


#: the designs of ``designed_defaults`` in this process, by (nominal task, rule, ranking iteration)
DESIGNED: dict[tuple[str, str, int], GainSet | NormOptimalWeights] = {}


def default_params(task: Task, scheme: str) -> GainSet | NormOptimalWeights:
    """The default parameters of ``scheme`` on ``task``: the task's ``[gains.<scheme>]`` table
    (``Task.default_gains``), else what ``designed_defaults`` designs from its nominal model
    (``pi`` has no learning gains: it gets the task's ``ilc`` table, else ``PI_UNUSED``, so that a
    PI run designs nothing and runs where the rule refuses)."""
    if scheme in task.default_gains:
        return task.default_gains[scheme]
    if not get_scheme(scheme).learns:
        return task.default_gains.get("ilc", no_learning(task.fs_hz))
    return designed_defaults(task, scheme)


#: the gain set a PI run carries (the law never reads it; a learning gain of zero)
PI_UNUSED = GainSet(kp=(0.0, 0.0), kd=(0.0, 0.0), ki=(0.0, 0.0), kp_eps=0.0, kd_eps=0.0, alpha=0.0)


def designed_defaults(task: Task, scheme: str) -> GainSet | NormOptimalWeights:
    """The design rule's default parameters of ``scheme`` for ``task`` (a ``Task``): the gains of
    ``design_ilc`` (split by ``split_gains``), or the weights of ``design_weights`` for the
    norm-optimal schemes, designed on the task's nominal model (``Task.with_nominal_truth``) and
    ranked at ``task.score.iteration``.

    A design simulates its best candidates, seconds of work, so each is kept in ``DESIGNED``,
    keyed on the nominal task's spec (its ``[gains]`` tables and description aside): every copy
    of a task that differs only in its truth plant or in its tables shares one design.
    """
    nominal = task.with_nominal_truth()
    spec = {k: v for k, v in nominal.spec.items() if k not in ("gains", "description")}
    weights = get_scheme(scheme).norm_optimal
    rule = scheme if weights else "ilc"  # the PD schemes: one design of ilc, split per scheme
    key = (json.dumps(spec, sort_keys=True, default=repr), rule, task.score.iteration)
    if key not in DESIGNED:
        model = Model.of(nominal)
        DESIGNED[key] = (design_weights(model, rule, key[2]) if weights
                         else design_ilc(model, key[2]).gains)
    return DESIGNED[key] if weights else split_gains(DESIGNED[key], scheme)


#: the norm-optimal rule's candidates: the input-change weight (error weight 1) and Q cutoffs;
#: the cutoffs reach down to 150 Hz because a slow path's error lies in its low harmonics, where
#: a low cutoff keeps the gauge noise out of the learned input (``circle-5hz``'s tuners find
#: about 150 Hz, docs/leaderboard_full), and up to 1200 Hz, below the unmodelled mode's band
NO_CANDIDATES = {"w_du": (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1),
                 "q_cutoff_hz": (150.0, 250.0, 400.0, 600.0, 800.0, 1200.0),
                 "q_order": (2, 4)}


def norm_optimal_gain(w: NormOptimalWeights, p: np.ndarray, error_weight: float) -> np.ndarray:
    """``L P`` of the norm-optimal law in the long-trial approximation, per frequency: the
    real ``w |P|^2 / (w |P|^2 + w_du + w_u)`` for an error weight ``w`` (``P`` at those
    frequencies)."""
    a = error_weight * np.abs(p) ** 2
    return a / (a + w.w_du + w.w_u)


def error_weights(scheme: str, w: NormOptimalWeights) -> tuple[float, ...]:
    """The error weights a norm-optimal scheme's condition is checked at: ``w_e`` for
    ``noilc``; for ``ccnoilc`` each axis's weight along the path and across it (``w_x``,
    ``w_y``, ``w_x + w_c``, ``w_y + w_c``; between them the condition's value is monotone)."""
    if not get_scheme(scheme).cross_coupled:
        return (w.w_e,)
    return (w.w_x, w.w_y, w.w_x + w.w_c, w.w_y + w.w_c)


#: each model's nominal process sensitivity on its condition's grid (``_robust_process``), kept as long
#: as the model lives: it does not depend on the weights that a search or a shield checks
_ROBUST_PROCESS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _robust_process(model: Model) -> list[np.ndarray]:
    """``process_response`` on ``model``'s ``Uncertainty.grid``, computed once per model."""
    got = _ROBUST_PROCESS.get(model)
    if got is None:
        got = process_response(model, model.task.uncertainty.grid(model.fs_hz))
        for p in got:
            p.flags.writeable = False
        _ROBUST_PROCESS[model] = got
    return got


@functools.lru_cache(maxsize=4096)
def _robust_q(cutoff_hz: float, fs_hz: float, order: int, unc: Uncertainty) -> np.ndarray:
    """``_q_response`` on ``unc.grid(fs_hz)``, kept for the cutoffs a search revisits."""
    q = _q_response(cutoff_hz, fs_hz, unc.grid(fs_hz), order)
    q.flags.writeable = False
    return q


def norm_optimal_peaks(model: Model, scheme: str, w: NormOptimalWeights) -> dict[str, float]:
    """The peaks of a norm-optimal law's input map per frequency, over the task's condition grid
    (``Uncertainty.grid``) and both
    axes: ``|Q| (w_du + W a) / (a + w_du + w_u)`` with ``a = w_e |P|^2`` (with ``W = 0`` the
    nominal contraction factor).

    With integral PI feedback ``P`` vanishes at DC, so every norm-optimal law's factor tends to
    1 there (the PI integrator leaves no DC error to learn); the condition is therefore read on
    the window's harmonics, from its fundamental ``2 pi / n_measure`` up (``contraction``,
    ``robust_peak``: at most ``1 - MARGIN`` for the rule), and no frequency may grow at all
    (``robust_peak_all`` at most 1). Without Q the factor is at least 1 wherever ``W >= 1``, as
    at the unmodelled mode: the textbook law is not robust to it."""
    fs = model.fs_hz
    unc = model.task.uncertainty
    grid = unc.grid(fs)
    q = (_robust_q(float(w.q_cutoff_hz), float(fs), int(w.q_order), unc) if w.q_cutoff_hz > 0
         else np.ones_like(grid))
    weight = unc.weight(grid * fs / (2 * np.pi))
    band = grid >= 2 * np.pi / model.n_measure * (1 - 1e-9)
    out = {"contraction": 0.0, "robust_peak": 0.0, "robust_peak_all": 0.0}
    for p in _robust_process(model):
        for we in error_weights(scheme, w):
            a = we * np.abs(p) ** 2
            den = a + w.w_du + w.w_u
            nominal = q * w.w_du / den
            robust = q * (w.w_du + weight * a) / den
            out["contraction"] = max(out["contraction"], float(nominal[band].max()))
            out["robust_peak"] = max(out["robust_peak"], float(robust[band].max()))
            out["robust_peak_all"] = max(out["robust_peak_all"], float(robust.max()))
    return out


def norm_optimal_peak(peaks: dict[str, float]) -> float:
    """The one figure of ``norm_optimal_peaks`` that the rule bounds by ``1 - MARGIN``: the
    robust peak from the window's fundamental up, or inf where any frequency grows
    (``robust_peak_all`` above 1)."""
    return peaks["robust_peak"] if peaks["robust_peak_all"] <= 1.0 + 1e-12 else float("inf")


def norm_optimal_holds(peaks: dict[str, float]) -> bool:
    """The norm-optimal rule's robust condition (``norm_optimal_peaks``)."""
    return norm_optimal_peak(peaks) <= 1.0 - MARGIN


def design_weights(model: Model, scheme: str, iteration: int = 30) -> NormOptimalWeights:
    """The designed default weights of ``noilc`` / ``ccnoilc``: among ``NO_CANDIDATES`` (error
    weight 1), those whose robust condition (``norm_optimal_peaks``) holds with the margin
    (``norm_optimal_holds``), ranked by predicted error (``predicted_error``, the same prediction
    as the PD rule's); of the ``SIMULATED`` best, the one of least ``simulated_score`` on the
    nominal model (not on the class's edges: see the module docstring). ``ccnoilc`` weights the
    error as the PD rule splits its gains: ``w_x = w_y = 1`` along the path and ``w_c =
    CC_SHARE`` more across it (the cost's minimiser does not change when every
    weight is scaled, so error weights of 1 lose nothing; they are the environments' action
    manifold, ``registry.Scheme.weight_actions``)."""
    fs = model.fs_hz
    nominal = Simulator(model.task.with_nominal_truth())
    check_class_feedback(model.task)
    w_h, e0 = pi_harmonics(model, nominal)
    grid = model.task.uncertainty.grid(fs)
    p_grid, p_h = process_response(model, grid), process_response(model, w_h)
    sigma = model.task.noise.measurement_std_um
    share = CC_SHARE if get_scheme(scheme).cross_coupled else 0.0
    ranked = []
    for order in NO_CANDIDATES["q_order"]:
        for w_du in NO_CANDIDATES["w_du"]:
            for fq in NO_CANDIDATES["q_cutoff_hz"]:
                w = NormOptimalWeights(w_e=1.0, w_du=w_du, w_c=share, w_x=1.0, w_y=1.0,
                                       q_cutoff_hz=fq, q_order=order)
                if fq >= Q_MAX_NYQUIST_FRACTION * fs or not norm_optimal_holds(
                        norm_optimal_peaks(model, scheme, w)):
                    continue
                q = (_q_response(fq, fs, w_h, order), _q_response(fq, fs, grid, order))
                lp = [(norm_optimal_gain(w, p_h[ax], 1.0), norm_optimal_gain(w, p_grid[ax], 1.0))
                      for ax in range(2)]
                ranked.append((predicted_error(e0, q, lp, sigma, iteration), w))
    if not ranked:
        raise ValueError(f"task {model.task.name!r}: no norm-optimal candidate meets the robust "
                         "convergence condition; give [gains.noilc] weights in the task file")
    ranked.sort(key=lambda r: r[0])  # stable: the first of equal predictions
    return ranked[_choose(nominal, scheme, ranked)][1]


#: the recommendation's candidates: the paper's law with its designed defaults, and the
#: cross-coupled norm-optimal law with its designed weights
RECOMMEND_CANDIDATES = ("ilc+nlccilc", "ccnoilc")
#: the paper's law is kept unless the reference law's ranked score on the nominal model is below
#: this multiple of its own. 1: the lower nominal score wins. On the 31 stages of
#: ``benchmarks.reachable`` (docs/reachable: the named tasks and 29 of the sweep's first 30) with
#: the refined PD defaults, a threshold of 0.5 leaves 2 stages above 2x the reachable reference
#: with the PD law (2.46x, 2.25x), 0.6-0.9 one (2.25x: ``drawn-34c3583ff0bf``, nominal ratio
#: 0.94, 0.44 on the truth plant), 1 none: every stage within 1.54x, median 1.00x, and no stage
#: gets a worse law than with any lower threshold. The nominal model flatters a law that learns
#: further, but on that draw not by enough to outweigh the PD law's own shortfall there
RECOMMEND_RATIO = 1.0


@dataclass(frozen=True)
class Recommendation:
    """The scheme the design recommends for a task (``recommended_scheme``), the ranked score
    [um] of each candidate's default parameters on the nominal model (seed 0, the task's score
    horizon; ``inf`` where it does not hold), and why, in one line."""

    scheme: str
    scores_um: dict[str, float]
    reason: str


#: the recommendations of this process, by nominal task
RECOMMENDED: dict[str, Recommendation] = {}


def recommended_scheme(task: Task) -> Recommendation:
    """The scheme whose designed defaults rank lowest on ``task``'s nominal model among
    ``RECOMMEND_CANDIDATES``, the paper's law unless the norm-optimal one ranks below
    ``RECOMMEND_RATIO`` of it (a user should not have to guess where the PD rule falls short:
    on a stage of quiet gauges the norm-optimal law learns far below the PD law's plateau). The
    judge is what the design rule sees (the nominal model); the truth plant is not read."""
    nominal = task.with_nominal_truth()
    key = json.dumps({k: v for k, v in nominal.spec.items() if k != "description"},
                     sort_keys=True, default=repr)
    if key not in RECOMMENDED:
        scores = {}
        for scheme in RECOMMEND_CANDIDATES:
            res = LearningRun(Simulator(nominal), scheme, [0]).history(
                default_params(task, scheme), task.score.horizon).judge()
            scores[scheme] = float(res["score_um"]) if res["holds"] else float("inf")
        RECOMMENDED[key] = recommend(scores)
    return RECOMMENDED[key]


def recommend(scores_um: dict[str, float]) -> Recommendation:
    """``recommended_scheme``'s choice from the ranked scores [um] of ``RECOMMEND_CANDIDATES``'
    defaults on the nominal model (``inf``: does not hold)."""
    pd_law, reference = RECOMMEND_CANDIDATES
    a, b = float(scores_um[pd_law]), float(scores_um[reference])
    ratio = b / a if a > 0 else float("inf")
    scheme = reference if ratio < RECOMMEND_RATIO else pd_law
    verdict = (f"below {RECOMMEND_RATIO:g}x: {reference}" if scheme == reference else
               f"not below {RECOMMEND_RATIO:g}x: the paper's law, {pd_law}")
    reason = (f"on the nominal model {reference} ranks {ratio:.2f}x {pd_law} "
              f"({b * 1e3:.3g} against {a * 1e3:.3g} nm), {verdict}")
    return Recommendation(scheme, {pd_law: a, reference: b}, reason)
