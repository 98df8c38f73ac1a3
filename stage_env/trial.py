"""The closed-loop recursion of a trial, batched over trials (``records.TrialIO``).

One trial: the stage starts at rest at the path's start point (the PI integrator holding the
voltage that keeps it there), runs with PI feedback plus the learned feedforward at the plant
input, and records the true position and the actuator voltage. Samples k = 0 ... N of position,
k = 0 ... N - 1 of input.

``_trial_general_loop`` is the recursion for any state size, written scalar-wise: the plain
reference and, compiled, the general path. ``_trial_lanes_loop`` is its one fast variant, for
plants of 4 states per axis (the truth plant with its flexible mode): eight trials at once in
vector lanes, the same numbers bit for bit (tests). ``run_trials`` picks and threads them.
"""

from __future__ import annotations

import numba
import numpy as np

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
from .records import TrialIO

_njit = numba.njit(cache=True, nogil=True)


def _trial_loop(plant, ref, io):
    """The closed-loop recursion of the trials of ``io`` (``records.TrialIO``) on ``plant``
    (``records.Plant``) along ``ref (2, N + 1)``: for 4 states per axis the vector kernel
    ``_trial_lanes_loop`` on each block of ``LANE_TRIALS`` trials (a last, shorter block padded
    with copies of its first trial, whose results are dropped: eight lanes cost what two
    scalar trials cost), else ``_trial_general_loop``; the same numbers either way."""
    runs = io.uff.shape[0]
    if plant.A.shape[1] != 4:
        trial_general_kernel(plant, ref, io)
        return
    full = runs - runs % LANE_TRIALS
    for g in range(0, full, LANE_TRIALS):
        trial_lanes_kernel(plant, ref, _rows_c(io, g, g + LANE_TRIALS), False)
    if full < runs:
        block = _padded_c(io, full)
        trial_lanes_kernel(plant, ref, block, False)
        for t in range(runs - full):
            io.y[full + t] = block.y[t]
            io.u[full + t] = block.u[t]
            io.saturated[full + t] = block.saturated[t]


def _rows(io, lo, hi):
    """Trials ``lo ... hi - 1`` of ``io``, as views (a disturbance of no rows stays so)."""
    dist = io.dist[lo:hi] if io.dist.shape[0] > 0 else io.dist
    return TrialIO(io.uff[lo:hi], io.noise[lo:hi], dist, io.y[lo:hi], io.u[lo:hi], io.saturated[lo:hi])


def _padded(io, lo):
    """Trials ``lo ...`` (fewer than ``LANE_TRIALS``) of ``io`` copied into a block of
    ``LANE_TRIALS`` rows, the free rows copies of the first, with output rows of its own."""
    n = io.uff.shape[2]
    m = io.uff.shape[0] - lo
    has_dist = io.dist.shape[0] > 0
    uff = np.empty((LANE_TRIALS, 2, n))
    noise = np.empty((LANE_TRIALS, 2, n + 1))
    dist = np.empty((LANE_TRIALS if has_dist else 0, 2, n))
    for t in range(LANE_TRIALS):
        s = lo + t if t < m else lo
        uff[t] = io.uff[s]
        noise[t] = io.noise[s]
        if has_dist:
            dist[t] = io.dist[s]
    return TrialIO(uff, noise, dist, np.empty((LANE_TRIALS, 2, n + 1)),
                   np.empty((LANE_TRIALS, 2, n)), np.zeros(LANE_TRIALS, dtype=np.bool_))


def _trial_general_loop(plant, ref, io):
    """The closed-loop recursion for any state size, written scalar-wise: the plain reference
    (sample by sample) and, compiled, the general path.

    Per sample k and axis: position ``p = cpl (C_x x_x, C_y x_y)``; PI on the measured error
    ``e = r - (p + noise)``; input ``u = PI + uff``, saturated at ``ulim``; Bouc-Wen hysteresis;
    disturbance; state update. The sample loop is outside and the run loop inside: the runs'
    recursions are independent, so the CPU overlaps them. Each run's arithmetic is the same, in
    the same order, as if it were simulated alone.
    """
    A, B, C, cpl = plant.A, plant.B, plant.C, plant.cpl
    hyst, ulim = plant.hyst, plant.ulim
    uff, noise, dist, y, u, sat = io
    runs = uff.shape[0]
    n = uff.shape[2]
    ns = A.shape[1]
    has_dist = dist.shape[0] > 0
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
                x[run, a, i] = plant.x0[a, i]
            ufb[run, a] = plant.uf0[a]
            v_prev[run, a] = plant.uf0[a]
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
                e = ref[a, k] - (pa + noise[run, a, k])
                f = ufb[run, a] + plant.c0[a] * e + plant.c1[a] * e_prev[run, a]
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
                if has_dist:
                    veff += dist[run, a, k]
                else:
                    veff += 0.0
                for i in range(ns):
                    s = B[a, i] * veff
                    for j in range(ns):
                        s += A[a, i, j] * x[run, a, j]
                    xn[i] = s
                for i in range(ns):
                    x[run, a, i] = xn[i]


