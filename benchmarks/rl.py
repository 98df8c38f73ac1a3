"""The RL tuner's full run: train with the default budget, then judge the policy in the loop.

``python -m benchmarks.rl [--task circle-200hz] [--algo ppo] [--timesteps T] [--seed 0]
[--curve-every N] [--out docs/rl]`` trains (``stage-ilc tune TASK --method rl``; the policy goes
to ``OUT/policy``, resumable with ``--resume``) with a learning curve (the deterministic policy
in the loop on the truth plant every N steps, tuning seed 10000 + seed, judged by the ranked
score: the training never reads it), then judges the policy in the loop against the task's
default gains, both by the leaderboard's ranked score over 200 iterations: on the truth plant on
seeds 0-4 (never trained on) and on the leaderboard's four mismatched plants on seeds 0-2. It
writes ``rl.md`` (the training wall time, the machine, the targets: the shield moves at most
20 % of the policy's actions, the policy holds everywhere, its ranked score at most 0.8x the
defaults'), ``rl.json``, the learning curve (``rl_curve.csv``, ``rl_curve.png``: ranked score
over the defaults' against steps and against simulated trials) and ``rl_eval.*`` (per-iteration
contour RMS beside the ILC baseline).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

import numpy as np

from stage_env.atomic import atomic_write, atomic_write_json
from stage_env.gains import GainSet
from tuning.rl.evaluate import EVAL_SEEDS, evaluate_policy, judge_policy, write_report
from tuning.rl.train import SELECT_PLANTS
from tuning.rl.tuner import RLTuner

#: the targets of the policy (issue 32)
MAX_SHIELDED = 0.2
MAX_RATIO = 0.8


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.rl")
    p.add_argument("--task", default="circle-200hz")
    p.add_argument("--algo", default="ppo", choices=("ppo", "sac"))
    p.add_argument("--timesteps", type=int, default=None, help="default: the YAML's n_timesteps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--curve-every", type=int, default=None,
                   help="steps between the evaluation points (default: a twentieth of the budget)")
    p.add_argument("--out", default="docs/rl")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--n-plants", type=int, default=None,
                   help="training plants (default 8: nominal + 7 perturbed; 1: nominal only)")
    p.add_argument("--evaluate-only", action="store_true",
                   help="skip training: judge the policy already in OUT/policy")
    a = p.parse_args(argv)
    out = Path(a.out)
    import torch

    from stage_env.tasks import load_task

    try:
        load_task(a.task)
        if a.timesteps is not None and a.timesteps < 1 or a.curve_every is not None and a.curve_every < 1:
            raise ValueError("--timesteps and --curve-every must be >= 1")
    except ValueError as exc:
        print(f"benchmarks.rl: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    if a.evaluate_only:
        rec = GainSet.from_json(out / "policy" / "gains.json").tuning
    else:
        every = a.curve_every
        tuner = RLTuner(out=out / "policy", algo=a.algo, resume=a.resume,
                        progress=sys.stderr.isatty(), n_plants=a.n_plants, eval_every=every,
                        curve_task=a.task)
        rec = tuner.tune(a.task, budget=a.timesteps, seed=a.seed).tuning
    doc = evaluate_policy(out / "policy", a.task, EVAL_SEEDS)
    write_report(doc, out)
    judged = judge_all(out / "policy", a.task)
    tr = rec["training"]
    curve = tr.get("learning_curve") or []
    if curve:
        write_curve(curve, tr["defaults_score_um"], out, a.task, a.algo)
    atomic_write_json(out / "rl.json", {"training": tr, "judged": judged})
    truth = judged["truth"]
    changed = tr.get("mapped_actions", 0) / max(tr.get("actions_taken", 1), 1)
    lines = [
        f"# RL tuner on {a.task}: {a.algo.upper()}, {rec['timesteps']} steps, seed {a.seed}", "",
        f"Command: `python -m benchmarks.rl --task {a.task} --algo {a.algo}"
        + (f" --timesteps {a.timesteps}" if a.timesteps else "") + f" --out {a.out}`", "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"torch {torch.__version__} (CPU, 1 thread), NumPy {np.__version__}.", "",
        f"- training: {tr['train_wall_time_s']:.0f} s wall for {tr['timesteps']} steps "
        f"({tr['timesteps'] / tr['train_wall_time_s']:.0f} steps/s), {tr['n_envs']} parallel runs "
        f"over {len(tr['training_plants'])} training plants (nominal + perturbed), "
        f"{rec['trials_used']} simulated trials; whole tuning call {rec['wall_time_s']:.0f} s; "
        f"actions mapped onto the robust set: {changed:.1%} changed by the map (mean applied "
        f"fraction of the offset {tr.get('mean_map_fraction', 1.0):.3f}), "
        f"{tr['shielded_actions']} moved by the shield",
        f"- the policy: the evaluation point of least mean ranked score on the first "
        f"{SELECT_PLANTS} training plants (the nominal model and 3 perturbations), at "
        f"{(tr.get('selected') or {}).get('timesteps')} steps",
        f"- in the loop on the truth plant, seeds {truth['seeds']} (never trained on), "
        f"{truth['iterations']} iterations: ranked score **{truth['policy_score_um'] * 1e3:.3f} nm** "
        f"against the defaults' {truth['defaults_score_um'] * 1e3:.3f} nm: ratio "
        f"**{truth['ratio']:.3f}** (target <= {MAX_RATIO}); holds {truth['holds']}; the shield "
        f"moved **{truth['shielded']:.1%}** of the policy's actions (target <= {MAX_SHIELDED:.0%}); "
        f"the map changed {truth['mapped']:.1%} (mean applied fraction "
        f"{truth['mean_map_fraction']:.3f}); noise floor {truth['noise_floor_um'] * 1e3:.3f} nm",
        "", "## The policy in the loop against the defaults (ranked score, 200 iterations)", "",
        "| plant | seeds | policy (nm) | defaults (nm) | ratio | holds | defaults hold | "
        "shielded | diverged runs |",
        "|---|---|---:|---:|---:|---|---|---:|---:|"]
    for name, r in judged.items():
        lines.append(f"| {name} | {','.join(map(str, r['seeds']))} | {r['policy_score_um'] * 1e3:.3f} | "
                     f"{r['defaults_score_um'] * 1e3:.3f} | {r['ratio']:.3f} | {r['holds']} | "
                     f"{r['defaults_holds']} | {r['shielded']:.1%} | {r['diverged_runs']} |")
    if curve:
        sel = (tr.get("selected") or {}).get("timesteps")
        lines += ["", "## Learning curve", "",
                  "Each evaluation point: the deterministic policy in the loop for 200 "
                  f"iterations, tuning seed; the mean over the first {SELECT_PLANTS} training "
                  "plants (what selects the policy: the point of least mean ranked score that "
                  "holds on all of them) and the truth plant (read by nothing in the "
                  "training).", "",
                  "| steps | simulated trials | wall (s) | training plants (nm) | truth (nm) | "
                  "truth / defaults' | |", "|---:|---:|---:|---:|---:|---:|---|"]
        d = tr["defaults_score_um"]
        for c in curve:
            sc, nm = c.get("score_um"), c.get("nominal_score_um")
            lines.append(f"| {c['timesteps']} | {c['trials']} | {c['wall_time_s']:.0f} | "
                         + (f"{nm * 1e3:.3f}" if nm is not None else "-") + " | "
                         + (f"{sc * 1e3:.3f} | {sc / d:.3f}" if sc is not None else "- | -")
                         + (" | selected |" if c["timesteps"] == sel else " | |"))
    sched = doc["schedule_seed0"]
    lines += ["", "## The schedule the policy chooses (seed 0, truth plant)", "",
              "| iteration | kp x, y | kd x, y | ki x | Q cutoff (Hz) | kp_eps | kd_eps | alpha | "
              "delta (um) |", "|---:|---|---|---:|---:|---:|---:|---:|---:|"]
    for k, g in enumerate(sched, start=1):
        if k <= 5 or k % 20 == 0:
            lines.append(f"| {k} | {g['kp_x']:.3g}, {g['kp_y']:.3g} | {g['kd_x']:.3g}, {g['kd_y']:.3g} | "
                         f"{g['ki_x']:.4g} | {g['q_cutoff_hz']:.0f} | {g['kp_eps']:.3g} | "
                         f"{g['kd_eps']:.3g} | {g['alpha']:.3g} | {g['delta_um']:.3g} |")
    lines += ["", "Per-iteration table: rl_eval.md; figures: rl_eval.png, rl_curve.png.", ""]
    atomic_write(out / "rl.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


def judge_all(policy_dir: Path, task: str) -> dict[str, dict]:
    """``judge_policy`` on the truth plant (seeds 0-4) and on the leaderboard's four mismatched
    plants (seeds 0-2)."""
    from benchmarks.leaderboard import PLANTS

    res = {"truth": judge_policy(policy_dir, task, EVAL_SEEDS)}
    for name, truth in PLANTS.items():
        res[name] = judge_policy(policy_dir, task, (0, 1, 2), truth=truth)
    return res


def write_curve(curve: list[dict], defaults_um: float, out: Path, task: str, algo: str) -> None:
    """``rl_curve.csv`` and ``rl_curve.png``: the ranked score over the defaults' against the
    training's steps and its simulated trials."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = ["timesteps,trials,wall_time_s,score_um,score_over_defaults"]
    for c in curve:
        sc = c.get("score_um")
        rows.append(f"{c['timesteps']},{c['trials']},{c['wall_time_s']:.1f},"
                    + (f"{sc:.6g},{sc / defaults_um:.4f}" if sc is not None else ","))
    atomic_write(out / "rl_curve.csv", "\n".join(rows) + "\n")
    ok = [c for c in curve if c.get("score_um") is not None]
    r = np.array([c["score_um"] / defaults_um for c in ok])
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6), dpi=110, sharey=True)
    for ax, key, label in ((axes[0], "timesteps", "training steps"),
                           (axes[1], "trials", "simulated trials")):
        ax.plot([c[key] for c in ok], r, "o-", ms=3, label=algo.upper())
        ax.axhline(1.0, color="k", lw=1, label="default gains")
        ax.axhline(MAX_RATIO, color="k", ls=":", lw=1, label=f"target {MAX_RATIO}")
        ax.set_xlabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("ranked score / defaults' (truth plant)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{task}: RL sample efficiency ({algo.upper()})", fontsize=10)
    fig.tight_layout()
    atomic_write(out / "rl_curve.png", lambda p: fig.savefig(p, format="png"))
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
