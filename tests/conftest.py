import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stage_env.tasks import task_from_dict

ROOT = Path(__file__).resolve().parents[1]


def pytest_configure(config):
    """Compile the Numba kernels once, in two processes side by side, before pytest-xdist
    starts its workers (``tests/compile_kernels.py``): the workers then load them from Numba's
    cache instead of both compiling them. Only for a run over workers (``-n``), as ``make test``
    runs the suite, and not with ``STAGE_ENV_NO_PRECOMPILE`` set; a kernel it misses is compiled
    by the first test that needs it."""
    if hasattr(config, "workerinput") or os.environ.get("STAGE_ENV_NO_PRECOMPILE"):
        return
    if config.getoption("numprocesses", None) in (None, 0):
        return
    script = str(Path(__file__).with_name("compile_kernels.py"))
    procs = [subprocess.Popen([sys.executable, script, share], cwd=ROOT) for share in ("serial", "threads")]
    failed = [p.args[-1] for p in procs if p.wait() != 0]
    if failed:  # the tests will say what is wrong; compiling beforehand only saves time
        print(f"tests/compile_kernels.py: the {', '.join(failed)} share failed", file=sys.stderr)


def make_task(kind="circle", truth=None, noise_std=0.0, form="backward", **traj):
    base = (
        {"kind": "circle", "radius_um": 5.0, "freq_hz": 200.0, "periods": 5}
        if kind == "circle"
        else {"kind": "square", "side_um": 10.0, "freq_hz": 20.0, "periods": 3}
    )
    base.update(traj)
    return task_from_dict(
        {
            "trajectory": base,
            "truth": truth or {"preset": "nominal"},
            "noise": {"measurement_std_um": noise_std},
            "feedback": {"form": form},
        }
    )


def named_tables(name: str = "circle-200hz") -> str:
    """The ``[gains.<scheme>]`` tables of the named task ``name``'s file, as TOML text to append
    to a test's task file: a test of something other than the design rule (a path, a model
    form, the commands' plumbing) borrows them instead of designing defaults of its own
    (seconds to a minute a task)."""
    text = (ROOT / "stage_env" / "task_specs" / f"{name}.toml").read_text()
    return "\n" + text[text.index("[gains."):]


def named_gains(name: str = "circle-200hz") -> dict:
    """``named_tables`` as the ``gains`` entry of a task spec (``task_from_dict``)."""
    from stage_env.tasks import load_task

    return load_task(name).spec["gains"]


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def check_cell(cell: dict, iterations: int) -> None:
    """A leaderboard cell that ran: no error, a history of ``iterations + 1`` finite positive
    contour RMS values ending in the cell's final one, a contour max at least its RMS, a
    positive noise floor, finite scores, no divergence, and finite scores on every plant."""
    assert "error" not in cell, cell.get("error")
    h = np.asarray(cell["history_um"])
    assert cell["iterations"] == iterations and h.shape == (iterations + 1,)
    assert np.isfinite(h).all() and (h > 0).all()
    assert cell["contour_rms_um"] == pytest.approx(h[-1], rel=1e-12)
    assert cell["contour_max_um"] >= cell["contour_rms_um"] > 0 and cell["noise_floor_um"] > 0
    for k in ("score_um", "score_at_iteration_um", "score_at_horizon_um"):
        assert np.isfinite(cell[k]) and cell[k] > 0, k
    assert not cell["diverged"] and isinstance(cell["holds"], bool)
    for name, p in cell["plants"].items():
        assert np.isfinite(p["score_um"]) and p["contour_rms_um"] > 0 and not p["diverged"], name


def check_tuned_file(path, task, scheme: str, method: str) -> None:
    """A gain set written by ``tune``: it loads, its record names the method and says
    certified, and the certificate computed afresh from the file agrees."""
    from stage_env.gains import GainSet
    from tuning import certify

    g = GainSet.from_json(path)
    assert g.tuning["method"] == method and g.tuning["certificate"]["certified"], g.tuning
    again = certify(task, scheme, g)
    assert again["certified"] and again["rho"] < 1


#: the shared RL policy's training: two PPO rollouts of 16 envs x 64 steps, a checkpoint at the
#: first boundary past 1024 steps, evaluation points at 0, 1024 and 2048 steps (the tests that
#: train again, to compare, use the same arguments)
RL_TASK = "circle-200hz"
RL_STEPS = 2048
RL_OPTIONS = {"checkpoint_every": 1024, "eval_every": 1024}


@pytest.fixture(scope="session")
def rl_policy(tmp_path_factory):
    """``(policy directory, gain set)`` of one short PPO training (``RL_OPTIONS``), trained
    once for the whole run: the first worker that needs it trains it into the run's shared
    temporary folder under a file lock, the others read it back. Tests copy it before they
    change anything in it."""
    from filelock import FileLock

    from stage_env.gains import GainSet
    from tuning import get_tuner

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the workers of this run
    out = root / "shared-rl" / "policy"
    with FileLock(str(root / "shared-rl.lock")):
        if not (out / "gains.json").is_file():
            get_tuner("rl", out=out, **RL_OPTIONS).tune(RL_TASK, budget=RL_STEPS, seed=0)
    return out, GainSet.from_json(out / "gains.json")


@pytest.fixture(autouse=True, scope="session")
def _one_numba_thread_per_worker():
    """Two test workers on two cores: each runs its kernels on one Numba thread, since two
    threads each would wait for a core at every threaded step (the design rule's batches of
    candidates ran 1.6x slower so). The one test of the threaded paths asks for every thread
    (``all_threads``); the kernels' results do not depend on the count (tests)."""
    import numba

    if os.environ.get("PYTEST_XDIST_WORKER"):
        numba.set_num_threads(1)
    yield


@pytest.fixture
def all_threads():
    """Every Numba thread for this test (``NUMBA_NUM_THREADS``), one again after it."""
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    yield numba.get_num_threads()
    numba.set_num_threads(before)


def refused(capsys, argv) -> str:
    """Run the command line ``argv`` in this process: exit 2 and one line naming the problem
    (``stage-ilc: error: ...``), no traceback; returns the line."""
    from stage_env.cli import main

    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's refusals
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err.startswith("stage-ilc: error:") and "\n" not in err and "Traceback" not in err, err
    return err
