import numpy as np
import pytest
from conftest import make_task
from scipy import signal

from stage_env.design import default_params
from stage_env.gains import GainSet
from stage_env.lifted import DENSE_MAX_SAMPLES, LiftedSystem, analyze
from stage_env.registry import scheme_names
from stage_env.simulate import LearningRun, Simulator
from stage_env.tasks import load_task

GAINS = GainSet(kp=(2.0, 3.0), kd=(4.0, 2.0), kp_eps=1.0, kd_eps=1.5, alpha=0.8,
                delta_um=0.005, q_cutoff_hz=1500.0, q_order=2)
#: the same with the learning function's integral term (``GainSet.ki``)
GAINS_I = GAINS.replace(ki=(800.0, 1200.0))


@pytest.fixture(scope="module")
def sim():
    return Simulator(make_task("circle"))


@pytest.mark.parametrize("gains", [GAINS, GAINS_I], ids=["pd", "pid"])
@pytest.mark.parametrize("scheme", ["ilc", "ilc+ccilc"])
def test_simulator_iteration_equals_lifted_map(sim, scheme, gains):
    """No noise, nominal truth, linear contour estimate: U_{i+1} = M U_i + D for 20+ iterations
    (and so the lifted L is the simulator's, integral term included)."""
    run = LearningRun(sim, scheme, [0], contour="linear")
    us = []
    for _ in range(23):
        run.step(gains)
        us.append(run.u[0].ravel().copy())
    ls = LiftedSystem(sim.model, scheme, gains)
    assert not us[0].any()  # U_0 = 0: the PI-only first trial
    D = us[1]  # U_1 = M U_0 + D
    for i in range(1, 22):
        pred = ls.matvec(us[i]) + D
        assert np.linalg.norm(pred - us[i + 1]) <= 1e-9 * np.linalg.norm(us[i + 1])


def test_dense_blocks_match_filters(sim, rng):
    ls = LiftedSystem(sim.model, "ilc+nlccilc", GAINS, phi=0.4)
    v = rng.standard_normal(sim.n)
    # the law's Q (the trial's end extended by the path's period, test_qfilter), column by column
    np.testing.assert_allclose(ls.Q_dense() @ v, ls.q.apply(v), atol=1e-12)
    assert ls.q.ends[2] == sim.q_period
    w = rng.standard_normal(2 * sim.n)
    x = rng.standard_normal(2 * sim.n)
    M = ls.M_dense()
    np.testing.assert_allclose(M @ x, ls.matvec(x), atol=1e-11)
    np.testing.assert_allclose(M.T @ w, ls.rmatvec(w), atol=1e-11)
    # P is the Toeplitz matrix of the Markov parameters: simulate a unit input pulse
    u = np.zeros((1, 2, sim.n))
    u[0, 0, 10] = 1.0
    base = sim.trial(np.zeros((1, 2, sim.n))).position[0, 0, 1:]
    resp = sim.trial(u).position[0, 0, 1:] - base
    np.testing.assert_allclose(resp, ls.P_dense(0)[:, 10], atol=1e-12)


@pytest.mark.parametrize("gains", [GAINS, GAINS_I], ids=["pd", "pid"])
@pytest.mark.parametrize("scheme", scheme_names("pi", "pd"))
def test_matrix_free_agrees_with_dense(scheme, gains):
    sim = Simulator(make_task("circle", periods=3))
    d = analyze(sim.model, scheme, gains, route="dense")
    m = analyze(sim.model, scheme, gains, route="matrix-free")
    for k in ("rho", "rho_upper_gain", "norm2", "norm2_robust"):
        assert m[k] == pytest.approx(d[k], rel=1e-6, abs=1e-12), k
    assert d["route"] == "dense" and m["route"] == "matrix-free"


def test_matrix_free_agrees_with_dense_at_a_medium_size():
    """600 samples per axis (M 1200 x 1200): the norms agree to rounding; the radii only to
    their conditioning (about 1e-4 at this size; a 1e-15 perturbation of M moves the dense
    radius that much, benchmarks/README.md), and always on the same side of 1."""
    sim = Simulator(make_task("circle", periods=6))
    d = analyze(sim.model, "ilc+nlccilc", GAINS, route="dense")
    m = analyze(sim.model, "ilc+nlccilc", GAINS, route="matrix-free")
    for k in ("norm2", "norm2_robust"):
        assert m[k] == pytest.approx(d[k], rel=1e-9), k
    for k in ("rho", "rho_upper_gain"):
        assert m[k] == pytest.approx(d[k], rel=1e-3), k
        assert (m[k] < 1.0) == (d[k] < 1.0), k


