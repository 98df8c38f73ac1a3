"""The Q filter and its extension of the trial (``stage_env.qfilter``): against an independent
construction with SciPy, the compiled kernels against their loops, the adjoint, and the lifted
M that analyze uses against the learning law that runs."""

import numpy as np
import pytest
from conftest import make_task
from scipy import signal

from stage_env import qfilter
from stage_env.gains import GainSet
from stage_env.lifted import LiftedSystem
from stage_env.qfilter import ZeroPhaseLowpass, q_ends, tail_length
from stage_env.schemes import learning_update
from stage_env.simulate import LearningRun, Simulator
from stage_env.tasks import load_task


def _reference(x, b, a, period):
    """The documented extension built by hand (mirror before, the path's period after, long
    enough for the slowest pole to decay to ``TAIL_TOL``), then SciPy's lfilter forward and
    backward from ``lfilter_zi`` times the first sample of each pass (``b, a``: the filter; the
    compiled design equals ``scipy.signal.butter`` to rounding, test_env)."""
    order = len(a) - 1
    zi = signal.lfilter_zi(b, a)
    left = 3 * (order + 1)
    slowest = np.abs(np.roots(a)).max()
    right = max(left, int(np.ceil(np.log(qfilter.TAIL_TOL) / np.log(slowest))))
    n = x.size
    tail = [x[n - period + j % period] for j in range(right)]
    ext = np.concatenate([x[left:0:-1], x, tail])
    y = signal.lfilter(b, a, ext, zi=zi * ext[0])[0]
    y = signal.lfilter(b, a, y[::-1], zi=zi * y[-1])[0][::-1]
    return y[left:left + n], right


@pytest.mark.parametrize("order", [2, 4])
@pytest.mark.parametrize("cutoff_hz,periods", [(1200.0, 5), (800.0, 5), (150.0, 3), (1200.0, 1)])
def test_periodic_end_is_the_documented_extension(rng, order, cutoff_hz, periods):
    period = 100
    x = rng.standard_normal(periods * period)
    q = ZeroPhaseLowpass(cutoff_hz, order, period=period)
    ref, right = _reference(x, q.b, q.a, period)
    assert q.ends == (3 * (order + 1), right, period)
    np.testing.assert_allclose(q.apply(x), ref, rtol=0, atol=1e-10)
    # the compiled row kernel and its plain loop: the same numbers
    out_c, out_py = np.empty_like(x), np.empty_like(x)
    qfilter.filtfilt_row(q.b, q.a, q.zi, q.ends, x, np.empty(x.size + q.extended),
                         np.empty(order), out_c)
    qfilter._filtfilt_row_loop(q.b, q.a, q.zi, q.ends, x, np.empty(x.size + q.extended),
                               np.empty(order), out_py)
    np.testing.assert_array_equal(out_c, q.apply(x))
    np.testing.assert_allclose(out_py, out_c, rtol=0, atol=1e-13)


def test_periodic_end_keeps_a_periodic_signal_periodic(rng):
    """A signal that repeats from its start is filtered as the endless repetition would be: the
    last period equals the one before it (the mirrored end breaks this: its edge is what the
    converged error of the PD laws sat on)."""
    period = 100
    k = np.arange(5 * period)
    x = np.sin(2 * np.pi * k / period) + 0.3 * np.cos(6 * np.pi * k / period + 0.4)
    per = ZeroPhaseLowpass(1200.0, 4, period=period).apply(x)
    mir = ZeroPhaseLowpass(1200.0, 4).apply(x)
    gap_periodic = np.abs(per[-period:] - per[-2 * period:-period]).max()
    gap_mirrored = np.abs(mir[-period:] - mir[-2 * period:-period]).max()
    assert gap_periodic < 1e-7 < 1e-3 < gap_mirrored


@pytest.mark.parametrize("period", [0, 100, 500])
def test_extension_adjoint_is_exact(rng, period):
    n = 500
    q = ZeroPhaseLowpass(700.0, 4, period=period)
    x, w = rng.standard_normal((2, 3, n))
    assert np.sum(q.apply(x) * w) == pytest.approx(np.sum(x * q.apply_adjoint(w)), abs=1e-10)
    ext, back = np.empty(n + q.extended), np.empty(n)
    qfilter.extend(x[0], q.ends, ext)
    np.testing.assert_array_equal(ext, q._ext(x[0]))
    z = rng.standard_normal(n + q.extended)
    qfilter.extend_adjoint(z, q.ends, back)
    assert np.dot(ext, z) == pytest.approx(np.dot(x[0], back), abs=1e-10)


def test_tail_length_and_bad_lengths():
    # the slowest pole's decay: longer for lower cutoffs and higher orders
    assert tail_length(1200.0, 4, 20000.0) > tail_length(1200.0, 2, 20000.0) > 9
    assert tail_length(150.0, 2, 20000.0) > tail_length(1200.0, 2, 20000.0)
    assert q_ends(2, 1200.0, 20000.0, 0) == (9, 9, 0)
    with pytest.raises(ValueError, match="shorter than its period"):
        ZeroPhaseLowpass(1000.0, 2, period=200).apply(np.zeros(150))


