"""The named records that carry the learning engine's state through its kernels.

Each record is a ``NamedTuple`` of arrays and scalars, so the same object is read by plain
Python and passed whole to Numba-compiled kernels (Numba types a named tuple field by field; a
field read costs what a positional argument costs). A kernel's signature names the records it
reads and the ones it writes; no kernel takes more than about ten parameters.

Shapes: ``R`` runs of the engine, ``k`` runs of one step (rows ``Batch.idx`` of the state),
``T`` trials of one step (``k``, or ``2 k`` with a lockstep baseline: agent rows ``0 ... k - 1``,
baseline rows ``k ... 2 k - 1``), ``N`` input samples of a trial (positions have ``N + 1``),
``W`` samples of the measurement window, ``ns`` states per axis.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Plant(NamedTuple):
    """The truth plant of both axes in closed loop with the PI feedback, at rest at the start.

    ``A (2, ns, ns)``, ``B (2, ns)``, ``C (2, ns)``: the discrete axes; ``cpl (2, 2)``: output
    coupling; ``c0, c1 (2,)``: PI coefficients (``f_k = f_(k-1) + c0 e_k + c1 e_(k-1)``);
    ``ulim``: |voltage| limit [V] (inf: none); ``hyst (4,)``: Bouc-Wen on (1.0 / 0.0), a, b, g;
    ``x0 (2, ns)``: initial state; ``uf0 (2,)``: initial PI output [V].
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    cpl: np.ndarray
    c0: np.ndarray
    c1: np.ndarray
    ulim: float
    hyst: np.ndarray
    x0: np.ndarray
    uf0: np.ndarray


class TrialIO(NamedTuple):
    """One batch of trials: inputs ``uff (T, 2, N)`` [V], gauge noise ``noise (T, 2, N + 1)``
    [um] and input disturbance ``dist (T, 2, N)`` [V] (no rows: none), and what the trial
    writes: positions ``y (T, 2, N + 1)`` [um], voltages ``u (T, 2, N)`` [V] and saturation
    flags ``saturated (T,)``."""

    uff: np.ndarray
    noise: np.ndarray
    dist: np.ndarray
    y: np.ndarray
    u: np.ndarray
    saturated: np.ndarray


class Segments(NamedTuple):
    """A closed polyline's segments, in runs of a few, and the grid that finds the nearest one.

    Segment i runs from ``vertex[i]`` along ``step[i]`` to vertex i + 1 (cyclically) [um]
    (``(m, 2)`` each); ``inv_len2 (m,)``: ``1 / |step_i|^2``; ``tangent (m, 2)``: unit tangents.
    Run j holds the segments ``j * run ... (j + 1) * run - 1`` (those below m) within the box
    ``run_box[j]`` (x min, y min, x max, y max); group k holds the runs ``k * group ... (k + 1) *
    group - 1`` within ``group_box[k]`` (the search far from the path, ``contour``). The grid:
    cells of side ``grid_cell`` [um] from the corner ``(grid_x0, grid_y0)``, ``grid_nx`` by
    ``grid_ny``; cell ``iy * grid_nx + ix`` lists the runs whose box meets it, in ascending
    order, as ``grid_runs[grid_start[c]: grid_start[c + 1]]``. A path without segments (a
    circle, a square) has ``m = 0`` and one empty cell. ``Path`` carries the same fields under
    the same names (a parallel kernel takes no record inside a record), so
    ``contour.polyline_kernel`` reads either.
    """

    vertex: np.ndarray
    step: np.ndarray
    inv_len2: np.ndarray
    tangent: np.ndarray
    run: int
    run_box: np.ndarray
    group: int
    group_box: np.ndarray
    grid_x0: float
    grid_y0: float
    grid_cell: float
    grid_nx: int
    grid_ny: int
    grid_start: np.ndarray
    grid_runs: np.ndarray


def no_segments() -> Segments:
    """The ``Segments`` of a path that has none (typed like a polyline's, for the kernels)."""
    empty = np.zeros((0, 2))
    return Segments(empty, empty, np.zeros(0), empty, 1, np.zeros((0, 4)), 1, np.zeros((0, 4)),
                    0.0, 0.0, 1.0, 1, 1,
                    np.zeros(2, dtype=np.int64), np.zeros(0, dtype=np.int64))


