"""The Gymnasium environments: contracts, the one-episode-one-iteration semantics, the vector
environment, the reward against the baseline and bad input."""

import subprocess
import sys
import warnings

import gymnasium as gym
import numba
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy import signal

import stage_env  # noqa: F401 - registers the environments
from stage_env.design import default_params
from stage_env.qfilter import ZeroPhaseLowpass, butter_lowpass_batch, filtfilt_rows
from stage_env.runs import learning_run

IDS = ["stage_env/FlexureStage-v5", "stage_env/FlexureStageRun-v5"]


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_and_sb3_checkers_pass_without_warnings(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(env_id, iterations_per_run=5)  # passive checker on (the default)
        check_env(env.unwrapped, skip_render_check=False)
        sb3_check_env(env.unwrapped, warn=True)
        # the wrapped env, passive checker included, through a whole run
        obs, _ = env.reset(seed=3)
        for _ in range(6):
            obs, r, term, trunc, _ = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs) and np.isfinite(r)
            if term or trunc:
                env.reset()
        env.close()


def test_make_by_module_prefix_without_prior_import():
    code = (
        "import gymnasium as gym; env = gym.make('stage_env:FlexureStage-v5'); "
        "o, i = env.reset(seed=0); print(o.shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "(23,)" in out.stdout


def test_one_episode_is_one_iteration_and_state_carries_over():
    env = gym.make("stage_env/FlexureStage-v5", iterations_per_run=3)
    base = env.unwrapped.baseline_gains
    obs, info = env.reset(seed=7)
    assert info["iteration"] == 0 and info["new_run"]
    seed = info["run_seed"]
    a = env.unwrapped.gains_to_action(base.replace(kp_eps=0.5, kd_eps=2.0, alpha=0.5))
    gains = env.unwrapped.action_to_gains(a)
    rms = []
    for it in (1, 2, 3):
        obs, r, term, trunc, info = env.step(a)
        assert term and not trunc and info["iteration"] == it
        rms.append(info["contour_rms_um"])
        obs2, info2 = env.reset()
        if it < 3:  # the run goes on: reset simulates nothing
            assert not info2["new_run"] and info2["iteration"] == it
            np.testing.assert_array_equal(obs2, obs)
        else:  # iterations_per_run reached: a new run from the PI-only trial
            assert info2["new_run"] and info2["iteration"] == 0
            assert info2["run_seed"] != seed
    # the same physics as the core's learning run with these gains and this noise seed
    h = learning_run("circle-200hz", "ilc+nlccilc", gains, iterations=3, seeds=[seed])
    np.testing.assert_allclose(rms, h.metrics["contour_rms_um"][1:, 0], rtol=1e-9)
    _, info3 = env.reset(options={"new_run": True})
    assert info3["new_run"] and info3["iteration"] == 0


def test_the_update_size_feature_is_the_learned_inputs_change_over_that_input():
    """Observation 12: log10 of the RMS of the last update's change of the learned input over
    the RMS of the input it gave (both axes, the whole trial), from the engine's learning state
    before and after the step; 0 at the PI-only first trial and at the first update (a new
    input), below 0 once learning settles."""
    from stage_env.envs.batch import OBS_ITERATION, EnvBatch

    R = 3
    eng = EnvBatch("circle-200hz", "ilc+nlccilc", R, 30)
    a = np.tile(eng.gains_to_action(eng.baseline_gains.replace(kp_eps=0.5, kd_eps=2.0,
                                                                alpha=0.5)), (R, 1))
    res = eng.start(np.arange(R), np.arange(R) + 3)
    np.testing.assert_array_equal(res.obs[:, OBS_ITERATION + 3], 0.0)
    feats = []
    for _ in range(12):
        old = eng.core.state.u.copy()
        res = eng.step(np.arange(R), a)
        new = eng.core.state.u
        ref = np.log10(np.sqrt(((new - old) ** 2).mean(axis=(1, 2)))
                       / np.sqrt((new ** 2).mean(axis=(1, 2))))
        np.testing.assert_allclose(res.obs[:, OBS_ITERATION + 3], ref, rtol=1e-6, atol=1e-7)  # float32
        feats.append(res.obs[:, OBS_ITERATION + 3].copy())
    np.testing.assert_allclose(feats[0], 0.0, atol=1e-7)  # u_0 = 0: the first update is all new
    assert (feats[-1] < -0.5).all(), feats[-1]  # settled: updates a small part of the input


def test_same_seed_same_numbers():
    def play(seed):
        env = gym.make("stage_env/FlexureStage-v5", iterations_per_run=4)
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(6):
            obs, r, *_ = env.step(rng.uniform(-0.6, 0.6, 10).astype(np.float32))
            out += [obs, np.array([r])]
            env.reset()
        return np.concatenate(out)

    np.testing.assert_array_equal(play(5), play(5))
    assert not np.array_equal(play(5), play(6))


@pytest.mark.parametrize("task", ["circle-200hz", "square"])
def test_playing_the_baselines_gains_gives_a_reward_of_exactly_zero_in_every_scheme(task):
    """The first sanity check of an RL researcher: the agent that plays the baseline's own gains
    (``gains_to_action(baseline_gains)``, every gain of the law an action but Q's order) runs
    the baseline's arithmetic, so every reward is exactly 0, in every PD-type scheme (the
    cross-coupled gains at 0) and for a norm-optimal law against its own baseline; the round trip
    gives the baseline's gains back exactly; a different action gives a different reward."""
    cases = [(s, "ilc") for s in ("ilc", "ilc+ccilc", "ilc+nlccilc")] + [("noilc", "noilc")]
    for scheme, baseline in cases:
        env = gym.make("stage_env/FlexureStage-v5", scheme=scheme, task=task, baseline=baseline)
        u = env.unwrapped
        base = u.baseline_gains
        a = u.gains_to_action(base)
        assert a.dtype == np.float32 and a.shape == u.action_space.shape
        back = u.action_to_gains(a)
        if scheme == "noilc":
            assert back == base
        else:  # every gain the law reads (delta_um only where alpha acts)
            assert (back.kp, back.kd, back.ki, back.q_cutoff_hz, back.q_order) == \
                (base.kp, base.kd, base.ki, base.q_cutoff_hz, base.q_order)
            assert back.kp_eps == back.kd_eps == back.alpha == 0.0
            # the snapped baseline is the task's default within float32 rounding of its action
            d = default_params(u.engine.task, "ilc")
            np.testing.assert_allclose(base.ki, d.ki, rtol=1e-6)
            np.testing.assert_allclose(base.kd, d.kd, rtol=1e-6)
        env.reset(seed=1)
        rewards = [env.step(a)[1] for _ in range(5)]
        assert rewards == [0.0] * 5, (scheme, rewards)
        _, r, *_ = env.step(np.zeros_like(a))
        assert abs(r) > 1e-3


def test_gains_the_action_box_cannot_hold_are_refused_by_name():
    """``gains_to_action`` names what the action cannot express instead of dropping it: ki
    differing between the axes, a gain beyond its range, another Q order than the law's."""
    u = gym.make("stage_env/FlexureStage-v5", task="square").unwrapped
    g = u.baseline_gains
    with pytest.raises(ValueError, match="differs between the axes"):
        u.gains_to_action(g.replace(ki=(g.ki[0], 0.5 * g.ki[0])))
    with pytest.raises(ValueError, match="kp_x"):
        u.gains_to_action(g.replace(kp=(80.0, 1.0)))
    with pytest.raises(ValueError, match="ki = "):
        u.gains_to_action(g.replace(ki=(1e9, 1e9)))
    with pytest.raises(ValueError, match="q_order"):
        u.gains_to_action(g.replace(q_order=g.q_order + 2))


@pytest.mark.parametrize("env_id", IDS)
def test_vector_env_equals_single_envs(env_id):
    n, seed, steps = 3, 11, 7
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                        iterations_per_run=3)
    assert type(venv.unwrapped).__name__.endswith("VectorEnv")
    rng = np.random.default_rng(2)
    actions = rng.uniform(-0.5, 0.5, (steps, n, 10)).astype(np.float32)
    vobs, _ = venv.reset(seed=seed)
    v_rewards, v_obs, v_final = [], [vobs], []
    for t in range(steps):
        o, r, term, trunc, info = venv.step(actions[t])
        v_rewards.append(r)
        v_obs.append(o)
        done = term | trunc
        v_final.append(np.where(done, info["final_info"]["contour_rms_um"] if done.any() else 0,
                                info["contour_rms_um"]))
    for i in range(n):
        env = gym.make(env_id, iterations_per_run=3)
        o, _ = env.reset(seed=seed + i)
        np.testing.assert_allclose(o, v_obs[0][i], rtol=1e-6)
        for t in range(steps):
            o, r, term, trunc, info = env.step(actions[t, i])
            assert r == pytest.approx(v_rewards[t][i], rel=1e-9, abs=1e-12)
            assert info["contour_rms_um"] == pytest.approx(v_final[t][i], rel=1e-9)
            if term or trunc:
                o, _ = env.reset()
            np.testing.assert_allclose(o, v_obs[t + 1][i], rtol=1e-6, atol=1e-7)


