"""The physics against answers the code did not make: each reference below is written from the
model's statement (SPEC.md, the docstrings of ``plant.TruthPlant`` and ``feedback``) in plain
Python, NumPy or SciPy, and imports nothing of ``stage_env`` but the entry point it checks.

- the closed-loop trial on the coupled two-axis truth plant (second-order axes in theta form,
  a flexible mode in series, gain and pole scales, static output coupling, Bouc-Wen hysteresis,
  an input disturbance, gauge noise, the voltage limit with no anti-windup), from rest at the
  path's start, against ``Simulator.trial``;
- the nonlinear gain Phi(eps) of the paper's Eq. 10 at hand values, and the learning law's PD,
  integral and cross-coupled terms on hand-made errors, against the compiled update;
- the Lissajous figure's contour error against a brute-force nearest point of the analytic
  curve.
"""

import math

import numpy as np
import pytest
from scipy import linalg, optimize

from stage_env.contour import contour_error
from stage_env.gains import GainSet
from stage_env.params import gain_row
from stage_env.schemes import learning_update, nonlinear_gain, update_row
from stage_env.simulate import Simulator
from stage_env.tasks import task_from_dict

FS = 20000.0
#: the axes (theta0, theta1, theta2) of the hand-made stage: not the paper's numbers, so that
#: nothing of the package's presets enters the reference
THETA = {"x": (1.2e6, 9.0e6, 8.0e3), "y": (1.5e6, 1.1e7, 1.0e4)}
TRUTH = {"gain_scale_x": 1.1, "gain_scale_y": 0.9, "pole_scale_x": 0.95, "pole_scale_y": 1.05,
         "coupling": 0.02, "flexible_mode_hz": 2500.0, "flexible_mode_damping": 0.03,
         "hysteresis": True, "hysteresis_a": 0.05, "hysteresis_b_per_v": 0.02,
         "hysteresis_g_per_v": 0.01}
KP, KI = 0.8, 5000.0


def _task(truth: dict):
    return task_from_dict({
        "trajectory": {"kind": "circle", "radius_um": 4.0, "freq_hz": 200.0, "periods": 2},
        "nominal": {a: dict(zip(("theta0", "theta1", "theta2"), t, strict=True)) for a, t in THETA.items()},
        "feedback": {"kp": KP, "ki": KI},
        "truth": {"preset": "nominal", **truth},
        "noise": {"measurement_std_um": 0.0},
    })


def _zoh(theta, gain, pole, mode_hz, zeta):
    """The axis ``g theta0 p^2 / (s^2 + theta2 p s + theta1 p^2)`` times the mode
    ``w^2 / (s^2 + 2 zeta w s + w^2)`` as a transfer function, realised by SciPy and held by
    the matrix exponential (ZOH): ``(Ad, Bd, Cd)``."""
    from scipy import signal

    t0, t1, t2 = theta
    num, den = [gain * t0 * pole**2], [1.0, t2 * pole, t1 * pole**2]
    if mode_hz is not None:
        w = 2 * math.pi * mode_hz
        num, den = np.polymul(num, [w * w]), np.polymul(den, [1.0, 2 * zeta * w, w * w])
    A, B, C, _ = signal.tf2ss(num, den)
    n = A.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n] = A, B[:, 0]
    e = linalg.expm(aug / FS)
    return e[:n, :n], e[:n, n], C[0]


