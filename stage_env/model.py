"""The model record: what the analyses read of a task.

The design rule, the lifted analysis, the norm-optimal laws and the tuners read a task's
nominal stage and its path, never its truth plant or noise streams. ``Model`` holds exactly
that, built once per task (``Model.of``; a ``simulate.Simulator`` keeps its task's as
``Simulator.model``). A function that needs a trial simulated takes a ``Simulator``; one that
reads the model takes a ``Model``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .feedback import PIController
from .plant import DiscreteAxis, discretise_nominal
from .qfilter import PERIODIC_END
from .tasks import Task, load_task
from .trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class Model:
    """A task's nominal stage, sample rate, path and metrics window.

    Attributes
    ----------
    task : Task
        The task it describes (its feedback, noise and score; its defaults through
        ``design.default_params``).
    nominal_axes : (DiscreteAxis, DiscreteAxis)
        The ZOH models of the nominal x and y axes at ``fs_hz`` (input V, output um).
    feedback : PIController
        The PI feedback of both axes.
    path : Trajectory
        The reference path.
    fs_hz, ts_s : float
        The sample rate [Hz] and time [s] of the trial, the feedback and the learning.
    n, n_period, n_measure : int
        Samples of the trial, of one period and of the metrics window (per axis).
    measure : slice
        The window's samples (the last ``measure_periods`` periods).
    q_period : float
        The path's exact period [samples] by which Q extends the trial's end (``qfilter``).
    reference, normal : (2, N + 1) arrays
        The reference [um] and its left unit normal (K_x, K_y).
    """

    task: Task
    nominal_axes: tuple[DiscreteAxis, DiscreteAxis]
    feedback: PIController
    path: Trajectory
    fs_hz: float
    ts_s: float
    n: int
    n_period: int
    n_measure: int
    measure: slice
    q_period: float
    reference: np.ndarray
    normal: np.ndarray

    @classmethod
    def of(cls, task: Model | Task | str) -> Model:
        """The model of ``task`` (a ``Task``, a registered name or a TOML path; a ``Model`` is
        its own)."""
        if isinstance(task, Model):
            return task
        task = load_task(task)
        path = task.trajectory
        n_period = path.period_samples
        n = task.periods * n_period
        n_measure = task.measure_periods * n_period
        return cls(
            task=task,
            nominal_axes=discretise_nominal(task.nominal, task.fs_hz),
            feedback=task.feedback,
            path=path,
            fs_hz=task.fs_hz,
            ts_s=1.0 / task.fs_hz,
            n=n,
            n_period=n_period,
            n_measure=n_measure,
            measure=slice(n - n_measure, n),
            q_period=float(path.period_exact) if PERIODIC_END else 0.0,
            reference=path.reference(task.periods),
            normal=path.reference_normal(task.periods),
        )
