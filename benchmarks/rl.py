"""The RL tuner's full run: train with the default budget, then evaluate on 5 unseen seeds.

``python -m benchmarks.rl [--task circle-200hz] [--algo ppo] [--timesteps T] [--seed 0]
[--out docs/rl]`` trains (``stage-ilc tune TASK --method rl``; the policy goes to
``OUT/policy``, resumable with ``--resume``), evaluates the policy in the loop on the task's
truth plant on seeds 0-4 beside the ILC baseline (same noise), the policy's static gain set and
the noise floor (``rl_eval.md/.csv/.json/.png``), and writes ``rl.md`` with the training wall
time, the machine, the targets (mean reward > 0, final RMS <= 0.8 x ILC's) and the schedule.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import numpy as np

from stage_env.atomic import atomic_write
from stage_env.gains import GainSet
from tuning.rl.evaluate import EVAL_SEEDS, evaluate_policy, write_report
from tuning.rl.tuner import RLTuner


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.rl")
    p.add_argument("--task", default="circle-200hz")
    p.add_argument("--algo", default="ppo")
    p.add_argument("--timesteps", type=int, default=None, help="default: the YAML's n_timesteps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs/rl")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--n-plants", type=int, default=None,
                   help="training plants (default 8: nominal + 7 perturbed; 1: nominal only)")
    p.add_argument("--evaluate-only", action="store_true",
                   help="skip training: evaluate the policy already in OUT/policy")
    a = p.parse_args(argv)
    out = Path(a.out)
    import torch

    if a.evaluate_only:
        rec = GainSet.from_json(out / "policy" / "gains.json").tuning
    else:
        tuner = RLTuner(out=out / "policy", algo=a.algo, resume=a.resume, progress=sys.stderr.isatty(),
                        n_plants=a.n_plants)
        rec = tuner.tune(a.task, budget=a.timesteps, seed=a.seed).tuning
    doc = evaluate_policy(out / "policy", a.task, EVAL_SEEDS)
    write_report(doc, out)
    robust = robustness(out / "policy", a.task)
    tr = rec["training"]
    pol, base = np.asarray(doc["policy_rms_um"]), np.asarray(doc["baseline_rms_um"])
    sched = doc["schedule_seed0"]
    lines = [
        f"# RL tuner on {a.task}: {a.algo.upper()}, {rec['timesteps']} steps, seed {a.seed}", "",
        f"Command: `python -m benchmarks.rl --task {a.task} --algo {a.algo}"
        + (f" --timesteps {a.timesteps}" if a.timesteps else "") + f" --out {a.out}`", "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"torch {torch.__version__} (CPU, 1 thread), NumPy {np.__version__}.", "",
        f"- training: {tr['train_wall_time_s']:.0f} s wall for {tr['timesteps']} steps "
        f"({tr['timesteps'] / tr['train_wall_time_s']:.0f} steps/s), {tr['n_envs']} parallel runs "
        f"over {len(tr['training_plants'])} training plants (nominal + perturbed), "
        f"{rec['trials_used']} simulated trials; whole tuning call {rec['wall_time_s']:.0f} s",
        f"- evaluation on the truth plant, seeds {doc['seeds']} (never trained on): mean reward "
        f"**{doc['mean_reward']:.3f}** (target > 0); true contour RMS after {doc['iterations']} "
        f"iterations **{pol[-1] * 1e3:.2f} nm** against the ILC baseline's {base[-1] * 1e3:.2f} nm: "
        f"ratio **{doc['final_ratio_to_baseline']:.3f}** (target <= 0.8); noise floor "
        f"{doc['noise_floor_um'] * 1e3:.3f} nm; diverged runs {doc['diverged_runs']}",
        f"- best iteration of the policy: {pol[1:].min() * 1e3:.2f} nm at iteration "
        f"{int(np.argmin(pol[1:])) + 1}; of the baseline {base[1:].min() * 1e3:.2f} nm at "
        f"{int(np.argmin(base[1:])) + 1}",
    ]
    if "static_rms_um" in doc:
        st = np.asarray(doc["static_rms_um"])
        lines.append(f"- the static gain set (the schedule's final entry, certified: rho "
                     f"{rec['certificate']['rho']:.4f}) run as fixed gains from the first trial: "
                     f"{st[-1] * 1e3:.4g} nm after {doc['iterations']} iterations")
    lines += ["", "## Mismatched plants (the leaderboard's, seeds 0-2) and 100 iterations", "",
              "The policy in the loop on plants it never saw; `robust-100` is issue 5's robustness "
              "plant (15 % gain mismatch, 2 kHz mode, 1 % coupling) run for 100 iterations.", "",
              "| plant | iterations | policy (nm) | ILC baseline (nm) | ratio | diverged runs |",
              "|---|---:|---:|---:|---:|---:|"]
    for name, r in robust.items():
        lines.append(f"| {name} | {r['iterations']} | {r['policy_nm']:.2f} | {r['baseline_nm']:.2f} | "
                     f"{r['policy_nm'] / r['baseline_nm']:.3f} | {r['diverged']} |")
    lines += ["", "## The schedule the policy chooses (seed 0, truth plant)", "",
              "| iteration | kp x, y | kd x, y | Q cutoff (Hz) | kp_eps | kd_eps | alpha | delta (um) |",
              "|---:|---|---|---:|---:|---:|---:|---:|"]
    for k, s in enumerate(sched, start=1):
        if k <= 5 or k % 5 == 0:
            lines.append(f"| {k} | {s['kp_x']:.3g}, {s['kp_y']:.3g} | {s['kd_x']:.3g}, {s['kd_y']:.3g} | "
                         f"{s['q_cutoff_hz']:.0f} | {s['kp_eps']:.3g} | {s['kd_eps']:.3g} | "
                         f"{s['alpha']:.3g} | {s['delta_um']:.3g} |")
    lines += ["", "Per-iteration table: rl_eval.md; figure: rl_eval.png.", ""]
    atomic_write(out / "rl.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


def robustness(policy_dir: Path, task: str) -> dict[str, dict]:
    """Final true contour RMS of the policy and the ILC baseline on the leaderboard's mismatched
    plants (30 iterations) and on the robustness plant of ``benchmarks.tuners`` (100)."""
    from benchmarks.leaderboard import PLANTS
    from benchmarks.tuners import ROBUST_TRUTH
    from tuning.rl.policy import load_policy, rollout

    pol = load_policy(policy_dir)
    res = {}
    for name, truth, K in [*((n, t, 30) for n, t in PLANTS.items()), ("robust-100", ROBUST_TRUTH, 100)]:
        ro = rollout(pol, task, [0, 1, 2], K, truth=truth)
        res[name] = {"iterations": K, "policy_nm": float(ro.rms_um[-1].mean() * 1e3),
                     "baseline_nm": float(ro.baseline_rms_um[-1].mean() * 1e3),
                     "diverged": int(ro.diverged.sum())}
    return res


if __name__ == "__main__":
    sys.exit(main())
