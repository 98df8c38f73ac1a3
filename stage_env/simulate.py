"""Trials, learning runs and the noise floor.

One trial: the stage starts at rest at the path's start point (the PI integrator holding the
voltage that keeps it there), runs ``periods`` periods with PI feedback plus the learned
feedforward at the plant input, and records the true position, the measured position (true plus
gauge noise) and the actuator voltage. Samples k = 0 ... N of position, k = 0 ... N - 1 of input.
Metrics use the last ``measure_periods`` periods, samples N - n ... N - 1 (whole periods of
the reference, the convention of SPEC section 6's known answers).

The per-sample loop runs in a Numba kernel over ``(runs, 2 axes)``; ``fast=False`` runs the same
recursion in plain NumPy (the reference path the tests compare against).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .contour import ContourError, contour_error, linear_contour_error
from .feedback import closed_loop, markov_parameters
from .gains import GainSet
from .plant import coupling_matrix, discretise_nominal, discretise_truth, equilibrium_state
from .schemes import check_scheme, learning_update
from .score import ScoreSpec, judge
from .tasks import Task, load_task

#: A run is declared diverged when a tracking error exceeds this [um] (the stage's stroke is
#: 40 um), an input exceeds ``DIVERGENCE_LIMIT_V``, or a signal is not finite.
DIVERGENCE_LIMIT_UM = 100.0
DIVERGENCE_LIMIT_V = 1.0e4
#: Metrics of diverged trials are capped here so that no inf or NaN leaves the simulator.
METRIC_CAP = 1.0e6

try:  # pragma: no cover - exercised implicitly
    import numba

    _njit = numba.njit(cache=True, nogil=True)
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False
try:  # pragma: no cover - exercised implicitly
    from .lanes import (
        abs8,
        clamp8,
        flag8,
        lane,
        load8,
        pair_rows8,
        pairs8,
        rows8,
        splat8,
        store_rows8,
        swap_pairs8,
    )

    HAVE_LANES = HAVE_NUMBA
except ImportError:  # pragma: no cover - an llvmlite without vector types
    HAVE_LANES = False


def _trial_loop(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u, sat):
    """The closed-loop recursion: for 4 states per axis ``_trial_lanes_loop`` on each block of
    ``LANE_TRIALS`` trials and ``_trial4_loop`` on the rest, else ``_trial_general_loop`` (same
    arguments, same numbers)."""
    if A.shape[1] == 4:
        runs = uff.shape[0]
        full = runs - runs % LANE_TRIALS if HAVE_LANES else 0
        if full == 0:  # the arrays as given (contiguous): slices would be typed as strided
            _trial4_c(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u, sat)
            return
        for g in range(0, full, LANE_TRIALS):
            e = g + LANE_TRIALS
            _trial_lanes_c(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff[g:e], noise[g:e],
                           dist[g:e], y[g:e], u[g:e], sat[g:e])
        if full < runs:
            _trial4_c(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff[full:], noise[full:],
                      dist[full:], y[full:], u[full:], sat[full:])
    else:
        _trial_general_c(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u,
                         sat)


def _trial_general_loop(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u,
                        sat):
    """The closed-loop recursion for any state size (written scalar-wise so Numba compiles it).

    A (2, ns, ns), B (2, ns), C (2, ns): discrete axes; cpl (2, 2) output coupling; c0, c1 (2,):
    PI coefficients; ulim: |u| limit (inf: none); hyst (4,): on, a, b, g; x0 (2, ns): initial
    state; uf0 (2,): initial PI output; r (2, N+1); uff, dist (R, 2, N); noise (R, 2, N+1);
    outputs y (R, 2, N+1), u (R, 2, N), sat (R,).

    The sample loop is outside and the run loop inside: the runs' recursions are independent, so
    the CPU overlaps them (the recursion of one run is a chain of dependent multiply-adds). Each
    run's arithmetic is the same, in the same order, as if it were simulated alone.
    """
    runs = uff.shape[0]
    n = uff.shape[2]
    ns = A.shape[1]
    x = np.empty((runs, 2, ns))
    ufb = np.empty((runs, 2))
    e_prev = np.zeros((runs, 2))
    h = np.zeros((runs, 2))
    v_prev = np.empty((runs, 2))
    q = np.empty(2)
    xn = np.empty(ns)
    use_hyst = hyst[0] != 0.0
    for run in range(runs):
        for a in range(2):
            for i in range(ns):
                x[run, a, i] = x0[a, i]
            ufb[run, a] = uf0[a]
            v_prev[run, a] = uf0[a]
        sat[run] = False
    for k in range(n + 1):
        for run in range(runs):
            for a in range(2):
                s = 0.0
                for i in range(ns):
                    s += C[a, i] * x[run, a, i]
                q[a] = s
            p0 = cpl[0, 0] * q[0] + cpl[0, 1] * q[1]
            p1 = cpl[1, 0] * q[0] + cpl[1, 1] * q[1]
            y[run, 0, k] = p0
            y[run, 1, k] = p1
            if k == n:
                continue
            for a in range(2):
                pa = p0 if a == 0 else p1
                e = r[a, k] - (pa + noise[run, a, k])
                f = ufb[run, a] + c0[a] * e + c1[a] * e_prev[run, a]
                ufb[run, a] = f
                e_prev[run, a] = e
                uk = f + uff[run, a, k]
                if uk > ulim:
                    uk = ulim
                    sat[run] = True
                elif uk < -ulim:
                    uk = -ulim
                    sat[run] = True
                u[run, a, k] = uk
                veff = uk
                if use_hyst:
                    dv = uk - v_prev[run, a]
                    ha = h[run, a]
                    ha += hyst[1] * dv - hyst[2] * abs(dv) * ha - hyst[3] * dv * abs(ha)
                    h[run, a] = ha
                    v_prev[run, a] = uk
                    veff = uk - ha
                veff += dist[run, a, k]
                for i in range(ns):
                    s = B[a, i] * veff
                    for j in range(ns):
                        s += A[a, i, j] * x[run, a, j]
                    xn[i] = s
                for i in range(ns):
                    x[run, a, i] = xn[i]


def _output4(C, cpl, a0, a1, a2, a3, b0, b1, b2, b3):
    """Positions (x, y) of a run whose axis states are (a0 ... a3) and (b0 ... b3):
    ``cpl @ (C_x x_x, C_y x_y)``, the arithmetic of ``_trial_loop``."""
    qa = C[0, 0] * a0 + C[0, 1] * a1 + C[0, 2] * a2 + C[0, 3] * a3
    qb = C[1, 0] * b0 + C[1, 1] * b1 + C[1, 2] * b2 + C[1, 3] * b3
    return cpl[0, 0] * qa + cpl[0, 1] * qb, cpl[1, 0] * qa + cpl[1, 1] * qb


def _axis4(A, B, a, c0a, c1a, ulim, use_hyst, h1, h2, h3, x0, x1, x2, x3, f, ep, h, vp, p, rk,
           nk, uffk, dk):
    """Axis ``a`` of one run one sample on, for plants of 4 states per axis: PI on the measured
    error, feedforward, saturation, Bouc-Wen hysteresis, disturbance, state update; the
    operations of ``_trial_loop`` in its order (so the same numbers), on scalars.

    Returns the new state (x0, x1, x2, x3), PI output, error, hysteresis state, previous input,
    the input applied and whether it saturated."""
    e = rk - (p + nk)
    f = f + c0a * e + c1a * ep
    uk = f + uffk
    sat = False
    if uk > ulim:
        uk = ulim
        sat = True
    elif uk < -ulim:
        uk = -ulim
        sat = True
    veff = uk
    if use_hyst:
        dv = uk - vp
        h += h1 * dv - h2 * abs(dv) * h - h3 * dv * abs(h)
        vp = uk
        veff = uk - h
    veff += dk
    n0 = B[a, 0] * veff + A[a, 0, 0] * x0 + A[a, 0, 1] * x1 + A[a, 0, 2] * x2 + A[a, 0, 3] * x3
    n1 = B[a, 1] * veff + A[a, 1, 0] * x0 + A[a, 1, 1] * x1 + A[a, 1, 2] * x2 + A[a, 1, 3] * x3
    n2 = B[a, 2] * veff + A[a, 2, 0] * x0 + A[a, 2, 1] * x1 + A[a, 2, 2] * x2 + A[a, 2, 3] * x3
    n3 = B[a, 3] * veff + A[a, 3, 0] * x0 + A[a, 3, 1] * x1 + A[a, 3, 2] * x2 + A[a, 3, 3] * x3
    return n0, n1, n2, n3, f, e, h, vp, uk, sat


def _trial4_loop(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u, sat):
    """``_trial_loop`` for plants of 4 states per axis (the truth plant with its flexible mode):
    the state in scalars (registers) and two runs per sample loop, whose independent chains the
    CPU overlaps. Bit for bit the numbers of ``_trial_loop``; about twice as fast."""
    runs = uff.shape[0]
    n = uff.shape[2]
    hy = hyst[0] != 0.0
    h1 = hyst[1]
    h2 = hyst[2]
    h3 = hyst[3]
    for p in range(0, runs, 2):
        q = p + 1
        pair = q < runs
        if not pair:
            q = p  # a lone last run: its twin is skipped below
        # run p: axes (a, b); run q: axes (c, d)
        a0, a1, a2, a3 = x0[0, 0], x0[0, 1], x0[0, 2], x0[0, 3]
        b0, b1, b2, b3 = x0[1, 0], x0[1, 1], x0[1, 2], x0[1, 3]
        c0_, c1_, c2_, c3_ = a0, a1, a2, a3
        d0, d1, d2, d3 = b0, b1, b2, b3
        fa = fc = va = vc = uf0[0]
        fb = fd = vb = vd = uf0[1]
        ea = eb = ec = ed = 0.0
        ha = hb = hc = hd = 0.0
        sp = False
        sq = False
        for k in range(n + 1):
            px, py = _output4_c(C, cpl, a0, a1, a2, a3, b0, b1, b2, b3)
            y[p, 0, k] = px
            y[p, 1, k] = py
            if pair:
                pxq, pyq = _output4_c(C, cpl, c0_, c1_, c2_, c3_, d0, d1, d2, d3)
                y[q, 0, k] = pxq
                y[q, 1, k] = pyq
            if k == n:
                break
            a0, a1, a2, a3, fa, ea, ha, va, ua, s1 = _axis4_c(
                A, B, 0, c0[0], c1[0], ulim, hy, h1, h2, h3, a0, a1, a2, a3, fa, ea, ha, va, px,
                r[0, k], noise[p, 0, k], uff[p, 0, k], dist[p, 0, k])
            b0, b1, b2, b3, fb, eb, hb, vb, ub, s2 = _axis4_c(
                A, B, 1, c0[1], c1[1], ulim, hy, h1, h2, h3, b0, b1, b2, b3, fb, eb, hb, vb, py,
                r[1, k], noise[p, 1, k], uff[p, 1, k], dist[p, 1, k])
            u[p, 0, k] = ua
            u[p, 1, k] = ub
            sp = sp or s1 or s2
            if pair:
                c0_, c1_, c2_, c3_, fc, ec, hc, vc, uc, s3 = _axis4_c(
                    A, B, 0, c0[0], c1[0], ulim, hy, h1, h2, h3, c0_, c1_, c2_, c3_, fc, ec, hc,
                    vc, pxq, r[0, k], noise[q, 0, k], uff[q, 0, k], dist[q, 0, k])
                d0, d1, d2, d3, fd, ed, hd, vd, ud, s4 = _axis4_c(
                    A, B, 1, c0[1], c1[1], ulim, hy, h1, h2, h3, d0, d1, d2, d3, fd, ed, hd, vd,
                    pyq, r[1, k], noise[q, 1, k], uff[q, 1, k], dist[q, 1, k])
                u[q, 0, k] = uc
                u[q, 1, k] = ud
                sq = sq or s3 or s4
        sat[p] = sp
        if pair:
            sat[q] = sq


#: Trials per call of ``_trial_lanes_loop``: two vectors of 8 lanes (4 trials x 2 axes each).
LANE_TRIALS = 8


def _lanes_output(k0, k1, k2, k3, own, cross, x0, x1, x2, x3):
    """``_output4`` on 8 lanes (lane 2 t + a: trial t, axis a): ``C_a x`` of each lane, then the
    coupling ``cpl[a, a] q_a + cpl[a, 1 - a] q_(1 - a)`` (the scalar sum's two terms, exchanged
    for axis 1: the same number, as IEEE addition commutes)."""
    q = k0 * x0 + k1 * x1 + k2 * x2 + k3 * x3
    return own * q + cross * swap_pairs8(q)


def _lanes_advance(cst, hy, x0, x1, x2, x3, f, ep, h, vp, flags, p, rk, nk, uffk, dk):
    """``_axis4`` on 8 lanes: the same operations in the same order (``cst``: the per-lane
    constants of ``_trial_lanes_loop``); the saturation flag is kept as a lane of ``flags``."""
    (a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23, a30, a31, a32, a33,
     b0, b1, b2, b3, g0, g1, hi, lo, h1, h2, h3) = cst
    e = rk - (p + nk)
    f = f + g0 * e + g1 * ep
    uk = f + uffk
    flags = flag8(uk, hi, lo, flags)
    uk = clamp8(uk, hi, lo)
    veff = uk
    if hy:
        dv = uk - vp
        h = h + (h1 * dv - h2 * abs8(dv) * h - h3 * dv * abs8(h))
        vp = uk
        veff = uk - h
    veff = veff + dk
    n0 = b0 * veff + a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3
    n1 = b1 * veff + a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3
    n2 = b2 * veff + a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3
    n3 = b3 * veff + a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3
    return n0, n1, n2, n3, f, e, h, vp, flags, uk


def _trial_lanes_loop(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u, sat,
                      paired=False):
    """``_trial4_loop`` for exactly ``LANE_TRIALS`` (8) trials, as two vectors of 8 lanes
    (``lanes.Lanes8``; trials 0-3 and 4-7, lane 2 t + a for trial t, axis a).

    ``paired``: trials 2 i and 2 i + 1 share noise row i (``noise (4, 2, N + 1)``, ``dist
    (4, 2, N)``: an agent and its baseline under common random numbers), and ``dist`` with no
    rows means no disturbance (zeros: the same numbers as adding a row of zeros).

    The scalar kernel keeps two trials' recursions in flight and is bound by their latency;
    here 16 (trial, axis) recursions advance together in vector registers. Every operation of
    ``_trial4_loop`` is done in its order lane by lane, so the numbers are the same bit for bit
    (the tests compare the two); about three times as fast per trial."""
    n = uff.shape[2]
    hy = hyst[0] != 0.0
    rows = np.empty((36, 8))  # per-lane constants and initial state; lane l is axis l % 2
    for ln in range(8):
        a = ln % 2
        for i in range(4):
            for j in range(4):
                rows[4 * i + j, ln] = A[a, i, j]
            rows[16 + i, ln] = B[a, i]
            rows[20 + i, ln] = C[a, i]
            rows[32 + i, ln] = x0[a, i]
        rows[24, ln] = cpl[a, a]
        rows[25, ln] = cpl[a, 1 - a]
        rows[26, ln] = c0[a]
        rows[27, ln] = c1[a]
        rows[28, ln] = ulim
        rows[29, ln] = -ulim
        rows[30, ln] = uf0[a]
        rows[31, ln] = 0.0
    cst = (load8(rows[0]), load8(rows[1]), load8(rows[2]), load8(rows[3]), load8(rows[4]),
           load8(rows[5]), load8(rows[6]), load8(rows[7]), load8(rows[8]), load8(rows[9]),
           load8(rows[10]), load8(rows[11]), load8(rows[12]), load8(rows[13]), load8(rows[14]),
           load8(rows[15]), load8(rows[16]), load8(rows[17]), load8(rows[18]), load8(rows[19]),
           load8(rows[26]), load8(rows[27]), load8(rows[28]), load8(rows[29]),
           splat8(hyst[1]), splat8(hyst[2]), splat8(hyst[3]))
    k0, k1, k2, k3 = load8(rows[20]), load8(rows[21]), load8(rows[22]), load8(rows[23])
    own, cross = load8(rows[24]), load8(rows[25])
    zero = load8(rows[31])
    s0, s1, s2, s3 = load8(rows[32]), load8(rows[33]), load8(rows[34]), load8(rows[35])
    fa = fb = vpa = vpb = load8(rows[30])
    a0, a1, a2, a3 = s0, s1, s2, s3
    b0, b1, b2, b3 = s0, s1, s2, s3
    epa = epb = ha = hb = flaga = flagb = zero
    ya, yb, ua, ub, wa, wb = y[0:4], y[4:8], u[0:4], u[4:8], uff[0:4], uff[4:8]
    half = 2 if paired else 4  # noise rows per vector
    na, nb = noise[0:half], noise[half:2 * half]
    has_dist = dist.shape[0] > 0
    da, db = dist[0:half], dist[half:2 * half]
    for k in range(n + 1):
        pa = _lanes_output_c(k0, k1, k2, k3, own, cross, a0, a1, a2, a3)
        pb = _lanes_output_c(k0, k1, k2, k3, own, cross, b0, b1, b2, b3)
        store_rows8(ya, k, pa)
        store_rows8(yb, k, pb)
        if k == n:
            break
        rk = pairs8(r, k)
        if paired:
            nka, nkb = pair_rows8(na, k), pair_rows8(nb, k)
            dka = pair_rows8(da, k) if has_dist else zero
            dkb = pair_rows8(db, k) if has_dist else zero
        else:
            nka, nkb = rows8(na, k), rows8(nb, k)
            dka = rows8(da, k) if has_dist else zero
            dkb = rows8(db, k) if has_dist else zero
        a0, a1, a2, a3, fa, epa, ha, vpa, flaga, uka = _lanes_advance_c(
            cst, hy, a0, a1, a2, a3, fa, epa, ha, vpa, flaga, pa, rk, nka, rows8(wa, k), dka)
        b0, b1, b2, b3, fb, epb, hb, vpb, flagb, ukb = _lanes_advance_c(
            cst, hy, b0, b1, b2, b3, fb, epb, hb, vpb, flagb, pb, rk, nkb, rows8(wb, k), dkb)
        store_rows8(ua, k, uka)
        store_rows8(ub, k, ukb)
    for t in range(4):
        sat[t] = lane(flaga, 2 * t) != 0.0 or lane(flaga, 2 * t + 1) != 0.0
        sat[4 + t] = lane(flagb, 2 * t) != 0.0 or lane(flagb, 2 * t + 1) != 0.0


def _trial_chunks(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u, sat, nthreads,
                  group):
    """``_trial_loop`` on ``nthreads`` parallel threads, each over a contiguous share of the runs
    taken ``group`` runs at a time (a few interleaved recursions fill the pipeline; many would
    thrash the caches)."""
    runs = uff.shape[0]
    share = (runs + nthreads - 1) // nthreads
    for t in numba.prange(nthreads):
        lo = t * share
        hi = min(runs, lo + share)
        for g in range(lo, hi, group):
            e = min(hi, g + group)
            _trial_kernel(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff[g:e], noise[g:e],
                          dist[g:e], y[g:e], u[g:e], sat[g:e])


def _trial_reference(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, r, uff, noise, dist, y, u, sat):
    """The same recursion in vectorised NumPy over (runs, axes): the reference path."""
    runs, _, n = uff.shape
    x = np.broadcast_to(x0, (runs, *x0.shape)).copy()  # (R, 2, ns)
    ufb = np.broadcast_to(uf0, (runs, 2)).copy()
    e_prev = np.zeros((runs, 2))
    h = np.zeros((runs, 2))
    v_prev = ufb.copy()
    sat[:] = False
    for k in range(n + 1):
        qv = np.einsum("ai,rai->ra", C, x)
        p = qv @ cpl.T
        y[:, :, k] = p
        if k == n:
            break
        e = r[:, k] - (p + noise[:, :, k])
        ufb = ufb + c0 * e + c1 * e_prev
        e_prev = e
        uk = ufb + uff[:, :, k]
        sat |= np.any(np.abs(uk) > ulim, axis=1)
        uk = np.clip(uk, -ulim, ulim)
        u[:, :, k] = uk
        veff = uk
        if hyst[0] != 0.0:
            dv = uk - v_prev
            h = h + hyst[1] * dv - hyst[2] * np.abs(dv) * h - hyst[3] * dv * np.abs(h)
            v_prev = uk
            veff = uk - h
        veff = veff + dist[:, :, k]
        x = np.einsum("aij,raj->rai", A, x) + B[None] * veff[:, :, None]


if HAVE_NUMBA:
    _output4_c = numba.njit(cache=True, nogil=True, inline="always")(_output4)
    _axis4_c = numba.njit(cache=True, nogil=True, inline="always")(_axis4)
    _trial4_c = _njit(_trial4_loop)
    _trial_general_c = _njit(_trial_general_loop)
    _lanes_output_c = numba.njit(cache=True, nogil=True, inline="always")(_lanes_output)
    _lanes_advance_c = numba.njit(cache=True, nogil=True, inline="always")(_lanes_advance)
    _trial_lanes_c = _njit(_trial_lanes_loop)
else:  # pragma: no cover
    _output4_c, _axis4_c = _output4, _axis4
    _trial4_c, _trial_general_c = _trial4_loop, _trial_general_loop
    _trial_lanes_c = None
_trial_kernel = _njit(_trial_loop) if HAVE_NUMBA else _trial_loop
_trial_parallel = (
    numba.njit(cache=True, nogil=True, parallel=True)(_trial_chunks) if HAVE_NUMBA else None
)
#: Batches of at least this many runs are split over threads, ``RUN_GROUP`` runs at a time (one
#: call of ``_trial_lanes_loop`` for 4-state plants).
PARALLEL_MIN_RUNS = 8
RUN_GROUP = LANE_TRIALS


class NoiseStream:
    """The noise of one seed: independent generators for gauge noise and disturbance
    (``SeedSequence(seed).spawn(2)``)."""

    __slots__ = ("seed", "measurement", "disturbance")

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        meas, dist = np.random.SeedSequence(self.seed).spawn(2)
        self.measurement = np.random.Generator(np.random.PCG64(meas))
        self.disturbance = np.random.Generator(np.random.PCG64(dist))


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
        Use the compiled kernel (default) or the NumPy reference recursion.
    """

    def __init__(self, task: Task | str, fast: bool = True) -> None:
        self.task = task = load_task(task)
        self.fast = fast
        self.path = task.trajectory
        #: the sample rate and time of the trial, the feedback and the learning
        self.fs_hz = task.fs_hz
        self.ts_s = 1.0 / self.fs_hz
        self.n_period = self.path.period_samples
        self.n = task.periods * self.n_period
        self.n_measure = task.measure_periods * self.n_period
        #: reference (2, N + 1) and its left normal (K_x, K_y) (2, N + 1)
        self.reference = self.path.reference(task.periods)
        self.normal = self.path.reference_normal(task.periods)
        self.measure = slice(self.n - self.n_measure, self.n)
        truth = task.truth
        axes = discretise_truth(truth, task.nominal, self.fs_hz)
        self._A = np.ascontiguousarray(np.stack([ax.A for ax in axes]))
        self._B = np.ascontiguousarray(np.stack([ax.B for ax in axes]))
        self._C = np.ascontiguousarray(np.stack([ax.C for ax in axes]))
        self._cpl = coupling_matrix(truth)
        c0, c1 = task.feedback.coefficients()
        self._c0 = np.array([c0, c0])
        self._c1 = np.array([c1, c1])
        self._ulim = np.inf if truth.voltage_limit_v is None else float(truth.voltage_limit_v)
        self._hyst = np.array(
            [float(truth.hysteresis), truth.hysteresis_a, truth.hysteresis_b_per_v,
             truth.hysteresis_g_per_v]
        )
        # At rest at the start point: solve the coupling for the axis outputs, then each axis.
        q0 = np.linalg.solve(self._cpl, self.reference[:, 0])
        dc = [float(ax.C @ equilibrium_state(ax, 1.0)) for ax in axes]
        self._uf0 = np.array([q0[0] / dc[0], q0[1] / dc[1]])
        self._x0 = np.stack([equilibrium_state(ax, v) for ax, v in zip(axes, self._uf0, strict=True)])
        self.truth_axes = axes
        self.nominal_axes = discretise_nominal(task.nominal, self.fs_hz)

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
        noise = np.zeros((runs, 2, self.n + 1)) if noise is None else noise
        disturbance = np.zeros((runs, 2, self.n)) if disturbance is None else disturbance
        y = np.empty((runs, 2, self.n + 1))
        u = np.empty((runs, 2, self.n))
        sat = np.zeros(runs, dtype=np.bool_)
        args = (
            self._A, self._B, self._C, self._cpl, self._c0, self._c1, self._ulim, self._hyst,
            self._x0, self._uf0, self.reference, np.ascontiguousarray(uff),
            np.ascontiguousarray(noise), np.ascontiguousarray(disturbance), y, u, sat,
        )
        if not self.fast:
            _trial_reference(*args)
        elif runs >= PARALLEL_MIN_RUNS and _trial_parallel is not None:
            _trial_parallel(*args, numba.get_num_threads(), RUN_GROUP)
        else:
            for g in range(0, runs, RUN_GROUP):
                sl = slice(g, g + RUN_GROUP)
                _trial_kernel(*args[:11], args[11][sl], args[12][sl], args[13][sl], y[sl], u[sl],
                              sat[sl])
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
        """Per-run metrics over the measurement window (arrays of shape (R,) or (R, 2)).

        The exact contour error of the measured positions (whole trial) is computed once and kept
        on ``rec`` for the learning update; the true one only over the window. Non-finite or huge
        values are capped at ``METRIC_CAP`` (never NaN); ``diverged`` flags them.
        """
        m = self.measure
        lo, hi = m.start, m.stop
        rec.measured_contour = contour_error(self.path, rec.measured)
        eps_true = contour_error(self.path, rec.position[..., lo:hi]).eps
        rms_t, max_t = window_stats(eps_true, 0, hi - lo)
        rms_m, max_m = window_stats(rec.measured_contour.eps, lo, hi)
        runs = rec.position.shape[0]
        trk_rms, _ = window_stats_diff(self.reference, rec.position, lo, hi)
        u_rms, u_max = window_stats(rec.voltage.reshape(2 * runs, -1), lo, hi)
        _, worst_e = window_stats_diff(self.reference, rec.position, 0, self.n + 1)
        worst_e = worst_e.reshape(runs, 2).max(axis=1)
        _, worst_u_all = window_stats(rec.voltage.reshape(2 * runs, -1), 0, self.n)
        worst_u = worst_u_all.reshape(runs, 2).max(axis=1)
        out = {
            "contour_rms_um": rms_t,
            "contour_max_um": max_t,
            "contour_rms_measured_um": rms_m,
            "contour_max_measured_um": max_m,
            "tracking_rms_um": trk_rms.reshape(runs, 2),
            "input_rms_v": u_rms.reshape(runs, 2),
            "input_peak_v": u_max.reshape(runs, 2),
        }
        # "not <=" is also true for NaN: non-finite signals count as diverged.
        out["diverged"] = ~((worst_e <= DIVERGENCE_LIMIT_UM) & (worst_u <= DIVERGENCE_LIMIT_V))
        out["saturated"] = rec.saturated.copy()
        return out


