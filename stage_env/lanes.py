"""Eight float64 lanes as one LLVM vector value in Numba kernels (``<8 x double>``).

The closed-loop recursion of a trial is a chain of dependent scalar operations, so a CPU runs
it far below its arithmetic throughput. Numba does not vectorise across independent chains
(it switches LLVM's SLP vectoriser off), so this module gives the kernels an explicit vector
type: a ``Lanes8`` value is eight doubles in one register (one AVX-512 register, two AVX2
registers, four SSE2 registers: LLVM splits it for the machine).

Every operation is IEEE double arithmetic lane by lane, with no fast-math flags: ``a + b``,
``a - b``, ``a * b`` and ``a / b`` of two ``Lanes8`` give in each lane exactly what the scalar
operation gives, so a kernel that performs a scalar kernel's operations in its order gives the
same numbers bit for bit (the tests check this against ``trial._trial_general_loop`` and the other
scalar kernels).

Operations (all inside ``numba.njit`` code only):

- building: ``load8(a)`` (lanes ``a[0:8]`` of a 1-D float64 array), ``load8_at(a, j)``
  (``a[j:j + 8]``), ``splat8(x)`` (a float in every lane);
- gathers, lane ``l`` reading: ``column8(a, k)`` ``a[l, k]``; ``pairs8(a, k)`` ``a[l % 2, k]``
  (a reference of two axes); ``rows8(a, k)`` ``a[l // 2, l % 2, k]`` (4 trials of 2 axes);
  ``pair_rows8(a, k)`` ``a[l // 4, l % 2, k]`` (two trials per row of common noise);
- scatters, the inverses: ``store8_at(a, j, v)``, ``store_column8(a, k, v)``,
  ``store_rows8(a, k, v)``; ``lane(v, l)``: lane ``l`` as a float;
- arithmetic: ``+ - * /`` between two ``Lanes8``, ``abs8``, ``neg8`` (the sign bit, as the
  scalar ``abs`` and unary minus), ``sqrt8`` (correctly rounded, as ``np.sqrt``),
  ``swap_pairs8`` (lanes 1, 0, 3, 2, 5, 4, 7, 6);
- selects: ``select_gt8(a, b, x, y)`` / ``select_ge8``: ``x`` where ``a > b`` (``a >= b``;
  false for NaN), else ``y``; ``clamp8(v, hi, lo)``: ``hi`` where ``v > hi``, else ``lo`` where
  ``v < lo``, else ``v`` (what ``if v > hi: ... elif v < lo: ...`` gives, NaN kept);
  ``flag8(v, hi, lo, f)``: ``1.0`` where ``v > hi`` or ``v < lo``, else ``f``;
- and one scalar helper for the threads that run these kernels: ``fetch_add(counter, inc)``,
  an atomic ``counter[0] += inc`` that returns the old value.
"""

from __future__ import annotations

import operator

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, models, overload, register_model

WIDTH = 8
_VEC = ir.VectorType(ir.DoubleType(), WIDTH)


class Lanes8Type(types.Type):
    """Numba type of eight float64 lanes."""

    def __init__(self) -> None:
        super().__init__(name="Lanes8")


lanes8 = Lanes8Type()


@register_model(Lanes8Type)
class _Lanes8Model(models.PrimitiveModel):
    def __init__(self, dmm, fe_type) -> None:
        super().__init__(dmm, fe_type, _VEC)


def _i32(value: int) -> ir.Constant:
    return ir.Constant(ir.IntType(32), value)


def _is_float_array(a, ndim: int) -> bool:
    return isinstance(a, types.Array) and a.dtype == types.float64 and a.ndim == ndim


def _lane_pointers(context, builder, sig, args, index_of):
    """The 8 element pointers of the array argument ``args[0]``: lane ``l`` at the index tuple
    ``index_of(builder, context, l, k)`` (ints or LLVM values), ``k = args[1]`` as intp (None
    when the intrinsic takes no index)."""
    aryty = sig.args[0]
    ary = context.make_array(aryty)(context, builder, value=args[0])
    k = context.cast(builder, args[1], sig.args[1], types.intp) if len(sig.args) > 1 else None
    ptrs = []
    for lane_index in range(WIDTH):
        idx = [i if isinstance(i, ir.Value) else context.get_constant(types.intp, i)
               for i in index_of(builder, context, lane_index, k)]
        ptrs.append(cgutils.get_item_pointer(context, builder, aryty, ary, idx))
    return ptrs


