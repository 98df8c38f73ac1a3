"""Tuners side by side: each tunes on the nominal model (its own seeds), then every gain set is
evaluated on the task's truth plant on seeds it never saw, and for 100 iterations on a
robustness plant (15 % gain mismatch, a 2 kHz mode, 1 % coupling).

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
from stage_env.simulate import learning_run
from stage_env.tasks import load_task
from tuning import get_tuner

EVAL_SEEDS = (0, 1, 2, 3, 4)
ROBUST_TRUTH = {"preset": "nominal", "gain_scale_x": 1.15, "gain_scale_y": 1.15,
                "flexible_mode_hz": 2000.0, "coupling": 0.01}


def run(tasks, methods, scheme="ilc+nlccilc", out: Path | None = None) -> list[dict]:
    rows = []
    for task in tasks:
        ref = learning_run(task, scheme, None, 30, EVAL_SEEDS).final()["contour_rms_um"].mean()
        for method in methods:
            print(f"tuning {task} with {method} ...", file=sys.stderr, flush=True)
            g = get_tuner(method).tune(task, scheme, seed=0)
            h = learning_run(task, scheme, g, 30, EVAL_SEEDS)
            rms = float(h.final()["contour_rms_um"].mean())
            rob = learning_run(load_task(task).with_overrides(truth=ROBUST_TRUTH), scheme, g, 100,
                               [0])
            rec = g.tuning
            rows.append({
                "task": task, "method": method, "contour_rms_nm": 1e3 * rms,
                "ratio_to_default": rms / float(ref),
                "diverged": bool(h.diverged.any()),
                "robust_100_diverged": bool(rob.diverged.any()),
                "robust_100_final_nm": 1e3 * float(rob.final()["contour_rms_um"][0]),
                "wall_time_s": rec["wall_time_s"], "trials_used": rec["trials_used"],
                "rho": rec["certificate"]["rho"], "norm2": rec["certificate"]["norm2"],
                # where ARPACK could not resolve rho (long trials): its weighted-norm bound
                "rho_bound": rec["certificate"].get("rho_bound"),
                "gains": {k: v for k, v in g.to_dict().items() if k != "tuning"},
            })
    lines = [
        f"Scheme `{scheme}`; true contour RMS after 30 iterations on the truth plant, mean over "
        f"seeds {list(EVAL_SEEDS)} (unseen by the tuners); ratio to the task's default gains; "
        "robustness plant: 100 iterations, seed 0. Machine: "
        f"{platform.machine()}, {os.cpu_count()} cores.",
        "",
        "| task | method | contour RMS (nm) | / default | diverged | robust 100 it. (nm) | "
        "robust diverged | tuning time (s) | trials | rho | norm2 |",
        "|---|---|---:|---:|---|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        n2 = "n/a" if r["norm2"] is None else f"{r['norm2']:.4f}"
        rho = radius_text(r, "rho")
        lines.append(
            f"| {r['task']} | {r['method']} | {r['contour_rms_nm']:.2f} | "
            f"{r['ratio_to_default']:.2f} | {r['diverged']} | {r['robust_100_final_nm']:.1f} | "
            f"{r['robust_100_diverged']} | {r['wall_time_s']:.1f} | {r['trials_used']} | "
            f"{rho} | {n2} |"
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
    ap.add_argument("--methods", default="default,random,cvxpy")
    ap.add_argument("--scheme", default="ilc+nlccilc")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    run(a.tasks.split(","), a.methods.split(","), a.scheme, Path(a.out) if a.out else None)


if __name__ == "__main__":  # pragma: no cover
    main()
