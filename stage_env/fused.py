"""The learning engine's step in one compiled call: learning update, Q filter, noise, the
trials, contour errors and window metrics of every run, the runs spread over threads.

``fused_step(plant, path, laws, noise, state, batch, out)`` (the records of
``stage_env.records``) does what ``LearningEngine``'s batch path does by separate calls, with the
same arithmetic in the same order, run by run: the update of each run's learned input
(``schemes.update_row``; and of its lockstep ILC baseline's where ``laws.paired``) and its
zero-phase Q filter (``qfilter.filtfilt_row``; 8 rows at a time for Q of order 2 or 4), the gauge
noise and disturbance drawn from the run's own PCG64 state words
(``seeding.pcg64_standard_normal``: NumPy's numbers; agent and baseline share them), the
trials (``trial._trial_loop``), the exact contour error of the agent's measured positions
(the next update reads it) and of the true positions over the window, the window metrics
(``_trial_metrics``), the measured contour error's band RMS (``_band_rms``) and the size of the
update (``_update_rms``).

The runs go in groups of one block of ``trial.LANE_TRIALS`` (8) trials: 4 runs with their
baselines, or 8 runs. Threads claim groups one at a time from both ends of the batch
(``_fused_parallel_loop``). A last group of fewer runs fills its free trials with copies whose
results are dropped (eight lanes cost what two scalar trials cost). The tests hold this path to
the batch path.

Path kinds: ``PATH_CIRCLE``, ``PATH_SQUARE`` and ``PATH_POLYLINE`` (Lissajous figures, sampled
paths), each with its compiled nearest-point kernel in ``contour``.
"""

from __future__ import annotations

import numba
import numpy as np

from .contour import circle_kernel, circle_lanes_kernel, polyline_kernel, square_kernel
from .lanes import fetch_add, load8, load8_at, select_ge8, splat8, store8_at, store_column8
from .metrics import (
    DIVERGENCE_LIMIT_UM,
    DIVERGENCE_LIMIT_V,
    band_rms_kernel,
    measured_metrics_kernel,
    trial_metrics_kernel,
    update_rms_kernel,
)
from .params import Q_CUTOFF_HZ
from .qfilter import biquad, butter_rows, filtfilt_row, pad_length, quartic, tail_length, tail_point
from .records import TrialIO
from .schemes import update_row
from .seeding import HAVE_PCG64_KERNEL, pcg64_standard_normal
from .trial import LANE_TRIALS, trial_general_kernel, trial_lanes_kernel

#: Path kinds the fused kernel knows (every path of ``trajectory``: Lissajous figures and
#: sampled paths are polylines).
PATH_CIRCLE = 0
PATH_SQUARE = 1
PATH_POLYLINE = 2
#: Batches of at least this many runs are spread over threads.
PARALLEL_MIN_RUNS = 4
#: The 8-lane Q filter runs all 16 rows of a group, real or not, at the cost of about 4 rows
#: one by one (n = 500, the periodic tail of an 800 Hz Q: 24 us against 5.8 us a row for order
#: 4, 17 against 4.8 for order 2, each the mean of 2,000 calls in a compiled loop on the
#: 2-core VM of benchmarks/README): a group with fewer trials than this (2 rows each) filters
#: its rows one by one.
LANE_Q_MIN_TRIALS = 3

_inline = numba.njit(cache=True, nogil=True, inline="always")
_compiled = numba.njit(cache=True, nogil=True)


def _lane_pair_loop(four, filters, sa, sb, za, zb):
    """One sample of the two lane vectors' filters (``_filtfilt16``): ``filters = (numerator a,
    denominator a, numerator b, denominator b)`` as order-4 tuples (order 2 in their first
    entries), inputs ``sa``, ``sb``, states ``za``, ``zb`` (4 each); returns ``(ya, yb, za',
    zb')`` by ``qfilter.quartic`` or, for order 2, ``qfilter.biquad``."""
    ba, aa, bb, ab = filters
    if four:
        ya, za = quartic(ba, aa, sa, za)
        yb, zb = quartic(bb, ab, sb, zb)
        return ya, yb, za, zb
    ya, za0, za1 = biquad(ba[0], ba[1], ba[2], aa[0], aa[1], sa, za[0], za[1])
    yb, zb0, zb1 = biquad(bb[0], bb[1], bb[2], ab[0], ab[1], sb, zb[0], zb[1])
    return ya, yb, (za0, za1, za[2], za[3]), (zb0, zb1, zb[2], zb[3])


