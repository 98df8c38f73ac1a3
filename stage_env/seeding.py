"""NumPy's seeding of a noise stream, for many seeds at once.

A ``NoiseStream(seed)`` seeds its two ``PCG64`` generators with the children of
``numpy.random.SeedSequence(seed).spawn(2)``. Made one by one, that takes about 20 us per stream
in NumPy's objects, which is most of the cost of starting 64 runs of the vector environment
(every 30 steps). ``pcg64_spawn_states`` computes the same generator states for a batch of
seeds: SeedSequence's hash (M. O'Neill's ``seed_seq`` alternative, as NumPy implements it:
pool size 4, the run entropy padded to the pool size because a spawn key follows) in one
compiled loop, then PCG64's seeding (``pcg64_set_seed``: two steps of the 128-bit LCG) in
another, on 128-bit words (``pcg64_spawn_array``; in Python integers where Numba is missing).
The states are NumPy's exactly; the tests compare them for many seeds.

``pcg64_standard_normal`` draws ``Generator(PCG64).standard_normal`` inside compiled kernels
from a state held in four ``uint64`` words (``pcg64_spawn_array``): PCG64's 128-bit LCG step
(``state = state * MULT + inc``, as LLVM ``i128`` arithmetic) and its XSL-RR output, then
NumPy's ziggurat (``random_standard_normal``, with the tables NumPy's C code uses, as Numba
ports them), inlined, so that the state stays in registers. Numba's own ``Generator`` calls
NumPy's bit generator through a function pointer for every number (about half of the time of a
draw). The numbers and the final states are NumPy's bit for bit (tests).
"""

from __future__ import annotations

import numba
import numpy as np

_INIT_A, _MULT_A = 0x43B0D7E5, 0x931E8875
_INIT_B, _MULT_B = 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_M32 = 0xFFFFFFFF
_PCG_MULT = (2549297995355413924 << 64) | 4865540595714422341
_M128 = (1 << 128) - 1
_M64 = (1 << 64) - 1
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


_hashmix = numba.njit(cache=True, inline="always")(_hashmix)
_mix = numba.njit(cache=True, inline="always")(_mix)
_seed_words = numba.njit(cache=True, nogil=True)(_seed_words_loop)


def pcg64_spawn_array(seeds) -> np.ndarray:
    """The ``PCG64`` states of ``NoiseStream(seed)``'s two generators as words:
    ``(len(seeds), 2, 4) uint64``, child c of seed j in row ``[j, c]`` as (state >> 64,
    state & MASK64, inc >> 64, inc & MASK64), the form ``pcg64_standard_normal`` reads. Seeds in
    ``[0, MAX_SEED)`` are seeded in two compiled loops (SeedSequence's hash, then PCG64's
    seeding in 128-bit words); others go through NumPy."""
    seeds = [int(v) for v in seeds]
    n = len(seeds)
    out = np.empty((n, 2, 4), dtype=np.uint64)
    if all(0 <= v < MAX_SEED for v in seeds):
        if _spawn_words is not None:
            _spawn_words(_hash_words(np.asarray(seeds, dtype=np.int64)), out)
            return out
        meas, dist = _spawn_states_python(seeds)
    else:  # rare: NoiseStream's own seeding, the definition the fast path reproduces
        streams = [NoiseStream(v) for v in seeds]
        meas = [st.measurement.bit_generator.state for st in streams]
        dist = [st.disturbance.bit_generator.state for st in streams]
    for j, pair in enumerate(zip(meas, dist, strict=True)):
        for c, st in enumerate(pair):
            state, inc = st["state"]["state"], st["state"]["inc"]
            out[j, c] = (state >> 64, state & _M64, inc >> 64, inc & _M64)
    return out


def _hash_words(s: np.ndarray) -> np.ndarray:
    """``SeedSequence(s[j], spawn_key=(c,)).generate_state(8, uint32)`` of child c = 0 (rows
    :n) and c = 1 (rows n:), as int64 ``(2 n, 8)``."""
    n = s.size
    words = np.empty((2 * n, 8), dtype=np.int64)
    _seed_words(np.concatenate([s, s]), np.repeat(np.array([0, 1], dtype=np.int64), n), words)
    return words


