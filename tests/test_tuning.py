"""Tuners: the interface, the certificate rule, the convex program, the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import refused
from scipy import signal

from stage_env.design import default_params
from stage_env.feedback import closed_loop
from stage_env.gains import GainSet
from stage_env.lifted import analyze
from stage_env.runs import learning_run
from stage_env.simulate import Simulator
from stage_env.tasks import load_task
from tuning import get_tuner
from tuning.base import UncertifiedError, best_certified, certify, nominal_task
from tuning.cvxpy_tuner import CvxpyTuner, harmonic_weights


def test_tuner_never_sees_the_truth_plant():
    t = nominal_task("circle-200hz")
    assert t.truth.coupling == 0 and t.truth.flexible_mode_hz is None and not t.truth.hysteresis


def test_certificate_is_the_exact_analysis_of_the_nominal_model():
    g = GainSet(kp=(1.0, 1.0), kd=(2.0, 2.0), kp_eps=0.5, kd_eps=1.0, alpha=0.5, delta_um=0.01,
                q_cutoff_hz=1200.0, q_order=2)
    cert = certify("circle-200hz", "ilc+nlccilc", g)
    ref = analyze(Simulator(nominal_task("circle-200hz")).model, "ilc+nlccilc", g)
    for k in ("rho", "rho_upper_gain", "norm2", "norm2_robust"):
        assert cert[k] == pytest.approx(ref[k], rel=1e-12)
    assert cert["certified"] == (ref["rho"] < 1 and ref["rho_upper_gain"] < 1)


def test_uncertifiable_candidates_are_reported_not_returned():
    sim = Simulator(nominal_task("circle-200hz"))
    wild = GainSet(kp=(2000.0, 2000.0), kd=(0.0, 0.0), kp_eps=0.0, kd_eps=0.0, alpha=0.0,
                   delta_um=0.01, q_cutoff_hz=5000.0, q_order=2)
    assert not certify(sim.model, "ilc", wild)["certified"]
    with pytest.raises(UncertifiedError):
        best_certified(sim.model, "ilc", [(wild, 0.0)])
    # a certified candidate behind a better-scoring uncertified one is returned, with a note
    ok = default_params(sim.task, "ilc")
    g, extra = best_certified(sim.model, "ilc", [(wild, 0.0), (ok, 1.0)])
    assert g == ok and "not certified" in extra["note"]


@pytest.mark.parametrize("ratio", [0.2, 1.0])
def test_convex_program_meets_the_robust_condition_on_a_finer_grid(ratio):
    """The SOCP imposes the default-gain rule's condition on a subset of the rule's grid; its
    solution meets it on the rule's full grid (what ``Objective`` checks) and, up to 1e-3, on a
    grid of 20,000 frequencies."""
    from stage_env.design import MARGIN, robust_peak

    sim = Simulator(nominal_task("circle-200hz"))
    w_h, e0 = harmonic_weights(sim)
    x, _, status = CvxpyTuner()._solve(sim.model, "ilc+ccilc", 1200.0, 0.0, 2, w_h, e0, cc_ratio=ratio)
    assert status.startswith("optimal") and np.all(x >= -1e-9)
    assert x[:4].max() > 0.01 and min(x[6:]) > 1.0  # PD gains and an integral term
    assert x[4] == pytest.approx(ratio * (x[0] + x[1]) / 2, rel=1e-6, abs=1e-8)
    g = GainSet(kp=(x[0], x[1]), kd=(x[2], x[3]), ki=(x[6], x[7]), kp_eps=x[4], kd_eps=x[5],
                alpha=0.0, delta_um=0.01, q_cutoff_hz=1200.0, q_order=2)
    assert robust_peak(sim.model, "ilc+ccilc", g) <= 1 - MARGIN
    fs = sim.path.fs_hz
    w = np.geomspace(1e-5, np.pi * 0.999, 20_000)
    q = np.abs(signal.freqz(*signal.butter(2, 1200.0, fs=fs), worN=w)[1]) ** 2
    r = sim.task.uncertainty.weight(w * fs / (2 * np.pi))
    z = np.exp(1j * w)
    worst = 0.0
    for ax, model in enumerate(sim.nominal_axes):
        _, p = signal.freqz(*closed_loop(model, sim.task.feedback)["process"], worN=w)
        for s in (0.0, 1.0):
            lp = ((x[ax] + s * x[4]) * z + (x[2 + ax] + s * x[5]) * (z - 1)
                  + x[6 + ax] * 5e-5 * z / (1 - 1 / z)) * p
            worst = max(worst, float(np.max(q * (np.abs(1 - lp) + r * np.abs(lp)))))
    assert worst <= 1 - MARGIN + 1e-3


def test_contour_only_learning_cannot_meet_the_robust_condition():
    """Contour-only learning (L_e = 0) learns nothing along the path: the program has no
    solution, and such a gain set is rejected unsimulated by every tuner's objective."""
    from tuning.base import Budget, Objective

    sim = Simulator(nominal_task("circle-200hz"))
    w_h, e0 = harmonic_weights(sim)
    x, _, status = CvxpyTuner()._solve(sim.model, "ilc+ccilc", 1200.0, 0.0, 2, w_h, e0,
                                       cc_ratio=float("inf"))
    assert x is None and "infeasible" in status
    contour_only = default_params(sim.task, "ilc+ccilc").replace(kp=(0.0, 0.0), kd=(0.0, 0.0),
                                                           ki=(0.0, 0.0), kp_eps=4.0)
    obj = Objective(sim, "ilc+ccilc", Budget(1000), seeds=[0])
    assert obj(contour_only) == float("inf") and obj.rejected == 1 and obj.budget.used == 0
    assert np.isfinite(obj(default_params(sim.task, "ilc+ccilc"))) and obj.budget.used == 201