_lane_pair = _inline(_lane_pair_loop)


def _extend16(x, left, right, period, ext):
    """``qfilter.extend`` of the 16 rows of ``x (16, N)`` into the columns of ``ext (left + N +
    right, 16)``, sample by sample (row ``r`` of the extension is column ``r``): the same
    arithmetic. The trial goes in first, 4 samples of a row at a time; the mirrored start and
    the end then read it from ``ext``, 16 rows side by side, the periodic tail's interpolation
    nodes and weights (``qfilter.tail_point``) found once for all rows."""
    n = x.shape[1]
    body = n - n % 4
    for kb in range(0, body, 4):
        for r in range(16):
            a0, a1, a2, a3 = x[r, kb], x[r, kb + 1], x[r, kb + 2], x[r, kb + 3]
            ext[left + kb, r] = a0
            ext[left + kb + 1, r] = a1
            ext[left + kb + 2, r] = a2
            ext[left + kb + 3, r] = a3
    for k in range(body, n):
        for r in range(16):
            ext[left + k, r] = x[r, k]
    for k in range(left):  # x[left - k]
        src = ext[2 * left - k]
        dst = ext[k]
        store8_at(dst, 0, load8_at(src, 0))
        store8_at(dst, 8, load8_at(src, 8))
    if period > 0.0:
        for k in range(right):
            i, w0, w1, w2, w3 = tail_point(n, k, period)
            v0, v1, v2, v3 = splat8(w0), splat8(w1), splat8(w2), splat8(w3)
            e0, e1, e2, e3 = ext[left + i], ext[left + i + 1], ext[left + i + 2], ext[left + i + 3]
            dst = ext[left + n + k]
            store8_at(dst, 0, v0 * load8_at(e0, 0) + v1 * load8_at(e1, 0) + v2 * load8_at(e2, 0)
                      + v3 * load8_at(e3, 0))
            store8_at(dst, 8, v0 * load8_at(e0, 8) + v1 * load8_at(e1, 8) + v2 * load8_at(e2, 8)
                      + v3 * load8_at(e3, 8))
    else:
        for k in range(right):  # x[n - 2 - k]
            src = ext[left + n - 2 - k]
            dst = ext[left + n + k]
            store8_at(dst, 0, load8_at(src, 0))
            store8_at(dst, 8, load8_at(src, 8))


