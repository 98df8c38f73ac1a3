"""Norm-optimal ILC and its cross-coupled form: the matrix-free update against the dense lifted
solution, monotone decrease on the nominal model, the cross-coupled form without the contour
weight, bad weights."""

import numpy as np
import pytest

from stage_env.design import default_params
from stage_env.feedback import closed_loop
from stage_env.noilc import NormOptimalWeights, Process, ccnoilc_update, noilc_update
from stage_env.simulate import Simulator
from stage_env.tasks import load_task


def _processes(task="circle-200hz", periods=None):
    t = load_task(task).with_overrides(truth={"preset": "nominal"},
                                       noise={"measurement_std_um": 0.0})
    if periods:
        t = t.with_overrides(trajectory={"periods": periods})
    sim = Simulator(t)
    return sim, [Process(*closed_loop(ax, t.feedback)["process"], sim.n) for ax in sim.nominal_axes]


def test_noilc_update_equals_the_dense_lifted_solution():
    sim, (px, _) = _processes(periods=1)
    rng = np.random.default_rng(0)
    u, e = rng.standard_normal(sim.n), rng.standard_normal(sim.n)
    w = NormOptimalWeights(w_e=1.0, w_du=0.05, w_u=0.01)
    P = px.dense()
    dense = u + np.linalg.solve(w.w_e * P.T @ P + (w.w_du + w.w_u) * np.eye(sim.n),
                                w.w_e * P.T @ e - w.w_u * u)
    np.testing.assert_allclose(noilc_update(px, u, e, w), dense, rtol=0, atol=1e-9)
    np.testing.assert_allclose(px.adjoint(e), P.T @ e, atol=1e-12)


def test_ccnoilc_equals_the_dense_solution_and_is_noilc_without_contour_weight():
    sim, (px, py) = _processes(periods=1)
    rng = np.random.default_rng(1)
    u, e = rng.standard_normal((2, sim.n)), rng.standard_normal((2, sim.n))
    ang = rng.uniform(0, 2 * np.pi, sim.n)
    c = np.stack([np.cos(ang), np.sin(ang)])
    w = NormOptimalWeights(w_c=1.0, w_x=0.2, w_y=0.3, w_du=0.05)
    Px, Py = px.dense(), py.dense()
    Cx, Cy = np.diag(c[0]), np.diag(c[1])
    G = np.block([[np.sqrt(w.w_c) * Cx @ Px, np.sqrt(w.w_c) * Cy @ Py],
                  [np.sqrt(w.w_x) * Px, np.zeros_like(Px)], [np.zeros_like(Py), np.sqrt(w.w_y) * Py]])
    eps = c[0] * e[0] + c[1] * e[1]
    r = np.concatenate([np.sqrt(w.w_c) * eps, np.sqrt(w.w_x) * e[0], np.sqrt(w.w_y) * e[1]])
    du = np.linalg.solve(G.T @ G + w.w_du * np.eye(2 * sim.n), G.T @ r)
    np.testing.assert_allclose(ccnoilc_update(px, py, u, e, c, w), u + du.reshape(2, -1),
                               rtol=0, atol=1e-9)
    w0 = NormOptimalWeights(w_c=0.0, w_x=1.0, w_y=1.0, w_du=0.05)
    per_axis = NormOptimalWeights(w_e=1.0, w_du=0.05)
    got = ccnoilc_update(px, py, u, e, c, w0)
    np.testing.assert_allclose(got[0], noilc_update(px, u[0], e[0], per_axis), atol=1e-9)
    np.testing.assert_allclose(got[1], noilc_update(py, u[1], e[1], per_axis), atol=1e-9)


