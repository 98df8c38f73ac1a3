"""The RL tuner's safety layer: every gain set the agent applies meets the default-gain rule's
robust monotone condition (``stage_env.design``), as every other tuner's result does (for the
norm-optimal schemes, every weight set meets ``design.norm_optimal_holds``).

Two layers, both anchored at the action of the task's default gains (which meet the condition):

- ``RobustActionMap``: actions safe by construction. The action box is mapped radially onto the
  robust set: an action a fraction f of the way from the defaults' action to the box's edge in
  its direction is applied f of the way to the robust set's first edge in that direction
  (found by a scan and bisection on a quick grid of the condition, ``SCAN``, ``BISECTIONS``;
  the point applied is checked on the whole grid). Every action is inside, the map is the
  identity in directions where the set reaches the box's edge, and the agent learns in the
  set's own coordinates instead of being overruled.
- ``Shield``: the check behind it. An action whose gains break the condition is moved toward
  the defaults' action to the first of ``STEPS`` that meets it; behind the map it changes
  nothing (its count is reported as the fraction of the policy's actions it moved).

An action whose gains break the condition on the nominal model is moved toward the action of the
task's default gains (which meet it) to the first of ``STEPS`` that meets it (the defaults
themselves at worst). Under the rule's long-trial approximation the condition bounds the error
contraction of every iteration by ``1 - MARGIN`` at every frequency, for every plant of the
uncertainty class, whatever gains the next iteration uses: so a schedule of shielded gains holds
over any number of iterations, while a policy trained on 30-iteration runs may do anything
beyond them unshielded. The shield reads only the nominal model.
"""

from __future__ import annotations

import numpy as np

from stage_env.design import (
    MARGIN,
    RobustCondition,
    default_params,
    learns,
    norm_optimal_peak,
    norm_optimal_peaks,
)
from stage_env.gains import GainSet
from stage_env.model import Model
from stage_env.params import (
    actions_to_rows,
    cap_cutoffs,
    params_to_action,
    row_to_params,
)
from stage_env.registry import get_scheme
from stage_env.tasks import Task

#: the fractions of the way from the defaults' action to the agent's that are tried, largest first
STEPS = (0.75, 0.5, 0.25, 0.0)
#: ``RobustActionMap``'s search of the robust set's first edge along each action's ray: a scan
#: of ``SCAN`` evenly spaced points to the box's edge, then ``BISECTIONS`` bisection steps in
#: the step where the condition first fails: the edge to 2^-8 of the ray's length (0.8 % of the
#: box's width at most)
SCAN = 8
BISECTIONS = 5
#: the quick grid's step (``Uncertainty.condition_grid``) for the bisection: about a tenth of the
#: condition's 1,501 frequencies, every one near the unmodelled mode kept
COARSE_STEP = 10


