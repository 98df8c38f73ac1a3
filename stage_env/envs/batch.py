"""The batched engine behind the Gymnasium environments: R agent learning runs and their R
baseline runs (``ilc`` by default, or a norm-optimal law), advanced in lockstep with common
random numbers.

One batch serves the single environments (R = 1) and the native vector environments (R =
``num_envs``), so both compute exactly the same arithmetic row by row. The action map (actions
to gain rows) is ``stage_env.params``'.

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
10       log10 (measured contour RMS / the previous trial's): below 0 while the run
         converges, above 0 in a transient (0 at the PI-only first trial)
11       log10 (measured contour RMS / the least of the run's trials so far): 0 on a new
         best, how far a transient has climbed above it otherwise
12       log10 (RMS of the last update's change of the learned input / RMS of the
         learned input it gave), both over the whole trial and both axes, floored at
         1e-12 V: 0 for a new input (the PI-only first trial, the first update), below 0
         as learning settles, back near 0 when an update remakes the input
13 ...   the previous action (zeros at the first trial of a run)
=======  ==========================================================================
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from ..design import default_params
from ..engine import LearningEngine
from ..gains import GainSet, NormOptimalWeights
from ..params import (
    ALPHA,
    KP_EPS,
    action_dim,
    actions_to_rows,
    cap_cutoffs,
    params_to_action,
    row_to_params,
    snap_to_actions,
)
from ..registry import get_scheme, scheme_names
from ..simulate import Simulator, noise_floor
from ..tasks import Task, load_task

BANDS_HZ = ((0.0, 500.0), (500.0, 1500.0), (1500.0, 4000.0), (4000.0, 10000.0))
#: the observation's features before the previous action (the module docstring)
OBS_BASE = 13
#: the observation's index of the iteration count
OBS_ITERATION = 9
#: The observation's band features (log10 of the measured contour error's RMS in BANDS_HZ).
OBS_BANDS = slice(5, 9)
OBS_CLIP = 10.0
LOG_FLOOR_UM = 1.0e-8
#: the floor of the update-size feature's two RMS values [V] (both zero: a feature of 0)
UPDATE_FLOOR_V = 1.0e-12
REWARDS = ("baseline", "contour")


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
    out, clipped = np.empty(a.shape), np.empty(num, dtype=bool)
    if _clip_actions(a, out, clipped):  # the checks and the clipping in one compiled call
        return out, clipped
    if not np.isfinite(a).all():
        raise ValueError(f"action contains NaN or inf: {np.asarray(actions).tolist()}")
    clipped = ((a < -1.0) | (a > 1.0)).any(axis=1)
    return np.minimum(np.maximum(a, -1.0), 1.0), clipped  # np.clip's numbers, a third of its time


class StepResult(NamedTuple):
    """What one engine step (or run start) returns, per run (arrays of leading size R; rows not
    in the step keep their last values)."""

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

    @classmethod
    def zeros(cls, runs: int, obs_dim: int) -> StepResult:
        z = np.zeros
        return cls(z((runs, obs_dim), dtype=np.float32), z(runs), z(runs, dtype=bool),
                   z(runs, dtype=bool), z(runs), z(runs), z(runs), z((runs, 2)), z(runs),
                   z(runs, dtype=np.int64), z((runs, 2)), z(runs), z(runs))


class Tally(NamedTuple):
    """The environment's per-run bookkeeping beside the learning state: ``iteration (R,)``,
    ``prev_action (R, d)``, the history ``hist (R, width, 2)`` (true contour RMS of agent
    and baseline per iteration, the first ``hist_len[r]`` rows of run r's current run), and
    the measured contour RMS of the run's last trial and its least so far, ``last_um, best_um
    (R,)`` [um]."""

    iteration: np.ndarray
    prev_action: np.ndarray
    hist: np.ndarray
    hist_len: np.ndarray
    last_um: np.ndarray
    best_um: np.ndarray


class EnvBatch:
    """R agent runs of ``scheme`` and R baseline runs of ``baseline`` (``ilc`` by default) with
    the task's default gains:
    the environments' view of the learning engine (``stage_env.engine.LearningEngine`` with a
    lockstep baseline), which adds the action map, the observation, the reward and the history.

    Run r of the agent and run r of the baseline see the same gauge noise and disturbance at
    every iteration (one noise stream per run seed, drawn once and applied to both).

    Parameters
    ----------
    task : Task or str
    scheme : {"ilc", "ilc+ccilc", "ilc+nlccilc", "noilc", "ccnoilc"}
    num_runs : int
    iterations_per_run : int
    reward : {"baseline", "contour"}
        ``baseline``: ``log(baseline score / agent score)``, the per-trial score of
        ``stage_env.score`` (true contour and tracking RMS, the task's tracking weight);
        ``contour``: ``-log(agent true contour RMS / 1 um)``.
    fast : bool
        The learning engine's fused compiled step where the path has one (default) or its
        plain references (``False``); the same numbers to 1e-12.
    baseline : {"ilc", "noilc", "ccnoilc"}
        The baseline run's law, with the task's default gains or designed weights for it
        (default ``ilc``).
    """

    def __init__(self, task: Task | str, scheme: str, num_runs: int, iterations_per_run: int,
                 reward: str = "baseline", fast: bool = True, baseline: str = "ilc") -> None:
        self.sim = sim = Simulator(task, fast=fast)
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
        self.R = R = int(num_runs)
        defaults = default_params(self.task, scheme)
        #: the law's Q order (the task's default gains' for the scheme; not an action)
        self.q_order = defaults.q_order
        if baseline not in scheme_names(baseline=True):
            raise ValueError(f"unknown baseline {baseline!r}; choose one of "
                             f"{', '.join(scheme_names(baseline=True))}")
        self.baseline = baseline
        #: the feedback's gains, which the action's ki and PD gains multiply
        self.ki_feedback = float(self.task.feedback.ki)
        self.kp_feedback = float(self.task.feedback.kp)
        #: the baseline's parameters: the task's defaults for its law as the action map gives
        #: them back from their float32 action (``params.snap_to_actions``, within 3e-7 of them),
        #: so that an agent playing ``params_to_action(baseline_gains)`` runs the baseline's
        #: arithmetic exactly (a reward of 0)
        self.baseline_gains = snap_to_actions(default_params(self.task, baseline), baseline,
                                              self.ki_feedback, sim.fs_hz, self.kp_feedback)
        self.noise_floor_um = noise_floor(sim)
        self.core = LearningEngine(sim, scheme, R, baseline=self.baseline_gains, bands_hz=BANDS_HZ,
                                   baseline_scheme=baseline)
        self.fused = self.core.fused
        self.obs_dim = OBS_BASE + self.d
        self.seeds = np.zeros(R, dtype=np.int64)
        self.tally = Tally(np.zeros(R, dtype=np.int64), np.zeros((R, self.d)),
                           np.zeros((R, 32, 2)), np.zeros(R, dtype=np.int64), np.ones(R),
                           np.ones(R))
        self.last: StepResult | None = None
        #: (noise floor [um], iterations per run, the score's tracking weight) for _finish_loop
        self._scale = np.array([max(self.noise_floor_um, LOG_FLOOR_UM), iterations_per_run,
                                self.task.score.tracking_weight])
        self._outs: dict = {}

    @property
    def iteration(self) -> np.ndarray:
        return self.tally.iteration

    @property
    def diverged(self) -> np.ndarray:
        return self.core.flags[0]

    @property
    def last_position(self) -> np.ndarray:
        """``(R, 2, W)``: each agent run's true position over the window of its last trial."""
        return self.core.state.last_pos

    # --- the action map ------------------------------------------------------------------------
    def rows(self, actions: np.ndarray) -> np.ndarray:
        """The parameter rows ``(R', width)`` of clipped actions ``(R', d)``
        (``params.actions_to_rows`` with this task's feedback gains and the law's Q order)."""
        return actions_to_rows(actions, self.scheme, self.ki_feedback, self.q_order,
                               self.kp_feedback)

    def row_to_params(self, row: np.ndarray) -> GainSet | NormOptimalWeights:
        """The parameters a row of ``rows`` applies (the Q cutoff capped as ``step`` caps it)."""
        return row_to_params(cap_cutoffs(row[None].copy(), self.scheme, self.sim.fs_hz)[0],
                             self.scheme, self.q_order)

    def action_to_gains(self, action: np.ndarray) -> GainSet | NormOptimalWeights:
        """The parameters one clipped action ``(d,)`` applies."""
        return self.row_to_params(self.rows(np.asarray(action, dtype=float)[None])[0])

    def gains_to_action(self, p: GainSet | NormOptimalWeights) -> np.ndarray:
        """The float32 action ``(d,)`` of parameters ``p`` (``params.params_to_action``): raises
        ``ValueError`` if ``p`` is off the action box or its Q order is not the law's."""
        a = params_to_action(p, self.scheme, self.ki_feedback, self.kp_feedback)
        if p.q_order != self.q_order:
            raise ValueError(f"q_order {p.q_order} is not the law's: {self.scheme!r} on "
                             f"{self.task.name!r} fixes Q's order at {self.q_order}")
        return a.astype(np.float32)

    # --- runs ----------------------------------------------------------------------------------
    def start(self, idx: np.ndarray, seeds: np.ndarray) -> StepResult:
        """Start new runs ``idx`` with noise seeds ``seeds``: simulate their PI-only first trial
        (the same for agent and baseline). Returns the result of all R runs (others unchanged)."""
        idx = np.asarray(idx, dtype=np.int64)
        out = self.core.start(idx, seeds)
        self.seeds[idx] = [int(s) for s in seeds]
        self.tally.iteration[idx] = -1  # _finish counts the trial: 0
        self.tally.hist_len[idx] = 0
        return self._finish(idx, out, np.zeros((len(idx), self.d)), True)

    def step(self, idx: np.ndarray, actions: np.ndarray, gains: np.ndarray | None = None) -> StepResult:
        """One learning iteration of runs ``idx`` with clipped actions ``(len(idx), d)``
        (``gains``: their parameter rows, ``rows(actions)``, if already known)."""
        idx = np.asarray(idx, dtype=np.int64)
        if self.core.norm_optimal:  # weight rows
            rows = self.rows(actions) if gains is None else gains.copy()
            cap_cutoffs(rows, self.scheme, self.sim.fs_hz)
            out = self.core.step(idx, rows, 0, self._outs.get(len(idx)))
            self._outs[len(idx)] = out
            return self._finish(idx, out, actions, False)
        g = self.rows(actions) if gains is None else gains.copy()
        law = get_scheme(self.scheme)
        if not law.cross_coupled:
            g[:, KP_EPS:ALPHA + 1] = 0.0  # kp_eps, kd_eps, alpha
        elif not law.nonlinear:
            g[:, ALPHA] = 0.0
        cap_cutoffs(g, self.scheme, self.sim.fs_hz)
        # the outputs of the last step of as many runs are written over (_finish copies them)
        out = self.core.step(idx, g, self.q_order, self._outs.get(len(idx)))
        self._outs[len(idx)] = out
        return self._finish(idx, out, actions, False)

    def history(self, run: int) -> np.ndarray:
        """``(iterations so far + 1, 2)``: true contour RMS [um] of run ``run``'s agent and of its
        baseline at each iteration of its current run (row 0: the PI-only first trial)."""
        return self.tally.hist[run, : self.tally.hist_len[run]].copy()

    def _finish(self, idx: np.ndarray, out, actions: np.ndarray, starting: bool) -> StepResult:
        """The result of runs ``idx`` from the step's outputs (``records.Outputs``): the count,
        the action kept, the result fields and scores, the observation and the history in one
        compiled call (``_finish_loop``), then the reward (0 at a run's PI-only first trial)."""
        res = self.last if self.last is not None else StepResult.zeros(self.R, self.obs_dim)
        actions = np.ascontiguousarray(actions, dtype=np.float64)
        if not _finish(idx, out, self.core.flags, self.tally, self._scale, res, actions):
            grown = np.zeros((self.R, 2 * self.tally.hist.shape[1], 2))  # a history is full
            grown[:, : self.tally.hist.shape[1]] = self.tally.hist
            self.tally = self.tally._replace(hist=grown)
            _finish(idx, out, self.core.flags, self.tally, self._scale, res, actions)
        k = len(idx)
        res.reward[idx] = 0.0 if starting else self._reward(
            res.score_um[idx], res.baseline_score_um[idx], out.contour_rms_um[:k])
        self.last = res
        return res

    def _reward(self, score: np.ndarray, base_score: np.ndarray, rms: np.ndarray) -> np.ndarray:
        """The reward of the agent's score [um] beside its baseline's (``baseline``), or of its
        true contour RMS ``rms`` [um] alone (``contour``)."""
        if self.reward_mode == "baseline":
            return np.log(np.maximum(base_score, LOG_FLOOR_UM) / np.maximum(score, LOG_FLOOR_UM))
        return -np.log(np.maximum(rms, LOG_FLOOR_UM))


def _finish_loop(idx, out, flags, tally, scale, res, actions):
    """The iteration count, the action kept (``actions (k, d)``), the result fields with both
    scores (``score.trial_score``'s operations), the observation (``OBS_*``; the module
    docstring) and the history of runs ``idx`` from a step's outputs ``out`` (rows j: run
    ``idx[j]``'s agent, k + j: its baseline); ``scale``: (noise floor [um], iterations per run,
    tracking weight). Returns False, having changed nothing, when a run's history has no room
    left (the caller grows it and calls again). The reward stays with NumPy (Numba's ``log``
    can differ from it in the last bit)."""
    k = idx.shape[0]
    hist, hist_len = tally.hist, tally.hist_len
    for j in range(k):
        if hist_len[idx[j]] >= hist.shape[1]:
            return False
    d = tally.prev_action.shape[1]
    w = scale[2]
    feat = np.empty(OBS_ITERATION)
    for j in range(k):
        r = idx[j]
        tally.iteration[r] += 1
        for c in range(d):
            tally.prev_action[r, c] = actions[j, c]
        for t in range(2):
            row = j + t * k
            tr = np.sqrt(out.tracking_rms_um[row, 0] ** 2 + out.tracking_rms_um[row, 1] ** 2)
            score = np.sqrt(out.contour_rms_um[row] ** 2 + w**2 * tr**2)
            if t == 0:
                res.score_um[r] = score
            else:
                res.baseline_score_um[r] = score
        res.diverged[r] = flags[0, r]
        res.saturated[r] = out.saturated[j]
        res.contour_rms_um[r] = out.contour_rms_um[j]
        res.contour_max_um[r] = out.contour_max_um[j]
        res.contour_rms_measured_um[r] = out.contour_rms_measured_um[j]
        res.baseline_contour_rms_um[r] = out.contour_rms_um[k + j]
        for a in range(2):
            res.tracking_rms_um[r, a] = out.tracking_rms_um[j, a]
            res.baseline_tracking_rms_um[r, a] = out.tracking_rms_um[k + j, a]
        res.iteration[r] = tally.iteration[r]
        feat[0] = out.contour_rms_measured_um[j]
        feat[1] = out.contour_max_measured_um[j]
        feat[2] = out.tracking_rms_measured_um[j, 0]
        feat[3] = out.tracking_rms_measured_um[j, 1]
        feat[4] = out.contour_rms_measured_um[j] / scale[0]
        for b in range(4):
            feat[5 + b] = out.band_rms_um[j, b]
        for c in range(OBS_ITERATION):
            res.obs[r, c] = min(max(np.log10(max(feat[c], LOG_FLOOR_UM)), -OBS_CLIP), OBS_CLIP)
        res.obs[r, OBS_ITERATION] = min(max(tally.iteration[r] / scale[1], -OBS_CLIP), OBS_CLIP)
        now = max(out.contour_rms_measured_um[j], LOG_FLOOR_UM)
        if tally.iteration[r] == 0:  # the PI-only first trial of a run
            tally.last_um[r] = now
            tally.best_um[r] = now
        res.obs[r, OBS_ITERATION + 1] = min(max(np.log10(now / tally.last_um[r]), -OBS_CLIP), OBS_CLIP)
        tally.best_um[r] = min(tally.best_um[r], now)
        res.obs[r, OBS_ITERATION + 2] = min(max(np.log10(now / tally.best_um[r]), -OBS_CLIP), OBS_CLIP)
        tally.last_um[r] = now
        du = max(out.update_rms_v[j], UPDATE_FLOOR_V) / max(out.learned_rms_v[j], UPDATE_FLOOR_V)
        res.obs[r, OBS_ITERATION + 3] = min(max(np.log10(du), -OBS_CLIP), OBS_CLIP)
        for c in range(d):
            res.obs[r, OBS_BASE + c] = min(max(tally.prev_action[r, c], -OBS_CLIP), OBS_CLIP)
        pos = hist_len[r]
        hist[r, pos, 0] = out.contour_rms_um[j]
        hist[r, pos, 1] = out.contour_rms_um[k + j]
        hist_len[r] = pos + 1
    return True


def _clip_loop(a, out, clipped):
    """``check_actions``' clipping in one call: ``out = min(max(a, -1), 1)`` (``np.clip``'s
    numbers) and ``clipped[i]``: a component of row i outside [-1, 1]. Returns False, at the
    first NaN or inf, instead (``out`` and ``clipped`` then undefined)."""
    for i in range(a.shape[0]):
        flag = False
        for c in range(a.shape[1]):
            v = a[i, c]
            if not np.isfinite(v):
                return False
            if v < -1.0:
                flag = True
                v = -1.0
            elif v > 1.0:
                flag = True
                v = 1.0
            out[i, c] = v
        clipped[i] = flag
    return True


_finish = numba.njit(cache=True, nogil=True)(_finish_loop)
_clip_actions = numba.njit(cache=True, nogil=True)(_clip_loop)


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
