"""``optuna``: the black-box baseline, Optuna's TPE sampler over the same gain box as ``random``.

Same objective (a 30-iteration learning run on the nominal model, one tuning seed), same budget of
simulated trials, same certificate rule as every tuner; the sampler is seeded with the tuner's
seed, so a run is reproducible.
"""

from __future__ import annotations

import numpy as np

from stage_env.envs.engine import (
    ACTION_NAMES,
    action_dim,
    actions_to_array,
    array_to_gains,
    gains_to_action_vector,
)
from stage_env.gains import GainSet
from stage_env.simulate import Simulator

from .base import Budget, BudgetExhausted, Objective, Tuner, best_certified
from .random_search import TUNING_SEED_BASE


class OptunaTuner(Tuner):
    """Optuna TPE over the action box ``[-1, 1]^d`` (log-scaled gains), the task's default gains
    enqueued as the first trial."""

    name = "optuna"

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        obj = Objective(sim, scheme, budget, seeds=[TUNING_SEED_BASE + seed])
        d = action_dim(scheme)
        q_order = sim.task.gains_for(scheme).q_order
        ki = sim.task.gains_for(scheme).ki  # not searched: the task's integral gains
        names = ACTION_NAMES[:d]
        study = optuna.create_study(direction="minimize",
                                    sampler=optuna.samplers.TPESampler(seed=seed))
        default = gains_to_action_vector(sim.task.gains_for(scheme), scheme)
        study.enqueue_trial({n: float(v) for n, v in zip(names, default, strict=True)})

        def objective(trial) -> float:
            a = np.array([[trial.suggest_float(n, -1.0, 1.0) for n in names]])
            try:
                return obj(array_to_gains(actions_to_array(a, ki)[0], scheme, q_order))
            except BudgetExhausted:
                trial.study.stop()
                raise optuna.TrialPruned() from None

        study.optimize(objective, n_trials=budget.trials, catch=())
        gains, extra = best_certified(sim, scheme, obj.ranked(), rule=self.rule)
        extra["candidates"] = len(obj.evaluations)
        return gains, extra
