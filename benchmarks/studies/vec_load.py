"""The native vector environment's speed, quiet and beside another multi-threaded process.

``python -m benchmarks.studies.vec_load [--repeats 5] [--seconds 120]`` measures learning iterations
per second of ``gym.make_vec("stage_env/FlexureStage-v5", num_envs=64,
vectorization_mode="vector_entry_point")`` on ``circle-200hz`` (zero actions, 200-step blocks
after a warm-up, the median of ``--repeats`` blocks), each case in a fresh process with
``NUMBA_NUM_THREADS`` 2 (every core of this machine) and each of the engine's thread modes
(``STAGE_ENV_THREADS``: ``auto``, the default, which measures and holds the faster of two
threads and one; ``all``; ``one``; ``stage_env.threads``), first alone, then beside a load: a
second process that multiplies 1000 x 1000 matrices with two OpenBLAS threads for as long as the
case runs (what a user's own RL code meets when it shares the machine with other work).

Prints a Markdown table: mode, quiet, under load, and the ratio of each to ``all`` quiet.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from stage_env.threads import MODES

CASE = r"""
import json, sys, time
import gymnasium as gym
import numpy as np
import stage_env  # noqa: F401

repeats, steps = int(sys.argv[1]), int(sys.argv[2])
venv = gym.make_vec("stage_env/FlexureStage-v5", num_envs=64, vectorization_mode="vector_entry_point")
venv.reset(seed=0)
a = np.zeros(venv.action_space.shape, dtype=np.float32)
for _ in range(60):  # warm-up: compiled kernels, caches
    venv.step(a)
rates = []
for _ in range(repeats):
    t0 = time.perf_counter()
    for _ in range(steps):
        venv.step(a)
    rates.append(64 * steps / (time.perf_counter() - t0))
print(json.dumps(rates))
"""

LOAD = r"""
import time
import numpy as np
a = np.random.default_rng(0).standard_normal((1000, 1000))
end = time.monotonic() + float(__import__("sys").argv[1])
while time.monotonic() < end:
    a = a @ a
    a /= np.abs(a).max()
"""


def run_case(mode: str, load: bool, repeats: int, steps: int, seconds: float) -> list[float]:
    """Learning iterations per second of each block, in a fresh process."""
    env = dict(os.environ, NUMBA_NUM_THREADS="2", STAGE_ENV_THREADS=mode, OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    hog = None
    if load:
        hog = subprocess.Popen([sys.executable, "-c", LOAD, str(seconds)],
                               env=dict(os.environ, OPENBLAS_NUM_THREADS="2", OMP_NUM_THREADS="2"))
        time.sleep(1.0)  # the load is running before the case starts
    try:
        out = subprocess.run([sys.executable, "-c", CASE, str(repeats), str(steps)], env=env,
                             capture_output=True, text=True, check=True, timeout=600)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    return json.loads(out.stdout.strip().splitlines()[-1])


def median(v: list[float]) -> float:
    s = sorted(v)
    return s[len(s) // 2] if len(s) % 2 else 0.5 * (s[len(s) // 2 - 1] + s[len(s) // 2])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.studies.vec_load")
    p.add_argument("--repeats", type=int, default=5, help="timed blocks per case (default 5)")
    p.add_argument("--steps", type=int, default=200, help="vector steps per block (default 200)")
    p.add_argument("--seconds", type=float, default=120.0,
                   help="how long the load process runs at most (default 120)")
    a = p.parse_args(argv)
    if a.repeats < 1 or a.steps < 1 or a.seconds <= 0:
        print("vec_load: --repeats and --steps must be >= 1 and --seconds > 0", file=sys.stderr)
        return 2
    res = {}
    for mode in MODES:
        for load in (False, True):
            res[mode, load] = median(run_case(mode, load, a.repeats, a.steps, a.seconds))
    ref = res["all", False]
    print("| thread mode | quiet (it/s) | beside a 2-thread BLAS process (it/s) | quiet / all quiet"
          " | loaded / all quiet |")
    print("|---|---:|---:|---:|---:|")
    for mode in MODES:
        q, ld = res[mode, False], res[mode, True]
        print(f"| {mode} | {q:,.0f} | {ld:,.0f} | {q / ref:.2f} | {ld / ref:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
