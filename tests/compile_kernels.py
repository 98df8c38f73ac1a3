"""Compile (and cache) the Numba kernels the suite runs, before pytest-xdist starts its workers.

Run by ``conftest.pytest_configure`` in the controlling process, as two processes side by side
(``python tests/compile_kernels.py circle`` and ``... polyline``): each compiles a share of the
kernels that the other does not need (the fused step's build for a circle, serial and over
threads, the norm-optimal laws, the lifted analysis and the robust condition; the fused step's
build for a polyline), so on two cores a cold cache is filled in about the time of the larger
share, and every worker then loads the kernels from Numba's cache instead of compiling them
again beside the other worker. With a warm cache each share takes a few seconds.

What a share runs is what the tests run, in small: every path kind (a circle, a polyline: the
square and a Lissajous figure), both plant sizes (2 states: the nominal truth; 4: the paper's
truth with its mode), batches below and above the thread threshold, the compiled and the plain
reference path, a disturbance with a voltage limit, every scheme. A kernel it misses is
compiled by the first test that needs it, as without this step.
"""

from __future__ import annotations

import sys

import numpy as np

PD = ("pi", "ilc", "ilc+ccilc", "ilc+nlccilc")


def _runs(task, schemes) -> None:
    from stage_env.runs import learning_run
    from stage_env.simulate import Simulator

    for fast in (True, False):
        sim = Simulator(task, fast=fast)
        for scheme in schemes:
            for seeds in ([0], list(range(8))):
                learning_run(task, scheme, iterations=2, seeds=seeds, sim=sim)


def _envs(task) -> None:
    import gymnasium as gym

    import stage_env  # noqa: F401 (registers the environments)

    for n in (1, 8):
        venv = gym.make_vec("stage_env/FlexureStage-v5", num_envs=n, task=task,
                            vectorization_mode="vector_entry_point")
        venv.reset(seed=0)
        for _ in range(2):
            venv.step(np.zeros((n, *venv.single_action_space.shape), dtype=np.float32))
        venv.close()


def _loose_kernels(task, g) -> None:
    """What the tests call outside a learning run: the update on one run and on a batch, the
    contour error of one trial and of a batch, Q on rows."""
    from stage_env.contour import contour_error
    from stage_env.qfilter import q_filter
    from stage_env.schemes import learning_update
    from stage_env.simulate import Simulator

    sim = Simulator(task)
    n = sim.n
    pts = sim.reference + 0.01
    for lead in ((), (3,)):
        e = np.broadcast_to(0.01 * np.ones((2, n + 1)), (*lead, 2, n + 1)).copy()
        ce = contour_error(sim.path, np.broadcast_to(pts, (*lead, 2, n + 1)).copy())
        for scheme in ("ilc", "ilc+nlccilc"):
            learning_update(scheme, g, np.zeros((*lead, 2, n)), e, ce.eps, ce.direction,
                            fs_hz=sim.fs_hz, period=sim.q_period)
    for order in (2, 4):
        q_filter(800.0, order, sim.fs_hz).apply(np.ones((2, n)))


def circle() -> None:
    """The fused step on a circle (learning runs, the environments: serial and over threads;
    2- and 4-state plants; a disturbance and a voltage limit), the plain reference path, the
    norm-optimal laws, the lifted analysis and the robust condition."""
    from stage_env.design import RobustCondition, default_params
    from stage_env.envs.batch import EnvBatch
    from stage_env.lifted import analyze
    from stage_env.params import gain_row
    from stage_env.simulate import Simulator
    from stage_env.tasks import load_task

    task = load_task("circle-200hz")
    nominal = task.with_overrides(truth={"preset": "nominal"})
    disturbed = task.with_overrides(noise={"disturbance_std_v": 0.02}, truth={"voltage_limit_v": 60.0})
    for t in (task, nominal, disturbed):
        _runs(t, PD)
        _envs(t)
    _runs(task, ("noilc", "ccnoilc"))
    for scheme in ("ilc", "ilc+nlccilc"):
        for fast in (True, False):
            e = EnvBatch(task, scheme, 2, 30, fast=fast)
            e.start(np.arange(2), np.arange(2))
            e.step(np.arange(2), np.zeros((2, e.d)))
        analyze(task, scheme)
    g = default_params(nominal, "ilc+nlccilc")
    cond = RobustCondition(Simulator(nominal).model)
    cond.peaks(np.array([gain_row(g)]), "ilc+nlccilc", g.q_order)
    for scheme in ("ilc", "ilc+nlccilc"):
        cond.peaks_until(np.array([gain_row(g)]), scheme, g.q_order, 1.0)
    _loose_kernels(task, g)


def polyline() -> None:
    """The fused step on polylines (the square's and a Lissajous figure's), serial and over
    threads."""
    from stage_env.tasks import load_task

    square = load_task("square")
    lissajous = load_task("circle-200hz").with_overrides(
        trajectory={"kind": "lissajous", "freq_x_hz": 200.0, "freq_y_hz": 100.0, "periods": 2})
    _runs(square, PD)
    _envs(square)
    _runs(lissajous, ("ilc", "ilc+nlccilc"))
    _runs(square, ("noilc", "ccnoilc"))
    from stage_env.design import default_params

    for t in (square, lissajous):
        _loose_kernels(t, default_params(square, "ilc+nlccilc"))


SHARES = {"circle": circle, "polyline": polyline}


if __name__ == "__main__":
    SHARES[sys.argv[1]]()