#: Trials per call of ``_trial_lanes_loop``: two vectors of 8 lanes (4 trials x 2 axes each).
LANE_TRIALS = 8


def _lanes_constants(plant):
    """The per-lane constants of ``_trial_lanes_loop`` (lane l is axis l % 2): the rows of A,
    B, the PI coefficients, the voltage limits and the hysteresis parameters, as ``Lanes8``;
    then C's, the coupling's own and cross terms, the initial PI output and state."""
    rows = np.empty((36, 8))
    for ln in range(8):
        a = ln % 2
        for i in range(4):
            for j in range(4):
                rows[4 * i + j, ln] = plant.A[a, i, j]
            rows[16 + i, ln] = plant.B[a, i]
            rows[20 + i, ln] = plant.C[a, i]
            rows[32 + i, ln] = plant.x0[a, i]
        rows[24, ln] = plant.cpl[a, a]
        rows[25, ln] = plant.cpl[a, 1 - a]
        rows[26, ln] = plant.c0[a]
        rows[27, ln] = plant.c1[a]
        rows[28, ln] = plant.ulim
        rows[29, ln] = -plant.ulim
        rows[30, ln] = plant.uf0[a]
        rows[31, ln] = 0.0
    hyst = plant.hyst
    cst = (load8(rows[0]), load8(rows[1]), load8(rows[2]), load8(rows[3]), load8(rows[4]),
           load8(rows[5]), load8(rows[6]), load8(rows[7]), load8(rows[8]), load8(rows[9]),
           load8(rows[10]), load8(rows[11]), load8(rows[12]), load8(rows[13]), load8(rows[14]),
           load8(rows[15]), load8(rows[16]), load8(rows[17]), load8(rows[18]), load8(rows[19]),
           load8(rows[26]), load8(rows[27]), load8(rows[28]), load8(rows[29]),
           splat8(hyst[1]), splat8(hyst[2]), splat8(hyst[3]))
    out = (load8(rows[20]), load8(rows[21]), load8(rows[22]), load8(rows[23]), load8(rows[24]),
           load8(rows[25]))
    start = (load8(rows[30]), load8(rows[31]), load8(rows[32]), load8(rows[33]), load8(rows[34]),
             load8(rows[35]))
    return cst, out, start


def _lanes_output(out, x0, x1, x2, x3):
    """The positions of 8 lanes (lane 2 t + a: trial t, axis a): ``C_a x`` of each lane, then the
    coupling ``cpl[a, a] q_a + cpl[a, 1 - a] q_(1 - a)`` (the general kernel's sum's two terms,
    exchanged for axis 1: the same number, as IEEE addition commutes)."""
    k0, k1, k2, k3, own, cross = out
    q = k0 * x0 + k1 * x1 + k2 * x2 + k3 * x3
    return own * q + cross * swap_pairs8(q)


def _lanes_advance(cst, hy, x, s, p, inputs):
    """One sample of 8 lanes: the general kernel's operations for one axis in its order (PI,
    feedforward, saturation, hysteresis, disturbance, state update). ``x``: the state
    (x0, x1, x2, x3); ``s``: (PI output, last error, hysteresis, last input, saturation flags as
    lanes); ``p``: the position; ``inputs``: (reference, noise, feedforward, disturbance).
    Returns the new ``x``, the new ``s`` and the input applied."""
    (a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23, a30, a31, a32, a33,
     b0, b1, b2, b3, g0, g1, hi, lo, h1, h2, h3) = cst
    x0, x1, x2, x3 = x
    f, ep, h, vp, flags = s
    rk, nk, uffk, dk = inputs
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
    return (n0, n1, n2, n3), (f, e, h, vp, flags), uk


