"""Native vector environments: all runs of the batch in one engine call per step.

``gymnasium.make_vec("stage_env/FlexureStage-v5", num_envs=64,
vectorization_mode="vector_entry_point", task=...)`` returns a ``FlexureStageVectorEnv``
(``FlexureStageRun-v5``: a ``FlexureStageRunVectorEnv``). Sub-environment i behaves exactly as a
single environment reset with seed ``seed + i`` (same numbers, same order), and resets itself in
the same step where its episode ends (``AutoresetMode.SAME_STEP``): the step's own observation and
info are then in ``infos["final_obs"]`` and ``infos["final_info"]``, as Gymnasium's
``SyncVectorEnv`` does in that mode.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..gains import WEIGHT_KEYS, GainSet
from ..params import GAIN_COLUMNS, action_dim
from ..registry import get_scheme
from .batch import OBS_CLIP, EnvBatch, StepResult, check_actions, make_task


class FlexureStageVectorEnv(VectorEnv):
    """``num_envs`` independent ``FlexureStage-v5`` environments, batched (see the module
    docstring and ``FlexureStageEnv`` for the contract). ``render_mode`` must be ``None``."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}
    _episode_is_run = False

    def __init__(
        self,
        num_envs: int = 1,
        task: str = "circle-200hz",
        scheme: str = "ilc+nlccilc",
        iterations_per_run: int = 30,
        reward: str = "baseline",
        render_mode: str | None = None,
        measurement_std_um: float | None = None,
        disturbance_std_v: float | None = None,
        truth: dict | None = None,
        baseline: str = "ilc",
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a whole number >= 1, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError("the native vector environment does not render; use render_mode=None")
        d = action_dim(scheme)
        self.num_envs = num_envs
        self.render_mode = None
        self.scheme = scheme
        self.iterations_per_run = iterations_per_run
        self.engine = EnvBatch(
            make_task(task, measurement_std_um, disturbance_std_v, truth), scheme, num_envs,
            iterations_per_run, reward, baseline=baseline,
        )
        self.single_action_space = spaces.Box(-1.0, 1.0, (d,), dtype=np.float32)
        self.single_observation_space = spaces.Box(
            -OBS_CLIP, OBS_CLIP, (self.engine.obs_dim,), dtype=np.float32
        )
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.baseline_gains: GainSet = self.engine.baseline_gains
        self._rngs: list[np.random.Generator] | None = None
        self._need_new_run = np.ones(num_envs, dtype=bool)
        self._gain_names = WEIGHT_KEYS if get_scheme(scheme).norm_optimal else GAIN_COLUMNS
        self._gains = np.zeros((num_envs, len(self._gain_names)))
        self._all = np.arange(num_envs)
        self._noise_floor = np.full(num_envs, self.engine.noise_floor_um)

    def action_to_gains(self, action) -> GainSet:
        """As ``FlexureStageEnv.action_to_gains``."""
        a, _ = check_actions(action, 1, self.single_action_space.shape[0])
        return self.engine.action_to_gains(a[0])

    def gains_to_action(self, gains: GainSet) -> np.ndarray:
        """As ``FlexureStageEnv.gains_to_action``."""
        return self.engine.gains_to_action(gains)

    # --- API -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        options = options or {}
        unknown = set(options) - {"new_run"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; the only one is 'new_run'")
        if seed is not None or self._rngs is None:
            seeds = (
                [seed + i for i in range(self.num_envs)] if isinstance(seed, int)
                else list(seed) if seed is not None else [None] * self.num_envs
            )
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} environments")
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
            new = np.ones(self.num_envs, dtype=bool)
        else:
            new = self._need_new_run | bool(options.get("new_run")) | self._episode_is_run
        res = self._start(np.flatnonzero(new)) if new.any() else self.engine.last
        info = self._infos(res, np.zeros(self.num_envs, dtype=bool))
        info["new_run"] = new.copy()
        info["_new_run"] = np.ones(self.num_envs, dtype=bool)
        info["_gains"] = ~new
        return res.obs.copy(), info

    def step(self, actions):
        if self._rngs is None:
            raise RuntimeError("call reset() before step()")
        a, clipped = check_actions(actions, self.num_envs, self.single_action_space.shape[0])
        self._gains = self.engine.rows(a)
        res = self.engine.step(self._all, a, self._gains)
        obs = res.obs.copy()
        rewards = res.reward.copy()
        diverged = res.diverged.copy()
        full = res.iteration >= self.iterations_per_run
        if self._episode_is_run:
            terminated = diverged
            truncated = full & ~diverged
        else:
            terminated = np.ones(self.num_envs, dtype=bool)
            truncated = np.zeros(self.num_envs, dtype=bool)
        step_info = self._infos(res, clipped)
        restart = diverged | full
        self._need_new_run = restart.copy()
        done = terminated | truncated
        if not done.any():
            return obs, rewards, terminated, truncated, step_info
        # SAME_STEP autoreset of the finished episodes
        if restart.any():
            res = self._start(np.flatnonzero(restart))
            infos = self._infos(res, np.zeros(self.num_envs, dtype=bool))
        else:  # the next episodes start from this step's result: its info, with no clipping
            infos = dict(step_info, action_clipped=np.zeros(self.num_envs, dtype=bool))
        infos["_gains"] = ~restart
        infos["new_run"] = restart.copy()
        infos["_new_run"] = done.copy()
        final_obs = np.empty(self.num_envs, dtype=object)
        if done.all():  # FlexureStage-v5: every step (rows of obs, as SyncVectorEnv's arrays)
            final_obs[:] = list(obs)
            new_obs = res.obs.copy()
        else:
            for i in np.flatnonzero(done):
                final_obs[i] = obs[i]
            new_obs = obs.copy()
            new_obs[done] = res.obs[done]
        infos["final_obs"] = final_obs
        infos["_final_obs"] = done.copy()
        infos["final_info"] = step_info
        infos["_final_info"] = done.copy()
        return new_obs, rewards, terminated, truncated, infos

    # --- helpers -------------------------------------------------------------------------------
    def _start(self, idx: np.ndarray) -> StepResult:
        seeds = np.array([int(self._rngs[i].integers(2**31 - 1)) for i in idx])
        self._need_new_run[idx] = False
        return self.engine.start(idx, seeds)

    def _infos(self, res: StepResult, clipped: np.ndarray) -> dict:
        eng = self.engine
        R = self.num_envs
        info = {
            "gains": dict(zip(self._gain_names, self._gains.T.copy(), strict=True)),
            "contour_rms_um": res.contour_rms_um.copy(),
            "contour_max_um": res.contour_max_um.copy(),
            "contour_rms_measured_um": res.contour_rms_measured_um.copy(),
            "tracking_rms_um": res.tracking_rms_um.copy(),
            "score_um": res.score_um.copy(),
            "baseline_contour_rms_um": res.baseline_contour_rms_um.copy(),
            "baseline_score_um": res.baseline_score_um.copy(),
            "noise_floor_um": self._noise_floor.copy(),
            "iteration": res.iteration.copy(),
            "run_seed": eng.seeds.copy(),
            "saturated": res.saturated.copy(),
            "diverged": res.diverged.copy(),
            "action_clipped": np.asarray(clipped, dtype=bool).copy(),
        }
        mask = np.ones(R, dtype=bool)
        info.update({"_" + k: mask for k in info})
        return info


class FlexureStageRunVectorEnv(FlexureStageVectorEnv):
    """``num_envs`` independent ``FlexureStageRun-v5`` environments, batched: every reset of a
    sub-environment starts a new run; a finished run (diverged or ``iterations_per_run`` steps)
    restarts in the same step."""

    _episode_is_run = True