def test_the_objective_is_the_tasks_score_over_its_horizon():
    from tuning.base import NOT_HOLDING_PENALTY_UM, Budget, Objective

    sim = Simulator(nominal_task("circle-200hz"))
    g = default_params(sim.task, "ilc")
    obj = Objective(sim, "ilc", Budget(1000), seeds=[7])
    ref = learning_run(sim.task, "ilc", g, iterations=200, seeds=[7]).judge()
    assert ref["holds"] and obj(g) == pytest.approx(ref["score_um"], rel=1e-12)
    # a gain set that does not hold ranks after every one that does
    weak = g.replace(ki=(0.0, 0.0))  # the paper's PD law: the error travels and returns
    ref = learning_run(sim.task, "ilc", weak, iterations=200, seeds=[7]).judge()
    if obj.feasible(weak):
        assert obj(weak) == pytest.approx(
            ref["score_um"] + (0 if ref["holds"] else NOT_HOLDING_PENALTY_UM), rel=1e-12)
    else:
        assert obj(weak) == float("inf")


def test_random_search_is_deterministic_and_within_budget():
    a = get_tuner("random").tune("circle-200hz", "ilc", budget=3 * 201, seed=3)
    b = get_tuner("random").tune("circle-200hz", "ilc", budget=3 * 201, seed=3)
    assert a == b
    rec = a.tuning
    assert rec["trials_used"] <= 3 * 201 and rec["candidates"] == 3
    assert rec["certificate"]["certified"] and rec["method"] == "random"
    assert rec["certificate"]["robust_peak"] <= 0.98


