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
