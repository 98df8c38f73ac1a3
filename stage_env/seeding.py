"""NumPy's seeding of a noise stream, for many seeds at once.

A ``simulate.NoiseStream(seed)`` seeds its two ``PCG64`` generators with the children of
``numpy.random.SeedSequence(seed).spawn(2)``. Made one by one, that takes about 20 us per stream
in NumPy's objects, which is most of the cost of starting 64 runs of the vector environment
(every 30 steps). ``pcg64_spawn_states`` computes the same generator states for a batch of
seeds: SeedSequence's hash (M. O'Neill's ``seed_seq`` alternative, as NumPy implements it:
pool size 4, the run entropy padded to the pool size because a spawn key follows) in one
compiled loop, then PCG64's seeding (``pcg64_set_seed``: two steps of the 128-bit LCG) in
Python integers. The states are NumPy's exactly; the tests compare them for many seeds.
"""

from __future__ import annotations

import numpy as np

_INIT_A, _MULT_A = 0x43B0D7E5, 0x931E8875
_INIT_B, _MULT_B = 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_M32 = 0xFFFFFFFF
_PCG_MULT = (2549297995355413924 << 64) | 4865540595714422341
_M128 = (1 << 128) - 1
#: Seeds this module handles (one 32-bit word of entropy); others go through NumPy.
MAX_SEED = 2**32


def _hashmix(value, hc):
    value = (value ^ hc) & _M32
    hc = (hc * _MULT_A) & _M32
    value = (value * hc) & _M32
    return value ^ (value >> 16), hc


def _mix(x, y):
    r = (_MIX_L * x - _MIX_R * y) & _M32
    return r ^ (r >> 16)


def _seed_words_loop(seeds, children, out):
    """``SeedSequence(seeds[j], spawn_key=(children[j],)).generate_state(8, uint32)`` into
    ``out[j]`` (int64 array (n, 8), one 32-bit word per element). The arithmetic is on int64:
    products wrap modulo 2**64, which keeps their low 32 bits, and every product is masked to
    32 bits before a shift."""
    for j in range(seeds.shape[0]):
        ent = (seeds[j] & _M32, 0, 0, 0, children[j] & _M32)
        hc = _INIT_A
        p0, hc = _hashmix(ent[0], hc)
        p1, hc = _hashmix(ent[1], hc)
        p2, hc = _hashmix(ent[2], hc)
        p3, hc = _hashmix(ent[3], hc)
        pool = [p0, p1, p2, p3]
        for s in range(4):
            for d in range(4):
                if s != d:
                    h, hc = _hashmix(pool[s], hc)
                    pool[d] = _mix(pool[d], h)
        for d in range(4):
            h, hc = _hashmix(ent[4], hc)
            pool[d] = _mix(pool[d], h)
        hb = _INIT_B
        for i in range(8):
            v = (pool[i % 4] ^ hb) & _M32
            hb = (hb * _MULT_B) & _M32
            v = (v * hb) & _M32
            out[j, i] = v ^ (v >> 16)


try:  # pragma: no cover - exercised implicitly
    import numba

    _hashmix = numba.njit(cache=True, inline="always")(_hashmix)
    _mix = numba.njit(cache=True, inline="always")(_mix)
    _seed_words = numba.njit(cache=True, nogil=True)(_seed_words_loop)
except ImportError:  # pragma: no cover
    _seed_words = _seed_words_loop


def pcg64_spawn_states(seeds) -> tuple[list[dict], list[dict]]:
    """The ``PCG64`` states of the two children of ``SeedSequence(seed).spawn(2)`` of each seed.

    Parameters
    ----------
    seeds : sequence of int
        Seeds in ``[0, MAX_SEED)``.

    Returns
    -------
    (list of dict, list of dict)
        ``bit_generator.state`` dicts of child 0 (gauge noise) and child 1 (disturbance), one
        per seed, equal to ``PCG64(SeedSequence(seed).spawn(2)[c]).state``.
    """
    s = np.asarray(seeds, dtype=np.int64)
    if s.size and (s.min() < 0 or s.max() >= MAX_SEED):
        raise ValueError(f"seeds must lie in [0, {MAX_SEED}), got {s.min()} ... {s.max()}")
    n = s.size
    words = np.empty((2 * n, 8), dtype=np.int64)
    _seed_words(np.concatenate([s, s]), np.repeat(np.array([0, 1], dtype=np.int64), n), words)
    # generate_state(4, uint64): little-endian pairs of 32-bit words
    w = words.astype(np.uint64)
    u64 = (w[:, 0::2] | (w[:, 1::2] << np.uint64(32))).tolist()
    states = []
    for s_hi, s_lo, i_hi, i_lo in u64:
        inc = ((((i_hi << 64) | i_lo) << 1) | 1) & _M128
        state = (((inc + ((s_hi << 64) | s_lo)) * _PCG_MULT) + inc) & _M128
        states.append({"bit_generator": "PCG64", "state": {"state": state, "inc": inc},
                       "has_uint32": 0, "uinteger": 0})
    return states[:n], states[n:]
