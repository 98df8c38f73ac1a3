import json
import math

import numpy as np
import pytest
from conftest import check_cell, check_tuned_file, named_gains, named_tables

from stage_env.design import default_params
from stage_env.gains import GainSet
from stage_env.tasks import load_task, registered_tasks, task_from_dict


def test_gain_json_round_trip(tmp_path):
    g = GainSet(kp=(1.5, 2.5), kd=(0.5, 0.0), kp_eps=0.3, kd_eps=0.1, alpha=2.0, delta_um=0.02,
                q_cutoff_hz=800.0, q_order=3)
    p = tmp_path / "g.json"
    g.to_json(p)
    d = json.loads(p.read_text())
    assert d["kp"] == [1.5, 2.5] and d["q_order"] == 3
    assert set(d) == {"kp", "kd", "ki", "kp_eps", "kd_eps", "alpha", "delta_um", "q_cutoff_hz",
                      "q_order"}
    assert GainSet.from_json(p) == g
    # a file without the integral gains (the paper's PD law) reads as ki = [0, 0]
    del d["ki"]
    assert GainSet.from_dict(d) == g and g.ki == (0.0, 0.0)
    gi = g.replace(ki=(500.0, 700.0))
    assert GainSet.from_json(gi.to_json()) == gi


@pytest.mark.parametrize(
    "change,match",
    [
        ({"kp": [math.nan, 1.0]}, "finite"),
        ({"kd": [1.0, -1.0]}, ">= 0"),
        ({"ki": [-5.0, 1.0]}, ">= 0"),
        ({"ki": [math.inf, 1.0]}, "finite"),
        ({"alpha": -0.1}, ">= 0"),
        ({"q_cutoff_hz": 10000.0}, "Nyquist"),
        ({"q_cutoff_hz": 0.0}, "Nyquist"),
        ({"q_order": 2.5}, "q_order"),
        ({"kp": [1.0]}, r"\[x, y\]"),
        ({"kp_eps": "a"}, "number"),
        ({"decay_iteration": -1}, "decay_iteration"),
        ({"decay_iteration": 2.5}, "decay_iteration"),
        ({"decay_iteration": True}, "decay_iteration"),
    ],
)
def test_bad_gains(change, match):
    d = GainSet().to_dict()
    d.update(change)
    with pytest.raises(ValueError, match=match):
        GainSet.from_dict(d)


def test_the_iteration_varying_law_is_a_field_of_the_gain_set_and_the_weights():
    """``decay_iteration`` reads and writes as JSON (left out at 0, so the constant law's sets
    read as before) and sets the step ``learning_gain``: 1 up to it, ``k0 / i`` after."""
    from stage_env.gains import NormOptimalWeights, learning_gain

    assert "decay_iteration" not in GainSet().to_dict()
    g = GainSet(decay_iteration=20)
    assert GainSet.from_json(g.to_json()) == g and g.to_dict()["decay_iteration"] == 20
    w = NormOptimalWeights(decay_iteration=7)
    assert NormOptimalWeights.from_json(w.to_json()) == w
    with pytest.raises(ValueError, match="decay_iteration"):
        NormOptimalWeights(decay_iteration=-3)
    assert [learning_gain(20, i) for i in (1, 20, 21, 40, 200)] == [1.0, 1.0, 20 / 21, 0.5, 0.1]
    assert {learning_gain(0, i) for i in range(1, 300)} == {1.0}


def test_gain_keys_checked(tmp_path):
    d = GainSet().to_dict()
    d["gamma"] = 1
    with pytest.raises(ValueError, match="unknown gain key"):
        GainSet.from_dict(d)
    del d["gamma"], d["alpha"]
    with pytest.raises(ValueError, match="missing"):
        GainSet.from_dict(d)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        GainSet.from_json(bad)


def test_registry_has_the_paper_tasks():
    names = registered_tasks()
    for n in ("circle-5hz", "circle-200hz", "square"):
        assert n in names
        t = load_task(n)
        assert t.truth.coupling == pytest.approx(0.01)
        assert t.truth.hysteresis and t.truth.flexible_mode_hz == 2000.0
        assert t.noise.measurement_std_um == pytest.approx(0.005)
        for s in ("ilc", "ilc+ccilc", "ilc+nlccilc"):
            assert s in t.default_gains
    assert load_task("circle-5hz").trajectory.period_samples == 4000
    assert load_task("circle-200hz").periods == 5


