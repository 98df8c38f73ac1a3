import json

import numpy as np
import pytest
from conftest import named_gains, named_tables

from stage_env.contour import contour_error, linear_contour_error
from stage_env.trajectory import Circle, Lissajous, SampledPath, Square


def test_circle_points_on_and_off():
    c = Circle(radius_um=5.0, freq_hz=200.0, center_um=(1.0, -2.0))
    pts = np.array([[1 + 5, 1 + 7, 1 + 3, 1.0], [-2.0, -2.0, -2.0, -2.0 + 5.0]])
    ce = contour_error(c, pts)
    np.testing.assert_allclose(ce.eps, [0.0, 2.0, -2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ce.nearest[:, 1], [6.0, -2.0])
    # direction: eps * C = p* - y, unit length; inward normal on a circle
    np.testing.assert_allclose(ce.eps * ce.direction, ce.nearest - pts, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ce.direction, axis=0), 1.0)
    np.testing.assert_allclose(ce.direction[:, 1], [-1.0, 0.0])


def test_square_sides_and_corners():
    s = Square(side_um=10.0, freq_hz=20.0)
    pts = np.array([[6.0, 4.0, 8.0, 0.0, 3.0], [0.0, 0.0, 9.0, -7.0, 4.5]])
    ce = contour_error(s, pts)
    np.testing.assert_allclose(ce.eps, [1.0, -1.0, 5.0, 2.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(ce.nearest[:, 2], [5.0, 5.0])  # outside a corner: the corner
    np.testing.assert_allclose(ce.direction[:, 2], [-0.6, -0.8])  # along p* - y
    np.testing.assert_allclose(ce.nearest[:, 4], [3.0, 5.0])
    np.testing.assert_allclose(ce.eps * ce.direction, ce.nearest - pts, atol=1e-12)


def test_square_reference_geometry():
    s = Square(side_um=10.0, freq_hz=20.0)
    r = s.reference(1)
    assert r.shape == (2, 1001)
    np.testing.assert_allclose(r[:, 0], [5.0, 0.0])
    # constant path speed: every step is perimeter / samples long (corners included)
    step = np.linalg.norm(np.diff(r, axis=1), axis=0)
    corner = np.abs(np.abs(r[0, :-1]) - np.abs(r[1, :-1])) < 0.05
    np.testing.assert_allclose(step[~corner], 40.0 / 1000, rtol=1e-9)
    assert np.allclose(contour_error(s, r).eps, 0.0, atol=1e-12)


def test_polyline_agrees_with_analytic_circle(rng):
    c = Circle(radius_um=5.0, freq_hz=5.0)
    poly = SampledPath(c.reference(1)[:, :-1].T)  # 4000 vertices
    pts = 5.0 * np.stack([np.cos(t := rng.uniform(0, 2 * np.pi, 200)), np.sin(t)])
    pts *= rng.uniform(0.9, 1.1, 200)
    a, b = contour_error(c, pts), contour_error(poly, pts)
    chord = 5.0 * (1 - np.cos(np.pi / 4000))
    np.testing.assert_allclose(b.eps, a.eps, atol=chord * 1.01)
    np.testing.assert_allclose(b.direction, a.direction, atol=1e-3)


def test_lissajous_points_on_path_have_zero_error():
    lj = Lissajous(5.0, 3.0, 100.0, 200.0)
    r = lj.reference(1)
    assert np.abs(contour_error(lj, r).eps).max() < 1e-5


def test_linear_estimate_matches_exact_for_small_errors(rng):
    c = Circle(radius_um=5.0, freq_hz=200.0)
    r = c.reference(1)
    k = c.reference_normal(1)
    y = r + 1e-3 * rng.standard_normal(r.shape)
    exact = contour_error(c, y).eps
    lin = linear_contour_error(k, r - y)
    np.testing.assert_allclose(lin, exact, atol=1e-5)
    # K is the left normal (-sin theta, cos theta) of the tangent angle theta
    theta = np.arctan2(np.gradient(r[1]), np.gradient(r[0]))
    np.testing.assert_allclose(k[:, 1:-1], np.stack([-np.sin(theta), np.cos(theta)])[:, 1:-1],
                               atol=1e-3)


def test_batched_shapes():
    c = Circle()
    pts = np.zeros((3, 2, 7)) + np.array([[6.0], [0.0]])
    ce = contour_error(c, pts)
    assert ce.eps.shape == (3, 7) and ce.direction.shape == (3, 2, 7)
    np.testing.assert_allclose(ce.eps, 1.0)


def test_bad_csv(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="x_um,y_um"):
        SampledPath.from_csv(p)
    with pytest.raises(ValueError, match="does not exist"):
        SampledPath.from_csv(tmp_path / "none.csv")


def test_vector_lane_circle_kernel_equals_the_scalar_kernel_bit_for_bit(rng):
    """The 8-lane circle kernel (used on windows of a trial) against the point-by-point one: the
    same bits in contour error, direction and nearest point, signs of zero included, on
    contiguous and strided points, through NaN, inf and the circle's centre, with a tail of
    n % 8 points."""
    from stage_env.contour import circle_kernel, circle_lanes_kernel

    pts = 5.0 * rng.standard_normal((3, 2, 203)) + np.array([1.0, -2.0])[None, :, None]
    pts[0, 0, 5] = np.nan
    pts[1, :, 17] = (1.0, -2.0)  # the centre: rho = 0
    pts[2, 1, 30] = np.inf
    pts[0, :, 8] = (6.0, -2.0)  # on the circle: zero error
    for points in (pts, pts[:, :, 50:151]):
        outs = []
        for kernel in (circle_lanes_kernel, circle_kernel):
            m = points.shape[2]
            out = (np.empty((3, m)), np.empty((3, 2, m)), np.empty((3, 2, m)))
            kernel(1.0, -2.0, 5.0, points, *out)
            outs.append(out)
        for a, b in zip(*outs, strict=True):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(np.signbit(a), np.signbit(b))


def test_a_path_that_stops_has_finite_normals_and_a_finite_cross_coupled_analysis():
    """A 150/100 Hz Lissajous figure of phase pi/4 stops where both axes turn at the same
    instant (the central difference is 0 there, and the path turns back along a line): the
    reference normal is a unit vector at every sample, the contour direction of points near the
    turn is finite, and the lifted analysis of the cross-coupled law (whose operator carries the
    normal) gives finite radii below 1 with no ARPACK note."""
    from stage_env.lifted import analyze
    from stage_env.tasks import task_from_dict

    path = Lissajous(freq_x_hz=150.0, freq_y_hz=100.0, phase_rad=np.pi / 4)
    k = path.reference_normal(2)
    np.testing.assert_allclose(np.linalg.norm(k, axis=0), 1.0, rtol=1e-12)
    ref = path.reference(2)
    stops = np.flatnonzero(np.linalg.norm(np.roll(ref, -1, 1) - np.roll(ref, 1, 1), axis=0) < 1e-9)
    assert len(stops) >= 2  # the figure does stop
    # there the normal is across the line the path turns back along, not rounding's direction
    step = np.roll(ref, -1, 1)[:, stops] - ref[:, stops]
    cos = np.abs(np.sum(k[:, stops] * step, axis=0)) / np.linalg.norm(step, axis=0)
    assert cos.max() < 1e-6, cos
    near = ref[:, stops] + 1e-3 * k[:, stops]
    ce = contour_error(path, near)
    assert np.all(np.isfinite(ce.direction)) and np.all(np.isfinite(ce.eps))
    # the named circle's tables on the same stage: the analysis, not a design, is the point
    task = task_from_dict({"trajectory": {"kind": "lissajous", "freq_x_hz": 150.0, "freq_y_hz": 100.0,
                                          "phase_rad": np.pi / 4, "periods": 1},
                           "gains": named_gains()})
    a = analyze(task, "ilc+nlccilc")
    assert not a.get("notes"), a.get("notes")
    for key in ("rho", "rho_upper_gain", "norm2", "norm2_robust"):
        assert np.isfinite(a[key]) and a[key] < 1.0, (key, a[key])


def test_a_path_that_stops_is_tuned_by_the_convex_program_with_a_certificate(tmp_path, capfd):
    """The same figure through ``tune --method cvxpy`` of the cross-coupled law: the convex
    program's harmonics and the certificate's lifted analysis see the stopping reference; the
    gains written are certified (finite radii below 1 - margin) and no numerical library
    complains on the console."""
    from stage_env.cli import main

    path = tmp_path / "stops.toml"
    path.write_text('[trajectory]\nkind = "lissajous"\nfreq_x_hz = 150.0\nfreq_y_hz = 100.0\n'
                    f"phase_rad = {np.pi / 4!r}\nperiods = 1\n" + named_tables())
    out = tmp_path / "g.json"
    assert main(["tune", str(path), "--method", "cvxpy", "--scheme", "ilc+nlccilc", "--budget",
                 "403", "--out", str(out)]) == 0
    console = capfd.readouterr()  # at the file descriptors: LAPACK writes past sys.stdout
    assert "LAPACK" not in console.err + console.out and "ARPACK" not in console.err + console.out
    cert = json.loads(out.read_text())["tuning"]["certificate"]
    assert cert["certified"], cert
    for key in ("rho", "rho_upper_gain"):
        assert np.isfinite(cert[key]) and cert[key] <= 0.98, (key, cert[key])


def _polyline_cases():
    """Polylines whose nearest segments are hard to find: a Lissajous figure that stops and
    crosses itself, a sampled path with dwells and a vertex where it turns back on itself
    (overlapping segments: ties in all but rounding), and an irregular polygon with one long edge
    beside many short ones."""
    rng = np.random.default_rng(7)
    blob = np.c_[np.cos(t := np.sort(rng.uniform(0.3, 2 * np.pi, 300))), np.sin(t)]
    return {
        "lissajous": Lissajous(4.0, 3.0, 60.0, 40.0, np.pi / 4, vertices=3000),
        "dwell and turn-back": SampledPath(np.array(
            [[0, 0], [0, 0], [1, 0], [2, 0], [2, 0], [2, 0], [1, 0], [1, 1], [0, 1.0]])),
        "long edge": SampledPath(np.vstack([blob, [[1.0, 0.0]]]) * 3.0),
    }


def test_a_coarse_polyline_is_searched_in_shorter_runs():
    """``trajectory.run_segments``: runs of 8 segments on a dense path, fewer on a coarse one
    (at least ``MIN_RUNS`` runs, so that a run's box is not a large part of the path); the
    brute-force cases below search both."""
    from stage_env.trajectory import MIN_RUNS, RUN_SEGMENTS, run_segments

    assert run_segments(20000) == RUN_SEGMENTS == 8
    assert [run_segments(m) for m in (2048, 2047, 1024, 600, 511, 60, 1)] == [8, 4, 4, 2, 1, 1, 1]
    assert all(-(-m // run_segments(m)) >= MIN_RUNS for m in (300, 700, 1500, 2500))
    assert {p.segments.run for p in _polyline_cases().values()} == {1, 8}


@pytest.mark.parametrize("case", ["lissajous", "dwell and turn-back", "long edge"])
def test_compiled_polyline_nearest_point_equals_the_brute_force_reference(case):
    """The compiled nearest point of a polyline (a grid search, ``contour.polyline_kernel``)
    against ``Polyline.nearest`` (every segment, in NumPy): the same nearest points bit for bit,
    and contour errors and directions to rounding, for points near the path, far off it, on
    its vertices, and not finite."""
    path = _polyline_cases()[case]
    rng = np.random.default_rng(3)
    ref = path.reference(1)
    pts = [ref + s * rng.standard_normal(ref.shape) for s in (0.0, 1e-4, 1e-2, 0.3, 5.0)]
    pts.append(1e6 * rng.standard_normal((2, 50)))
    pts.append(path.segments.vertex.T.copy())  # on the vertices
    pts = np.concatenate(pts, axis=1)
    pts[0, 3], pts[1, 7], pts[0, 11] = np.nan, np.inf, -np.inf
    a, b = contour_error(path, pts, fast=True), contour_error(path, pts, fast=False)
    np.testing.assert_array_equal(a.nearest, b.nearest)
    np.testing.assert_allclose(a.eps, b.eps, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a.direction, b.direction, rtol=0, atol=1e-12)
    finite = np.isfinite(pts).all(axis=0)
    assert np.isfinite(a.eps[finite]).all() and np.isnan(a.eps[~finite]).all()
    # the brute force is the true nearest: no point of any segment is closer
    g = path.segments
    t = np.linspace(0.0, 1.0, 9)
    dense = (g.vertex[:, None, :] + t[None, :, None] * g.step[:, None, :]).reshape(-1, 2)
    near = pts[:, finite][:, :400]
    d_dense = np.min(np.hypot(near[0][:, None] - dense[:, 0], near[1][:, None] - dense[:, 1]), axis=1)
    assert np.all(np.abs(b.eps[finite][:400]) <= d_dense + 1e-12)


def test_a_sampled_path_with_repeated_points_dwells_or_drops_them(tmp_path, capsys):
    """A repeated sample is a dwell: the reference stands still there, the geometry merges it,
    and the path says so in its notes; resampled along arc length a repeated point carries no
    arc length and is dropped (a note says that too); a path of one point does not move."""
    from stage_env.tasks import load_task

    square = np.array([[0, 0], [0, 0], [0, 0], [1, 0], [1, 1], [1, 1], [0, 1.0]])
    dwell = SampledPath(square)
    assert dwell.period_samples == 7 and len(dwell.segments.vertex) == 4
    np.testing.assert_array_equal(dwell.reference(1)[:, :3], 0.0)
    assert "3 repeated sample(s) are dwells" in dwell.notes[0]
    assert not np.isnan(dwell.reference_normal(1)).any()
    arc = SampledPath.resampled(square, 40, along="arc")
    assert "3 repeated point(s)" in arc.notes[0] and "dropped" in arc.notes[0]
    step = np.hypot(*np.diff(arc.reference(1), axis=1))
    np.testing.assert_allclose(step, 0.1, rtol=1e-9)  # constant speed, no dwell
    timed = SampledPath.resampled(square, 70, along="time")
    assert "dwells" in timed.notes[0]
    assert not np.hypot(*np.diff(timed.reference(1)[:, :21], axis=1)).any()  # 3 points of 10 samples
    with pytest.raises(ValueError, match="does not move"):
        SampledPath(np.ones((5, 2)))
    with pytest.raises(ValueError, match="does not move"):
        SampledPath.resampled(np.ones((5, 2)), 40, along="arc")
    (tmp_path / "p.csv").write_text("x_um,y_um\n" + "".join(f"{x},{y}\n" for x, y in 4 * square))
    (tmp_path / "t.toml").write_text('[trajectory]\nkind = "samples"\nfile = "p.csv"\n'
                                     'period_s = 0.01\nresample = "arc"\nperiods = 2\n')
    task = load_task(str(tmp_path / "t.toml"))
    assert task.trajectory.period_samples == 200 and "dropped" in task.trajectory.notes[0]
    from stage_env.cli import main

    code = main(["evaluate", str(tmp_path / "t.toml"), "--scheme", "pi", "--iterations", "1",
                 "--json"])
    assert code == 0
    assert "stage-ilc: note: trajectory: 3 repeated point(s)" in capsys.readouterr().err
