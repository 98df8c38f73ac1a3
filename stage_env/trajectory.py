"""Closed reference paths: reference samples and the geometry contour errors need.

Every path is periodic and traversed counter-clockwise where it has an inside. The reference of a
trial of ``periods`` periods has ``periods * period_samples + 1`` samples, k = 0 ... N (the stage
starts at rest at sample 0; the input has N samples, the lifted output is samples 1 ... N).

A period need not be a whole number of samples (a 150 Hz circle at 20 kHz: 133.33): the
reference follows the path's exact frequency, and ``period_samples``, the length of a period in
the trial and of the measurement window, is the period rounded to whole samples (``period_exact``
holds the exact value); the trial repeats exactly from trial to trial either way. Only a period
shorter than 4 samples, or a Lissajous figure whose frequencies have no common period of at most
``MAX_PERIOD_S``, is refused.

Each path gives:

- ``reference(periods)``: positions ``(2, N + 1)`` in um;
- ``nearest(points)``: the nearest point on the whole path to each point ``(2, n)`` and the unit
  left normal of the direction of travel there (for a vertex of a polyline: of the mean tangent).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from math import gcd
from pathlib import Path

import numpy as np

from .plant import FS_HZ
from .records import Segments

#: the longest common period of a Lissajous figure's two frequencies [s]
MAX_PERIOD_S = 10.0


def _samples_per_period(freq_hz: float, fs_hz: float, what: str) -> float:
    """The exact samples per period ``fs / f`` (may be fractional), at least 4."""
    if isinstance(freq_hz, bool) or not isinstance(freq_hz, int | float) or not np.isfinite(freq_hz) \
            or freq_hz <= 0:
        raise ValueError(f"{what} must be finite and > 0 Hz, got {freq_hz!r}")
    n = fs_hz / freq_hz
    if n < 4 - 1e-9:
        raise ValueError(f"{what} = {freq_hz:g} Hz gives {n:.3g} samples per period at the sample "
                         f"rate {fs_hz:g} Hz; a period needs at least 4")
    return float(n)


def _whole(n: float) -> int:
    """A period's length in whole samples (the nearest; an exact one stays exact)."""
    return int(round(n))


def common_frequency_hz(fx_hz: float, fy_hz: float) -> float:
    """The largest frequency both ``fx_hz`` and ``fy_hz`` are whole multiples of (their common
    period's inverse), taking each as the nearest fraction with a denominator of at most 1000;
    raises when that common period exceeds ``MAX_PERIOD_S``."""
    a = Fraction(fx_hz).limit_denominator(1000)
    b = Fraction(fy_hz).limit_denominator(1000)
    g = Fraction(gcd(a.numerator * b.denominator, b.numerator * a.denominator),
                 a.denominator * b.denominator)
    if g == 0 or 1 / g > MAX_PERIOD_S:
        raise ValueError(f"trajectory.freq_x_hz = {fx_hz:g} Hz and freq_y_hz = {fy_hz:g} Hz have "
                         f"no common period of at most {MAX_PERIOD_S:g} s")
    return float(g)


def read_xy_csv(path: str | Path) -> np.ndarray:
    """The rows ``(n, 2)`` [um] of a CSV file with the header ``x_um,y_um`` (a sampled path, a
    measured trial); raises ``ValueError`` with one line for another header, text, a third
    column, NaN or infinite values."""
    path = Path(path)
    with path.open() as fh:
        header = fh.readline().strip().replace(" ", "")
        if header != "x_um,y_um":
            raise ValueError(f"{path}: first line must be 'x_um,y_um', got {header!r}")
        try:
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{path}: not numeric CSV ({exc})") from None
    if data.size and data.shape[1] != 2:
        raise ValueError(f"{path}: expected 2 columns, got {data.shape[1]}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: NaN or infinite values")
    return data.reshape(-1, 2)


