"""Eight float64 lanes as one LLVM vector value in Numba kernels (``<8 x double>``).

The closed-loop recursion of a trial is a chain of dependent scalar operations, so a CPU runs
it far below its arithmetic throughput. Numba does not vectorise across independent chains
(it switches LLVM's SLP vectoriser off), so this module gives the kernels an explicit vector
type: a ``Lanes8`` value is eight doubles in one register (one AVX-512 register, two AVX2
registers, four SSE2 registers: LLVM splits it for the machine).

Every operation is IEEE double arithmetic lane by lane, with no fast-math flags: ``a + b``,
``a - b`` and ``a * b`` of two ``Lanes8`` give in each lane exactly what the scalar operation
gives, so a kernel that performs the scalar kernel's operations in its order gives the same
numbers bit for bit (the tests check this against ``simulate._trial4_loop``).

Operations (all inside ``numba.njit`` code only):

- ``load8(a)``: lanes ``a[0:8]`` of a 1-D float64 array; ``splat8(x)``: a float in every lane;
- ``pairs8(a, k)``: lanes ``a[l % 2, k]`` of a 2-D array (a reference of two axes);
- ``rows8(a, k)``: lanes ``a[l // 2, l % 2, k]`` of a 3-D array (4 trials of 2 axes), and
  ``store_rows8(a, k, v)`` its inverse; ``pair_rows8(a, k)``: lanes ``a[l // 4, l % 2, k]``
  (two trials per row);
- ``lane(v, l)``: lane ``l`` as a float;
- ``+``, ``-``, ``*`` between two ``Lanes8``, ``abs8(v)``, ``swap_pairs8(v)`` (lanes
  1, 0, 3, 2, 5, 4, 7, 6);
- ``clamp8(v, hi, lo)``: ``hi`` where ``v > hi``, else ``lo`` where ``v < lo``, else ``v``
  (what ``if v > hi: ... elif v < lo: ...`` gives, NaN kept);
- ``flag8(v, hi, lo, f)``: ``1.0`` where ``v > hi`` or ``v < lo``, else ``f``;
- ``load8_at(a, j)``, ``store8_at(a, j, v)``: lanes ``a[j:j + 8]`` of a 1-D array;
- ``/``, ``sqrt8(v)``, ``neg8(v)``; ``select_gt8(a, b, x, y)`` and ``select_ge8``: ``x`` where
  ``a > b`` (``a >= b``; false for NaN), else ``y``.
"""

from __future__ import annotations

import operator

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, models, overload, register_model

WIDTH = 8
_DOUBLE = ir.DoubleType()
_VEC = ir.VectorType(_DOUBLE, WIDTH)


def _i32(value: int) -> ir.Constant:
    return ir.Constant(ir.IntType(32), value)


class Lanes8Type(types.Type):
    """Numba type of eight float64 lanes."""

    def __init__(self) -> None:
        super().__init__(name="Lanes8")


lanes8 = Lanes8Type()


@register_model(Lanes8Type)
class _Lanes8Model(models.PrimitiveModel):
    def __init__(self, dmm, fe_type) -> None:
        super().__init__(dmm, fe_type, _VEC)


def _is_float_array(a, ndim: int) -> bool:
    return isinstance(a, types.Array) and a.dtype == types.float64 and a.ndim == ndim


def _item_pointer(context, builder, aryty, ary, indices):
    return cgutils.get_item_pointer(context, builder, aryty, ary, indices)


@intrinsic
def load8(typingctx, a):
    """Lanes ``a[0:8]`` of a 1-D float64 array (the caller guarantees 8 elements)."""
    if not _is_float_array(a, 1):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        vec = ir.Constant(_VEC, None)
        for lane_index in range(WIDTH):
            ptr = _item_pointer(context, builder, aryty, ary,
                                [context.get_constant(types.intp, lane_index)])
            vec = builder.insert_element(vec, builder.load(ptr), _i32(lane_index))
        return vec

    return lanes8(a), codegen


