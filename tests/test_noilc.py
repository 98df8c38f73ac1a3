"""Norm-optimal ILC and its cross-coupled form: the matrix-free update against the dense lifted
solution, monotone decrease on the nominal model, the cross-coupled form without the contour
weight, bad weights."""

import numpy as np
import pytest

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
