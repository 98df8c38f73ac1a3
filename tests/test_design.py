"""Default gains: the design rule, and gains that hold over 200 iterations on the truth plant,
on the named tasks and on tasks the rule has never seen."""

import numpy as np
import pytest

from stage_env.design import MARGIN, default_params, design_ilc, design_weights, split_gains
from stage_env.lifted import analyze
from stage_env.registry import get_scheme
from stage_env.runs import learning_run
from stage_env.score import ScoreSpec
from stage_env.simulate import Simulator
from stage_env.tasks import load_task, task_from_dict

NAMED = ("circle-5hz", "circle-200hz", "square")
LEARNING = ("ilc", "ilc+ccilc", "ilc+nlccilc")


def _nominal_sim(task):
    return Simulator(task.with_overrides(truth={"preset": "nominal"}))


@pytest.mark.parametrize("name", NAMED)
@pytest.mark.parametrize("rule", ["pd", "noilc", "ccnoilc"])
def test_named_tasks_hold_the_rules_gains(name, rule):
    """The [gains] tables of the named tasks are what the rules design for them (the PD gains'
    and the reference laws' weights), and the PD rule's robust monotone condition holds with its
    margin."""
    task = load_task(name)
    sim = _nominal_sim(task)
    if rule == "pd":
        design = design_ilc(sim.model)  # what design_gains splits for each scheme, designed once
        assert design.robust_peak <= 1.0 - MARGIN
        for scheme in LEARNING:
            assert task.default_gains[scheme] == split_gains(design.gains, scheme), scheme
    else:
        assert task.default_gains[rule] == design_weights(sim.model, rule)


def _holds_and_beats_pi(task, scheme, gains=None, seeds=(0,), spec=None, first=None):
    """The judged run, and whether every trial from ``first`` (default: the score's
    iteration) to the horizon scores below the PI-only trial."""
    spec = spec or ScoreSpec()
    first = spec.iteration if first is None else first
    pi = learning_run(task, "pi", iterations=0, seeds=list(seeds)).judge(ScoreSpec(1, 1))
    h = learning_run(task, scheme, gains, iterations=spec.horizon, seeds=list(seeds))
    res = h.judge(spec)
    hist = np.array(res["score_history_um"])
    return res, bool((hist[first:] < pi["score_history_um"][0]).all())


@pytest.mark.parametrize("name", NAMED)
@pytest.mark.parametrize("scheme", LEARNING)
def test_default_gains_hold_over_200_iterations_and_beat_pi(name, scheme):
    """On each named task's truth plant (with its gauge noise): no divergence, the score at
    iteration 200 within 1.1x the score at 30, and below PI's at every iteration 1 ... 200 (the
    rule prefers gains whose trials never score worse than PI's on the nominal model)."""
    res, beats = _holds_and_beats_pi(load_task(name), scheme, first=1)
    assert res["holds"], res["score_at_horizon_um"] / res["score_at_iteration_um"]
    assert beats


def test_default_gains_are_certified_with_a_margin():
    """rho, and the norm that guarantees monotone convergence, below 1 - 1e-3 on the nominal
    model of every named task."""
    for name in ("circle-200hz", "square"):
        for scheme in LEARNING:
            a = analyze(name, scheme)
            assert a["rho"] < 1 - 1e-3 and a["rho_upper_gain"] < 1 - 1e-3, (name, scheme)
            assert a["norm2"] < 1 - 1e-3 and a["norm2_robust"] < 1, (name, scheme)


def _unseen(tmp_path, trajectory: str, truth: str, noise_um: float) -> object:
    p = tmp_path / "unseen.toml"
    p.write_text(f"[trajectory]\n{trajectory}\n[truth]\n{truth}\n"
                 f"[noise]\nmeasurement_std_um = {noise_um}\n")
    return load_task(str(p))