def _gather_codegen(index_of):
    """Codegen of a gather whose lane ``l`` reads ``a[index_of(l) + (k,)]``."""

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        kk = context.cast(builder, args[1], sig.args[1], types.intp)
        vec = ir.Constant(_VEC, None)
        for lane_index in range(WIDTH):
            idx = [context.get_constant(types.intp, i) for i in index_of(lane_index)] + [kk]
            ptr = _item_pointer(context, builder, aryty, ary, idx)
            vec = builder.insert_element(vec, builder.load(ptr), _i32(lane_index))
        return vec

    return codegen


@intrinsic
def pairs8(typingctx, a, k):
    """Lanes ``a[l % 2, k]`` of a 2-D float64 array of two rows (one per axis)."""
    if not (_is_float_array(a, 2) and isinstance(k, types.Integer)):
        return None
    return lanes8(a, k), _gather_codegen(lambda lane_index: (lane_index % 2,))


@intrinsic
def rows8(typingctx, a, k):
    """Lanes ``a[l // 2, l % 2, k]`` of a 3-D float64 array (4 rows of 2 axes)."""
    if not (_is_float_array(a, 3) and isinstance(k, types.Integer)):
        return None
    return lanes8(a, k), _gather_codegen(lambda lane_index: (lane_index // 2, lane_index % 2))


@intrinsic
def store_rows8(typingctx, a, k, v):
    """``a[l // 2, l % 2, k] = v[l]`` for the eight lanes of ``v``."""
    if not (_is_float_array(a, 3) and isinstance(k, types.Integer) and v == lanes8):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        kk = context.cast(builder, args[1], sig.args[1], types.intp)
        for lane_index in range(WIDTH):
            idx = [context.get_constant(types.intp, lane_index // 2),
                   context.get_constant(types.intp, lane_index % 2), kk]
            ptr = _item_pointer(context, builder, aryty, ary, idx)
            builder.store(builder.extract_element(args[2], _i32(lane_index)), ptr)
        return context.get_dummy_value()

    return types.none(a, k, v), codegen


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


_add8 = _binary("fadd")
_sub8 = _binary("fsub")
_mul8 = _binary("fmul")


@overload(operator.add)
def _ov_add(a, b):
    if a == lanes8 and b == lanes8:
        return lambda a, b: _add8(a, b)
    return None


@overload(operator.sub)
def _ov_sub(a, b):
    if a == lanes8 and b == lanes8:
        return lambda a, b: _sub8(a, b)
    return None


@overload(operator.mul)
def _ov_mul(a, b):
    if a == lanes8 and b == lanes8:
        return lambda a, b: _mul8(a, b)
    return None


@intrinsic
def abs8(typingctx, v):
    """``abs`` of each lane (the sign bit cleared, as the scalar ``abs``)."""
    if v != lanes8:
        return None

    def codegen(context, builder, sig, args):
        fabs = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_VEC, [_VEC]), f"llvm.fabs.v{WIDTH}f64")
        return builder.call(fabs, [args[0]])

    return lanes8(v), codegen


@intrinsic
def swap_pairs8(typingctx, v):
    """Lanes 1, 0, 3, 2, 5, 4, 7, 6 of ``v`` (the other axis of each pair)."""
    if v != lanes8:
        return None

    def codegen(context, builder, sig, args):
        mask = ir.Constant(ir.VectorType(ir.IntType(32), WIDTH),
                           [i ^ 1 for i in range(WIDTH)])
        return builder.shuffle_vector(args[0], args[0], mask)

    return lanes8(v), codegen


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
def load8_at(typingctx, a, j):
    """Lanes ``a[j:j + 8]`` of a 1-D float64 array (the caller guarantees ``j + 8 <= len(a)``)."""
    if not (_is_float_array(a, 1) and isinstance(j, types.Integer)):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        jj = context.cast(builder, args[1], sig.args[1], types.intp)
        vec = ir.Constant(_VEC, None)
        for lane_index in range(WIDTH):
            idx = builder.add(jj, context.get_constant(types.intp, lane_index))
            ptr = _item_pointer(context, builder, aryty, ary, [idx])
            vec = builder.insert_element(vec, builder.load(ptr), _i32(lane_index))
        return vec

    return lanes8(a, j), codegen


@intrinsic
def store8_at(typingctx, a, j, v):
    """``a[j:j + 8] = v`` for a 1-D float64 array."""
    if not (_is_float_array(a, 1) and isinstance(j, types.Integer) and v == lanes8):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        jj = context.cast(builder, args[1], sig.args[1], types.intp)
        for lane_index in range(WIDTH):
            idx = builder.add(jj, context.get_constant(types.intp, lane_index))
            ptr = _item_pointer(context, builder, aryty, ary, [idx])
            builder.store(builder.extract_element(args[2], _i32(lane_index)), ptr)
        return context.get_dummy_value()

    return types.none(a, j, v), codegen


_div8 = _binary("fdiv")


@overload(operator.truediv)
def _ov_truediv(a, b):
    if a == lanes8 and b == lanes8:
        return lambda a, b: _div8(a, b)
    return None


def _unary_intrinsic(name: str):
    @intrinsic
    def op(typingctx, v):
        if v != lanes8:
            return None

        def codegen(context, builder, sig, args):
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(_VEC, [_VEC]), f"llvm.{name}.v{WIDTH}f64")
            return builder.call(fn, [args[0]])

        return lanes8(v), codegen

    return op


