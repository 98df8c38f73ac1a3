"""``stage_env/FlexureStageRun-v5``: one episode is one learning run."""

from __future__ import annotations

from typing import Any

from .flexure_stage import FlexureStageEnv


class FlexureStageRunEnv(FlexureStageEnv):
    """
    ## Description

    The dynamics of ``stage_env/FlexureStage-v5`` (see its documentation: the stage, the
    learning laws, the spaces, the reward against the baseline and the info keys are the
    same), with **one episode = one learning run** and **one step = one learning iteration**,
    for research on credit assignment across iterations.

    ## Action Space

    As ``FlexureStage-v5``: ``Box(-1, 1, (d,), float32)``, the learning gains of this
    iteration.

    ## Observation Space

    As ``FlexureStage-v5``: ``Box(-10, 10, (13 + d,), float32)``.

    ## Rewards

    As ``FlexureStage-v5``, per iteration: by default ``log(baseline score / agent score)`` at
    the same iteration (``stage_env.score``'s per-trial score), so the return of a run is the
    sum over its iterations.

    ## Starting State

    Every ``reset`` starts a new run (noise seed drawn from ``self.np_random``) and returns the
    observation of its PI-only first trial.

    ## Episode End

    ``terminated=True`` when the run diverges (tracking error above 100 um or voltage above
    1e4 V; ``info["diverged"]``); ``truncated=True`` after ``iterations_per_run`` steps
    (default 30).

    ## Arguments

    As ``FlexureStage-v5``: ``task``, ``scheme``, ``iterations_per_run``, ``reward``,
    ``render_mode``, ``measurement_std_um``, ``disturbance_std_v``, ``truth``, ``baseline``.

    ## Version History

    * v4: the spaces of ``FlexureStage-v5`` (``ki`` is an action; the observation adds the
      error against the previous trial's and the run's least).
    * v3: the redesigned default gains of ``FlexureStage-v3`` (kd up to 24 x the feedback's kp).
    * v2: the dynamics of ``FlexureStage-v2`` (Q extends the trial's end by the path's period;
      the redesigned default gains).
    * v1: the reward and ``info`` of ``FlexureStage-v1`` (the score against the baseline's).
    * v0: Initial version.
    """

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        options["new_run"] = True
        obs, info = super().reset(seed=seed, options=options)
        self._ended = False
        return obs, info

    def step(self, action):
        if getattr(self, "_ended", False):
            raise RuntimeError("the run has ended (terminated or truncated); call reset()")
        res, clipped = self._advance(action)
        terminated = bool(res.diverged[0])
        truncated = not terminated and int(res.iteration[0]) >= self.iterations_per_run
        self._ended = terminated or truncated
        info = self._info(res, action_clipped=clipped)
        return res.obs[0].copy(), float(res.reward[0]), terminated, truncated, info