def _filtfilt16(coef, order, left, tails, period, x, ext, out):
    """``qfilter.filtfilt_row`` of the 16 rows of ``x (16, N)`` for filters of ``order`` 2 or 4,
    row ``i`` with ``coef[:, i]`` = (b0 ... b_order, a1 ... a_order, zi0 ... zi_order-1) and the
    extension ``(left, tails[i], period)``: the rows as two vectors of 8 lanes, each lane with
    the arithmetic of ``filtfilt_row`` in its order (``qfilter.biquad``, ``qfilter.quartic``),
    so the same numbers bit for bit. ``ext``: scratch ``(N + left + max(tails), 16)``, a sample
    of the 16 extended rows a row of it, so that each step loads and stores two contiguous lane
    vectors. Every row is extended to the longest tail (the periodic extension of a shorter one
    is the same samples, and a mirrored end has one length for all); a lane's backward pass
    starts where its own extension ends, and below the earliest such start no lane restarts.
    Writes ``out (16, N)``: the backward pass's samples of the trial, as they come."""
    n = x.shape[1]
    longest = first = tails[0]
    for r in range(1, 16):
        longest = max(longest, tails[r])
        first = min(first, tails[r])
    ln = n + left + longest
    first_start = left + n + first - 1  # the earliest lane start of the backward pass
    starts = np.empty(16)
    for r in range(16):
        starts[r] = float(left + n + tails[r] - 1)
    _extend16(x, left, longest, period, ext)
    four = order == 4
    lo, hi = coef[:, 0:8], coef[:, 8:16]
    m = order
    # per lane vector (rows 0-7: a, 8-15: b) the numerator (m + 1), a1 ... am and zi (m); order
    # 2 keeps its numbers in the first three, two and two entries of the order-4 tuples (the
    # rest zero, unused)
    zero = splat8(0.0)
    ba = (load8(lo[0]), load8(lo[1]), load8(lo[2]), zero, zero)
    bb = (load8(hi[0]), load8(hi[1]), load8(hi[2]), zero, zero)
    aa = (load8(lo[m + 1]), load8(lo[m + 2]), zero, zero)
    ab = (load8(hi[m + 1]), load8(hi[m + 2]), zero, zero)
    ia = (load8(lo[2 * m + 1]), load8(lo[2 * m + 2]), zero, zero)
    ib = (load8(hi[2 * m + 1]), load8(hi[2 * m + 2]), zero, zero)
    if four:
        ba = (ba[0], ba[1], ba[2], load8(lo[3]), load8(lo[4]))
        bb = (bb[0], bb[1], bb[2], load8(hi[3]), load8(hi[4]))
        aa = (aa[0], aa[1], load8(lo[m + 3]), load8(lo[m + 4]))
        ab = (ab[0], ab[1], load8(hi[m + 3]), load8(hi[m + 4]))
        ia = (ia[0], ia[1], load8(lo[2 * m + 3]), load8(lo[2 * m + 4]))
        ib = (ib[0], ib[1], load8(hi[2 * m + 3]), load8(hi[2 * m + 4]))
    filters = (ba, aa, bb, ab)
    sa = load8_at(ext[0], 0)
    sb = load8_at(ext[0], 8)
    za = (ia[0] * sa, ia[1] * sa, ia[2] * sa, ia[3] * sa)
    zb = (ib[0] * sb, ib[1] * sb, ib[2] * sb, ib[3] * sb)
    for k in range(ln):  # forward over the extended rows, in place
        e = ext[k]
        ya, yb, za, zb = _lane_pair(four, filters, load8_at(e, 0), load8_at(e, 8), za, zb)
        store8_at(e, 0, ya)
        store8_at(e, 8, yb)
    oa, ob = out[0:8], out[8:16]
    st_a, st_b = load8(starts[0:8]), load8(starts[8:16])
    for k in range(ln - 1, first_start - 1, -1):  # backward: each lane (re)starts from zi * x
        kv = splat8(float(k))                      # until its own start
        e = ext[k]
        sa = load8_at(e, 0)
        sb = load8_at(e, 8)
        za = (select_ge8(kv, st_a, ia[0] * sa, za[0]), select_ge8(kv, st_a, ia[1] * sa, za[1]),
              select_ge8(kv, st_a, ia[2] * sa, za[2]), select_ge8(kv, st_a, ia[3] * sa, za[3]))
        zb = (select_ge8(kv, st_b, ib[0] * sb, zb[0]), select_ge8(kv, st_b, ib[1] * sb, zb[1]),
              select_ge8(kv, st_b, ib[2] * sb, zb[2]), select_ge8(kv, st_b, ib[3] * sb, zb[3]))
        ya, yb, za, zb = _lane_pair(four, filters, sa, sb, za, zb)
        if left <= k < left + n:
            store_column8(oa, k - left, ya)
            store_column8(ob, k - left, yb)
    for k in range(first_start - 1, left + n - 1, -1):  # the rest of the tail: every lane running
        e = ext[k]
        ya, yb, za, zb = _lane_pair(four, filters, load8_at(e, 0), load8_at(e, 8), za, zb)
    # the trial's samples; the left pad before them gives no output, so the pass stops there
    for k in range(min(first_start, left + n) - 1, left - 1, -1):
        e = ext[k]
        ya, yb, za, zb = _lane_pair(four, filters, load8_at(e, 0), load8_at(e, 8), za, zb)
        store_column8(oa, k - left, ya)
        store_column8(ob, k - left, yb)


