"""``random``: random search over the documented gain ranges (the environments' action map)."""

from __future__ import annotations

import numpy as np

from stage_env.envs.engine import action_dim, actions_to_array, array_to_gains
from stage_env.gains import GainSet
from stage_env.simulate import Simulator

from .base import Budget, BudgetExhausted, Objective, Tuner, best_certified

#: Seeds of the tuners' own evaluation runs start here (the leaderboard evaluates on seeds
#: below it, which no tuner sees).
TUNING_SEED_BASE = 10_000


class RandomSearchTuner(Tuner):
    """Uniform samples of the action box ``[-1, 1]^d`` (log-scaled gains, see
    ``stage_env.envs.engine``), each scored by a learning run of ``EVAL_ITERATIONS`` iterations
    on the nominal model (one noise seed per candidate, common to all candidates); the task's
    default gains are the first candidate. Stops when the budget of simulated trials is spent;
    returns the best certified candidate."""

    name = "random"

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        rng = np.random.default_rng(seed)
        obj = Objective(sim, scheme, budget, seeds=[TUNING_SEED_BASE + seed])
        q_order = sim.task.gains_for(scheme).q_order
        d = action_dim(scheme)
        candidate = sim.task.gains_for(scheme)
        ki = candidate.ki  # not searched: the task's integral gains
        try:
            while True:
                obj(candidate)
                a = rng.uniform(-1.0, 1.0, (1, d))
                candidate = array_to_gains(actions_to_array(a, ki)[0], scheme, q_order)
        except BudgetExhausted:
            pass
        gains, extra = best_certified(sim, scheme, obj.ranked(), rule=self.rule)
        extra["candidates"] = len(obj.evaluations)
        return gains, extra
