"""The learning engine: a batch of learning runs of one scheme on one task, each with an optional
lockstep baseline run (``ilc``, or a norm-optimal law) that sees the same noise, advanced one
learning iteration at a time.

Every client runs on it: ``simulate.LearningRun`` / ``runs.learning_run`` (the CLI, the tuners'
objectives, the paper, the leaderboard) and ``envs.batch.EnvBatch`` (the Gymnasium
environments, the RL rollouts). One learning iteration of run r:

1. the next input from run r's last trial (``schemes._update_row``, the scheme's law, through
   its zero-phase Q filter), and likewise for its baseline with the baseline's law and gains;
2. the gauge noise and disturbance of the trial, drawn from run r's PCG64 streams
   (``seeding``: NumPy's numbers for ``SeedSequence(seed).spawn(2)``), shared by both trials;
3. the trials (``trial``: truth plant, PI, saturation, hysteresis);
4. the contour error of the measured positions (kept for the next update) and of the true ones
   over the measurement window (``contour``), and the window metrics (``metrics``);
5. divergence: a run whose worst tracking error or voltage passes the limits is frozen, its
   learned input zero, its metrics those of the trial it diverged in.

Two paths give these numbers: the fused compiled step (``fused.fused_step``: every path, the
exact contour error; one call per step, the runs over threads) and the batch path
(any path and contour estimate: the same pieces, batch by batch). With ``Simulator(fast=False)``
the batch path runs the plain references instead (NumPy update and noise generators, the
scalar trial recursion, the NumPy nearest point); the tests hold the paths together.

Where a piece lives (and where a new one is added): a scheme's record in ``registry`` (its
family and traits, which every caller reads), its law in ``schemes._update_row`` (and
``schemes.learning_update``, its NumPy reference) or ``noilc``, its parameter format in
``params``; a path kind in ``trajectory`` (its
``nearest``) and, for the fused path, a nearest-point kernel in ``contour`` with its code in
``fused._run_outputs``; a plant order needs nothing (the general trial kernel takes any; 4
states per axis take the vector kernel); a metric in ``metrics`` and ``records.Outputs`` (under
the name it keeps to the JSON). The lockstep baseline is a law of its own (``BaselineLaw``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numba
import numpy as np

from .contour import contour_error, linear_contour_error
from .fused import (
    HAVE_FUSED,
    PATH_CIRCLE,
    PATH_POLYLINE,
    PATH_SQUARE,
    fused_step,
    group_q_kernel,
    run_inputs_kernel,
    settle,
)
from .gains import GainSet, NormOptimalWeights, learning_gain, relax
from .metrics import band_tables, metrics_rows, update_rms_kernel
from .noilc import nominal_processes, norm_optimal_update
from .params import GAIN_ROW, Q_CUTOFF_HZ, array_to_gains, gain_row
from .qfilter import check_cutoffs, pad_length, q_filter, tail_length
from .records import Batch, Laws, Noise, Outputs, Path, Scratch, State, TrialIO, no_segments
from .registry import get_scheme, scheme_names
from .schemes import learning_update
from .seeding import NoiseStream, pcg64_spawn_array
from .threads import ThreadChoice
from .trajectory import Circle, Polyline, Square
from .trial import run_trials

CONTOURS = ("exact", "linear")


def _path_record(sim, bands_hz) -> tuple[Path, np.ndarray]:
    """The engine's ``records.Path`` of ``sim``'s path and window (kind -1: a path kind without
    a compiled nearest-point kernel), and the band weights of ``bands_hz`` over the window."""
    lo, hi = sim.measure.start, sim.measure.stop
    weights, dft, bins = band_tables(hi - lo, sim.fs_hz, bands_hz)
    path = sim.path
    segs = no_segments()
    if isinstance(path, Circle):
        geo = (PATH_CIRCLE, float(path.center_um[0]), float(path.center_um[1]), float(path.radius_um))
    elif isinstance(path, Square):
        geo = (PATH_SQUARE, float(path.center_um[0]), float(path.center_um[1]), path.side_um / 2)
    elif isinstance(path, Polyline):
        geo, segs = (PATH_POLYLINE, 0.0, 0.0, 0.0), path.segments
    else:
        geo = (-1, 0.0, 0.0, 0.0)
    return Path(sim.reference, *geo, *segs, lo, hi, dft, bins), weights


def placeholder_gains(fs_hz: float) -> GainSet:
    """A gain set that no trial uses (the ``pi`` scheme's, a missing baseline's): valid at the
    sample rate ``fs_hz``, so that the engine never needs a task's defaults."""
    return GainSet(q_cutoff_hz=min(1000.0, 0.4 * fs_hz), q_order=2)


