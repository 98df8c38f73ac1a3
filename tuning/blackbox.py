"""``optuna``: the black-box baseline, Optuna's TPE sampler over the same gain box as ``random``.

Same objective (the task's score over a 200-iteration learning run on the nominal model, one
tuning seed, within the robust condition), same budget of simulated trials, same certificate
rule as every tuner; the sampler is seeded with the tuner's seed, so a run is reproducible.
"""

from __future__ import annotations

import numpy as np

from stage_env.design import default_params
from stage_env.gains import GainSet
from stage_env.params import action_dim
from stage_env.simulate import Simulator

from .base import (
    Budget,
    BudgetExhausted,
    Objective,
    Tuner,
    best_certified,
    gains_to_search,
    search_to_gains,
)
from .random_search import TUNING_SEED_BASE

#: trials of the study (scored or not) per scored candidate the budget allows, at most: TPE
#: learns where the robust condition holds, and this ends a study that does not
MAX_TRIALS_PER_CANDIDATE = 50


class OptunaTuner(Tuner):
    """Optuna TPE over the search box ``[-1, 1]^(d + 1)`` (``tuning.base.search_to_gains``), the
    task's default gains enqueued as the first trial; a point that breaks the robust condition
    is given a value of 1e9 um (TPE learns to avoid it) at no cost in the budget."""

    name = "optuna"
    tunes_weights = True
    #: 100 scored candidates of 201 trials, as ``random``
    default_budget = 20_100

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        obj = Objective(sim, scheme, budget, seeds=[TUNING_SEED_BASE + seed])
        names = [f"z{j}" for j in range(action_dim(scheme))]
        study = optuna.create_study(direction="minimize",
                                    sampler=optuna.samplers.TPESampler(seed=seed))
        default = gains_to_search(default_params(sim.model.task, scheme), scheme, sim.model)
        study.enqueue_trial({n: float(v) for n, v in zip(names, default, strict=True)})

        def objective(trial) -> float:
            z = np.array([trial.suggest_float(n, -1.0, 1.0) for n in names])
            try:
                value = obj(search_to_gains(z, scheme, sim.model))
            except BudgetExhausted:
                trial.study.stop()
                raise optuna.TrialPruned() from None
            return 1e9 if np.isinf(value) else value

        per = (obj.iterations + 1) * len(obj.seeds)
        study.optimize(objective, n_trials=MAX_TRIALS_PER_CANDIDATE * max(1, budget.trials // per),
                       catch=())
        gains, extra = best_certified(sim.model, scheme, obj.ranked(), rule=self.rule)
        extra.update(candidates=len(obj.evaluations), rejected=obj.rejected)
        return gains, extra