def test_toml_file(tmp_path):
    p = tmp_path / "my.toml"
    p.write_text(
        '[trajectory]\nkind = "lissajous"\namp_x_um = 4.0\namp_y_um = 3.0\nfreq_x_hz = 100.0\n'
        'freq_y_hz = 200.0\nperiods = 2\n[truth]\npreset = "nominal"\ncoupling = 0.02\n'
    )
    t = load_task(p)
    assert t.name == "my" and t.truth.coupling == 0.02 and t.periods == 2
    csv = tmp_path / "path.csv"
    csv.write_text("x_um,y_um\n" + "\n".join(f"{math.cos(k / 50 * math.tau)},"
                                              f"{math.sin(k / 50 * math.tau)}" for k in range(50)))
    p2 = tmp_path / "s.toml"
    p2.write_text('[trajectory]\nkind = "samples"\nfile = "path.csv"\nperiods = 2\n')
    assert load_task(p2).trajectory.period_samples == 50


@pytest.mark.parametrize(
    "spec,match",
    [
        ({"trajectory": {"kind": "triangle"}}, "trajectory.kind"),
        ({"trajectory": {"radius": 5}}, r"unknown key\(s\) in \[trajectory\]: radius"),
        ({"trajectory": {"periods": 0}}, "periods"),
        ({"trajectory": {"radius_um": -1.0}}, "radius_um"),
        ({"trajectory": {"freq_hz": 6000.0}}, "at least 4"),
        ({"trajectory": {"kind": "lissajous", "freq_x_hz": 100.0, "freq_y_hz": 100.0007}},
         "no common period"),
        ({"trajectory": {"periods": 2, "measure_periods": 3}}, "measure_periods"),
        ({"truth": {"preset": "mars"}}, "truth.preset"),
        ({"truth": {"coupling": "big"}}, "truth.coupling"),
        ({"truth": {"gain_scale_x": 0.0}}, "gain_scale_x"),
        ({"noise": {"measurement_std_um": -1.0}}, "measurement_std_um"),
        ({"feedback": {"form": "euler"}}, "feedback.form"),
        ({"colour": {}}, "unknown section"),
        ({"gains": {"lqr": {}}}, "unknown scheme"),
        # a trial shorter than the Q filter's mirrored start (3 (8 + 1) samples)
        ({"trajectory": {"freq_hz": 2000.0, "periods": 2}}, r"trial of 20 samples .* at least 28"),
        # a PI that does not stabilise the nominal loop: nothing can learn on it
        ({"feedback": {"kp": 1000.0}}, r"does not stabilise the nominal x axis .*\|z\| = 1\.4"),
    ],
)
def test_bad_task_specs(spec, match):
    with pytest.raises(ValueError, match=match):
        task_from_dict(spec)


def test_unknown_task_name():
    with pytest.raises(ValueError, match="unknown task 'circle-9hz'"):
        load_task("circle-9hz")


def test_a_period_need_not_be_a_whole_number_of_samples():
    """A 150 Hz circle at 20 kHz (133.33 samples a period): the reference follows the exact
    frequency, a period in the trial and the window is 133 samples, and the task runs."""
    from stage_env.runs import learning_run

    task = task_from_dict({"trajectory": {"kind": "circle", "freq_hz": 150.0, "periods": 3},
                           "gains": named_gains()})  # the period, not a design, is the point
    path = task.trajectory
    assert path.period_exact == pytest.approx(20000 / 150) and path.period_samples == 133
    ref = path.reference(3)
    assert ref.shape == (2, 3 * 133 + 1)
    k = np.arange(ref.shape[1])
    np.testing.assert_allclose(ref[0], 5.0 * np.cos(2 * np.pi * 150.0 * k / 20000), atol=1e-12)
    h = learning_run(task, "ilc", iterations=30, seeds=[0])
    assert h.metrics["contour_rms_um"][-1, 0] < 0.1 * h.metrics["contour_rms_um"][0, 0]


