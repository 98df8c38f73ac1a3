"""Training of the RL tuner: a stable-baselines3 agent on ``stage_env/FlexureStage-v5``.

``train(task, out, algo="ppo", ...)`` trains on the task's **nominal** model (a tuner never sees
the truth plant) in the native vector environment (``StageVecEnv``), with the reward against
the ILC baseline, observation normalisation (``VecNormalize``), an optional TensorBoard log, a
progress bar, and a checkpoint at the first rollout boundary after every ``checkpoint_every``
steps, written atomically to ``out/checkpoints/`` (SB3's model file, a pickle of the rest of the
training's state, and ``latest.json`` naming them with their SHA-256, each written then
renamed; see ``save_checkpoint``; a resume unpickles only files that match those digests).
``resume=True`` continues from the last checkpoint and gives the
uninterrupted training's policy bit for bit on the same machine (the same random numbers in the
same order: policy sampling, minibatch order, the environments' noise and run seeds); its record
counts the whole training's steps, trials and wall time.

Warm start: the policy's mean action starts at the task's default gains of the scheme (the
last layer's bias is set to ``gains_to_action(defaults)``, its weights scaled down), so training
begins at the gains the other tuners start from, and ``log_std_init`` sets how far it explores.

Selection (as SB3's ``EvalCallback`` keeps its best model): at the first rollout boundary after
every ``eval_every`` steps and at the start, the deterministic policy runs in the loop on the
first ``SELECT_PLANTS`` training plants (the nominal model and perturbations of it: what the
tuner knows; tuning seed ``10000 + seed``, ``score.horizon`` iterations, judged by
``stage_env.score``); ``policy.pth`` and the record's ``obs_norm`` are those of the point of
least mean ranked score among those that hold on all of them (``selected``: its steps and
score), ``model.zip`` the training's last state (to resume). The record's ``learning_curve``
lists every point (steps, simulated trials, wall time, ``nominal_score_um``: the mean over
those plants) and, with ``curve_task`` (a benchmark may pass the task with its truth plant;
nothing in the training reads it), ``score_um`` there and the defaults' ``defaults_score_um``
on the same plant and noise. The evaluation runs are not counted as training trials.

Outputs in ``out/`` (see ``tuning.rl.policy`` for the manifest): ``model.zip`` (SB3's format:
contains pickles, needed to resume or to continue training), ``vecnormalize.pkl`` (pickle),
``policy.pth`` (the policy's weights, loadable without unpickling code) and ``policy.json``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from stage_env.atomic import atomic_write, atomic_write_json
from stage_env.design import default_params
from stage_env.params import params_to_action
from stage_env.plant import FS_HZ
from stage_env.tasks import Task, load_task
from stage_env.uncertainty import Uncertainty

from ..base import nominal_task
from ..random_search import TUNING_SEED_BASE
from .config import RLConfig, load_config
from .policy import sha256

#: default steps between checkpoints
CHECKPOINT_EVERY = 20_000
#: the agent's actions are mapped onto the robust set (``tuning.rl.shield.RobustActionMap``) in
#: training and in the loop, so that it learns inside the condition instead of being overruled
SAFE_ACTIONS = True
#: and then pass through the robust-condition shield (``tuning.rl.shield.Shield``), so that its
#: gains hold on the class of truth plants the defaults and every other tuner's result hold on,
#: over any number of iterations (behind the map it moves nothing; it counts what it moved)
SHIELD = True

#: The uncertainty the RL tuner trains against (domain randomisation): plant 0 is the nominal
#: model; every other training plant is the nominal model with perturbations drawn once per
#: training seed from the task's uncertainty class (``training_plants``): gain and pole scale
#: per axis uniform in its ``gain_range`` and ``pole_range``, coupling uniform within its
#: ``coupling``, and on 3 of 4 plants a flexible mode log-uniform from its ``mode_min_hz`` to
#: ``MODE_SPAN`` = 8 / 3 times that (capped at ``MODE_MAX_FS`` of the sample rate: a mode the sampled
#: plant can hold; none where the class's lowest mode lies above the cap) with a damping
#: log-uniform in ``MODE_DAMPING``. For the default class (``Uncertainty()``) that is the family
#: the named tasks' policies were trained on: 15 % gain (0.85-1.2), 10 % poles, 2 % coupling,
#: a mode at 1.5-4 kHz. None of them is the task's truth plant itself.
MODE_SPAN = (8.0, 3.0)  # a ratio, applied as x * 8 / 3: 4000 Hz exactly for 1500 Hz
MODE_MAX_FS = 0.45
MODE_DAMPING = (0.01, 0.05)
#: default number of training plants (nominal + 7 perturbed)
N_PLANTS = 8
#: evaluation points of a training (``train``'s ``eval_every``: a twentieth of the budget): the
#: policy is selected among them on the training plants; on ``circle-200hz`` PPO's deterministic
#: policy moves by up to 10 % from one point to the next (0.80-0.87x the defaults' ranked score
#: after 50,000 of its 500,000 steps with training seed 0, 0.83-1.12x with seed 1; truth plant,
#: benchmarks/README.md#rl-tuner), so the last state is not the one to keep
EVAL_POINTS = 20
#: the training plants the selection judges a policy on (``training_plants``: the nominal model
#: and 3 perturbations), their mean ranked score: what the tuner knows of the class, not the one
#: model a policy can exploit
SELECT_PLANTS = 4


def training_plants(n: int, seed: int, uncertainty: Uncertainty | None = None,
                    fs_hz: float = FS_HZ) -> list[dict]:
    """``n`` truth-plant overrides: the nominal model and ``n - 1`` draws from ``uncertainty``
    (default: the default class) at sample rate ``fs_hz`` (the comment above ``MODE_SPAN``)."""
    if n < 1:
        raise ValueError(f"the number of training plants must be >= 1, got {n}")
    unc = Uncertainty() if uncertainty is None else uncertainty
    rng = np.random.default_rng([TUNING_SEED_BASE, seed, 7])
    mode_lo = unc.mode_min_hz
    mode_hi = min(mode_lo * MODE_SPAN[0] / MODE_SPAN[1], MODE_MAX_FS * fs_hz)
    plants: list[dict] = [{"preset": "nominal"}]
    for j in range(1, n):
        p = {"preset": "nominal"}
        for ax in ("x", "y"):
            p[f"gain_scale_{ax}"] = float(rng.uniform(*unc.gain_range))
            p[f"pole_scale_{ax}"] = float(rng.uniform(*unc.pole_range))
        p["coupling"] = float(rng.uniform(-unc.coupling, unc.coupling))
        if j % 4 != 0:
            f_mode = float(np.exp(rng.uniform(np.log(mode_lo), np.log(max(mode_hi, mode_lo)))))
            lo, hi = np.log(MODE_DAMPING)
            damping = float(np.exp(rng.uniform(lo, hi)))
            if mode_lo <= mode_hi:  # the same draws either way: the next plant's are the same
                p["flexible_mode_hz"] = f_mode
                p["flexible_mode_damping"] = damping
        plants.append(p)
    return plants


def _algo_class(algo: str):
    from stable_baselines3 import PPO, SAC

    return {"ppo": PPO, "sac": SAC}[algo]


def make_training_env(task: Task, scheme: str, n_envs: int, iterations_per_run: int,
                      normalize: dict | None, plants: list[dict] | None = None,
                      episode: str = "iteration"):
    """``StageVecEnv`` over ``plants`` (+ ``VecMonitor``, + ``VecNormalize`` if ``normalize``
    is a dict)."""
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from .vec_env import StageVecEnv

    base = StageVecEnv(n_envs, episode=episode, plants=plants, task=task, scheme=scheme,
                       iterations_per_run=iterations_per_run, shield=SHIELD,
                       safe_actions=SAFE_ACTIONS)
    env = VecMonitor(base)
    if normalize is not None:
        env = VecNormalize(env, **{"norm_reward": False, **normalize})
    return env, base


def _warm_start(model, algo: str, a0: np.ndarray) -> None:
    """Set the policy's mean action to ``a0`` (in [-1, 1])."""
    import torch as th

    with th.no_grad():
        if algo == "ppo":
            layer = model.policy.action_net
            target = th.as_tensor(a0, dtype=layer.bias.dtype)
        else:  # SAC: tanh-squashed mean
            layer = model.policy.actor.mu
            target = th.as_tensor(np.arctanh(np.clip(a0, -0.95, 0.95)), dtype=layer.bias.dtype)
        layer.weight.mul_(0.01)
        layer.bias.copy_(target)