@pytest.mark.parametrize("case", ["circle-160hz", "samples"])
def test_designed_gains_hold_on_tasks_the_rule_has_not_seen(tmp_path, case):
    """Task files without [gains], within the class the rule's margin covers: a 160 Hz circle
    on a truth plant with +15 % gain, poles 0.9x, 1 % coupling and a 2 kHz mode (damping 0.02),
    and a sampled closed path (a rounded triangle read from CSV) with -10 % gain, 2 % coupling
    and a 1.6 kHz mode of damping 0.01, 8 nm gauge noise: the designed gains hold and every
    trial after the first scores below the PI trial."""
    if case == "circle-160hz":
        task = _unseen(tmp_path, 'kind = "circle"\nradius_um = 4.0\nfreq_hz = 160.0\nperiods = 5',
                       "gain_scale_x = 1.15\ngain_scale_y = 1.15\npole_scale_x = 0.9\n"
                       "pole_scale_y = 0.9\ncoupling = 0.01\nflexible_mode_hz = 2000.0\n"
                       "flexible_mode_damping = 0.02", 0.005)
    else:
        th = np.linspace(0.0, 2 * np.pi, 400, endpoint=False)
        r = 4.0 + 0.6 * np.cos(3 * th)
        csv = tmp_path / "path.csv"
        np.savetxt(csv, np.c_[r * np.cos(th), r * np.sin(th)], delimiter=",", header="x_um,y_um",
                   comments="")
        task = _unseen(tmp_path, f'kind = "samples"\nfile = "{csv.name}"\nperiods = 3',
                       "gain_scale_x = 0.9\ngain_scale_y = 0.9\ncoupling = 0.02\n"
                       "flexible_mode_hz = 1600.0\nflexible_mode_damping = 0.01", 0.008)
    assert not task.default_gains  # every gain set comes from the rule
    res, beats = _holds_and_beats_pi(task, "ilc+nlccilc", first=1)
    assert res["holds"] and beats


def _five_khz_task(ki_scale: float = 1.0):
    """A stage sampled at 5 kHz (drawn by the class sweep), a 179 Hz circle of one period (28
    samples) from rest, truth plant at the class's corner (gain 0.85, poles 0.9)."""
    return task_from_dict({
        "trajectory": {"kind": "circle", "freq_hz": 5000.0 / 28, "radius_um": 1.0, "periods": 1},
        "nominal": {"x": {"num": [1011415.9182653024], "den": [1.0, 3672.9109329789844, 3553057.5843921686]},
                    "y": {"num": [1011415.9182653024], "den": [1.0, 1507.9644737231008, 3553057.5843921686]}},
        "feedback": {"kp": 0.2625933106617845, "ki": 4821.231621702852 * ki_scale, "fs_hz": 5000.0},
        "truth": {"preset": "nominal", "gain_scale_x": 0.85, "pole_scale_x": 0.9, "gain_scale_y": 0.85,
                  "pole_scale_y": 0.9},
        "noise": {"measurement_std_um": 0.0}})


def test_a_pi_that_diverges_at_the_class_edge_gets_no_default_gains():
    """The drawn stage's PI stabilises the nominal loop but not the y axis at gain x1.2, poles
    x0.9 (a closed-loop pole at |z| 1.011): neither rule designs defaults (one line naming the
    edge), and a PI run, which needs none, still runs."""
    task = _five_khz_task()
    for scheme in ("ilc", "ilc+nlccilc", "noilc"):
        with pytest.raises(ValueError, match=r"does not stabilise the y axis at the class's edge "
                                             r"\(gain x1.2, poles x0.9") as err:
            default_params(task, scheme)
        assert "\n" not in str(err.value)
    res = learning_run(task, "pi", iterations=0).judge(ScoreSpec(1, 1))
    assert np.isfinite(res["score_history_um"][0])


def test_the_rule_widens_its_q_cutoffs_where_its_grid_does_not_hold(monkeypatch):
    """Where no candidate of the main grid passes (here: its cutoffs above what 5 kHz admits),
    the rule ranks the ``FALLBACK_Q_CUTOFFS_HZ`` too; its choice holds on the class's corner
    for plain ILC and the cross-coupled splits and stays below the PI trial."""
    from stage_env import design
    from stage_env.model import Model

    monkeypatch.setitem(design.CANDIDATES, "q_cutoff_hz", (3000.0,))
    monkeypatch.setattr(design, "REFINE_ROUNDS", 0)  # the grid's choice, not refined
    task = _five_khz_task(ki_scale=0.8)  # a PI that holds the loop on the class's edges
    chosen = design_ilc(Model.of(task.with_nominal_truth()))
    assert chosen.gains.q_cutoff_hz in design.FALLBACK_Q_CUTOFFS_HZ
    for scheme in LEARNING:
        res, beats = _holds_and_beats_pi(task, scheme, split_gains(chosen.gains, scheme), first=1)
        assert res["holds"] and beats, scheme


