"""``rl``: the RL tuner behind the common ``Tuner`` interface.

``RLTuner(out=DIR, algo="ppo").tune(task, scheme, budget=timesteps, seed=s)`` trains an agent
(``tuning.rl.train``) on the task's nominal model, writes the policy directory ``DIR``
(``tuning.rl.policy``), runs the deterministic policy in the loop on the nominal model (tuning
seed ``10000 + s``, never an evaluation seed) to read off its **gain schedule** (one gain set per
iteration), and returns the schedule's final entry as the **static gain set**, certified like
every tuner's (if the final entry is not certified, the warm start, i.e. the task's default
gains, with a note; if neither is, ``UncertifiedError``).

Budget: for ``rl`` the budget is the number of training steps (agent trials); each step also
simulates the baseline's trial, and each run its PI-only first trial, so ``trials_used``
(counted) is about 2.07 times the steps.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from stage_env.atomic import atomic_write_json
from stage_env.design import default_params
from stage_env.envs.batch import OBS_BASE
from stage_env.gains import GainSet
from stage_env.params import action_dim, action_names
from stage_env.simulate import Simulator

from ..base import Budget, Tuner, UncertifiedError, certify
from ..random_search import TUNING_SEED_BASE
from .config import load_config
from .policy import FORMAT, FORMAT_VERSION, load_policy, rollout, sha256
from .train import train


class RLTuner(Tuner):
    """Stable-baselines3 agent on ``stage_env/FlexureStage-v5`` (see the module docstring).

    Parameters
    ----------
    out : path, optional
        Policy directory (default: a new temporary directory, named in the record).
    algo : {"ppo", "sac"}
    resume : bool
        Continue from the last checkpoint in ``out``.
    n_envs, tensorboard, progress, hyperparams, max_minutes, checkpoint_every, n_plants
        See ``tuning.rl.train.train``.
    eval_every, curve_task
        The evaluation points on the nominal model that select the policy, and a learning
        curve on ``curve_task`` (a benchmark may pass the task with its truth plant; the
        training never reads it): ``tuning.rl.train.train``.
    """

    name = "rl"
    tunes_weights = True
    #: the budget is training steps (agent trials), not scored runs
    scores_runs = False

    def __init__(self, out: str | Path | None = None, algo: str = "ppo", resume: bool = False,
                 n_envs: int | None = None, tensorboard: str | Path | None = None,
                 progress: bool = False, hyperparams: str | Path | None = None,
                 max_minutes: float | None = None, checkpoint_every: int | None = None,
                 n_plants: int | None = None, eval_every: int | None = None,
                 curve_task=None) -> None:
        self.cfg = load_config(algo, "iteration", hyperparams)  # validates algo and the file
        self.default_budget = self.cfg.n_timesteps
        self.out = out
        self.algo = algo
        self.opts = {"resume": resume, "n_envs": n_envs, "tensorboard": tensorboard,
                     "progress": progress, "hyperparams": hyperparams, "max_minutes": max_minutes}
        if checkpoint_every is not None:
            self.opts["checkpoint_every"] = checkpoint_every
        if n_plants is not None:
            self.opts["n_plants"] = n_plants
        if eval_every is not None:
            self.opts["eval_every"] = eval_every
        if curve_task is not None:
            self.opts["curve_task"] = curve_task

    def _tune(self, sim: Simulator, scheme: str, budget: Budget, seed: int) -> tuple[GainSet, dict]:
        out = Path(self.out) if self.out is not None else Path(tempfile.mkdtemp(prefix="stage-rl-"))
        task = sim.model.task  # nominal: truth = nominal model
        rec = train(task, out, algo=self.algo, scheme=scheme, timesteps=budget.trials, seed=seed,
                    **self.opts)
        budget.used = rec["trials_simulated"]
        manifest = write_manifest(out, task.name, scheme, rec, self.cfg.policy_kwargs_text)
        pol = load_policy(out)
        ro = rollout(pol, task, [TUNING_SEED_BASE + seed])
        budget.used += (ro.gains.shape[0] * 2 + 1)
        q_order = default_params(task, scheme).q_order
        schedule = ro.schedule(0, scheme, q_order)
        # the schedule's final entry, else the warm start (the task's defaults): at most two
        # certificates (on long trials with rho near 1 each can take minutes)
        chosen, note = schedule[-1], ""
        cert = certify(sim.model, scheme, chosen, self.rule)
        if not cert["certified"]:
            note = ("the schedule's final entry is not certified (rho = "
                    f"{cert.get('rho')}); returned the warm start, the task's default gains")
            chosen = default_params(task, scheme)
            cert = certify(sim.model, scheme, chosen, self.rule)
            if not cert["certified"]:
                raise UncertifiedError("rl: neither the schedule's final entry nor the task's "
                                       "default gains are certified")
        manifest["schedule"] = [g.to_dict() for g in schedule]
        manifest["schedule_nominal_rms_um"] = ro.rms_um[:, 0].tolist()
        manifest["schedule_nominal_baseline_rms_um"] = ro.baseline_rms_um[:, 0].tolist()
        atomic_write_json(out / "policy.json", manifest)
        extra: dict[str, Any] = {
            "certificate": cert,
            "note": note,
            "algo": self.algo,
            "policy_dir": str(out),
            "timesteps": rec["timesteps"],
            "training": {k: v for k, v in rec.items() if k != "obs_norm"},
            "schedule": manifest["schedule"],
            "objective_um": float(ro.rms_um[-1, 0]),
        }
        return chosen, extra

    def tune(self, task, scheme: str = "ilc+nlccilc", budget: int | None = None, seed: int = 0,
             **certificate) -> GainSet:
        g = super().tune(task, scheme, budget, seed, **certificate)
        out = Path(g.tuning["policy_dir"])
        g.to_json(out / "gains.json")
        return g


def write_manifest(out: Path, task_name: str, scheme: str, rec: dict, policy_kwargs: str) -> dict:
    """``policy.json`` for the files in ``out`` (written atomically); returns the manifest."""
    files = {"policy": "policy.pth", "model": "model.zip"}
    if (out / "vecnormalize.pkl").is_file():
        files["vecnormalize"] = "vecnormalize.pkl"
    doc = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "algo": rec["algo"],
        "env_id": rec["env_id"],
        "task": task_name,
        "scheme": scheme,
        "iterations_per_run": rec["iterations_per_run"],
        "shield": bool(rec.get("shield", False)),
        "safe_actions": bool(rec.get("safe_actions", False)),
        "obs_dim": OBS_BASE + action_dim(scheme),
        "action_dim": action_dim(scheme),
        "action_names": list(action_names(scheme)),
        "policy_kwargs": policy_kwargs,
        "obs_norm": rec["obs_norm"],
        "files": files,
        "sha256": {k: sha256(out / v) for k, v in files.items()},
        "training": {k: v for k, v in rec.items() if k != "obs_norm"},
    }
    atomic_write_json(out / "policy.json", doc)
    return doc