@pytest.mark.parametrize("scheme", ["ilc", "ilc+ccilc"])
def test_lifted_map_is_the_law_that_runs(rng, scheme):
    """``LiftedSystem.matvec`` (what analyze, certify and the tuners read) is the learning
    update that the engine runs, with the error a change of input makes on the nominal model:
    ``M v = Q(v + L(-P v))`` with the periodic end, for a random v (the linear part of one
    iteration, cross-coupling on the reference's normal)."""
    sim = Simulator(make_task("circle"))
    g = GainSet(kp=(2.0, 1.5), kd=(5.0, 4.0), ki=(600.0, 400.0), kp_eps=0.3, kd_eps=0.5,
                alpha=0.0, delta_um=0.01, q_cutoff_hz=800.0, q_order=4)
    ls = LiftedSystem(sim.model, scheme, g)
    assert ls.q.ends[2] == sim.q_period
    v = rng.standard_normal((2, sim.n))
    e = np.zeros((2, sim.n + 1))
    e[0, 1:], e[1, 1:] = -ls.p(v[0], 0), -ls.p(v[1], 1)
    eps = np.sum(sim.normal * e, axis=0)
    for fast in (True, False):
        law = learning_update(scheme, g, v, e, eps, sim.normal, fast=fast, fs_hz=sim.fs_hz,
                              period=sim.q_period)
        np.testing.assert_allclose(ls.matvec(v.ravel()), law.ravel(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(ls.M_dense() @ v.ravel(), ls.matvec(v.ravel()), atol=1e-10)


def test_nominal_180hz_circle_converges_to_the_end_of_the_trial():
    """The named 200 Hz circle's ``ilc`` table on a 180 Hz circle of the same stage, nominal
    model as the truth, no noise: at iteration 200 the contour RMS is at most 2 nm, and the
    last period's error is within 1.5x of the period before it (the trial's end holds no edge
    of Q)."""
    task = make_task("circle", freq_hz=180.0, periods=5)
    sim = Simulator(task)
    g = load_task("circle-200hz").default_gains["ilc"]
    run = LearningRun(sim, "ilc", [0])
    for _ in range(201):
        m = run.step(g)
    assert m["contour_rms_um"][0] <= 2e-3
    pos = run.record.position[0]
    n_p = sim.n_period
    e = sim.reference - pos
    last = np.sqrt(np.mean(np.sum(e[:, -n_p:] ** 2, axis=0)))
    before = np.sqrt(np.mean(np.sum(e[:, -2 * n_p:-n_p] ** 2, axis=0)))
    assert last <= 1.5 * before


def test_fractional_period_continues_the_path(rng):
    """A path whose period is not a whole number of samples (a 180 Hz circle at 20 kHz: 111.1
    samples) is continued between samples: the extension of a smooth periodic signal is its true
    continuation to the cubic interpolation's accuracy, and a whole period reads the samples
    themselves."""
    period = 20000.0 / 180.0
    n = 555
    k = np.arange(n + 400)
    x = np.sin(2 * np.pi * k / period) + 0.2 * np.cos(4 * np.pi * k / period)
    q = ZeroPhaseLowpass(800.0, 4, period=period)
    ext = q._ext(x[:n])
    left = q.ends[0]
    np.testing.assert_allclose(ext[left + n:], x[n: n + q.ends[1]], rtol=0, atol=2e-5)
    whole = ZeroPhaseLowpass(800.0, 4, period=111.0)._ext(x[:n])
    np.testing.assert_array_equal(whole[left + n: left + n + 111], x[n - 111: n])


def test_fractional_period_is_the_same_in_the_compiled_and_reference_updates(rng):
    """The learning update's compiled call and its NumPy reference extend by the same
    (fractional) period."""
    n, period = 555, 20000.0 / 180.0
    g = GainSet(kp=(2.0, 2.0), kd=(5.0, 5.0), ki=(600.0, 600.0), kp_eps=0.2, kd_eps=0.4,
                alpha=0.5, delta_um=0.01, q_cutoff_hz=800.0, q_order=4)
    u, e, direction = rng.standard_normal((2, n)), rng.standard_normal((2, n + 1)), \
        rng.standard_normal((2, n + 1))
    eps = rng.standard_normal(n + 1)
    fast = learning_update("ilc+nlccilc", g, u, e, eps, direction, fast=True, period=period)
    ref = learning_update("ilc+nlccilc", g, u, e, eps, direction, fast=False, period=period)
    whole = learning_update("ilc+nlccilc", g, u, e, eps, direction, fast=True, period=111.0)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-10)
    assert np.abs(fast - whole).max() > 1e-6  # the fraction is not rounded away
