"""Speed figures, each beside its baseline, measured in one run.

``python -m benchmarks.speed [--repeats R]`` prints a Markdown table:

1. one learning iteration of ``circle-200hz`` (trial + metrics + update, 1 run), compiled kernel
   vs the NumPy reference recursion;
2. batched learning iterations (64 runs per call), per run-iteration;
3. the convergence numbers (rho, norm2) of M for ``circle-200hz`` (N = 500 per axis), dense
   LAPACK vs matrix-free ARPACK, and matrix-free for ``circle-5hz`` (N = 8000 per axis).

Each figure is the median of ``repeats`` timings (default 7) after one warm-up call.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from stage_env.gains import GainSet
from stage_env.lifted import analyze
from stage_env.simulate import LearningRun, Simulator


def _median_time(fn, repeats: int, inner: int = 1) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        ts.append((time.perf_counter() - t0) / inner)
    return statistics.median(ts)


def iteration_time(fast: bool, runs: int, repeats: int, inner: int) -> float:
    sim = Simulator("circle-200hz", fast=fast)
    run = LearningRun(sim, "ilc+nlccilc", range(runs))
    g = sim.task.gains_for("ilc+nlccilc")
    run.step(g)
    return _median_time(lambda: run.step(g), repeats, inner)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    r = args.repeats
    rows = []
    fast1 = iteration_time(True, 1, r, 200)
    ref1 = iteration_time(False, 1, r, 5)
    rows.append(("one learning iteration, circle-200hz, 1 run", f"{fast1 * 1e3:.3f} ms",
                 f"{ref1 * 1e3:.2f} ms (NumPy reference)", f"{ref1 / fast1:.0f}x",
                 f"{1 / fast1:,.0f} iterations/s"))
    fast64 = iteration_time(True, 64, r, 20)
    rows.append(("learning iteration, circle-200hz, 64 runs per call", f"{fast64 * 1e3:.2f} ms",
                 f"{64 * fast1 * 1e3:.2f} ms (64 single-run calls)", f"{64 * fast1 / fast64:.1f}x",
                 f"{64 / fast64:,.0f} run-iterations/s"))
    sim = Simulator("circle-200hz")
    g = GainSet(**{**sim.task.gains_for("ilc+nlccilc").to_dict(), "alpha": 0.0})
    dense = _median_time(lambda: analyze(sim, "ilc+ccilc", g, route="dense"), max(3, r // 2))
    mfree = _median_time(lambda: analyze(sim, "ilc+ccilc", g, route="matrix-free"), r)
    rows.append(("rho + norm2 of M, circle-200hz (1000 x 1000)", f"{mfree:.3f} s (matrix-free)",
                 f"{dense:.3f} s (dense LAPACK)", f"{dense / mfree:.1f}x", ""))
    sim5 = Simulator("circle-5hz")
    g5 = GainSet(**{**sim5.task.gains_for("ilc+nlccilc").to_dict(), "alpha": 0.0})
    m5 = _median_time(lambda: analyze(sim5, "ilc+ccilc", g5, route="matrix-free"), 3)
    rows.append(("rho + norm2 of M, circle-5hz (16000 x 16000)", f"{m5:.2f} s (matrix-free)",
                 "dense: not run (minutes, 2 GB)", "", ""))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, NumPy {np.__version__}; median of {r} runs\n")
    print("| what | this code | baseline | ratio | rate |")
    print("|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":  # pragma: no cover
    main()
