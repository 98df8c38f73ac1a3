"""Speed figures, each beside its baseline where one exists, measured in one run.

``python -m benchmarks.speed [--repeats R] [--long]`` (or ``make speed``) prints a Markdown
table:

1. one learning iteration of ``circle-200hz`` (trial + metrics + update, 1 run): compiled kernels
   against the plain references (NumPy update, scalar trial recursion, NumPy nearest point);
2. learning iterations with 64 runs per call, per run-iteration, against 64 single-run calls;
   the engine behind the environments (agent and ILC baseline trial per run), 1 and 64 runs:
   the fused compiled step against the plain references by separate batch calls;
3. ``FlexureStage-v5`` on ``circle-200hz``: steps per second of the single environment (ILC
   baseline included), and learning iterations per second of the native vector environment with
   64 runs (each timing one whole 30-step run, its restart of all 64 runs included), against 64
   single environments stepped one after the other;
4. scoring a gain set (``stage_env.score``): 200 learning iterations on 5 seeds of
   ``circle-200hz``, the run and its judgement;
5. ``rho`` + ``norm2`` of M for ``circle-200hz`` (N = 500 per axis): dense LAPACK against the
   matrix-free route; with ``--long`` also the matrix-free route on ``circle-5hz`` (N = 8000 per
   axis, where dense needs minutes);
6. one ``noilc`` and one ``ccnoilc`` update (``stage_env.noilc``, the designed weights) on
   ``circle-200hz``, ``noilc`` against the dense solve with its Cholesky factor precomputed, on
   ``circle-5hz`` and on a 1 s trial (20000 samples per axis);
7. the cost per sample of one learning iteration on a Lissajous figure and a sampled path
   (polylines: the compiled nearest point on their segments' grid) against ``circle-5hz``'s;
8. identification (``stage-ilc excite`` then ``stage-ilc identify --order 4``, in process): the
   experiment on ``circle-200hz``'s truth, and the CSV read, estimate, fits, ``[uncertainty]``
   and Bode plot of its record, for records of 2 s and 10 s at 20 kHz.

Each figure is the median of ``repeats`` timings (default 7) after one warm-up call.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

from stage_env.contour import contour_error
from stage_env.design import default_params
from stage_env.gains import GainSet
from stage_env.lifted import analyze
from stage_env.runs import learning_run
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
    g = default_params(sim.task, "ilc+nlccilc")
    run.step(g)
    return _median_time(lambda: run.step(g), repeats, inner)


def engine_time(fast: bool, runs: int, repeats: int, inner: int) -> float:
    """Seconds per ``EnvBatch.step`` (``ilc+nlccilc`` at the default gains, ``runs`` agent runs
    and their ``runs`` ILC baseline runs): the fused step or the plain references."""
    from stage_env.envs.batch import EnvBatch

    eng = EnvBatch("circle-200hz", "ilc+nlccilc", runs, 10**9, fast=fast)
    a = np.tile(eng.gains_to_action(default_params(eng.task, "ilc+nlccilc")), (runs, 1))
    idx = np.arange(runs)
    eng.start(idx, idx)
    return _median_time(lambda: eng.step(idx, a), repeats, inner)


def env_times(repeats: int) -> tuple[float, float, float]:
    """Seconds per step: single env (step + reset), vector env of 64, 64 single envs."""
    import gymnasium as gym

    import stage_env  # noqa: F401

    env = gym.make("stage_env/FlexureStage-v5").unwrapped
    env.reset(seed=0)
    a = env.gains_to_action(env.baseline_gains)

    def single():
        env.step(a)
        env.reset()

    t_single = _median_time(single, repeats, 200)
    venv = gym.make_vec("stage_env/FlexureStage-v5", num_envs=64,
                        vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    acts = np.tile(a, (64, 1))
    # each timing spans one whole run of 30 steps (iterations_per_run), so every sample holds
    # exactly one restart of the 64 runs (new noise streams and their PI-only first trial)
    t_vec = _median_time(lambda: venv.step(acts), repeats, venv.unwrapped.iterations_per_run)
    envs = [gym.make("stage_env/FlexureStage-v5").unwrapped for _ in range(64)]
    for i, e in enumerate(envs):
        e.reset(seed=i)

    def loop():
        for e in envs:
            e.step(a)
            e.reset()

    t_loop = _median_time(loop, max(3, repeats // 2), 2)
    return t_single, t_vec, t_loop


def noilc_rows(repeats: int) -> list[tuple[str, ...]]:
    """One ``noilc`` update (both axes) and one ``ccnoilc`` update, each task's designed
    weights (what runs by default), on ``circle-200hz`` (500 samples per axis; ``noilc``
    against the dense lifted solve of the same normal equations with their Cholesky factor
    precomputed), ``circle-5hz`` (8000) and a 1 s trial of it (5 periods, 20000)."""
    from stage_env.tasks import load_task

    one_s = load_task("circle-5hz").with_overrides(trajectory={"periods": 5})
    return (_noilc_rows("circle-200hz", repeats, dense=True) + _noilc_rows("circle-5hz", repeats)
            + _noilc_rows(one_s, repeats))


def _noilc_rows(task, repeats: int, dense: bool = False) -> list[tuple[str, ...]]:
    from stage_env.feedback import closed_loop
    from stage_env.noilc import Process, ccnoilc_update, noilc_update

    sim = Simulator(task)
    w, wc = default_params(sim.task, "noilc"), default_params(sim.task, "ccnoilc")
    task = sim.task.name if sim.n != 20000 else "circle-5hz, 1 s trial"
    ps = [Process(*closed_loop(ax, sim.task.feedback)["process"], sim.n) for ax in sim.nominal_axes]
    e = 0.01 * np.random.default_rng(0).standard_normal((2, sim.n))
    u = np.zeros((2, sim.n))
    ang = 2 * np.pi * np.arange(sim.n) / sim.n_period
    c = np.stack([np.cos(ang), np.sin(ang)])
    t_no = _median_time(lambda: [noilc_update(p, u[a], e[a], w) for a, p in enumerate(ps)], repeats)
    t_cc = _median_time(lambda: ccnoilc_update(ps[0], ps[1], u, e, c, wc), repeats)
    base, ratio = "", ""
    if dense:  # the normal matrix's Cholesky factor computed once (P and the weights are fixed)
        from scipy.linalg import cho_factor, cho_solve

        mats = [p.dense() for p in ps]
        facs = [cho_factor(w.w_e * m.T @ m + (w.w_du + w.w_u) * np.eye(sim.n)) for m in mats]
        t_d = _median_time(lambda: [cho_solve(f, w.w_e * m.T @ e[a])
                                    for a, (f, m) in enumerate(zip(facs, mats, strict=True))], repeats)
        base, ratio = f"{t_d * 1e3:.2f} ms (dense, Cholesky factor precomputed)", f"{t_d / t_no:.1f}x"
    return [(f"noilc update, {task} ({sim.n} samples per axis, both axes)",
             f"{t_no * 1e3:.2f} ms (two-sweep Riccati)", base, ratio, ""),
            (f"ccnoilc update, {task} ({sim.n} samples per axis)",
             f"{t_cc * 1e3:.2f} ms (two-sweep Riccati)", "", "", "")]


def path_rows(repeats: int) -> list[tuple[str, ...]]:
    """Item 7: the cost per sample of one learning iteration (``ilc+nlccilc``, 1 run, each
    task's designed default gains, the mean of 20 steps after the first) on a 50/40 Hz
    Lissajous figure (3 periods of 2000 samples) and a sampled path of 1000 points (a rounded
    triangle, 3 periods), against ``circle-5hz`` (8000 samples): the polylines' compiled nearest
    point against the circle's closed form. (A point's search costs more the further it is from
    the path: with gains that learn less, the same steps cost up to twice as much.)"""
    import tempfile
    from pathlib import Path

    from stage_env.tasks import load_task, task_from_dict

    th = np.linspace(0.0, 2 * np.pi, 1000, endpoint=False)
    r = 4.0 + 0.8 * np.cos(3 * th)
    tasks = {"circle-5hz": load_task("circle-5hz")}
    tmp = tempfile.TemporaryDirectory()  # a task built from the file reads it again (its nominal copy)
    csv = Path(tmp.name) / "triangle.csv"
    csv.write_text("x_um,y_um\n" + "".join(f"{float(x)!r},{float(y)!r}\n"
                                           for x, y in zip(r * np.cos(th), r * np.sin(th), strict=True)))
    tasks["a sampled path of 1000 points"] = task_from_dict(
        {"trajectory": {"kind": "samples", "file": str(csv), "periods": 3}})
    tasks["a 50/40 Hz Lissajous figure"] = task_from_dict(
        {"trajectory": {"kind": "lissajous", "freq_x_hz": 50.0, "freq_y_hz": 40.0, "periods": 3}})
    per_sample = {}
    for name, task in tasks.items():
        sim = Simulator(task)
        g = default_params(task, "ilc+nlccilc")

        def twenty(sim=sim, g=g):
            run = LearningRun(sim, "ilc+nlccilc", [0])
            run.step(g)
            t0 = time.perf_counter()
            for _ in range(20):
                run.step(g)
            return (time.perf_counter() - t0) / 20

        twenty()
        per_sample[name] = (statistics.median(twenty() for _ in range(max(3, repeats // 2))), sim.n)
    base, n_base = per_sample.pop("circle-5hz")
    rows = [(f"one learning iteration per sample, {name} ({n} samples a trial)",
             f"{t / n * 1e6:.3f} us", f"{base / n_base * 1e6:.3f} us (circle-5hz, {n_base} samples)",
             f"{t / n / (base / n_base):.2f}x", f"{t * 1e3:.2f} ms an iteration")
            for name, (t, n) in per_sample.items()]
    # far off the path (a stage that does not follow it): the groups of runs, against brute force
    path = tasks["a 50/40 Hz Lissajous figure"].trajectory
    ref = path.reference(1)
    pts = ref + np.random.default_rng(0).standard_normal(ref.shape)  # about 1 um off
    times = {fast: _median_time(lambda f=fast: contour_error(path, pts, fast=f), max(3, repeats // 2))
             / pts.shape[1] for fast in (True, False)}
    rows.append((f"nearest point 1 um off the 50/40 Hz Lissajous figure ({len(path.segments.vertex)} "
                 "segments), per point", f"{times[True] * 1e6:.2f} us (compiled search)",
                 f"{times[False] * 1e6:.2f} us (NumPy, every segment)",
                 f"{times[False] / times[True]:.1f}x", ""))
    tmp.cleanup()
    return rows


def identify_rows(repeats: int) -> list[tuple[str, ...]]:
    """Item 8: ``excite`` and ``identify`` of a 2 s and a 10 s record (in process, through the
    command line's functions, files in a temporary folder)."""
    import tempfile
    from pathlib import Path

    from stage_env.cli import main as cli

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seconds in ("2", "10"):
            rec, out = Path(tmp) / "ex.csv", Path(tmp) / "m.toml"
            t_ex = _median_time(lambda s=seconds, rec=rec: cli(
                ["excite", "circle-200hz", "--out", str(rec), "--seconds", s]), max(3, repeats // 2))
            t_id = _median_time(lambda rec=rec, out=out: cli(
                ["identify", str(rec), "--order", "4", "--out", str(out)]), max(3, repeats // 2))
            rows.append((f"identification, circle-200hz, a {seconds} s record at 20 kHz "
                         f"({rec.stat().st_size / 1e6:.0f} MB CSV)", f"{t_id:.2f} s (identify)",
                         "", "", f"{t_ex:.2f} s the experiment (excite)"))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--long", action="store_true", help="also time the matrix-free route on circle-5hz")
    ap.add_argument("--only", choices=("all", "noilc", "paths", "identify"), default="all",
                    help="noilc: only the norm-optimal updates (item 6); paths: only the cost per "
                         "sample on polylines (item 7); identify: only identification (item 8)")
    args = ap.parse_args(argv)
    r = args.repeats
    if args.only != "all":
        only = {"noilc": noilc_rows, "paths": path_rows, "identify": identify_rows}[args.only]
        _print_table(only(r), r)
        return
    rows = []
    fast1 = iteration_time(True, 1, r, 200)
    ref1 = iteration_time(False, 1, r, 5)
    rows.append(("one learning iteration, circle-200hz, 1 run", f"{fast1 * 1e3:.3f} ms",
                 f"{ref1 * 1e3:.2f} ms (plain references)", f"{ref1 / fast1:.0f}x",
                 f"{1 / fast1:,.0f} iterations/s"))
    fast64 = iteration_time(True, 64, r, 20)
    rows.append(("learning iteration, circle-200hz, 64 runs per call", f"{fast64 * 1e3:.2f} ms",
                 f"{64 * fast1 * 1e3:.2f} ms (64 single-run calls)", f"{64 * fast1 / fast64:.1f}x",
                 f"{64 / fast64:,.0f} run-iterations/s"))
    for runs, inner in ((1, 200), (64, 10)):
        fused = engine_time(True, runs, r, inner)
        ref = engine_time(False, runs, r, max(2, inner // 4))
        rows.append((f"engine step, circle-200hz, {runs} run{'s' if runs > 1 else ''} (agent + ILC "
                     "baseline trial each, update, metrics, observation)",
                     f"{fused * 1e3:.3f} ms (fused kernel)",
                     f"{ref * 1e3:.3f} ms (plain references)", f"{ref / fused:.1f}x",
                     f"{runs / fused:,.0f} agent iterations/s"))
    t_single, t_vec, t_loop = env_times(r)
    rows.append(("FlexureStage-v5, circle-200hz, 1 env: step + reset (baseline included)",
                 f"{t_single * 1e3:.3f} ms", "", "", f"{1 / t_single:,.0f} steps/s"))
    rows.append(("FlexureStage-v5 native vector env, 64 runs: one step (mean over a 30-step run, "
                 "its restart included)",
                 f"{t_vec * 1e3:.2f} ms", f"{t_loop * 1e3:.2f} ms (64 single envs)",
                 f"{t_loop / t_vec:.1f}x", f"{64 / t_vec:,.0f} learning iterations/s"))
    sim = Simulator("circle-200hz")
    g_nl = default_params(sim.task, "ilc+nlccilc")
    scoring = _median_time(lambda: learning_run(sim.task, "ilc+nlccilc", g_nl, 200, range(5),
                                                sim=sim).judge(), max(3, r // 2))
    rows.append(("scoring a gain set: 200 learning iterations x 5 seeds, circle-200hz, "
                 "ilc+nlccilc (learning_run + judge)", f"{scoring:.3f} s", "", "",
                 f"{1000 / scoring:,.0f} run-iterations/s"))
    g = GainSet(**{**g_nl.to_dict(), "alpha": 0.0})
    dense = _median_time(lambda: analyze(sim.model, "ilc+ccilc", g, route="dense"), max(3, r // 2))
    mfree = _median_time(lambda: analyze(sim.model, "ilc+ccilc", g, route="matrix-free"), r)
    rows.append(("rho + norm2 of M, circle-200hz (1000 x 1000)", f"{mfree:.3f} s (matrix-free)",
                 f"{dense:.3f} s (dense LAPACK)", f"{dense / mfree:.1f}x", ""))
    rows += noilc_rows(r)
    rows += path_rows(r)
    rows += identify_rows(r)
    if args.long:
        sim5 = Simulator("circle-5hz")
        g5 = GainSet(**{**default_params(sim5.task, "ilc+nlccilc").to_dict(), "alpha": 0.0})
        m5 = _median_time(lambda: analyze(sim5.model, "ilc+ccilc", g5, route="matrix-free"), 1)
        rows.append(("rho + norm2 of M, circle-5hz (16000 x 16000)", f"{m5:.2f} s (matrix-free)",
                     "dense: not run (minutes, 2 GB)", "", ""))
    _print_table(rows, r)


def _print_table(rows: list[tuple[str, ...]], repeats: int) -> None:
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, NumPy {np.__version__}; median of {repeats} runs\n")
    print("| what | this code | baseline | ratio | rate |")
    print("|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":  # pragma: no cover
    main()