#: ``sqrt`` of each lane (IEEE, correctly rounded: the scalar ``np.sqrt``'s number).
sqrt8 = _unary_intrinsic("sqrt")


@intrinsic
def neg8(typingctx, v):
    """``-v`` lane by lane (the sign bit flipped, as the scalar unary minus)."""
    if v != lanes8:
        return None

    def codegen(context, builder, sig, args):
        return builder.fneg(args[0])

    return lanes8(v), codegen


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


#: ``x`` where ``a > b`` (false for NaN), else ``y``.
select_gt8 = _select_cmp(">")
#: ``x`` where ``a >= b`` (false for NaN), else ``y``.
select_ge8 = _select_cmp(">=")


@intrinsic
def column8(typingctx, a, k):
    """Lanes ``a[0:8, k]`` of a 2-D float64 array of at least 8 rows."""
    if not (_is_float_array(a, 2) and isinstance(k, types.Integer)):
        return None
    return lanes8(a, k), _gather_codegen(lambda lane_index: (lane_index,))


@intrinsic
def store_column8(typingctx, a, k, v):
    """``a[l, k] = v[l]`` for the eight lanes of ``v`` (a 2-D float64 array)."""
    if not (_is_float_array(a, 2) and isinstance(k, types.Integer) and v == lanes8):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, value=args[0])
        kk = context.cast(builder, args[1], sig.args[1], types.intp)
        for lane_index in range(WIDTH):
            idx = [context.get_constant(types.intp, lane_index), kk]
            ptr = _item_pointer(context, builder, aryty, ary, idx)
            builder.store(builder.extract_element(args[2], _i32(lane_index)), ptr)
        return context.get_dummy_value()

    return types.none(a, k, v), codegen


@intrinsic
def pair_rows8(typingctx, a, k):
    """Lanes ``a[l // 4, l % 2, k]`` of a 3-D float64 array (2 rows of 2 axes, each row read by
    two neighbouring pairs of lanes: two trials that share a row, such as common noise)."""
    if not (_is_float_array(a, 3) and isinstance(k, types.Integer)):
        return None
    return lanes8(a, k), _gather_codegen(lambda lane_index: (lane_index // 4, lane_index % 2))
