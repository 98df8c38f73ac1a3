"""Where the error sits: per period of the trial, and per harmonic of the path in the window.

For one task, scheme and seed (truth plant, the task's default parameters), at a few
iterations: the contour RMS of the window, the tracking RMS (both axes) of each period of the
trial, and the window's contour error split by harmonic of the path (the RMS that each harmonic
contributes; ``mean``: the constant part; ``rest``: every harmonic above the fifth), whose
squares add up to the contour RMS's square::

    python -m benchmarks.error_location circle-200hz --scheme ilc --seed 101 --at 30,60,200

The window is whole periods, so the harmonics of the path fall on FFT bins.
"""

from __future__ import annotations

import argparse

import numpy as np

from stage_env.contour import contour_error
from stage_env.design import default_params
from stage_env.simulate import LearningRun, Simulator
from stage_env.tasks import load_task

HARMONICS = 5


def locate(task_name: str, scheme: str, seed: int, at: list[int]) -> list[dict]:
    """One record per iteration of ``at``: ``contour_nm``, ``periods_nm`` (tracking RMS per
    period), ``mean_nm``, ``harmonics_nm`` (1 ... ``HARMONICS``) and ``rest_nm``."""
    task = load_task(task_name)
    sim = Simulator(task)
    params = default_params(task, scheme)
    run = LearningRun(sim, scheme, [seed])
    n_p, lo, hi = sim.n_period, sim.measure.start, sim.measure.stop
    out = []
    for it in range(max(at) + 1):
        run.step(params)
        if it not in at:
            continue
        pos = run.record.position[0]
        e = sim.reference[:, :sim.n] - pos[:, :sim.n]
        periods = [1e3 * float(np.sqrt(np.mean(np.sum(e[:, k * n_p:(k + 1) * n_p] ** 2, axis=0))))
                   for k in range(sim.n // n_p)]
        eps = contour_error(sim.path, pos[:, lo:hi]).eps
        spec = np.fft.rfft(eps) / eps.size
        m = task.measure_periods  # harmonic h of the path is bin h m
        power = 2.0 * np.abs(spec) ** 2
        power[0] = np.abs(spec[0]) ** 2
        if eps.size % 2 == 0:
            power[-1] = np.abs(spec[-1]) ** 2
        harm = [float(np.sqrt(power[h * m])) for h in range(1, HARMONICS + 1)]
        used = {0, *(h * m for h in range(1, HARMONICS + 1))}
        rest = float(np.sqrt(sum(p for i, p in enumerate(power) if i not in used)))
        out.append({"iteration": it, "contour_nm": 1e3 * float(np.sqrt(np.mean(eps ** 2))),
                    "periods_nm": periods, "mean_nm": 1e3 * float(np.sqrt(power[0])),
                    "harmonics_nm": [1e3 * h for h in harm], "rest_nm": 1e3 * rest})
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("--scheme", default="ilc")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--at", default="30,60,200", help="iterations, comma-separated")
    a = ap.parse_args(argv)
    at = [int(x) for x in a.at.split(",")]
    f = load_task(a.task).trajectory.freq_hz
    hs = " / ".join(f"{h * f:g}" for h in range(1, HARMONICS + 1))
    print(f"| iteration | contour (nm) | tracking per period (nm) | window: mean / {hs} Hz / rest "
          "(nm) |")
    print("|---:|---:|---|---|")
    for r in locate(a.task, a.scheme, a.seed, at):
        per = " / ".join(f"{v:.3g}" for v in r["periods_nm"])
        har = " / ".join(f"{v:.2f}" for v in [r["mean_nm"], *r["harmonics_nm"], r["rest_nm"]])
        print(f"| {r['iteration']} | {r['contour_nm']:.2f} | {per} | {har} |")


if __name__ == "__main__":
    main()