class Shield:
    """``shield(actions) -> (safe_actions, fraction)`` for ``scheme`` on ``task``'s nominal model.

    Parameters
    ----------
    task : Task
        The task (its nominal model and default gains are read; the truth plant is not).
    scheme : str
        A learning scheme.
    """

    def __init__(self, task: Task, scheme: str) -> None:
        nominal = task.with_nominal_truth()
        self.scheme = scheme
        defaults = default_params(task, scheme)
        self.ki_feedback = float(task.feedback.ki)
        self.kp_feedback = float(task.feedback.kp)
        self.q_order = defaults.q_order
        self.base = params_to_action(defaults, scheme, self.ki_feedback, self.kp_feedback)
        self.model = Model.of(nominal)
        self.condition = None if get_scheme(scheme).norm_optimal else RobustCondition(self.model)
        self.limit = 1.0 - MARGIN
        if self.peaks(self.base[None])[0] > self.limit:
            why = ("learn nothing (design.no_learning: no candidate of the design rule ranks "
                   "below the PI trial on the nominal model and the class's edges)"
                   if isinstance(defaults, GainSet)
                   and not learns(defaults) else "do not meet the robust condition")
            raise ValueError(f"task {task.name!r}: the default gains of {scheme!r} {why}, so "
                             "they cannot anchor the shield")

    def rows(self, actions: np.ndarray) -> np.ndarray:
        """The parameter rows of actions ``(R, d)`` as the environments apply them (the task's
        feedback gains, the law's Q order, the cutoffs capped)."""
        return cap_cutoffs(actions_to_rows(actions, self.scheme, self.ki_feedback, self.q_order,
                                           self.kp_feedback), self.scheme, self.model.fs_hz)

    def peaks(self, actions: np.ndarray) -> np.ndarray:
        """The condition's peak of each action's gains, shape ``(R,)`` (norm-optimal weights:
        ``robust_peak``, or inf where a frequency grows, ``robust_peak_all`` above 1)."""
        rows = self.rows(actions)
        if self.condition is not None:
            return self.condition.peaks(rows, self.scheme, self.q_order)
        return np.array([norm_optimal_peak(norm_optimal_peaks(
            self.model, self.scheme, row_to_params(row, self.scheme, self.q_order))) for row in rows])

    def meets(self, actions: np.ndarray) -> np.ndarray:
        """Whether each action's gains meet the condition, shape ``(R,)`` (for gain rows the
        compiled ``RobustCondition.peaks_until``, which decides as ``peaks`` does)."""
        if self.condition is None:
            return self.peaks(actions) <= self.limit
        return self.condition.peaks_until(self.rows(actions), self.scheme, self.q_order,
                                          self.limit) <= self.limit

    def __call__(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shielded actions ``(R, d)`` and the fraction of the way to each agent's action kept
        (1: the action met the condition)."""
        a = np.clip(np.asarray(actions, dtype=float), -1.0, 1.0)
        out = a.copy()
        kept = np.ones(len(a))
        bad = np.flatnonzero(~self.meets(a))
        for t in STEPS:
            if not len(bad):
                break
            trial = self.base + t * (a[bad] - self.base)
            ok = self.meets(trial) if t > 0 else np.ones(len(bad), dtype=bool)
            out[bad[ok]] = trial[ok]
            kept[bad[ok]] = t
            bad = bad[~ok]
        return out, kept


class RobustActionMap:
    """``robust_map(actions) -> (applied_actions, fraction)``: the action box mapped radially
    onto the robust set about the defaults' action (see the module docstring).

    For an action ``a`` (clipped to [-1, 1]) and the defaults' action ``b``, with ``u = a - b``,
    ``tau_box`` the largest ``t`` with ``b + t u`` in the box (``>= 1``) and ``tau_set`` the
    first ``t <= tau_box`` where ``b + t u`` stops meeting the condition (``SCAN`` points, then
    ``BISECTIONS`` steps, on the quick grid ``Uncertainty.condition_grid(fs, COARSE_STEP)``), the
    applied action is ``b + (tau_set / tau_box) u``, checked on the condition's whole grid;
    where it fails there (the quick grid missed a peak, or the set has a gap between two scan
    points), the first edge of the segment to it on the whole grid. ``fraction`` is the
    multiple of ``u`` applied (1: the action applied as it is).

    Parameters
    ----------
    shield : Shield
        Its anchor (the defaults' action), model, condition and limit are used.
    """

    def __init__(self, shield: Shield) -> None:
        self.shield = shield
        self.base = shield.base
        self.quick = (None if shield.condition is None
                      else RobustCondition(shield.model, step=COARSE_STEP))

    def _inside(self, points: np.ndarray, quick: bool) -> np.ndarray:
        """Whether each action meets the condition (``quick``: on the quick grid only)."""
        sh = self.shield
        if not quick or self.quick is None:
            return sh.meets(points)
        return self.quick.peaks_until(sh.rows(points), sh.scheme, sh.q_order, sh.limit) <= sh.limit

    def _edge(self, u: np.ndarray, top: np.ndarray, quick: bool) -> np.ndarray:
        """The robust set's first edge along each ray ``base + t u``, ``t`` in ``[0, top]``:
        ``SCAN`` evenly spaced points first (one batched check), then ``BISECTIONS`` steps
        between the last that meets the condition before the first that does not and that one.
        Each ``t`` returned is one that was checked (or 0, the defaults)."""
        n = len(u)
        steps = np.arange(1, SCAN + 1) / SCAN
        t = top[:, None] * steps[None, :]  # (n, SCAN)
        pts = (self.base[None, None, :] + t[..., None] * u[:, None, :]).reshape(n * SCAN, -1)
        inside = self._inside(pts, quick).reshape(n, SCAN)
        first_out = np.where(inside.all(axis=1), SCAN, np.argmin(inside, axis=1))
        lo = np.where(first_out > 0, top * first_out / SCAN, 0.0)
        hi = np.where(first_out < SCAN, top * (first_out + 1) / SCAN, top)
        open_ = np.flatnonzero(first_out < SCAN)
        for _ in range(BISECTIONS):
            if not len(open_):
                break
            mid = 0.5 * (lo[open_] + hi[open_])
            ok = self._inside(self.base + mid[:, None] * u[open_], quick)
            lo[open_[ok]] = mid[ok]
            hi[open_[~ok]] = mid[~ok]
        return lo

    def __call__(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = np.clip(np.atleast_2d(np.asarray(actions, dtype=float)), -1.0, 1.0)
        u = a - self.base
        with np.errstate(divide="ignore", invalid="ignore"):
            to_edge = np.where(u > 0, (1.0 - self.base) / u,
                               np.where(u < 0, (-1.0 - self.base) / u, np.inf))
        tau_box = np.min(to_edge, axis=1)
        tau_box = np.where(np.isfinite(tau_box), np.maximum(tau_box, 1.0), 1.0)  # u = 0: 1
        s = self._edge(u, tau_box, quick=True) / tau_box
        bad = np.flatnonzero(~self._inside(self.base + s[:, None] * u, quick=False))
        if len(bad):
            s[bad] = self._edge(u[bad], s[bad], quick=False)
        return np.clip(self.base + s[:, None] * u, -1.0, 1.0), s
