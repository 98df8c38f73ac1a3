"""The RL tuner: config, the SB3 vector env, a short training that loads back, resume,
determinism, the saved policy's safety checks, bad input, its leaderboard cells."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from conftest import RL_OPTIONS, RL_STEPS, RL_TASK, check_cell, check_tuned_file, refused  # noqa: E402

from stage_env.cli import main  # noqa: E402
from stage_env.design import default_params
from stage_env.envs.vector import FlexureStageVectorEnv  # noqa: E402
from stage_env.params import GAIN_ROW  # noqa: F401
from stage_env.tasks import load_task
from tuning import get_tuner  # noqa: E402
from tuning.rl.config import load_config  # noqa: E402
from tuning.rl.policy import MANIFEST_SCHEMA, load_policy, rollout, validate_manifest  # noqa: E402
from tuning.rl.train import train, training_plants  # noqa: E402
from tuning.rl.vec_env import StageVecEnv  # noqa: E402

TASK, STEPS = RL_TASK, RL_STEPS  # one PPO rollout of 16 envs x 64 steps is 1024


@pytest.fixture
def trained(rl_policy):
    """The run's one trained policy (``conftest.rl_policy``): ``(directory, gain set)``."""
    return rl_policy


# --- configuration ------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_zoo_layout_hyperparams_load(algo):
    cfg = load_config(algo)
    assert cfg.env_id == "stage_env/FlexureStage-v5"
    assert cfg.n_envs >= 1 and cfg.n_timesteps >= 1 and cfg.normalize == {"norm_obs": True,
                                                                          "norm_reward": False}
    assert "net_arch" in cfg.policy_kwargs and "n_envs" not in cfg.algo_kwargs


def test_hyperparams_reject_code_and_unknown_algorithm(tmp_path):
    with pytest.raises(ValueError, match="unknown algorithm"):
        load_config("dqn")
    bad = tmp_path / "ppo.yml"
    bad.write_text("stage_env/FlexureStage-v5:\n  policy_kwargs: \"__import__('os').system('x')\"\n")
    with pytest.raises(ValueError, match="policy_kwargs"):
        load_config("ppo", path=bad)
    bad.write_text("other-env: {}\n")
    with pytest.raises(ValueError, match="no entry"):
        load_config("ppo", path=bad)


def test_training_plants_are_seeded_and_start_with_nominal():
    a, b = training_plants(8, 0), training_plants(8, 0)
    assert a == b and a[0] == {"preset": "nominal"} and a != training_plants(8, 1)
    assert all(0.85 <= p["gain_scale_x"] <= 1.2 for p in a[1:])


def test_training_plants_come_from_the_tasks_class_and_sample_rate():
    """The perturbations lie in the task's uncertainty class, and every mode below the sample
    rate's cap: a 5 kHz stage gets modes of 1.5-2.25 kHz (a fixed 1.5-4 kHz family would put
    them above its Nyquist frequency), a class whose lowest mode is above the cap none."""
    from stage_env.uncertainty import Uncertainty

    modes = [p["flexible_mode_hz"] for p in training_plants(16, 0, fs_hz=5000.0)
             if "flexible_mode_hz" in p]
    assert len(modes) == 12 and all(1500.0 <= f <= 0.45 * 5000.0 for f in modes)
    narrow = Uncertainty(gain_range=(0.97, 1.03), pole_range=(0.99, 1.01), coupling=0.005,
                         mode_min_hz=3000.0)
    ps = training_plants(16, 0, narrow, fs_hz=5000.0)[1:]
    assert all(0.97 <= p["gain_scale_y"] <= 1.03 and 0.99 <= p["pole_scale_x"] <= 1.01
               and abs(p["coupling"]) <= 0.005 and "flexible_mode_hz" not in p for p in ps)


# --- the SB3 vector env over the native one -------------------------------------------------------
def test_sb3_vec_env_matches_native_vector_env():
    sb = StageVecEnv(4, task=TASK)
    native = FlexureStageVectorEnv(num_envs=4, task=TASK)
    sb.seed(5)
    o1 = sb.reset()
    o2, _ = native.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    a = np.random.default_rng(0).uniform(-0.3, 0.3, (4, 10)).astype(np.float32)
    obs, rew, done, infos = sb.step(a)
    obs2, rew2, term, trunc, info2 = native.step(a)
    np.testing.assert_allclose(rew, rew2, rtol=1e-6)
    assert done.all() and len(infos) == 4
    np.testing.assert_array_equal(infos[2]["terminal_observation"], info2["final_obs"][2])
    assert infos[1]["contour_rms_um"] == pytest.approx(info2["final_info"]["contour_rms_um"][1])
    # 2 trials per env per step (agent + baseline), plus one PI-only first trial per run start
    assert sb.trials == 4 + 2 * 4


