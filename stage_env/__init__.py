"""stage_env: a two-axis piezo flexure stage with ILC / CCILC, its lifted analysis, and Gymnasium
environments.

Importing the package registers the environments ``stage_env/FlexureStage-v5`` and
``stage_env/FlexureStageRun-v5`` (and the aliases ``FlexureStage-v5``, ``FlexureStageRun-v5``
used by ``gymnasium.make("stage_env:FlexureStage-v5")``). The environment modules themselves are
imported only when an environment is made.
"""

from __future__ import annotations

__version__ = "0.1.0"


def _register() -> None:
    from gymnasium.envs.registration import register, registry

    envs = {
        "FlexureStage-v5": ("FlexureStageEnv", "FlexureStageVectorEnv"),
        "FlexureStageRun-v5": ("FlexureStageRunEnv", "FlexureStageRunVectorEnv"),
    }
    for name, (cls, vec) in envs.items():
        for env_id in (f"stage_env/{name}", name):
            if env_id in registry:
                continue
            register(
                id=env_id,
                entry_point=f"stage_env.envs:{cls}",
                vector_entry_point=f"stage_env.envs:{vec}",
            )


try:  # gymnasium is a core dependency; stay importable without it for the bare simulator
    _register()
except ImportError:  # pragma: no cover
    pass