def _run_inputs(j, laws, noise, state, batch, v, q, nz, dz):
    """Run ``batch.idx[j]``'s updates before Q into ``v (tp, 2, N)`` (agent row 0, baseline row
    1 where paired; zeros for a frozen run), its Q filter into ``q (3, order + 1)`` (b, a, zi),
    and its gauge noise ``nz (2, N + 1)`` and disturbance ``dz (2, N)`` (left alone when there
    is none), which agent and baseline share."""
    r = batch.idx[j]
    order = laws.q_order
    butter_rows(laws.g[j, Q_CUTOFF_HZ:Q_CUTOFF_HZ + 1], order, laws.fs, q[0:1], q[1:2], q[2:3, :order])
    ts = 1.0 / laws.fs
    if batch.frozen[j] or laws.scheme < 0:
        v[0] = 0.0
    else:
        update_row(laws.scheme, laws.g[j], state.u[r], state.e[r], state.eps[r],
                      state.direction[r], ts, v[0])
    if laws.paired:
        if batch.baseline_frozen[j]:
            v[1] = 0.0
        else:
            update_row(0, laws.g_base, state.u_base[r], state.e_base[r], state.eps[r],
                          state.direction[r], ts, v[1])
    if noise.meas_std > 0.0:
        pcg64_standard_normal(noise.pcg[r, 0], nz, noise.meas_std)
    else:
        nz[:] = 0.0
    if noise.dist_std > 0.0:
        pcg64_standard_normal(noise.pcg[r, 1], dz, noise.dist_std)