class _Checkpoint:
    """SB3 callback factory (kept here so that SB3 is imported on use only)."""

    @staticmethod
    def make(out: Path, every: int, progress_total: int | None, deadline: float | None,
             clock: _WallClock, base, evaluate: Callable[[Any], None] | None = None,
             eval_every: int | None = None):
        from stable_baselines3.common.callbacks import BaseCallback

        class Checkpoint(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.next_at = 0
                self.next_curve = 0
                self.bar = None

            def _on_training_start(self) -> None:
                self.next_at = (self.num_timesteps // every + 1) * every
                if evaluate is not None:
                    done = base.curve[-1]["timesteps"] if base.curve else -1
                    self.next_curve = (done // eval_every + 1) * eval_every
                if progress_total:
                    from tqdm.auto import tqdm

                    self.bar = tqdm(total=progress_total, initial=self.num_timesteps,
                                    unit="step", desc="rl training", dynamic_ncols=True)

            def _on_rollout_start(self) -> None:
                # a rollout boundary: the previous update is done and no step of the next
                # rollout is taken, so the checkpoint holds everything the rest reads (the
                # evaluation point first: it is part of what the checkpoint keeps)
                if evaluate is not None and self.num_timesteps >= self.next_curve:
                    evaluate(self.model)
                    self.next_curve = (self.num_timesteps // eval_every + 1) * eval_every
                if self.num_timesteps >= self.next_at:
                    save_checkpoint(self.model, out, base, clock.elapsed_s())
                    self.next_at = (self.num_timesteps // every + 1) * every

            def _on_step(self) -> bool:
                if self.bar is not None:
                    self.bar.update(self.model.num_timesteps - self.bar.n)
                return deadline is None or time.monotonic() < deadline

            def _on_training_end(self) -> None:
                if self.bar is not None:
                    self.bar.close()

        return Checkpoint()


class _WallClock:
    """Wall time of a training across resumes: the time up to the checkpoint it resumed from
    plus the time since this process started it."""

    def __init__(self, before_s: float = 0.0) -> None:
        self.before_s = before_s
        self.t0 = time.perf_counter()

    def elapsed_s(self) -> float:
        return self.before_s + time.perf_counter() - self.t0


def save_checkpoint(model, out: Path, base, wall_time_s: float) -> None:
    """The training's whole state to ``out/checkpoints``, then ``latest.json`` naming it (each
    file atomic; the newest two checkpoints are kept).

    Taken at a rollout boundary, it holds what the rest of the training reads: SB3's model file
    (weights, optimizer state, step counters, schedules, last observation) and a pickle of the
    rest: the environments (``base``: learning states, noise-stream positions, run counters and
    the trial count), the ``VecMonitor`` and ``VecNormalize`` statistics, the random states of
    Python, NumPy, torch and the action space, the replay buffer of an off-policy algorithm and
    the wall time so far. ``_restore`` puts them back, so that a resumed training draws the
    same numbers as an uninterrupted one."""
    import pickle
    import random

    import torch as th

    ck = Path(out) / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    steps = int(model.num_timesteps)
    name, state_name = f"model_{steps}_steps.zip", f"state_{steps}_steps.pkl"
    atomic_write(ck / name, lambda p: model.save(str(p)) or _fix_zip(p))
    monitor = model.get_env()
    vn = model.get_vec_normalize_env()
    while hasattr(monitor, "venv") and not hasattr(monitor, "episode_returns"):
        monitor = monitor.venv
    state = {
        "env": base,
        "monitor": {k: getattr(monitor, k) for k in ("episode_returns", "episode_lengths",
                                                       "episode_count")},
        "vecnormalize": None if vn is None else {"rms": pickle.dumps(vn), "returns": vn.returns},
        # SB3 draws its minibatch order from NumPy's global generator
        "rng": {"python": random.getstate(), "numpy": np.random.get_state(),  # noqa: NPY002
                "torch": th.get_rng_state(),
                "action_space": model.action_space.np_random.bit_generator.state},
        "model": {k: getattr(model, k, None) for k in _MODEL_STATE},
        "replay_buffer": getattr(model, "replay_buffer", None),
        "wall_time_s": wall_time_s,
    }
    atomic_write(ck / state_name, pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))
    atomic_write_json(ck / "latest.json", {"timesteps": steps, "model": name, "state": state_name,
                                           "sha256": {name: sha256(ck / name),
                                                      state_name: sha256(ck / state_name)}})
    models = sorted(ck.glob("model_*_steps.zip"), key=lambda q: int(q.stem.split("_")[1]))
    for old in models[:-2]:  # keep the newest two
        s = old.stem.split("_")[1]
        old.unlink(missing_ok=True)
        (ck / f"state_{s}_steps.pkl").unlink(missing_ok=True)


#: the model's attributes that the next rollout reads and the checkpoint keeps beside SB3's file
_MODEL_STATE = ("_last_obs", "_last_original_obs", "_last_episode_starts", "_episode_num",
                "ep_info_buffer", "ep_success_buffer")


def read_latest(ck: Path) -> dict:
    """``ck/latest.json``, checked to be what ``save_checkpoint`` writes (one ``ValueError``
    line otherwise)."""
    where = str(ck / "latest.json")
    if not (ck / "latest.json").is_file():
        raise ValueError(f"--resume: no checkpoint in {str(ck)!r}")
    try:
        latest = json.loads((ck / "latest.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--resume: {where!r} is not valid JSON ({exc})") from None
    if not isinstance(latest, dict) or not isinstance(latest.get("timesteps"), int):
        raise ValueError(f"--resume: {where!r} is not a checkpoint record (no timesteps)")
    return latest


def check_checkpoint(ck: Path, latest: dict) -> None:
    """Refuse a checkpoint whose files are missing, named outside ``ck``, or differ from the
    SHA-256 that ``save_checkpoint`` wrote beside them: they are pickles, and only the files
    this training wrote are unpickled. (The digests guard against a file corrupted, truncated
    or swapped since; whoever can rewrite ``latest.json`` as well can run code as this user
    anyway: resume only from a folder you trust, as with any pickle.)"""
    where = str(ck / "latest.json")
    digests = latest.get("sha256")
    if "state" not in latest or not isinstance(digests, dict):
        raise ValueError(f"--resume: {where!r} names no training state with its SHA-256 (a "
                         "checkpoint of an older format); train again without --resume")
    for key in ("model", "state"):
        name = latest.get(key)
        if not isinstance(name, str) or Path(name).name != name or name in ("", ".", ".."):
            raise ValueError(f"--resume: {where!r} names a {key} file outside the folder: {name!r}")
        if not (ck / name).is_file():
            raise ValueError(f"--resume: the checkpoint's {key} file {name!r} is missing")
        if digests.get(name) != sha256(ck / name):
            raise ValueError(f"--resume: {str(ck / name)!r} does not match the SHA-256 in "
                             "latest.json (corrupt or changed); train again without --resume")


def _restore(out: Path, cls, latest: dict):
    """The model and environments of the checkpoint ``latest`` (see ``save_checkpoint``);
    returns ``(model, env, base, wall_time_s)``."""
    import pickle
    import random

    import torch as th
    from stable_baselines3.common.vec_env import VecMonitor

    ck = Path(out) / "checkpoints"
    check_checkpoint(ck, latest)
    state = pickle.loads((ck / latest["state"]).read_bytes())
    base = state["env"]
    env = VecMonitor(base)
    for k, v in state["monitor"].items():
        setattr(env, k, v)
    if state["vecnormalize"] is not None:
        vn = pickle.loads(state["vecnormalize"]["rms"])
        vn.set_venv(env)
        vn.returns = state["vecnormalize"]["returns"]
        env = vn
    # without an env at load, SB3 seeds nothing but the global generators, which are set below
    model = cls.load(str(ck / latest["model"]), env=None, device="cpu")
    model.set_env(env, force_reset=False)
    for k, v in state["model"].items():
        if hasattr(model, k):
            setattr(model, k, v)
    if state["replay_buffer"] is not None:
        model.replay_buffer = state["replay_buffer"]
    rng = state["rng"]
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])  # noqa: NPY002 - SB3's minibatch order
    th.set_rng_state(rng["torch"])
    model.action_space.np_random.bit_generator.state = rng["action_space"]
    return model, env, base, float(state["wall_time_s"])


def _fix_zip(p) -> None:
    """SB3 appends ``.zip`` to a path without that suffix; move it back to ``p``."""
    p = Path(p)
    z = p.with_name(p.name + ".zip")
    if z.exists() and not p.exists():
        os.replace(z, p)


def train(
    task: Task | str,
    out: str | Path,
    algo: str = "ppo",
    scheme: str = "ilc+nlccilc",
    timesteps: int | None = None,
    seed: int = 0,
    resume: bool = False,
    n_envs: int | None = None,
    iterations_per_run: int | None = None,
    tensorboard: str | Path | None = None,
    progress: bool = False,
    hyperparams: str | Path | None = None,
    checkpoint_every: int = CHECKPOINT_EVERY,
    max_minutes: float | None = None,
    warm_start: bool = True,
    n_plants: int = N_PLANTS,
    eval_every: int | None = None,
    curve_task: Task | str | None = None,
) -> dict[str, Any]:
    """Train (or resume) the agent; write ``model.zip``, ``vecnormalize.pkl`` and ``policy.pth``
    to ``out``. Returns the training record (config, steps, wall time, simulated trials).

    ``timesteps`` defaults to the YAML's ``n_timesteps``; ``max_minutes`` stops training early
    (the record says so). The tuner sees only ``nominal_task(task)``: the nominal model and
    ``n_plants - 1`` perturbations of it (``training_plants``), ``n_envs`` runs split over them.
    ``iterations_per_run`` defaults to the task's ``score.horizon`` (200): the agent learns
    over the iterations it is judged on, not only the first 30, so a schedule that dips at 30
    and climbs back after it earns less reward than one that stays down.

    ``eval_every`` (default: a ``EVAL_POINTS``-th of the budget) and ``curve_task``: the
    selection's evaluation points and a learning curve on another plant (the module docstring,
    Selection)."""
    import torch as th

    cfg: RLConfig = load_config(algo, "iteration", hyperparams)
    total, every = _checked_request(cfg, timesteps, seed, tensorboard, eval_every)
    n = cfg.n_envs if n_envs is None else int(n_envs)
    full = load_task(task)
    nominal = nominal_task(full)
    if iterations_per_run is None:
        iterations_per_run = full.score.horizon
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(1)
    plants = training_plants(min(n_plants, n), seed, full.uncertainty, full.fs_hz)
    cls = _algo_class(algo)
    if resume:
        latest = read_latest(out / "checkpoints")
        model, _, base, before_s = _restore(out, cls, latest)
        if base.num_envs != n:
            raise ValueError(f"--resume: the checkpoint has {base.num_envs} environments, "
                             f"this training {n}")
        clock, resumed_from = _WallClock(before_s), int(latest["timesteps"])
    else:
        clock, resumed_from = _WallClock(), None
        model, base = _new_model(cfg, cls, algo, full, nominal, scheme, n, iterations_per_run,
                                 plants, seed, tensorboard, warm_start)
    left = total - int(model.num_timesteps)
    deadline = None if max_minutes is None else time.monotonic() + 60.0 * max_minutes
    if not tensorboard:
        _log_nowhere(model)
    judged_on = None if curve_task is None else load_task(curve_task)
    evaluator = _Evaluator(nominal, plants[:SELECT_PLANTS], judged_on, scheme, seed, base, clock)
    if left > 0:
        cb = _Checkpoint.make(out, checkpoint_every, total if progress else None, deadline, clock,
                              base, evaluator, every)
        model.learn(total_timesteps=left, callback=cb, reset_num_timesteps=resume is False,
                    tb_log_name=f"{algo}_{full.name}")
        if base.curve and base.curve[-1]["timesteps"] < int(model.num_timesteps):
            evaluator(model)  # the last state is a candidate too
        if int(model.num_timesteps) >= total:  # the end is a rollout boundary too
            save_checkpoint(model, out, base, clock.elapsed_s())
    best = base.best
    save_final(model, out, None if best is None else best["policy_state"])
    return _record(cfg, algo, model, base, clock, total, resumed_from, n, iterations_per_run,
                   plants, seed, scheme, judged_on)


def _new_model(cfg: RLConfig, cls, algo: str, full: Task, nominal: Task, scheme: str, n: int,
               iterations_per_run: int, plants, seed: int, tensorboard, warm_start: bool):
    """A new agent on ``n`` training environments of ``nominal`` over ``plants`` (seed
    ``TUNING_SEED_BASE + seed``), its last layer warm-started at the defaults' action of
    ``full`` (``warm_start``): ``(model, base)``, ``base`` the training's vector env."""
    env, base = make_training_env(nominal, scheme, n, iterations_per_run, cfg.normalize, plants)
    model = cls(cfg.policy, env, seed=TUNING_SEED_BASE + seed, device="cpu", verbose=0,
                policy_kwargs=cfg.policy_kwargs,
                tensorboard_log=str(tensorboard) if tensorboard else None, **cfg.algo_kwargs)
    if warm_start:
        a0 = params_to_action(default_params(full, scheme), scheme, full.feedback.ki,
                              full.feedback.kp)
        _warm_start(model, algo, a0)
    return model, base


def _log_nowhere(model) -> None:
    """SB3's default logger makes an empty /tmp/SB3-<date> folder at every learn(): a logger
    that writes nowhere instead."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))


def _checked_request(cfg: RLConfig, timesteps, seed, tensorboard, eval_every) -> tuple[int, int]:
    """The training's steps (``timesteps``, default the configuration's) and the steps between
    its evaluation points (``eval_every``, default a ``EVAL_POINTS``-th of them); ``ValueError``
    for a bad number of steps, seed or interval, or ``tensorboard`` without its package."""
    total = cfg.n_timesteps if timesteps is None else timesteps
    if isinstance(total, bool) or not isinstance(total, int) or total < 1:
        raise ValueError(f"timesteps must be a whole number >= 1, got {total!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
    if tensorboard:
        try:
            import tensorboard as _tb  # noqa: F401
        except ImportError:
            raise ValueError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
    every = max(1, total // EVAL_POINTS) if eval_every is None else eval_every
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"eval_every must be a whole number >= 1, got {eval_every!r}")
    return total, every


def _record(cfg: RLConfig, algo: str, model, base, clock: _WallClock, total: int,
            resumed_from: int | None, n: int, iterations_per_run: int, plants, seed: int,
            scheme: str, judged_on: Task | None) -> dict:
    """``train``'s record of the training (its configuration, steps, time, trials, the shield's
    counts, the learning curve, the selected point, the defaults' score on ``judged_on`` and
    the observation normalisation of the selected point)."""
    best = base.best
    record = {
        "algo": algo,
        "env_id": cfg.env_id,
        "hyperparams": cfg.source,
        "config": {k: v for k, v in asdict(cfg).items() if k not in ("policy_kwargs",)}
        | {"policy_kwargs": repr(cfg.policy_kwargs)},
        "timesteps_requested": total,
        "timesteps": int(model.num_timesteps),
        "stopped_early": int(model.num_timesteps) < total,
        "resumed_from": resumed_from,
        "n_envs": n,
        "iterations_per_run": iterations_per_run,
        "training_plants": plants,
        "seed": seed,
        # the whole training, across resumes (the time lost between a checkpoint and a kill
        # is not counted), and every trial it simulated
        "train_wall_time_s": clock.elapsed_s(),
        "trials_simulated": int(base.trials),
        "shield": SHIELD,
        "safe_actions": SAFE_ACTIONS,
        "actions_taken": int(base.actions_taken),
        "shielded_actions": int(base.shielded),
        "mapped_actions": int(base.mapped),
        "mean_map_fraction": base.map_fraction / max(base.actions_taken, 1),
        "learning_curve": list(base.curve),
        "selected": None if best is None else {"timesteps": best["timesteps"],
                                               "nominal_score_um": best["nominal_score_um"]},
    }
    if judged_on:
        record["defaults_score_um"] = _defaults_score(judged_on, scheme, seed)
    record["obs_norm"] = _obs_norm(model) if best is None else best["obs_norm"]
    return record


def _policy_of(model, scheme: str, iterations: int, obs_dim: int):
    """The live model as a ``tuning.rl.policy.Policy`` (deterministic actions, the training's
    observation normalisation), behind the training's map and shield."""
    from .policy import Policy

    manifest = {"scheme": scheme, "iterations_per_run": iterations, "obs_dim": obs_dim,
                "obs_norm": _obs_norm(model), "shield": SHIELD, "safe_actions": SAFE_ACTIONS}
    return Policy(manifest, model.policy, Path("."))


class _Evaluator:
    """The training's evaluation points (see ``train``): the live policy in the loop on the
    nominal model (for the selection) and, if given, on ``curve_task`` (for the curve);
    ``base.curve`` and ``base.best`` keep them (checkpointed with the environments)."""

    def __init__(self, nominal: Task, plants: list[dict], curve_task: Task | None, scheme: str,
                 seed: int, base, clock: _WallClock) -> None:
        self.nominal, self.plants, self.curve_task = nominal, plants, curve_task
        self.scheme, self.seed, self.base, self.clock = scheme, seed, base, clock

    def _judge(self, model, task: Task, truth: dict | None = None) -> dict:
        from stage_env.score import judge

        from .policy import rollout

        horizon = task.score.horizon
        pol = _policy_of(model, self.scheme, horizon, self.base.observation_space.shape[0])
        ro = rollout(pol, task, [TUNING_SEED_BASE + self.seed], horizon, truth=truth)
        j = judge(ro.metrics(), task.score, ro.noise_floor_um)
        return {"score_um": j.get("score_um"), "holds": bool(j.get("holds")),
                "mapped": float(ro.mapped.mean()), "shielded": float(ro.shielded.mean())}

    def __call__(self, model) -> None:
        import copy

        base = self.base
        each = [self._judge(model, self.nominal, p) for p in self.plants]
        scores = [e["score_um"] for e in each]
        nom = {"score_um": None if None in scores else float(np.mean(scores)),
               "holds": all(e["holds"] for e in each)}
        point = {"timesteps": int(model.num_timesteps), "trials": int(base.trials),
                 "wall_time_s": self.clock.elapsed_s(), "nominal_score_um": nom["score_um"],
                 "nominal_holds": nom["holds"]}
        if self.curve_task is not None:
            c = self._judge(model, self.curve_task)
            point |= {"score_um": c["score_um"], "holds": c["holds"], "mapped": c["mapped"],
                      "shielded": c["shielded"]}
        base.curve.append(point)
        sc = nom["score_um"]
        if nom["holds"] and sc is not None and (base.best is None
                                                or sc < base.best["nominal_score_um"]):
            base.best = {"timesteps": point["timesteps"], "nominal_score_um": sc,
                         "policy_state": copy.deepcopy(model.policy.state_dict()),
                         "obs_norm": _obs_norm(model)}


def _defaults_score(task: Task, scheme: str, seed: int) -> float:
    """The ranked score of the task's default gains, as the learning curve judges its points."""
    from stage_env.runs import learning_run
    from stage_env.score import judge

    h = learning_run(task, scheme, iterations=task.score.horizon, seeds=[TUNING_SEED_BASE + seed])
    return float(judge(h.metrics, task.score)["score_um"])


def _obs_norm(model) -> dict | None:
    vn = model.get_vec_normalize_env()
    if vn is None or not vn.norm_obs:
        return None
    return {"mean": vn.obs_rms.mean.tolist(), "var": vn.obs_rms.var.tolist(),
            "clip_obs": float(vn.clip_obs), "epsilon": float(vn.epsilon)}


def save_final(model, out: Path, policy_state: dict | None = None) -> None:
    """``model.zip`` and ``vecnormalize.pkl`` (the training's last state) and ``policy.pth``
    (``policy_state``, the selected point's weights, or the last state's)."""
    import torch as th

    atomic_write(out / "model.zip", lambda p: model.save(str(p)) or _fix_zip(p))
    vn = model.get_vec_normalize_env()
    if vn is not None:
        atomic_write(out / "vecnormalize.pkl", lambda p: vn.save(str(p)))
    state = model.policy.state_dict() if policy_state is None else policy_state
    atomic_write(out / "policy.pth", lambda p: th.save(state, p))