def _spawn_states_python(seeds) -> tuple[list[dict], list[dict]]:
    """PCG64's seeding of the hashed words in Python integers (without Numba)."""
    n = len(seeds)
    w = _hash_words(np.asarray(seeds, dtype=np.int64)).astype(np.uint64)
    # generate_state(4, uint64): little-endian pairs of 32-bit words
    u64 = (w[:, 0::2] | (w[:, 1::2] << np.uint64(32))).tolist()
    states = []
    for s_hi, s_lo, i_hi, i_lo in u64:
        inc = ((((i_hi << 64) | i_lo) << 1) | 1) & _M128
        state = (((inc + ((s_hi << 64) | s_lo)) * _PCG_MULT) + inc) & _M128
        states.append({"bit_generator": "PCG64", "state": {"state": state, "inc": inc},
                       "has_uint32": 0, "uinteger": 0})
    return states[:n], states[n:]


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
    if _spawn_words is None:
        return _spawn_states_python(seeds)
    words = pcg64_spawn_array(s.tolist())
    states = [[{"bit_generator": "PCG64",
                "state": {"state": int(w[c, 0]) << 64 | int(w[c, 1]),
                          "inc": int(w[c, 2]) << 64 | int(w[c, 3])},
                "has_uint32": 0, "uinteger": 0} for w in words] for c in range(2)]
    return states[0], states[1]


