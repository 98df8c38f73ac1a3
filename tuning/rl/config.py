"""Hyperparameters of the RL tuner: one YAML file per algorithm, keyed by environment id, in the
layout of the RL Baselines3 Zoo (``hyperparams/ppo.yml``, ``hyperparams/sac.yml``).

Keys the zoo reads are read here the same way: ``n_envs``, ``n_timesteps``, ``policy``,
``normalize`` (``true`` or a dict as a string, e.g. ``"{'norm_obs': True, 'norm_reward':
False}"``) and ``policy_kwargs`` (a ``dict(...)`` string, evaluated with only ``dict`` and
``torch.nn`` as ``nn`` in scope); every other key is an argument of the algorithm's constructor.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ALGOS = ("ppo", "sac")
HYPERPARAMS_DIR = Path(__file__).parent / "hyperparams"
ENV_IDS = {"iteration": "stage_env/FlexureStage-v5", "run": "stage_env/FlexureStageRun-v5"}
#: zoo keys that are not constructor arguments and that this trainer does not support
UNSUPPORTED = ("env_wrapper", "frame_stack", "callback", "vec_env_wrapper", "n_eval_envs")


@dataclass(frozen=True)
class RLConfig:
    """The parsed entry of one (algorithm, environment id)."""

    algo: str
    env_id: str
    n_envs: int
    n_timesteps: int
    policy: str
    normalize: dict[str, Any] | None
    policy_kwargs: dict[str, Any]
    algo_kwargs: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    #: ``policy_kwargs`` as written in the YAML (re-evaluated when a saved policy is loaded)
    policy_kwargs_text: str = "dict()"


def eval_dict(text: str, what: str) -> dict[str, Any]:
    import torch.nn as nn

    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise ValueError(f"{what}: not a Python expression: {text!r}") from exc
    for node in ast.walk(tree):  # only literals, dict(...) calls and nn.<name> attributes
        if isinstance(node, ast.Call) and not (isinstance(node.func, ast.Name) and node.func.id == "dict"):
            raise ValueError(f"{what}: only dict(...) calls are allowed, got {text!r}")
        if isinstance(node, ast.Attribute) and not (isinstance(node.value, ast.Name)
                                                    and node.value.id == "nn"):
            raise ValueError(f"{what}: only nn.<name> attributes are allowed, got {text!r}")
        if isinstance(node, ast.Name) and node.id not in ("dict", "nn", "True", "False", "None"):
            raise ValueError(f"{what}: unknown name {node.id!r} in {text!r}")
    value = eval(compile(tree, what, "eval"), {"__builtins__": {}}, {"dict": dict, "nn": nn})
    if not isinstance(value, dict):
        raise ValueError(f"{what}: expected a dict, got {text!r}")
    return value


def load_config(algo: str, episode: str = "iteration", path: str | Path | None = None) -> RLConfig:
    """The hyperparameters of ``algo`` for the environment of ``episode`` (``"iteration"``:
    ``FlexureStage-v5``, ``"run"``: ``FlexureStageRun-v5``) from ``path`` (default: the
    package's ``hyperparams/<algo>.yml``)."""
    import yaml

    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
    env_id = ENV_IDS[episode]
    p = Path(path) if path is not None else HYPERPARAMS_DIR / f"{algo}.yml"
    if not p.is_file():
        raise ValueError(f"hyperparameter file {str(p)!r} does not exist")
    try:
        doc = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"hyperparameter file {str(p)!r} is not valid YAML: {exc}") from None
    if not isinstance(doc, dict) or env_id not in doc:
        raise ValueError(f"hyperparameter file {str(p)!r} has no entry for {env_id!r}")
    entry = dict(doc[env_id])
    bad = [k for k in UNSUPPORTED if k in entry]
    if bad:
        raise ValueError(f"{p.name}: keys {bad} are not supported by stage-ilc's trainer")
    n_envs = int(entry.pop("n_envs", 1))
    n_timesteps = int(float(entry.pop("n_timesteps", 100_000)))
    policy = str(entry.pop("policy", "MlpPolicy"))
    norm = entry.pop("normalize", False)
    if isinstance(norm, str):
        norm = eval_dict(norm, f"{p.name}: normalize")
    normalize = ({} if norm is True else norm) if norm else None
    pk = entry.pop("policy_kwargs", "dict()")
    if not isinstance(pk, str):
        raise ValueError(f"{p.name}: policy_kwargs must be a string such as \"dict(net_arch=[64, 64])\"")
    policy_kwargs = eval_dict(pk, f"{p.name}: policy_kwargs")
    if n_envs < 1 or n_timesteps < 1:
        raise ValueError(f"{p.name}: n_envs and n_timesteps must be >= 1")
    return RLConfig(algo, env_id, n_envs, n_timesteps, policy, normalize, policy_kwargs, entry, str(p), pk)