@pytest.mark.parametrize("power", [1, 2, 4])
def test_radius_by_arnoldi_on_a_power_of_m_is_the_dense_radius(power):
    """Arnoldi on M^p (the default p = 4, ``lifted.RHO_POWER``) returns the radius of M itself,
    as the dense route does, for every power."""
    from stage_env.lifted import _rho_matrix_free

    sim = Simulator(make_task("circle", periods=3))
    ls = LiftedSystem(sim.model, "ilc+ccilc", GAINS)
    dense = np.max(np.abs(np.linalg.eigvals(ls.M_dense())))
    assert _rho_matrix_free(ls, power) == pytest.approx(dense, rel=1e-8)


def test_radius_with_a_wrong_eigenvector_is_refused(monkeypatch):
    """The Ritz pair is checked on M: a vector that is not an eigenvector raises, and
    ``analyze`` falls back to the weighted-norm bound instead of reporting a wrong radius."""
    import stage_env.lifted as lifted

    sim = Simulator(make_task("circle", periods=3))
    ls = LiftedSystem(sim.model, "ilc", GAINS)
    real = lifted.eigs

    def wrong(*args, **kw):
        vals, vecs = real(*args, **kw)
        return vals, vecs + np.random.default_rng(0).standard_normal(vecs.shape)

    monkeypatch.setattr(lifted, "eigs", wrong)
    with pytest.raises(RuntimeError, match="residual"):
        lifted._rho_matrix_free(ls)
    res = analyze(sim.model, "ilc", GAINS, route="matrix-free")
    assert res["rho"] is None and res["rho_bound"] is not None
    assert any("residual" in n for n in res["notes"])


def test_radius_falls_back_to_arnoldi_on_m_where_the_power_mixes_eigenvectors(monkeypatch):
    """M = diag(0.9, -0.9, 0.5, ...) has two eigenvalues with one fourth power: Arnoldi on M^4
    returns a mix of their eigenvectors, which the residual check on M refuses, and the radius
    comes from Arnoldi on M itself."""
    import stage_env.lifted as lifted

    class Diagonal:
        n = 40
        d = np.concatenate([[0.9, -0.9], np.linspace(0.5, 0.1, 78)])

        def matvec(self, v):
            return self.d * v

    calls = []
    real = lifted.eigs

    def counted(op, **kw):
        calls.append(op.matvec(np.ones(80))[0])  # 0.9^4 on M^4, 0.9 on M
        return real(op, **kw)

    monkeypatch.setattr(lifted, "eigs", counted)
    assert lifted._rho_matrix_free(Diagonal()) == pytest.approx(0.9, rel=1e-10)
    assert calls == [pytest.approx(0.9**4), pytest.approx(0.9)]


@pytest.mark.parametrize("scheme", ["ilc", "ilc+nlccilc"])
def test_weighted_norm_matches_dense_and_bounds_rho(scheme):
    """``||D M D^-1||_2`` from the filters equals the dense number (D = diag(gamma^t) scaling
    M's entries by gamma^(t - s)), and ``rho_bound`` is never below the exact radius."""
    from stage_env.lifted import _norm2_matrix_free, _weighted, rho_bound

    sim = Simulator(make_task("circle", periods=3))
    ls = LiftedSystem(sim.model, scheme, GAINS)
    M = ls.M_dense()
    t = np.tile(np.arange(sim.n), 2)
    for gamma in (0.999, 0.99, 0.95):  # 0.95: D spans 7 decades over the 300 samples
        dense = np.linalg.norm(M * gamma ** (t[:, None] - t[None, :]), 2)
        assert _norm2_matrix_free(_weighted(ls.operator(), sim.n, gamma)) == pytest.approx(
            dense, rel=1e-6)
    rho = np.max(np.abs(np.linalg.eigvals(M)))
    b, gamma = rho_bound(ls)
    assert gamma is not None and rho <= b * (1 + 1e-9)