class Trajectory:
    """Base class of closed reference paths (positions in um)."""

    fs_hz: float = FS_HZ
    #: what was done to the path's data on the way in (a line each; the commands print them)
    notes: tuple[str, ...] = ()

    @property
    def period_exact(self) -> float:  # pragma: no cover - abstract
        """Samples per period, exactly (may be fractional)."""
        raise NotImplementedError

    @property
    def period_samples(self) -> int:
        """Samples per period in the trial and the measurement window: ``period_exact``
        rounded."""
        return _whole(self.period_exact)

    def positions(self, k: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        """Reference position ``(2, len(k))`` at sample indices ``k``."""
        raise NotImplementedError

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        """Nearest point on the path ``(2, n)`` and the unit left normal there ``(2, n)``."""
        raise NotImplementedError

    @property
    def start_um(self) -> np.ndarray:
        return self.positions(np.array([0]))[:, 0]

    def reference(self, periods: int) -> np.ndarray:
        """Reference ``(2, periods * period_samples + 1)`` in um, C-contiguous (every path's
        reference has the same layout: the compiled kernels that read it are built once)."""
        if int(periods) != periods or periods < 1:
            raise ValueError(f"periods must be a whole number >= 1, got {periods!r}")
        return np.ascontiguousarray(self.positions(np.arange(int(periods) * self.period_samples + 1)))

    def reference_normal(self, periods: int) -> np.ndarray:
        """Unit left normal of the reference at each sample ``(2, N + 1)`` (Koren's K_x, K_y).

        The tangent is the central difference of the periodic reference, so on a circle it is
        exact and at a square's corner it is the bisector. Where the reference stops (a
        Lissajous figure whose axes turn at the same instant: the central difference is 0), the
        one-sided difference forward, else backward, gives the line the path turns back along;
        at a dwell (no motion on either side) the normal of the last sample that moves.
        """
        k = np.arange(int(periods) * self.period_samples + 1)
        here = self.positions(k)
        t = self.positions(k + 1) - self.positions(k - 1)
        for other in (self.positions(k + 1) - here, here - self.positions(k - 1)):
            still = _still(t)
            t[:, still] = other[:, still]
        still = _still(t)
        if still.all():
            raise ValueError("the path does not move")
        if still.any():  # a dwell: the last moving sample's direction (cyclically)
            moving = np.flatnonzero(~still)
            last = np.searchsorted(moving, np.arange(t.shape[1]), side="right") - 1
            t = t[:, moving[last]]  # index -1 (before the first move) wraps to the last one
        t = t / np.linalg.norm(t, axis=0, keepdims=True)
        return np.stack([-t[1], t[0]])


def _still(t: np.ndarray) -> np.ndarray:
    """Samples whose difference vectors ``t (2, n)`` are zero to rounding (relative to the
    largest)."""
    size = np.linalg.norm(t, axis=0)
    return size <= 1e-12 * max(float(size.max()), 1e-300)


@dataclass(frozen=True)
class Circle(Trajectory):
    """Circle ``c + r (cos 2 pi f t, sin 2 pi f t)``, counter-clockwise from angle 0."""

    radius_um: float = 5.0
    freq_hz: float = 200.0
    center_um: tuple[float, float] = (0.0, 0.0)
    fs_hz: float = FS_HZ

    def __post_init__(self) -> None:
        if not np.isfinite(self.radius_um) or self.radius_um <= 0:
            raise ValueError(f"trajectory.radius_um must be > 0, got {self.radius_um!r}")
        _samples_per_period(self.freq_hz, self.fs_hz, "trajectory.freq_hz")

    @property
    def period_exact(self) -> float:
        return _samples_per_period(self.freq_hz, self.fs_hz, "trajectory.freq_hz")

    def positions(self, k: np.ndarray) -> np.ndarray:
        ph = 2 * np.pi * np.asarray(k) / self.period_exact
        c = np.asarray(self.center_um, dtype=float)[:, None]
        return c + self.radius_um * np.stack([np.cos(ph), np.sin(ph)])

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = np.asarray(self.center_um, dtype=float)[:, None]
        d = points - c
        rho = np.hypot(d[0], d[1])
        if rho.all():
            radial = d / rho
        else:
            radial = np.where(rho > 0, d / np.where(rho > 0, rho, 1.0), np.array([[1.0], [0.0]]))
        return c + self.radius_um * radial, -radial


@dataclass(frozen=True)
class Square(Trajectory):
    """Square of side ``side_um`` centred at ``center_um``, counter-clockwise at constant path
    speed (one perimeter per period), starting at the midpoint of the right side."""

    side_um: float = 10.0
    freq_hz: float = 20.0
    center_um: tuple[float, float] = (0.0, 0.0)
    fs_hz: float = FS_HZ

    def __post_init__(self) -> None:
        if not np.isfinite(self.side_um) or self.side_um <= 0:
            raise ValueError(f"trajectory.side_um must be > 0, got {self.side_um!r}")
        _samples_per_period(self.freq_hz, self.fs_hz, "trajectory.freq_hz")

    @property
    def period_exact(self) -> float:
        return _samples_per_period(self.freq_hz, self.fs_hz, "trajectory.freq_hz")

    def positions(self, k: np.ndarray) -> np.ndarray:
        h = self.side_um / 2
        corners = np.array([[h, -h], [h, h], [-h, h], [-h, -h], [h, -h]])
        s = (np.asarray(k) / self.period_exact + 0.125) % 1.0 * 4.0
        i = np.minimum(np.floor(s).astype(int), 3)
        fr = (s - i)[:, None]
        p = corners[i] + (corners[i + 1] - corners[i]) * fr
        return p.T + np.asarray(self.center_um, dtype=float)[:, None]

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = self.side_um / 2
        c = np.asarray(self.center_um, dtype=float)[:, None]
        d = points - c
        ax, ay = np.abs(d[0]), np.abs(d[1])
        outside = (ax > h) | (ay > h)
        # Outside: clamp to the box. Inside: project onto the nearest side.
        clamp = np.clip(d, -h, h)
        to_x_side = (h - ax) <= (h - ay)
        sx = np.where(d[0] >= 0, 1.0, -1.0)
        sy = np.where(d[1] >= 0, 1.0, -1.0)
        inside = np.where(to_x_side, np.stack([sx * h, d[1]]), np.stack([d[0], sy * h]))
        p = np.where(outside, clamp, inside)
        # Inward normal of the side the point lies on (a corner: the diagonal bisector).
        on_x = np.isclose(np.abs(p[0]), h)
        on_y = np.isclose(np.abs(p[1]), h)
        n = np.stack([np.where(on_x, -np.sign(p[0]), 0.0), np.where(on_y, -np.sign(p[1]), 0.0)])
        n /= np.linalg.norm(n, axis=0, keepdims=True)
        return p + c, n


#: A polyline's segments are searched in runs of ``RUN_SEGMENTS`` consecutive ones, each with
#: its box (a box is tested at the cost of about one segment); a grid cell is ``CELL_RUNS``
#: median run boxes wide (a point near the path looks at one cell, or at the 8 around it when
#: it is near the cell's edge), and at least the path's box over ``GRID_CELLS`` (a point further
#: off the path than ``contour.RINGS`` cells tests the boxes of groups of ``GROUP_RUNS`` runs).
RUN_SEGMENTS = 8
#: the fewest runs a polyline is cut into (``run_segments``): a coarse path (a sampled path of
#: 60-120 points) in runs of 8 has boxes an eighth of the path wide, and its grid of cells 4
#: boxes wide one or four cells, so a point near it tested most of its segments
MIN_RUNS = 256
#: runs per group: a point far from the path tests the groups' boxes, then the runs of the
#: groups near enough (a Lissajous figure of 20,000 segments: 157 groups)
GROUP_RUNS = 16
CELL_RUNS = 4.0
GRID_CELLS = 256


def run_segments(m: int) -> int:
    """The segments per run of a polyline of ``m`` segments: ``RUN_SEGMENTS``, halved until
    the polyline has at least ``MIN_RUNS`` runs or a run is one segment."""
    per = RUN_SEGMENTS
    while per > 1 and m < MIN_RUNS * per:
        per //= 2
    return per


def polyline_segments(vertices_um: np.ndarray) -> Segments:
    """The ``records.Segments`` of the closed polyline through ``vertices_um (m, 2)`` (distinct
    consecutive vertices): its runs of segments and their grid."""
    a = np.ascontiguousarray(vertices_um, dtype=float)
    s = np.roll(a, -1, axis=0) - a
    ss = s[:, 0] * s[:, 0] + s[:, 1] * s[:, 1]
    t = s / np.sqrt(ss)[:, None]
    m = len(a)
    per = run_segments(m)
    runs = -(-m // per)
    ends = np.vstack([a, a + s])
    idx = np.minimum(np.arange(runs * per), m - 1)  # the last run: its last segment again
    lo = np.minimum(a, a + s)[idx].reshape(runs, per, 2).min(axis=1)
    hi = np.maximum(a, a + s)[idx].reshape(runs, per, 2).max(axis=1)
    x0, y0 = ends.min(axis=0)
    extent = ends.max(axis=0) - (x0, y0)
    cell = max(CELL_RUNS * float(np.median((hi - lo).max(axis=1))), float(extent.max()) / GRID_CELLS)
    nx, ny = (int(e // cell) + 1 for e in extent)
    first = np.clip(np.floor((lo - (x0, y0)) / cell).astype(np.int64), 0, (nx - 1, ny - 1))
    last = np.clip(np.floor((hi - (x0, y0)) / cell).astype(np.int64), first, (nx - 1, ny - 1))
    wide = last - first + 1
    count = wide[:, 0] * wide[:, 1]
    run = np.repeat(np.arange(runs), count)
    local = np.arange(len(run)) - np.repeat(np.cumsum(count) - count, count)
    cells = (first[run, 1] + local // wide[run, 0]) * nx + first[run, 0] + local % wide[run, 0]
    order = np.argsort(cells, kind="stable")  # ascending runs within a cell
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    np.cumsum(np.bincount(cells, minlength=nx * ny), out=start[1:])
    groups = -(-runs // GROUP_RUNS)
    gidx = np.minimum(np.arange(groups * GROUP_RUNS), runs - 1)
    glo = lo[gidx].reshape(groups, GROUP_RUNS, 2).min(axis=1)
    ghi = hi[gidx].reshape(groups, GROUP_RUNS, 2).max(axis=1)
    return Segments(a, np.ascontiguousarray(s), 1.0 / ss, np.ascontiguousarray(t), per,
                    np.ascontiguousarray(np.hstack([lo, hi])), GROUP_RUNS,
                    np.ascontiguousarray(np.hstack([glo, ghi])), float(x0), float(y0), float(cell),
                    nx, ny, start, run[order].astype(np.int64))


class Polyline(Trajectory):
    """A closed polyline path and the exact nearest point on its segments.

    A vertex equal to the one before it (a dwell of a sampled path) carries no geometry and is
    merged with it; at least 2 distinct vertices remain (a path that does not move is refused).
    The nearest point is the nearest of all segments' nearest points (ties: the first segment);
    its normal is the segment's, or at a vertex that of the mean of the two tangents (where the
    path turns back on itself: the segment's own). ``nearest`` is the NumPy reference, by brute
    force over every segment; ``contour.polyline_kernel`` finds the same segment through the
    grid of ``segments``' runs (``records.Segments``).
    """

    def __init__(self, vertices_um: np.ndarray) -> None:
        v = np.asarray(vertices_um, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise ValueError("a path needs at least 3 finite (x_um, y_um) vertices")
        v = v[np.any(v != np.roll(v, 1, axis=0), axis=1)]  # a repeat of the vertex before: merged
        if len(v) < 2:
            raise ValueError("the path does not move (all its points are the same)")
        self.segments = polyline_segments(v)

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self.segments
        pts = np.asarray(points, dtype=float)
        n, m = pts.shape[1], len(g.vertex)
        with np.errstate(invalid="ignore"):  # a point that is not finite: NaN, below
            return self._nearest(g, pts, n, m)

    @staticmethod
    def _nearest(g: Segments, pts: np.ndarray, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        ax, ay, sx, sy = g.vertex[:, 0], g.vertex[:, 1], g.step[:, 0], g.step[:, 1]
        seg_i = np.empty(n, dtype=np.int64)
        chunk = max(1, (1 << 21) // m)
        for lo in range(0, n, chunk):
            px, py = pts[0, lo:lo + chunk, None], pts[1, lo:lo + chunk, None]
            t = np.clip(((px - ax) * sx + (py - ay) * sy) * g.inv_len2, 0.0, 1.0)
            dx, dy = px - (ax + t * sx), py - (ay + t * sy)
            seg_i[lo:lo + chunk] = np.argmin(dx * dx + dy * dy, axis=1)
        px, py = pts
        t = np.clip(((px - ax[seg_i]) * sx[seg_i] + (py - ay[seg_i]) * sy[seg_i]) * g.inv_len2[seg_i],
                    0.0, 1.0)
        p = np.stack([ax[seg_i] + t * sx[seg_i], ay[seg_i] + t * sy[seg_i]])
        tang = g.tangent[seg_i].copy()
        at_start, at_end = t <= 0.0, t >= 1.0
        tang[at_start] += g.tangent[(seg_i[at_start] - 1) % m]
        tang[at_end] += g.tangent[(seg_i[at_end] + 1) % m]
        size = np.sqrt(tang[:, 0] * tang[:, 0] + tang[:, 1] * tang[:, 1])
        back = size < 1e-9  # the two tangents cancel: the segment's own
        tang[back] = g.tangent[seg_i[back]]
        size[back] = 1.0
        tang /= size[:, None]
        normal = np.stack([-tang[:, 1], tang[:, 0]])
        lost = ~(np.isfinite(px) & np.isfinite(py))
        p[:, lost] = np.nan
        normal[:, lost] = np.nan
        return p, normal


class Lissajous(Polyline):
    """Lissajous path ``c + (ax sin(2 pi fx t + phase), ay sin(2 pi fy t))``.

    Geometry is a dense polyline (``vertices`` per period, default 20000: chord error below
    1e-6 um for the amplitudes used here).
    """

    def __init__(
        self,
        amp_x_um: float = 5.0,
        amp_y_um: float = 5.0,
        freq_x_hz: float = 100.0,
        freq_y_hz: float = 200.0,
        phase_rad: float = np.pi / 2,
        center_um: tuple[float, float] = (0.0, 0.0),
        vertices: int = 20000,
        fs_hz: float = FS_HZ,
    ) -> None:
        self.fs_hz = float(fs_hz)
        for name, v in (("amp_x_um", amp_x_um), ("amp_y_um", amp_y_um)):
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"trajectory.{name} must be > 0, got {v!r}")
        _samples_per_period(freq_x_hz, self.fs_hz, "trajectory.freq_x_hz")
        _samples_per_period(freq_y_hz, self.fs_hz, "trajectory.freq_y_hz")
        if not np.isfinite(phase_rad):
            raise ValueError(f"trajectory.phase_rad must be finite, got {phase_rad!r}")
        self.amp_x_um, self.amp_y_um = float(amp_x_um), float(amp_y_um)
        self.freq_x_hz, self.freq_y_hz = float(freq_x_hz), float(freq_y_hz)
        self.phase_rad = float(phase_rad)
        self.center_um = tuple(float(c) for c in center_um)
        # the common period: a whole number of periods of each axis
        self._n = self.fs_hz / common_frequency_hz(self.freq_x_hz, self.freq_y_hz)
        dense_k = np.arange(vertices) * (self._n / vertices)
        super().__init__(self.positions(dense_k).T)

    @property
    def period_exact(self) -> float:
        return self._n

    def positions(self, k: np.ndarray) -> np.ndarray:
        t = np.asarray(k, dtype=float) / self.fs_hz
        c = np.asarray(self.center_um)[:, None]
        return c + np.stack(
            [
                self.amp_x_um * np.sin(2 * np.pi * self.freq_x_hz * t + self.phase_rad),
                self.amp_y_um * np.sin(2 * np.pi * self.freq_y_hz * t),
            ]
        )


class SampledPath(Polyline):
    """An arbitrary closed path given as one period of samples at the sample rate.

    Parameters
    ----------
    samples_um : array, shape (n, 2)
        ``(x_um, y_um)`` per sample; the path closes from the last sample to the first.
    """

    def __init__(self, samples_um: np.ndarray, fs_hz: float = FS_HZ) -> None:
        super().__init__(samples_um)
        self._samples = np.asarray(samples_um, dtype=float)
        self.fs_hz = float(fs_hz)
        repeats = int(np.all(self._samples == np.roll(self._samples, 1, axis=0), axis=1).sum())
        if repeats:
            self.notes = (f"trajectory: {repeats} repeated sample(s) are dwells: the path stands "
                          "still there",)

    @classmethod
    def resampled(cls, points_um: np.ndarray, samples: int, along: str = "time",
                  fs_hz: float = FS_HZ) -> SampledPath:
        """The closed path through ``points_um`` ``(n, 2)`` (one period, the last point joined
        to the first) at ``samples`` samples a period, linearly interpolated: ``along="time"``
        takes the points as equally spaced in time (a point repeated is a dwell), ``"arc"`` runs
        the path at constant speed (equal arc length between samples; a point repeated carries no
        arc length and is dropped). What was done with repeated points is in ``notes``."""
        pts = np.asarray(points_um, dtype=float)
        if along not in ("time", "arc"):
            raise ValueError(f"trajectory.resample must be 'time' or 'arc', got {along!r}")
        if samples < 4:
            raise ValueError(f"a period of {samples} samples is too short; it needs at least 4")
        repeats = np.all(pts == np.roll(pts, 1, axis=0), axis=1)  # a point equal to the one before
        notes: tuple[str, ...] = ()
        if along == "arc" and repeats.any():
            pts = pts[~repeats]
            notes = (f"trajectory: {int(repeats.sum())} repeated point(s) carry no arc length and "
                     "were dropped (resample = 'arc'; 'time' would keep them as dwells)",)
        elif repeats.any():
            notes = (f"trajectory: {int(repeats.sum())} repeated point(s) are dwells: the path "
                     "stands still there (resample = 'time')",)
        if len(pts) < 2 or not np.any(pts != pts[0]):
            raise ValueError("the path does not move (all its points are the same)")
        closed = np.vstack([pts, pts[:1]])
        if along == "time":
            knots = np.arange(len(closed)) / len(pts)
        else:
            seg = np.hypot(*np.diff(closed, axis=0).T)
            knots = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
        t = np.arange(samples) / samples
        path = cls(np.stack([np.interp(t, knots, closed[:, a]) for a in range(2)], axis=1), fs_hz)
        path.notes = notes
        return path

    @classmethod
    def from_csv(cls, path: str | Path, period_s: float | None = None,
                 resample: str = "time", fs_hz: float = FS_HZ) -> SampledPath:
        """Read a CSV with header ``x_um,y_um``: one row per sample at the sample rate, or, with
        ``period_s``, one period of points at any spacing, resampled (``resampled``) to
        ``round(period_s * fs)`` samples along time or arc length."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"trajectory.file {str(path)!r} does not exist")
        data = read_xy_csv(path)
        if period_s is None:
            return cls(data, fs_hz)
        if not np.isfinite(period_s) or period_s <= 0:
            raise ValueError(f"trajectory.period_s must be finite and > 0 s, got {period_s!r}")
        return cls.resampled(data, int(round(period_s * fs_hz)), resample, fs_hz)

    @property
    def period_exact(self) -> float:
        return float(len(self._samples))

    def positions(self, k: np.ndarray) -> np.ndarray:
        return self._samples[np.asarray(k) % len(self._samples)].T
