"""The RL tuner's policy on seeds it never trained on, beside the ILC baseline and the noise floor.

``evaluate_policy(directory, task, seeds)`` runs the policy in the loop on the task's **truth**
plant (``rollout``) and returns per-iteration means over the seeds; ``write_report`` writes them
as ``rl_eval.md`` / ``rl_eval.csv`` / ``rl_eval.json`` and ``rl_eval.png`` (true contour RMS
against iteration: policy, ILC baseline, the static gain set, the noise floor).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stage_env.atomic import atomic_write, atomic_write_json
from stage_env.gains import WEIGHT_KEYS
from stage_env.params import GAIN_COLUMNS
from stage_env.registry import get_scheme
from stage_env.runs import learning_run
from stage_env.score import floor_ratio, judge
from stage_env.simulate import Simulator
from stage_env.tasks import load_task

from .policy import load_policy, rollout

#: evaluation seeds (the tuners' own seeds start at 10000; training runs draw theirs from 10000 + s)
EVAL_SEEDS = (0, 1, 2, 3, 4)


def evaluate_policy(directory: str | Path, task: str | None = None, seeds=EVAL_SEEDS,
                    iterations: int | None = None, truth: dict | None = None,
                    static: bool = True) -> dict[str, Any]:
    """Per-iteration true contour RMS (um, mean over ``seeds``) of the policy and of the ILC
    baseline on the same noise, the noise floor, the reward log(baseline / policy) per
    iteration, and (``static=True``) the policy's static gain set run as a fixed gain set."""
    pol = load_policy(directory)
    t = load_task(task or pol.manifest["task"])
    ro = rollout(pol, t, seeds, iterations, truth=truth)
    reward = np.log(ro.baseline_rms_um[1:] / ro.rms_um[1:])
    k = int(ro.rms_um.shape[0] - 1)
    met = ro.metrics()
    doc: dict[str, Any] = {
        "task": t.name,
        "scheme": pol.scheme,
        "policy_dir": str(directory),
        "seeds": list(ro.seeds),
        "iterations": k,
        # the keys of ``stage-ilc evaluate --scheme S --json``, so that one script reads both
        "history": ro.rms_um.mean(axis=1).tolist(),
        "final": {"contour_rms_um": float(ro.rms_um[-1].mean()),
                  "contour_max_um": float(ro.max_um[-1].mean()),
                  "tracking_rms_um": ro.tracking_um[-1].mean(axis=0).tolist()},
        "diverged": bool(ro.diverged.any()),
        "diverged_runs": int(ro.diverged.sum()),
        "saturated": bool(ro.saturated.any()),
        **Simulator(t).period_fields(),
        "policy_rms_um": ro.rms_um.mean(axis=1).tolist(),
        "baseline_rms_um": ro.baseline_rms_um.mean(axis=1).tolist(),
        "policy_max_um": ro.max_um.mean(axis=1).tolist(),
        "noise_floor_um": ro.noise_floor_um,
        "reward_per_iteration": reward.mean(axis=1).tolist(),
        "mean_reward": float(reward.mean()),
        "final_ratio_to_baseline": float(ro.rms_um[-1].mean() / ro.baseline_rms_um[-1].mean()),
        "schedule_seed0": [dict(zip(WEIGHT_KEYS if get_scheme(pol.scheme).norm_optimal else GAIN_COLUMNS,
                                    map(float, g), strict=True)) for g in ro.gains[:, 0]],
    }
    doc.update(judge(met, t.score, ro.noise_floor_um))
    doc.update(floor_ratio(doc, ro.noise_floor_um))
    gfile = Path(directory) / "gains.json"
    if static and gfile.is_file():
        g = get_scheme(pol.scheme).params_type.from_json(gfile)
        h = learning_run(t.with_overrides(truth=truth) if truth else t, pol.scheme, g,
                         iterations=doc["iterations"], seeds=list(ro.seeds))
        doc["static_rms_um"] = h.metrics["contour_rms_um"].mean(axis=1).tolist()
        doc["gains"] = {key: v for key, v in g.to_dict().items() if key != "tuning"}
    return doc