def test_cvxpy_tuner_returns_a_certified_record(tmp_path):
    g = get_tuner("cvxpy").tune("circle-200hz", "ilc+nlccilc", budget=3 * 201 + 1, seed=0)
    rec = g.tuning
    assert rec["certificate"]["certified"] and rec["trials_used"] <= 3 * 201 + 1
    # the defaults are its first candidate; whichever won, it is recorded
    assert rec["convex"]["status"].startswith("optimal") or rec["convex"]["status"] == (
        "the task's default gains")
    path = tmp_path / "g.json"
    g.to_json(path)
    back = GainSet.from_json(path)
    assert back == g and back.tuning["method"] == "cvxpy"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "stage_env.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_cli_tune_writes_gains_that_evaluate_reads(tmp_path):
    out = tmp_path / "g.json"
    r = _cli("tune", "circle-200hz", "--method", "default", "--scheme", "ilc", "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    defaults = default_params(load_task("circle-200hz"), "ilc")
    assert d["tuning"]["certificate"]["certified"] and d["kp"] == list(defaults.kp)
    r = _cli("evaluate", "circle-200hz", "--scheme", "ilc", "--gains", str(out), "--iterations",
             "1", "--seeds", "0", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["gains"]["kp"] == list(defaults.kp)


@pytest.mark.parametrize(("args", "needle"), [
    (["--method", "nope"], "nope"),
    (["--method", "random", "--budget", "0"], "budget"),
    (["--method", "random", "--budget", "lots"], "lots"),
    (["--method", "random", "--scheme", "pid"], "pid"),
    (["--method", "random", "--scheme", "pi"], "pi"),
    (["--method", "cvxpy", "--budget", "5"], "budget"),
])
def test_cli_tune_bad_input_is_one_line(tmp_path, capsys, args, needle):
    """Refused before any search (in process: the console script is run by the test above),
    and nothing written."""
    out = tmp_path / "g.json"
    assert needle in refused(capsys, ["tune", "circle-200hz", *args, "--out", str(out)])
    assert not out.exists()


@pytest.mark.parametrize("periods", [5, 1])  # 1: the measured window starts at sample 0
def test_casadi_surrogate_and_its_gradient_match_the_simulator(periods):
    import casadi as ca

    from stage_env.simulate import LearningRun
    from tuning.casadi_tuner import Surrogate

    task = nominal_task("circle-200hz").with_overrides(trajectory={"periods": periods})
    sur = Surrogate(Simulator(task).model, "ilc+ccilc", iterations=8, tracking_weight=0.0)
    fc = float(sur.q_grid[9])
    g = GainSet(kp=(1.5, 1.5), kd=(3.0, 3.0), kp_eps=0.5, kd_eps=2.0, alpha=0.0, delta_um=0.01,
                q_cutoff_hz=fc, q_order=2)

    def simulated(gs, w=0.0):  # the simulator's linear-contour score after 8 iterations
        run = LearningRun(sur.sim, "ilc+ccilc", [0], contour="linear")
        for _ in range(9):
            run.step(gs)
        e, eps, _ = sur.sim.errors(run.record, "linear")
        m = sur.sim.measure
        return float(np.sqrt(np.mean(eps[0][m] ** 2) + w**2 * np.mean(e[0][:, m] ** 2) * 2))

    d = {"kp": list(g.kp), "kd": list(g.kd), "kp_eps": 0.5, "kd_eps": 2.0, "alpha": 0.0,
         "delta_um": 0.01, "q_cutoff_hz": fc}
    assert sur.objective(d) == pytest.approx(simulated(g), rel=1e-5)
    # with the score's tracking term (w = 0.1): sqrt(contour^2 + w^2 (rms_x^2 + rms_y^2))
    sur_w = Surrogate(Simulator(task).model, "ilc+ccilc", iterations=8, tracking_weight=0.1)
    assert sur_w.objective(d) == pytest.approx(simulated(g, 0.1), rel=1e-5)
    assert sur_w.objective(d) > 1.01 * sur.objective(d)
    x = ca.MX.sym("x", 2)
    dx = {**d, "kp": [x[0], 1.5], "kd_eps": x[1]}
    f = sur.objective(dx, ca)
    val, grad = ca.Function("J", [x], [f, ca.gradient(f, x)])([1.5, 2.0])
    h = 1e-5
    fd = [(simulated(g.replace(kp=(1.5 + h, 1.5))) - simulated(g.replace(kp=(1.5 - h, 1.5)))) / (2 * h),
          (simulated(g.replace(kd_eps=2.0 + h)) - simulated(g.replace(kd_eps=2.0 - h))) / (2 * h)]
    np.testing.assert_allclose(np.asarray(grad).ravel(), fd, rtol=1e-4, atol=1e-8)


def test_casadi_surrogate_graph_holds_each_matrix_once():
    """The symbolic surrogate shares one constant node per lifted matrix (Q grid, P): its
    serialised graph is about the size of those matrices, not of one copy per product (2 axes
    x 15 Q x iterations), which took 15.6 GB on circle-5hz."""
    import casadi as ca

    from tuning.casadi_tuner import Surrogate, _as_dict

    task = nominal_task("circle-200hz").with_overrides(trajectory={"periods": 2})
    sur = Surrogate(Simulator(task).model, "ilc+nlccilc", iterations=6)
    g = _as_dict(default_params(task, "ilc+nlccilc"))
    x = ca.MX.sym("x")
    f = sur.objective({**g, "kp_eps": x}, ca)
    size = len(ca.Function("J", [x], [f]).serialize())
    matrices = 8 * sur.n**2 * (len(sur.Qs) + len(sur.P))
    # shared: 1.9x the matrices' bytes (the serialised form is not 8 bytes a double);
    # with a copy per product (DM operands) it was 20x
    assert size < 3 * matrices, (size, matrices)


def test_casadi_long_trial_surrogate_matches_the_simulator_on_its_stretch():
    """circle-5hz (4000 samples per period): the surrogate runs on the trial's first 1000
    samples; its contour RMS after 30 iterations is the simulator's over those samples (the
    long trial's own run, noise off) up to Q's end effects at the cut."""
    from stage_env.contour import linear_contour_error
    from stage_env.simulate import LearningRun
    from tuning.casadi_tuner import MAX_SURROGATE_SAMPLES, Surrogate, _as_dict

    task = nominal_task("circle-5hz").with_overrides(
        noise={"measurement_std_um": 0.0, "disturbance_std_v": 0.0})
    sim = Simulator(task)
    assert sim.n_period > MAX_SURROGATE_SAMPLES
    sur = Surrogate(sim.model, "ilc+ccilc", iterations=30, tracking_weight=0.0)
    assert sur.long_trial and sur.n == MAX_SURROGATE_SAMPLES
    g = default_params(task, "ilc+ccilc").replace(q_cutoff_hz=float(sur.q_grid[7]))
    # the PD law to 1e-3; with the integral term the learned input carries more of the
    # trial's later error back across the cut through Q's backward pass: to 10 %
    for gains, rel in ((g.replace(ki=(0.0, 0.0)), 1e-3), (g, 0.1)):
        run = LearningRun(sim, "ilc+ccilc", [0], contour="linear")
        for _ in range(31):
            run.step(gains)
        eps = linear_contour_error(sim.normal, sim.reference - run.record.measured[0])
        simulated = float(np.sqrt(np.mean(eps[: MAX_SURROGATE_SAMPLES + 1] ** 2)))
        assert sur.objective(_as_dict(gains)) == pytest.approx(simulated, rel=rel)


def test_optuna_baseline_is_deterministic_and_within_budget():
    a = get_tuner("optuna").tune("circle-200hz", "ilc", budget=2 * 201, seed=1)
    b = get_tuner("optuna").tune("circle-200hz", "ilc", budget=2 * 201, seed=1)
    assert a == b and a.tuning["trials_used"] <= 2 * 201 and a.tuning["certificate"]["certified"]


def test_certificate_has_a_margin_and_a_monotone_kind(capsys):
    """``rho <= 1 - margin`` (spectral, the default) or ``norm2 <= 1 - margin`` (monotone): the
    default ILC gains of circle-200hz (rho about 0.92, norm2 about 0.96) pass both with the
    default margin, fail the spectral rule when the margin reaches past rho, and pass the
    spectral but fail the monotone rule in between; bad rules are refused."""
    from tuning.base import CertificateRule

    g = default_params(nominal_task("circle-200hz"), "ilc")
    ref = analyze(Simulator(nominal_task("circle-200hz")).model, "ilc", g)
    rho, n2 = ref["rho"], ref["norm2"]
    assert rho < n2 < 1 - 1e-3
    assert certify("circle-200hz", "ilc", g)["certified"]
    assert certify("circle-200hz", "ilc", g, CertificateRule("monotone"))["certified"]
    past_rho = 1 - rho + 1e-3
    assert not certify("circle-200hz", "ilc", g, CertificateRule("spectral", past_rho))["certified"]
    between = 1 - (rho + n2) / 2
    cert = certify("circle-200hz", "ilc", g, CertificateRule("spectral", between))
    assert cert["certified"] and cert["rule"] == {"kind": "spectral", "margin": between}
    assert not certify("circle-200hz", "ilc", g, CertificateRule("monotone", between))["certified"]
    assert len(cert["freq_bound"]) == 2
    for bad in (("spectral", -0.1), ("spectral", 1.0), ("lyapunov", 0.01)):
        with pytest.raises(ValueError):
            CertificateRule(*bad)
    from stage_env.cli import main

    assert main(["tune", "circle-200hz", "--method", "default", "--margin", "1.5", "--out",
                 "/dev/null"]) == 2
    err = capsys.readouterr().err.strip()
    assert "margin" in err and "\n" not in err


UNSEEN = {  # a task no tuner or default was made for, its truth plant within the class
    "trajectory": {"kind": "circle", "radius_um": 4.0, "freq_hz": 160.0, "periods": 5},
    "truth": {"gain_scale_x": 1.15, "gain_scale_y": 0.9, "pole_scale_x": 0.92,
              "pole_scale_y": 1.08, "coupling": 0.015, "flexible_mode_hz": 1700.0,
              "flexible_mode_damping": 0.01},
    "noise": {"measurement_std_um": 0.008},
}


@pytest.mark.parametrize(("method", "budget", "options"), [
    ("random", 4 * 201, {}), ("optuna", 4 * 201, {}), ("cvxpy", 4 * 201 + 1, {}),
    ("casadi", 3 * 201, {"max_iter": 15}),
])
def test_every_tuners_result_holds_on_a_task_it_has_not_seen(tmp_path, method, budget, options):
    """Tuned on the nominal model of a task the project has never seen, judged on its truth
    plant (+15 % / -10 % gain, poles +-8 %, 1.5 % coupling, a 1.7 kHz mode of damping 0.01, 8 nm
    gauge noise): the result meets the robust condition, is certified with the margin, and
    holds over 200 iterations without diverging."""
    from stage_env.design import MARGIN
    from stage_env.tasks import task_from_dict

    task = task_from_dict(UNSEEN, name="unseen-160hz")
    g = get_tuner(method, **options).tune(task, "ilc+nlccilc", budget=budget, seed=0)
    cert = g.tuning["certificate"]
    assert cert["certified"] and cert["robust_peak"] <= 1 - MARGIN
    assert cert["rho"] is None or cert["rho"] <= 1 - 1e-3
    j = learning_run(task, "ilc+nlccilc", g, iterations=200, seeds=[0, 1]).judge()
    assert j["holds"], j
    pi = learning_run(task, "pi", iterations=200, seeds=[0, 1]).judge()
    assert j["score_um"] < 0.25 * pi["score_um"]  # and learning still pays
