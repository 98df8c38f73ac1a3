"""The one score: per trial on hand-made trials, over a horizon, ``holds``, and bad [score]."""

import json

import numpy as np
import pytest

from stage_env.cli import main
from stage_env.design import default_params
from stage_env.runs import learning_run
from stage_env.score import HOLD_RATIO, ScoreSpec, judge, trial_score
from stage_env.simulate import Simulator, TrialRecord
from stage_env.tasks import load_task


def _record(sim: Simulator, position: np.ndarray) -> TrialRecord:
    """A noise-free trial whose positions are given (one run)."""
    pos = position[None]
    volt = np.zeros((1, 2, sim.n))
    return TrialRecord(pos, pos.copy(), volt, volt.copy(), np.zeros(1, dtype=bool))


def test_score_of_hand_made_trials_with_known_errors():
    """A stage on a circle 30 nm outside the reference, in phase: contour and tracking error
    30 nm (per axis RMS 30 / sqrt(2) nm); a stage on the reference circle but late by a phase
    phi: no contour error, a tracking error of length 2 R sin(phi / 2)."""
    task = load_task("circle-200hz").with_overrides(truth={"preset": "nominal"})
    sim = Simulator(task)
    r, w = 5.0, 0.1
    ref = sim.reference
    theta = np.unwrap(np.arctan2(ref[1], ref[0]))
    outside = _record(sim, ref * (r + 0.03) / r)
    m = sim.metrics(outside)
    assert m["contour_rms_um"][0] == pytest.approx(0.03, rel=1e-6)
    np.testing.assert_allclose(m["tracking_rms_um"][0], [0.03 / np.sqrt(2)] * 2, rtol=1e-3)
    assert trial_score(m["contour_rms_um"], m["tracking_rms_um"], w)[0] == pytest.approx(
        np.hypot(0.03, w * 0.03), rel=1e-3)
    phi = 0.02
    late = _record(sim, r * np.stack([np.cos(theta - phi), np.sin(theta - phi)]))
    m = sim.metrics(late)
    lag = 2 * r * np.sin(phi / 2)
    assert m["contour_rms_um"][0] < 1e-9
    np.testing.assert_allclose(m["tracking_rms_um"][0], [lag / np.sqrt(2)] * 2, rtol=1e-3)
    assert trial_score(m["contour_rms_um"], m["tracking_rms_um"], w)[0] == pytest.approx(
        w * lag, rel=1e-3)


def _history(contour: np.ndarray, tracking: float = 0.0, diverged_at: int | None = None) -> dict:
    k = len(contour)
    div = np.zeros((k, 1), dtype=bool)
    if diverged_at is not None:
        div[diverged_at:] = True
    return {"contour_rms_um": np.asarray(contour, float)[:, None],
            "tracking_rms_um": np.full((k, 1, 2), tracking), "diverged": div}


def test_judged_over_the_window_and_holds():
    spec = ScoreSpec(iteration=3, horizon=6, tracking_weight=0.0)
    flat = judge(_history([9.0, 5.0, 3.0, 1.0, 1.0, 1.05, 1.0]), spec)
    assert flat["score_um"] == pytest.approx(1.05) and flat["worst_iteration"] == 5
    assert flat["score_at_iteration_um"] == 1.0 and flat["score_at_horizon_um"] == 1.0
    assert flat["holds"]
    climbing = judge(_history([9.0, 5.0, 3.0, 1.0, 1.2, 1.5, 2.0]), spec)
    assert climbing["score_um"] == 2.0 and not climbing["holds"]
    edge = judge(_history([9.0, 5.0, 3.0, 1.0, 1.0, 1.0, HOLD_RATIO * 1.0]), spec)
    assert edge["holds"]
    diverged = judge(_history([9.0, 5.0, 3.0, 1.0, 1.0, 1.0, 1.0], diverged_at=5), spec)
    assert not diverged["holds"]
    # at the noise floor: within HOLD_FLOOR floors at the horizon holds; above it, the ratio
    # decides; a divergence never holds
    assert judge(_history([9.0, 5.0, 3.0, 1.0, 1.2, 1.5, 2.0]), spec, 1.0)["holds"]
    assert not judge(_history([9.0, 5.0, 3.0, 1.0, 1.2, 1.5, 2.01]), spec, 1.0)["holds"]
    assert not judge(_history([9.0, 5.0, 3.0, 1.0, 1.0, 1.0, 1.0], diverged_at=5), spec,
                     1.0)["holds"]
    short = judge(_history([9.0, 5.0, 3.0]), spec)
    assert "score_um" not in short and "needs 6" in short["score_note"]
    # the tracking term: w^2 t^2 under the root
    w = judge(_history([0.0] * 7, tracking=2.0), ScoreSpec(3, 6, 0.5))
    assert w["score_um"] == pytest.approx(0.5 * np.hypot(2.0, 2.0))


