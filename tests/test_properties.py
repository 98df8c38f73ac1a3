"""Property-based tests (Hypothesis: drawn examples, shrunk to the smallest failing one, the
strategies' edges drawn first): the action map, the contour error on drawn paths and points,
inputs that either load or are refused with one ``ValueError`` line, and the lifted map's
linearity and adjoint. Derandomised, so that CI draws the same examples on every run."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from stage_env.contour import contour_error
from stage_env.gains import GainSet, NormOptimalWeights
from stage_env.params import action_dim, params_to_action, search_to_params, snap_to_actions
from stage_env.tasks import task_from_dict
from stage_env.trajectory import Circle, Polyline, Square

PROPERTY = settings(max_examples=120, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])
PD_SCHEMES = ("ilc", "ilc+ccilc", "ilc+nlccilc")


@st.composite
def scheme_and_action(draw):
    scheme = draw(st.sampled_from(PD_SCHEMES))
    edge = st.sampled_from([-1.0, 1.0])
    a = draw(arrays(np.float64, action_dim(scheme),
                    elements=st.one_of(edge, st.floats(-1.0, 1.0, allow_subnormal=False))))
    return scheme, a


@PROPERTY
@given(sa=scheme_and_action(), kp_fb=st.floats(0.2, 5.0), ki_fb=st.floats(500.0, 30000.0))
def test_the_action_map_round_trips_for_any_feedback(sa, kp_fb, ki_fb):
    """For any feedback gains (the PD gains are multiples of its kp, ki of its ki) and any
    action of the box, its corners and faces included: the gains of the action map back to the
    action (to float32 rounding of the gain components), and snapping a gain set to the float32
    action grid is idempotent and moves it by at most float32 rounding, so an agent playing
    ``params_to_action(p)`` applies the snapped set exactly."""
    scheme, a = sa
    g = search_to_params(a, scheme, ki_fb, 20000.0, 4, kp_fb)
    back = params_to_action(g, scheme, ki_fb, kp_fb)
    np.testing.assert_allclose(back, a, atol=1e-6)
    snapped = snap_to_actions(g, scheme, ki_fb, 20000.0, kp_fb)
    assert snap_to_actions(snapped, scheme, ki_fb, 20000.0, kp_fb) == snapped
    a32 = params_to_action(snapped, scheme, ki_fb, kp_fb).astype(np.float32)
    assert search_to_params(a32.astype(float), scheme, ki_fb, 20000.0, 4, kp_fb) == snapped
    # float32 rounding of the action: 3e-7 of each gain plus its scale's knee (log1p scales)
    knees = [0.01 * kp_fb] * 4 + [0.005 * ki_fb] * 2 + [0.0]
    got = np.array([*snapped.kp, *snapped.kd, *snapped.ki, snapped.q_cutoff_hz])
    want = np.array([*g.kp, *g.kd, *g.ki, g.q_cutoff_hz])
    assert (np.abs(got - want) <= 3e-7 * (want + np.array(knees))).all(), (got, want)


# --- the contour error on drawn paths ----------------------------------------------------------
coord = st.floats(-20.0, 20.0, allow_subnormal=False)
points = arrays(np.float64, (2, 6), elements=coord)


def _segments_nearest(vertices, p):
    """The nearest point of a closed polygon to ``p`` and its distance, by every segment (plain
    NumPy); the distance 0 where two distinct points tie."""
    a = vertices
    b = np.roll(vertices, -1, axis=0)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(axis=1) / (ab * ab).sum(axis=1), 0.0, 1.0)
    q = a + t[:, None] * ab
    d = np.hypot(*(q - p).T)
    i = np.argmin(d)
    # a tie, two distinct nearest points (a point on the medial axis): no single answer, skipped
    tie = np.any((np.abs(d - d[i]) < 1e-7) & (np.hypot(*(q - q[i]).T) > 1e-6))
    return q[i], 0.0 if tie else d[i]


def _inside(vertices, p):
    """Ray casting: whether ``p`` lies inside the polygon."""
    x, y = p
    inside = False
    for (x1, y1), (x2, y2) in zip(vertices, np.roll(vertices, -1, axis=0), strict=True):
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def _check(path, pts, nearest_of, inside_of):
    ce = contour_error(path, pts[None])
    for i in range(pts.shape[1]):
        p = pts[:, i]
        q, dist = nearest_of(p)
        if dist < 1e-9:
            continue  # on the path (the sign is the tie's), or no single nearest point
        np.testing.assert_allclose(ce.eps[0, i] * ce.direction[0, :, i], q - p, atol=1e-9)
        assert abs(ce.eps[0, i]) == pytest.approx(dist, rel=1e-9, abs=1e-9)
        assert (ce.eps[0, i] > 0) == (not inside_of(p)), (p, ce.eps[0, i])  # positive outside


@PROPERTY
@given(r=st.floats(0.5, 10.0), cx=coord, cy=coord, pts=points)
def test_the_circle_contour_error_is_the_signed_distance(r, cx, cy, pts):
    c = np.array([cx, cy])
    pts = pts.copy()
    pts[:, 0] = c  # the centre: every point of the circle is nearest (eps = -r there)
    path = Circle(radius_um=r, center_um=(cx, cy))
    ce = contour_error(path, pts[None])
    assert ce.eps[0, 0] == pytest.approx(-r)

    def nearest(p):
        d = np.linalg.norm(p - c)
        if d < 1e-9:  # the centre again: checked above
            return None, 0.0
        return c + r * (p - c) / d, abs(d - r)

    _check(path, pts[:, 1:], nearest, lambda p: np.linalg.norm(p - c) < r)


@PROPERTY
@given(side=st.floats(1.0, 20.0), cx=coord, cy=coord, pts=points)
def test_the_square_contour_error_is_the_signed_distance(side, cx, cy, pts):
    h = side / 2
    v = np.array([[cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h], [cx - h, cy - h]])
    path = Square(side_um=side, center_um=(cx, cy))
    _check(path, pts, lambda p: _segments_nearest(v, p), lambda p: _inside(v, p))


@st.composite
def star_polygon(draw):
    """A closed counter-clockwise polygon, star-shaped about its centre: 5-12 vertices at
    increasing angles and drawn radii."""
    n = draw(st.integers(5, 12))
    gaps = np.array(draw(st.lists(st.floats(0.2, 1.0), min_size=n, max_size=n)))
    ang = np.cumsum(gaps) / gaps.sum() * 2 * np.pi
    rad = np.array(draw(st.lists(st.floats(2.0, 8.0), min_size=n, max_size=n)))
    return np.c_[rad * np.cos(ang), rad * np.sin(ang)]


@PROPERTY
@given(v=star_polygon(), pts=points)
def test_the_polyline_contour_error_is_the_signed_distance(v, pts):
    """A drawn polygon, through the compiled grid search: the vector to the nearest point of
    its segments (brute force), its length, and the sign (positive outside, by ray casting)."""
    _check(Polyline(v), pts / 2, lambda p: _segments_nearest(v, p), lambda p: _inside(v, p))


# --- inputs that load or are refused with one line ------------------------------------------------
json_value = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=5),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=4), kids, max_size=2),
    max_leaves=6)
GAIN_KEYS = ("kp", "kd", "ki", "kp_eps", "kd_eps", "alpha", "delta_um", "q_cutoff_hz", "q_order")
GOOD = {"kp": [4.0, 4.0], "kd": [16.0, 16.0], "ki": [0.0, 0.0], "kp_eps": 1.0, "kd_eps": 1.0,
        "alpha": 0.5, "delta_um": 0.01, "q_cutoff_hz": 800.0, "q_order": 4}


def _one_line_refusal(exc: ValueError) -> None:
    text = str(exc)
    assert text and "\n" not in text, repr(text)


@PROPERTY
@given(changes=st.dictionaries(st.sampled_from(GAIN_KEYS + ("other",)), json_value, max_size=3),
       drop=st.sets(st.sampled_from(GAIN_KEYS), max_size=2))
def test_a_gain_set_json_loads_or_is_refused_with_one_line(changes, drop):
    """A gain set's JSON with keys changed to any JSON value, or dropped: it loads (and then
    round trips through its JSON) or raises one ``ValueError`` line; nothing else escapes."""
    doc = {k: v for k, v in {**GOOD, **changes}.items() if k not in drop}
    text = json.dumps(doc)  # NaN and Infinity as Python's json writes them
    try:
        g = GainSet.from_json(text)
    except ValueError as exc:
        _one_line_refusal(exc)
        return
    assert all(math.isfinite(x) and x >= 0 for x in (*g.kp, *g.kd, *g.ki, g.alpha, g.delta_um))
    assert GainSet.from_json(g.to_json()) == g


@PROPERTY
@given(changes=st.dictionaries(st.sampled_from(("w_du", "w_c", "q_cutoff_hz", "q_order", "x")), json_value,
                               max_size=3))
def test_norm_optimal_weights_load_or_are_refused_with_one_line(changes):
    try:
        w = NormOptimalWeights.from_json(json.dumps(changes))
    except ValueError as exc:
        _one_line_refusal(exc)
        return
    assert NormOptimalWeights.from_json(w.to_json()) == w


TASK_KEYS = {
    "trajectory": ("kind", "radius_um", "freq_hz", "periods", "side_um", "measure_periods",
                   "center_um", "freq_x_hz", "phase_rad"),
    "truth": ("preset", "gain_scale_x", "coupling", "flexible_mode_hz", "hysteresis",
              "voltage_limit_v", "pole_scale_y"),
    "noise": ("measurement_std_um", "disturbance_std_v"),
    "feedback": ("kp", "ki", "form", "fs_hz"),
    "score": ("iteration", "horizon", "tracking_weight"),
}
section_change = st.sampled_from(sorted(TASK_KEYS)).flatmap(
    lambda sec: st.tuples(st.just(sec), st.sampled_from(TASK_KEYS[sec] + ("bogus",)), json_value))


@PROPERTY
@given(changes=st.lists(section_change, min_size=1, max_size=3))
def test_a_task_spec_loads_or_is_refused_with_one_line(changes):
    """A task spec (as TOML parses it) with keys of its sections set to any JSON value: it
    builds or raises one ``ValueError`` line."""
    spec = {"trajectory": {"kind": "circle", "radius_um": 5.0, "freq_hz": 200.0, "periods": 3}}
    for sec, key, value in changes:
        spec.setdefault(sec, {})[key] = value
    try:
        task_from_dict(spec)
    except ValueError as exc:
        _one_line_refusal(exc)


# --- the lifted map ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lifted_short():
    from stage_env.model import Model

    task = task_from_dict({"trajectory": {"kind": "circle", "radius_um": 5.0, "freq_hz": 500.0,
                                          "periods": 4}, "truth": {"preset": "nominal"}})
    return Model.of(task)


gain = st.floats(0.0, 20.0, allow_subnormal=False)


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(scheme=st.sampled_from(PD_SCHEMES), kp=gain, kd=gain, ki=st.floats(0.0, 3000.0), kpe=gain,
       kde=gain, cutoff=st.floats(300.0, 5000.0), order=st.integers(1, 4), seed=st.integers(0, 2**16))
def test_the_lifted_map_is_linear_with_its_adjoint(lifted_short, scheme, kp, kd, ki, kpe, kde, cutoff,
                                                   order, seed):
    """For drawn gains: ``M (a v + b w) = a M v + b M w`` and ``<M v, w> = <v, M^T w>`` (the
    matrix-free map and its transpose, compiled and as NumPy), to 1e-11 of the map's outputs.
    Q orders 1-4, the design rule's: Q runs as one direct-form filter of its whole order, which
    loses digits at high orders and low cutoffs (order 8 at 300 Hz: linear to 2e-7 only)."""
    from stage_env.lifted import LiftedSystem

    g = GainSet(kp=(kp, kp), kd=(kd, kd), ki=(ki, ki), kp_eps=kpe, kd_eps=kde, alpha=0.0,
                delta_um=0.01, q_cutoff_hz=cutoff, q_order=order)
    ls = LiftedSystem(lifted_short, scheme, g)
    rng = np.random.default_rng(seed)
    v, w = rng.standard_normal((2, 2 * lifted_short.n))
    a, b = rng.uniform(-2, 2, 2)
    mv, mw = ls.matvec(v), ls.matvec(w)
    scale = np.abs(mv).max() + np.abs(mw).max() + 1e-300
    np.testing.assert_allclose(ls.matvec(a * v + b * w), a * mv + b * mw, rtol=0, atol=1e-11 * scale)
    np.testing.assert_allclose(ls.matvec_numpy(v), mv, rtol=0, atol=1e-11 * scale)
    lhs, rhs = np.dot(mv, w), np.dot(v, ls.rmatvec(w))
    assert lhs == pytest.approx(rhs, rel=1e-10, abs=1e-10 * scale * np.linalg.norm(w))