def test_a_lissajous_figure_of_any_two_frequencies_with_a_common_period():
    """60 / 40 Hz: neither divides 20 kHz into whole samples, their common period is 1/20 s
    (1000 samples), and the path closes on it."""
    task = task_from_dict({"trajectory": {"kind": "lissajous", "freq_x_hz": 60.0,
                                          "freq_y_hz": 40.0, "periods": 2}})
    path = task.trajectory
    assert path.period_samples == 1000 and path.period_exact == pytest.approx(1000.0)
    np.testing.assert_allclose(path.positions(np.array([0, 1000, 2000])),
                               path.positions(np.array([0, 0, 0])), atol=1e-12)


def test_nominal_model_per_axis_in_the_task_file(tmp_path):
    """``[nominal.x]`` / ``[nominal.y]`` in the paper's form: the paper's own numbers give the
    paper preset's model, and another stage's numbers another model that the simulator,
    the design rule and the tuners' nominal view all use."""
    from stage_env.plant import NOMINAL_PRESETS
    from tuning.base import nominal_task

    px, py = NOMINAL_PRESETS["paper"]
    same = task_from_dict({"nominal": {
        "x": {"theta0": px.theta0, "theta1": px.theta1, "theta2": px.theta2},
        "y": {"theta0": py.theta0, "theta1": py.theta1, "theta2": py.theta2}}})
    assert same.nominal == (px, py)
    other = task_from_dict({"nominal": {
        "x": {"theta0": 2.0e6, "theta1": 1.2e7, "theta2": 8.0e3},
        "y": {"theta0": 1.0e6, "theta1": 0.8e7, "theta2": 1.1e4}}})
    assert other.nominal[0].theta0 == 2.0e6 and nominal_task(other).nominal == other.nominal
    from stage_env.simulate import Simulator

    a_other, a_same = Simulator(other).nominal_axes[0], Simulator(same).nominal_axes[0]
    # the simulator discretises this model: the ZOH of [[0, 1], [-theta1, -theta2]]
    from scipy.linalg import expm

    np.testing.assert_allclose(a_other.A, expm(np.array([[0.0, 1.0], [-1.2e7, -8.0e3]]) / 20000.0),
                               rtol=1e-10, atol=1e-14)
    assert not np.allclose(a_other.A, a_same.A)
    assert default_params(other, "ilc").q_cutoff_hz > 0  # and the rule designs gains for it