def test_the_refinement_improves_on_the_grids_choice_for_every_scheme_and_holds_on_the_edges(
        monkeypatch):
    """On the 5 kHz stage the compass search moves off the grid's choice (per-axis gains, a
    cutoff between the grid's): a lower ranked score on the nominal model for plain ILC and both
    cross-coupled splits, within the robust condition's margin, holding on every edge of the
    class and, on the truth plant at its corner, below the PI trial in every trial."""
    from stage_env import design
    from stage_env.model import Model

    task = _five_khz_task(ki_scale=0.8)
    model = Model.of(task.with_nominal_truth())
    refined = design_ilc(model)
    monkeypatch.setattr(design, "REFINE_ROUNDS", 0)
    grid = design_ilc(model)
    assert refined.gains != grid.gains and refined.robust_peak <= 1.0 - MARGIN
    nominal, edges = Simulator(task.with_nominal_truth()), design.edge_simulators(task)
    for scheme in LEARNING:
        new, old = (design.simulated_score(nominal, scheme, split_gains(d.gains, scheme))
                    for d in (refined, grid))
        assert new[:2] == (False, False) and new[2] < 0.9 * old[2], scheme
        split = split_gains(refined.gains, scheme)
        assert design.robust_peak(model, scheme, split) <= 1.0 - MARGIN, scheme  # per-axis gains
        assert design._holds_on(edges, scheme, split), scheme
        res, beats = _holds_and_beats_pi(task, scheme, split_gains(refined.gains, scheme), first=1)
        assert res["holds"] and beats, scheme


def test_a_task_without_gains_gets_designed_gains_for_every_scheme():
    task = task_from_dict({"trajectory": {"kind": "circle", "freq_hz": 100.0}})
    g = default_params(task, "ilc+nlccilc")
    assert g.alpha > 0 and g.kp_eps > 0 and min(g.ki) > 0
    assert default_params(task, "ilc").kp_eps == 0 and default_params(task, "ilc+ccilc").alpha == 0
    assert default_params(task, "ilc") is default_params(task, "ilc")  # designed once


def _hand_weight(f_hz, r0, mode_hz, z):
    """``W(f)`` as the README states it, written here: ``r0`` plus the mode's relative error
    below ``mode_hz`` and its peak above."""
    out = []
    for f in np.atleast_1d(f_hz):
        x = min(f / mode_hz, 1.0)
        out.append(r0 + abs(complex(x * x, -2 * z * x) / complex(1 - x * x, 2 * z * x)))
    return np.array(out)


#: a stage measured better than the default class: 5 % error, its mode at 3 kHz or above, damping 0.02
KNOWN = {"relative_error": 0.05, "mode_min_hz": 3000.0, "mode_damping": 0.02}


def test_the_uncertainty_class_is_the_tasks_and_its_weight_is_the_stated_one():
    """Without ``[uncertainty]`` a task has the default class (the named tasks' numbers stay);
    with one, ``W`` at three frequencies is the hand value (DC: the flat error; half the mode's
    frequency: plus the mode's error there; above it: the peak ``r0 + |1 - 2jz| / 2z``), the edges
    follow the ranges, and the robust condition of the same gains is smaller."""
    from stage_env.design import robust_peak
    from stage_env.uncertainty import Uncertainty

    assert load_task("circle-200hz").uncertainty == Uncertainty()
    task = load_task("circle-200hz").with_overrides(uncertainty={**KNOWN, "gain_range": [0.95, 1.0]})
    unc = task.uncertainty
    got = unc.weight(np.array([0.0, 1500.0, 4500.0]))
    hand = [0.05, 0.05 + abs((0.25 - 0.02j) / (0.75 + 0.02j)), 0.05 + abs(1 - 0.04j) / 0.04]
    assert got == pytest.approx(hand, rel=1e-12)
    assert got == pytest.approx(_hand_weight([0.0, 1500.0, 4500.0], 0.05, 3000.0, 0.02), rel=1e-12)
    assert unc.edges == ((0.95, 0.9), (0.95, 1.0), (0.95, 1.1), (1.0, 0.9), (1.0, 1.1))
    g = task.default_gains["ilc"]
    wide = robust_peak(Simulator(load_task("circle-200hz").with_nominal_truth()).model, "ilc", g)
    narrow = robust_peak(Simulator(task.with_nominal_truth()).model, "ilc", g)
    assert narrow < wide - 0.05, (narrow, wide)