def test_contour_only_gains_score_far_worse_than_plain_ilc():
    """Gains that learn through the contour error alone (kp = kd = 0) leave the stage behind
    its reference along the path: a small contour error, a tracking error of micrometres, and
    a score far above plain ILC's."""
    task = load_task("circle-200hz")
    spec = ScoreSpec(iteration=30, horizon=30)
    ilc = learning_run(task, "ilc", iterations=30, seeds=[0]).judge(spec)
    g = default_params(task, "ilc+nlccilc").replace(kp=(0.0, 0.0), kd=(0.0, 0.0), kp_eps=4.0, kd_eps=10.0)
    cc = learning_run(task, "ilc+nlccilc", g, iterations=30, seeds=[0])
    only = cc.judge(spec)
    assert cc.final()["tracking_rms_um"].min() > 1.0  # um: far behind along the path
    assert only["score_um"] > 5 * ilc["score_um"]


def test_a_run_whose_error_rises_after_iteration_30_does_not_hold():
    """The paper's PD law without the integral term on the square task (kp 0.5 V/um, Q at
    800 Hz): the low-frequency error travels toward the trial's end and the score at iteration
    200 is far above the score at 30, which ``holds`` says."""
    task = load_task("square")
    g = default_params(task, "ilc").replace(kp=(0.5, 0.5), kd=(0.0, 0.0), ki=(0.0, 0.0),
                                      q_cutoff_hz=800.0)
    h = learning_run(task, "ilc", g, iterations=200, seeds=[0])
    res = h.judge(ScoreSpec())
    assert res["score_at_horizon_um"] > HOLD_RATIO * res["score_at_iteration_um"]
    assert not res["holds"]


@pytest.mark.parametrize("section, match", [
    ("tracking_weight = -0.1", "tracking_weight must be a finite number >= 0"),
    ("iteration = 30\nhorizon = 10", "must not be below score.iteration"),
    ("iteration = 0", "score.iteration must be a whole number >= 1"),
    ("horizon = 0", "score.horizon must be a whole number >= 1"),
    ("iteration = 2.5", "score.iteration must be a whole number"),
    ("weight = 1", "unknown key"),
])
def test_bad_score_section_gives_one_line_and_exit_2(tmp_path, capsys, section, match):
    p = tmp_path / "t.toml"
    p.write_text(f'[trajectory]\nkind = "circle"\nfreq_hz = 200.0\n[score]\n{section}\n')
    assert main(["evaluate", str(p), "--iterations", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err and "Traceback" not in err


def test_evaluate_json_gives_the_score_fields(tmp_path, capsys):
    p = tmp_path / "t.toml"
    p.write_text('[trajectory]\nkind = "circle"\nfreq_hz = 200.0\n'
                 '[score]\niteration = 3\nhorizon = 5\ntracking_weight = 0.2\n')
    assert main(["evaluate", str(p), "--scheme", "ilc", "--iterations", "5", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for k in ("score_um", "score_at_iteration_um", "score_at_horizon_um", "holds",
              "contour_rms_at_horizon_um", "tracking_rms_at_iteration_um",
              "tracking_rms_at_horizon_um"):
        assert k in d, k
    assert d["ratio_of"] == "score_um"
    assert d["ratio_to_noise_floor"] == pytest.approx(d["score_um"] / d["noise_floor_um"])
    assert d["score"] == {"iteration": 3, "horizon": 5, "tracking_weight": 0.2}
    assert main(["evaluate", str(p), "--scheme", "ilc", "--iterations", "4", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert "score_um" not in d and "needs 5" in d["score_note"]
