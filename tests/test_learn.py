"""``stage-ilc learn``: driven by the simulator it gives the simulator's inputs; it survives a
kill between any two writes; bad input leaves the state as it was."""

import json

import numpy as np
import pytest

import stage_env.learn as learn_mod
from stage_env.cli import main
from stage_env.design import default_params
from stage_env.learn import LearningState
from stage_env.simulate import LearningRun, Simulator
from stage_env.tasks import load_task

TASK = "circle-200hz"
SCHEME = "ilc+nlccilc"


def _write_trial(path, measured):
    np.savetxt(path, measured.T, delimiter=",", header="x_um,y_um", comments="", fmt="%.17g")


def test_learn_driven_by_the_simulator_gives_its_inputs(tmp_path):
    task = load_task(TASK)
    sim = Simulator(task)
    run = LearningRun(sim, SCHEME, [3])
    gains = default_params(task, SCHEME)
    st = LearningState(tmp_path / "state", task, SCHEME, gains)
    st.init()
    measured_rms = []
    for i in range(30):
        met = run.step(gains)  # trial i, with the input the simulator formed from trial i - 1
        measured_rms.append(float(met["contour_rms_measured_um"][0]))
        np.testing.assert_allclose(st.input(st.read()), run.u[0], rtol=0, atol=1e-12 * np.abs(run.u[0]).max())
        _write_trial(tmp_path / "trial.csv", run.record.measured[0])
        doc = st.apply(tmp_path / "trial.csv")
        assert doc["iteration"] == i + 1
    run.step(gains)  # forms the next input from trial 29
    np.testing.assert_allclose(st.input(st.read()), run.u[0], rtol=0, atol=1e-12 * np.abs(run.u[0]).max())
    nxt = np.loadtxt(tmp_path / "state" / "next_input.csv", delimiter=",", skiprows=1).T
    np.testing.assert_array_equal(nxt, st.input(st.read()))
    hist = st.read()["history"]
    assert len(hist) == 30 and hist[-1]["contour_rms_measured_um"] < hist[0]["contour_rms_measured_um"]
    np.testing.assert_allclose([h["contour_rms_measured_um"] for h in hist], measured_rms,
                               rtol=1e-12, atol=1e-15)


def test_the_learning_states_steps_follow_the_iteration_varying_rule(tmp_path):
    """Synthetic measured trials, a repeating error for four trials and then the gauges' noise
    alone: each next input is ``u + g_i (F(u, e) - u)``, ``g_i = 1`` up to ``decay_iteration``
    and ``k0 / i`` after it, ``F`` the constant law's update of the same trial."""
    from stage_env.contour import contour_error
    from stage_env.gains import learning_gain
    from stage_env.model import Model
    from stage_env.schemes import learning_update

    task = load_task(TASK)
    model = Model.of(task)
    k0 = 3
    gains = default_params(task, SCHEME).replace(decay_iteration=k0)
    st = LearningState(tmp_path / "state", task, SCHEME, gains)
    st.init()
    ref = model.reference
    rng = np.random.default_rng(5)
    repeating = 0.05 * np.roll(ref, 7, axis=1) / np.abs(ref).max()
    for i in range(1, 10):
        measured = ref - (repeating if i <= 4 else 0.0) + 0.005 * rng.standard_normal(ref.shape)
        u = st.input(st.read())
        _write_trial(tmp_path / "trial.csv", measured)
        st.apply(tmp_path / "trial.csv")
        ce = contour_error(model.path, measured[None])
        f = learning_update(SCHEME, gains, u[None], (ref - measured)[None], ce.eps, ce.direction,
                            fs_hz=model.fs_hz, period=model.q_period)[0]
        g = learning_gain(k0, i)
        assert g == (1.0 if i <= k0 else k0 / i)
        step = st.input(st.read()) - u
        np.testing.assert_allclose(step, g * (f - u), rtol=0, atol=1e-12 * np.abs(f).max())


@pytest.mark.parametrize("kill_at", [0, 1, 2])
def test_learn_survives_a_kill_between_any_two_writes(tmp_path, monkeypatch, kill_at):
    """Killed before the first, second or third write of an update (input, state, next input),
    then run again with the same trial: the state ends as one uninterrupted update leaves it."""
    task = load_task(TASK)
    sim = Simulator(task)
    run = LearningRun(sim, SCHEME, [0])
    gains = default_params(task, SCHEME)
    run.step(gains)
    _write_trial(tmp_path / "trial.csv", run.record.measured[0])
    ref = LearningState(tmp_path / "ref", task, SCHEME, gains)
    ref.init()
    ref.apply(tmp_path / "trial.csv")

    st = LearningState(tmp_path / "st", task, SCHEME, gains)
    st.init()
    real = learn_mod.atomic_write
    real_json = learn_mod.atomic_write_json
    count = [0]

    class Killed(Exception):
        pass

    def counting(fn):
        def wrapped(*a, **k):
            count[0] += 1
            if count[0] > kill_at:
                raise Killed
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(learn_mod, "atomic_write", counting(real))
    monkeypatch.setattr(learn_mod, "atomic_write_json", counting(real_json))
    with pytest.raises(Killed):
        st.apply(tmp_path / "trial.csv")
    monkeypatch.setattr(learn_mod, "atomic_write", real)
    monkeypatch.setattr(learn_mod, "atomic_write_json", real_json)
    st.apply(tmp_path / "trial.csv")
    assert st.read() == ref.read()
    np.testing.assert_array_equal(st.input(st.read()), ref.input(ref.read()))
    assert (tmp_path / "st" / "next_input.csv").read_text() == \
        (tmp_path / "ref" / "next_input.csv").read_text()


def _one_line(capsys, argv):
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err
    return err


def test_bad_learn_input_is_one_line_and_leaves_the_state(tmp_path, capsys):
    state = tmp_path / "s"
    assert main(["learn", TASK, "--scheme", "ilc", "--state", str(state), "--init"]) == 0
    before = (state / "state.json").read_text()
    n = Simulator(load_task(TASK)).n + 1
    bad = tmp_path / "bad.csv"
    bad.write_text("x_um,y_um\n" + "0,0\n" * (n - 1))
    assert "samples" in _one_line(capsys, ["learn", TASK, "--scheme", "ilc", "--state", str(state),
                                            "--trial", str(bad)])
    bad.write_text("x_um,y_um\n" + "0,0\n" * (n - 1) + "nan,0\n")
    assert "NaN" in _one_line(capsys, ["learn", TASK, "--scheme", "ilc", "--state", str(state),
                                        "--trial", str(bad)])
    good = tmp_path / "good.csv"
    good.write_text("x_um,y_um\n" + "0,0\n" * n)
    assert "another scheme" in _one_line(capsys, ["learn", TASK, "--scheme", "ilc+ccilc", "--state",
                                                   str(state), "--trial", str(good)])
    assert "another task" in _one_line(capsys, ["learn", "square", "--scheme", "ilc", "--state",
                                                 str(state), "--trial", str(good)])
    g = tmp_path / "g.json"
    default_params(load_task(TASK), "ilc").replace(kp=(1.0, 1.0)).to_json(g)
    assert "another gains" in _one_line(capsys, ["learn", TASK, "--scheme", "ilc", "--gains",
                                                  str(g), "--state", str(state), "--trial", str(good)])
    assert "--init" in _one_line(capsys, ["learn", TASK, "--scheme", "ilc", "--state",
                                           str(tmp_path / "none"), "--trial", str(good)])
    assert (state / "state.json").read_text() == before
    assert json.loads(before)["iteration"] == 0
