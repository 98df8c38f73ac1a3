"""The learning law's cost in one tree: one learning iteration of circle-200hz
(``LearningRun.step``, the task's default ``ilc`` gains; median of 9 blocks of 200 iterations after
20 warm-up iterations) and ``analyze`` (rho + norm2, ``ilc+nlccilc``) of circle-200hz and square
(median of 3 after one warm-up), printed as one JSON line.

Compare two trees by running this file in each, alternately, with nothing else running:
``python -m benchmarks.studies.law_speed`` here, and
``PYTHONPATH=OTHER python THIS/benchmarks/studies/law_speed.py`` from the other tree's root
``OTHER`` (which need not have the file).
"""
import json
import time

import numpy as np

from stage_env.design import default_params
from stage_env.lifted import analyze
from stage_env.simulate import LearningRun, Simulator
from stage_env.tasks import load_task


def main() -> None:
    out = {}
    task = load_task("circle-200hz")
    sim = Simulator(task)
    g = default_params(task, "ilc")
    run = LearningRun(sim, "ilc", [0])
    for _ in range(20):
        run.step(g)
    ts = []
    for _ in range(9):
        t0 = time.perf_counter()
        for _ in range(200):
            run.step(g)
        ts.append((time.perf_counter() - t0) / 200)
    out["step_ms"] = 1e3 * float(np.median(ts))
    for name in ("circle-200hz", "square"):
        analyze(name, "ilc+nlccilc")
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            a = analyze(name, "ilc+nlccilc")
            ts.append(time.perf_counter() - t0)
        out[f"analyze_{name}_s"] = float(np.median(ts))
        out[f"rho_{name}"] = a["rho"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