def _gather_codegen(index_of):
    def codegen(context, builder, sig, args):
        vec = ir.Constant(_VEC, None)
        for lane_index, ptr in enumerate(_lane_pointers(context, builder, sig, args, index_of)):
            vec = builder.insert_element(vec, builder.load(ptr), _i32(lane_index))
        return vec

    return codegen


def _gather(ndim: int, index_of):
    """An intrinsic ``f(a, k)`` whose lane ``l`` loads the element ``index_of(l, k)``."""

    @intrinsic
    def gather(typingctx, a, k):
        if not (_is_float_array(a, ndim) and isinstance(k, types.Integer)):
            return None
        return lanes8(a, k), _gather_codegen(index_of)

    return gather


def _scatter(ndim: int, index_of):
    """An intrinsic ``f(a, k, v)`` storing lane ``l`` of ``v`` at ``index_of(l, k)``."""

    @intrinsic
    def scatter(typingctx, a, k, v):
        if not (_is_float_array(a, ndim) and isinstance(k, types.Integer) and v == lanes8):
            return None

        def codegen(context, builder, sig, args):
            for lane_index, ptr in enumerate(_lane_pointers(context, builder, sig, args, index_of)):
                builder.store(builder.extract_element(args[2], _i32(lane_index)), ptr)
            return context.get_dummy_value()

        return types.none(a, k, v), codegen

    return scatter


def _offset(builder, context, lane_index, k):
    return (builder.add(k, context.get_constant(types.intp, lane_index)),)


@intrinsic
def load8(typingctx, a):
    """Lanes ``a[0:8]`` of a 1-D float64 array (the caller guarantees 8 elements)."""
    if not _is_float_array(a, 1):
        return None
    return lanes8(a), _gather_codegen(lambda b, c, lane_index, k: (lane_index,))


