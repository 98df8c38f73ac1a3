"""The learning laws' registry (``stage_env.registry``): what a scheme record must say, and a
scheme added by one ``register`` call (in this file only) running through the library, the
environment, the command line and a tuner as the law it copies does."""

import json

import gymnasium as gym
import numpy as np
import pytest

from stage_env.cli import main
from stage_env.design import default_params, designed_defaults
from stage_env.lifted import analyze
from stage_env.registry import Scheme, get_scheme, register, scheme_names, unregister
from stage_env.runs import learning_run
from stage_env.tasks import load_task, task_from_dict

TOY = "toy-ccilc"


def test_the_registry_holds_the_six_laws_and_their_traits():
    assert scheme_names() == ("pi", "ilc", "ilc+ccilc", "ilc+nlccilc", "noilc", "ccnoilc")
    assert scheme_names("pd") == ("ilc", "ilc+ccilc", "ilc+nlccilc")
    assert scheme_names("norm_optimal") == ("noilc", "ccnoilc")
    assert scheme_names(baseline=True) == ("ilc", "noilc", "ccnoilc")
    # the compiled update's codes, and the action's gain components (params' table)
    assert [get_scheme(s).code for s in scheme_names()] == [-1, 0, 1, 2, -1, -1]
    assert [get_scheme(s).gain_actions for s in scheme_names("pd")] == [5, 7, 9]
    assert [len(get_scheme(s).weight_actions) for s in scheme_names("norm_optimal")] == [2, 3]
    assert [get_scheme(s).cross_coupled for s in scheme_names()] == [False, False, True, True,
                                                                     False, True]


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"family": "p-d"}, "family"),
    ({"family": "pd", "nonlinear": True}, "nonlinear gain"),
    ({"family": "pi", "baseline": True}, "learns nothing"),
    ({"family": "norm_optimal"}, "weight_actions"),
    ({"family": "pd", "weight_actions": (("w_du", "log", 1e-6, 1.0),)}, "weight_actions"),
])
def test_a_scheme_that_contradicts_itself_is_refused(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        Scheme("bad", "bad", **kwargs)


def test_unknown_and_taken_names_are_refused_with_the_registered_names():
    with pytest.raises(ValueError, match=r"unknown scheme 'pid'; choose one of pi, ilc, .*ccnoilc"):
        get_scheme("pid")
    with pytest.raises(ValueError, match="registered already"):
        register(Scheme("ilc", "ILC", "pd"))


@pytest.fixture
def toy():
    """``ilc+ccilc``'s law under another name, registered for one test."""
    register(Scheme(TOY, "toy CCILC", "pd", cross_coupled=True))
    yield TOY
    unregister(TOY)


def test_a_registered_scheme_runs_as_the_law_it_copies(toy, tmp_path, capsys):
    """The toy scheme (``ilc+ccilc``'s traits, a new name) gets the same designed gains, the same
    learning runs bit for bit, the same lifted analysis, the same environment, the same
    command-line evaluation and the same tuned gains as ``ilc+ccilc``: nothing outside this
    file names it."""
    task = load_task("circle-200hz")
    gains = default_params(task, "ilc+ccilc")
    a = learning_run(task, toy, gains, iterations=4, seeds=(0, 1)).judge()
    b = learning_run(task, "ilc+ccilc", gains, iterations=4, seeds=(0, 1)).judge()
    assert a == b
    fa, fb = analyze(task, toy, gains), analyze(task, "ilc+ccilc", gains)
    assert fa["rho"] == fb["rho"] and fa["norm2"] == fb["norm2"]
    # the designed defaults of a task without tables: the PD rule's split for the law's traits
    bare = task_from_dict({k: v for k, v in task.spec.items() if k != "gains"}, name="bare")
    assert designed_defaults(bare, toy) == designed_defaults(bare, "ilc+ccilc")
    # the environment: its action space, one step
    envs = [gym.make("stage_env/FlexureStage-v5", task="circle-200hz", scheme=s,
                     iterations_per_run=2) for s in (toy, "ilc+ccilc")]
    obs = [e.reset(seed=3)[0] for e in envs]
    assert envs[0].action_space == envs[1].action_space and np.array_equal(*obs)
    action = envs[1].unwrapped.gains_to_action(gains)
    steps = [e.step(action) for e in envs]
    assert np.array_equal(steps[0][0], steps[1][0]) and steps[0][1] == steps[1][1]
    # the command line: the scheme is accepted and evaluates as the law it copies
    path = tmp_path / "g.json"
    gains.to_json(path)
    docs = []
    for s in (toy, "ilc+ccilc"):
        assert main(["evaluate", "circle-200hz", "--scheme", s, "--gains", str(path),
                     "--iterations", "2", "--seeds", "0", "--json"]) == 0
        docs.append(json.loads(capsys.readouterr().out))
    assert docs[0]["scheme"] == toy
    assert {k: v for k, v in docs[0].items() if k != "scheme"} == \
        {k: v for k, v in docs[1].items() if k != "scheme"}
    # a tuner: the same search, the same gains
    from tuning import get_tuner

    tuned = [get_tuner("random").tune("circle-200hz", s, budget=2 * 201, seed=0) for s in
             (toy, "ilc+ccilc")]
    assert tuned[0].replace(tuning=None) == tuned[1].replace(tuning=None)