def test_compiled_action_check_clips_as_numpy_and_names_bad_values(rng):
    """``check_actions``' one compiled call against ``np.clip`` and NumPy's flags: the same
    values (signs of zero included) and clipped rows, on float32 and float64 batches with
    components beyond, on and inside the bounds; a NaN or inf anywhere still raises the named
    error."""
    from stage_env.envs.batch import check_actions

    a = 1.5 * rng.standard_normal((64, 10))
    a[0, :4] = (-1.0, 1.0, -0.0, 0.0)
    a[1] = 0.5  # rows inside the box
    a[2] = -0.25
    for batch in (a, a.astype(np.float32), a[::2]):
        out, clipped = check_actions(batch, batch.shape[0], 10)
        want = np.clip(np.asarray(batch, dtype=np.float64), -1.0, 1.0)
        np.testing.assert_array_equal(out, want)
        np.testing.assert_array_equal(np.signbit(out), np.signbit(want))
        np.testing.assert_array_equal(clipped, (np.abs(batch) > 1.0).any(axis=1))
    assert clipped.any() and not clipped.all()
    for bad in (np.nan, np.inf, -np.inf):
        b = a.copy()
        b[40, 7] = bad
        with pytest.raises(ValueError, match="NaN or inf"):
            check_actions(b, 64, 10)


