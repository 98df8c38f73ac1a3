"""A trained RL tuner's policy: the saved directory, its manifest, and running it in the loop.

A policy directory holds ``policy.json`` (the manifest, validated against ``MANIFEST_SCHEMA``
before anything else is read), ``policy.pth`` (the policy network's weights), ``model.zip`` and
``vecnormalize.pkl`` (stable-baselines3's files, to resume or continue training), and
``gains.json`` (the static gain set, certified, with the tuning record).

**Safety.** stable-baselines3's ``model.zip`` and ``vecnormalize.pkl`` contain pickles: loading
one from an untrusted source runs its code. ``load_policy`` never unpickles: it rebuilds the
network from the manifest and reads ``policy.pth`` with ``torch.load(weights_only=True)``, after
checking every file's SHA-256 against the manifest; the normalisation statistics are plain
numbers in the manifest (``model.zip`` and ``vecnormalize.pkl`` beside a policy are never
read: tests plant pickles there that would run code). Only ``train(resume=True)`` unpickles, and
only the checkpoint files of ``checkpoints/`` whose SHA-256 matches what the training wrote in
``checkpoints/latest.json`` (``train.check_checkpoint``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stage_env.envs.batch import OBS_ITERATION, EnvBatch, make_task
from stage_env.gains import WEIGHT_KEYS, GainSet, NormOptimalWeights
from stage_env.params import GAIN_ROW, row_to_params
from stage_env.registry import get_scheme, scheme_names
from stage_env.tasks import Task

from .config import ALGOS

FORMAT = "stage-ilc-rl-policy"
FORMAT_VERSION = 1

_num_list = {"type": "array", "items": {"type": "number"}}
MANIFEST_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["format", "version", "algo", "env_id", "task", "scheme", "iterations_per_run",
                 "obs_dim", "action_dim", "policy_kwargs", "obs_norm", "files", "sha256", "training"],
    "properties": {
        "format": {"const": FORMAT},
        "version": {"const": FORMAT_VERSION},
        "algo": {"enum": list(ALGOS)},
        "env_id": {"type": "string"},
        "task": {"type": "string"},
        "scheme": {"type": "string"},  # a learning scheme of the registry: validate_manifest
        "iterations_per_run": {"type": "integer", "minimum": 1},
        "shield": {"type": "boolean"},
        "safe_actions": {"type": "boolean"},
        "obs_dim": {"type": "integer", "minimum": 1},
        "action_dim": {"type": "integer", "minimum": 1},
        "policy_kwargs": {"type": "string"},
        "obs_norm": {
            "oneOf": [
                {"type": "null"},
                {"type": "object", "required": ["mean", "var", "clip_obs", "epsilon"],
                 "properties": {"mean": _num_list, "var": _num_list,
                                "clip_obs": {"type": "number", "exclusiveMinimum": 0},
                                "epsilon": {"type": "number", "minimum": 0}}},
            ]
        },
        "files": {"type": "object", "required": ["policy"],
                  "additionalProperties": {"type": "string", "pattern": r"^[A-Za-z0-9_.\-]+$"}},
        "sha256": {"type": "object", "additionalProperties": {"type": "string",
                                                              "pattern": "^[0-9a-f]{64}$"}},
        "schedule": {"type": "array", "items": {"type": "object"}},
        "training": {"type": "object"},
    },
}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def validate_manifest(doc: Any, where: str = "policy.json") -> dict:
    """Raise ``ValueError`` (one line) if ``doc`` does not follow ``MANIFEST_SCHEMA``."""
    import jsonschema

    try:
        jsonschema.validate(doc, MANIFEST_SCHEMA)
    except jsonschema.ValidationError as exc:
        path = "/".join(str(p) for p in exc.absolute_path) or "(top level)"
        raise ValueError(f"{where} is not a valid policy manifest: {path}: {exc.message}") from None
    learning = scheme_names("pd", "norm_optimal")
    if doc["scheme"] not in learning:
        raise ValueError(f"{where} is not a valid policy manifest: scheme: {doc['scheme']!r} is not "
                         f"one of {learning}")
    if doc["obs_norm"] is not None:
        for k in ("mean", "var"):
            if len(doc["obs_norm"][k]) != doc["obs_dim"]:
                raise ValueError(f"{where}: obs_norm.{k} has {len(doc['obs_norm'][k])} entries, "
                                 f"expected obs_dim = {doc['obs_dim']}")
    return doc


@dataclass
class Policy:
    """A loaded policy: ``act(obs)`` maps observations ``(R, obs_dim)`` to deterministic
    actions ``(R, action_dim)`` in [-1, 1]."""

    manifest: dict
    network: Any
    directory: Path

    @property
    def scheme(self) -> str:
        return self.manifest["scheme"]

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        n = self.manifest["obs_norm"]
        if n is None:
            return obs.astype(np.float32)
        z = (obs - np.asarray(n["mean"])) / np.sqrt(np.asarray(n["var"]) + n["epsilon"])
        return np.clip(z, -n["clip_obs"], n["clip_obs"]).astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        a, _ = self.network.predict(self.normalize(np.atleast_2d(obs)), deterministic=True)
        return np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)


def load_policy(directory: str | Path) -> Policy:
    """Load the policy saved in ``directory`` (see the module docstring for what is checked);
    raises ``ValueError`` with one line if the directory is missing, incomplete or corrupt."""
    import torch as th
    from gymnasium import spaces

    from .config import eval_dict

    d = Path(directory)
    mf = d / "policy.json"
    if not d.is_dir():
        raise ValueError(f"policy directory {str(d)!r} does not exist")
    if not mf.is_file():
        raise ValueError(f"{str(d)!r} has no policy.json: not a trained policy directory")
    try:
        doc = json.loads(mf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{str(mf)!r} is not valid JSON ({exc})") from None
    validate_manifest(doc, str(mf))
    for key, name in doc["files"].items():
        p = d / name
        if key == "policy" and not p.is_file():
            raise ValueError(f"{str(d)!r} is missing {name}")
        if p.is_file() and key in doc["sha256"] and sha256(p) != doc["sha256"][key]:
            raise ValueError(f"{str(p)!r} does not match the SHA-256 in policy.json (corrupt or changed)")
    obs_space = spaces.Box(-10.0, 10.0, (doc["obs_dim"],), dtype=np.float32)
    act_space = spaces.Box(-1.0, 1.0, (doc["action_dim"],), dtype=np.float32)
    kwargs = eval_dict(doc["policy_kwargs"], "policy.json: policy_kwargs")
    if doc["algo"] == "ppo":
        from stable_baselines3.common.policies import ActorCriticPolicy as Net
    else:
        from stable_baselines3.sac.policies import SACPolicy as Net
    net = Net(obs_space, act_space, lambda _: 0.0, **kwargs)
    try:
        state = th.load(d / doc["files"]["policy"], weights_only=True, map_location="cpu")
        net.load_state_dict(state)
    except Exception as exc:  # torch raises many kinds on a bad file
        raise ValueError(f"cannot load {doc['files']['policy']} in {str(d)!r}: "
                         f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    net.set_training_mode(False)
    return Policy(doc, net, d)


@dataclass(frozen=True)
class Rollout:
    """A policy run in the loop. ``rms_um`` and ``baseline_rms_um``: true contour RMS, shape
    ``(iterations + 1, R)`` (entry 0: the PI-only first trial); ``gains``: the physical gains the
    policy chose, ``(iterations, R, GAIN_ROW)`` (``stage_env.params.GAIN_COLUMNS`` order; the
    norm-optimal schemes: ``gains.WEIGHT_KEYS``);
    ``diverged``: ``(R,)``."""

    rms_um: np.ndarray
    baseline_rms_um: np.ndarray
    max_um: np.ndarray
    gains: np.ndarray
    diverged: np.ndarray
    noise_floor_um: float
    seeds: list[int]
    #: true tracking RMS per axis, (K + 1, R, 2) [um]
    tracking_um: np.ndarray | None = None
    #: whether the voltage limit clipped any trial of each run, (R,)
    saturated: np.ndarray | None = None
    #: per iteration and run, (K, R): whether the robust map changed the policy's action
    #: (``mapped``; its applied fraction of the offset from the defaults: ``map_fraction``) and
    #: whether the shield then moved it (``shielded``)
    mapped: np.ndarray | None = None
    map_fraction: np.ndarray | None = None
    shielded: np.ndarray | None = None

    def metrics(self) -> dict[str, np.ndarray]:
        """The run's history in the keys of ``RunHistory.metrics`` (``contour_rms_um``,
        ``tracking_rms_um``, ``diverged`` marked at the last trial), for ``stage_env.score.judge``."""
        div = np.zeros(self.rms_um.shape, dtype=bool)
        div[-1] = self.diverged
        return {"contour_rms_um": self.rms_um, "tracking_rms_um": self.tracking_um, "diverged": div}

    def schedule(self, run: int, scheme: str, q_order: int) -> list[GainSet | NormOptimalWeights]:
        return [row_to_params(g, scheme, q_order) for g in self.gains[:, run]]


def rollout(policy: Policy, task: Task | str, seeds, iterations: int | None = None,
            truth: dict | None = None, scheme: str | None = None) -> Rollout:
    """Run ``policy`` in the loop on ``task`` (its truth plant, or ``truth`` overrides) for each
    run seed in ``seeds`` (the same noise as ``learning_run(..., seeds=seeds)``: common random
    numbers with every other method), beside the environment's ILC baseline."""
    scheme = scheme or policy.scheme
    K = policy.manifest["iterations_per_run"] if iterations is None else iterations
    seeds = [int(s) for s in seeds]
    R = len(seeds)
    eng = EnvBatch(make_task(task, None, None, truth), scheme, R,
                      policy.manifest["iterations_per_run"], "baseline")
    if eng.obs_dim != policy.manifest["obs_dim"]:
        raise ValueError(f"the policy expects {policy.manifest['obs_dim']} observations, the "
                         f"environment of scheme {scheme!r} gives {eng.obs_dim}")
    res = eng.start(np.arange(R), np.array(seeds))
    obs = res.obs.copy()
    rms = np.empty((K + 1, R))
    base = np.empty((K + 1, R))
    mx = np.empty((K + 1, R))
    trk = np.empty((K + 1, R, 2))
    gains = np.empty((K, R, len(WEIGHT_KEYS) if get_scheme(scheme).norm_optimal else GAIN_ROW))
    rms[0], base[0], mx[0] = res.contour_rms_um, res.baseline_contour_rms_um, res.contour_max_um
    trk[0] = res.tracking_rms_um
    sat = res.saturated.copy()
    idx = np.arange(R)
    ipr = policy.manifest["iterations_per_run"]
    shield = robust_map = None
    if policy.manifest.get("shield") or policy.manifest.get("safe_actions"):
        # the policy was trained behind the map and the shield: so it runs
        from .shield import RobustActionMap, Shield

        shield = Shield(eng.task, scheme)
        robust_map = RobustActionMap(shield) if policy.manifest.get("safe_actions") else None
        shield = shield if policy.manifest.get("shield") else None
    mapped = np.zeros((K, R), dtype=bool)
    fraction = np.ones((K, R))
    shielded = np.zeros((K, R), dtype=bool)
    for k in range(K):
        if k >= ipr:  # beyond the trained horizon the observation's iteration index stays at 1
            obs[:, OBS_ITERATION] = 1.0
        a = policy.act(obs)
        if robust_map is not None:
            a, fraction[k] = robust_map(a)
            mapped[k] = fraction[k] < 1.0
        if shield is not None:
            a, kept = shield(a)
            shielded[k] = kept < 1.0
        g = eng.rows(a)
        gains[k] = g
        res = eng.step(idx, a, g)
        obs = res.obs.copy()
        rms[k + 1], base[k + 1], mx[k + 1] = (res.contour_rms_um, res.baseline_contour_rms_um,
                                              res.contour_max_um)
        trk[k + 1] = res.tracking_rms_um
        sat |= res.saturated
    return Rollout(rms, base, mx, gains, eng.diverged.copy(), eng.noise_floor_um, seeds, trk, sat,
                   mapped, fraction, shielded)