def _group_q(laws, j0, m, tp, q, v, uff, lanes, ext16, ext1):
    """The zero-phase Q filter of the updates ``v (tp m, 2, N)`` of runs ``j0 ... j0 + m - 1``
    into ``uff``: trial row ``t`` of run ``t // tp`` with the run's Q (``q (runs, 3, order +
    1)``, the extension of its cutoff, ``qfilter.q_ends``) or, for a baseline row, the
    baseline's; with ``lanes`` (a group of 8 trial rows) all 16 rows at once when every filter
    is of order 2 or 4 (``_filtfilt16``) and the group has ``LANE_Q_MIN_TRIALS`` real trials,
    else row by row. ``ext16 (L, 16)``, ``ext1 (L,)``: the extended rows' scratch (``Scratch``),
    replaced by new arrays where the extension needs more than ``L`` samples."""
    n = v.shape[2]
    order = laws.q_order
    left = pad_length(order)
    period = laws.period
    tails = np.empty(m, dtype=np.int64)
    for run in range(m):
        tails[run] = tail_length(laws.g[j0 + run, Q_CUTOFF_HZ], order, laws.fs) if period > 0 else left
    if (lanes and tp * m >= LANE_Q_MIN_TRIALS and order in (2, 4)
            and (not laws.paired or (laws.base_qzi.shape[0] == order and laws.base_qends[0] == left))):
        coef = np.empty((3 * order + 1, 16))
        rows_tail = np.empty(16, dtype=np.int64)
        for c in range(16):
            trial = c // 2
            run = min(trial // tp, m - 1)
            base = tp == 2 and trial % 2 == 1
            rows_tail[c] = int(laws.base_qends[1]) if base else tails[run]
            for i in range(order + 1):
                coef[i, c] = laws.base_qb[i] if base else q[run, 0, i]
            for i in range(order):
                coef[order + 1 + i, c] = laws.base_qa[i + 1] if base else q[run, 1, i + 1]
                coef[2 * order + 1 + i, c] = laws.base_qzi[i] if base else q[run, 2, i]
        longest = 0
        for c in range(16):
            if rows_tail[c] > longest:
                longest = rows_tail[c]
        ext = ext16 if ext16.shape[0] >= n + left + longest else np.empty((n + left + longest, 16))
        _filtfilt16_c(coef, order, left, rows_tail, period, v.reshape(16, n), ext, uff.reshape(16, n))
        return
    base_ends = (int(laws.base_qends[0]), int(laws.base_qends[1]), laws.base_qends[2])
    longest = base_ends[0] + base_ends[1]
    for run in range(m):
        if left + tails[run] > longest:
            longest = left + tails[run]
    ext = ext1 if ext1.shape[0] >= n + longest else np.empty(n + longest)
    z = np.empty(max(order, laws.base_qzi.shape[0]))
    for trial in range(tp * m):
        run = trial // tp
        for a in range(2):
            if tp == 2 and trial % 2 == 1:
                filtfilt_row(laws.base_qb, laws.base_qa, laws.base_qzi, base_ends, v[trial, a], ext, z,
                             uff[trial, a])
            else:
                filtfilt_row(q[run, 0], q[run, 1], q[run, 2, :order], (left, tails[run], period),
                             v[trial, a], ext, z, uff[trial, a])


def _run_outputs(j, path, laws, state, batch, io, nz, out, sc, w):
    """Run ``batch.idx[j]``'s contour errors, metrics and next learning state from its trials
    ``io`` (``records.TrialIO`` of its ``tp`` trials, agent first; ``nz (2, N + 1)``: the gauge
    noise they share). Metrics rows: ``j`` for the agent, ``k + j`` for its baseline. ``sc``,
    ``w``: the work arrays (``records.Scratch``) and the thread's slot in them."""
    k = batch.idx.shape[0]
    r = batch.idx[j]
    lo, hi = path.lo, path.hi
    ref = path.ref
    y = io.y
    tp = y.shape[0]
    n = io.uff.shape[2]
    width = hi - lo
    meas = sc.meas[w]
    for a in range(2):
        m, ya, na = meas[0, a], y[0, a], nz[a]
        for t in range(n + 1):
            m[t] = ya[t] + na[t]
    frozen = batch.frozen[j]
    if frozen:  # a frozen run keeps its state: its contour errors go to scratch
        eps_m = sc.eps_m[w]
        dir_m = sc.dir_m[w]
    else:  # straight into the learning state, which the next update reads
        eps_m = state.eps[r:r + 1]
        dir_m = state.direction[r:r + 1]
    near = sc.near[w, :tp]
    eps_w = sc.eps_w[w, :tp]
    dir_w = sc.dir_w[w, :tp]
    if path.kind == PATH_CIRCLE:
        circle_kernel(path.cx, path.cy, path.size, meas, eps_m, dir_m, near[:1])
        circle_lanes_kernel(path.cx, path.cy, path.size, y[:, :, lo:hi], eps_w, dir_w,
                        near[:, :, :width])
    elif path.kind == PATH_POLYLINE:
        polyline_kernel(path, meas, eps_m, dir_m, near[:1])
        polyline_kernel(path, y[:, :, lo:hi], eps_w, dir_w, near[:, :, :width])
    else:
        square_kernel(path.cx, path.cy, path.size, meas, eps_m, dir_m, near[:1])
        square_kernel(path.cx, path.cy, path.size, y[:, :, lo:hi], eps_w, dir_w, near[:, :, :width])
    for t in range(tp):
        row = j + t * k
        trial_metrics_kernel(ref, y[t], eps_w[t], io.u[t], lo, hi, row, out)
        out.saturated[row] = io.saturated[t]
    measured_metrics_kernel(ref, meas[0], eps_m[0], io.u[0], lo, hi, j, out)
    if path.bins.shape[1] > 0:
        band_rms_kernel(eps_m[0, lo:hi], path.dft, path.bins, out.band_rms_um[j])
    out.update_rms_v[j], out.learned_rms_v[j] = update_rms_kernel(io.uff[0], state.u[r])
    # the next learning state, row by row through 1-D views (unit strides: vector loops)
    for a in range(2):
        _copy_row(io.uff[0, a], state.u[r, a])
        if tp == 2:
            _copy_row(io.uff[1, a], state.u_base[r, a])
    if not frozen:
        for a in range(2):
            e, rf, m = state.e[r, a], ref[a], meas[0, a]
            for s in range(n + 1):
                e[s] = rf[s] - m[s]
            _copy_row(y[0, a, lo:hi], state.last_pos[r, a])
        if state.position.shape[0] > 0:
            state.position[r] = y[0]
            state.voltage[r] = io.u[0]
    if tp == 2 and not batch.baseline_frozen[j]:
        for a in range(2):
            e, rf, yb, na = state.e_base[r, a], ref[a], y[1, a], nz[a]
            for s in range(n + 1):
                e[s] = rf[s] - (yb[s] + na[s])


def _copy_row(src, dst):
    """``dst[:] = src`` for two 1-D rows of one length (a plain loop: 4 % less time for a
    group's outputs than Numba's slice assignment of the 2-D rows)."""
    for s in range(src.shape[0]):
        dst[s] = src[s]


def _settle_loop(batch, out, flags, state, held):
    """Divergence after a step: a trial whose worst |tracking error| or |voltage| passes
    ``DIVERGENCE_LIMIT_UM`` / ``DIVERGENCE_LIMIT_V`` (or is not finite) freezes its run (flag
    set, learned input zeroed) and its metrics are kept in ``held`` (rows of the state: agent
    r, baseline R + r); a run frozen before the step reports those kept metrics."""
    k = batch.idx.shape[0]
    R = flags.shape[1]
    tp = out.contour_rms_um.shape[0] // k if k else 1
    for j in range(k):
        r = batch.idx[j]
        for t in range(tp):
            row = j + t * k
            hrow = r + t * R
            was = batch.frozen[j] if t == 0 else batch.baseline_frozen[j]
            if was:
                _copy_trial(held, hrow, out, row)
                if t == 0:
                    _copy_run(held, r, out, j)
            elif not (out.worst_tracking_um[row] <= DIVERGENCE_LIMIT_UM
                      and out.worst_voltage_v[row] <= DIVERGENCE_LIMIT_V):
                flags[t, r] = True
                if t == 0:
                    state.u[r] = 0.0
                else:
                    state.u_base[r] = 0.0
                _copy_trial(out, row, held, hrow)
                if t == 0:
                    _copy_run(out, j, held, r)


def _copy_trial(src, i, dst, o):
    """A trial's row ``i`` of ``src`` into row ``o`` of ``dst`` (``records.Outputs``)."""
    dst.contour_rms_um[o] = src.contour_rms_um[i]
    dst.contour_max_um[o] = src.contour_max_um[i]
    dst.worst_tracking_um[o] = src.worst_tracking_um[i]
    dst.worst_voltage_v[o] = src.worst_voltage_v[i]
    dst.saturated[o] = src.saturated[i]
    dst.tracking_rms_um[o] = src.tracking_rms_um[i]


def _copy_run(src, i, dst, o):
    """A run's measured row ``i`` of ``src`` into row ``o`` of ``dst``."""
    dst.contour_rms_measured_um[o] = src.contour_rms_measured_um[i]
    dst.contour_max_measured_um[o] = src.contour_max_measured_um[i]
    dst.tracking_rms_measured_um[o] = src.tracking_rms_measured_um[i]
    dst.input_rms_v[o] = src.input_rms_v[i]
    dst.input_peak_v[o] = src.input_peak_v[i]
    dst.band_rms_um[o] = src.band_rms_um[i]
    dst.update_rms_v[o] = src.update_rms_v[i]
    dst.learned_rms_v[o] = src.learned_rms_v[i]


def _relax_row(u, x, g):
    """``x = u + g (x - u)`` in place, ``u``, ``x (2, N)``: ``gains.relax`` (the same
    operations, so the fused and batch paths give the same numbers)."""
    for a in range(2):
        for i in range(x.shape[1]):
            x[a, i] = u[a, i] + g * (x[a, i] - u[a, i])


def _fused_group(gi, plant, path, laws, noise, state, batch, out, sc, w):
    """Group ``gi`` of the fused step: ``LANE_TRIALS // tp`` runs (``tp`` = 2 trials per run
    with a baseline, else 1), their trials in one call of the 8-trial vector kernel
    (``trial._trial_lanes_loop``; for plants of another state size the general kernel), in
    the work arrays of slot ``w`` of ``sc`` (``records.Scratch``: the calling thread's).
    A last group of fewer runs fills its free trial rows with copies of its first trial."""
    k = batch.idx.shape[0]
    n = state.u.shape[2]
    tp = 2 if laws.paired else 1
    per = LANE_TRIALS // tp
    j0 = per * gi
    m = min(per, k - j0)
    has_dist = noise.dist_std > 0.0
    uff = sc.uff[w]
    v = sc.v[w]
    v[tp * m:] = 0.0  # a short group's free rows (filtered, then replaced by copies)
    nz = sc.nz[w, :per]  # one row per run: agent and baseline share it
    dz = sc.dz[w, :per] if has_dist else sc.dz[w, :0]
    dscratch = sc.dz[w, 0]  # the disturbance row a run without one leaves alone
    q = np.zeros((per, 3, laws.q_order + 1))
    for t in range(m):
        run_inputs_kernel(j0 + t, laws, noise, state, batch, v[tp * t:tp * t + tp], q[t], nz[t],
                      dz[t] if has_dist else dscratch)
    group_q_kernel(laws, j0, m, tp, q, v, uff, True, sc.ext16[w], sc.ext[w])
    for t in range(m):  # the iteration-varying law's step (gains.relax), from the last inputs
        j = j0 + t
        r = batch.idx[j]
        if laws.relax[j] != 1.0 and not batch.frozen[j]:
            _relax_row(state.u[r], uff[tp * t], laws.relax[j])
        if tp == 2 and laws.relax_base[j] != 1.0 and not batch.baseline_frozen[j]:
            _relax_row(state.u_base[r], uff[tp * t + 1], laws.relax_base[j])
    for t in range(tp * m, LANE_TRIALS):
        uff[t] = uff[0]
    for t in range(m, per):
        nz[t] = nz[0]
        if has_dist:
            dz[t] = dz[0]
    y = sc.y[w]
    volt = sc.volt[w]
    sat = np.zeros(LANE_TRIALS, dtype=np.bool_)
    if plant.A.shape[1] == 4:
        trial_lanes_kernel(plant, path.ref, TrialIO(uff, nz, dz, y, volt, sat), tp == 2)
    else:  # one noise row per trial for the general kernel
        nt = np.empty((tp * m, 2, n + 1))
        dt = np.empty((tp * m if has_dist else 0, 2, n))
        for t in range(tp * m):
            nt[t] = nz[t // tp]
            if has_dist:
                dt[t] = dz[t // tp]
        trial_general_kernel(plant, path.ref, TrialIO(uff[:tp * m], nt, dt, y[:tp * m],
                                                  volt[:tp * m], sat[:tp * m]))
    for t in range(m):
        s = tp * t
        io = TrialIO(uff[s:s + tp], nz[t:t + 1], dz, y[s:s + tp], volt[s:s + tp], sat[s:s + tp])
        _run_outputs_c(j0 + t, path, laws, state, batch, io, nz[t], out, sc, w)


def _fused_serial_loop(plant, path, laws, noise, state, batch, out, held, flags, sc):
    """The fused step, group after group on the calling thread (slot 0 of ``sc``), then
    ``settle``."""
    per = LANE_TRIALS // (2 if laws.paired else 1)
    slot = np.int64(0)  # typed as the parallel loop's slots: one build of the group for both
    for gi in range((batch.idx.shape[0] + per - 1) // per):
        _fused_group_c(np.int64(gi), plant, path, laws, noise, state, batch, out, sc, slot)
    _settle_c(batch, out, flags, state, held)


def _fused_parallel_loop(plant, path, laws, noise, state, batch, out, held, flags, sc):
    """The fused step, the groups spread over as many of Numba's threads as ``sc`` has slots.

    The groups are handed out dynamically, from both ends: each thread claims
    one group at a time (a counter of three: claims so far, next group from the front, one
    past the next from the back; ``lanes.fetch_add``), the even threads from the front and the
    odd ones from the back. A thread that the machine slows down (a shared VM's vCPU taken
    away for a while) then does fewer groups instead of holding up the step; when the threads
    keep pace, each takes the same runs as in the last step, whose learning state is still in
    its core's cache. Each group reads and writes only its own runs' rows, so the numbers do
    not depend on which thread took it. Then ``settle``."""
    per = LANE_TRIALS // (2 if laws.paired else 1)
    ngroups = (batch.idx.shape[0] + per - 1) // per
    nthreads = sc.uff.shape[0]
    counter = np.zeros(3, dtype=np.int64)
    counter[2] = ngroups
    for w in numba.prange(min(nthreads, ngroups)):
        while fetch_add(counter[0:1], 1) < ngroups:
            if w % 2 == 0:
                gi = fetch_add(counter[1:2], 1)
            else:
                gi = fetch_add(counter[2:3], -1) - 1
            # the slot as int64 (prange's index is unsigned): the serial loop's build of the group
            _fused_group_c(np.int64(gi), plant, path, laws, noise, state, batch, out, sc, np.int64(w))
    _settle_c(batch, out, flags, state, held)


_extend16 = _inline(_extend16)
_filtfilt16_c = _compiled(_filtfilt16)
run_inputs_kernel = _compiled(_run_inputs)
group_q_kernel = _compiled(_group_q)
_run_outputs_c = _compiled(_run_outputs)
_fused_group_c = _compiled(_fused_group)
_copy_trial = _inline(_copy_trial)
_copy_row = _inline(_copy_row)
_copy_run = _inline(_copy_run)
_relax_row = _compiled(_relax_row)
_settle_c = _compiled(_settle_loop)
#: ``settle(batch, out, flags, state, held)``: a step's divergence judgement (``_settle_loop``)
settle = _settle_c
# two functions, not one compiled twice: Numba's cache keys a function by its source, so a
# parallel and a serial build of one function would share (and overwrite) one entry
_fused_parallel = numba.njit(cache=True, nogil=True, parallel=True)(_fused_parallel_loop)
_fused_serial = _compiled(_fused_serial_loop)


def fused_step(plant, path, laws, noise, state, batch, out, held, flags, scratch) -> bool:
    """One learning iteration of the runs of ``batch`` in one compiled call (the records of
    ``stage_env.records``; writes ``state`` rows ``batch.idx``, ``noise.pcg``, ``out`` and,
    through ``settle``, ``flags`` and ``held``), over as many of Numba's threads as
    ``scratch`` (``records.Scratch``, the work arrays) has slots, at most
    ``numba.get_num_threads()``: one slot keeps the step on the calling thread (the same
    numbers either way). A batch of one group, or of fewer than
    ``PARALLEL_MIN_RUNS`` runs, stays there too (waking the thread pool costs more than it
    saves), as does every batch with one Numba thread. Returns whether the step went over
    threads."""
    per = LANE_TRIALS // (2 if laws.paired else 1)
    k = batch.idx.shape[0]
    threads = scratch.uff.shape[0]
    if threads < 2 or k < PARALLEL_MIN_RUNS or k <= per:
        _fused_serial(plant, path, laws, noise, state, batch, out, held, flags, scratch)
        return False
    if threads > numba.get_num_threads():
        raise ValueError(f"scratch has {threads} slots for {numba.get_num_threads()} threads")
    _fused_parallel(plant, path, laws, noise, state, batch, out, held, flags, scratch)
    return True


#: Whether the fused step can run (a Numba whose PCG64 tables the noise kernel reads).
HAVE_FUSED = bool(HAVE_PCG64_KERNEL)
