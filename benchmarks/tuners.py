"""Tuners side by side: each tunes on the nominal model (its own seeds), then every gain set is
scored (``stage_env.score``, over the task's 200 iterations) on the task's truth plant on seeds
it never saw, and on a robustness plant (15 % gain mismatch, a 2 kHz mode, 1 % coupling).

``python -m benchmarks.tuners [--tasks circle-200hz,square] [--methods default,random,cvxpy]
[--out DIR]`` prints a Markdown table and writes ``tuners.md`` / ``tuners.json`` into DIR
(atomically). The reference row is the task's default ``ilc+nlccilc`` gains.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

from stage_env.atomic import atomic_write
from stage_env.lifted import radius_text
from stage_env.runs import learning_run
from stage_env.tasks import load_task
from tuning import METHODS, get_tuner

EVAL_SEEDS = (0, 1, 2, 3, 4)
ROBUST_TRUTH = {"preset": "nominal", "gain_scale_x": 1.15, "gain_scale_y": 1.15,
                "flexible_mode_hz": 2000.0, "coupling": 0.01}


def run(tasks, methods, scheme="ilc+nlccilc", out: Path | None = None) -> list[dict]:
    rows = []
    for task in tasks:
        t = load_task(task)
        k = t.score.horizon
        ref = learning_run(t, scheme, None, k, EVAL_SEEDS).judge()
        for method in methods:
            print(f"tuning {task} with {method} ...", file=sys.stderr, flush=True)
            g = get_tuner(method).tune(task, scheme, seed=0)
            j = learning_run(t, scheme, g, k, EVAL_SEEDS).judge()
            rob = learning_run(t.with_overrides(truth=ROBUST_TRUTH), scheme, g, k, [0]).judge()
            rec = g.tuning
            rows.append({
                "task": task, "method": method, "score_nm": 1e3 * j["score_um"],
                "ratio_to_default": j["score_um"] / ref["score_um"],
                "contour_rms_at_iteration_nm": 1e3 * j["contour_rms_at_iteration_um"],
                "contour_rms_at_horizon_nm": 1e3 * j["contour_rms_at_horizon_um"],
                "tracking_rms_at_horizon_nm": [1e3 * v for v in j["tracking_rms_at_horizon_um"]],
                "holds": j["holds"],
                "robust_score_nm": 1e3 * rob["score_um"], "robust_holds": rob["holds"],
                "wall_time_s": rec["wall_time_s"], "trials_used": rec["trials_used"],
                "rho": rec["certificate"]["rho"], "norm2": rec["certificate"]["norm2"],
                # where ARPACK could not resolve rho (long trials): its weighted-norm bound
                "rho_bound": rec["certificate"].get("rho_bound"),
                "gains": {k: v for k, v in g.to_dict().items() if k != "tuning"},
            })
    lines = [
        f"Scheme `{scheme}`; the score of `stage_env.score` (worst per-trial score over "
        "iterations 30 ... 200) on the truth plant, mean over "
        f"seeds {list(EVAL_SEEDS)} (unseen by the tuners); ratio to the task's default gains' "
        "score; contour RMS at 30 and 200 and tracking RMS at 200 (x / y); whether it holds; the "
        "robustness plant (15 % gain, a 2 kHz mode, 1 % coupling): score over 200 iterations, "
        f"seed 0. Machine: {platform.machine()}, {os.cpu_count()} cores.",
        "",
        "| task | method | score (nm) | / default | contour @30 (nm) | contour @200 (nm) | "
        "tracking @200 (nm) | holds | robust score (nm) | robust holds | tuning time (s) | "
        "trials | rho | norm2 |",
        "|---|---|---:|---:|---:|---:|---:|---|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        n2 = "n/a" if r["norm2"] is None else f"{r['norm2']:.4f}"
        rho = radius_text(r, "rho")
        tx, ty = r["tracking_rms_at_horizon_nm"]
        lines.append(
            f"| {r['task']} | {r['method']} | {r['score_nm']:.2f} | {r['ratio_to_default']:.2f} | "
            f"{r['contour_rms_at_iteration_nm']:.2f} | {r['contour_rms_at_horizon_nm']:.2f} | "
            f"{tx:.1f} / {ty:.1f} | {r['holds']} | {r['robust_score_nm']:.1f} | "
            f"{r['robust_holds']} | {r['wall_time_s']:.1f} | {r['trials_used']} | {rho} | {n2} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "tuners.md", text)
        atomic_write(out / "tuners.json", json.dumps(rows, indent=2))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="circle-200hz,square")
    ap.add_argument("--methods", default="default,random,cvxpy",
                    help="comma-separated methods of tuning.METHODS, or all: every one but rl "
                         "(benchmarks.rl runs it)")
    ap.add_argument("--scheme", default="ilc+nlccilc")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    methods = ([m for m in METHODS if m != "rl"] if a.methods == "all" else a.methods.split(","))
    run(a.tasks.split(","), methods, a.scheme, Path(a.out) if a.out else None)


if __name__ == "__main__":  # pragma: no cover
    main()
