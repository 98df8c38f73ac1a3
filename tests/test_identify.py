"""``stage-ilc identify``: known models recovered from a noisy frequency response and from a
simulated swept-sine record; the written section is a task's nominal model; bad input."""

import numpy as np
import pytest
from scipy import signal

from stage_env.cli import main
from stage_env.identify import fit_axis, read_data
from stage_env.plant import NOMINAL_PRESETS
from stage_env.tasks import load_task

MODELS = NOMINAL_PRESETS["paper"]


def _frf_csv(path, f, h):
    np.savetxt(path, np.c_[f, h[0].real, h[0].imag, h[1].real, h[1].imag], delimiter=",",
               header="freq_hz,x_re,x_im,y_re,y_im", comments="")


def test_second_order_model_from_a_frequency_response_with_1pct_noise(tmp_path, capsys):
    rng = np.random.default_rng(0)
    f = np.geomspace(0.5, 1500.0, 300)
    s = 2j * np.pi * f
    h = np.stack([m.theta0 / (s**2 + m.theta2 * s + m.theta1) for m in MODELS])
    h *= 1 + 0.01 * (rng.standard_normal(h.shape) + 1j * rng.standard_normal(h.shape)) / np.sqrt(2)
    data = tmp_path / "frf.csv"
    _frf_csv(data, f, h)
    out = tmp_path / "model.toml"
    # the band up to the data's top: from 1-100 Hz only the static gain is sharp (the module)
    assert main(["identify", str(data), "--out", str(out), "--band", "1,1500"]) == 0
    assert "fit error" in capsys.readouterr().out and out.with_suffix(".png").stat().st_size > 0
    # the written section is a task's nominal model, as it is
    task_file = tmp_path / "task.toml"
    task_file.write_text(out.read_text() + '[trajectory]\nkind = "circle"\nfreq_hz = 100.0\n')
    fitted = load_task(str(task_file)).nominal
    for got, want in zip(fitted, MODELS, strict=True):
        for k in ("theta0", "theta1", "theta2"):
            assert getattr(got, k) == pytest.approx(getattr(want, k), rel=0.01), k


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")  # cont2discrete's numerator
def test_second_order_model_from_a_swept_sine_record_with_gauge_noise(tmp_path):
    """A 1-1500 Hz sweep of 4 s at 20 kHz through the ZOH model, 5 nm gauge noise: the H1
    estimate and the fit recover each axis within 5 %."""
    rng = np.random.default_rng(1)
    fs = 20_000.0
    t = np.arange(int(4 * fs)) / fs
    u = np.stack([0.5 * signal.chirp(t, 1.0, t[-1], 1500.0, method="logarithmic"),
                  0.5 * signal.chirp(t, 1.0, t[-1], 1500.0, method="logarithmic", phi=90)])
    y = []
    for a, m in enumerate(MODELS):
        dsys = signal.cont2discrete(([m.theta0], [1.0, m.theta2, m.theta1]), 1 / fs, "zoh")
        y.append(signal.dlsim((np.ravel(dsys[0]), dsys[1], 1 / fs), u[a])[1].ravel()
                 + 0.005 * rng.standard_normal(len(t)))
    data = tmp_path / "sweep.csv"
    np.savetxt(data, np.c_[t, u[0], u[1], y[0], y[1]], delimiter=",",
               header="t_s,u_x_v,u_y_v,x_um,y_um", comments="")
    f, h = read_data(data)
    for a, m in enumerate(MODELS):
        t0, t1, t2 = fit_axis(f, h[a], (1.0, 1500.0), 2).theta()
        assert t0 == pytest.approx(m.theta0, rel=0.05)
        assert t1 == pytest.approx(m.theta1, rel=0.05)
        assert t2 == pytest.approx(m.theta2, rel=0.05)