def _reference_trial(truth, ref, uff, noise, dist, ulim):
    """The closed loop sample by sample, as the model states it."""
    axes = [_zoh(THETA[a], truth.get(f"gain_scale_{a}", 1.0), truth.get(f"pole_scale_{a}", 1.0),
                 truth.get("flexible_mode_hz"), truth.get("flexible_mode_damping", 0.02)) for a in "xy"]
    c = truth.get("coupling", 0.0)
    hyst = truth.get("hysteresis", False)
    ha, hb, hg = (truth.get(k, 0.0) for k in ("hysteresis_a", "hysteresis_b_per_v", "hysteresis_g_per_v"))
    c0, c1 = KP + KI / FS, -KP  # backward Euler: kp + ki Ts / (1 - z^-1)
    n = uff.shape[1]
    # at rest at the start point: the axis outputs q solve [[1, c], [c, 1]] q = r(0); each axis
    # holds the voltage q / (its DC gain), its state the equilibrium (I - A)^-1 B v
    q0 = np.linalg.solve([[1.0, c], [c, 1.0]], ref[:, 0])
    x, f, v_prev = [], [], []
    for (A, B, C), q in zip(axes, q0, strict=True):
        dc = C @ np.linalg.solve(np.eye(len(B)) - A, B)
        x.append(np.linalg.solve(np.eye(len(B)) - A, B * (q / dc)))
        f.append(q / dc)
        v_prev.append(q / dc)
    e_prev, h = [0.0, 0.0], [0.0, 0.0]
    y, u, sat = np.empty((2, n + 1)), np.empty((2, n)), False
    for k in range(n + 1):
        qx, qy = (C @ xa for (_, _, C), xa in zip(axes, x, strict=True))
        y[:, k] = qx + c * qy, c * qx + qy
        if k == n:
            break
        for a, (A, B, _) in enumerate(axes):
            e = ref[a, k] - (y[a, k] + noise[a, k])
            f[a] += c0 * e + c1 * e_prev[a]
            e_prev[a] = e
            uk = f[a] + uff[a, k]
            if abs(uk) > ulim:
                uk, sat = math.copysign(ulim, uk), True
            u[a, k] = uk
            veff = uk
            if hyst:
                dv = uk - v_prev[a]
                h[a] += ha * dv - hb * abs(dv) * h[a] - hg * dv * abs(h[a])
                v_prev[a] = uk
                veff = uk - h[a]
            x[a] = A @ x[a] + B * (veff + dist[a, k])
    return y, u, sat