def test_sb3_vec_env_splits_runs_over_plants():
    plants = training_plants(3, 0)
    sb = StageVecEnv(5, plants=plants, task=TASK)
    assert [s.stop - s.start for s in sb.slices] == [2, 2, 1]
    sb.seed(0)
    obs = sb.reset()
    assert obs.shape == (5, 23) and np.isfinite(obs).all()
    with pytest.raises(ValueError, match="plants"):
        StageVecEnv(2, plants=plants, task=TASK)


def test_error_location_replays_a_policys_run_from_its_schedule(trained):
    """``benchmarks.studies.error_location --policy``: the policy's gains in the loop, replayed one
    iteration at a time on the same seed, give the rollout's contour RMS (the tool checks it and
    raises otherwise); a schedule of the defaults' gains gives what the defaults give; a
    schedule too short for the iterations asked for is refused."""
    from benchmarks.studies.error_location import locate, policy_schedule
    from stage_env.design import default_params
    from stage_env.tasks import load_task

    out, _ = trained
    scheme, schedule = policy_schedule(str(out), TASK, 5, 4, [1, 2, 4])
    assert scheme == "ilc+nlccilc" and len(schedule) == 4
    base = default_params(load_task(TASK), "ilc")
    a, b = (locate(TASK, "ilc", 5, [2, 3], s) for s in (None, [base] * 3))
    assert [r["contour_nm"] for r in a] == [r["contour_nm"] for r in b]
    with pytest.raises(ValueError, match="does not reach"):
        locate(TASK, "ilc", 5, [3], [base] * 2)


# --- training, loading back, the schedule and the static gain set -------------------------------
def test_short_training_loads_back_and_is_certified(trained):
    out, g = trained
    for name in ("model.zip", "vecnormalize.pkl", "policy.pth", "policy.json", "gains.json"):
        assert (out / name).is_file(), name
    rec = g.tuning
    assert rec["method"] == "rl" and rec["certificate"]["certified"]
    assert rec["timesteps"] >= STEPS and rec["trials_used"] > 2 * STEPS
    assert len(rec["schedule"]) == rec["training"]["iterations_per_run"] == 200  # the horizon
    # the static gain set is the schedule's final entry when that is certified, else the warm
    # start (the task's defaults) with a note saying so
    if rec["note"]:
        defaults = default_params(load_task(TASK), "ilc+nlccilc")
        assert "not certified" in rec["note"] and g.replace(tuning=None) == defaults
    else:
        assert rec["schedule"][-1] == {k: v for k, v in g.to_dict().items() if k != "tuning"}
    doc = json.loads((out / "policy.json").read_text())
    validate_manifest(doc)
    pol = load_policy(out)
    r1 = rollout(pol, TASK, [3, 4], iterations=4)
    r2 = rollout(pol, TASK, [3, 4], iterations=4)
    np.testing.assert_array_equal(r1.rms_um, r2.rms_um)  # deterministic policy, same noise
    assert r1.rms_um.shape == (5, 2) and np.isfinite(r1.rms_um).all()
    assert (r1.gains[..., 0] >= 0).all() and (r1.gains[..., 4] >= 100).all()