def test_unresolved_radius_falls_back_to_the_bound(monkeypatch):
    """Where ARPACK cannot resolve a radius (long trials), ``analyze`` reports it as None with
    the weighted-norm bound and a note, and the certificate decides on the bound."""
    import stage_env.lifted as lifted
    from tuning.base import certify

    sim = Simulator(make_task("circle", periods=3))
    exact = analyze(sim.model, "ilc+nlccilc", GAINS, route="dense")

    def fail(ls):
        raise RuntimeError("ARPACK did not converge on rho (test)")

    monkeypatch.setattr(lifted, "_rho_matrix_free", fail)
    monkeypatch.setattr(lifted, "DENSE_MAX_SAMPLES", 0)  # certify's "auto" route: matrix-free
    res = analyze(sim.model, "ilc+nlccilc", GAINS, route="matrix-free", norms="if_stable")
    assert res["rho"] is None and res["rho_upper_gain"] is None
    assert exact["rho"] <= res["rho_bound"] * (1 + 1e-9)
    assert exact["rho_upper_gain"] <= res["rho_upper_gain_bound"] * (1 + 1e-9)
    assert any("weighted norm" in n for n in res["notes"])
    cert = certify(sim.model, "ilc+nlccilc", GAINS)
    assert cert["rho"] is None
    assert cert["certified"] == (res["rho_bound"] < 1 and res["rho_upper_gain_bound"] < 1)
    assert cert["rho_bound"] == res["rho_bound"]


@pytest.mark.parametrize("power", [4, 1])
def test_huge_problems_bound_the_radius_first(monkeypatch, power):
    """Above ``ARPACK_HUGE`` unknowns the radius comes from the weighted-norm bound, without
    Arnoldi, where the bound certifies; Arnoldi still runs where it does not. Both Arnoldi
    routes are taken in turn (on M^4, and on M, where the residual check on M^4 fails: which
    one runs depends on rounding, so on the BLAS kernel)."""
    import stage_env.lifted as lifted

    sim = Simulator(make_task("circle", periods=3))
    exact = analyze(sim.model, "ilc+nlccilc", GAINS, route="dense")
    calls = []
    real = lifted._rho_matrix_free

    def counted(ls, power_asked=lifted.RHO_POWER):  # the real signature: (ls, power)
        calls.append(ls.phi)
        return real(ls, min(power, power_asked))

    monkeypatch.setattr(lifted, "_rho_matrix_free", counted)
    monkeypatch.setattr(lifted, "ARPACK_HUGE", 2 * sim.n - 1)
    res = analyze(sim.model, "ilc+nlccilc", GAINS, route="matrix-free")
    assert calls == [] and res["rho"] is None and res["rho_upper_gain"] is None
    assert exact["rho"] <= res["rho_bound"] < 1.0
    assert exact["rho_upper_gain"] <= res["rho_upper_gain_bound"] < 1.0
    assert any("not computed by Arnoldi" in n for n in res["notes"])
    assert res["norm2"] == pytest.approx(exact["norm2"], rel=1e-6)  # ARPACK_TOL_HUGE
    wild = GAINS.replace(kp=(200.0, 200.0), kd=(0.0, 0.0), q_cutoff_hz=9000.0)
    bad = analyze(sim.model, "ilc+nlccilc", wild, route="matrix-free", norms="if_stable")
    assert calls and bad["rho"] > 1.0  # the bound could not certify: Arnoldi decided


@pytest.mark.parametrize("gains", [GAINS, GAINS_I], ids=["pd", "pid"])
@pytest.mark.parametrize("scheme", ["ilc", "ilc+nlccilc"])
def test_compiled_rmatvec_is_the_transpose(sim, rng, scheme, gains):
    """The compiled M^T v equals the NumPy one to rounding, and <M v, w> = <v, M^T w>."""
    ls = LiftedSystem(sim.model, scheme, gains, 0.4)
    v, w = rng.standard_normal((2, 2 * sim.n))
    np.testing.assert_allclose(ls.rmatvec(w), ls.rmatvec_numpy(w), rtol=1e-13, atol=1e-13)
    assert np.dot(ls.matvec(v), w) == pytest.approx(np.dot(v, ls.rmatvec(w)), rel=1e-12)


def test_lazy_norms_give_the_verdict_and_skip_the_norms_when_it_fails():
    """``norms="if_stable"`` (what certificates use): the same radii, and the norms only for a
    gain set whose radii pass; a diverging set gets neither norm nor the upper-gain radius."""
    sim = Simulator(make_task("circle", periods=3))
    full = analyze(sim.model, "ilc+nlccilc", GAINS, route="matrix-free")
    lazy = analyze(sim.model, "ilc+nlccilc", GAINS, route="matrix-free", norms="if_stable")
    assert full["rho"] < 1.0 and full["rho_upper_gain"] < 1.0
    for k in ("rho", "rho_upper_gain", "norm2", "norm2_robust"):
        assert lazy[k] == full[k], k
    wild = GAINS.replace(kp=(200.0, 200.0), kd=(0.0, 0.0), q_cutoff_hz=9000.0)
    bad = analyze(sim.model, "ilc+nlccilc", wild, route="matrix-free", norms="if_stable")
    assert bad["rho"] > 1.0
    assert bad["rho_upper_gain"] is None and bad["norm2"] is None and bad["norm2_robust"] is None
    from tuning.base import certify

    assert certify(sim.model, "ilc+nlccilc", wild)["certified"] is False