def _trial_lanes_loop(plant, ref, io, paired):
    """``_trial_general_loop`` for plants of 4 states per axis and exactly ``LANE_TRIALS`` (8)
    trials, as two vectors of 8 lanes (``lanes.Lanes8``; trials 0-3 and 4-7, lane 2 t + a for
    trial t, axis a): the fast variant of the trial recursion.

    ``paired``: trials 2 i and 2 i + 1 share noise row i (``noise (4, 2, N + 1)``, ``dist
    (4, 2, N)``: an agent and its baseline under common random numbers); ``dist`` with no rows
    means no disturbance (adding zeros: the same numbers).

    The scalar recursion is bound by the latency of its chain of dependent multiply-adds; here
    16 (trial, axis) recursions advance together in vector registers. Every operation of
    ``_trial_general_loop`` is done in its order lane by lane, so the numbers are the same bit
    for bit (tests); eight trials take what two scalar ones take."""
    uff, noise, dist, y, u, sat = io
    n = uff.shape[2]
    hy = plant.hyst[0] != 0.0
    cst, out, start = _lanes_constants_c(plant)
    uf0, zero, s0, s1, s2, s3 = start
    xa = (s0, s1, s2, s3)
    xb = (s0, s1, s2, s3)
    sa = (uf0, zero, zero, uf0, zero)  # PI output, last error, hysteresis, last input, flags
    sb = (uf0, zero, zero, uf0, zero)
    ya, yb, ua, ub, wa, wb = y[0:4], y[4:8], u[0:4], u[4:8], uff[0:4], uff[4:8]
    half = 2 if paired else 4  # noise rows per vector
    na, nb = noise[0:half], noise[half:2 * half]
    has_dist = dist.shape[0] > 0
    da, db = dist[0:half], dist[half:2 * half]
    for k in range(n + 1):
        pa = _lanes_output_c(out, xa[0], xa[1], xa[2], xa[3])
        pb = _lanes_output_c(out, xb[0], xb[1], xb[2], xb[3])
        store_rows8(ya, k, pa)
        store_rows8(yb, k, pb)
        if k == n:
            break
        rk = pairs8(ref, k)
        if paired:
            nka, nkb = pair_rows8(na, k), pair_rows8(nb, k)
            dka = pair_rows8(da, k) if has_dist else zero
            dkb = pair_rows8(db, k) if has_dist else zero
        else:
            nka, nkb = rows8(na, k), rows8(nb, k)
            dka = rows8(da, k) if has_dist else zero
            dkb = rows8(db, k) if has_dist else zero
        xa, sa, uka = _lanes_advance_c(cst, hy, xa, sa, pa, (rk, nka, rows8(wa, k), dka))
        xb, sb, ukb = _lanes_advance_c(cst, hy, xb, sb, pb, (rk, nkb, rows8(wb, k), dkb))
        store_rows8(ua, k, uka)
        store_rows8(ub, k, ukb)
    flaga, flagb = sa[4], sb[4]
    for t in range(4):
        sat[t] = lane(flaga, 2 * t) != 0.0 or lane(flaga, 2 * t + 1) != 0.0
        sat[4 + t] = lane(flagb, 2 * t) != 0.0 or lane(flagb, 2 * t + 1) != 0.0


def _trial_chunks(plant, ref, io, nthreads):
    """``_trial_loop`` on ``nthreads`` parallel threads, each over a contiguous share of the
    trials taken ``LANE_TRIALS`` at a time."""
    runs = io.uff.shape[0]
    share = (runs + nthreads - 1) // nthreads
    for t in numba.prange(nthreads):
        lo = t * share
        hi = min(runs, lo + share)
        for g in range(lo, hi, LANE_TRIALS):
            _trial_kernel(plant, ref, _rows_c(io, g, min(hi, g + LANE_TRIALS)))


_inline = numba.njit(cache=True, nogil=True, inline="always")
_lanes_constants_c = _inline(_lanes_constants)
_lanes_output_c = _inline(_lanes_output)
_lanes_advance_c = _inline(_lanes_advance)
_rows_c = _inline(_rows)
_padded_c = _njit(_padded)
trial_general_kernel = _njit(_trial_general_loop)
trial_lanes_kernel = _njit(_trial_lanes_loop)
_trial_kernel = _njit(_trial_loop)
_trial_parallel = numba.njit(cache=True, nogil=True, parallel=True)(_trial_chunks)
#: Batches of at least this many trials are split over threads.
PARALLEL_MIN_RUNS = 8




def run_trials(plant, ref: np.ndarray, io: TrialIO, fast: bool = True) -> None:
    """Simulate the trials of ``io`` (writes ``io.y``, ``io.u``, ``io.saturated``): the compiled
    kernels, batches of ``PARALLEL_MIN_RUNS`` trials or more over threads (``fast``), or the
    plain reference recursion on one thread."""
    if not fast:
        trial_general_kernel(plant, ref, io)
    elif io.uff.shape[0] >= PARALLEL_MIN_RUNS:
        _trial_parallel(plant, ref, io, numba.get_num_threads())
    else:
        _trial_kernel(plant, ref, io)
