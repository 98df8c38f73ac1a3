"""Trials, learning runs and the noise floor.

One trial: the stage starts at rest at the path's start point (the PI integrator holding the
voltage that keeps it there), runs ``periods`` periods with PI feedback plus the learned
feedforward at the plant input, and records the true position, the measured position (true plus
gauge noise) and the actuator voltage. Samples k = 0 ... N of position, k = 0 ... N - 1 of input.
Metrics use the last ``measure_periods`` periods, samples N - n ... N - 1 (whole periods of
the reference, the convention of the known answers in the README's Model and assumptions).

``Simulator`` holds a task's plant (``records.Plant``), path and window and simulates trials
(``trial.run_trials``); ``LearningRun`` and ``learning_run`` are views of the learning engine
(``engine.LearningEngine``) for gain sets. ``Simulator(fast=False)`` selects the plain
references of every piece (the paths the tests compare against).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .contour import ContourError, contour_error, linear_contour_error
from .engine import LearningEngine, placeholder_gains
from .feedback import closed_loop, markov_parameters
from .gains import GainSet, NormOptimalWeights
from .metrics import DIVERGENCE_LIMIT_UM, DIVERGENCE_LIMIT_V, metrics_rows
from .model import Model
from .params import gain_row
from .plant import coupling_matrix, discretise_truth, equilibrium_state, padded
from .records import Outputs, Path, Plant, TrialIO, no_segments
from .registry import get_scheme
from .score import ScoreSpec, judge
from .seeding import NoiseStream
from .tasks import Task, load_task
from .trial import run_trials


@dataclass
class TrialRecord:
    """Signals of trials of a batch of runs.

    Attributes
    ----------
    position : (R, 2, N + 1) true position [um]
    measured : (R, 2, N + 1) gauge reading (position + noise) [um]
    voltage : (R, 2, N) actuator voltage (PI + feedforward, after saturation) [V]
    feedforward : (R, 2, N) learned input of the trial [V]
    saturated : (R,) bool
    """

    position: np.ndarray
    measured: np.ndarray
    voltage: np.ndarray
    feedforward: np.ndarray
    saturated: np.ndarray
    #: exact contour error of ``measured`` over the whole trial (set by ``Simulator.metrics``)
    measured_contour: ContourError | None = None


class Simulator:
    """The simulator of one task: truth plant + PI + noise, vectorised over runs.

    Parameters
    ----------
    task : Task or str
        A task or a registered name / TOML path.
    fast : bool
        Compiled kernels (default) or the plain references of every piece (``False``).
    """

    def __init__(self, task: Task | str, fast: bool = True) -> None:
        self.task = task = load_task(task)
        self.fast = fast
        #: what the analyses read of the task (``model.Model``); the fields below are its own
        self.model = m = Model.of(task)
        self.path = m.path
        #: the sample rate and time of the trial, the feedback and the learning
        self.fs_hz, self.ts_s = m.fs_hz, m.ts_s
        self.n_period, self.n, self.n_measure = m.n_period, m.n, m.n_measure
        #: the path's exact period [samples], by which Q extends the trial's end (``qfilter``;
        #: 0, a mirrored end, unless ``qfilter.PERIODIC_END``)
        self.q_period = m.q_period
        #: reference (2, N + 1) and its left normal (K_x, K_y) (2, N + 1)
        self.reference, self.normal = m.reference, m.normal
        self.measure = m.measure
        truth = task.truth
        axes = discretise_truth(truth, task.nominal, self.fs_hz)
        # axes of different orders (one with an extra pole) share the kernels' stacked state
        # space: the lower-order axis gets states that stay 0 (plant.padded)
        order = max(ax.order for ax in axes)
        axes = tuple(padded(ax, order) for ax in axes)
        cpl = coupling_matrix(truth)
        c0, c1 = task.feedback.coefficients()
        # At rest at the start point: solve the coupling for the axis outputs, then each axis.
        q0 = np.linalg.solve(cpl, self.reference[:, 0])
        dc = [float(ax.C @ equilibrium_state(ax, 1.0)) for ax in axes]
        uf0 = np.array([q0[0] / dc[0], q0[1] / dc[1]])
        #: the truth plant in closed loop, as the trial kernels read it (``records.Plant``)
        self.plant = Plant(
            A=np.ascontiguousarray(np.stack([ax.A for ax in axes])),
            B=np.ascontiguousarray(np.stack([ax.B for ax in axes])),
            C=np.ascontiguousarray(np.stack([ax.C for ax in axes])),
            cpl=cpl, c0=np.array([c0, c0]), c1=np.array([c1, c1]),
            ulim=np.inf if truth.voltage_limit_v is None else float(truth.voltage_limit_v),
            hyst=np.array([float(truth.hysteresis), truth.hysteresis_a, truth.hysteresis_b_per_v,
                           truth.hysteresis_g_per_v]),
            x0=np.stack([equilibrium_state(ax, v) for ax, v in zip(axes, uf0, strict=True)]),
            uf0=uf0,
        )
        self.truth_axes = axes
        self.nominal_axes = m.nominal_axes

    def period_fields(self) -> dict:
        """The trial's length as ``evaluate --json`` states it: ``samples_per_period`` (a period
        in the trial and the window, whole samples), ``period_exact_samples`` (the path's exact
        period) and ``trial_samples``."""
        return {"samples_per_period": self.n_period,
                "period_exact_samples": float(self.path.period_exact), "trial_samples": self.n}

    # --- noise ---------------------------------------------------------------------------------
    def rngs(self, seeds) -> list[NoiseStream]:
        """One noise stream per seed; iteration i's draw is the i-th of the stream."""
        return [NoiseStream(int(s)) for s in seeds]

    def draw_noise(self, streams: list[NoiseStream]) -> tuple[np.ndarray, np.ndarray]:
        """Next trial's measurement noise ``(R, 2, N + 1)`` [um] and disturbance ``(R, 2, N)``
        [V] of each stream (common random numbers: the same for every scheme and gain set).

        Gauge noise and disturbance come from two independent generators of the seed, each
        drawn only when its level is not zero (``2 (N + 1)`` and ``2 N`` standard normals per
        trial), so the draws of one never shift those of the other.
        """
        nz = self.task.noise
        runs = len(streams)
        if nz.measurement_std_um > 0:
            m = np.empty((runs, 2, self.n + 1))
            for i, st in enumerate(streams):
                st.measurement.standard_normal(out=m[i].reshape(-1))
            m *= nz.measurement_std_um
        else:
            m = np.zeros((runs, 2, self.n + 1))
        if nz.disturbance_std_v > 0:
            d = np.empty((runs, 2, self.n))
            for i, st in enumerate(streams):
                st.disturbance.standard_normal(out=d[i].reshape(-1))
            d *= nz.disturbance_std_v
        else:
            d = np.zeros((runs, 2, self.n))
        return m, d

    # --- one trial -----------------------------------------------------------------------------
    def trial(
        self,
        feedforward: np.ndarray,
        noise: np.ndarray | None = None,
        disturbance: np.ndarray | None = None,
    ) -> TrialRecord:
        """Simulate one trial of each run.

        Parameters
        ----------
        feedforward : (R, 2, N) or (2, N)
            Learned input [V].
        noise : (R, 2, N + 1), optional
            Gauge noise [um] (default none).
        disturbance : (R, 2, N), optional
            Input disturbance [V] (default none).
        """
        uff = np.asarray(feedforward, dtype=float)
        if uff.ndim == 2:
            uff = uff[None]
        if uff.shape[1:] != (2, self.n):
            raise ValueError(f"feedforward must have shape (R, 2, {self.n}), got {uff.shape}")
        runs = uff.shape[0]
        noise = np.zeros((runs, 2, self.n + 1)) if noise is None else np.ascontiguousarray(noise)
        dist = np.zeros((0, 2, self.n)) if disturbance is None else np.ascontiguousarray(disturbance)
        y = np.empty((runs, 2, self.n + 1))
        u = np.empty((runs, 2, self.n))
        sat = np.zeros(runs, dtype=np.bool_)
        run_trials(self.plant, self.reference, TrialIO(np.ascontiguousarray(uff), noise, dist, y, u,
                                                       sat), self.fast)
        return TrialRecord(y, y + noise, u, uff, sat)

    # --- errors and metrics --------------------------------------------------------------------
    def errors(
        self, measured: np.ndarray | TrialRecord, contour: str = "exact"
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tracking error ``(R, 2, N+1)``, contour error ``(R, N+1)`` and direction
        ``(R, 2, N+1)`` of measured positions (an array, or a record whose measured contour
        error is reused). ``contour="linear"`` uses Koren's estimate with C = K (what the lifted
        analysis assumes)."""
        rec = measured if isinstance(measured, TrialRecord) else None
        measured = rec.measured if rec is not None else measured
        e = self.reference - measured
        if contour == "linear":
            eps = linear_contour_error(self.normal, e)
            return e, eps, np.broadcast_to(self.normal, e.shape)
        if contour != "exact":
            raise ValueError(f"contour must be 'exact' or 'linear', got {contour!r}")
        ce = rec.measured_contour if rec is not None and rec.measured_contour else None
        ce = ce or contour_error(self.path, measured)
        return e, ce.eps, ce.direction

    def metrics(self, rec: TrialRecord) -> dict[str, np.ndarray]:
        """Per-run metrics of trials over the measurement window (``metrics``: arrays of shape
        (R,) or (R, 2)); non-finite or huge values are capped at ``METRIC_CAP`` (never NaN);
        ``diverged`` flags them. The exact contour error of the measured positions is kept on
        ``rec`` (``errors`` reuses it)."""
        lo, hi = self.measure.start, self.measure.stop
        runs = rec.position.shape[0]
        rec.measured_contour = contour_error(self.path, rec.measured, fast=self.fast)
        eps_w = contour_error(self.path, rec.position[..., lo:hi], fast=self.fast).eps
        out = Outputs.empty(runs, runs, 0)
        path = Path(self.reference, -1, 0.0, 0.0, 0.0, *no_segments(), lo, hi, np.zeros((2, 0, 0)),
                    np.zeros((2, 0), dtype=np.int64))
        metrics_rows(path, np.ascontiguousarray(rec.position), np.ascontiguousarray(rec.measured),
                     np.ascontiguousarray(rec.voltage), np.ascontiguousarray(eps_w),
                     rec.measured_contour.eps, out)
        out.saturated[:] = rec.saturated
        judged = ~((out.worst_tracking_um <= DIVERGENCE_LIMIT_UM)
                   & (out.worst_voltage_v <= DIVERGENCE_LIMIT_V))
        return metrics_dict(out, runs, judged)


def metrics_dict(out: Outputs, k: int, diverged: np.ndarray) -> dict[str, np.ndarray]:
    """The metrics of the first ``k`` trials of ``out`` (``records.Outputs``) by name, as
    ``learning_run``'s history keeps them, with the runs' ``diverged`` flags."""
    return {
        "contour_rms_um": out.contour_rms_um[:k],
        "contour_max_um": out.contour_max_um[:k],
        "contour_rms_measured_um": out.contour_rms_measured_um,
        "contour_max_measured_um": out.contour_max_measured_um,
        "tracking_rms_um": out.tracking_rms_um[:k],
        "input_rms_v": out.input_rms_v,
        "input_peak_v": out.input_peak_v,
        "diverged": diverged,
        "saturated": out.saturated[:k].copy(),
    }


@dataclass
class RunHistory:
    """History of learning runs over seeds.

    Per-iteration arrays have shape ``(iterations + 1, R)`` (or ``(iterations + 1, R, 2)`` per
    axis): entry 0 is the PI-only first trial, entry i the trial after i learning updates.
    A diverged run is frozen at its first diverged trial (metrics capped at ``METRIC_CAP``).
    """

    task: str
    scheme: str
    gains: GainSet
    seeds: list[int]
    metrics: dict[str, np.ndarray]
    noise_floor_um: float
    last: TrialRecord | None = None
    extra: dict = field(default_factory=dict)
    score: ScoreSpec = field(default_factory=ScoreSpec)

    @property
    def diverged(self) -> np.ndarray:
        return self.metrics["diverged"][-1]

    def final(self) -> dict[str, np.ndarray]:
        return {k: v[-1] for k, v in self.metrics.items()}

    def judge(self, spec: ScoreSpec | None = None) -> dict:
        """The score fields of these runs (``stage_env.score.judge``) under ``spec`` (default:
        the task's ``[score]``; ``holds`` knows these runs' noise floor)."""
        return judge(self.metrics, spec or self.score, self.noise_floor_um)


class LearningRun:
    """A batch of learning runs (one per seed) advanced one iteration at a time: a view of the
    learning engine (``engine.LearningEngine``, no baseline) for gain sets."""

    def __init__(self, sim: Simulator, scheme: str, seeds, contour: str = "exact") -> None:
        self.sim = sim
        self.law = get_scheme(scheme)
        self.scheme = self.law.name
        self.seeds = [int(s) for s in seeds]
        self.engine = LearningEngine(sim, scheme, len(self.seeds), contour=contour, keep_trials=True)
        self._idx = np.arange(len(self.seeds), dtype=np.int64)
        self._sat = np.zeros(len(self.seeds), dtype=bool)
        self.iteration = -1

    @property
    def u(self) -> np.ndarray:
        """``(R, 2, N)``: the learned input of the last trial [V]."""
        return self.engine.state.u

    @property
    def diverged(self) -> np.ndarray:
        return self.engine.flags[0].copy()

    @property
    def record(self) -> TrialRecord | None:
        """The last trial of each run (for a frozen run, the trial it diverged in)."""
        if self.iteration < 0:
            return None
        st = self.engine.state
        return TrialRecord(st.position.copy(), self.sim.reference - st.e, st.voltage.copy(),
                           st.u.copy(), self._sat.copy())

    def step(self, gains: GainSet | list[GainSet] | None = None) -> dict[str, np.ndarray]:
        """Form this trial's input from the previous trial (with ``gains``, one set or one per
        run; ignored on the first, PI-only trial and for ``pi``), simulate it, and return its
        metrics."""
        eng = self.engine
        k = len(self._idx)
        if self.iteration < 0:
            out = eng.start(self._idx, self.seeds)
        else:
            if not self.law.learns:
                gains = placeholder_gains(self.sim.fs_hz)
            elif gains is None:
                raise ValueError(f"a {self.scheme} learning iteration needs its gains")
            many = isinstance(gains, list)
            sets = gains if many else [gains]
            if self.law.norm_optimal:  # each weight row holds its own Q
                rows, q_order = np.stack([w.row() for w in sets]), 0
            else:
                orders = {g.q_order for g in sets}
                if len(orders) != 1:
                    raise ValueError(f"the gain sets of one step must share q_order, got {sorted(orders)}")
                rows, q_order = np.stack([gain_row(g) for g in sets]), orders.pop()
            decay = [getattr(g, "decay_iteration", 0) for g in sets]
            decay = (None if not any(decay) else np.array(decay) if many
                     else np.repeat(decay, k))
            out = eng.step(self._idx, rows if many else np.tile(rows, (k, 1)), q_order,
                           decay=decay)
        self.iteration += 1
        self._sat = out.saturated[:k].copy()
        return metrics_dict(out, k, eng.flags[0].copy())


    def iterate(self, gains_at, iterations: int, progress: bool = False) -> dict[str, np.ndarray]:
        """Run the PI-only trial and ``iterations`` learning iterations (a fresh run:
        ``iteration`` -1), learning iteration i (1 ... ``iterations``) with ``gains_at(i)`` (a
        gain schedule; ``history`` holds one set), and return the trials' metrics stacked,
        shape ``(iterations + 1, R, ...)`` (``RunHistory.metrics``)."""
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
            raise ValueError(f"iterations must be a whole number >= 0, got {iterations!r}")
        if self.iteration >= 0:
            raise ValueError("history runs a fresh LearningRun; this one has stepped already")
        hist: dict[str, list] = {}
        it = range(iterations + 1)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=f"{self.sim.task.name} {self.scheme}", leave=False)
        for i in it:
            met = self.step(gains_at(i) if i else None)
            for k, v in met.items():
                hist.setdefault(k, []).append(v)
        return {k: np.array(v) for k, v in hist.items()}

    def history(self, gains: GainSet | NormOptimalWeights | None, iterations: int,
                progress: bool = False) -> RunHistory:
        """Run the PI-only trial and ``iterations`` learning iterations with ``gains`` (a fresh
        run: ``iteration`` -1), and return their ``RunHistory``."""
        metrics = self.iterate(lambda _: gains, iterations, progress)
        task = self.sim.task
        return RunHistory(
            task=task.name,
            scheme=self.scheme,
            gains=gains if gains is not None else placeholder_gains(self.sim.fs_hz),
            seeds=self.seeds,
            metrics=metrics,
            noise_floor_um=noise_floor(self.sim),
            last=self.record,
            score=task.score,
        )


def noise_floor(sim: Simulator | Task | str, horizon: int = 20000) -> float:
    """RMS true contour error that measurement noise and disturbance alone produce [um].

    Through the (linear part of the) closed loop of each axis, gauge noise n moves the stage by
    ``-T n`` and disturbance d by ``P d`` (T: complementary sensitivity, P: process
    sensitivity). In stationarity the variance of the position along the path normal K is
    ``K_x^2 var_x + K_y^2 var_y`` with ``var = std_n^2 ||t||^2 + std_d^2 ||p||^2``; the floor is
    its root-mean over the measurement window. No feedforward, however learned, removes it: a
    feedforward repeats from trial to trial and the noise does not. (Coupling and hysteresis of
    the truth plant are left out of this bound.)
    """
    if not isinstance(sim, Simulator):
        sim = Simulator(sim)
    nz = sim.task.noise
    var = []
    for ax in sim.truth_axes:
        cl = closed_loop(ax, sim.task.feedback)
        t = markov_parameters(*cl["complementary"], horizon)
        p = markov_parameters(*cl["process"], horizon)
        var.append(nz.measurement_std_um**2 * t @ t + nz.disturbance_std_v**2 * p @ p)
    k = sim.normal[:, sim.measure]
    return float(np.sqrt(np.mean(k[0] ** 2 * var[0] + k[1] ** 2 * var[1])))