def test_bad_input_is_named():
    env = gym.make("stage_env/FlexureStage-v5")
    env.reset(seed=0)
    bad = np.zeros(10, dtype=np.float32)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="action"):
        env.unwrapped.step(bad)
    with pytest.raises(ValueError, match="action"):
        env.unwrapped.step(np.full(10, np.inf, dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.unwrapped.step(np.zeros(4, dtype=np.float32))
    _, r, _, _, info = env.unwrapped.step(np.full(10, 3.0))
    assert info["action_clipped"] and np.isfinite(r)
    with pytest.raises(ValueError, match="nope"):
        gym.make("stage_env/FlexureStage-v5", task="nope")
    with pytest.raises(ValueError, match="scheme"):
        gym.make("stage_env/FlexureStage-v5", scheme="pid")
    with pytest.raises(ValueError, match="scheme"):
        gym.make("stage_env/FlexureStage-v5", scheme="pi")
    with pytest.raises(TypeError, match="colour"):
        gym.make("stage_env/FlexureStage-v5", colour="red")
    with pytest.raises(ValueError, match="reward"):
        gym.make("stage_env/FlexureStage-v5", reward="speed")
    with pytest.warns(UserWarning, match="render_mode"), pytest.raises(ValueError, match="render_mode"):
        gym.make("stage_env/FlexureStage-v5", render_mode="ansi")
    with pytest.raises(ValueError, match="gain_scale_x"):
        gym.make("stage_env/FlexureStage-v5", truth={"gain_scale_x": -1.0})
    with pytest.raises(ValueError, match="iterations_per_run"):
        gym.make("stage_env/FlexureStage-v5", iterations_per_run=0)
    with pytest.raises(ValueError, match="option"):
        env.reset(options={"restart": True})
    with pytest.raises(ValueError, match="outside the action range"):
        env.unwrapped.gains_to_action(env.unwrapped.baseline_gains.replace(q_cutoff_hz=9000.0))


def test_divergence_ends_the_run_with_finite_numbers():
    for env_id in IDS:
        env = gym.make(env_id, task="circle-200hz", scheme="ilc")
        obs, _ = env.reset(seed=0)
        wild = np.ones(6, dtype=np.float32)  # kp = kd = 50 V/um, Q at 5 kHz, ki 2 x feedback's
        for _ in range(30):
            obs, r, term, trunc, info = env.step(wild)
            assert np.all(np.isfinite(obs)) and np.isfinite(r)
            assert env.observation_space.contains(obs)
            if info["diverged"]:
                break
            if env_id.endswith("Run-v5"):
                assert not term
            else:
                env.reset()
        assert info["diverged"] and term
        _, info = env.reset()
        assert info["new_run"] and info["iteration"] == 0


def test_vector_env_restart_of_one_run_leaves_the_others_observation():
    """FlexureStage-v5 ends every episode each step; when one sub-environment's run diverges
    and restarts, the others continue their runs, so their next observation is the step's own
    (a regression: it used to be zeros), and it equals the single environment's."""
    n = 3
    venv = gym.make_vec("stage_env/FlexureStage-v5", num_envs=n, vectorization_mode="vector_entry_point",
                        task="circle-200hz", scheme="ilc")
    single = gym.make("stage_env/FlexureStage-v5", task="circle-200hz", scheme="ilc")
    venv.reset(seed=0)
    single.reset(seed=1)  # sub-environment 1 is a single env reset with seed 0 + 1
    base = venv.unwrapped.gains_to_action(venv.unwrapped.engine.baseline_gains)
    acts = np.tile(base, (n, 1))
    acts[0] = 1.0  # diverges within a few iterations
    for _ in range(30):
        obs, _, _, _, infos = venv.step(acts)
        s_obs, *_ = single.step(base)
        np.testing.assert_array_equal(obs[1], s_obs)
        if infos["new_run"][0]:
            break
    assert infos["new_run"][0] and not infos["new_run"][1:].any()
    for i in (1, 2):
        np.testing.assert_array_equal(obs[i], infos["final_obs"][i])
        assert np.abs(obs[i]).sum() > 0


def test_run_env_truncates_after_iterations_per_run():
    env = gym.make("stage_env/FlexureStageRun-v5", iterations_per_run=4)
    env.reset(seed=0)
    a = env.unwrapped.gains_to_action(env.unwrapped.baseline_gains)
    flags = [env.step(a)[2:4] for _ in range(4)]
    assert flags == [(False, False)] * 3 + [(False, True)]


def test_render_rgb_array():
    env = gym.make("stage_env/FlexureStage-v5", render_mode="rgb_array", task="square")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 5  # something is drawn


def test_action_mapping_round_trip():
    env = gym.make("stage_env/FlexureStage-v5").unwrapped
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, 10).astype(np.float32)
        back = env.gains_to_action(env.action_to_gains(a))
        np.testing.assert_allclose(back, a, atol=1e-5)
    ki_fb = env.engine.task.feedback.ki
    lo = env.action_to_gains(-np.ones(10))
    assert lo.kp == (0.0, 0.0) and lo.kp_eps == 0.0 and lo.alpha == 0.0 and lo.ki == (0.0, 0.0)
    assert lo.q_cutoff_hz == pytest.approx(100.0) and lo.delta_um == pytest.approx(1e-4)
    hi = env.action_to_gains(np.ones(10))
    assert hi.kp == pytest.approx((50.0, 50.0)) and hi.q_cutoff_hz == pytest.approx(5000.0)
    assert hi.ki == pytest.approx((2.0 * ki_fb, 2.0 * ki_fb))


def test_batched_butterworth_and_filtfilt_match_scipy():
    fc = np.array([100.0, 800.0, 1500.0, 4999.0])
    x = np.random.default_rng(0).standard_normal((len(fc), 300))
    for order in (1, 2, 3, 4):
        b, a, zi = butter_lowpass_batch(fc, order)
        y = filtfilt_rows(b, a, zi, x)
        for i, f in enumerate(fc):
            bb, aa = signal.butter(order, f, fs=20000.0)
            np.testing.assert_allclose(b[i], bb, rtol=1e-9, atol=1e-15)
            np.testing.assert_allclose(a[i], aa, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(zi[i], signal.lfilter_zi(bb, aa), rtol=1e-7, atol=1e-10)
            ref = signal.filtfilt(bb, aa, x[i], padtype="even")
            np.testing.assert_allclose(y[i], ref, rtol=0, atol=1e-9)
            # the lifted Q: the same design (the compiled port), the same filter to rounding
            q = ZeroPhaseLowpass(f, order)
            np.testing.assert_array_equal(q.b, b[i])
            np.testing.assert_allclose(q.apply(x[i]), y[i], rtol=0, atol=1e-12)


def test_readme_random_agent_runs_as_written():
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("## Use it from your RL code", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("ILC baseline") == 30


def _finite_max(y: np.ndarray) -> float:
    fin = np.abs(y[np.isfinite(y)])
    return float(fin.max()) if fin.size else 0.0


@pytest.mark.parametrize(
    "task, scheme",
    [("circle-200hz", "ilc+nlccilc"), ("circle-200hz", "ilc"), ("square", "ilc+ccilc"),
     ("circle-200hz+disturbance", "ilc+ccilc")],
)
def test_fused_engine_step_equals_the_reference_path(task, scheme):
    """The one-call engine step (``fused_step``) against the separate batch calls: the same
    numbers to 1e-11 (relative to the largest) in every output and every piece of learning state,
    through subsets of runs and a run that diverges (and is then frozen). Both paths round
    differently; gains drawn around the designed ones (ki 600, a fourth-order Q at 800 Hz) carry
    that rounding to 2e-12 within two iterations, whichever end Q extends."""
    tol = 1e-11
    from stage_env.envs.batch import OBS_BANDS, EnvBatch
    from stage_env.tasks import load_task

    if task.endswith("+disturbance"):  # input disturbance drawn too, and a voltage limit
        task = load_task(task.split("+")[0]).with_overrides(
            noise={"disturbance_std_v": 0.02}, truth={"voltage_limit_v": 60.0})
    R = 6
    engines = [EnvBatch(task, scheme, R, 30, fast=f) for f in (True, False)]
    assert [e.fused for e in engines] == [True, False]
    rng = np.random.default_rng(1)
    base = engines[0].gains_to_action(default_params(engines[0].task, scheme))
    for e in engines:
        e.start(np.arange(R), np.arange(R) + 40)
    for it in range(8):
        a = np.clip(base + 0.3 * rng.standard_normal((R, base.size)), -1.0, 1.0)
        if it >= 1:
            a[2] = 1.0  # the largest gains: diverges
        idx = np.arange(R) if it % 2 == 0 else np.array([0, 2, 5])
        if it == 4:  # a new run for some (the PI-only first trial, fused from a zero state)
            fast, ref = (e.start(np.array([1, 3]), np.array([7, 8])) for e in engines)
        else:
            fast, ref = (e.step(idx, a[idx]) for e in engines)
        for name in ("obs", "reward", "contour_rms_um", "contour_max_um",
                     "contour_rms_measured_um", "tracking_rms_um", "baseline_contour_rms_um",
                     "diverged", "saturated", "iteration"):
            x, y = (np.asarray(getattr(r, name), dtype=float) for r in (fast, ref))
            if name == "obs":
                # the band features: the kernel's direct DFT against NumPy's FFT, equal to
                # rounding relative to the run's largest band (a band far below the others can
                # differ in its log), as float32 features to float32's resolution
                xb, yb = (10.0 ** v[:, OBS_BANDS] for v in (x, y))
                scale = yb.max(axis=1, keepdims=True)
                assert (np.abs(xb - yb) <= 3e-6 * yb + 1e-12 * scale).all(), \
                    f"band features at iteration {it}: {xb} vs {yb}"
                x[:, OBS_BANDS] = y[:, OBS_BANDS]
            np.testing.assert_allclose(x, y, rtol=tol, atol=tol * _finite_max(y),
                                       err_msg=f"{name} at iteration {it}")
        np.testing.assert_array_equal(*(e.core.flags for e in engines))
        # a diverged run's state is its divergent trial's (rounding grown to 1e-10 there): the
        # runs that learn on are compared; a frozen run's learned input is zero on both paths.
        # The direction divides by a contour error that passes through zero (the reference
        # path's nearest point is NumPy's formula): compared as eps * direction, the vector to
        # the nearest point, whose derivative by the position is r / |p| on a circle: a run that
        # the drawn gains (up to kd 50) swing through the circle's centre carries the 1e-11 of
        # its positions to some 2e-10 of the largest there, so it is compared to 1e-9
        live = ~engines[0].core.flags[0]
        for name in ("u", "e", "eps", "direction", "u_base", "e_base", "last_pos"):
            x, y = (getattr(e.core.state, name)[live] for e in engines)
            t = tol
            if name == "direction":
                x, y = (v * e.core.state.eps[live][:, None] for v, e in zip((x, y), engines, strict=True))
                t = 1e-9
            np.testing.assert_allclose(x, y, rtol=t, atol=t * _finite_max(y),
                                       err_msg=f"state {name} at iteration {it}")
        for e in engines:
            assert not e.core.state.u[~live].any()
    if scheme == "ilc+nlccilc":
        assert engines[0].diverged[2], "the test meant run 2 to diverge"


def test_engine_history_grows_past_its_first_capacity_on_both_paths():
    """A run longer than the history's first 32 rows: the fused path's compiled step end finds
    no room, the engine grows the history and the step is written once; the history equals the
    reference path's (agent and baseline true contour RMS, the PI-only trial first) and the
    results' own contour RMS, row for row."""
    from stage_env.envs.batch import EnvBatch

    R, iterations = 4, 40
    engines = [EnvBatch("circle-200hz", "ilc", R, iterations, fast=f) for f in (True, False)]
    action = engines[0].gains_to_action(default_params(engines[0].task, "ilc"))
    seen = [[], []]
    for e, rows in zip(engines, seen, strict=True):
        rows.append(e.start(np.arange(R), np.arange(R) + 3).contour_rms_um.copy())
        for _ in range(iterations):
            rows.append(e.step(np.arange(R), np.tile(action, (R, 1))).contour_rms_um.copy())
    for run in range(R):
        fast, ref = (e.history(run) for e in engines)
        assert fast.shape == (iterations + 1, 2)
        np.testing.assert_allclose(fast, ref, rtol=1e-12)
        np.testing.assert_array_equal(fast[:, 0], np.array(seen[0])[:, run])
        # the agent runs the baseline's gains (through the float32 action's round trip, a
        # relative gain error of some 3e-7 over the log1p range 0 ... 50, which 40 iterations
        # of the designed kd 16 carry to about 1e-6 of a 6 nm contour RMS): close to it
        np.testing.assert_allclose(fast[:, 0], fast[:, 1], rtol=5e-6)


@pytest.mark.parametrize("width", [100, 99, 7])
def test_kernel_band_rms_equals_numpy_fft_bands(rng, width):
    """The fused kernel's band RMS (a folded direct DFT of the bins in BANDS_HZ) against NumPy's
    FFT: equal to rounding on noisy rows, on a pure tone in each band, and on rows with NaN,
    +-inf and values beyond METRIC_CAP (counted as the cap; the bands stay finite), for even and
    odd windows."""
    from stage_env.envs.batch import BANDS_HZ
    from stage_env.metrics import METRIC_CAP, band_rms_kernel, band_tables

    fs = 20_000.0 if width != 7 else 15_000.0
    weights, dft, bins = band_tables(width, fs, BANDS_HZ)
    t = np.arange(width) / fs
    tones = [f for f in (200.0, 1000.0, 2000.0, 6000.0) if (f * width / fs) % 1 == 0]
    rows = [1e-3 * rng.standard_normal(width) + 2e-3, 0.5 + 1e-6 * rng.standard_normal(width)]
    rows += [np.sin(2 * np.pi * f * t) for f in tones]
    bad = 1e-3 * rng.standard_normal((4, width))
    bad[0, 3], bad[1, 5], bad[2, 6], bad[3, :] = np.nan, np.inf, -5 * METRIC_CAP, np.nan
    x = np.vstack([np.array(rows), bad])
    xc = np.clip(np.nan_to_num(x, nan=METRIC_CAP), -METRIC_CAP, METRIC_CAP)
    power = np.abs(np.fft.rfft(xc, axis=-1)) ** 2
    power[:, 1:] *= 2.0
    want = np.minimum(np.sqrt(power @ weights) / width, METRIC_CAP)
    got = np.empty_like(want)
    for i, row in enumerate(x):
        band_rms_kernel(row, dft, bins, got[i])
    scale = want.max(axis=1, keepdims=True)
    assert (np.abs(got - want) <= 1e-12 * scale).all(), np.abs(got - want) / scale
    assert np.isfinite(got).all() and (got <= METRIC_CAP).all()
    # a tone puts its whole RMS (amplitude / sqrt 2) into its band, nothing elsewhere
    for i, f in enumerate(tones):
        band = next(b for b, (lo, hi) in enumerate(BANDS_HZ) if lo <= f < hi)
        assert got[2 + i, band] == pytest.approx(2**-0.5, rel=1e-12)
        assert np.delete(got[2 + i], band).max() < 1e-12


@pytest.mark.parametrize("order", [2, 4])
def test_vector_lane_q_filter_and_worst_values_equal_the_scalar_ones_bit_for_bit(rng, order):
    """The fused step's 8-lane pieces against the scalar kernels they stand for: the zero-phase
    Q filter of 16 rows (4 runs' agent and baseline rows, each run its own cutoff, so its own
    tail on a periodic end; Q of order 2 and 4) against ``qfilter.filtfilt_row`` row by row,
    and the worst |error|
    / |voltage| of a row (NaN and inf counting as inf, a tail of n % 8 samples) against a plain
    loop."""
    from scipy import signal

    from stage_env.fused import _filtfilt16_c
    from stage_env.metrics import _worst_c
    from stage_env.qfilter import filtfilt_row as _filtfilt_row_c
    from stage_env.qfilter import tail_length

    n, p, period = 203, 3 * (order + 1), 50.5
    x = rng.standard_normal((16, n))
    for ends_kind in ("mirrored", "periodic"):
        coef = np.empty((3 * order + 1, 16))
        tails = np.empty(16, dtype=np.int64)
        filters = []
        for run, cutoff in enumerate((900.0, 1500.0, 2500.0, 4000.0)):
            for row in range(4):
                fc = cutoff if row < 2 else 1200.0  # agent, baseline
                b, a = signal.butter(order, fc, fs=20000.0)
                zi = signal.lfilter_zi(b, a)
                tail = p if ends_kind == "mirrored" else tail_length(fc, order, 20000.0)
                per = 0.0 if ends_kind == "mirrored" else period
                filters.append((b, a, zi, (p, tail, per)))
                tails[4 * run + row] = tail
                coef[:, 4 * run + row] = (*b, *a[1:], *zi)
        out = np.empty((16, n))
        per = 0.0 if ends_kind == "mirrored" else period
        _filtfilt16_c(coef, order, p, tails, per, x, np.empty((n + p + tails.max(), 16)), out)
        for row, (b, a, zi, ends) in enumerate(filters):
            ref = np.empty(n)
            _filtfilt_row_c(b, a, zi, ends, x[row].copy(), np.empty(n + p + ends[1]),
                            np.empty(order), ref)
            np.testing.assert_array_equal(out[row], ref)
            if ends_kind == "mirrored":
                np.testing.assert_allclose(
                    ref, signal.filtfilt(b, a, x[row], padtype="even", padlen=p), rtol=0,
                    atol=1e-12)

    def worst_reference(ref_row, row, diff):
        w = 0.0
        for j in range(row.size):
            v = abs(ref_row[j] - row[j]) if diff else abs(row[j])
            if not v <= w:
                w = v if np.isfinite(v) else np.inf
        return w

    ref_row = rng.standard_normal(203)
    for bad in (None, np.nan, np.inf, -np.inf):
        row = 3.0 * rng.standard_normal(203)
        if bad is not None:
            row[rng.integers(203)] = bad
        for diff in (True, False):
            assert _worst_c(ref_row, row, 0.0, diff) == worst_reference(ref_row, row, diff)


def test_window_metrics_are_numpys_and_capped(rng):
    """The one window-metrics routine (``metrics.metrics_rows``) against NumPy's RMS and max on
    the window, per trial and measured, and the caps: a NaN, inf or huge sample in a window
    gives ``METRIC_CAP``, never NaN; the worst values (whole trial) count NaN as inf."""
    from stage_env.metrics import METRIC_CAP, metrics_rows
    from stage_env.records import Outputs, Path, no_segments

    n, lo, hi = 203, 150, 203
    ref = rng.standard_normal((2, n + 1))
    path = Path(ref, -1, 0.0, 0.0, 0.0, *no_segments(), lo, hi, np.zeros((2, 0, 0)),
                np.zeros((2, 0), np.int64))

    def rms(x):
        return np.sqrt(np.mean(x**2, axis=-1))

    for case in range(3):
        pos = ref + 0.01 * rng.standard_normal((2, 2, n + 1))
        meas = pos[:1] + 0.001 * rng.standard_normal((1, 2, n + 1))
        volt = 5.0 * rng.standard_normal((2, 2, n))
        eps_w = 0.01 * rng.standard_normal((2, hi - lo))
        eps_m = 0.01 * rng.standard_normal((1, n + 1))
        if case == 1:
            eps_w[1, 7], eps_m[0, lo + 3], volt[0, 1, lo + 9] = np.nan, np.inf, -np.inf
        elif case == 2:
            pos[0, 0, lo + 4], pos[1, 1, 3], volt[1, 0, 2] = np.nan, 3 * METRIC_CAP, np.inf
        out = Outputs.empty(2, 1, 0)
        metrics_rows(path, pos, meas, volt, eps_w, eps_m, out)
        fields = [getattr(out, f) for f in (
            "contour_rms_um", "contour_max_um", "tracking_rms_um", "contour_rms_measured_um",
            "contour_max_measured_um", "tracking_rms_measured_um", "input_rms_v", "input_peak_v")]
        assert all(np.isfinite(f).all() and (f <= METRIC_CAP).all() for f in fields)
        with np.errstate(invalid="ignore", over="ignore"):
            want_trk = rms(ref[:, lo:hi] - pos[..., lo:hi])
            want = {"contour_rms_um": rms(eps_w), "contour_max_um": np.abs(eps_w).max(axis=-1),
                    "tracking_rms_um": want_trk, "contour_rms_measured_um": rms(eps_m[:, lo:hi]),
                    "contour_max_measured_um": np.abs(eps_m[:, lo:hi]).max(axis=-1),
                    "tracking_rms_measured_um": rms(ref[:, lo:hi] - meas[..., lo:hi]),
                    "input_rms_v": rms(volt[:1, :, lo:hi]),
                    "input_peak_v": np.abs(volt[:1, :, lo:hi]).max(-1),
                    "worst_tracking_um": np.abs(ref - pos).max(axis=(1, 2)),
                    "worst_voltage_v": np.abs(volt).max(axis=(1, 2))}
        for name, w in want.items():
            w = np.where(np.isfinite(w), np.minimum(w, METRIC_CAP), METRIC_CAP)
            got = getattr(out, name)
            if name.startswith("worst"):
                w = np.where(np.isfinite(want[name]), want[name], np.inf)
                got = np.where(np.isnan(got), np.inf, got)
            np.testing.assert_allclose(got, w, rtol=1e-12, err_msg=f"{name}, case {case}")


def test_reward_is_the_score_against_the_baseline():
    """v1's reward: log(baseline score / agent score), with the per-trial score of
    ``stage_env.score`` (true contour and tracking RMS, w = 0.1); contour-only gains (no
    individual-axis learning), which leave the stage behind its reference along the path, score
    below the baseline."""
    from stage_env.score import trial_score

    env = gym.make("stage_env/FlexureStage-v5", task="circle-200hz")
    env.reset(seed=3)
    g = env.unwrapped.baseline_gains.replace(kp=(0.0, 0.0), kd=(0.0, 0.0), kp_eps=4.0,
                                             kd_eps=10.0, alpha=0.5)
    a = env.unwrapped.gains_to_action(g)
    rewards = []
    for _ in range(6):
        _, r, _, _, info = env.step(a)
        w = env.unwrapped.engine.task.score.tracking_weight
        assert info["score_um"] == pytest.approx(
            float(trial_score(info["contour_rms_um"], np.array(info["tracking_rms_um"]), w)))
        assert r == pytest.approx(np.log(info["baseline_score_um"] / info["score_um"]), rel=1e-6)
        rewards.append(r)
        env.reset()
    assert rewards[-1] < 0 and max(info["tracking_rms_um"]) > 0.5  # um behind along the path


def test_the_fused_step_gives_the_same_numbers_on_one_thread_and_on_all(all_threads):
    """``threads.ThreadChoice``'s two settings: 16 runs (4 groups) stepped over Numba's threads
    and on the calling thread alone, the same actions, seeds, a run that diverges and a
    restart of some: every result field and the learning state equal bit for bit, and each
    engine went the way its mode says."""
    from stage_env.envs.batch import EnvBatch
    from stage_env.threads import ThreadChoice

    R = 16
    engines = [EnvBatch("circle-200hz", "ilc+nlccilc", R, 30) for _ in range(2)]
    went = {"all": [], "one": []}
    for e, mode in zip(engines, went, strict=True):
        e.core.threads = ThreadChoice(mode)
        rec = e.core.threads.record
        e.core.threads.record = lambda par, s, runs, rec=rec, log=went[mode]: (log.append(par),
                                                                            rec(par, s, runs))
        e.start(np.arange(R), np.arange(R) + 3)
    rng = np.random.default_rng(5)
    for it in range(6):
        a = rng.uniform(-0.5, 0.5, (R, engines[0].d))
        a[7] = 1.0  # the largest gains: diverges
        if it == 3:
            results = [e.start(np.arange(4, 12), np.arange(8) + 50) for e in engines]
        else:
            results = [e.step(np.arange(R), a) for e in engines]
        for name, x in results[0]._asdict().items():
            np.testing.assert_array_equal(x, getattr(results[1], name), err_msg=f"{name}, {it}")
    for x, y in zip(engines[0].core.state, engines[1].core.state, strict=True):
        np.testing.assert_array_equal(x, y)
    assert engines[0].diverged[7]
    assert went["one"] and not any(went["one"])
    if numba.get_num_threads() > 1:
        assert went["all"] and all(went["all"])


def _choose(choice, times):
    """Steps of ``choice`` (``ThreadChoice``) with step times ``times(parallel, step)``; the
    settings it ran, in order."""
    ran = []
    for step in range(600):
        par = choice.parallel()
        ran.append(par)
        choice.record(par, times(par, step), 64)
    return ran


def test_the_thread_choice_holds_the_faster_setting_and_follows_a_load(monkeypatch):
    """``auto`` on synthetic step times: on an idle machine (all threads 2x faster) it holds
    them, probing one thread less and less often; when all threads slow down 10x (another
    process took a core) it moves to one thread within a few steps, probing all threads for
    one step only (hopeless); when they recover it goes back. ``all`` and ``one`` never move;
    a bad mode raises, naming the variable."""
    from stage_env.threads import ENV_VAR, ThreadChoice, mode_from_environment

    ran = _choose(ThreadChoice("auto"), lambda par, step: 1.0 if par else 2.0)
    assert all(ran[:31]) and not any(ran[31:34])  # the first probe: 3 steps on one thread
    assert ran.count(False) == 3 * 4  # probes after 32, 64, 128 and 256 more steps
    assert all(ran[-100:])

    def loaded(par, step):  # all threads 10x slower for steps 100-299
        return (10.0 if 100 <= step < 300 else 1.0) if par else 2.0

    ran = _choose(ThreadChoice("auto"), loaded)
    assert not any(ran[106:110])  # on one thread within 6 steps of the load
    assert 1 <= ran[110:300].count(True) <= 3  # its probes of all threads: one step each
    assert all(ran[340:350])  # back soon after it is gone
    assert ran[-200:].count(False) <= 6
    for mode in ("all", "one"):
        assert set(_choose(ThreadChoice(mode), loaded)) == {mode == "all"}
    # steps that are never timed (batches too small to go over threads) do not hold a probe
    # open: it is given up after twice its steps, and the waits between probes still grow
    idle = ThreadChoice("auto")
    asked = [idle.parallel() for _ in range(300)]
    assert 0 < asked.count(False) <= 4 * 2 * 3 and all(asked[-40:])
    with pytest.raises(ValueError, match="thread mode"):
        ThreadChoice("two")
    monkeypatch.setenv(ENV_VAR, "fast")
    with pytest.raises(ValueError, match=ENV_VAR):
        mode_from_environment()
    monkeypatch.setenv(ENV_VAR, "One")
    assert ThreadChoice().mode == "one"


def test_the_action_table_of_the_docstring_is_the_action_map():
    """Every row of ``FlexureStageEnv``'s Action Space table (name, scale, knee, range) is
    ``params``' action map, the action's lengths it states are the registry's, and the
    observation's length is ``13 + d``: the documentation is held to the code."""
    import re

    from stage_env.envs.flexure_stage import FlexureStageEnv
    from stage_env.params import ACTION_NAMES, ACTION_SCALES, KI_SCALE, action_dim
    from stage_env.registry import scheme_names

    doc = FlexureStageEnv.__doc__
    rows = re.findall(r"^\s*\| (\d+|d - 1)\s+\| (\w+)(?: \((x|y|x and y)\))?\s+\| [^|]+\| "
                      r"(log1p|log)(?: \(s = ([\d.e-]+)\))?\s*\| ([\d.e-]+) \.\.\. ([\d.e-]+)",
                      doc, flags=re.M)
    assert len(rows) == len(ACTION_SCALES) + 1, rows
    for num, name, axis, kind, knee, lo, hi in rows:
        low = float(knee if kind == "log1p" else lo)
        if num == "d - 1":  # ki, as a multiple of the feedback's
            assert (name, axis, kind, low, float(hi)) == ("ki", "x and y", *KI_SCALE)
            continue
        j = int(num)
        assert ACTION_NAMES[j] == (f"{name}_{axis}" if axis else name), (j, name, axis)
        assert (kind, low, float(hi)) == ACTION_SCALES[j], (j, kind, low, hi)
    section = doc.split("## Action Space")[1].split("##")[0]
    stated = {s: int(d) for d, s in re.findall(r"(\d+)\s+\(``([\w+]+)``\)", section)}
    assert stated == {s: action_dim(s) for s in scheme_names("pd")}
    for s in scheme_names("pd"):
        env = gym.make("stage_env/FlexureStage-v5", task="circle-200hz", scheme=s)
        assert env.observation_space.shape == (13 + action_dim(s),)
