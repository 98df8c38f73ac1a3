"""The static-gain and schedule bounds (``benchmarks.studies.static_bound``,
``benchmarks.studies.schedule_bound``): their runner is the engine's, and bad options exit 2
with one line (as do ``benchmarks.rl``'s and
``benchmarks.studies.vec_load``'s)."""

import numpy as np
import pytest

from benchmarks import rl
from benchmarks.studies import schedule_bound, static_bound, vec_load
from stage_env.design import default_params
from stage_env.runs import learning_run
from stage_env.simulate import Simulator
from stage_env.tasks import load_task


def test_a_schedule_of_one_gain_set_is_the_static_run():
    """A schedule whose two phases are the same gain set scores what ``learning_run`` does,
    and switching to other gains changes the run from the switch on only."""
    task = load_task("circle-200hz")
    g = default_params(task, "ilc")
    static = learning_run(task, "ilc", g, iterations=task.score.horizon, seeds=[101]).judge()
    same = schedule_bound.scheduled_run(Simulator(task), "ilc", g, g, 5, [101])
    assert same["score_history_um"] == static["score_history_um"]
    other = schedule_bound.scheduled_run(Simulator(task), "ilc", g, g.replace(kd=(8.0, 8.0)), 5, [101])
    h, o = np.array(static["score_history_um"]), np.array(other["score_history_um"])
    assert np.array_equal(h[:6], o[:6]) and h[6] != o[6]  # trials 1-5 learn with A, 6 on with B


@pytest.mark.parametrize("module, argv, message", [
    (static_bound, ["--trials", "0"], "static_bound: --trials must be >= 1"),
    (static_bound, ["--orders", "2,9"], "--orders whole numbers in 1 ... 8"),
    (schedule_bound, ["--trials", "0"], "schedule_bound: --trials must be >= 1"),
    (rl, ["--task", "nope"], "unknown task 'nope'"),
    (rl, ["--timesteps", "0"], "--timesteps and --curve-every must be >= 1"),
    (vec_load, ["--repeats", "0"], "--repeats and --steps must be >= 1")])
def test_bad_options_exit_2_with_one_line(capsys, module, argv, message):
    assert module.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