def _spawn_words_loop(words, out):
    """PCG64's seeding (``pcg64_set_seed``) of hashed words ``words (2 n, 8)`` (``_hash_words``)
    into state words ``out (n, 2, 4)``: ``inc = (initseq << 1) | 1`` and ``state = (inc +
    initstate) * MULT + inc`` modulo 2**128, in (hi, lo) uint64 words."""
    n = out.shape[0]
    for j in range(2 * n):
        w = words[j]
        s_hi = np.uint64(w[0]) | (np.uint64(w[1]) << _U32)
        s_lo = np.uint64(w[2]) | (np.uint64(w[3]) << _U32)
        i_hi = np.uint64(w[4]) | (np.uint64(w[5]) << _U32)
        i_lo = np.uint64(w[6]) | (np.uint64(w[7]) << _U32)
        inc_hi = (i_hi << _U1) | (i_lo >> _U63)
        inc_lo = (i_lo << _U1) | _U1
        lo = inc_lo + s_lo
        hi = inc_hi + s_hi + (_U1 if lo < inc_lo else _U0)
        st_hi, st_lo = _lcg_step(hi, lo, inc_hi, inc_lo)
        row = out[j % n, j // n]
        row[0] = st_hi
        row[1] = st_lo
        row[2] = inc_hi
        row[3] = inc_lo


def _next64(s_hi, s_lo, i_hi, i_lo):
    """PCG64's ``next64``: one LCG step, then XSL-RR of the new state; returns the number and
    the new state words."""
    s_hi, s_lo = _lcg_step(s_hi, s_lo, i_hi, i_lo)
    x = s_hi ^ s_lo
    rot = s_hi >> _U58
    return (x >> rot) | (x << ((_U64 - rot) & _U63)), s_hi, s_lo


def _next_double(s_hi, s_lo, i_hi, i_lo):
    """PCG64's ``next_double``: the top 53 bits of ``next64`` over 2**53."""
    r, s_hi, s_lo = _next64(s_hi, s_lo, i_hi, i_lo)
    return (r >> _U11) * (1.0 / 9007199254740992.0), s_hi, s_lo


def _standard_normal(s_hi, s_lo, i_hi, i_lo):
    """NumPy's ``random_standard_normal`` (ziggurat) on PCG64 state words; returns the number
    and the new state words (statement for statement Numba's port of NumPy's C function, the
    sign applied by a product instead of a branch)."""
    while True:
        r, s_hi, s_lo = _next64(s_hi, s_lo, i_hi, i_lo)
        idx = r & _UFF
        r >>= _U8
        sign = r & _U1
        rabs = (r >> _U1) & _MASK52
        # -x where the sign bit is set, as a product with -1.0 (exact) instead of a branch
        # that fails half the time: the same numbers at half the cost
        x = rabs * _WI[idx] * (1.0 - 2.0 * float(sign))
        if rabs < _KI[idx]:
            return x, s_hi, s_lo
        if idx == _U0:
            while True:
                d, s_hi, s_lo = _next_double(s_hi, s_lo, i_hi, i_lo)
                xx = -_NOR_INV_R * np.log1p(-d)
                d, s_hi, s_lo = _next_double(s_hi, s_lo, i_hi, i_lo)
                yy = -np.log1p(-d)
                if yy + yy > xx * xx:
                    if ((rabs >> _U8) & _U1) == _U1:
                        return -(_NOR_R + xx), s_hi, s_lo
                    return _NOR_R + xx, s_hi, s_lo
        else:
            d, s_hi, s_lo = _next_double(s_hi, s_lo, i_hi, i_lo)
            if (_FI[idx - _U1] - _FI[idx]) * d + _FI[idx] < np.exp(-0.5 * x * x):
                return x, s_hi, s_lo


def _standard_normal_fill(words, out, scale):
    """``out[...] = Generator(PCG64).standard_normal(out.shape) * scale`` in C order, from and
    back to the state ``words`` ((4,) uint64, see ``pcg64_spawn_array``); ``out`` 2-D."""
    s_hi, s_lo, i_hi, i_lo = words[0], words[1], words[2], words[3]
    for a in range(out.shape[0]):
        for t in range(out.shape[1]):
            x, s_hi, s_lo = _standard_normal(s_hi, s_lo, i_hi, i_lo)
            out[a, t] = x * scale
    words[0] = s_hi
    words[1] = s_lo


# The compiled draws use Numba's private ziggurat constants and an LLVM intrinsic; should a
# Numba release move them, ``HAVE_PCG64_KERNEL`` is False and the engine takes its batch path
# (NumPy's generators, the same numbers) instead of failing at import.
try:  # pragma: no cover - exercised implicitly
    from llvmlite import ir as _ir
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic
    from numba.np.random._constants import fi_double as _FI
    from numba.np.random._constants import ki_double as _KI
    from numba.np.random._constants import wi_double as _WI
    from numba.np.random._constants import ziggurat_nor_inv_r as _NOR_INV_R
    from numba.np.random._constants import ziggurat_nor_r as _NOR_R

    _U0, _U1, _U8, _U11 = np.uint64(0), np.uint64(1), np.uint64(8), np.uint64(11)
    _U32 = np.uint64(32)
    _U58, _U63, _U64, _UFF = np.uint64(58), np.uint64(63), np.uint64(64), np.uint64(0xFF)
    _MASK52 = np.uint64(0x000FFFFFFFFFFFFF)

    @_intrinsic
    def _lcg_step(typingctx, s_hi, s_lo, i_hi, i_lo):
        """(state * MULT + inc) mod 2**128 of PCG64 in LLVM ``i128``, as (hi, lo) words."""
        u64 = _types.uint64
        sig = _types.UniTuple(u64, 2)(u64, u64, u64, u64)

        def codegen(context, builder, signature, args):
            i128, i64 = _ir.IntType(128), _ir.IntType(64)
            sh = _ir.Constant(i128, 64)

            def join(hi, lo):
                return builder.or_(builder.shl(builder.zext(hi, i128), sh), builder.zext(lo, i128))

            state = join(args[0], args[1])
            inc = join(args[2], args[3])
            new = builder.add(builder.mul(state, _ir.Constant(i128, _PCG_MULT)), inc)
            hi = builder.trunc(builder.lshr(new, sh), i64)
            lo = builder.trunc(new, i64)
            return context.make_tuple(builder, signature.return_type, [hi, lo])

        return sig, codegen

    _next64 = numba.njit(cache=True, inline="always")(_next64)
    _next_double = numba.njit(cache=True, inline="always")(_next_double)
    _standard_normal = numba.njit(cache=True, inline="always")(_standard_normal)
    pcg64_standard_normal = numba.njit(cache=True, nogil=True)(_standard_normal_fill)
    _spawn_words = numba.njit(cache=True, nogil=True)(_spawn_words_loop)
    HAVE_PCG64_KERNEL = True
except ImportError:  # pragma: no cover
    pcg64_standard_normal = _spawn_words = None
    HAVE_PCG64_KERNEL = False


class NoiseStream:
    """The noise of one seed: independent generators for gauge noise and disturbance
    (``SeedSequence(seed).spawn(2)``)."""

    __slots__ = ("seed", "measurement", "disturbance")

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        meas, dist = np.random.SeedSequence(self.seed).spawn(2)
        self.measurement = np.random.Generator(np.random.PCG64(meas))
        self.disturbance = np.random.Generator(np.random.PCG64(dist))
