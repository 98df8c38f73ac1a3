"""``random``: random search over the documented gain ranges (the environments' action map)."""

from __future__ import annotations

import numpy as np

from stage_env.design import default_params
from stage_env.gains import GainSet
from stage_env.params import action_dim
from stage_env.simulate import Simulator

from .base import Budget, BudgetExhausted, Objective, Tuner, best_certified, search_to_gains

#: Seeds of the tuners' own evaluation runs start here (the leaderboard evaluates on seeds
#: below it, which no tuner sees).
TUNING_SEED_BASE = 10_000


#: consecutive draws that break the robust condition after which the search stops
MAX_REJECTIONS = 10_000


class RandomSearchTuner(Tuner):
    """Uniform samples of the search box ``[-1, 1]^(d + 1)`` (``tuning.base.search_to_gains``:
    the environments' log-scaled gains and the integral gain); draws that break the robust
    condition are skipped at no cost, the others scored (``tuning.base.Objective``: the task's
    score over 200 iterations on the nominal model, one noise seed common to all candidates);
    the task's default gains are the first candidate. Stops when the budget of simulated trials
    is spent; returns the best certified candidate."""

    name = "random"
    tunes_weights = True
    #: 100 scored candidates of 201 trials (a 200-iteration run)
    default_budget = 20_100

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        rng = np.random.default_rng(seed)
        obj = Objective(sim, scheme, budget, seeds=[TUNING_SEED_BASE + seed])
        d = action_dim(scheme)
        candidate = default_params(sim.model.task, scheme)
        misses = 0
        try:
            while misses < MAX_REJECTIONS:
                misses = misses + 1 if np.isinf(obj(candidate)) else 0
                candidate = search_to_gains(rng.uniform(-1.0, 1.0, d), scheme, sim.model)
        except BudgetExhausted:
            pass
        gains, extra = best_certified(sim.model, scheme, obj.ranked(), rule=self.rule)
        extra.update(candidates=len(obj.evaluations), rejected=obj.rejected)
        return gains, extra