load8_at = _gather(1, _offset)
load8_at.__doc__ = "Lanes ``a[j:j + 8]`` of a 1-D float64 array (``j + 8 <= len(a)``)."
store8_at = _scatter(1, _offset)
store8_at.__doc__ = "``a[j:j + 8] = v`` for a 1-D float64 array."
column8 = _gather(2, lambda b, c, lane_index, k: (lane_index, k))
column8.__doc__ = "Lanes ``a[0:8, k]`` of a 2-D float64 array of at least 8 rows."
store_column8 = _scatter(2, lambda b, c, lane_index, k: (lane_index, k))
store_column8.__doc__ = "``a[l, k] = v[l]`` for the eight lanes of ``v`` (a 2-D array)."
pairs8 = _gather(2, lambda b, c, lane_index, k: (lane_index % 2, k))
pairs8.__doc__ = "Lanes ``a[l % 2, k]`` of a 2-D float64 array of two rows (one per axis)."
rows8 = _gather(3, lambda b, c, lane_index, k: (lane_index // 2, lane_index % 2, k))
rows8.__doc__ = "Lanes ``a[l // 2, l % 2, k]`` of a 3-D float64 array (4 rows of 2 axes)."
store_rows8 = _scatter(3, lambda b, c, lane_index, k: (lane_index // 2, lane_index % 2, k))
store_rows8.__doc__ = "``a[l // 2, l % 2, k] = v[l]`` for the eight lanes of ``v``."
pair_rows8 = _gather(3, lambda b, c, lane_index, k: (lane_index // 4, lane_index % 2, k))
pair_rows8.__doc__ = ("Lanes ``a[l // 4, l % 2, k]`` of a 3-D float64 array (2 rows of 2 axes, "
                      "each read by two trials, such as common noise).")


@intrinsic
def splat8(typingctx, x):
    """A float in all eight lanes."""
    if not isinstance(x, types.Float):
        return None

    def codegen(context, builder, sig, args):
        value = context.cast(builder, args[0], sig.args[0], types.float64)
        vec = ir.Constant(_VEC, None)
        for lane_index in range(WIDTH):
            vec = builder.insert_element(vec, value, _i32(lane_index))
        return vec

    return lanes8(x), codegen


@intrinsic
def lane(typingctx, v, index):
    """Lane ``index`` of ``v`` as a float."""
    if not (v == lanes8 and isinstance(index, types.Integer)):
        return None

    def codegen(context, builder, sig, args):
        return builder.extract_element(args[0], args[1])

    return types.float64(v, index), codegen


def _binary(op_name: str):
    @intrinsic
    def op(typingctx, a, b):
        if not (a == lanes8 and b == lanes8):
            return None

        def codegen(context, builder, sig, args):
            return getattr(builder, op_name)(args[0], args[1])

        return lanes8(a, b), codegen

    return op


def _register_operator(py_op, op_name: str) -> None:
    impl = _binary(op_name)

    @overload(py_op)
    def _ov(a, b):
        if a == lanes8 and b == lanes8:
            return lambda a, b: impl(a, b)
        return None


for _py_op, _name in ((operator.add, "fadd"), (operator.sub, "fsub"), (operator.mul, "fmul"),
                      (operator.truediv, "fdiv")):
    _register_operator(_py_op, _name)


def _unary(build, doc: str):
    """An intrinsic of one ``Lanes8`` whose LLVM code is ``build(builder, v)``."""

    @intrinsic
    def op(typingctx, v):
        if v != lanes8:
            return None

        def codegen(context, builder, sig, args):
            return build(builder, args[0])

        return lanes8(v), codegen

    op.__doc__ = doc
    return op


def _unary_llvm(name: str, doc: str):
    """An intrinsic applying LLVM's ``llvm.<name>`` to every lane."""

    def build(builder, v):
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_VEC, [_VEC]), f"llvm.{name}.v{WIDTH}f64")
        return builder.call(fn, [v])

    return _unary(build, doc)


_PAIR_SWAP = ir.Constant(ir.VectorType(ir.IntType(32), WIDTH), [i ^ 1 for i in range(WIDTH)])

abs8 = _unary_llvm("fabs", "``abs`` of each lane (the sign bit cleared, as the scalar ``abs``).")
sqrt8 = _unary_llvm(
    "sqrt", "``sqrt`` of each lane (IEEE, correctly rounded: the scalar ``np.sqrt``'s number).")
neg8 = _unary(lambda builder, v: builder.fneg(v),
              "``-v`` lane by lane (the sign bit flipped, as the scalar unary minus).")
swap_pairs8 = _unary(lambda builder, v: builder.shuffle_vector(v, v, _PAIR_SWAP),
                     "Lanes 1, 0, 3, 2, 5, 4, 7, 6 of ``v`` (the other axis of each pair).")


def _select_cmp(op: str):
    @intrinsic
    def select(typingctx, a, b, x, y):
        if not all(t == lanes8 for t in (a, b, x, y)):
            return None

        def codegen(context, builder, sig, args):
            cond = builder.fcmp_ordered(op, args[0], args[1])
            return builder.select(cond, args[2], args[3])

        return lanes8(a, b, x, y), codegen

    return select


select_gt8 = _select_cmp(">")
select_gt8.__doc__ = "``x`` where ``a > b`` (false for NaN), else ``y``."
select_ge8 = _select_cmp(">=")
select_ge8.__doc__ = "``x`` where ``a >= b`` (false for NaN), else ``y``."


@intrinsic
def clamp8(typingctx, v, hi, lo):
    """``hi`` where ``v > hi``, else ``lo`` where ``v < lo``, else ``v``."""
    if not (v == lanes8 and hi == lanes8 and lo == lanes8):
        return None

    def codegen(context, builder, sig, args):
        x, h, lo_ = args
        below = builder.select(builder.fcmp_ordered("<", x, lo_), lo_, x)
        return builder.select(builder.fcmp_ordered(">", x, h), h, below)

    return lanes8(v, hi, lo), codegen


@intrinsic
def flag8(typingctx, v, hi, lo, f):
    """``1.0`` in the lanes where ``v > hi`` or ``v < lo``, else the lanes of ``f``."""
    if not (v == lanes8 and hi == lanes8 and lo == lanes8 and f == lanes8):
        return None

    def codegen(context, builder, sig, args):
        x, h, lo_, flags = args
        out = builder.or_(builder.fcmp_ordered(">", x, h), builder.fcmp_ordered("<", x, lo_))
        return builder.select(out, ir.Constant(_VEC, [1.0] * WIDTH), flags)

    return lanes8(v, hi, lo, f), codegen


@intrinsic
def fetch_add(typingctx, counter, inc):
    """``counter[0] += inc`` as one atomic operation (sequentially consistent) on a 1-D int64
    array; returns the value before the addition. Not a lane operation: the fused step's
    threads share one counter to take its groups of runs one at a time."""
    if not (isinstance(counter, types.Array) and counter.dtype == types.int64
            and counter.ndim == 1 and isinstance(inc, types.Integer)):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary,
                                       [context.get_constant(types.intp, 0)])
        value = context.cast(builder, args[1], sig.args[1], types.int64)
        return builder.atomic_rmw("add", ptr, value, "seq_cst")

    return types.int64(counter, inc), codegen