def test_the_policy_is_the_evaluation_point_of_least_nominal_score(trained):
    """The saved policy is the training's evaluation point of least mean ranked score on the
    first ``SELECT_PLANTS`` training plants among those that hold (as SB3's EvalCallback keeps
    its best model): the record names it, the points cover the start and the end, and the
    loaded policy, run in the loop on those plants on the tuning seed, scores what that point
    recorded."""
    from stage_env.score import judge
    from tuning.base import nominal_task
    from tuning.random_search import TUNING_SEED_BASE
    from tuning.rl.train import SELECT_PLANTS

    out, g = trained
    tr = g.tuning["training"]
    curve, sel = tr["learning_curve"], tr["selected"]
    steps = [c["timesteps"] for c in curve]
    assert steps[0] == 0 and steps[-1] == tr["timesteps"] and steps == sorted(steps)
    holding = [c for c in curve if c["nominal_holds"]]
    best = min(holding, key=lambda c: c["nominal_score_um"])
    assert sel == {"timesteps": best["timesteps"], "nominal_score_um": best["nominal_score_um"]}
    nominal = nominal_task(TASK)
    pol = load_policy(out)
    scores = []
    for plant in tr["training_plants"][:SELECT_PLANTS]:
        ro = rollout(pol, nominal, [TUNING_SEED_BASE], iterations=200, truth=plant)
        scores.append(judge({"contour_rms_um": ro.rms_um, "tracking_rms_um": ro.tracking_um,
                             "diverged": np.zeros_like(ro.rms_um, dtype=bool)},
                            nominal.score)["score_um"])
    assert np.mean(scores) == pytest.approx(sel["nominal_score_um"], rel=1e-6)


def test_rollout_baseline_is_plain_ilc_on_the_same_noise(trained):
    from stage_env.runs import learning_run

    pol = load_policy(trained[0])
    ro = rollout(pol, TASK, [7], iterations=3)
    baseline = FlexureStageVectorEnv(num_envs=1, task=TASK).baseline_gains
    h = learning_run(TASK, "ilc", baseline, iterations=3, seeds=[7])
    np.testing.assert_allclose(ro.baseline_rms_um[:, 0], h.metrics["contour_rms_um"][:, 0], rtol=1e-9)
    # the baseline's gains are the task's default ILC gains to float32 rounding of their action
    d = learning_run(TASK, "ilc", iterations=3, seeds=[7])
    np.testing.assert_allclose(ro.baseline_rms_um[:, 0], d.metrics["contour_rms_um"][:, 0], rtol=1e-5)


def test_same_seed_same_policy(trained, tmp_path, monkeypatch):
    """The same seed trains the same weights, and training leaves no log folder behind in the
    temporary directory (SB3's default logger makes one at every learn())."""
    import tempfile

    import torch

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    train(TASK, tmp_path / "again", timesteps=STEPS, seed=0, checkpoint_every=10**9,
          eval_every=RL_OPTIONS["eval_every"])
    assert list(tmp.iterdir()) == []
    a = torch.load(trained[0] / "policy.pth", weights_only=True)
    b = torch.load(tmp_path / "again" / "policy.pth", weights_only=True)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


class _Killed(BaseException):
    """A kill: not an ``Exception``, so nothing on the way records it and goes on."""


def _kill_after(monkeypatch, calls: int) -> None:
    """Make the ``calls + 1``-th ``StageVecEnv.step_wait`` (of any environment) a kill."""
    real = StageVecEnv.step_wait
    count = [0]

    def step_wait(self):
        count[0] += 1
        if count[0] > calls:
            raise _Killed
        return real(self)

    monkeypatch.setattr(StageVecEnv, "step_wait", step_wait)


