"""Does a learning function with more preview pay? The design rule's measure, per lead.

A lead of ``l`` samples is ``(L e)(k) = kp e(k + l) + kd (e(k + l) - e(k + l - 1))`` (1: the
paper's law, the one the project runs), i.e. the PD part of ``L(z)`` times ``z^(l - 1)``. For
each lead, over the design rule's candidates (``stage_env.design.CANDIDATES`` widened to cutoffs
of 600-2400 Hz and kd up to 32), this prints how many meet the robust monotone condition
(``design.RobustCondition``'s peak at most ``1 - MARGIN``), the highest Q cutoff among them, and
the best predicted error after 30 trials (``design.predicted_error``) with its parameters::

    python -m benchmarks.studies.lead [TASK ...]      # default: circle-200hz square

A lead would pay if it lowered the best predicted error or let a higher cutoff meet the
condition. The condition's limit is ``W |Q L P|`` at the unmodelled mode (1.5 kHz), which a
phase advance does not change.
"""

from __future__ import annotations

import itertools
import sys

import numpy as np

from stage_env import design
from stage_env.simulate import Simulator
from stage_env.tasks import load_task

LEADS = (1, 2, 3, 4)
CUTOFFS_HZ = (600.0, 800.0, 1000.0, 1200.0, 1500.0, 1800.0, 2400.0)
KD = (0.0, 2.0, 5.0, 8.0, 12.0, 16.0, 24.0, 32.0)


def lead_table(name: str) -> list[dict]:
    """One row per lead for task ``name`` (see the module)."""
    task = load_task(name)
    nominal = Simulator(task.with_nominal_truth())
    model = nominal.model
    fb, fs, ts = task.feedback, model.fs_hz, model.ts_s
    w_h, e0 = design.pi_harmonics(model, nominal)
    grid = task.uncertainty.grid(fs)
    p_grid, p_h = design.process_response(model, grid), design.process_response(model, w_h)
    weight = task.uncertainty.weight(grid * fs / (2 * np.pi))
    sigma = task.noise.measurement_std_um
    q_of = {(fq, order): (design._q_response(fq, fs, grid, order),
                          design._q_response(fq, fs, w_h, order))
            for fq in CUTOFFS_HZ for order in design.CANDIDATES["q_order"]}
    rows = []
    for lead in LEADS:
        ok = []
        for order, fq, kp_r, kd_r, ki_r in itertools.product(
                design.CANDIDATES["q_order"], CUTOFFS_HZ, design.CANDIDATES["kp"], KD,
                design.CANDIDATES["ki"]):
            if fq >= design.Q_MAX_NYQUIST_FRACTION * fs:
                continue
            kp, kd, ki = kp_r * fb.kp, kd_r * fb.kp, ki_r * fb.ki

            def learning(w, kp=kp, kd=kd, ki=ki, lead=lead):
                z = np.exp(1j * w)
                return ((kp + kd) * z - kd) * z ** (lead - 1) + ki * ts * z / (1 - 1 / z)

            q_grid, q_h = q_of[(fq, order)]
            l_grid, l_h = learning(grid), learning(w_h)
            peak = max(float(np.max(q_grid * (np.abs(1 - l_grid * p) + weight * np.abs(l_grid * p))))
                       for p in p_grid)
            if peak > 1 - design.MARGIN:
                continue
            pred = design.predicted_error(e0, (q_h, q_grid), [(l_h * p_h[a], l_grid * p_grid[a])
                                                              for a in range(2)], sigma, 30)
            ok.append((pred, fq, order, kp_r, kd_r, ki_r))
        best = min(ok)
        rows.append({"task": name, "lead": lead, "candidates": len(ok),
                     "highest_cutoff_hz": max(r[1] for r in ok), "best_nm": 1e3 * best[0],
                     "best": dict(zip(("q_cutoff_hz", "q_order", "kp", "kd", "ki"), best[1:],
                                      strict=True))})
    return rows


def main(argv: list[str] | None = None) -> None:
    names = (argv if argv is not None else sys.argv[1:]) or ["circle-200hz", "square"]
    print("| task | lead | candidates that hold | highest cutoff [Hz] | best predicted [nm] "
          "| its Q, kp, kd, ki (x feedback) |")
    print("|---|---|---|---|---|---|")
    for name in names:
        for r in lead_table(name):
            b = r["best"]
            print(f"| {r['task']} | {r['lead']} | {r['candidates']} | {r['highest_cutoff_hz']:.0f} "
                  f"| {r['best_nm']:.2f} | order {b['q_order']} at {b['q_cutoff_hz']:.0f} Hz, "
                  f"{b['kp']:g}, {b['kd']:g}, {b['ki']:.3g} |")


if __name__ == "__main__":
    main()