def test_the_default_band_fits_the_static_gain(tmp_path):
    f = np.geomspace(0.5, 1500.0, 300)
    s = 2j * np.pi * f
    m = MODELS[0]
    h = m.theta0 / (s**2 + m.theta2 * s + m.theta1)
    h *= 1 + 0.01 * np.random.default_rng(2).standard_normal(h.shape)
    fit = fit_axis(f, h, (1.0, 100.0), 2)
    t0, t1, _ = fit.theta()
    assert t0 / t1 == pytest.approx(m.theta0 / m.theta1, rel=0.01) and fit.fit_error < 0.02


def test_magnitude_and_phase_columns_and_a_third_order_fit(tmp_path):
    f = np.geomspace(1.0, 1000.0, 200)
    s = 2j * np.pi * f
    den = np.polymul([1.0, 2 * np.pi * 800.0], [1.0, 9e3, 1e7])
    g = 2 * np.pi * 800.0 * 1.5e6 / np.polyval(den, s)
    data = tmp_path / "mp.csv"
    np.savetxt(data, np.c_[f, np.abs(g), np.rad2deg(np.angle(g)), np.abs(g),
                           np.rad2deg(np.angle(g))], delimiter=",",
               header="freq_hz,x_mag,x_phase_deg,y_mag,y_phase_deg", comments="")
    ff, h = read_data(data)
    fit = fit_axis(ff, h[0], (1.0, 1000.0), 3)
    np.testing.assert_allclose(fit.den, den, rtol=1e-6)
    assert fit.fit_error < 1e-8
    # written as num, den, which a task reads as its nominal model
    from stage_env.identify import nominal_toml

    task_file = tmp_path / "t.toml"
    task_file.write_text(nominal_toml((fit, fit)) + '[trajectory]\nkind = "circle"\nfreq_hz = 100.0\n')
    model = load_task(str(task_file)).nominal[0]
    num, den_back = model.tf()
    np.testing.assert_allclose(den_back, den, rtol=1e-6)


@pytest.mark.parametrize(("content", "args", "match"), [
    ("a,b,c,d,e\n1,2,3,4,5\n", [], "the header must be"),
    ("freq_hz,x_re,x_im,y_re,y_im\n1,nan,0,1,0\n2,1,0,1,0\n3,1,0,1,0\n4,1,0,1,0\n", [], "NaN"),
    ("freq_hz,x_re,x_im,y_re,y_im\n1,1,0,1,0\n2,1,0,1,0\n3,1,0,1,0\n4,1,0,1,0\n",
     ["--band", "200,300"], "usable frequencies"),
    (None, [], "does not exist"),
    ("freq_hz,x_re,x_im,y_re,y_im\n1,1,0,1,0\n", ["--band", "5,1"], "0 < LO < HI"),
    ("freq_hz,x_re,x_im,y_re,y_im\n1,1,0,1,0\n2,1,0,1,0\n3,1,0,1,0\n4,1,0,1,0\n",
     ["--order", "auto"], "needs a periodic record"),
])
def test_bad_identify_input_is_one_line(tmp_path, capsys, content, args, match):
    data = tmp_path / "d.csv"
    if content is not None:
        data.write_text(content)
    try:
        rc = main(["identify", str(data), "--out", str(tmp_path / "m.toml"), *args])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and match in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "m.toml").exists()


# --- the identification experiment through the loop (stage-ilc excite) -------------------------