def test_a_killed_training_resumes_to_the_uninterrupted_policy(trained, tmp_path, monkeypatch):
    """Killed in the middle of its second rollout, after the checkpoint at its first rollout
    boundary past 1024 steps, then resumed: the same weights bit for bit as the training that
    ran through (``trained``, the same seed), and the record counts the whole training."""
    import torch

    out = tmp_path / "p"
    with monkeypatch.context() as m:
        _kill_after(m, 1024 // 16 + 10)
        with pytest.raises(_Killed):
            train(TASK, out, timesteps=STEPS, seed=0, **RL_OPTIONS)
    latest = json.loads((out / "checkpoints" / "latest.json").read_text())
    assert latest["timesteps"] == 1024 and (out / "checkpoints" / latest["state"]).is_file()
    assert not (out / "policy.pth").exists()
    rec = train(TASK, out, timesteps=STEPS, seed=0, resume=True, **RL_OPTIONS)
    a = torch.load(trained[0] / "policy.pth", weights_only=True)
    b = torch.load(out / "policy.pth", weights_only=True)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    whole = trained[1].tuning["training"]
    assert rec["resumed_from"] == 1024 and rec["timesteps"] == whole["timesteps"] == STEPS
    assert rec["trials_simulated"] == whole["trials_simulated"]
    assert rec["train_wall_time_s"] > 0
    with pytest.raises(ValueError, match="no checkpoint"):
        train(TASK, tmp_path / "empty", timesteps=1024, resume=True)


def test_resume_beyond_the_first_budget_continues_the_training(trained, tmp_path):
    out = tmp_path / "p"
    shutil.copytree(trained[0], out)
    rec = train(TASK, out, timesteps=STEPS + 1024, resume=True, eval_every=RL_OPTIONS["eval_every"])
    assert rec["resumed_from"] == STEPS and rec["timesteps"] == STEPS + 1024  # the end's checkpoint


def test_evaluate_policy_cli_writes_table_and_png(trained, tmp_path, capsys):
    rep = tmp_path / "rep"
    assert main(["evaluate", TASK, "--policy", str(trained[0]), "--seeds", "0,1", "--iterations", "3",
                 "--report", str(rep), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["policy_rms_um"]) == 4 and np.isfinite(doc["mean_reward"])
    assert doc["noise_floor_um"] > 0 and len(doc["static_rms_um"]) == 4
    for ext in ("md", "csv", "json", "png"):
        assert (rep / f"rl_eval.{ext}").stat().st_size > 0


def test_evaluate_policy_json_has_the_keys_of_evaluate_scheme(trained, capsys):
    """One script reads both: every top-level key of ``evaluate --scheme S --json`` (and the
    contour and tracking keys of its ``final``) is in ``evaluate --policy DIR --json``."""
    argv = ["--seeds", "0", "--iterations", "3", "--json"]
    assert main(["evaluate", TASK, "--scheme", "ilc+nlccilc", *argv]) == 0
    scheme = json.loads(capsys.readouterr().out)
    assert main(["evaluate", TASK, "--policy", str(trained[0]), *argv]) == 0
    policy = json.loads(capsys.readouterr().out)
    missing = set(scheme) - set(policy)
    assert not missing, missing
    for k in ("contour_rms_um", "contour_max_um", "tracking_rms_um"):
        assert type(policy["final"][k]) is type(scheme["final"][k]), k
    assert policy["history"][-1] == pytest.approx(policy["final"]["contour_rms_um"])
    assert isinstance(policy["diverged"], bool) and "needs 200" in policy["score_note"]


def test_sac_trains_saves_and_loads_back(tmp_path):
    out = tmp_path / "sac"
    g = get_tuner("rl", out=out, algo="sac", n_envs=4, eval_every=128).tune(TASK, budget=256, seed=1)
    assert g.tuning["algo"] == "sac" and g.tuning["certificate"]["certified"]
    pol = load_policy(out)
    ro = rollout(pol, TASK, [0], iterations=2)
    assert np.isfinite(ro.rms_um).all() and ro.gains.shape == (2, 1, GAIN_ROW)


def test_cli_trains_a_policy_directory(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["tune", TASK, "--method", "rl", "--timesteps", "1024", "--checkpoint-every", "512",
                 "--eval-every", "512", "--out", str(out)]) == 0
    assert "evaluate" in capsys.readouterr().out
    assert (out / "checkpoints" / "latest.json").is_file()
    check_tuned_file(out / "gains.json", TASK, "ilc+nlccilc", "rl")
    points = json.loads((out / "policy.json").read_text())["training"]["learning_curve"]
    assert [p["timesteps"] for p in points] == [0, 1024]  # rollout boundaries (16 x 64 steps)


# --- safety of saved models, bad input ------------------------------------------------------------
def test_corrupt_or_changed_policy_directory_is_refused(trained, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(trained[0], bad)
    with open(bad / "policy.pth", "r+b") as f:  # flip bytes: the SHA-256 no longer matches
        f.seek(100)
        f.write(b"\x00\x01\x02\x03")
    err = refused(capsys, ["evaluate", TASK, "--policy", str(bad)])
    assert "SHA-256" in err
    doc = json.loads((trained[0] / "policy.json").read_text())
    doc["files"]["policy"] = "../../etc/passwd"
    (bad / "policy.json").write_text(json.dumps(doc))
    assert "not a valid policy manifest" in refused(capsys, ["evaluate", TASK, "--policy", str(bad)])
    (bad / "policy.json").write_text("{not json")
    assert "not valid JSON" in refused(capsys, ["evaluate", TASK, "--policy", str(bad)])
    (bad / "policy.json").unlink()
    assert "no policy.json" in refused(capsys, ["evaluate", TASK, "--policy", str(bad)])
    assert "does not exist" in refused(capsys, ["evaluate", TASK, "--policy", str(tmp_path / "x")])


def test_manifest_schema_requires_the_safety_fields(trained):
    assert {"sha256", "files", "obs_norm"} <= set(MANIFEST_SCHEMA["required"])
    doc = json.loads((trained[0] / "policy.json").read_text())
    with pytest.raises(ValueError, match="version"):
        validate_manifest({**doc, "version": 99})
    with pytest.raises(ValueError, match="sha256"):
        validate_manifest({k: v for k, v in doc.items() if k != "sha256"})
    bad_norm = {**doc, "obs_norm": {**doc["obs_norm"], "mean": [0.0]}}
    with pytest.raises(ValueError, match="obs_dim"):
        validate_manifest(bad_norm)


@pytest.mark.parametrize("argv, message", [
    (["--algo", "dqn"], "unknown algorithm"),
    (["--timesteps", "0"], "--timesteps must be >= 1"),
    (["--timesteps", "ten"], "--timesteps must be a whole number"),
])
def test_bad_rl_tune_input_exits_with_one_line(argv, message, capsys, tmp_path):
    err = refused(capsys, ["tune", TASK, "--method", "rl", "--out", str(tmp_path / "o"), *argv])
    assert message in err


def test_resume_without_checkpoint_and_rl_options_elsewhere(capsys, tmp_path):
    err = refused(capsys, ["tune", TASK, "--method", "rl", "--resume", "--timesteps", "10",
                                   "--out", str(tmp_path / "none")])
    assert "no checkpoint" in err
    err = refused(capsys, ["tune", TASK, "--method", "random", "--algo", "sac", "--out", "x.json"])
    assert "options of --method rl" in err


# --- the leaderboard runs the policy in the loop --------------------------------------------------
def test_leaderboard_rl_cell_runs_the_policy(trained):
    from benchmarks.leaderboard import run_cell

    out, g = trained
    tuned = {"task": TASK, "method": "rl", "gains": g.to_dict(), "policy_dir": str(out)}
    plants = {"gain+15%": {"preset": "nominal", "gain_scale_x": 1.15, "gain_scale_y": 1.15}}
    cell = run_cell(TASK, "rl", 0, tuned, iterations=3, plants=plants)
    check_cell(cell, 3)
    pol = load_policy(out)
    ro = rollout(pol, TASK, [0], iterations=3)
    assert cell["history_um"] == pytest.approx(ro.rms_um[:, 0].tolist())
    assert set(cell["plants"]) == {"gain+15%"} and "policy" in cell["note"]


def test_shield_moves_every_action_into_the_robust_condition():
    """Random actions through the shield: each result meets the robust condition on the
    nominal model (the defaults' action at worst), and an action that met it is left as it
    was."""
    from stage_env.design import MARGIN
    from stage_env.params import action_dim
    from stage_env.tasks import load_task
    from tuning.rl.shield import Shield

    shield = Shield(load_task(TASK), "ilc+nlccilc")
    a = np.random.default_rng(0).uniform(-1, 1, (64, action_dim("ilc+nlccilc")))
    before = shield.peaks(a)
    assert (before > 1 - MARGIN).any() and (before <= 1 - MARGIN).any()  # both kinds drawn
    safe, kept = shield(a)
    assert np.all(shield.peaks(safe) <= 1 - MARGIN)
    ok = before <= 1 - MARGIN
    np.testing.assert_array_equal(safe[ok], a[ok])
    assert np.all(kept[ok] == 1.0) and np.all(kept[~ok] < 1.0)


@pytest.mark.parametrize(("task", "scheme"), [("circle-200hz", "ilc+nlccilc"), ("square", "ilc"),
                                             ("square", "ilc+ccilc")])
def test_the_robust_map_applies_only_actions_that_meet_the_condition(task, scheme):
    """The RL tuner's actions safe by construction (``RobustActionMap``): of 96 drawn actions
    (uniform over the box, and near the defaults' action) every applied one meets the robust
    condition on its whole grid, so the shield behind the map moves none; the defaults' action
    is applied unchanged; along one ray an action a fraction f of the way to the box's edge is
    applied f of the way to the set's edge (the applied offset grows in proportion); in a
    direction the condition does not see (``delta_um``, the nonlinear gain's threshold) the
    action is applied as it is."""
    from stage_env.params import action_names
    from stage_env.tasks import load_task
    from tuning.rl.shield import RobustActionMap, Shield

    shield = Shield(load_task(task), scheme)
    robust = RobustActionMap(shield)
    b = shield.base
    rng = np.random.default_rng(3)
    drawn = np.vstack([rng.uniform(-1, 1, (48, b.size)),
                       np.clip(b + 0.3 * rng.standard_normal((48, b.size)), -1, 1)])
    assert (shield.peaks(drawn) > shield.limit).mean() > 0.5  # most lie outside the set
    applied, fraction = robust(drawn)
    assert np.all(shield.peaks(applied) <= shield.limit)
    _, kept = shield(applied)
    assert np.all(kept == 1.0)
    assert np.all((fraction >= 0) & (fraction <= 1)) and (fraction < 1).any()
    np.testing.assert_array_equal(robust(b[None])[0][0], b)
    # one ray: offsets c u for c in (0, 1] apply c times the same point's offset
    u = drawn[0] - b
    ray = b + np.linspace(0.1, 1.0, 6)[:, None] * u
    out, _ = robust(ray)
    offsets = np.linalg.norm(out - b, axis=1)
    np.testing.assert_allclose(offsets / offsets[-1], np.linspace(0.1, 1.0, 6), rtol=1e-9)
    if scheme == "ilc+nlccilc":
        a = b.copy()
        a[action_names(scheme).index("delta_um")] = 0.9
        out, f = robust(a[None])
        np.testing.assert_allclose(out[0], a, rtol=0, atol=1e-15)
        assert f[0] == 1.0


def test_trained_policy_runs_behind_the_shield(trained):
    """The RL tuner trains and runs its policy behind the shield: every gain set of its
    schedule, beyond its training runs too, meets the robust condition."""
    from stage_env.design import MARGIN, RobustCondition
    from stage_env.simulate import Simulator
    from tuning.base import nominal_task

    out, _ = trained
    pol = load_policy(out)
    assert pol.manifest["shield"] is True
    ro = rollout(pol, TASK, [5], iterations=260)
    nominal = nominal_task(TASK)
    cond = RobustCondition(Simulator(nominal).model)
    peaks = cond.peaks(ro.gains[:, 0, :], "ilc+nlccilc", default_params(nominal, "ilc+nlccilc").q_order)
    assert peaks.shape == (260,) and np.all(peaks <= 1 - MARGIN)


def test_shielded_policy_holds_over_200_iterations_on_a_plant_of_the_class(trained):
    from stage_env.score import judge
    from stage_env.tasks import load_task

    out, _ = trained
    # a plant of the class the defaults hold on too (tests/test_design.py)
    truth = {"gain_scale_x": 1.15, "gain_scale_y": 1.15, "pole_scale_x": 0.9,
             "pole_scale_y": 0.9, "coupling": 0.01, "flexible_mode_hz": 2000.0,
             "flexible_mode_damping": 0.02}
    ro = rollout(load_policy(out), TASK, [0, 1], iterations=200, truth=truth)
    j = judge({"contour_rms_um": ro.rms_um, "tracking_rms_um": ro.tracking_um,
               "diverged": np.zeros_like(ro.rms_um, dtype=bool) | ro.diverged[None, :]},
              load_task(TASK).score)
    assert not ro.diverged.any() and j["holds"], j


def test_the_rl_tuner_tunes_the_norm_optimal_weights(tmp_path):
    """``rl`` on ``scheme="ccnoilc"``: the agent's actions are the weights, behind a shield of
    the norm-optimal robust condition; the result is certified weights with a schedule of
    weights, and the policy runs in the loop beside the ILC baseline."""
    from stage_env.design import MARGIN, norm_optimal_holds, norm_optimal_peaks
    from stage_env.gains import NormOptimalWeights
    from stage_env.simulate import Simulator
    from stage_env.tasks import load_task
    from tuning.base import nominal_task
    from tuning.rl.shield import Shield

    shield = Shield(load_task(TASK), "ccnoilc")
    a = np.random.default_rng(1).uniform(-1, 1, (32, 3))
    before = shield.peaks(a)
    assert (before > 1 - MARGIN).any() and (before <= 1 - MARGIN).any()
    assert np.all(shield.peaks(shield(a)[0]) <= 1 - MARGIN)
    out = tmp_path / "policy"
    w = get_tuner("rl", out=out, n_envs=4, eval_every=128).tune(TASK, "ccnoilc", budget=256, seed=0)
    assert isinstance(w, NormOptimalWeights) and w.tuning["certificate"]["certified"]
    assert norm_optimal_holds(norm_optimal_peaks(Simulator(nominal_task(TASK)).model, "ccnoilc", w))
    assert all(set(g) >= {"w_du", "w_c", "q_cutoff_hz"} for g in w.tuning["schedule"])
    assert NormOptimalWeights.from_json(out / "gains.json") == w
    ro = rollout(load_policy(out), TASK, [0], iterations=3)
    assert ro.gains.shape == (3, 1, 8) and np.isfinite(ro.rms_um).all()


class _Trap:
    """A pickle that, loaded, creates the file ``path`` (what a booby-trapped file would do)."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (Path(self.path),))


def test_pickles_beside_a_policy_are_never_loaded(trained, tmp_path, capsys):
    """``model.zip`` and ``vecnormalize.pkl`` replaced by pickles that would create a file when
    loaded, with the manifest's digests rewritten to match them (whoever can plant the files
    can do that too): ``evaluate --policy`` runs the policy and nothing creates the file."""
    import pickle

    from tuning.rl.policy import sha256

    bad = tmp_path / "trapped"
    shutil.copytree(trained[0], bad)
    marker = tmp_path / "ran"
    payload = pickle.dumps(_Trap(str(marker)))
    pickle.loads(payload)  # the trap works: loading it creates the marker
    assert marker.exists()
    marker.unlink()
    doc = json.loads((bad / "policy.json").read_text())
    for name in ("model.zip", "vecnormalize.pkl"):
        (bad / name).write_bytes(payload)
    for key, name in doc["files"].items():
        doc["sha256"][key] = sha256(bad / name)
    (bad / "policy.json").write_text(json.dumps(doc))
    assert main(["evaluate", TASK, "--policy", str(bad), "--seeds", "0", "--iterations", "2",
                 "--json"]) == 0
    assert np.isfinite(json.loads(capsys.readouterr().out)["policy_rms_um"]).all()
    assert not marker.exists()


@pytest.mark.parametrize("damage, message", [
    ("state-bytes", "does not match the SHA-256"),
    ("model-missing", "model file"),
    ("latest-not-json", "not valid JSON"),
    ("latest-list", "not a checkpoint record"),
    ("outside", "outside the folder"),
    ("no-digests", "names no training state with its SHA-256"),
])
def test_a_damaged_checkpoint_is_refused_before_it_is_unpickled(trained, tmp_path, capsys, damage,
                                                                message):
    """``tune --method rl --resume`` on a checkpoint whose state file changed (a pickle that
    would run code), whose model file is gone, whose ``latest.json`` is not a record or names
    a file outside the folder, or has no digests: one line naming the problem, exit 2, and the
    state file is never unpickled."""
    import pickle

    out = tmp_path / "p"
    shutil.copytree(trained[0], out)
    ck = out / "checkpoints"
    latest = json.loads((ck / "latest.json").read_text())
    marker = tmp_path / "ran"
    if damage == "state-bytes":
        (ck / latest["state"]).write_bytes(pickle.dumps(_Trap(str(marker))))
    elif damage == "model-missing":
        (ck / latest["model"]).unlink()
    elif damage == "latest-not-json":
        (ck / "latest.json").write_text("{not json")
    elif damage == "latest-list":
        (ck / "latest.json").write_text("[1, 2]")
    elif damage == "outside":
        (ck / "latest.json").write_text(json.dumps({**latest, "state": "../../x.pkl"}))
    else:
        (ck / "latest.json").write_text(json.dumps({k: v for k, v in latest.items() if k != "sha256"}))
    err = refused(capsys, ["tune", TASK, "--method", "rl", "--resume", "--timesteps",
                                   str(STEPS + 1024), "--out", str(out)])
    assert message in err, err
    assert not marker.exists()