@dataclass(frozen=True, eq=False)
class BaselineLaw:
    """The lockstep baseline's law: the second law of the engine's records.

    Attributes
    ----------
    scheme : {"ilc", "noilc", "ccnoilc"}
        The baseline's law.
    params : GainSet or NormOptimalWeights or None
        Its parameters (None: no baseline).
    gains : GainSet
        The PD-type law's gains that the step's records carry (``laws_fields``): the
        baseline's for an ``ilc`` baseline, else ``placeholder_gains`` (a norm-optimal
        baseline's inputs replace what they give; the design rule runs engines without a
        baseline, so they must not need the task's defaults).
    laws_fields : tuple
        ``records.Laws``' baseline fields: ``gain_row(gains)`` and its Q's ``b``, ``a``, ``zi``
        and ``ends``.
    direction : (R, 2, N + 1) array or None
        ``ccnoilc``'s contour direction of its last measured trial (else None).
    """

    scheme: str
    params: GainSet | NormOptimalWeights | None
    gains: GainSet
    laws_fields: tuple
    direction: np.ndarray | None

    @property
    def weights(self) -> NormOptimalWeights | None:
        """A norm-optimal baseline's weights (None: an ``ilc`` baseline, or none)."""
        return self.params if get_scheme(self.scheme).norm_optimal else None

    @classmethod
    def of(cls, scheme: str, params, sim, runs: int) -> BaselineLaw:
        """The law of a ``scheme`` baseline with ``params`` (None: none) for ``runs`` runs on
        ``sim``."""
        law = get_scheme(scheme)
        gains = params if params is not None and not law.norm_optimal \
            else placeholder_gains(sim.fs_hz)
        q = q_filter(gains.q_cutoff_hz, gains.q_order, sim.fs_hz, sim.q_period)
        # a cross-coupled norm-optimal baseline weighs its error by its own contour direction
        direction = (np.zeros((runs, 2, sim.n + 1))
                     if params is not None and law.norm_optimal and law.cross_coupled else None)
        return cls(scheme, params, gains,
                   (gain_row(gains), q.b, q.a, q.zi, np.array(q.ends, dtype=float)), direction)