@pytest.mark.parametrize("known", [False, True], ids=["default-class", "known-stage"])
def test_robust_condition_of_many_gain_sets_equals_scipys_filter_response(known):
    """``RobustCondition`` (the analytic |H|^2 of the digital Butterworth, all gain sets at
    once) against the condition written with ``scipy.signal.butter`` and ``freqz`` per gain
    set and the stated ``W`` (``_hand_weight``), on random gain sets of every scheme: for the
    default class and for a task's own ``[uncertainty]``."""
    from scipy import signal

    from stage_env.design import RobustCondition, contour_levels, process_response
    from stage_env.params import action_dim, gain_row
    from stage_env.schemes import learning_response
    from tuning.base import nominal_task, search_to_gains

    task = nominal_task("square")
    if known:
        task = task.with_overrides(uncertainty=KNOWN)
    sim = Simulator(task)
    cond = RobustCondition(sim.model)
    fs = sim.path.fs_hz
    r0, mode, z = ((KNOWN["relative_error"], KNOWN["mode_min_hz"], KNOWN["mode_damping"]) if known
                   else (0.2, 1500.0, 0.01))
    grid = np.sort(np.append(np.geomspace(1e-5, np.pi * 0.999, 1500), 2 * np.pi * mode / fs))
    assert np.array_equal(grid, cond.grid)
    wgt = _hand_weight(grid * fs / (2 * np.pi), r0, mode, z)
    p_axes = process_response(sim.model, grid)
    rng = np.random.default_rng(3)
    for scheme in LEARNING:
        gs = [search_to_gains(rng.uniform(-1, 1, action_dim(scheme)), scheme, sim.model) for _ in range(8)]
        fast = cond.peaks(np.array([gain_row(g) for g in gs]), scheme, 2)
        for g, got in zip(gs, fast, strict=True):
            q = np.abs(signal.freqz(*signal.butter(2, g.q_cutoff_hz, fs=fs), worN=grid)[1]) ** 2
            ref = max(float(np.max(q * (np.abs(1 - lp) + wgt * np.abs(lp))))
                      for ax, p in enumerate(p_axes) for s in contour_levels(scheme, g.alpha)
                      for lp in [learning_response(grid, g.kp[ax] + s * g.kp_eps,
                                                   g.kd[ax] + s * g.kd_eps, g.ki[ax]) * p])
            assert got == pytest.approx(ref, rel=1e-10)


def test_the_compiled_condition_decides_as_the_reference_does():
    """``RobustCondition.peaks_until`` (compiled, stopped at the first frequency above the
    limit) against ``peaks``: on 600 gain rows drawn over the action box and near the defaults,
    of every PD scheme and Q orders 2 and 4, on two tasks and on the quick grid, the same
    decision for every row, and the same peak to 1e-12 where the row meets the limit; above it
    the value returned is above the limit."""
    from stage_env.design import MARGIN, RobustCondition
    from stage_env.params import action_dim, actions_to_rows

    rng = np.random.default_rng(11)
    limit = 1.0 - MARGIN
    for name in ("square", "circle-200hz"):
        task = load_task(name)
        for step in (1, 10):
            cond = RobustCondition(Simulator(task.with_nominal_truth()).model, step=step)
            for scheme in LEARNING:
                base = task_action(task, scheme)
                a = np.vstack([rng.uniform(-1, 1, (50, action_dim(scheme))),
                               np.clip(base + 0.2 * rng.standard_normal((50, base.size)), -1, 1)])
                rows = actions_to_rows(a, scheme, task.feedback.ki, 2, task.feedback.kp)
                for order in (2, 4):
                    ref = cond.peaks(rows, scheme, order)
                    got = cond.peaks_until(rows, scheme, order, limit)
                    np.testing.assert_array_equal(got <= limit, ref <= limit)
                    ok = ref <= limit
                    assert ok.any() and (~ok).any()
                    np.testing.assert_allclose(got[ok], ref[ok], rtol=1e-12)


def task_action(task, scheme):
    """The action of ``task``'s default gains for ``scheme``."""
    from stage_env.params import params_to_action

    return params_to_action(default_params(task, scheme), scheme, task.feedback.ki, task.feedback.kp)