def _truth_response(task, a, f_hz):
    """The exact continuous response of the truth's linear dynamics of axis ``a`` (its base
    model, gain and pole scales and flexible mode; without hysteresis and coupling)."""
    from stage_env.plant import NOMINAL_PRESETS, axis_state_space

    tr = task.truth
    models = NOMINAL_PRESETS[tr.base] if tr.base else task.nominal
    A, B, C = axis_state_space(models[a], (tr.gain_scale_x, tr.gain_scale_y)[a],
                               (tr.pole_scale_x, tr.pole_scale_y)[a], tr.flexible_mode_hz,
                               tr.flexible_mode_damping)
    s = 2j * np.pi * np.asarray(f_hz)
    return np.array([C @ np.linalg.solve(si * np.eye(len(A)) - A, B) for si in s])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_paper_stages_mode_and_class_from_an_excitation_through_the_loop(seed):
    """A 2 s record of the paper-stage truth (2 kHz mode of damping 0.02, 1 % coupling,
    hysteresis, 5 nm gauges), fitted at order 4: the mode within 2 % of 2 kHz, and the written
    W bounds the truth's exact relative difference from the fit at every frequency of the band,
    for the truth's linear dynamics and for them at the hysteresis's small-signal gain 1 - a;
    the coupling's bound covers the truth's 0.01 and is not loose."""
    from stage_env.excite import excite
    from stage_env.identify import fit_axis, identified_uncertainty, modes_hz, periodic_response, response

    task = load_task("circle-200hz")
    rec = excite(task, seconds=2.0, seed=seed)
    resp = periodic_response(rec.t_s, rec.r_v, rec.u_v, rec.y_um)
    band = (float(resp.f_hz.min()), float(resp.f_hz.max()))
    assert band[1] == pytest.approx(5000.0, rel=0.01)
    fits = tuple(fit_axis(resp.f_hz, resp.h[a], band, 4, resp.fs_hz) for a in range(2))
    ic = identified_uncertainty(resp, fits, band)
    unc = ic.uncertainty
    assert unc.mode_min_hz <= band[1] and unc.relative_error < 0.1
    f = np.geomspace(*band, 2000)
    for a, fit in enumerate(fits):
        (f_mode, z_mode), = modes_hz(fit)
        assert abs(f_mode / 2000.0 - 1) < 0.02 and abs(z_mode / 0.02 - 1) < 0.1
        truth = _truth_response(task, a, f)
        for scale in (1.0, 1.0 - task.truth.hysteresis_a):
            assert np.all(np.abs(scale * truth / response(fit, f) - 1) <= unc.weight(f))
    assert 0.01 <= unc.coupling <= 0.015
    for c in ic.coupling:
        assert c == pytest.approx(0.01, abs=0.001)


