"""One compiled call per engine step: learning update, Q filter, noise, both trials, contour
errors and window metrics of every run, the runs spread over threads.

``StageEngine.step`` used to make a dozen NumPy and Numba calls per step (update, zero-phase Q
filter, noise draws, the trial, two contour-error passes, metrics), each over the whole batch and
each with its own temporaries. ``fused_step`` does the same arithmetic, in the same order, run by
run inside one ``numba.prange`` loop: the update and Q filter of the agent's and the baseline's
input, the gauge noise drawn from the run's own PCG64 state words
(``stage_env.seeding.pcg64_standard_normal``: NumPy's numbers, inlined; each run's state is used
by one thread only), both closed-loop
trials interleaved in one sample loop, the exact contour error of the agent's measured positions
(kept for the next update) and of both true positions over the measurement window, the
window metrics, and the observation's band features (``_band_rms``: a folded direct DFT of the
bins the bands hold, where the reference path takes NumPy's FFT). ``finish_step`` then ends the
step in one more call: divergence flags, observation, result fields and history (the engine's
``_collect``, ``_write`` and ``_record`` in NumPy). The engine's reference path
(``StageEngine(..., fast=False)``) makes the separate calls; the tests hold the two to 1e-12.

For plants of 4 states per axis the threads take the runs in groups of ``GROUP_RUNS`` (4),
claimed one at a time from both ends of the batch (``_fused_parallel_loop``: a slowed thread
does fewer groups, and each thread keeps its runs' state in its cache from step to step): the
group's 8 trials run as two vectors of 8 lanes (``simulate._trial_lanes_loop``), its 16 Q
filter rows likewise (``_filtfilt16_order2``), and the windows' contour errors and the worst
values 8 samples at a time (``lanes.Lanes8``); its window metrics in one loop
(``_metrics_pair``). Each lane does the scalar kernel's operations in
its order, so the numbers are the scalar kernels' bit for bit (tests); a last group of fewer
runs fills its free lanes with copies whose results are dropped. A batch of fewer than
``PARALLEL_MIN_RUNS`` runs (a single environment) stays on the scalar kernels.

Only circles and squares have a compiled nearest-point kernel; an engine of another path uses the
reference path.
"""

from __future__ import annotations

import numpy as np

from ..simulate import METRIC_CAP

try:  # pragma: no cover - exercised implicitly
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

#: Path kinds the fused kernel knows.
PATH_CIRCLE = 0
PATH_SQUARE = 1
#: Batches of at least this many runs are spread over threads (``GROUP_RUNS`` at a time).
PARALLEL_MIN_RUNS = 4
#: Runs per call of the vector trial kernel: 4 runs = 8 trials (agent and baseline).
GROUP_RUNS = 4


def _worst(ref, x, w, diff):
    """The largest of ``w`` and ``|ref - x|`` (``diff``) or ``|x|`` over a row, NaN and inf
    counting as inf: 8 samples at a time (``lanes.Lanes8``; a maximum does not depend on the
    order, so the number is the scalar loop's), the last ``n % 8`` one by one."""
    n = x.shape[0]
    full = n - n % 8 if HAVE_LANES else 0
    if full > 0:
        inf = splat8(np.inf)
        m = splat8(w)
        for j in range(0, full, 8):
            v = abs8(load8_at(ref, j) - load8_at(x, j)) if diff else abs8(load8_at(x, j))
            v = select_ge8(v, v, v, inf)  # NaN -> inf (v >= v is false only for NaN)
            m = select_gt8(v, m, v, m)
        for t in range(8):
            w = max(w, lane(m, t))
    for j in range(full, n):
        v = abs(ref[j] - x[j]) if diff else abs(x[j])
        if not v <= w:  # NaN too
            w = v if np.isfinite(v) else np.inf
    return w


def _worst_row(ref, pos, volt, r, worst_e, worst_u):
    """Trial ``r``'s worst |ref - position| and |voltage| over both axes (``_worst``) into
    ``worst_e[r]`` and ``worst_u[r]``."""
    we = 0.0
    wu = 0.0
    for a in range(2):
        we = _worst_c(ref[a], pos[r, a], we, True)
        wu = _worst_c(volt[r, a], volt[r, a], wu, False)
    worst_e[r] = we
    worst_u[r] = wu