class LearningEngine:
    """``num_runs`` learning runs of ``scheme`` on ``sim``'s task, with a lockstep baseline.

    Parameters
    ----------
    sim : simulate.Simulator
        The task's plant, path and window; ``sim.fast = False`` selects the plain references.
    scheme : {"pi", "ilc", "ilc+ccilc", "ilc+nlccilc", "noilc", "ccnoilc"}
    num_runs : int
        R, the rows of the state.
    baseline : GainSet or NormOptimalWeights, optional
        Gains of a baseline run beside each run (common noise) under ``baseline_scheme``;
        none by default.
    baseline_scheme : {"ilc", "noilc", "ccnoilc"}
        The baseline's law (default ``ilc``; a norm-optimal baseline runs on the batch path).
    contour : {"exact", "linear"}
        Contour error the learning law reads (metrics always use the exact one).
    bands_hz : sequence of (lo, hi), optional
        Bands of the measured contour error's RMS feature (``Outputs.band_rms_um``).
    keep_trials : bool
        Keep the agent's last whole trial (``State.position``, ``State.voltage``).

    Attributes
    ----------
    state : records.State
    noise : records.Noise
    flags : ndarray (2, R) bool
        Frozen (diverged) runs: row 0 the agent's, row 1 the baseline's.
    """

    def __init__(self, sim, scheme: str, num_runs: int,
                 baseline: GainSet | NormOptimalWeights | None = None, contour: str = "exact",
                 bands_hz=(), keep_trials: bool = False, baseline_scheme: str = "ilc") -> None:
        if contour not in CONTOURS:
            raise ValueError(f"contour must be 'exact' or 'linear', got {contour!r}")
        if baseline_scheme not in scheme_names(baseline=True):
            raise ValueError(f"unknown baseline scheme {baseline_scheme!r}; choose one of "
                             f"{', '.join(scheme_names(baseline=True))}")
        want = get_scheme(baseline_scheme).params_type
        if baseline is not None and not isinstance(baseline, want):
            raise ValueError(f"a {baseline_scheme} baseline needs "
                             f"{'NormOptimalWeights' if want is NormOptimalWeights else 'a GainSet'}"
                             f", got {type(baseline).__name__}")
        self.sim = sim
        law = get_scheme(scheme)
        self.scheme = law.name
        #: the norm-optimal laws (``noilc``): solved in Python on the batch path
        self.norm_optimal = law.norm_optimal
        self.code = law.code
        self.contour = contour
        self.R = R = int(num_runs)
        n = sim.n
        self.path, self.band_weights = _path_record(sim, bands_hz)
        #: the baseline's law, the second law of the engine's records
        self.base = BaselineLaw.of(baseline_scheme, baseline, sim, R)
        #: whether a step is one fused compiled call (``fused.fused_step``; every path kind,
        #: exact contour, PD-type laws); else the batch path over the pieces (compiled or not, as
        #: ``sim.fast`` says)
        self.fused = (bool(sim.fast) and HAVE_FUSED and self.path.kind >= 0 and contour == "exact"
                      and not self.norm_optimal and self.base.weights is None)
        if self.norm_optimal or self.base.weights is not None:
            self._processes = nominal_processes(sim.model)
        self.paired = baseline is not None
        rb = R if self.paired else 0
        rt = R if keep_trials else 0
        width = self.path.hi - self.path.lo
        self.state = State(np.zeros((R, 2, n)), np.zeros((R, 2, n + 1)), np.zeros((R, n + 1)),
                           np.zeros((R, 2, n + 1)), np.zeros((rb, 2, n)), np.zeros((rb, 2, n + 1)),
                           np.zeros((R, 2, width)), np.zeros((rt, 2, n + 1)), np.zeros((rt, 2, n)))
        nz = sim.task.noise
        self.noise = Noise(np.zeros((R, 2, 4), dtype=np.uint64), float(nz.measurement_std_um),
                           float(nz.disturbance_std_v))
        self._streams: list[NoiseStream | None] = [None] * R
        self.flags = np.zeros((2, R), dtype=bool)
        self._all = np.arange(R)
        trials_per_run = 2 if self.paired else 1
        self._held = Outputs.empty(trials_per_run * R, R, self.band_weights.shape[1])
        self._learning = False  # whether the last step was a learning iteration (not PI-only)
        #: whether a fused step goes over Numba's threads or stays on the calling thread (the
        #: faster, measured step by step; ``threads.ThreadChoice``, ``STAGE_ENV_THREADS``)
        self.threads = ThreadChoice()
        self._scratch: Scratch | None = None  # the fused step's work arrays (``_work``)
        self._scratch_one: Scratch | None = None
        self._room: dict[int, int] = {}  # samples of Q's extension to make room for, by Q order
        self._weights: list[NormOptimalWeights] | None = None
        #: each run's learning iterations so far (the PI-only trial is 0): what the step
        #: ``gains.learning_gain`` of an iteration-varying law reads
        self.iterations = np.zeros(R, dtype=np.int64)
        #: the baseline law's ``decay_iteration`` (0: the constant law)
        self._base_decay = int(getattr(self.base.params, "decay_iteration", 0) or 0)
        self._ones = np.ones(R)  # the constant laws' steps (read only)

    @property
    def baseline(self) -> GainSet | NormOptimalWeights | None:
        """The baseline's parameters (None: no baseline)."""
        return self.base.params

    @property
    def baseline_scheme(self) -> str:
        return self.base.scheme

    @property
    def nbands(self) -> int:
        return self.band_weights.shape[1]

    def start(self, idx: np.ndarray, seeds) -> Outputs:
        """Start runs ``idx`` with noise seeds ``seeds`` (the state zeroed, the flags cleared)
        and simulate their PI-only first trial (agent and baseline alike)."""
        idx = np.asarray(idx, dtype=np.int64)
        seeds = [int(s) for s in seeds]
        if len(seeds) != len(idx):
            raise ValueError(f"start got {len(seeds)} seeds for {len(idx)} runs")
        self.noise.pcg[idx] = pcg64_spawn_array(seeds)
        if not self.sim.fast:
            for i, s in zip(idx.tolist(), seeds, strict=True):
                self._streams[i] = NoiseStream(s)
        for arr in self.state:
            if arr.shape[0]:
                arr[idx] = 0.0
        if self.base.direction is not None:
            self.base.direction[idx] = 0.0
        self.flags[:, idx] = False
        self._weights = None  # the PI-only trial: no learning law
        self._learning = False
        self.iterations[idx] = 0
        return self._advance(idx, self._no_pd_rows(len(idx)), -1, 2)

    def step(self, idx: np.ndarray, g: np.ndarray, q_order: int, out: Outputs | None = None,
             decay: np.ndarray | None = None) -> Outputs:
        """One learning iteration of runs ``idx`` with gain rows ``g (len(idx), GAIN_ROW)``
        (``params.gain_row``) and Q order ``q_order`` (for the norm-optimal schemes: weight
        rows ``(len(idx), len(WEIGHT_KEYS))``, ``NormOptimalWeights.row``, their Q in the row);
        ``out``: the outputs of
        an earlier step of as many runs to write over (a caller that copies them out), else
        new ones; ``decay (len(idx),)``: each run's ``decay_iteration`` (the iteration-varying
        law, ``gains.learning_gain``; default 0, the constant law). The baseline's is its own
        parameters'."""
        idx = np.asarray(idx, dtype=np.int64)
        g = np.ascontiguousarray(g, dtype=float)
        self._learning = True
        self.iterations[idx] += 1
        if decay is None and not self._base_decay:  # the constant laws: every step 1
            relax = relax_base = None
        else:
            its = self.iterations[idx]
            relax = learning_gain(0 if decay is None else np.asarray(decay), its) * np.ones(len(idx))
            relax_base = learning_gain(self._base_decay, its) * np.ones(len(idx))
        if self.norm_optimal:
            self._weights = [NormOptimalWeights(*row[:7], q_order=int(row[7]))  # validated
                             for row in g.tolist()]
            return self._advance(idx, self._no_pd_rows(len(idx)), -1, 2, out, relax, relax_base)
        check_cutoffs(g[:, Q_CUTOFF_HZ], self.sim.fs_hz)
        return self._advance(idx, g, self.code, int(q_order), out, relax, relax_base)

    def _no_pd_rows(self, k: int) -> np.ndarray:
        """Gain rows for steps whose agent has no PD update (scheme code -1: the PI-only trial,
        the norm-optimal laws): zeros, with a valid Q cutoff for the unused Q design."""
        g = np.zeros((k, GAIN_ROW))
        g[:, Q_CUTOFF_HZ] = self.base.gains.q_cutoff_hz
        return g

    def _advance(self, idx, g, code, q_order, out=None, relax=None, relax_base=None) -> Outputs:
        k = len(idx)
        relax = self._ones[:k] if relax is None else relax  # k <= R: runs of this engine
        relax_base = self._ones[:k] if relax_base is None else relax_base
        trials_per_run = 2 if self.paired else 1
        if k == self.R and (k == 1 or (idx == self._all).all()):  # every run: views, no copies
            batch = Batch(idx, self.flags[0], self.flags[1])
        else:
            batch = Batch(idx, self.flags[0, idx], self.flags[1, idx])
        laws = Laws(code, g, q_order, float(self.sim.fs_hz), self.sim.q_period, self.paired,
                    *self.base.laws_fields, relax, relax_base)
        if out is None or out.contour_rms_measured_um.shape[0] != k:
            out = Outputs.empty(trials_per_run * k, k, self.nbands)
        if self.fused:
            parallel = self.threads.parallel()
            t0 = time.perf_counter()
            if fused_step(self.sim.plant, self.path, laws, self.noise, self.state, batch, out,
                          self._held, self.flags, self._work(q_order, parallel)) == parallel:
                self.threads.record(parallel, time.perf_counter() - t0, k)
        else:
            self._batch_step(laws, batch, out)
            settle(batch, out, self.flags, self.state, self._held)
        return out

    def _work(self, q_order: int, parallel: bool) -> Scratch:
        """The fused step's work arrays (``records.Scratch``): one slot per Numba thread, or
        its first slot alone for a step on the calling thread (``parallel`` False). Made at
        the first step and again when Numba's thread count changes or a Q order needs more
        room: room for Q's extension at 100 Hz (the action map's lowest cutoff; a longer one
        is allocated by the step) for the step's or the baseline's order."""
        threads = numba.get_num_threads()
        room = self._room.get(q_order)
        if room is None:
            order = max(int(q_order), int(self.base.laws_fields[3].shape[0]), 1)
            room = self._room[q_order] = (int(pad_length(order))
                                          + int(tail_length(100.0, order, float(self.sim.fs_hz))))
        sc = self._scratch
        if sc is None or sc.uff.shape[0] != threads or sc.ext.shape[1] < self.sim.n + room:
            self._scratch = sc = Scratch.empty(threads, self.sim.n, self.path.hi - self.path.lo,
                                               room, self.noise.dist_std > 0.0)
            self._scratch_one = Scratch(*(a[:1] for a in sc))
        return sc if parallel else self._scratch_one

    # --- the batch path --------------------------------------------------------------------
    def _batch_step(self, laws: Laws, batch: Batch, out: Outputs) -> None:
        """The step by separate batch calls: inputs, trials, contour errors, metrics, state."""
        sim, st = self.sim, self.state
        idx = batch.idx
        k = len(idx)
        trials_per_run = 2 if laws.paired else 1
        n = sim.n
        lo, hi = self.path.lo, self.path.hi
        uff = np.empty((trials_per_run * k, 2, n))
        nz = np.empty((k, 2, n + 1))
        dz = np.zeros((k, 2, n))
        if sim.fast:
            _batch_inputs(laws, self.noise, st, batch, uff, nz, dz)
        else:
            self._reference_inputs(laws, batch, uff, nz, dz)
        if self.norm_optimal and self._weights is not None:
            self._norm_optimal_inputs(batch, uff)
        if laws.paired and self.base.weights is not None and self._learning:
            self._norm_optimal_baseline(batch, uff[k:])
        self._relax(laws, batch, uff)
        noise = np.concatenate([nz] * trials_per_run)
        dist = np.concatenate([dz] * trials_per_run) if self.noise.dist_std > 0 else np.zeros((0, 2, n))
        y = np.empty((trials_per_run * k, 2, n + 1))
        volt = np.empty((trials_per_run * k, 2, n))
        run_trials(sim.plant, sim.reference, TrialIO(uff, noise, dist, y, volt, out.saturated), sim.fast)
        meas = y[:k] + nz
        ce = contour_error(sim.path, meas, fast=sim.fast)
        eps_w = contour_error(sim.path, y[..., lo:hi], fast=sim.fast).eps
        metrics_rows(self.path, y, meas, volt, np.ascontiguousarray(eps_w), ce.eps, out)
        for j, r in enumerate(idx.tolist()):
            out.update_rms_v[j], out.learned_rms_v[j] = update_rms_kernel(uff[j], st.u[r])
        st.u[idx] = uff[:k]
        e = sim.reference - meas
        if self.contour == "linear":
            eps, direction = linear_contour_error(sim.normal, e), np.broadcast_to(sim.normal, e.shape)
        else:
            eps, direction = ce.eps, ce.direction
        keep = ~batch.frozen
        rows = idx[keep]
        st.e[rows] = e[keep]
        st.eps[rows] = eps[keep]
        st.direction[rows] = direction[keep]
        st.last_pos[rows] = y[:k][keep][..., lo:hi]
        if st.position.shape[0]:
            st.position[rows] = y[:k][keep]
            st.voltage[rows] = volt[:k][keep]
        if laws.paired:
            st.u_base[idx] = uff[k:]
            kb = ~batch.baseline_frozen
            meas_base = y[k:] + nz
            st.e_base[idx[kb]] = (sim.reference - meas_base)[kb]
            if self.base.direction is not None:
                if self.contour == "linear":
                    self.base.direction[idx[kb]] = sim.normal
                else:
                    d_base = contour_error(sim.path, meas_base, fast=sim.fast).direction
                    self.base.direction[idx[kb]] = d_base[kb]

    def _relax(self, laws: Laws, batch: Batch, uff) -> None:
        """The iteration-varying law's step (``gains.relax``) on the batch path's inputs
        ``uff``: agent rows ``j``, baseline rows ``k + j``, each from its run's last input (the
        fused step does the same in its kernel, ``fused._relax_row``)."""
        st = self.state
        k = len(batch.idx)
        for j, r in enumerate(batch.idx.tolist()):
            if laws.relax[j] != 1.0 and not batch.frozen[j]:
                uff[j] = relax(st.u[r], uff[j], laws.relax[j])
            if laws.paired and laws.relax_base[j] != 1.0 and not batch.baseline_frozen[j]:
                uff[k + j] = relax(st.u_base[r], uff[k + j], laws.relax_base[j])

    def _norm_optimal_inputs(self, batch: Batch, uff) -> None:
        """The agent rows of ``uff`` by the norm-optimal law (``noilc.norm_optimal_update``) of
        each run that is not frozen, from its last trial's measured error and contour direction
        (samples 1 ... N) on the nominal lifted model, with its weights."""
        st = self.state

        def row(j: int, r: int) -> None:
            uff[j] = norm_optimal_update(self.scheme, self._processes, st.u[r], st.e[r][:, 1:],
                                         st.direction[r][:, 1:], self._weights[j], self.sim.fs_hz,
                                         self.sim.q_period)

        for j, r in enumerate(batch.idx.tolist()):
            if not batch.frozen[j]:
                row(j, r)

    def _norm_optimal_baseline(self, batch: Batch, ub) -> None:
        """The baseline rows ``ub`` by the norm-optimal baseline law (``baseline_scheme``) of
        each run whose baseline is not frozen, from its last trial (as ``_norm_optimal_inputs``)."""
        st = self.state

        def row(j: int, r: int) -> None:
            direction = None if self.base.direction is None else self.base.direction[r][:, 1:]
            ub[j] = 0.0 if batch.baseline_frozen[j] else norm_optimal_update(
                self.baseline_scheme, self._processes, st.u_base[r], st.e_base[r][:, 1:],
                direction, self.base.weights, self.sim.fs_hz, self.sim.q_period)

        for j, r in enumerate(batch.idx.tolist()):
            row(j, r)

    def _reference_inputs(self, laws: Laws, batch: Batch, uff, nz, dz) -> None:
        """The batch path's inputs by the plain references: ``schemes.learning_update``'s NumPy
        operations and NumPy's generators for the noise."""
        st, sim = self.state, self.sim
        idx = batch.idx
        k = len(idx)
        for j, r in enumerate(idx.tolist()):
            if batch.frozen[j] or laws.scheme < 0:
                uff[j] = 0.0
            else:
                gains = array_to_gains(laws.g[j], self.scheme, laws.q_order)
                uff[j] = learning_update(self.scheme, gains, st.u[r], st.e[r], st.eps[r],
                                         st.direction[r], fast=False, fs_hz=sim.fs_hz,
                                         period=sim.q_period)
        if laws.paired:
            uff[k:] = learning_update("ilc", self.base.gains, st.u_base[idx], st.e_base[idx],
                                      st.eps[idx], st.direction[idx], fast=False, fs_hz=sim.fs_hz,
                                      period=sim.q_period)
            uff[k:][batch.baseline_frozen] = 0.0
        nz[:], d = sim.draw_noise([self._streams[r] for r in idx.tolist()])
        dz[:] = d


def _batch_inputs_loop(laws, noise, state, batch, uff, nz, dz):
    """The inputs of every run of ``batch`` (``fused._run_inputs``: update, Q, noise), row by
    row, for the batch path: ``uff (T, 2, N)`` agent rows ``j``, baseline rows ``k + j``."""
    k = batch.idx.shape[0]
    trials_per_run = 2 if laws.paired else 1
    n = uff.shape[2]
    v = np.empty((trials_per_run, 2, n))
    u2 = np.empty((trials_per_run, 2, n))
    q = np.zeros((1, 3, laws.q_order + 1))
    ext16, ext1 = np.empty((0, 16)), np.empty(0)  # the Q filter's scratch: allocated per row
    for j in range(k):
        run_inputs_kernel(j, laws, noise, state, batch, v, q[0], nz[j], dz[j])
        group_q_kernel(laws, j, 1, trials_per_run, q, v, u2, False, ext16, ext1)
        for t in range(trials_per_run):
            uff[j + t * k] = u2[t]


_batch_inputs = numba.njit(cache=True, nogil=True)(_batch_inputs_loop)