def _window_stats_loop(x, lo, hi, rms, mx):
    """RMS and max |x| of each row of x (M, L) over samples lo ... hi - 1, capped at
    METRIC_CAP; a non-finite sample makes both the cap."""
    cap = 1.0e6
    for r in range(x.shape[0]):
        s = 0.0
        m = 0.0
        bad = False
        for k in range(lo, hi):
            v = x[r, k]
            if not np.isfinite(v):
                bad = True
                break
            a = abs(v)
            s += v * v
            if a > m:
                m = a
        if bad:
            rms[r] = cap
            mx[r] = cap
        else:
            rms[r] = min(np.sqrt(s / (hi - lo)), cap)
            mx[r] = min(m, cap)


def _window_stats_diff_loop(ref, pos, lo, hi, rms, mx):
    """``_window_stats_loop`` of ``ref - pos`` per run and axis (ref (2, L), pos (R, 2, L))."""
    cap = 1.0e6
    for r in range(pos.shape[0]):
        for a in range(2):
            s = 0.0
            m = 0.0
            bad = False
            for k in range(lo, hi):
                v = ref[a, k] - pos[r, a, k]
                if not np.isfinite(v):
                    bad = True
                    break
                s += v * v
                if abs(v) > m:
                    m = abs(v)
            i = 2 * r + a
            if bad:
                rms[i] = cap
                mx[i] = cap
            else:
                rms[i] = min(np.sqrt(s / (hi - lo)), cap)
                mx[i] = min(m, cap)