def _band_rms(x, dft, bins, out):
    """The RMS of ``x`` (the window, ``n`` samples) in each band (``out (nbands,)``) from a
    direct DFT of the bins the bands hold (``bins (2, nbins)``: bin k, its band), folded: the
    samples s and n - s enter bin k's real part with one cosine and its imaginary part with one
    sine, ``dft (2, (n - 1) // 2, nbins)`` (cos, sin of 2 pi k s / n for s = 1 ... (n - 1) // 2),
    and the accumulators run over the bins, so the loop vectorises. NumPy's ``rfft`` gives the
    same values to rounding (tests). A value beyond +-``METRIC_CAP`` (or NaN) counts as the cap,
    and a band's RMS is capped likewise: finite always."""
    n = x.shape[0]
    h = dft.shape[1]
    nb = dft.shape[2]
    xc = np.empty(n)
    for s in range(n):
        v = x[s]
        if not v <= METRIC_CAP:  # NaN too
            v = METRIC_CAP
        elif v < -METRIC_CAP:
            v = -METRIC_CAP
        xc[s] = v
    re = np.empty(nb)
    im = np.zeros(nb)
    for b in range(nb):
        re[b] = xc[0]
    if n % 2 == 0:  # the middle sample: cos(pi k) = (-1)^k, sin(pi k) = 0
        for b in range(nb):
            re[b] += xc[n // 2] if bins[0, b] % 2 == 0 else -xc[n // 2]
    for s in range(h):
        a = xc[s + 1] + xc[n - 1 - s]
        d = xc[s + 1] - xc[n - 1 - s]
        for b in range(nb):
            re[b] += a * dft[0, s, b]
            im[b] += d * dft[1, s, b]
    out[:] = 0.0
    for b in range(nb):
        out[bins[1, b]] += (1.0 if bins[0, b] == 0 else 2.0) * (re[b] * re[b] + im[b] * im[b])
    for i in range(out.shape[0]):
        out[i] = min(np.sqrt(out[i]) / n, METRIC_CAP)


def _metrics_loop(ref, pos, meas, volt, eps_t, eps_m, lo, hi, rms_t, max_t, worst_e, worst_u,
                  rms_m, max_m, trk, trk_m):
    """All window metrics of a batch in one call (values capped at METRIC_CAP, a non-finite
    sample gives the cap). Rows of pos / volt / eps_t / trk: every trial (agent runs first);
    rows of meas / eps_m / trk_m: the agent's runs. Contour RMS and max are ``simulate``'s
    window kernel. Used by the engine's reference path; the fused step takes its one-run twin
    ``_metrics_pair`` (the tests hold the two equal bit for bit)."""
    cap = METRIC_CAP
    width = hi - lo
    _window_stats_kernel(eps_t, 0, eps_t.shape[1], rms_t, max_t)
    _window_stats_kernel(eps_m, lo, hi, rms_m, max_m)
    for r in range(pos.shape[0]):
        _worst_row_c(ref, pos, volt, r, worst_e, worst_u)
        agent = r < meas.shape[0]
        for a in range(2):
            st = 0.0
            sm = 0.0
            for j in range(lo, hi):
                dt = ref[a, j] - pos[r, a, j]
                st += dt * dt
                if agent:
                    dm = ref[a, j] - meas[r, a, j]
                    sm += dm * dm
            trk[r, a] = min(np.sqrt(st / width), cap) if np.isfinite(st) else cap
            if agent:
                trk_m[r, a] = min(np.sqrt(sm / width), cap) if np.isfinite(sm) else cap


def _metrics_pair(ref, pos, meas, volt, eps_t, eps_m, lo, hi, rms_t, max_t, worst_e, worst_u,
                  rms_m, max_m, trk, trk_m):
    """``_metrics_loop`` for one run's two trials (rows of pos / volt / eps_t: agent, baseline;
    one row of meas / eps_m / trk_m: the agent's; ``trk (2, 2)``: both trials'), the same
    numbers bit for bit: the nine window sums (contour error of both trials and the measured
    one, tracking error of two axes of both trials and measured) run in one loop over the window,
    each in its own order (independent chains instead of one loop each, bound by its additions'
    latency); maxima do not depend on the order, and a non-finite sample still gives the cap."""
    cap = METRIC_CAP
    width = hi - lo
    st0 = st1 = sm = 0.0
    mt0 = mt1 = mm = 0.0
    bt0 = bt1 = bm = False
    tx = ty = qx = qy = bx = by = 0.0
    for k in range(width):
        v0 = eps_t[0, k]
        v1 = eps_t[1, k]
        vm = eps_m[0, lo + k]
        bt0 = bt0 or not np.isfinite(v0)
        bt1 = bt1 or not np.isfinite(v1)
        bm = bm or not np.isfinite(vm)
        st0 += v0 * v0
        st1 += v1 * v1
        sm += vm * vm
        mt0 = max(mt0, abs(v0))
        mt1 = max(mt1, abs(v1))
        mm = max(mm, abs(vm))
        j = lo + k
        dx = ref[0, j] - pos[0, 0, j]
        dy = ref[1, j] - pos[0, 1, j]
        ex = ref[0, j] - meas[0, 0, j]
        ey = ref[1, j] - meas[0, 1, j]
        tx += dx * dx
        qx += ex * ex
        ty += dy * dy
        qy += ey * ey
        fx = ref[0, j] - pos[1, 0, j]
        fy = ref[1, j] - pos[1, 1, j]
        bx += fx * fx
        by += fy * fy
    rms_t[0] = cap if bt0 else min(np.sqrt(st0 / width), cap)
    max_t[0] = cap if bt0 else min(mt0, cap)
    rms_t[1] = cap if bt1 else min(np.sqrt(st1 / width), cap)
    max_t[1] = cap if bt1 else min(mt1, cap)
    rms_m[0] = cap if bm else min(np.sqrt(sm / width), cap)
    max_m[0] = cap if bm else min(mm, cap)
    trk[0, 0] = min(np.sqrt(tx / width), cap) if np.isfinite(tx) else cap
    trk[0, 1] = min(np.sqrt(ty / width), cap) if np.isfinite(ty) else cap
    trk[1, 0] = min(np.sqrt(bx / width), cap) if np.isfinite(bx) else cap
    trk[1, 1] = min(np.sqrt(by / width), cap) if np.isfinite(by) else cap
    trk_m[0, 0] = min(np.sqrt(qx / width), cap) if np.isfinite(qx) else cap
    trk_m[0, 1] = min(np.sqrt(qy / width), cap) if np.isfinite(qy) else cap
    for r in range(2):
        _worst_row_c(ref, pos, volt, r, worst_e, worst_u)


def _filtfilt4_order2(b, a, zi, bb, ba, bzi, p, x, ext, out):
    """``schemes._filtfilt_row`` of the four rows of ``x (4, N)`` at once for second-order filters: rows
    0, 1 with (b, a, zi), rows 2, 3 with (bb, ba, bzi), all with pad length ``p``; the four
    recursions interleaved in one loop, each with the arithmetic of ``schemes._filtfilt_row``
    (``ext``: scratch (4, N + 2 p)). Writes ``out (4, N)``."""
    n = x.shape[1]
    ln = n + 2 * p
    for r in range(4):
        _even_extend_c(x[r], p, ext[r])
    b0, b1, b2, a1, a2 = b[0], b[1], b[2], a[1], a[2]
    c0, c1, c2, d1, d2 = bb[0], bb[1], bb[2], ba[1], ba[2]
    for direction in range(2):
        start = ln - 1 if direction == 1 else 0
        s0 = ext[0, start]
        s1 = ext[1, start]
        s2 = ext[2, start]
        s3 = ext[3, start]
        z00, z01 = zi[0] * s0, zi[1] * s0
        z10, z11 = zi[0] * s1, zi[1] * s1
        z20, z21 = bzi[0] * s2, bzi[1] * s2
        z30, z31 = bzi[0] * s3, bzi[1] * s3
        for j in range(ln):
            k = ln - 1 - j if direction == 1 else j
            x0 = ext[0, k]
            x1 = ext[1, k]
            x2 = ext[2, k]
            x3 = ext[3, k]
            y0, z00, z01 = _biquad_c(b0, b1, b2, a1, a2, x0, z00, z01)
            y1, z10, z11 = _biquad_c(b0, b1, b2, a1, a2, x1, z10, z11)
            y2, z20, z21 = _biquad_c(c0, c1, c2, d1, d2, x2, z20, z21)
            y3, z30, z31 = _biquad_c(c0, c1, c2, d1, d2, x3, z30, z31)
            ext[0, k] = y0
            ext[1, k] = y1
            ext[2, k] = y2
            ext[3, k] = y3
    for r in range(4):
        for k in range(n):
            out[r, k] = ext[r, p + k]


def _filtfilt16_order2(coef, p, x, ext, out):
    """``_filtfilt4_order2`` of the 16 rows of ``x (16, N)``, row ``i`` with the second-order
    filter ``coef[:, i]`` = (b0, b1, b2, a1, a2, zi0, zi1), all with pad length ``p``: the rows
    as two vectors of 8 lanes (``lanes.Lanes8``), each lane with the arithmetic of
    ``_filtfilt4_order2`` in its order, so the same numbers bit for bit (``ext``: scratch
    (16, N + 2 p), holding the forward pass). Writes ``out (16, N)``: the backward pass's samples
    between the two paddings, as they come (storing the whole backward pass into ``ext`` and
    copying it out afterwards took 1.2-1.6x as long)."""
    n = x.shape[1]
    ln = n + 2 * p
    for r in range(16):
        _even_extend_c(x[r], p, ext[r])
    ea, eb = ext[0:8], ext[8:16]
    lo, hi = coef[:, 0:8], coef[:, 8:16]
    b0a, b1a, b2a, a1a, a2a = load8(lo[0]), load8(lo[1]), load8(lo[2]), load8(lo[3]), load8(lo[4])
    b0b, b1b, b2b, a1b, a2b = load8(hi[0]), load8(hi[1]), load8(hi[2]), load8(hi[3]), load8(hi[4])
    zia0, zia1, zib0, zib1 = load8(lo[5]), load8(lo[6]), load8(hi[5]), load8(hi[6])
    # forward over the padded rows, in place
    sa = column8(ea, 0)
    sb = column8(eb, 0)
    za0, za1 = zia0 * sa, zia1 * sa
    zb0, zb1 = zib0 * sb, zib1 * sb
    for k in range(ln):
        ya, za0, za1 = _biquad_c(b0a, b1a, b2a, a1a, a2a, column8(ea, k), za0, za1)
        yb, zb0, zb1 = _biquad_c(b0b, b1b, b2b, a1b, a2b, column8(eb, k), zb0, zb1)
        store_column8(ea, k, ya)
        store_column8(eb, k, yb)
    # backward: the samples between the paddings go straight to out (the rest is not kept)
    oa, ob = out[0:8], out[8:16]
    sa = column8(ea, ln - 1)
    sb = column8(eb, ln - 1)
    za0, za1 = zia0 * sa, zia1 * sa
    zb0, zb1 = zib0 * sb, zib1 * sb
    for j in range(ln):
        k = ln - 1 - j
        ya, za0, za1 = _biquad_c(b0a, b1a, b2a, a1a, a2a, column8(ea, k), za0, za1)
        yb, zb0, zb1 = _biquad_c(b0b, b1b, b2b, a1b, a2b, column8(eb, k), zb0, zb1)
        if p <= k < p + n:
            store_column8(oa, k - p, ya)
            store_column8(ob, k - p, yb)


def _q_is_order2(q_order, bqzi, bqpad):
    """Whether the agent's and the baseline's Q are both second order with one pad length (the
    case of the interleaved order-2 kernels ``_filtfilt4_order2`` and ``_filtfilt16_order2``)."""
    return q_order == 2 and bqzi.shape[0] == 2 and 3 * (q_order + 1) == bqpad


def _fused_inputs(j, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad, was, base_was,
                  pcg, meas_std, dist_std, u, u_base, e, eps, direction,
                  e_base, idx, uff, noise, dist, v, qb, qa, qzi, filt):
    """The inputs of run ``idx[j]``'s two trials (agent row 0, baseline row 1): the learning
    updates (``v (2, 2, N)``, written here; zeros for a frozen run) and the agent's Q filter
    (``qb``, ``qa (1, order + 1)``, ``qzi (1, order)``), the updates Q filtered into
    ``uff (2, 2, N)`` if ``filt`` (else the caller filters), and the gauge noise and disturbance
    both trials share (common random numbers: ``noise (2, N + 1)``; ``dist (2, N)``, left alone
    when there is none)."""
    n = uff.shape[2]
    qpad = 3 * (q_order + 1)
    pmax = max(qpad, bqpad)
    r = idx[j]
    # this run's Q filter (scipy.signal.butter and lfilter_zi, compiled)
    _butter_c(g[j, 4:5], q_order, fs, qb, qa, qzi)
    # --- learning update and Q filter: agent (v[0]), baseline (v[1]); zero when frozen -----
    # (an update writes every sample of its row)
    if was[j]:
        v[0] = 0.0
    else:
        _update_row_c(scheme, g[j], u[r], e[r], eps[r], direction[r], 1.0 / fs, v[0])
    if base_was[j]:
        v[1] = 0.0
    else:
        _update_row_c(0, g_base, u_base[r], e_base[r], eps[r], direction[r], 1.0 / fs, v[1])
    if filt and _q_is_order2_c(q_order, bqzi, bqpad):
        ext4 = np.empty((4, n + 2 * qpad))
        _filtfilt4_c(qb[0], qa[0], qzi[0], bqb, bqa, bqzi, qpad, v.reshape(4, n), ext4,
                     uff.reshape(4, n))
    elif filt:
        ext = np.empty(n + 2 * pmax)
        z = np.empty(max(q_order, bqzi.shape[0]))
        for a in range(2):
            _filtfilt_row_c(qb[0], qa[0], qzi[0], qpad, v[0, a], ext, z, uff[0, a])
            _filtfilt_row_c(bqb, bqa, bqzi, bqpad, v[1, a], ext, z, uff[1, a])
    # --- common random numbers: one draw for both trials (NumPy's PCG64 streams, drawn from
    # the run's state words: stage_env.seeding.pcg64_standard_normal) ----------------------
    if meas_std > 0.0:
        _normal_c(pcg[r, 0], noise, meas_std)
    else:
        noise[:] = 0.0
    if dist_std > 0.0:
        _normal_c(pcg[r, 1], dist, dist_std)


def _fused_outputs(j, ref, path_kind, pcx, pcy, psize, lo, hi, idx, was, base_was, uff, noise,
                   y, volt, sat2, u, u_base, e, eps, direction, e_base, last_pos, rms_t, max_t,
                   worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, dft, bins, bands):
    """Run ``idx[j]``'s contour errors and metrics from its two trials (``y (2, 2, N + 1)``,
    ``volt (2, 2, N)``, ``sat2 (2,)``; ``noise (2, N + 1)``: the gauge noise they share), and its
    learning state for the next iteration."""
    k = idx.shape[0]
    n = uff.shape[2]
    width = hi - lo
    r = idx[j]
    # --- contour errors -------------------------------------------------------------------
    meas = np.empty((1, 2, n + 1))
    for a in range(2):
        for t in range(n + 1):
            meas[0, a, t] = y[0, a, t] + noise[a, t]
    if was[j]:  # a frozen run keeps its state: its contour errors go to scratch
        eps_m = np.empty((1, n + 1))
        dir_m = np.empty((1, 2, n + 1))
    else:  # straight into the learning state (rows r), which the next update reads
        eps_m = eps[r:r + 1]
        dir_m = direction[r:r + 1]
    near = np.empty((2, 2, n + 1))
    eps_w = np.empty((2, width))
    dir_w = np.empty((2, 2, width))
    if path_kind == 0:
        _circle_c(pcx, pcy, psize, meas, eps_m, dir_m, near[:1])
        _circle_lanes_c(pcx, pcy, psize, y[:, :, lo:hi], eps_w, dir_w, near[:, :, :width])
    else:
        _square_c(pcx, pcy, psize, meas, eps_m, dir_m, near[:1])
        _square_c(pcx, pcy, psize, y[:, :, lo:hi], eps_w, dir_w, near[:, :, :width])
    # --- metrics: both trials (agent row 0, baseline row 1), the agent's measured ones -------
    rt = np.empty(2)
    mt = np.empty(2)
    we = np.empty(2)
    wu = np.empty(2)
    tk = np.empty((2, 2))
    _metrics_pair_c(ref, y, meas, volt, eps_w, eps_m, lo, hi, rt, mt, we, wu, rms_m[j:j + 1],
                    max_m[j:j + 1], tk, trk_m[j:j + 1])
    for t in range(2):
        row = j + t * k
        trk[row, 0] = tk[t, 0]
        trk[row, 1] = tk[t, 1]
        rms_t[row] = rt[t]
        max_t[row] = mt[t]
        worst_e[row] = we[t]
        worst_u[row] = wu[t]
        sat[row] = sat2[t]
    _band_rms_c(eps_m[0, lo:hi], dft, bins, bands[j])
    # --- the learning state for the next iteration ----------------------------------------
    for a in range(2):
        for s in range(n):
            u[r, a, s] = uff[0, a, s]
            u_base[r, a, s] = uff[1, a, s]
    if not was[j]:  # (its eps and direction are written above)
        for a in range(2):
            for s in range(n + 1):
                e[r, a, s] = ref[a, s] - meas[0, a, s]
            for s in range(width):
                last_pos[r, a, s] = y[0, a, lo + s]
    if not base_was[j]:
        for a in range(2):
            for s in range(n + 1):
                e_base[r, a, s] = ref[a, s] - (y[1, a, s] + noise[a, s])


def _fused_run(j, A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, path_kind, pcx, pcy, psize, lo,
               hi, idx, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad, was, base_was,
               pcg, meas_std, dist_std, u, u_base, e, eps, direction, e_base,
               last_pos, rms_t, max_t, worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, dft,
               bins, bands):
    """Run ``idx[j]`` of the fused step, its two trials by the scalar kernel (see the module
    docstring). State arrays have leading size R; outputs have leading size 2 k (agent rows j,
    baseline rows k + j) or k (the agent's measured metrics; ``bands (k, nbands)``: the RMS of
    its measured contour error over the window in each band, ``_band_rms``)."""
    n = u.shape[2]
    uff = np.empty((2, 2, n))
    noise = np.empty((2, 2, n + 1))
    dist = np.zeros((2, 2, n))
    v = np.empty((2, 2, n))
    qb = np.empty((1, q_order + 1))
    qa = np.empty((1, q_order + 1))
    qzi = np.empty((1, q_order))
    _fused_inputs_c(j, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad, was, base_was,
                    pcg, meas_std, dist_std, u, u_base, e, eps, direction,
                    e_base, idx, uff, noise[0], dist[0], v, qb, qa, qzi, True)
    noise[1] = noise[0]  # the scalar kernel reads one row per trial
    dist[1] = dist[0]
    y = np.empty((2, 2, n + 1))
    volt = np.empty((2, 2, n))
    sat2 = np.zeros(2, dtype=np.bool_)
    _trial_c(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, uff, noise, dist, y, volt, sat2)
    _fused_outputs_c(j, ref, path_kind, pcx, pcy, psize, lo, hi, idx, was, base_was, uff,
                     noise[0], y, volt, sat2, u, u_base, e, eps, direction, e_base, last_pos,
                     rms_t, max_t, worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, dft, bins, bands)


def _fused_group(gi, A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, path_kind, pcx, pcy, psize,
                 lo, hi, idx, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad, was,
                 base_was, pcg, meas_std, dist_std, u, u_base, e, eps,
                 direction, e_base, last_pos, rms_t, max_t, worst_e, worst_u, sat, rms_m, max_m,
                 trk, trk_m, dft, bins, bands):
    """Runs ``idx[4 gi : 4 gi + 4]`` of the fused step (``GROUP_RUNS``), their 8 trials in one
    call of the 8-trial vector kernel (``simulate._trial_lanes_loop``: the same numbers as the
    scalar kernel, about three times as fast). A last group of fewer runs fills its free trial
    rows with copies of its first run's inputs, whose results are not used."""
    k = idx.shape[0]
    n = u.shape[2]
    j0 = GROUP_RUNS * gi
    m = min(GROUP_RUNS, k - j0)
    uff = np.empty((2 * GROUP_RUNS, 2, n))
    noise = np.empty((GROUP_RUNS, 2, n + 1))  # one row per run: agent and baseline share it
    dist = np.empty((GROUP_RUNS, 2, n))  # written only when there is a disturbance
    # the group's runs' rows are written in _fused_inputs; a short group's other rows zero here
    v = np.empty((2 * GROUP_RUNS, 2, n)) if m == GROUP_RUNS else np.zeros((2 * GROUP_RUNS, 2, n))
    qb = np.empty((GROUP_RUNS, q_order + 1))
    qa = np.empty((GROUP_RUNS, q_order + 1))
    qzi = np.empty((GROUP_RUNS, q_order))
    qpad = 3 * (q_order + 1)
    lanes_q = _q_is_order2_c(q_order, bqzi, bqpad)
    for t in range(m):
        _fused_inputs_c(j0 + t, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad, was,
                        base_was, pcg, meas_std, dist_std, u, u_base, e, eps,
                        direction, e_base, idx, uff[2 * t:2 * t + 2], noise[t], dist[t],
                        v[2 * t:2 * t + 2], qb[t:t + 1], qa[t:t + 1], qzi[t:t + 1],
                        not lanes_q)
    if lanes_q:  # the Q filter of all 16 rows (4 runs x (agent, baseline) x 2 axes) at once
        coef = np.empty((7, 4 * GROUP_RUNS))
        for t in range(4 * GROUP_RUNS):
            run = min(t // 4, m - 1)
            base = (t // 2) % 2 == 1
            for c in range(3):
                coef[c, t] = bqb[c] if base else qb[run, c]
            for c in range(2):
                coef[3 + c, t] = bqa[c + 1] if base else qa[run, c + 1]
                coef[5 + c, t] = bqzi[c] if base else qzi[run, c]
        ext = np.empty((4 * GROUP_RUNS, n + 2 * qpad))
        _filtfilt_lanes_c(coef, qpad, v.reshape(4 * GROUP_RUNS, n), ext,
                          uff.reshape(4 * GROUP_RUNS, n))
    for t in range(2 * m, 2 * GROUP_RUNS):
        uff[t] = uff[0]
    for t in range(m, GROUP_RUNS):
        noise[t] = noise[0]
        if dist_std > 0.0:
            dist[t] = dist[0]
    if dist_std == 0.0:  # no disturbance: the kernel adds zeros without reading them
        dist = dist[0:0]
    y = np.empty((2 * GROUP_RUNS, 2, n + 1))
    volt = np.empty((2 * GROUP_RUNS, 2, n))
    sat8 = np.zeros(2 * GROUP_RUNS, dtype=np.bool_)
    _trial_lanes_c(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, uff, noise, dist, y, volt,
                   sat8, True)
    for t in range(m):
        sl = slice(2 * t, 2 * t + 2)
        _fused_outputs_c(j0 + t, ref, path_kind, pcx, pcy, psize, lo, hi, idx, was, base_was,
                         uff[sl], noise[t], y[sl], volt[sl], sat8[sl], u, u_base, e, eps,
                         direction, e_base, last_pos, rms_t, max_t, worst_e, worst_u, sat, rms_m,
                         max_m, trk, trk_m, dft, bins, bands)


def _finish_loop(idx, rms_t, worst_e, worst_u, sat, max_t, rms_m, max_m, trk, trk_m, bands,
                 actions, starting, lim_um, lim_v, floor, noise_floor, iterations_per_run,
                 obs_clip, diverged, base_diverged, iteration, prev_action, u, u_base, hist,
                 hist_len, r_obs, r_div, r_sat, r_rms, r_max, r_rms_m, r_trk, r_base,
                 r_iter):
    """The end of an engine step of runs ``idx`` none of which was frozen (diverged) before it,
    from ``fused_step``'s outputs (rows j and k + j: run ``idx[j]``'s agent and baseline): the
    divergence flags (the learning input of a run that diverged zeroed), the iteration count,
    the action kept (none of these three when ``starting``: the PI-only first trial of new runs,
    whose state ``start`` has set), the observation features and the result's fields but the reward (``r_*``,
    rows ``idx``), and the history (``hist (R, width, 2)``). Returns False, having changed
    nothing, when a run's history has no room left (the caller grows it and calls again). The
    same operations as ``StageEngine._collect``, ``_write`` and ``_record`` in NumPy, run by run
    (the reward stays with NumPy's ``log``: Numba's can differ from it in the last bit)."""
    k = idx.shape[0]
    for j in range(k):
        if hist_len[idx[j]] >= hist.shape[1]:
            return False
    d = actions.shape[1]
    nf = max(noise_floor, floor)
    feat = np.empty(9)
    for j in range(k):
        r = idx[j]
        div = False
        if not starting:  # a run's PI-only first trial is not judged (start() resets the flags)
            div = not (worst_e[j] <= lim_um and worst_u[j] <= lim_v)
            base_div = not (worst_e[k + j] <= lim_um and worst_u[k + j] <= lim_v)
            diverged[r] = div
            base_diverged[r] = base_div
            if div:
                u[r] = 0.0
            if base_div:
                u_base[r] = 0.0
            iteration[r] += 1
            for c in range(d):
                prev_action[r, c] = actions[j, c]
        rms = rms_t[j]
        base = rms_t[k + j]
        r_div[r] = div
        r_sat[r] = sat[j]
        r_rms[r] = rms
        r_max[r] = max_t[j]
        r_rms_m[r] = rms_m[j]
        r_trk[r, 0] = trk[j, 0]
        r_trk[r, 1] = trk[j, 1]
        r_base[r] = base
        r_iter[r] = iteration[r]
        feat[0] = rms_m[j]
        feat[1] = max_m[j]
        feat[2] = trk_m[j, 0]
        feat[3] = trk_m[j, 1]
        feat[4] = rms_m[j] / nf
        for b in range(4):
            feat[5 + b] = bands[j, b]
        for c in range(9):
            r_obs[r, c] = min(max(np.log10(max(feat[c], floor)), -obs_clip), obs_clip)
        r_obs[r, 9] = min(max(iteration[r] / iterations_per_run, -obs_clip), obs_clip)
        for c in range(d):
            r_obs[r, 10 + c] = min(max(prev_action[r, c], -obs_clip), obs_clip)
        pos = hist_len[r]
        hist[r, pos, 0] = rms
        hist[r, pos, 1] = base
        hist_len[r] = pos + 1
    return True


def _clip_loop(a, out, clipped):
    """``check_actions``' clipping in one call: ``out = min(max(a, -1), 1)`` (``np.clip``'s
    numbers) and ``clipped[i]``: a component of row i outside [-1, 1]. Returns False, at the
    first NaN or inf, instead (``out`` and ``clipped`` then undefined)."""
    for i in range(a.shape[0]):
        flag = False
        for c in range(a.shape[1]):
            v = a[i, c]
            if not np.isfinite(v):
                return False
            if v < -1.0:
                flag = True
                v = -1.0
            elif v > 1.0:
                flag = True
                v = 1.0
            out[i, c] = v
        clipped[i] = flag
    return True


def _fused_serial_loop(A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, path_kind, pcx, pcy, psize,
                       lo, hi, idx, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad, was,
                       base_was, pcg, meas_std, dist_std, u, u_base, e, eps,
                       direction, e_base, last_pos, rms_t, max_t, worst_e, worst_u, sat, rms_m,
                       max_m, trk, trk_m, dft, bins, bands):
    """The fused step, run after run on the calling thread."""
    for j in range(idx.shape[0]):
        _fused_run_c(j, A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, path_kind, pcx, pcy,
                     psize, lo, hi, idx, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad,
                     was, base_was, pcg, meas_std, dist_std, u, u_base, e, eps,
                     direction, e_base, last_pos, rms_t, max_t, worst_e, worst_u, sat, rms_m,
                     max_m, trk, trk_m, dft, bins, bands)


def _fused_parallel_loop(nthreads, counter, A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref,
                         path_kind, pcx, pcy, psize, lo, hi, idx, scheme, g, q_order, fs, g_base,
                         bqb, bqa, bqzi, bqpad, was, base_was, pcg, meas_std, dist_std, u,
                         u_base, e, eps, direction, e_base, last_pos, rms_t, max_t, worst_e,
                         worst_u, sat, rms_m, max_m, trk, trk_m, dft, bins, bands):
    """The fused step, the runs spread over Numba's threads: in groups of ``GROUP_RUNS`` for
    plants of 4 states per axis (the vector trial kernel), else one by one.

    The groups are handed out dynamically, from both ends: each of ``nthreads`` threads claims
    one group at a time (``counter (3,) int64``: claims so far, next group from the front, one
    past the next from the back; ``lanes.fetch_add``), the even threads from the front and the
    odd ones from the back, until all are claimed. A thread that the machine slows down (a
    shared VM's vCPU taken away for a while, another process) then does fewer groups instead of
    holding up the step, as it did under OpenMP's static halves; and when the threads keep
    pace, each takes the same runs as in the last step, whose learning state is still in its
    core's cache (handing groups out from one end only was slower than the static halves on
    this 2-core VM for that reason). Each group reads and writes only its own runs' rows, so
    the numbers do not depend on which thread took it."""
    if A.shape[1] == 4 and HAVE_LANES:
        ngroups = (idx.shape[0] + GROUP_RUNS - 1) // GROUP_RUNS
        counter[0] = 0
        counter[1] = 0
        counter[2] = ngroups
        for w in numba.prange(min(nthreads, ngroups)):
            while fetch_add(counter[0:1], 1) < ngroups:
                if w % 2 == 0:
                    gi = fetch_add(counter[1:2], 1)
                else:
                    gi = fetch_add(counter[2:3], -1) - 1
                _fused_group_c(gi, A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, path_kind,
                               pcx, pcy, psize, lo, hi, idx, scheme, g, q_order, fs, g_base, bqb,
                               bqa, bqzi, bqpad, was, base_was, pcg, meas_std, dist_std, u,
                               u_base, e, eps, direction, e_base, last_pos, rms_t, max_t,
                               worst_e, worst_u, sat, rms_m, max_m, trk, trk_m, dft, bins, bands)
        return
    for j in numba.prange(idx.shape[0]):
        _fused_run_c(j, A, B, C, cpl, c0, c1, ulim, hyst, x0, uf0, ref, path_kind, pcx, pcy,
                     psize, lo, hi, idx, scheme, g, q_order, fs, g_base, bqb, bqa, bqzi, bqpad,
                     was, base_was, pcg, meas_std, dist_std, u, u_base, e, eps,
                     direction, e_base, last_pos, rms_t, max_t, worst_e, worst_u, sat, rms_m,
                     max_m, trk, trk_m, dft, bins, bands)


if HAVE_NUMBA:
    from ..contour import _circle_kernel as _circle_c
    from ..contour import _circle_lanes_kernel as _circle_lanes_c
    from ..contour import _square_kernel as _square_c
    from ..lanes import (
        abs8,
        column8,
        fetch_add,
        lane,
        load8,
        load8_at,
        select_ge8,
        select_gt8,
        splat8,
        store_column8,
    )
    from ..schemes import _biquad_c, _even_extend_c, _filtfilt_row_c, _update_row_c
    from ..schemes import _butter_rows as _butter_c
    from ..seeding import HAVE_PCG64_KERNEL
    from ..seeding import pcg64_standard_normal as _normal_c
    from ..simulate import HAVE_LANES, _trial_lanes_c, _window_stats_kernel
    from ..simulate import _trial_kernel as _trial_c

    _worst_c = numba.njit(cache=True, nogil=True, inline="always")(_worst)
    _worst_row_c = numba.njit(cache=True, nogil=True, inline="always")(_worst_row)
    _q_is_order2_c = numba.njit(cache=True, nogil=True, inline="always")(_q_is_order2)
    _band_rms_c = numba.njit(cache=True, nogil=True)(_band_rms)
    _metrics_kernel = numba.njit(cache=True, nogil=True)(_metrics_loop)
    _metrics_pair_c = numba.njit(cache=True, nogil=True)(_metrics_pair)
    _filtfilt4_c = numba.njit(cache=True, nogil=True)(_filtfilt4_order2)
    _filtfilt_lanes_c = numba.njit(cache=True, nogil=True)(_filtfilt16_order2)
    _fused_inputs_c = numba.njit(cache=True, nogil=True)(_fused_inputs)
    _fused_outputs_c = numba.njit(cache=True, nogil=True)(_fused_outputs)
    _fused_run_c = numba.njit(cache=True, nogil=True)(_fused_run)
    _fused_group_c = numba.njit(cache=True, nogil=True)(_fused_group)
    # two functions, not one compiled twice: Numba's cache keys a function by its source, so
    # a parallel and a serial build of one function would share (and overwrite) one entry
    _fused_parallel = numba.njit(cache=True, nogil=True, parallel=True)(_fused_parallel_loop)
    _fused_serial = numba.njit(cache=True, nogil=True)(_fused_serial_loop)
    finish_step = numba.njit(cache=True, nogil=True)(_finish_loop)
    clip_actions = numba.njit(cache=True, nogil=True)(_clip_loop)

    def fused_step(*args) -> None:
        """The fused step compiled; batches of fewer than ``PARALLEL_MIN_RUNS`` runs stay on
        the calling thread (waking the thread pool costs more than it saves)."""
        if args[17].shape[0] < PARALLEL_MIN_RUNS:
            _fused_serial(*args)
        else:
            _fused_parallel(numba.get_num_threads(), np.empty(3, dtype=np.int64), *args)

    if not HAVE_PCG64_KERNEL:  # pragma: no cover - a Numba without the ported NumPy tables
        fused_step = finish_step = None  # the engine takes its reference path
else:  # pragma: no cover
    HAVE_LANES = False
    _worst_c = _worst
    _worst_row_c = _worst_row
    _q_is_order2_c = _q_is_order2
    _metrics_kernel = _metrics_loop
    fused_step = finish_step = clip_actions = None