class Path(NamedTuple):
    """The reference and what the compiled contour error and metrics need of the path.

    ``ref (2, N + 1)`` [um]; ``kind``: ``PATH_CIRCLE``, ``PATH_SQUARE`` or ``PATH_POLYLINE``
    (``fused``); ``cx, cy`` its centre, ``size`` its radius or half side [um] (a circle, a
    square); ``vertex ... grid_runs``: a polyline's ``Segments`` fields (``no_segments()``'s for
    another path); ``lo, hi``: the measurement window (samples ``lo ... hi - 1``); ``dft (2,
    (W - 1) // 2, nbins)`` and ``bins (2, nbins)``: the band-feature tables
    (``metrics.band_tables``; no bins: no band features).
    """

    ref: np.ndarray
    kind: int
    cx: float
    cy: float
    size: float
    vertex: np.ndarray
    step: np.ndarray
    inv_len2: np.ndarray
    tangent: np.ndarray
    run: int
    run_box: np.ndarray
    group: int
    group_box: np.ndarray
    grid_x0: float
    grid_y0: float
    grid_cell: float
    grid_nx: int
    grid_ny: int
    grid_start: np.ndarray
    grid_runs: np.ndarray
    lo: int
    hi: int
    dft: np.ndarray
    bins: np.ndarray


class Laws(NamedTuple):
    """The learning laws of one step.

    ``scheme``: the agent's scheme code (``registry.Scheme.code``); ``g (k, GAIN_ROW)``: its gain
    row per run (``params.GAIN_COLUMNS``); ``q_order``: its Q order; ``fs``: the sample rate
    [Hz]; ``period``: the path's period in samples, by which Q extends the trial's end
    (``qfilter.q_ends``); ``paired``: a lockstep ``ilc`` baseline runs beside each agent run,
    with the gain row ``g_base (GAIN_ROW,)`` and the Q filter ``base_qb, base_qa (order +
    1,)``, ``base_qzi (order,)`` and extension ``base_qends (3,)`` (left, right, period, as
    floats: a parallel kernel takes no tuple fields). ``relax (k,)`` and ``relax_base (k,)``:
    the step ``g_i`` of each run's agent and baseline law this iteration (``gains.learning_gain``:
    ``u + g (F(u, e) - u)``; 1, the constant law, leaves ``F``'s input as it is).
    """

    scheme: int
    g: np.ndarray
    q_order: int
    fs: float
    period: float
    paired: bool
    g_base: np.ndarray
    base_qb: np.ndarray
    base_qa: np.ndarray
    base_qzi: np.ndarray
    base_qends: np.ndarray
    relax: np.ndarray
    relax_base: np.ndarray


class Noise(NamedTuple):
    """Each run's noise: ``pcg (R, 2, 4) uint64``, the PCG64 state words of its gauge-noise and
    disturbance streams (``seeding.pcg64_spawn_array``; the kernels draw NumPy's numbers from
    them and write them back), and the two standard deviations [um], [V]."""

    pcg: np.ndarray
    meas_std: float
    dist_std: float


class State(NamedTuple):
    """The learning state of every run, read by the next update and written by the step.

    ``u (R, 2, N)``: the last trial's learned input [V]; ``e (R, 2, N + 1)``: its measured
    tracking error [um]; ``eps (R, N + 1)`` and ``direction (R, 2, N + 1)``: its measured
    contour error and direction; ``u_base``, ``e_base``: the baseline's (no rows unless paired);
    ``last_pos (R, 2, W)``: the agent's true position over the window [um]; ``position
    (R, 2, N + 1)`` [um] and ``voltage (R, 2, N)`` [V]: its last whole trial (no rows unless
    the engine keeps trials).
    """

    u: np.ndarray
    e: np.ndarray
    eps: np.ndarray
    direction: np.ndarray
    u_base: np.ndarray
    e_base: np.ndarray
    last_pos: np.ndarray
    position: np.ndarray
    voltage: np.ndarray


class Batch(NamedTuple):
    """The runs of one step: ``idx (k,) int64`` (rows of the state) and which of them are frozen
    (diverged before the step): ``frozen (k,)`` the agent's, ``baseline_frozen (k,)`` the
    baseline's. A
    frozen run's trial is simulated with a zero input and its learning state is kept."""

    idx: np.ndarray
    frozen: np.ndarray
    baseline_frozen: np.ndarray


