"""The RL tuner's safety layer: every gain set the agent applies meets the default-gain rule's
robust monotone condition (``stage_env.design``), as every other tuner's result does (for the
norm-optimal schemes, every weight set meets ``design.norm_optimal_holds``).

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
    NORM_OPTIMAL,
    actions_to_array,
    actions_to_rows,
    cap_cutoffs,
    params_to_action,
    row_to_params,
)
from stage_env.tasks import Task

#: the fractions of the way from the defaults' action to the agent's that are tried, largest first
STEPS = (0.75, 0.5, 0.25, 0.0)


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
        self.ki = getattr(defaults, "ki", (0.0, 0.0))
        self.q_order = defaults.q_order
        self.base = params_to_action(defaults, scheme).astype(float)
        self.model = Model.of(nominal)
        self.condition = None if scheme in NORM_OPTIMAL else RobustCondition(self.model)
        self.limit = 1.0 - MARGIN
        if self.peaks(self.base[None])[0] > self.limit:
            why = ("learn nothing (design.no_learning: no candidate of the design rule ranks "
                   "below the PI trial on the nominal model and the class's edges)"
                   if isinstance(defaults, GainSet)
                   and not learns(defaults) else "do not meet the robust condition")
            raise ValueError(f"task {task.name!r}: the default gains of {scheme!r} {why}, so "
                             "they cannot anchor the shield")

    def peaks(self, actions: np.ndarray) -> np.ndarray:
        """The condition's peak of each action's gains, shape ``(R,)`` (norm-optimal weights:
        ``robust_peak``, or inf where a frequency grows, ``robust_peak_all`` above 1)."""
        if self.condition is not None:
            return self.condition.peaks(actions_to_array(actions, self.ki), self.scheme, self.q_order)
        rows = cap_cutoffs(actions_to_rows(actions, self.scheme, q_order=self.q_order), self.scheme,
                           self.model.fs_hz)
        return np.array([norm_optimal_peak(norm_optimal_peaks(
            self.model, self.scheme, row_to_params(row, self.scheme, self.q_order))) for row in rows])

    def __call__(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shielded actions ``(R, d)`` and the fraction of the way to each agent's action kept
        (1: the action met the condition)."""
        a = np.clip(np.asarray(actions, dtype=float), -1.0, 1.0)
        out = a.copy()
        kept = np.ones(len(a))
        bad = np.flatnonzero(self.peaks(a) > self.limit)
        for t in STEPS:
            if not len(bad):
                break
            trial = self.base + t * (a[bad] - self.base)
            ok = self.peaks(trial) <= self.limit if t > 0 else np.ones(len(bad), dtype=bool)
            out[bad[ok]] = trial[ok]
            kept[bad[ok]] = t
            bad = bad[~ok]
        return out, kept