def test_route_selection(monkeypatch):
    """``auto``: dense for short trials, matrix-free for long ones, and between them
    matrix-free with the dense route where ARPACK leaves a radius unresolved."""
    from stage_env import lifted

    small = Simulator(make_task("circle", periods=1))
    mid = Simulator(make_task("circle", periods=3))
    big = Simulator(make_task("circle", freq_hz=10.0, periods=1))
    assert small.n <= lifted.DENSE_ONLY_SAMPLES < mid.n <= DENSE_MAX_SAMPLES < big.n
    assert analyze(small.model, "ilc", GAINS)["route"] == "dense"
    assert analyze(mid.model, "ilc", GAINS)["route"] == "matrix-free"
    assert analyze(big.model, "ilc", GAINS)["route"] == "matrix-free"

    def no_convergence(lsys):
        raise RuntimeError("ARPACK did not converge")

    monkeypatch.setattr(lifted, "_rho_matrix_free", no_convergence)
    res = analyze(mid.model, "ilc+nlccilc", GAINS)
    assert res["route"] == "dense" and "notes" not in res
    assert res["rho"] == pytest.approx(analyze(mid.model, "ilc+nlccilc", GAINS, route="dense")["rho"])


def test_robust_bound_covers_every_n(sim, rng):
    sim3 = Simulator(make_task("circle", periods=2))
    res = analyze(sim3.model, "ilc+nlccilc", GAINS, route="dense")
    assert res["norm2_robust"] >= res["norm2"]
    base = LiftedSystem(sim3.model, "ilc+nlccilc", GAINS)
    A = LiftedSystem(sim3.model, "ilc+nlccilc", GAINS.replace(kp_eps=0.0, kd_eps=0.0)).M_dense()
    B = base.M_dense() - A  # = -Q C L_eps K P at N = I
    for _ in range(5):
        phi = rng.uniform(0, GAINS.alpha, sim3.n)
        nvec = np.concatenate([1 + phi, 1 + phi])
        # M(N) = A + Q N Q^-1 B is not how N enters; build it from the definition instead
        ls = LiftedSystem(sim3.model, "ilc+nlccilc", GAINS)
        Q = ls.Q_dense()
        inner = np.linalg.lstsq(np.kron(np.eye(2), Q), B, rcond=None)[0]
        MN = A + np.kron(np.eye(2), Q) @ (nvec[:, None] * inner)
        assert np.linalg.norm(MN, 2) <= res["norm2_robust"] + 1e-9


def test_freq_bound_is_one_at_dc_for_pd_learning(sim):
    """The process sensitivity vanishes at DC (integral PI), so sup |Q (1 - L P)| >= 1 for PD
    learning; the integral term gives L P -> ki / ki_feedback at DC, and with a small enough
    ki and PD gains the bound is below 1 at every frequency."""
    res = analyze(sim.model, "ilc", GAINS)
    assert min(res["freq_bound"]) >= 1.0 - 1e-9
    pid = GainSet(kp=(0.5, 0.5), kd=(0.0, 0.0), ki=(600.0, 600.0), kp_eps=0.0, kd_eps=0.0,
                  alpha=0.0, delta_um=0.01, q_cutoff_hz=1000.0, q_order=2)
    assert max(analyze(sim.model, "ilc", pid)["freq_bound"]) < 1.0


def test_pi_scheme_has_zero_map(sim):
    """``pi`` learns nothing: ``analyze`` says so (M = 0), and it is so in the loop, where the
    learned input stays zero and, without noise, every trial repeats the PI-only one exactly
    (a map that carried anything from trial to trial would change the next)."""
    from stage_env.simulate import LearningRun, Simulator
    from stage_env.tasks import load_task

    res = analyze(sim.model, "pi", GAINS)
    assert res["rho"] == 0.0 and res["norm2"] == 0.0
    quiet = Simulator(load_task("circle-200hz").with_overrides(noise={"measurement_std_um": 0.0}))
    run = LearningRun(quiet, "pi", [0])
    first = None
    for _ in range(3):
        run.step(GAINS)
        assert not run.u.any()
        first = run.record.position.copy() if first is None else first
        np.testing.assert_array_equal(run.record.position, first)