def test_w_covers_the_relative_error_of_p_on_the_box_it_is_documented_to():
    """The design rule's ``W(f)`` against the relative error ``|P'/P - 1|`` of the closed-loop
    process sensitivity ``P = G / (1 + C G)``, computed independently (scipy's ZOH of the paper's
    continuous axes, the backward-Euler PI by hand) for the named tasks' stage: at most 1 at every
    frequency at the corners of the gain and pole errors W covers (gain -9 ... +12 %, poles +-6 %
    per axis) and at 40 plants drawn inside them. Beyond (gain +20 %, poles x1.1) the error near
    the loop's crossover exceeds W by 1.5-1.8x, as docs/details.md says (the model's assumptions in full)."""
    import itertools

    from scipy import signal

    task = load_task("circle-200hz")
    fs, ts = task.fs_hz, 1.0 / task.fs_hz
    kp, ki = task.feedback.kp, task.feedback.ki
    f = np.geomspace(1.0, 0.999 * fs / 2, 3000)
    w = 2 * np.pi * f / fs
    c = kp + ki * ts / (1 - np.exp(-1j * w))
    weight = task.uncertainty.weight(f)

    def p(axis, gain=1.0, pole=1.0):
        num = [gain * axis.theta0 * pole**2]
        den = [1.0, axis.theta2 * pole, axis.theta1 * pole**2]
        bd, ad, _ = signal.cont2discrete((num, den), ts, method="zoh")
        g = signal.freqz(np.ravel(bd), ad, worN=w)[1]
        return g / (1 + c * g)

    def worst(axis, plants):
        p0 = p(axis)
        return max(float(np.max(np.abs(p(axis, **pl) / p0 - 1) / weight)) for pl in plants)

    rng = np.random.default_rng(5)
    box = [dict(gain=g, pole=q) for g, q in itertools.product((0.91, 1.0, 1.12), (0.94, 1.0, 1.06))]
    box += [dict(gain=rng.uniform(0.91, 1.12), pole=rng.uniform(0.94, 1.06)) for _ in range(40)]
    for axis in task.nominal:
        assert worst(axis, box) <= 1.0
        beyond = worst(axis, [dict(gain=1.2, pole=1.1)])
        assert 1.5 < beyond < 1.8, beyond


