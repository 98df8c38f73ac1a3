"""Learning runs of a task: a task (name or value), a scheme, its default parameters.

``learning_run`` is the one-call entry point: it resolves the task and, when no gains are
given, the scheme's defaults (``design.default_params``), and runs a ``simulate.LearningRun``.
"""

from __future__ import annotations

from .design import default_params
from .gains import GainSet, NormOptimalWeights
from .simulate import LearningRun, RunHistory, Simulator
from .tasks import Task


def learning_run(
    task: Task | str,
    scheme: str,
    gains: GainSet | NormOptimalWeights | None = None,
    iterations: int = 30,
    seeds=(0,),
    contour: str = "exact",
    sim: Simulator | None = None,
    progress: bool = False,
) -> RunHistory:
    """Run ``iterations`` learning iterations of ``scheme`` on ``task`` for each seed.

    Parameters
    ----------
    task : Task or str
    scheme : {"pi", "ilc", "ilc+ccilc", "ilc+nlccilc", "noilc", "ccnoilc"}
    gains : GainSet or NormOptimalWeights, optional
        Default: the task's default gains (the norm-optimal schemes: weights) for the scheme
        (``design.default_params``).
    iterations : int
        Learning updates after the PI-only first trial (default 30).
    seeds : sequence of int
        One run per seed; run i's noise at iteration j is the same for every scheme and gain
        set (common random numbers).
    contour : {"exact", "linear"}
        Contour error used by the learning law (metrics always use the exact one).
    sim : Simulator, optional
        A simulator of ``task`` to reuse (its task is then the one run).
    """
    sim = sim or Simulator(task)
    gains = gains or default_params(sim.task, scheme)
    return LearningRun(sim, scheme, seeds, contour).history(gains, iterations, progress)
