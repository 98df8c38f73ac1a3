"""Where the error sits: per period of the trial, and per harmonic of the path in the window.

For one task, scheme and seed (truth plant, the task's default parameters, or with
``--policy DIR`` the gains an RL policy chooses in the loop, iteration by iteration), at a few
iterations: the contour RMS of the window, the tracking RMS (both axes) of each period of the
trial, and the window's contour error split by harmonic of the path (the RMS that each harmonic
contributes; ``mean``: the constant part; ``rest``: every harmonic above the fifth), whose
squares add up to the contour RMS's square::

    python -m benchmarks.studies.error_location circle-200hz --scheme ilc --seed 101 --at 30,60,200
    python -m benchmarks.studies.error_location circle-200hz --policy docs/rl/circle-200hz-ppo/policy

A policy's run is replayed from its schedule (``tuning.rl.policy.rollout`` on the same seed,
then the same gains one iteration at a time), and the replay is checked against the rollout's
contour RMS.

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


def locate(task_name: str, scheme: str, seed: int, at: list[int],
           schedule: list | None = None) -> list[dict]:
    """One record per iteration of ``at``: ``contour_nm``, ``periods_nm`` (tracking RMS per
    period), ``mean_nm``, ``harmonics_nm`` (1 ... ``HARMONICS``) and ``rest_nm``, with the
    task's default parameters of ``scheme`` or, with ``schedule``, the parameters of learning
    iteration ``i`` from ``schedule[i - 1]`` (at least ``max(at)`` entries)."""
    task = load_task(task_name)
    sim = Simulator(task)
    params = default_params(task, scheme)
    if schedule is not None and len(schedule) < max(at):
        raise ValueError(f"a schedule of {len(schedule)} iterations does not reach {max(at)}")
    run = LearningRun(sim, scheme, [seed])
    n_p, lo, hi = sim.n_period, sim.measure.start, sim.measure.stop
    out = []
    for it in range(max(at) + 1):
        run.step(params if schedule is None or it == 0 else schedule[it - 1])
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


def policy_schedule(policy_dir: str, task_name: str, seed: int, iterations: int,
                    check_at: list[int]) -> tuple[str, list]:
    """The scheme and the gain schedule of the RL policy in ``policy_dir`` in the loop on
    ``task_name``'s truth plant, run seed ``seed``, for ``iterations`` iterations; raises if the
    replay of that schedule does not give the rollout's contour RMS at ``check_at``."""
    from tuning.rl.policy import load_policy, rollout

    pol = load_policy(policy_dir)
    r = rollout(pol, task_name, [seed], iterations=iterations)
    q_order = default_params(load_task(task_name), pol.scheme).q_order
    schedule = r.schedule(0, pol.scheme, q_order)
    replay = locate(task_name, pol.scheme, seed, check_at, schedule)
    for rec in replay:
        want = 1e3 * r.rms_um[rec["iteration"], 0]
        if abs(rec["contour_nm"] - want) > 1e-6 * want:
            raise RuntimeError(f"the replay gives {rec['contour_nm']:.6g} nm at iteration "
                               f"{rec['iteration']}, the policy's run {want:.6g} nm")
    return pol.scheme, schedule


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task")
    ap.add_argument("--scheme", default="ilc")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--at", default="30,60,200", help="iterations, comma-separated")
    ap.add_argument("--policy", default=None, help="an RL policy directory: its gains in the loop")
    a = ap.parse_args(argv)
    at = [int(x) for x in a.at.split(",")]
    scheme, schedule = a.scheme, None
    if a.policy is not None:
        try:
            scheme, schedule = policy_schedule(a.policy, a.task, a.seed, max(at), at)
        except (ValueError, OSError) as exc:
            ap.error(str(exc).splitlines()[0])
    f = load_task(a.task).trajectory.freq_hz
    hs = " / ".join(f"{h * f:g}" for h in range(1, HARMONICS + 1))
    print(f"| iteration | contour (nm) | tracking per period (nm) | window: mean / {hs} Hz / rest "
          "(nm) |")
    print("|---:|---:|---|---|")
    for r in locate(a.task, scheme, a.seed, at, schedule):
        per = " / ".join(f"{v:.3g}" for v in r["periods_nm"])
        har = " / ".join(f"{v:.2f}" for v in [r["mean_nm"], *r["harmonics_nm"], r["rest_nm"]])
        print(f"| {r['iteration']} | {r['contour_nm']:.2f} | {per} | {har} |")


if __name__ == "__main__":
    main()