def test_a_path_faster_than_learning_follows_gets_defaults_that_learn_nothing(capsys, tmp_path):
    """A 5 kHz circle sampled at 20 kHz (4 samples a period, 7 periods): no candidate of the rule
    holds and stays below the PI trial on the nominal model, so the PD defaults learn nothing,
    ``evaluate`` says so in one line, and on a truth plant at the class's corner the run holds
    at the PI trial's score (the rule's best learning candidate there scores above it)."""
    from stage_env import cli, design
    from stage_env.model import Model

    spec = {"trajectory": {"kind": "circle", "freq_hz": 5000.0, "periods": 7},
            "feedback": {"fs_hz": 20000.0}}
    task = task_from_dict(spec)
    chosen = design_ilc(Model.of(task.with_nominal_truth()))
    assert not chosen.learns and not design.learns(chosen.gains)
    for scheme in LEARNING:
        assert not design.learns(default_params(task, scheme)), scheme
    corner = task.with_overrides(truth={"preset": "nominal", "gain_scale_x": 0.85, "pole_scale_x": 0.9,
                                        "gain_scale_y": 1.2, "pole_scale_y": 1.1, "coupling": 0.02})
    res, _ = _holds_and_beats_pi(corner, "ilc", default_params(task, "ilc"), first=1)
    assert res["holds"]
    pi = learning_run(corner, "pi", iterations=0).judge(ScoreSpec(1, 1))["score_history_um"][0]
    assert res["score_um"] <= 1.01 * pi
    path = tmp_path / "fast.toml"
    path.write_text('[trajectory]\nkind = "circle"\nfreq_hz = 5000.0\nperiods = 7\n'
                    '[feedback]\nfs_hz = 20000.0\n')
    capsys.readouterr()
    assert cli.main(["evaluate", str(path), "--scheme", "ilc", "--iterations", "2", "--json"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "default ilc gains learn nothing" in err[0]


def test_the_recommended_scheme_follows_the_stage():
    """``recommended_scheme``: on the named 200 Hz circle (5 nm gauges) the paper's law ranks
    below the norm-optimal one on the nominal model and is kept; on a 100 / 200 Hz Lissajous
    figure with noise-free gauges, its PD law with the named circle's tables (a PD design of
    this path costs 40 s) and its norm-optimal law designed, the norm-optimal law learns far
    below the PD law's plateau (under ``RECOMMEND_RATIO`` of it: 0.02x) and is recommended.
    Each verdict is the rule applied to the scores it reports, and those are the candidates'
    judged runs."""
    from stage_env.design import RECOMMEND_CANDIDATES, RECOMMEND_RATIO, recommended_scheme

    named = load_task("circle-200hz")
    pd_law, reference = RECOMMEND_CANDIDATES
    tables = {k: v for k, v in named.spec["gains"].items() if get_scheme(k).pd}
    quiet = task_from_dict({"trajectory": {"kind": "lissajous", "amp_x_um": 4.0, "amp_y_um": 3.0,
                                           "freq_x_hz": 100.0, "freq_y_hz": 200.0, "periods": 3},
                            "noise": {"measurement_std_um": 0.0}, "gains": tables},
                           name="quiet-lissajous")
    assert pd_law in quiet.default_gains and reference not in quiet.default_gains
    for task, want in ((named, pd_law), (quiet, reference)):
        rec = recommended_scheme(task)
        assert rec.scheme == want, rec
        ratio = rec.scores_um[reference] / rec.scores_um[pd_law]
        assert (ratio < RECOMMEND_RATIO) == (want == reference) and f"{ratio:.2f}x" in rec.reason
        nominal = task.with_nominal_truth()
        for scheme, score in rec.scores_um.items():
            res = learning_run(nominal, scheme, default_params(task, scheme),
                               iterations=task.score.horizon, seeds=[0]).judge()
            assert res["holds"] and res["score_um"] == score, scheme


def test_runs_stopped_above_a_bound_are_those_that_cannot_beat_it():
    """``_run_scores_many(..., stop_above=b)``: a run it stops is one whose full run ranks at
    ``b`` or above (the ranked score is the worst trial from ``score.iteration`` on), and the
    runs it finishes have the full runs' numbers exactly."""
    from stage_env.design import STOPPED, _run_scores_many

    task = load_task("circle-200hz")
    nominal = Simulator(task.with_nominal_truth())
    g = task.default_gains["ilc"]
    sets = [g.replace(kp=(f * g.kp[0], f * g.kp[1]), kd=(f * g.kd[0], f * g.kd[1]))
            for f in (0.05, 0.2, 0.5, 1.0, 1.3, 1.6)]
    full = _run_scores_many(nominal, "ilc", sets)
    bound = float(np.median([s[2] for s in full]))
    got = _run_scores_many(nominal, "ilc", sets, stop_above=bound)
    assert STOPPED in got and any(s != STOPPED for s in got)
    for a, b in zip(full, got, strict=True):
        if b == STOPPED:
            assert a[0] or a[2] >= bound, (a, bound)
        else:
            assert a == b and a[2] < bound


def test_the_refined_gains_are_rounded_inside_the_search_box():
    """``rounded_in_box``: 3 significant digits, but a gain at the box's top edge (kd = 50
    feedback kp, 53.675 for kp 1.0735) that rounding would take past it (53.7: no action of
    the environment, as a drawn sweep task found) is rounded down (53.6); values inside the
    box round to nearest."""
    from stage_env.design import rounded_in_box
    from stage_env.params import action_names, params_to_search, search_to_params

    task = task_from_dict({"feedback": {"kp": 1.0735}})
    fb = task.feedback
    z = np.zeros(len(action_names("ilc")))
    z[list(action_names("ilc")).index("kd_x")] = 1.0  # the top of kd_x's range
    g = search_to_params(z, "ilc", fb.ki, task.fs_hz, 4, fb.kp)
    assert g.kd[0] == pytest.approx(53.675)
    with pytest.raises(ValueError, match="outside the action range"):
        params_to_search(g.replace(kd=(53.7, g.kd[1])), "ilc", fb.ki, fb.kp)
    r = rounded_in_box(g, fb, task.fs_hz)
    assert r.kd[0] == 53.6 and r.kd[1] == float(f"{g.kd[1]:.3g}") and r.kp[0] == float(f"{g.kp[0]:.3g}")
    params_to_search(r, "ilc", fb.ki, fb.kp)  # in the box
    inside = g.replace(kd=(12.345, g.kd[1]))
    assert rounded_in_box(inside, fb, task.fs_hz).kd[0] == 12.3