def test_noilc_error_decreases_at_every_iteration_on_the_nominal_model():
    """Noise-free trials of the nominal model: the lifted model is exact, so the error norm
    of the whole trial falls at every iteration."""
    sim, procs = _processes()
    w = NormOptimalWeights(w_e=1.0, w_du=0.01)
    u = np.zeros((1, 2, sim.n))
    norms = []
    for _ in range(15):
        rec = sim.trial(u)
        e = (sim.reference - rec.measured[0])[:, 1:]
        norms.append(float(np.linalg.norm(e)))
        u = np.stack([noilc_update(p, u[0, a], e[a], w) for a, p in enumerate(procs)])[None]
    assert np.all(np.diff(norms) < 0) and norms[-1] < 0.05 * norms[0], norms


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"w_e": -1.0}, "w_e"), ({"w_du": float("nan")}, "w_du"), ({"w_du": 0.0, "w_u": 0.0}, r"w_du \+ w_u"),
    ({"w_c": True}, "w_c"),
])
def test_bad_weights(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NormOptimalWeights(**kwargs)


def test_norm_optimal_schemes_learn_on_the_truth_plant_and_the_textbook_law_does_not_last():
    """Through the learning engine on ``circle-200hz``'s truth plant with its noise: the designed
    weights (``design.design_weights``: a zero-phase Q, within the robust condition) hold over
    200 iterations and end at a fraction of the PI-only error; the textbook law (no Q) with a
    small input-change weight, which the robust condition refuses at the unmodelled mode,
    diverges on that plant."""
    from stage_env.design import norm_optimal_holds, norm_optimal_peaks
    from stage_env.runs import learning_run

    task = load_task("circle-200hz")
    sim = Simulator(task.with_overrides(truth={"preset": "nominal"}))
    for scheme in ("noilc", "ccnoilc"):
        w = default_params(task, scheme)
        assert w.q_cutoff_hz > 0 and norm_optimal_holds(norm_optimal_peaks(sim.model, scheme, w))
        h = learning_run(task, scheme, w, iterations=200, seeds=[0])
        c = h.metrics["contour_rms_um"][:, 0]
        assert h.judge()["holds"] and not h.diverged.any()
        assert c[200] < 0.05 * c[0]
    textbook = NormOptimalWeights(w_du=0.01)
    peaks = norm_optimal_peaks(sim.model, "noilc", textbook)
    assert not norm_optimal_holds(peaks) and peaks["robust_peak"] > 1.0
    assert learning_run(task, "noilc", textbook, iterations=200, seeds=[0]).diverged.all()


def test_designed_weights_hold_on_a_160_hz_circle_at_the_class_edge():
    """A task the rule never saw, at the class's edge: a 160 Hz circle, truth gain +15 % / -10 %,
    poles x1.10 / x0.95, 1 % coupling, a 1987 Hz mode of damping 0.02, 8 nm gauges. The designed
    weights of both reference laws hold over 200 iterations on unseen seeds (101-103) and end
    below a hundredth of the PI trial's score."""
    from stage_env.runs import learning_run
    from stage_env.tasks import task_from_dict

    task = task_from_dict({
        "trajectory": {"kind": "circle", "freq_hz": 160.0, "periods": 5},
        "truth": {"preset": "nominal", "gain_scale_x": 1.15, "gain_scale_y": 0.90,
                  "pole_scale_x": 1.10, "pole_scale_y": 0.95, "coupling": 0.01,
                  "flexible_mode_hz": 1987.0, "flexible_mode_damping": 0.02},
        "noise": {"measurement_std_um": 0.008}})
    for scheme in ("noilc", "ccnoilc"):
        res = learning_run(task, scheme, iterations=200, seeds=[101, 102, 103]).judge()
        hist = res["score_history_um"]
        assert res["holds"], (scheme, res["score_at_iteration_um"], res["score_at_horizon_um"])
        assert res["score_um"] < 0.01 * hist[0], (scheme, res["score_um"], hist[0])


def test_ccnoilc_without_contour_weight_is_noilc_through_the_engine_on_every_path():
    """``ccnoilc`` with ``w_c = 0`` and ``w_x = w_y = w_e`` learns what ``noilc`` learns, and the
    compiled pieces and the plain references (``Simulator(fast=False)``) give the same runs."""
    from stage_env.runs import learning_run

    task = load_task("square")
    w = default_params(task, "noilc")
    cc = NormOptimalWeights(**{**w.to_dict(), "w_c": 0.0, "w_x": w.w_e, "w_y": w.w_e})
    runs = [learning_run(task, s, g, iterations=6, seeds=[1, 2], sim=Simulator(task, fast=f))
            for s, g, f in (("noilc", w, True), ("ccnoilc", cc, True), ("noilc", w, False))]
    for other in runs[1:]:
        for key in ("contour_rms_um", "tracking_rms_um", "input_rms_v"):
            np.testing.assert_allclose(other.metrics[key], runs[0].metrics[key], rtol=1e-9)


@pytest.mark.parametrize("weights, message", [
    ('{"w_e": -1}', "w_e must be a finite number >= 0"),
    ('{"w_du": NaN}', "w_du must be a finite number >= 0"),
    ('{"w_e": 0, "w_c": 0, "w_x": 0, "w_y": 0}', "every error weight is 0"),
    ('{"w_du": 0, "w_u": 0}', "w_du + w_u must be > 0"),
    ('{"w_q": 1}', "unknown weight key"),
])
def test_bad_weights_give_one_line_and_exit_2(capsys, weights, message):
    from stage_env.cli import main

    assert main(["evaluate", "circle-200hz", "--scheme", "noilc", "--iterations", "1",
                 "--gains", weights]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_a_leaderboard_cell_of_a_reference_law_and_its_paper_rows():
    """``noilc`` is a leaderboard method (a scheme at its designed weights, no tuning job) and
    the paper's experiments run both reference laws beside the paper's schemes; their
    certificate is the norm-optimal factor, not a lifted PD ``rho``."""
    from benchmarks.leaderboard import SCHEME_METHODS, run_cell
    from benchmarks.paper import LABELS

    assert {"noilc", "ccnoilc"} <= set(SCHEME_METHODS) and {"noilc", "ccnoilc"} <= set(LABELS)
    cell = run_cell("square", "noilc", 0, None, 6, {})
    assert "error" not in cell, cell.get("error")
    assert cell["scheme"] == "noilc" and cell["gains"]["q_cutoff_hz"] > 0
    assert cell["rho"] is None and np.isfinite(cell["score_um"])


@pytest.mark.parametrize("scheme", ["noilc", "ccnoilc"])
def test_environments_take_the_reference_laws_weights_as_actions(scheme):
    """``FlexureStage-v5`` with ``scheme="noilc"|"ccnoilc"``: Gymnasium's and
    stable-baselines3's checkers pass; the action is the weights on log scales (round trip);
    stepping at the designed weights' action learns what ``learning_run`` learns with those
    weights and that run's noise; the vector environment steps them too."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    from stage_env.runs import learning_run

    env = gym.make("stage_env/FlexureStage-v5", task="square", scheme=scheme, iterations_per_run=3)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)
    u = env.unwrapped
    w = default_params(load_task("square"), scheme)  # designed on the action's error weights (1)
    a = u.gains_to_action(w)
    assert a.shape == (2 if scheme == "noilc" else 3,)
    back = u.action_to_gains(a)
    # the action is float32: the round trip holds to its resolution on the log scales
    assert back.w_du == pytest.approx(w.w_du, rel=1e-6)
    assert back.q_cutoff_hz == pytest.approx(w.q_cutoff_hz, rel=1e-6) and back.q_order == w.q_order
    _, info = env.reset(seed=3)
    rms = [env.step(a)[4]["contour_rms_um"] for _ in range(3)]
    h = learning_run("square", scheme, back, iterations=3, seeds=[info["run_seed"]])
    np.testing.assert_allclose(rms, h.metrics["contour_rms_um"][1:, 0], rtol=1e-9)
    venv = gym.make_vec("stage_env/FlexureStage-v5", num_envs=2, vectorization_mode="vector_entry_point",
                        task="square", scheme=scheme, iterations_per_run=3)
    obs, _ = venv.reset(seed=0)
    obs, r, term, trunc, infos = venv.step(np.tile(a, (2, 1)))
    assert np.isfinite(obs).all() and np.isfinite(r).all()
    with pytest.raises(ValueError, match="outside the action range"):
        u.gains_to_action(w.replace(w_du=10.0))


@pytest.mark.parametrize("baseline", ["noilc", "ccnoilc"])
def test_a_norm_optimal_law_is_the_rewards_baseline(baseline):
    """``baseline="noilc"|"ccnoilc"``: the lockstep baseline run learns what ``learning_run``
    learns with that law's designed weights and the run's noise, the reward is the log ratio of
    the two scores, and Gymnasium's checker passes; an unknown baseline is one clear error."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from stage_env.runs import learning_run

    env = gym.make("stage_env/FlexureStage-v5", task="square", scheme="ilc", baseline=baseline,
                   iterations_per_run=4)
    check_env(env.unwrapped, skip_render_check=True)
    u = env.unwrapped
    # the designed weights, as their float32 action gives them back (params.snap_to_actions)
    designed = default_params(load_task("square"), baseline)
    for key, value in designed.to_dict().items():
        assert getattr(u.baseline_gains, key) == pytest.approx(value, rel=1e-6), key
    _, info = env.reset(seed=5)
    a = u.gains_to_action(default_params(load_task("square"), "ilc"))
    infos = []
    for _ in range(4):
        _, r, *_, i = env.step(a)
        infos.append((r, i))
        env.reset()
    seed = info["run_seed"]
    h = learning_run("square", baseline, u.baseline_gains, iterations=4, seeds=[seed])
    np.testing.assert_allclose([i["baseline_contour_rms_um"] for _, i in infos],
                               h.metrics["contour_rms_um"][1:, 0], rtol=1e-9)
    r, i = infos[-1]
    assert r == pytest.approx(np.log(i["baseline_score_um"] / i["score_um"]), rel=1e-9)
    track = h.metrics["tracking_rms_um"][:, 0]
    assert np.all(track[-1] < 0.5 * track[0])  # it learns
    with pytest.raises(ValueError, match="unknown baseline"):
        gym.make("stage_env/FlexureStage-v5", task="square", baseline="pd")


@pytest.mark.parametrize("scheme", ["noilc", "ccnoilc"])
def test_random_and_optuna_tune_the_weights_within_the_robust_condition(scheme, tmp_path):
    """The weight tuners search the environments' action box of the weights, keep to the
    norm-optimal robust condition (``design.norm_optimal_holds``), start from the designed
    weights (so they never score worse on the tuning objective), and the result round-trips
    through JSON with its record; the same seed gives the same weights."""
    from stage_env.design import norm_optimal_holds, norm_optimal_peaks
    from tuning import get_tuner
    from tuning.base import gains_to_search, nominal_task

    sim = Simulator(nominal_task("square"))
    for method in ("random", "optuna"):
        w = get_tuner(method).tune("square", scheme, budget=201 * 4, seed=1)
        rec = w.tuning
        assert isinstance(w, NormOptimalWeights) and rec["scheme"] == scheme
        assert rec["certificate"]["certified"]
        assert norm_optimal_holds(norm_optimal_peaks(sim.model, scheme, w))
        assert rec["trials_used"] <= 201 * 4 and rec["candidates"] >= 1
        z = gains_to_search(w, scheme, sim.model)  # inside the box: the action of the weights
        assert z.shape == ((2,) if scheme == "noilc" else (3,)) and np.all(np.abs(z) <= 1)
        back = NormOptimalWeights.from_json(w.to_json(tmp_path / "w.json"))
        assert back == w and back.tuning["method"] == method
    again = get_tuner("optuna").tune("square", scheme, budget=201 * 4, seed=1)
    assert again == w


def test_the_pd_form_tuners_refuse_the_weights_in_one_line(capsys, tmp_path):
    """cvxpy and casadi are built on the PD-type law's form: asked for the norm-optimal
    weights they say so and name the tuners that do (the CLI: one line, exit 2)."""
    from stage_env.cli import main
    from tuning import get_tuner

    with pytest.raises(ValueError, match="random, optuna"):
        get_tuner("cvxpy").tune("square", "noilc")
    assert main(["tune", "square", "--method", "casadi", "--scheme", "ccnoilc",
                 "--out", str(tmp_path / "w.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "PD-type" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "w.json").exists()


def test_a_leaderboard_method_of_tuned_weights():
    """``noilc-random`` is a leaderboard method: random's weights for ``noilc``, tuned once and
    evaluated like every tuner's (on the truth plant, its record carried along)."""
    from benchmarks.leaderboard import ALL_METHODS, TUNED_METHODS, run_cell, tune_job

    assert {"noilc-random", "ccnoilc-optuna"} <= set(ALL_METHODS)
    assert TUNED_METHODS["ccnoilc-optuna"] == ("optuna", "ccnoilc")
    job = tune_job("square", "noilc-random", budget=201 * 2)
    assert "error" not in job, job.get("error")
    assert job["scheme"] == "noilc" and job["gains"]["tuning"]["method"] == "random"
    cell = run_cell("square", "noilc-random", 0, job, 6, {})
    assert "error" not in cell, cell.get("error")
    assert cell["scheme"] == "noilc" and cell["budget"] == 201 * 2 and np.isfinite(cell["score_um"])


def test_the_lifted_input_map_has_its_known_factors():
    """Without Q the nominal input map of ``noilc`` is ``w_du (w_e P^T P + w_du I)^-1``: its
    norm and radius are ``w_du / (w_e s_min^2 + w_du)`` with s_min P's smallest singular value
    (below 1: monotone, but near 1 where P is small); ``ccnoilc`` without contour weight has
    the same; with Q the map is ``Q`` times it, and ``certify`` reports its factors."""
    from stage_env.noilc import input_map, lifted_factors
    from stage_env.qfilter import q_filter

    sim, (px, py) = _processes(periods=1)
    w = NormOptimalWeights(w_e=2.0, w_du=0.05)
    s_min = min(np.linalg.svd(p.dense(), compute_uv=False).min() for p in (px, py))
    known = w.w_du / (w.w_e * s_min ** 2 + w.w_du)
    got = lifted_factors(px, py, "noilc", w)
    assert got["norm2_lifted"] == pytest.approx(known, rel=1e-9)
    assert got["rho_lifted"] == pytest.approx(known, rel=1e-9)
    cc = NormOptimalWeights(w_c=0.0, w_x=2.0, w_y=2.0, w_du=0.05)
    got_cc = lifted_factors(px, py, "ccnoilc", cc, None, sim.normal[:, 1:])
    assert got_cc["norm2_lifted"] == pytest.approx(known, rel=1e-9)
    q = q_filter(1000.0, 2, sim.fs_hz)
    (t,) = input_map(px, py, "noilc", w, q)[:1]
    s = w.w_du * np.linalg.inv(w.w_e * px.dense().T @ px.dense() + w.w_du * np.eye(sim.n))
    np.testing.assert_allclose(t, q.apply(s.T).T, atol=1e-10)
    from tuning import certify

    cert = certify(sim.model, "noilc", default_params(sim.task, "noilc"))
    assert cert["certified"] and 0 < cert["rho"] <= cert["norm2"] + 1e-12 < 1


def test_the_norm_optimal_analysis_is_the_librarys_and_the_command_prints_it(capsys):
    """``lifted.analyze_norm_optimal`` is what ``stage-ilc analyze --scheme noilc --json``
    prints (the command adds the task and scheme); on a short trial the lifted map is formed and
    a robust monotone law's nominal contraction lies below 1; a PD scheme is refused."""
    import json

    from stage_env.cli import main
    from stage_env.lifted import analyze_norm_optimal

    task = load_task("circle-200hz").with_overrides(trajectory={"periods": 1})
    res = analyze_norm_optimal(task, "noilc")
    assert res["samples"] <= 1000 and res["norm2_lifted"] is not None
    assert res["robust_monotone"] and 0 < res["contraction"] < 1
    assert main(["analyze", "circle-200hz", "--scheme", "noilc", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    lib = analyze_norm_optimal("circle-200hz", "noilc")
    lib.pop("samples")
    assert printed == {"task": "circle-200hz", "scheme": "noilc", **lib}
    with pytest.raises(ValueError, match="norm-optimal schemes"):
        analyze_norm_optimal(task, "ilc")
