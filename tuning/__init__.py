"""Tuners of the learning gains, all behind one interface (``tuning.base.Tuner``).

``get_tuner(name).tune(task, scheme, budget, seed)`` returns a ``GainSet`` whose ``tuning``
record says how it was obtained. Methods: ``default``, ``random``, ``cvxpy``, ``casadi``,
``optuna`` (the black-box baseline), ``rl`` (a stable-baselines3 agent, ``tuning.rl``).
"""

from __future__ import annotations

from .base import Tuner, UncertifiedError, certify, nominal_task

#: method name -> "module:Class" (imported on use, so that optional dependencies stay optional)
METHODS = {
    "default": "tuning.default:DefaultTuner",
    "random": "tuning.random_search:RandomSearchTuner",
    "cvxpy": "tuning.cvxpy_tuner:CvxpyTuner",
    "casadi": "tuning.casadi_tuner:CasadiTuner",
    "optuna": "tuning.blackbox:OptunaTuner",
    "rl": "tuning.rl.tuner:RLTuner",
}


def get_tuner(method: str, **kwargs) -> Tuner:
    """The tuner registered as ``method``."""
    import importlib

    if method not in METHODS:
        raise ValueError(f"unknown tuning method {method!r}; choose one of {', '.join(METHODS)}")
    mod, cls = METHODS[method].split(":")
    try:
        module = importlib.import_module(mod)
    except ImportError as exc:
        extra = "rl" if method == "rl" else "tune"
        raise ValueError(f"method {method!r} needs an optional dependency that is missing "
                         f"({exc.name}); pip install 'stage-ilc[{extra}]'") from None
    return getattr(module, cls)(**kwargs)


__all__ = ["METHODS", "Tuner", "UncertifiedError", "certify", "get_tuner", "nominal_task"]
