"""Gymnasium environments of the flexure stage (registered on ``import stage_env``).

- ``stage_env/FlexureStage-v5`` (alias ``FlexureStage-v5``, so ``gymnasium.make(
  "stage_env:FlexureStage-v5")`` works without a prior import): one episode = one learning
  iteration (``FlexureStageEnv``).
- ``stage_env/FlexureStageRun-v5`` (alias ``FlexureStageRun-v5``): one episode = one learning
  run, one step = one learning iteration (``FlexureStageRunEnv``).

Both have a native vector entry point (``FlexureStageVectorEnv``,
``FlexureStageRunVectorEnv``) for ``gymnasium.make_vec(..., vectorization_mode=
"vector_entry_point")``.
"""

from .flexure_stage import FlexureStageEnv
from .flexure_stage_run import FlexureStageRunEnv
from .vector import FlexureStageRunVectorEnv, FlexureStageVectorEnv

__all__ = ["FlexureStageEnv", "FlexureStageRunEnv", "FlexureStageVectorEnv", "FlexureStageRunVectorEnv"]