def judge_policy(directory: str | Path, task: str | None = None, seeds=EVAL_SEEDS,
                 truth: dict | None = None, iterations: int | None = None) -> dict[str, Any]:
    """The policy in the loop against the task's default gains, both judged as the leaderboard
    judges (``stage_env.score.judge``: the ranked score over ``score.horizon`` iterations, mean
    over ``seeds``), on the task's truth plant or ``truth`` overrides, on the same noise.

    Returns ``policy_score_um``, ``defaults_score_um``, ``ratio`` (policy / defaults),
    ``holds`` and ``defaults_holds``, ``diverged_runs``, ``noise_floor_um`` and, per
    iteration and run, ``shielded`` (the fraction of the policy's actions the shield moved),
    ``mapped`` (the fraction the robust map changed) and ``mean_map_fraction`` (the mean
    multiple of each action's offset from the defaults that was applied)."""
    pol = load_policy(directory)
    t = load_task(task or pol.manifest["task"])
    k = t.score.horizon if iterations is None else iterations
    ro = rollout(pol, t, seeds, k, truth=truth)
    j = judge(ro.metrics(), t.score, ro.noise_floor_um)
    h = learning_run(t.with_overrides(truth=truth) if truth else t, pol.scheme, iterations=k,
                     seeds=list(ro.seeds))
    jd = judge(h.metrics, t.score, ro.noise_floor_um)
    return {"task": t.name, "seeds": list(ro.seeds), "iterations": k, "truth": truth,
            "policy_score_um": j.get("score_um"), "defaults_score_um": jd.get("score_um"),
            "ratio": (j["score_um"] / jd["score_um"]) if "score_um" in j and "score_um" in jd
            else None,
            "holds": j.get("holds"), "defaults_holds": jd.get("holds"),
            "diverged_runs": int(ro.diverged.sum()), "noise_floor_um": ro.noise_floor_um,
            "shielded": float(ro.shielded.mean()), "mapped": float(ro.mapped.mean()),
            "mean_map_fraction": float(ro.map_fraction.mean())}


def write_report(doc: dict[str, Any], out: str | Path, stem: str = "rl_eval") -> list[Path]:
    """Table (md, csv), JSON and PNG of ``evaluate_policy``'s result, each written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    K = doc["iterations"]
    has_static = "static_rms_um" in doc
    rows = ["iteration,policy_rms_nm,baseline_rms_nm" + (",static_rms_nm" if has_static else "")
            + ",noise_floor_nm,reward"]
    md = [f"# RL policy on {doc['task']} ({doc['scheme']}), seeds {doc['seeds']}", "",
          f"Mean reward {doc['mean_reward']:.3f}; true contour RMS after {K} iterations "
          f"{doc['policy_rms_um'][-1] * 1e3:.2f} nm against the ILC baseline's "
          f"{doc['baseline_rms_um'][-1] * 1e3:.2f} nm (ratio {doc['final_ratio_to_baseline']:.3f}); "
          f"noise floor {doc['noise_floor_um'] * 1e3:.3f} nm; diverged runs {doc['diverged_runs']}.", "",
          "| iteration | policy (nm) | ILC baseline (nm) |" + (" static gains (nm) |" if has_static else "")
          + " reward |",
          "|---:|---:|---:|" + ("---:|" if has_static else "") + "---:|"]
    for k in range(K + 1):
        r = doc["reward_per_iteration"][k - 1] if k else 0.0
        st = [doc["static_rms_um"][k] * 1e3] if has_static else []
        vals = [doc["policy_rms_um"][k] * 1e3, doc["baseline_rms_um"][k] * 1e3, *st]
        rows.append(",".join([str(k)] + [f"{v:.4f}" for v in vals]
                             + [f"{doc['noise_floor_um'] * 1e3:.4f}", f"{r:.4f}"]))
        md.append(f"| {k} | " + " | ".join(f"{v:.2f}" for v in vals) + f" | {r:.3f} |")
    paths = [out / f"{stem}.md", out / f"{stem}.csv", out / f"{stem}.json", out / f"{stem}.png"]
    atomic_write(paths[0], "\n".join(md) + "\n")
    atomic_write(paths[1], "\n".join(rows) + "\n")
    atomic_write_json(paths[2], doc)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    it = np.arange(K + 1)
    ax.semilogy(it, np.asarray(doc["policy_rms_um"]) * 1e3, "o-", ms=3, label="RL policy (schedule)")
    ax.semilogy(it, np.asarray(doc["baseline_rms_um"]) * 1e3, "s-", ms=3, label="ILC baseline")
    if has_static:
        ax.semilogy(it, np.asarray(doc["static_rms_um"]) * 1e3, "^-", ms=3,
                    label="policy's static gain set")
    ax.axhline(doc["noise_floor_um"] * 1e3, color="k", ls="--", lw=1, label="noise floor")
    ax.set_xlabel("iteration")
    ax.set_ylabel("true contour RMS (nm)")
    ax.set_title(f"{doc['task']}: RL policy vs ILC, mean of {len(doc['seeds'])} unseen seeds")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(paths[3], lambda p: fig.savefig(p, format="png"))
    plt.close(fig)
    return paths