@pytest.mark.parametrize("case", ["linear", "coupled-mode-hysteresis", "voltage-limit"])
def test_a_trial_is_the_closed_loop_recursion_of_the_model(case):
    """``Simulator.trial`` (compiled, and its plain path) against the model written out: the
    positions and the applied voltages to 1e-9 of their range, and the saturation flag; with a
    voltage limit that binds, the applied voltage sits at the limit where the PI and the
    feedforward ask for more."""
    truth = {"linear": {"coupling": 0.02}, "coupled-mode-hysteresis": TRUTH,
             "voltage-limit": {**TRUTH, "voltage_limit_v": 28.0}}[case]
    sim = Simulator(_task(truth))
    rng = np.random.default_rng(7)
    n = sim.n
    t = np.arange(n) / FS
    uff = np.stack([3.0 * np.sin(2 * np.pi * 200 * t), 2.0 * np.cos(2 * np.pi * 400 * t)])
    if case == "voltage-limit":
        uff[:, n // 3: n // 2] += 25.0  # a push the limit clips
    noise = 0.003 * rng.standard_normal((2, n + 1))
    dist = 0.05 * rng.standard_normal((2, n))
    ulim = truth.get("voltage_limit_v", math.inf)
    y_ref, u_ref, sat_ref = _reference_trial(truth, sim.reference, uff, noise, dist, ulim)
    for fast in (True, False):
        s = sim if fast else Simulator(sim.task, fast=False)
        rec = s.trial(uff[None], noise[None], dist[None])
        np.testing.assert_allclose(rec.position[0], y_ref, rtol=0, atol=1e-9 * np.ptp(y_ref))
        np.testing.assert_allclose(rec.voltage[0], u_ref, rtol=0, atol=1e-9 * np.ptp(u_ref))
        assert bool(rec.saturated[0]) == sat_ref
    if case == "voltage-limit":
        assert sat_ref and np.isclose(np.abs(u_ref).max(), 28.0)
        at_limit = np.isclose(np.abs(rec.voltage[0]), 28.0, rtol=0, atol=1e-12)
        assert 0 < at_limit.sum() < n  # it binds, not everywhere
    else:
        assert not sat_ref
    # at rest at the start: the first sample is the path's start point (coupling solved)
    np.testing.assert_allclose(rec.position[0][:, 0], sim.reference[:, 0], atol=1e-12)


def test_the_hysteresis_is_a_bouc_wen_loop_that_moves_the_stage():
    """The reference's Bouc-Wen recursion (``dh = a du - b |du| h - g du |h|``) on a triangle
    of the input follows the closed form of a monotone rise and makes a
    loop (h at u = 0 differs on the way down and up); the trial's kernel with a strong
    hysteresis follows that reference, and the hysteresis moves the stage by far more than the
    tolerance (against the same loop without it)."""
    a, b, g = 0.03, 0.015, 0.010
    u = np.concatenate([np.linspace(0, 40, 4001), np.linspace(40, -40, 8001), np.linspace(-40, 40, 8001)])
    h = np.zeros_like(u)
    for k in range(1, len(u)):
        dv = u[k] - u[k - 1]
        h[k] = h[k - 1] + a * dv - b * abs(dv) * h[k - 1] - g * dv * abs(h[k - 1])
    # a rise from h = 0: dh/du = a - (b + g) h, so h(u) = a / (b + g) (1 - exp(-(b + g) u))
    assert h[4000] == pytest.approx(a / (b + g) * (1 - math.exp(-(b + g) * 40.0)), rel=1e-3)
    down = h[4001:12002][np.argmin(np.abs(u[4001:12002]))]
    up = h[12002:][np.argmin(np.abs(u[12002:]))]
    assert down < 0.0 < up and up - down > 0.5 * a / (b + g)  # the way down lags the way up
    truth = {"hysteresis": True, "hysteresis_a": 0.2, "hysteresis_b_per_v": 0.05,
             "hysteresis_g_per_v": 0.02}
    sim = Simulator(_task(truth))
    n = sim.n
    uff = np.tile(8.0 * np.sin(np.linspace(0.0, 4 * np.pi, n)), (2, 1))
    z, zd = np.zeros((2, n + 1)), np.zeros((2, n))
    y_ref, _, _ = _reference_trial(truth, sim.reference, uff, z, zd, math.inf)
    rec = sim.trial(uff[None])
    np.testing.assert_allclose(rec.position[0], y_ref, rtol=0, atol=1e-9 * np.ptp(y_ref))
    y_lin, _, _ = _reference_trial({}, sim.reference, uff, z, zd, math.inf)
    assert np.abs(y_ref - y_lin).max() > 1e4 * 1e-9 * np.ptp(y_ref)


@pytest.mark.parametrize(("eps", "alpha", "delta", "phi"), [
    (0.02, 2.0, 0.01, 1.0),       # |eps| = 2 delta: alpha / 2
    (-0.03, 1.5, 0.01, 1.0),      # 1.5 (1 - 1/3)
    (0.005, 2.0, 0.01, 0.0),      # below the threshold: nothing
    (0.01, 2.0, 0.01, 0.0),       # at the threshold: nothing
    (0.4, 3.0, 0.0, 3.0),         # delta 0: alpha wherever eps != 0
    (0.0, 3.0, 0.0, 0.0),
])
def test_the_nonlinear_gain_at_hand_values(eps, alpha, delta, phi):
    """Phi(eps) = alpha (1 - delta / |eps|) for |eps| > delta, else 0 (paper Eq. 10)."""
    assert float(nonlinear_gain(np.array([eps]), alpha, delta)[0]) == pytest.approx(phi, abs=1e-15)


def _hand_update(u, e, eps, d, kp, kd, ki, ckp, ckd, alpha, delta, ts, nonlinear):
    """Eqs. 5, 7, 8, 10 before Q, one sample at a time."""
    n = u.shape[1]
    out = np.empty_like(u)
    for a in range(2):
        acc = 0.0
        for j in range(n):
            acc += e[a, j + 1]
            out[a, j] = u[a, j] + kp[a] * e[a, j + 1] + kd[a] * (e[a, j + 1] - e[a, j]) + ki[a] * ts * acc
    for j in range(n):
        s = ckp * eps[j + 1] + ckd * (eps[j + 1] - eps[j])
        if nonlinear:
            m = abs(eps[j + 1])
            s *= 1.0 + (alpha * (1.0 - delta / m) if m > delta else 0.0)
        out[:, j] += d[:, j + 1] * s
    return out


@pytest.mark.parametrize("scheme, code", [("ilc", 0), ("ilc+ccilc", 1), ("ilc+nlccilc", 2)])
def test_the_learning_law_before_q_on_hand_made_errors(scheme, code):
    """The compiled update before Q (``update_row``: the lane kernel for the first multiple of
    8 samples, the scalar loop for the rest) against the law written sample by sample, with the
    integral term; and a constant error e = c gives the closed form
    ``u + kp c + ki Ts c (k + 1)`` of the PD and integral terms (kd's difference vanishes)."""
    rng = np.random.default_rng(3)
    n = 21
    u = rng.standard_normal((2, n))
    e = rng.standard_normal((2, n + 1))
    eps = 0.05 * rng.standard_normal(n + 1)
    d = rng.standard_normal((2, n + 1))
    d /= np.linalg.norm(d, axis=0)
    g = GainSet(kp=(1.5, 2.5), kd=(4.0, 3.0), ki=(800.0, 300.0), kp_eps=2.0, kd_eps=5.0, alpha=1.5,
                delta_um=0.02, q_cutoff_hz=1000.0, q_order=2)
    out = np.empty((2, n))
    update_row(code, gain_row(g), u, e, eps, d, 1.0 / FS, out)
    want = _hand_update(u, e, eps, d, g.kp, g.kd, g.ki, g.kp_eps if code else 0.0,
                        g.kd_eps if code else 0.0, g.alpha, g.delta_um, 1.0 / FS, code == 2)
    np.testing.assert_allclose(out, want, rtol=1e-13, atol=1e-13)
    c = 0.7
    update_row(0, gain_row(g), u, np.full((2, n + 1), c), eps, d, 1.0 / FS, out)
    k = np.arange(n)
    for a in range(2):
        np.testing.assert_allclose(out[a], u[a] + g.kp[a] * c + g.ki[a] / FS * c * (k + 1), rtol=1e-13)


def test_the_q_filter_of_the_update_is_a_zero_phase_butterworth():
    """``learning_update`` is Q applied to the law's output: on a sine well inside the trial,
    far below the cutoff it passes with unit gain and no delay; far above it is cut by the
    squared magnitude of the digital (bilinear, prewarped) Butterworth filter, ``1 / (1 +
    (tan(pi f / fs) / tan(pi fc / fs))^(2n))`` (forward and backward), checked at the trial's
    middle where the ends do not reach."""
    n = 4000
    k = np.arange(n)
    g = GainSet(kp=(0.0, 0.0), kd=(0.0, 0.0), q_cutoff_hz=1000.0, q_order=2)
    ratio = math.tan(math.pi * 4000.0 / FS) / math.tan(math.pi * 1000.0 / FS)
    for f_hz, gain in ((50.0, 1.0), (4000.0, 1.0 / (1.0 + ratio**4))):
        u = np.stack([np.sin(2 * np.pi * f_hz * k / FS)] * 2)
        out = learning_update("ilc", g, u, np.zeros((2, n + 1)), np.zeros(n + 1),
                              np.zeros((2, n + 1)), fs_hz=FS)
        mid = slice(n // 4, 3 * n // 4)
        amp = np.sqrt(2.0 * np.mean(out[0, mid] ** 2))
        assert amp == pytest.approx(gain, rel=2e-3, abs=2e-5)
        lag = np.argmax(np.correlate(out[0, mid], u[0, mid], "full")) - (mid.stop - mid.start - 1)
        assert f_hz > 1000 or lag == 0


def _lissajous_xy(s, ax, ay, fx, fy, phase):
    return np.stack([ax * np.sin(2 * np.pi * fx * s + phase), ay * np.sin(2 * np.pi * fy * s)])


def test_the_lissajous_contour_error_is_the_distance_to_the_nearest_point_of_the_curve():
    """Points scattered about a 3:2 Lissajous figure: ``eps * direction`` is the vector to the
    nearest point of the analytic curve (found by a dense scan of its parameter, refined by a
    bounded scalar minimisation): the distance to 1e-5 um (the 20,000-vertex polyline's chord
    error at the figure's tightest turns), the vector to 2e-3 of its length (the direction is
    the chord's normal, which turns by less than that from the curve's over a chord)."""
    ax, ay, fx, fy, phase = 5.0, 4.0, 300.0, 200.0, 0.4
    task = task_from_dict({"trajectory": {"kind": "lissajous", "amp_x_um": ax, "amp_y_um": ay,
                                          "freq_x_hz": fx, "freq_y_hz": fy, "phase_rad": phase,
                                          "periods": 3}})
    path = Simulator(task).path
    rng = np.random.default_rng(11)
    period = 1.0 / 100.0  # the common period of 300 and 200 Hz
    s0 = rng.uniform(0, period, 40)
    pts = _lissajous_xy(s0, ax, ay, fx, fy, phase) + rng.normal(0, 0.3, (2, 40))
    ce = contour_error(path, pts[None])
    got = (ce.eps[0] * ce.direction[0])  # the vector from the point to its nearest point
    grid = np.linspace(0, period, 200001)
    curve = _lissajous_xy(grid, ax, ay, fx, fy, phase)
    for i in range(pts.shape[1]):
        p = pts[:, i]
        j = int(np.argmin(((curve - p[:, None]) ** 2).sum(axis=0)))
        lo, hi = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
        def d2(s, p=p):
            return float(((_lissajous_xy(np.array([s]), ax, ay, fx, fy, phase)[:, 0] - p) ** 2).sum())

        r = optimize.minimize_scalar(d2, bounds=(lo, hi), method="bounded", options={"xatol": 1e-14})
        near = _lissajous_xy(np.array([r.x]), ax, ay, fx, fy, phase)[:, 0]
        np.testing.assert_allclose(got[:, i], near - p, atol=2e-3 * np.linalg.norm(near - p) + 1e-5)
        assert abs(ce.eps[0, i]) == pytest.approx(np.linalg.norm(near - p), abs=1e-5)
