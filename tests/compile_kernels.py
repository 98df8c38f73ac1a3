"""Compile (and cache) the Numba kernels the suite runs, before pytest-xdist starts its workers.

Run by ``conftest.pytest_configure`` in the controlling process, as two processes side by side
(``python tests/compile_kernels.py serial`` and ``... threads``), so on two cores a cold cache
is filled in about half the time one process takes, and every worker then loads the kernels
from Numba's cache instead of compiling them again beside the other worker. With a warm cache
each share takes a few seconds.

The fused step is most of the work: one build serves every path kind and plant size (they are
branches inside it), the serial loop and the loop over threads share the build of a group.
The ``serial`` share compiles it (learning runs of one seed, environments of one copy) and then
runs every path kind and both norm-optimal laws through it; the ``threads`` share compiles
what the fused step does not use (the plain batch path, the loose kernels, the lifted analysis,
the robust condition, the environments' batch), and last the loop over threads, whose group
it then loads from the cache the ``serial`` share has filled by then (or builds it alongside).

What the shares run is what the tests run, in small: every path kind (a circle, the square, a
Lissajous figure), both plant sizes (2 states: the nominal truth; 4: the paper's truth with its
mode), batches below and above the thread threshold, the compiled and the plain reference
path, a disturbance with a voltage limit, every scheme. A kernel they miss is compiled by the
first test that needs it, as without this step.
"""

from __future__ import annotations

import sys

import numpy as np

PD = ("pi", "ilc", "ilc+ccilc", "ilc+nlccilc")
ONE, MANY = [0], list(range(8))  # seeds: one run (the serial step), eight (over threads)


def _runs(task, schemes, seeds, fast=True) -> None:
    from stage_env.runs import learning_run
    from stage_env.simulate import Simulator

    sim = Simulator(task, fast=fast)
    for scheme in schemes:
        learning_run(task, scheme, iterations=2, seeds=seeds, sim=sim)


def _envs(task, n) -> None:
    import gymnasium as gym

    import stage_env  # noqa: F401 (registers the environments)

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


def _tasks():
    from stage_env.tasks import load_task

    task = load_task("circle-200hz")
    return {
        "circle": task,
        "nominal": task.with_overrides(truth={"preset": "nominal"}),
        "disturbed": task.with_overrides(noise={"disturbance_std_v": 0.02},
                                         truth={"voltage_limit_v": 60.0}),
        "square": load_task("square"),
        "lissajous": task.with_overrides(trajectory={"kind": "lissajous", "freq_x_hz": 200.0,
                                                     "freq_y_hz": 100.0, "periods": 2}),
    }


def _env_batch(task, scheme, fast) -> None:
    from stage_env.envs.batch import EnvBatch

    e = EnvBatch(task, scheme, 2, 30, fast=fast)
    e.start(np.arange(2), np.arange(2))
    e.step(np.arange(2), np.zeros((2, e.d)))


def serial() -> None:
    """The fused step on the calling thread, through every path kind, plant size and scheme."""
    tasks = _tasks()
    _runs(tasks["circle"], PD, ONE)
    for scheme in ("ilc", "ilc+nlccilc"):
        _env_batch(tasks["circle"], scheme, fast=True)
    for name in ("nominal", "disturbed", "square"):
        _runs(tasks[name], PD, ONE)
        _envs(tasks[name], 1)
    _envs(tasks["circle"], 1)
    _runs(tasks["lissajous"], ("ilc", "ilc+nlccilc"), ONE)
    for name in ("circle", "square"):
        _runs(tasks[name], ("noilc", "ccnoilc"), ONE)
        _runs(tasks[name], ("noilc", "ccnoilc"), MANY)


def threads() -> None:
    """What the fused step does not use, then the fused step over threads."""
    from stage_env.design import RobustCondition, default_params
    from stage_env.lifted import analyze
    from stage_env.params import gain_row
    from stage_env.simulate import Simulator

    tasks = _tasks()
    for name in ("circle", "nominal", "disturbed", "square", "lissajous"):
        _runs(tasks[name], ("ilc", "ilc+nlccilc") if name == "lissajous" else PD, ONE, fast=False)
    task = tasks["circle"]
    g = default_params(tasks["nominal"], "ilc+nlccilc")
    for t in (task, tasks["square"], tasks["lissajous"]):
        _loose_kernels(t, g)
    cond = RobustCondition(Simulator(tasks["nominal"]).model)
    cond.peaks(np.array([gain_row(g)]), "ilc+nlccilc", g.q_order)
    for scheme in ("ilc", "ilc+nlccilc"):
        cond.peaks_until(np.array([gain_row(g)]), scheme, g.q_order, 1.0)
        analyze(task, scheme)
        _env_batch(task, scheme, fast=False)  # (the compiled one runs the serial fused step)
    for name in ("circle", "nominal", "disturbed", "square"):
        _runs(tasks[name], PD, MANY)
        _envs(tasks[name], 8)
    _runs(tasks["lissajous"], ("ilc", "ilc+nlccilc"), MANY)


SHARES = {"serial": serial, "threads": threads}


if __name__ == "__main__":
    SHARES[sys.argv[1]]()