if HAVE_NUMBA:
    _window_stats_kernel = _njit(_window_stats_loop)
    _window_stats_diff_kernel = _njit(_window_stats_diff_loop)
else:  # pragma: no cover
    _window_stats_kernel = _window_stats_loop
    _window_stats_diff_kernel = _window_stats_diff_loop


def window_stats(x: np.ndarray, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
    """RMS and max |x| over samples ``lo ... hi - 1`` of each row of ``x`` (``(M, L)``), capped at
    ``METRIC_CAP`` (a row with a non-finite sample in the window gives the cap)."""
    x = np.ascontiguousarray(x, dtype=float)
    rms = np.empty(x.shape[0])
    mx = np.empty(x.shape[0])
    _window_stats_kernel(x, lo, hi, rms, mx)
    return rms, mx


def window_stats_diff(ref: np.ndarray, pos: np.ndarray, lo: int, hi: int):
    """``window_stats`` of the tracking error ``ref - pos`` (rows run-major, axis-minor)."""
    rms = np.empty(2 * pos.shape[0])
    mx = np.empty(2 * pos.shape[0])
    _window_stats_diff_kernel(ref, np.ascontiguousarray(pos), lo, hi, rms, mx)
    return rms, mx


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
        the task's ``[score]``)."""
        return judge(self.metrics, spec or self.score)


class LearningRun:
    """A batch of learning runs (one per seed) advanced one iteration at a time.

    The state machine behind ``learning_run`` (the CLI, the tuners, the paper) and
    ``stage-ilc learn``'s tests; the Gymnasium environments run their own batched engine
    (``stage_env.envs.engine.StageEngine``), held to this one by tests.
    """

    def __init__(self, sim: Simulator, scheme: str, seeds, contour: str = "exact") -> None:
        self.sim = sim
        self.scheme = check_scheme(scheme)
        self.seeds = [int(s) for s in seeds]
        self.contour = contour
        self.rngs = sim.rngs(self.seeds)
        self.u = np.zeros((len(self.seeds), 2, sim.n))
        self.iteration = -1
        self.diverged = np.zeros(len(self.seeds), dtype=bool)
        self.record: TrialRecord | None = None
        self.last_metrics: dict[str, np.ndarray] | None = None

    def step(self, gains: GainSet | list[GainSet] | None = None) -> dict[str, np.ndarray]:
        """Form this trial's input from the previous trial (with ``gains``; ignored on the first,
        PI-only trial), simulate it, and return its metrics."""
        sim = self.sim
        if self.record is not None and self.scheme != "pi":
            e, eps, c = sim.errors(self.record, self.contour)
            if isinstance(gains, list):
                u = np.stack([
                    learning_update(self.scheme, g, self.u[i], e[i], eps[i], c[i], fast=sim.fast,
                                    fs_hz=sim.fs_hz)
                    for i, g in enumerate(gains)
                ])
            else:
                u = learning_update(self.scheme, gains, self.u, e, eps, c, fast=sim.fast,
                                    fs_hz=sim.fs_hz)
            if self.diverged.any():
                u[self.diverged] = 0.0
            self.u = u
        noise, dist = sim.draw_noise(self.rngs)
        rec = sim.trial(self.u, noise, dist)
        met = sim.metrics(rec)
        frozen = self.diverged
        if self.last_metrics is not None and frozen.any():
            for k in met:
                met[k][frozen] = self.last_metrics[k][frozen]
        self.diverged = frozen | met["diverged"]
        met["diverged"] = self.diverged.copy()
        if self.diverged.any():
            self.u[self.diverged] = 0.0
        self.record = rec
        self.last_metrics = met
        self.iteration += 1
        return met


def learning_run(
    task: Task | str,
    scheme: str,
    gains: GainSet | None = None,
    iterations: int = 30,
    seeds=(0,),
    contour: str = "exact",
    sim: Simulator | None = None,
    progress: bool = False,
) -> RunHistory:
    """Run ``iterations`` learning iterations of ``scheme`` on ``task`` for each seed.

    Parameters
    ----------
    task : Task or str
    scheme : {"pi", "ilc", "ilc+ccilc", "ilc+nlccilc"}
    gains : GainSet, optional
        Default: the task's default gains for the scheme.
    iterations : int
        Learning updates after the PI-only first trial (default 30).
    seeds : sequence of int
        One run per seed; run i's noise at iteration j is the same for every scheme and gain
        set (common random numbers).
    contour : {"exact", "linear"}
        Contour error used by the learning law (metrics always use the exact one).
    """
    sim = sim or Simulator(task)
    task = sim.task
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be a whole number >= 0, got {iterations!r}")
    gains = gains or task.gains_for(scheme)
    run = LearningRun(sim, scheme, seeds, contour)
    hist: dict[str, list] = {}
    it = range(iterations + 1)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"{task.name} {scheme}", leave=False)
    for _ in it:
        met = run.step(gains)
        for k, v in met.items():
            hist.setdefault(k, []).append(v)
    return RunHistory(
        task=task.name,
        scheme=scheme,
        gains=gains,
        seeds=run.seeds,
        metrics={k: np.array(v) for k, v in hist.items()},
        noise_floor_um=noise_floor(sim),
        last=run.record,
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