class Outputs(NamedTuple):
    """What one step measures, per trial (rows ``T``: agent rows, then baseline rows) or per run
    (rows ``k``, the agent's): window metrics, capped at ``METRIC_CAP`` and never NaN.

    The names are those of the metrics everywhere (``learning_run``'s history, ``evaluate
    --json``, the environments' ``info``): ``contour_rms_um, contour_max_um (T,)``: true contour
    RMS and max; ``worst_tracking_um, worst_voltage_v (T,)``: largest |tracking error| [um] and
    |voltage| [V] over the whole trial (NaN and inf count as inf); ``saturated (T,)``;
    ``tracking_rms_um (T, 2)``: true tracking RMS per axis; ``contour_rms_measured_um,
    contour_max_measured_um (k,)``: the measured contour RMS and max;
    ``tracking_rms_measured_um (k, 2)``: measured tracking RMS; ``input_rms_v, input_peak_v
    (k, 2)``: the voltage's RMS and peak; ``band_rms_um (k, nbands)``: the measured contour
    error's RMS per band; ``update_rms_v, learned_rms_v (k,)``: the RMS over both axes and the
    whole trial of the last learning update's change of the learned input (``u_(k+1) - u_k``,
    after Q) and of the learned input it gave (``u_(k+1)``) [V] (zeros where no engine step
    wrote them).
    """

    contour_rms_um: np.ndarray
    contour_max_um: np.ndarray
    worst_tracking_um: np.ndarray
    worst_voltage_v: np.ndarray
    saturated: np.ndarray
    tracking_rms_um: np.ndarray
    contour_rms_measured_um: np.ndarray
    contour_max_measured_um: np.ndarray
    tracking_rms_measured_um: np.ndarray
    input_rms_v: np.ndarray
    input_peak_v: np.ndarray
    band_rms_um: np.ndarray
    update_rms_v: np.ndarray
    learned_rms_v: np.ndarray

    @classmethod
    def empty(cls, trials: int, runs: int, nbands: int) -> Outputs:
        z = np.empty
        return cls(z(trials), z(trials), z(trials), z(trials), np.zeros(trials, dtype=np.bool_),
                   z((trials, 2)), z(runs), z(runs), z((runs, 2)), z((runs, 2)), z((runs, 2)),
                   z((runs, nbands)), np.zeros(runs), np.zeros(runs))


class Scratch(NamedTuple):
    """The fused step's work arrays, one set per thread (the leading axis, ``P`` threads), kept
    by the engine from step to step: a group that allocated them anew at every step would, on
    long trials, have the C library map and return fresh pages each time and pay a page fault
    for each (``circle-5hz``, N = 8000: a step 3.2x slower).

    Per thread: the group's 8 trial rows ``uff, v, volt (8, 2, N)`` (v: the updates before Q)
    and ``y (8, 2, N + 1)``; per run of the group ``nz (8, 2, N + 1)`` and ``dz (8, 2, N)`` (one
    row without disturbance, unused); the Q filter's extended rows ``ext16 (N + X, 16)`` and
    ``ext (N + X)`` (``X``: room for the extension, ``Scratch.empty``; a longer one is allocated
    by the step); a run's measured position ``meas (1, 2, N + 1)``, nearest points ``near (2, 2,
    N + 1)``, the window's contour errors ``eps_w (2, W)`` and directions ``dir_w (2, 2, W)``, and
    a frozen run's discarded contour errors ``eps_m (1, N + 1)``, ``dir_m (1, 2, N + 1)``.
    Every array is written before it is read (as from ``np.empty``)."""

    uff: np.ndarray
    v: np.ndarray
    volt: np.ndarray
    y: np.ndarray
    nz: np.ndarray
    dz: np.ndarray
    ext16: np.ndarray
    ext: np.ndarray
    meas: np.ndarray
    near: np.ndarray
    eps_w: np.ndarray
    dir_w: np.ndarray
    eps_m: np.ndarray
    dir_m: np.ndarray

    @classmethod
    def empty(cls, threads: int, n: int, width: int, room: int, disturbance: bool) -> Scratch:
        """Work arrays for ``threads`` threads, trials of ``n`` input samples, a window of
        ``width`` samples and ``room`` samples of Q's extension."""
        z = np.empty
        p = int(threads)
        return cls(z((p, 8, 2, n)), z((p, 8, 2, n)), z((p, 8, 2, n)), z((p, 8, 2, n + 1)),
                   z((p, 8, 2, n + 1)), z((p, 8 if disturbance else 1, 2, n)),
                   z((p, n + room, 16)), z((p, n + room)), z((p, 1, 2, n + 1)),
                   z((p, 2, 2, n + 1)), z((p, 2, width)), z((p, 2, 2, width)),
                   z((p, 1, n + 1)), z((p, 1, 2, n + 1)))
