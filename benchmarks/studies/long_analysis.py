"""Matrix-free against dense analysis on a long trial, and the conditioning of rho.

``python -m benchmarks.studies.long_analysis [--samples 4000] [--dense] [--sensitivity]``

- times ``analyze`` on a 5 Hz circle of one period (``--samples`` per axis: 4000 by default, so M
  is 8000 x 8000) by the matrix-free route and, with ``--dense``, by dense LAPACK (minutes);
- with ``--sensitivity``, shows how much ``rho`` moves when M is perturbed by a random matrix of
  norm 1e-15 ||M|| (dense, at 1000 and 2000 samples per axis): the conditioning that limits any
  double-precision eigenvalue method;
- with ``--random-gains K``, compares the matrix-free radius with the dense one on K random gain
  sets (uniform gain actions of ``FlexureStage-v5``, ki 0, schemes ``ilc`` and ``ilc+ccilc``, 600 samples
  per axis); where the two fall on different sides of 1 it also prints the growth per iteration
  of ``M^k v`` (the iterated filters, from a random start), which is what the learning does in
  floating point.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from stage_env.design import default_params
from stage_env.lifted import LiftedSystem, analyze, radius_text
from stage_env.plant import FS_HZ
from stage_env.simulate import Simulator
from stage_env.tasks import load_task


def _sim(samples: int) -> Simulator:
    t = load_task("circle-5hz").with_overrides(trajectory={"periods": 1, "freq_hz": FS_HZ / samples})
    return Simulator(t)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=4000)
    ap.add_argument("--dense", action="store_true")
    ap.add_argument("--sensitivity", action="store_true")
    ap.add_argument("--random-gains", type=int, default=0, metavar="K")
    a = ap.parse_args(argv)
    sim = _sim(a.samples)
    for route in ["matrix-free"] + (["dense"] if a.dense else []):
        t0 = time.perf_counter()
        r = analyze(sim.model, "ilc", route=route)
        print(f"N = {sim.n} per axis, {route}: {time.perf_counter() - t0:.1f} s, "
              f"rho = {radius_text(r, 'rho', '.10f')}, norm2 = {radius_text(r, 'norm2', '.12f')}",
              flush=True)
        for note in r.get("notes", []):
            print(f"  note: {note}", flush=True)
    if a.sensitivity:
        rng = np.random.default_rng(0)
        for n in (1000, 2000):
            s = _sim(n)
            M = LiftedSystem(s.model, "ilc", default_params(s.task, "ilc")).M_dense()
            r0 = np.abs(np.linalg.eigvals(M)).max()
            rs = []
            for _ in range(3):
                E = rng.standard_normal(M.shape)
                E *= 1e-15 * np.linalg.norm(M, 2) / np.linalg.norm(E, 2)
                rs.append(np.abs(np.linalg.eigvals(M + E)).max())
            print(f"N = {n} per axis: rho = {r0:.8f}; perturbed by 1e-15 ||M||: "
                  f"{', '.join(f'{v:.8f}' for v in rs)}; spread {(max(rs) - min(rs)) / r0:.1e}",
                  flush=True)
    if a.random_gains:
        random_gains(a.random_gains)


def random_gains(count: int, samples: int = 600) -> None:
    """Matrix-free against dense radius on ``count`` random gain sets (see the module doc)."""
    from stage_env import lifted
    from stage_env.params import actions_to_rows, array_to_gains

    s = _sim(samples)
    rng = np.random.default_rng(1)
    off = wrong = unresolved = total = 0
    t_mf = t_d = 0.0
    for _ in range(count):
        # eight gain components of the action and its ki at -1 (ki 0: the paper's PD law)
        a = np.append(rng.uniform(-1, 1, (1, 8)), [[-1.0]], axis=1)
        g = array_to_gains(actions_to_rows(a, "ilc+nlccilc")[0], "ilc+nlccilc", 2)
        for scheme in ("ilc", "ilc+ccilc"):
            ls = LiftedSystem(s.model, scheme, g)
            t0 = time.perf_counter()
            d = float(np.abs(np.linalg.eigvals(ls.M_dense())).max())
            t1 = time.perf_counter()
            try:
                m = lifted._rho_matrix_free(ls)
            except RuntimeError:
                m = None
            t_mf += time.perf_counter() - t1
            t_d += t1 - t0
            total += 1
            if m is None:
                unresolved += 1
                continue
            off += abs(m - d) > 1e-3 * d
            if (m < 1.0) != (d < 1.0):
                wrong += 1
                v = np.random.default_rng(5).standard_normal(2 * s.n)
                logs = []
                for _ in range(20000):
                    v = ls.matvec(v)
                    nv = np.linalg.norm(v)
                    logs.append(np.log(nv))
                    v /= nv
                print(f"  {scheme}: dense {d:.5f}, matrix-free {m:.5f}, growth of M^k v per "
                      f"iteration over k = 10,000-20,000: {np.exp(np.mean(logs[10000:])):.5f}")
    print(f"{total} radii at N = {samples} per axis: {off} differ from dense by more than 1e-3, "
          f"{wrong} on the other side of 1, {unresolved} not resolved; dense {t_d:.1f} s, "
          f"matrix-free {t_mf:.1f} s", flush=True)


if __name__ == "__main__":  # pragma: no cover
    main()