@pytest.mark.parametrize(("nominal", "match"), [
    ({"preset": "paper", "x": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}}, "either preset"),
    ({"x": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}}, "both"),
    ({"x": {"theta0": 1.0, "theta1": 1.0}, "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}},
     "missing theta2"),
    ({"x": {"theta0": -1.0, "theta1": 1.0, "theta2": 1.0},
      "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}}, "nominal.x"),
    ({"x": {"num": [1.0], "theta0": 1.0}, "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}},
     "exactly one of"),
    ({"x": {"num": [1.0, 0.0], "den": [1.0, 1.0]}, "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}},
     "strictly proper"),
    ({"x": {"num": [1.0], "den": [1.0, -1.0]}, "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}},
     "stable"),
    ({"x": {"A": [[-1.0]], "B": [1.0], "C": [1.0], "D": [1.0]},
      "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}}, "D must be 0"),
    ({"x": {"A": [[-1.0, 0.0]], "B": [1.0], "C": [1.0]},
      "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}}, "n x n"),
    ({"x": {"num": [float("nan")], "den": [1.0, 1.0]},
      "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}}, "finite"),
    ({"x": {"theta0": "big", "theta1": 1.0, "theta2": 1.0},
      "y": {"theta0": 1.0, "theta1": 1.0, "theta2": 1.0}}, "must be a number"),
])
def test_bad_nominal_tables(nominal, match):
    with pytest.raises(ValueError, match=match):
        task_from_dict({"nominal": nominal})


@pytest.mark.parametrize("along", ["time", "arc"])
def test_a_sampled_path_at_another_spacing_is_resampled(tmp_path, along):
    """40 points of a 4 um circle, one period of 0.02 s: resampled to 400 samples along time
    (the points equally spaced in time) or arc length (constant speed); both stay on the
    polygon through the points and the task runs."""
    from stage_env.runs import learning_run

    th = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    (tmp_path / "p.csv").write_text("x_um,y_um\n" + "".join(
        f"{float(4 * np.cos(a))!r},{float(4 * np.sin(a))!r}\n" for a in th))
    (tmp_path / "t.toml").write_text('[trajectory]\nkind = "samples"\nfile = "p.csv"\n'
                                     f'period_s = 0.02\nresample = "{along}"\nperiods = 3\n')
    task = load_task(str(tmp_path / "t.toml"))
    path = task.trajectory
    assert path.period_samples == 400
    ref = path.reference(1)
    r = np.hypot(*ref)
    assert r.max() <= 4 + 1e-12 and r.min() >= 4 * np.cos(np.pi / 40) - 1e-12
    np.testing.assert_allclose(ref[:, ::10].T[:40], np.c_[4 * np.cos(th), 4 * np.sin(th)], atol=1e-9)
    # the named stage's ilc table, not a design of this path's own (the resampling is the point)
    gains = load_task("circle-200hz").default_gains["ilc"]
    h = learning_run(task, "ilc", gains, iterations=30, seeds=[0])
    assert h.metrics["contour_rms_um"][-1, 0] < 0.2 * h.metrics["contour_rms_um"][0, 0]


def test_resample_without_a_period_is_refused(tmp_path):
    (tmp_path / "p.csv").write_text("x_um,y_um\n0,0\n1,0\n1,1\n0,1\n")
    (tmp_path / "t.toml").write_text('[trajectory]\nkind = "samples"\nfile = "p.csv"\n'
                                     'resample = "arc"\n')
    with pytest.raises(ValueError, match="needs trajectory.period_s"):
        load_task(str(tmp_path / "t.toml"))


THIRD_ORDER = {  # the paper's y axis with an amplifier pole at 2 kHz, as a transfer function
    "num": [1.937e6 * 2 * math.pi * 2000.0],
    "den": np.polymul([1.0, 2 * math.pi * 2000.0], [1.0, 1.254e4, 1.296e7]).tolist(),
}


def test_a_transfer_function_and_a_state_space_model_are_the_same_axis():
    """The same third-order axis as ``num / den`` and as ``A, B, C``: the same discretised
    response, and the paper's second-order form through ``LinearAxisModel`` gives the theta
    form's (the scalings of the truth plant included)."""
    from scipy import signal

    from stage_env.plant import AxisModel, LinearAxisModel, axis_state_space, c2d
    from stage_env.simulate import Simulator

    A, B, C, _ = signal.tf2ss(THIRD_ORDER["num"], THIRD_ORDER["den"])
    t_tf = task_from_dict({"nominal": {"x": THIRD_ORDER, "y": THIRD_ORDER}})
    t_ss = task_from_dict({"nominal": {"x": {"A": A.tolist(), "B": B.ravel().tolist(),
                                             "C": C.ravel().tolist(), "D": [0.0]},
                                       "y": THIRD_ORDER}})
    h = [np.convolve(Simulator(t).nominal_axes[0].tf()[0], [1.0])[:6] for t in (t_tf, t_ss)]
    np.testing.assert_allclose(h[0], h[1], rtol=1e-9, atol=1e-12)
    theta = AxisModel(1.5e6, 1.0e7, 9.0e3)
    lin = LinearAxisModel.from_tf([1.5e6], [1.0, 9.0e3, 1.0e7])
    for args in ((1.0, 1.0, None), (1.15, 0.9, 2000.0)):
        a = c2d(*axis_state_space(theta, *args))
        b = c2d(*axis_state_space(lin, *args))
        fa, fb = (signal.dlti(*d.tf(), dt=5e-5).freqresp(np.geomspace(1, 6e4, 50))[1] for d in (a, b))
        np.testing.assert_allclose(fa, fb, rtol=1e-7)


@pytest.mark.parametrize("x_axis", ["third", "mixed"])
def test_a_third_order_task_runs_through_every_command(tmp_path, capsys, x_axis):
    """A third-order nominal model (and truth plant with a mode), on both axes or on y beside
    the paper's second-order x axis (axes of different orders share the kernels' state space,
    the lower-order one padded with states that stay 0): evaluate, analyze, tune with cvxpy,
    the environment, its vector form and a leaderboard cell."""
    import gymnasium as gym

    import stage_env  # noqa: F401 (registers the environments)
    from benchmarks.leaderboard import run_cell
    from stage_env.cli import main

    lines = ["[trajectory]", 'kind = "circle"', "freq_hz = 150.0", "periods = 4",
             *(["[nominal.x]", f"num = {THIRD_ORDER['num']}", f"den = {THIRD_ORDER['den']}"]
               if x_axis == "third" else
               ["[nominal.x]", "theta0 = 1546000.0", "theta1 = 10340000.0", "theta2 = 9463.0"]),
             "[nominal.y]", f"num = {THIRD_ORDER['num']}", f"den = {THIRD_ORDER['den']}",
             "[truth]", 'preset = "nominal"', "gain_scale_x = 1.1", "coupling = 0.01",
             "flexible_mode_hz = 2500.0"]
    path = tmp_path / "third.toml"
    path.write_text("\n".join(lines) + "\n" + named_tables())  # the plumbing, not a design
    assert main(["evaluate", str(path), "--scheme", "ilc", "--iterations", "200", "--seeds", "0",
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["holds"] and not doc["diverged"] and doc["score_um"] < 0.2 * doc["history"][0]
    # the 150 Hz period is stated: 133.33 samples, 133 in the trial and the window
    assert doc["samples_per_period"] == 133 and doc["trial_samples"] == 4 * 133
    assert doc["period_exact_samples"] == pytest.approx(20000 / 150)
    assert main(["analyze", str(path), "--scheme", "ilc", "--json"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert a["rho"] < 1
    g = tmp_path / "g.json"
    assert main(["tune", str(path), "--method", "cvxpy", "--scheme", "ilc", "--budget", "603",
                 "--out", str(g)]) == 0
    capsys.readouterr()
    check_tuned_file(g, str(path), "ilc", "cvxpy")
    env = gym.make("stage_env/FlexureStage-v5", task=str(path))
    obs, _ = env.reset(seed=0)
    obs, r, *_ = env.step(env.action_space.sample())
    assert np.all(np.isfinite(obs)) and np.isfinite(r)
    venv = gym.make_vec("stage_env/FlexureStage-v5", num_envs=2, task=str(path),
                        vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    obs, r, *_ = venv.step(np.zeros((2, venv.single_action_space.shape[0]), dtype=np.float32))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(r))
    cell = run_cell(str(path), "ilc", 0, None, None, {"gain+15%": {"preset": "nominal",
                                                                    "gain_scale_x": 1.15}})
    check_cell(cell, 200)
    assert cell["plants"]["gain+15%"]["holds"]


FOURTH_ORDER = {  # the paper's x axis with a 3 kHz resonance of damping 0.1, as a state space
    "num": [1.546e6 * (2 * math.pi * 3000.0) ** 2],
    "den": np.polymul([1.0, 2 * 0.1 * 2 * math.pi * 3000.0, (2 * math.pi * 3000.0) ** 2],
                      [1.0, 9.463e3, 1.034e7]).tolist(),
}


def test_a_fourth_order_task_at_10_khz_runs_through_every_command(tmp_path, capsys):
    """``[feedback] fs_hz = 10000`` and a fourth-order nominal model (a state space on x, a
    transfer function on y), a 60 / 40 Hz Lissajous figure: the discretisation, the PI and the
    learning run at 10 kHz, and evaluate (it learns and holds), analyze, tune with cvxpy, the
    environment and a leaderboard cell run on it."""
    import gymnasium as gym
    from scipy import signal

    import stage_env  # noqa: F401 (registers the environments)
    from benchmarks.leaderboard import run_cell
    from stage_env.cli import main
    from stage_env.simulate import Simulator

    A, B, C, _ = signal.tf2ss(FOURTH_ORDER["num"], FOURTH_ORDER["den"])
    fmt = lambda v: json.dumps(np.asarray(v).tolist())  # noqa: E731
    lines = ["[feedback]", "fs_hz = 10000.0",
             "[trajectory]", 'kind = "lissajous"', "freq_x_hz = 60.0", "freq_y_hz = 40.0",
             "periods = 3",
             "[nominal.x]", f"A = {fmt(A)}", f"B = {fmt(B.ravel())}", f"C = {fmt(C.ravel())}",
             "D = [0.0]",
             "[nominal.y]", f"num = {fmt(FOURTH_ORDER['num'])}", f"den = {fmt(FOURTH_ORDER['den'])}",
             "[truth]", 'preset = "nominal"', "gain_scale_y = 1.1", "coupling = 0.01"]
    path = tmp_path / "fourth.toml"
    path.write_text("\n".join(lines) + "\n" + named_tables())  # the plumbing, not a design
    task = load_task(str(path))
    sim = Simulator(task)
    assert task.fs_hz == 10000.0 and sim.n_period == 500 and sim.truth_axes[0].order == 4
    # the PI at 10 kHz: c0 = kp + ki / fs
    assert sim.plant.c0[0] == pytest.approx(task.feedback.kp + task.feedback.ki / 10000.0)
    assert main(["evaluate", str(path), "--scheme", "ilc+nlccilc", "--iterations", "200",
                 "--seeds", "0", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["holds"] and not doc["diverged"] and doc["score_um"] < 0.2 * doc["history"][0]
    assert main(["analyze", str(path), "--scheme", "ilc", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rho"] < 1
    g = tmp_path / "g.json"
    assert main(["tune", str(path), "--method", "cvxpy", "--scheme", "ilc", "--budget", "603",
                 "--out", str(g)]) == 0
    capsys.readouterr()
    check_tuned_file(g, str(path), "ilc", "cvxpy")
    env = gym.make("stage_env/FlexureStage-v5", task=str(path))
    env.reset(seed=0)
    a = np.ones(env.action_space.shape, dtype=np.float32)  # the Q cutoff at its top: 5 kHz
    obs, r, *_ = env.step(a)
    assert np.all(np.isfinite(obs)) and np.isfinite(r)
    from stage_env.envs.vector import FlexureStageVectorEnv

    venv = FlexureStageVectorEnv(num_envs=4, task=str(path))
    venv.reset(seed=1)
    obs, r, *_ = venv.step(np.ones((4, *env.action_space.shape), dtype=np.float32))
    assert obs.shape[0] == 4 and np.all(np.isfinite(obs)) and np.all(np.isfinite(r))
    cell = run_cell(str(path), "ilc", 0, None, None, {})
    check_cell(cell, 200)


def test_a_sampled_path_at_another_spacing_runs_through_every_command(tmp_path, capsys):
    """A rounded triangle of 90 points, one period of 12.5 ms resampled along arc length."""
    import gymnasium as gym

    import stage_env  # noqa: F401 (registers the environments)
    from benchmarks.leaderboard import run_cell
    from stage_env.cli import main

    th = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    r = 4.0 + 0.5 * np.cos(3 * th)
    (tmp_path / "tri.csv").write_text("x_um,y_um\n" + "".join(
        f"{float(a)!r},{float(b)!r}\n" for a, b in zip(r * np.cos(th), r * np.sin(th), strict=True)))
    path = tmp_path / "tri.toml"
    path.write_text('[trajectory]\nkind = "samples"\nfile = "tri.csv"\nperiod_s = 0.0125\n'
                    'resample = "arc"\nperiods = 4\n[truth]\npreset = "nominal"\ncoupling = 0.01\n'
                    + named_tables())  # the path, not a design, is the point
    assert load_task(str(path)).trajectory.period_samples == 250
    assert main(["evaluate", str(path), "--scheme", "ilc+ccilc", "--iterations", "200",
                 "--seeds", "0", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert not doc["diverged"] and doc["score_um"] < 0.2 * doc["history"][0]
    assert main(["analyze", str(path), "--scheme", "ilc", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rho"] < 1
    assert main(["tune", str(path), "--method", "cvxpy", "--scheme", "ilc", "--budget", "603",
                 "--out", str(tmp_path / "g.json")]) == 0
    capsys.readouterr()
    check_tuned_file(tmp_path / "g.json", str(path), "ilc", "cvxpy")
    env = gym.make("stage_env/FlexureStage-v5", task=str(path))
    env.reset(seed=0)
    obs, rew, *_ = env.step(env.action_space.sample())
    assert np.all(np.isfinite(obs)) and np.isfinite(rew)
    cell = run_cell(str(path), "ilc", 0, None, None, {})
    check_cell(cell, 200)


@pytest.mark.parametrize(("feedback", "match"), [
    ({"fs_hz": 0.0}, "fs_hz"), ({"fs_hz": "fast"}, "fs_hz"), ({"fs_hz": float("inf")}, "fs_hz"),
])
def test_bad_sample_rates(feedback, match):
    with pytest.raises(ValueError, match=match):
        task_from_dict({"feedback": feedback})


def test_a_mode_at_or_above_the_tasks_nyquist_is_refused():
    with pytest.raises(ValueError, match="below Nyquist"):
        task_from_dict({"feedback": {"fs_hz": 8000.0}, "truth": {"flexible_mode_hz": 4500.0}})
