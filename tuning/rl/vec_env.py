"""A stable-baselines3 ``VecEnv`` over the native batched environment.

``StageVecEnv`` exposes ``stage_env``'s ``FlexureStageVectorEnv`` (all runs of the batch in one
engine call per step) with SB3's vector API: ``step_wait`` returns ``(obs, rewards, dones,
infos)`` with one info dict per environment, ``infos[i]["terminal_observation"]`` when episode i
ended (every step of ``FlexureStage-v5``) and ``"TimeLimit.truncated"`` when it was cut by
``iterations_per_run`` (``FlexureStageRun-v5``). The native env resets finished episodes in the
same step, which is SB3's convention too. Sub-environment i is seeded with ``seed + i``.

It also counts the simulated trials (agent trials, baseline trials and the PI-only first trial
of every run) in ``trials``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from stage_env.envs.vector import FlexureStageRunVectorEnv, FlexureStageVectorEnv

#: info entries copied into SB3's per-environment info dicts
INFO_KEYS = ("contour_rms_um", "contour_max_um", "contour_rms_measured_um", "score_um",
             "baseline_contour_rms_um", "baseline_score_um", "noise_floor_um", "iteration",
             "diverged", "saturated", "action_clipped")


class StageVecEnv(VecEnv):
    """SB3 ``VecEnv`` of ``num_envs`` runs of ``stage_env/FlexureStage-v5`` (``episode="iteration"``)
    or ``FlexureStageRun-v5`` (``episode="run"``); ``env_kwargs`` go to the environment
    (``task``, ``scheme``, ``iterations_per_run``, ``reward``, noise overrides).

    ``plants``: a list of truth-plant overrides (TOML ``[truth]`` dicts); the runs are split
    evenly over them (run i on plant ``i * len(plants) // num_envs``), one native batched
    environment per plant. Default: one plant, the task's truth (``env_kwargs["truth"]``).

    ``safe_actions``: map every action onto the robust set (``tuning.rl.shield.RobustActionMap``,
    the robust condition on the task's nominal model) before it reaches the environments;
    ``map_fraction`` sums the fraction of each action's offset from the defaults that was applied
    and ``mapped`` counts the actions the map changed. ``shield``: pass every action (after the
    map) through ``tuning.rl.shield.Shield``; ``shielded`` counts the actions it moved.
    """

    def __init__(self, num_envs: int, episode: str = "iteration", plants: list[dict] | None = None,
                 shield: bool = False, safe_actions: bool = False, **env_kwargs: Any) -> None:
        if episode not in ("iteration", "run"):
            raise ValueError(f"episode must be 'iteration' or 'run', got {episode!r}")
        cls = FlexureStageVectorEnv if episode == "iteration" else FlexureStageRunVectorEnv
        plants = [env_kwargs.pop("truth", None)] if not plants else list(plants)
        if len(plants) > num_envs:
            raise ValueError(f"{len(plants)} plants need at least as many environments, got {num_envs}")
        owner = np.arange(num_envs) * len(plants) // num_envs
        self.slices = [slice(int(np.searchsorted(owner, j)), int(np.searchsorted(owner, j, "right")))
                       for j in range(len(plants))]
        self.venvs = [cls(num_envs=s.stop - s.start, truth=t, **env_kwargs)
                      for s, t in zip(self.slices, plants, strict=True)]
        first = self.venvs[0]
        super().__init__(num_envs, first.single_observation_space, first.single_action_space)
        self._actions: np.ndarray | None = None
        self.trials = 0
        self.shielded = 0
        self.mapped = 0
        self.map_fraction = 0.0
        self.actions_taken = 0
        #: the training's evaluation points and the selected one (``tuning.rl.train.train``)
        self.curve: list[dict] = []
        self.best: dict | None = None
        self.shield = self.robust_map = None
        if shield or safe_actions:
            from stage_env.tasks import load_task

            from .shield import RobustActionMap, Shield

            sh = Shield(load_task(env_kwargs["task"]), first.scheme)
            self.shield = sh if shield else None
            self.robust_map = RobustActionMap(sh) if safe_actions else None

    @property
    def venv(self):
        """The first native environment (they share spaces, task and gains map)."""
        return self.venvs[0]

    # --- SB3 VecEnv API --------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        seeded = any(s is not None for s in self._seeds)
        obs = np.empty((self.num_envs,) + self.observation_space.shape, dtype=np.float32)
        for sl, v in zip(self.slices, self.venvs, strict=True):
            o, info = v.reset(seed=list(self._seeds[sl]) if seeded else None)
            obs[sl] = o
            self.trials += int(np.sum(info["new_run"]))
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        self.actions_taken += self.num_envs
        if self.robust_map is not None:
            self._actions, s = self.robust_map(self._actions)
            self.mapped += int(np.sum(s < 1.0))
            self.map_fraction += float(np.sum(s))
        if self.shield is not None:
            self._actions, kept = self.shield(self._actions)
            self.shielded += int(np.sum(kept < 1.0))

    def step_wait(self):
        obs = np.empty((self.num_envs,) + self.observation_space.shape, dtype=np.float32)
        rewards = np.empty(self.num_envs, dtype=np.float32)
        dones = np.empty(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = []
        for sl, v in zip(self.slices, self.venvs, strict=True):
            o, r, terminated, truncated, info = v.step(self._actions[sl])
            obs[sl], rewards[sl] = o, r
            done = terminated | truncated
            dones[sl] = done
            src = info.get("final_info", info)
            self.trials += 2 * v.num_envs + int(np.sum(info.get("new_run", 0)))
            cols = {k: src[k].tolist() for k in INFO_KEYS}
            for i in range(v.num_envs):
                d = {k: cols[k][i] for k in INFO_KEYS}
                if done[i]:
                    d["terminal_observation"] = info["final_obs"][i]
                    d["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                infos.append(d)
        return obs, rewards, dones, infos

    def close(self) -> None:
        for v in self.venvs:
            v.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self.venvs[self._owner(i)], attr_name) for i in self._idx(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError("StageVecEnv attributes are fixed at construction")

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list[Any]:
        return [getattr(self.venvs[self._owner(i)], method_name)(*args, **kwargs)
                for i in self._idx(indices)]

    def _owner(self, i: int) -> int:
        return next(j for j, s in enumerate(self.slices) if s.start <= i < s.stop)

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._idx(indices))

    def _idx(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)