@pytest.mark.parametrize("padtype", ["even", "odd"])
def test_q_filter_is_scipy_filtfilt_with_exact_adjoint(padtype, rng):
    from stage_env.qfilter import ZeroPhaseLowpass

    q = ZeroPhaseLowpass(800.0, 3, padtype=padtype)
    x = rng.standard_normal((3, 2, 300))
    np.testing.assert_allclose(q.apply(x), signal.filtfilt(q.b, q.a, x, padtype=padtype),
                               atol=1e-12)
    w = rng.standard_normal((3, 2, 300))
    assert np.sum(q.apply(x) * w) == pytest.approx(np.sum(x * q.apply_adjoint(w)), rel=1e-12)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_two_row_recursion_is_lfilter_bit_for_bit(rng, order):
    """``lifted._iir2_loop`` (both rows interleaved; orders 2 and 3 unrolled, others generic)
    is SciPy's lfilter row by row, forward and backward, from ``zi * first sample``."""
    from stage_env.qfilter import iir_rows as _iir2_c

    b = np.stack([signal.butter(order, f, fs=20000.0)[0] for f in (900.0, 2500.0)])
    a = np.stack([signal.butter(order, f, fs=20000.0)[1] for f in (900.0, 2500.0)])
    zi = np.stack([signal.lfilter_zi(b[r], a[r]) for r in range(2)])
    x = rng.standard_normal((2, 400))
    for backward in (False, True):
        out = np.empty_like(x)
        _iir2_c(b, a, zi, x, out, backward)
        for r in range(2):
            row = x[r, ::-1] if backward else x[r]
            ref = signal.lfilter(b[r], a[r], row, zi=zi[r] * row[0])[0]
            np.testing.assert_array_equal(out[r], ref[::-1] if backward else ref)


@pytest.mark.parametrize("gains", [GAINS, GAINS_I], ids=["pd", "pid"])
@pytest.mark.parametrize("phi", [0.0, 0.7])
@pytest.mark.parametrize("scheme", ["ilc", "ilc+ccilc", "ilc+nlccilc"])
def test_compiled_matvec_is_the_numpy_one_bit_for_bit(sim, rng, scheme, phi, gains):
    ls = LiftedSystem(sim.model, scheme, gains, phi)
    assert ls._compiled  # the compiled route is the one in use
    v = rng.standard_normal(2 * sim.n)
    np.testing.assert_array_equal(ls.matvec(v), ls.matvec_numpy(v))


def test_q_adjoint_pass_on_a_long_trial_is_the_lfilter_formula(rng):
    """The compiled adjoint pass equals the SciPy formula bit for bit on 20,000 samples, where
    the zero-input response decays into subnormals (cut off, with nothing lost)."""
    from stage_env.qfilter import ZeroPhaseLowpass

    q = ZeroPhaseLowpass(1000.0, 2)
    w = rng.standard_normal((2, 20000))
    full = signal.lfilter(q.b, q.a, np.zeros(w.shape[-1]), zi=q.zi)[0]
    expected = signal.lfilter(q.b, q.a, w[..., ::-1], axis=-1)[..., ::-1].copy()
    expected[..., 0] += w @ full
    g = q.zero_input_response(w.shape[-1])
    assert 0 < g.shape[0] < w.shape[-1]  # the subnormal tail is cut
    assert abs(g[-1]) >= 1e-250
    assert np.all(np.abs(full[g.shape[0]:]) < 1e-250)
    np.testing.assert_array_equal(q._pass_adjoint(w), expected)


def test_even_padding_keeps_q_nearly_non_expansive():
    from stage_env.qfilter import ZeroPhaseLowpass

    eye = np.eye(500)
    even = np.linalg.norm(ZeroPhaseLowpass(500.0, 2).apply(eye), 2)
    odd = np.linalg.norm(ZeroPhaseLowpass(500.0, 2, padtype="odd").apply(eye), 2)
    assert even < 1.01 < 1.9 < odd


def test_norm2_below_one_gives_monotone_input_error():
    """What the certificate promises: with norm2(M) < 1 the whole-trial input error
    ||u_i - u*|| falls at every iteration (the last period's contour error need not)."""
    task = load_task("circle-200hz").with_overrides(
        truth={"preset": "nominal"}, noise={"measurement_std_um": 0.0}
    )
    gains = default_params(task, "ilc")
    assert analyze(task, "ilc", gains)["norm2"] < 1
    run = LearningRun(Simulator(task), "ilc", [0])
    us = []
    for i in range(3000):
        run.step(gains)
        if i <= 60:
            us.append(run.u[0].copy())
    d = np.array([np.linalg.norm(u - run.u[0]) for u in us[1:]])
    assert d[0] > 2 * d[-1] > 0  # a real transient to begin with
    assert np.all(np.diff(d) < 0)
