"""``default``: the task's default gains for the scheme (what ``stage-ilc evaluate`` uses)."""

from __future__ import annotations

from stage_env.design import default_params
from stage_env.gains import GainSet
from stage_env.simulate import Simulator

from .base import Budget, Tuner


class DefaultTuner(Tuner):
    """Returns the task's default gain set for the scheme; spends no trials."""

    name = "default"
    tunes_weights = True
    scores_runs = False
    default_budget = 1

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        return default_params(sim.model.task, scheme), {}