def test_the_sampled_response_of_a_held_input_is_the_zoh_models():
    from stage_env.identify import zoh_response
    from stage_env.plant import axis_state_space, c2d

    A, B, C = axis_state_space(MODELS[0], flexible_mode_hz=2000.0)
    num, den = signal.ss2tf(A, B[:, None], C[None, :], np.zeros((1, 1)))
    d = c2d(A, B, C, 20_000.0)
    f = np.array([3.0, 150.0, 1999.0, 2001.0, 7000.0])
    z = np.exp(2j * np.pi * f / 20_000.0)
    want = np.array([d.C @ np.linalg.solve(zi * np.eye(4) - d.A, d.B) for zi in z])
    np.testing.assert_allclose(zoh_response(np.trim_zeros(num.ravel(), "f"), den, f, 20_000.0),
                               want, rtol=1e-9)


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")
def test_excite_then_identify_writes_a_task_on_the_stage_it_was_identified_on(tmp_path, capsys):
    """The commands as a user runs them: the written [nominal] and [uncertainty] load as a task;
    with ``[truth] base = "paper"`` its truth plant is today's, whatever the model knows."""
    from stage_env.simulate import Simulator

    rec, out = tmp_path / "ex.csv", tmp_path / "m.toml"
    assert main(["excite", "circle-200hz", "--out", str(rec), "--seconds", "2"]) == 0
    assert main(["identify", str(rec), "--order", "4", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "resonances: 2" in said and "uncertainty: relative error" in said
    assert out.with_suffix(".png").stat().st_size > 0
    task_file = tmp_path / "task.toml"
    task_file.write_text(out.read_text() + '[trajectory]\nkind = "circle"\nfreq_hz = 200.0\n'
                         'radius_um = 5.0\n[truth]\npreset = "paper-stage"\nbase = "paper"\n')
    task = load_task(str(task_file))
    assert task.uncertainty.mode_min_hz == pytest.approx(5000.0, rel=0.01)
    assert task.uncertainty.relative_error < 0.1 and task.nominal[0].tf()[1].size == 5
    here, today = Simulator(task), Simulator("circle-200hz")
    for mine, theirs in zip(here.truth_axes, today.truth_axes, strict=True):
        np.testing.assert_array_equal(mine.A, theirs.A)
        np.testing.assert_array_equal(mine.B, theirs.B)


def _record_csv(path, t, r, u, y):
    np.savetxt(path, np.c_[t, r.T, u.T, y.T], delimiter=",",
               header="t_s,r_x_v,r_y_v,u_x_v,u_y_v,x_um,y_um", comments="")


@pytest.mark.parametrize("what", ["nan", "not periodic", "shared lines"])
def test_a_bad_periodic_record_is_one_line(tmp_path, capsys, what):
    n_p, periods = 64, 5
    t = np.arange(n_p * periods) / 20_000.0
    base = np.fft.irfft(np.r_[0, np.ones(10), np.zeros(n_p // 2 - 10)], n_p)
    zero = np.zeros(n_p)
    r = np.tile(np.stack([base, zero]), periods) if what != "shared lines" else np.tile(
        np.stack([base, base]), periods)
    if what == "not periodic":
        r = r + np.linspace(0, 1, r.shape[1])
    u, y = r.copy(), 0.1 * r
    if what == "nan":
        y[0, 7] = np.nan
    data = tmp_path / "rec.csv"
    _record_csv(data, t, r, u, y)
    rc = main(["identify", str(data), "--out", str(tmp_path / "m.toml"), "--order", "2"])
    err = capsys.readouterr().err.strip()
    match = {"nan": "NaN", "not periodic": "does not repeat", "shared lines": "share lines"}[what]
    assert rc == 2 and match in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "m.toml").exists()


@pytest.mark.parametrize(("args", "match"), [
    (["--band", "10,12000"], "fs / 2"),
    (["--seconds", "0.3"], "at least 3"),
    (["--rms-v", "0"], "expected a number > 0"),
])
def test_bad_excite_input_is_one_line(tmp_path, capsys, args, match):
    try:
        rc = main(["excite", "circle-200hz", "--out", str(tmp_path / "e.csv"), *args])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2 and match in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "e.csv").exists()


def test_an_unknown_truth_base_is_one_line(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text('[trajectory]\nkind = "circle"\nfreq_hz = 100.0\n[truth]\nbase = "mine"\n')
    with pytest.raises(ValueError, match="truth.base must be one of"):
        load_task(str(f))


def test_an_experiment_that_reaches_the_voltage_limit_is_refused(tmp_path, capsys):
    """A saturated record is not the stage's linear response: one line, no file. The same
    stage at a lower input RMS is identified (its 1.8 kHz mode at 10 kHz), its order chosen by
    ``--order auto``."""
    task = tmp_path / "t.toml"
    task.write_text('[trajectory]\nkind = "circle"\nfreq_hz = 100.0\n[feedback]\nfs_hz = 10000.0\n'
                    '[truth]\npreset = "paper-stage"\nflexible_mode_hz = 1800.0\n'
                    'voltage_limit_v = 60.0\n')
    rec = tmp_path / "e.csv"
    assert main(["excite", str(task), "--out", str(rec)]) == 2
    err = capsys.readouterr().err.strip()
    assert "60 V limit" in err and "\n" not in err and not rec.exists()
    assert main(["excite", str(task), "--out", str(rec), "--rms-v", "5", "--seconds", "2"]) == 0
    # --order auto: order 2 misses the mode by far more than the record's spread, order 4 not
    assert main(["identify", str(rec), "--order", "auto", "--out", str(tmp_path / "m.toml")]) == 0
    said = capsys.readouterr().out
    assert "--order auto: order 4" in said and "resonances: 1800" in said
