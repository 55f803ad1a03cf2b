"""Compiled inference kernels: the one copy of every membership equation and inference step.

A controller is packed into two flat arrays, ``I`` (int64: sizes, methods, offsets, indices)
and ``F`` (float64: ranges, parameters, weights, consequents), so a call from Python pays for
two array arguments only. Three entry points share the same equations:

* ``eval_point*`` / ``eval_status``: one point, for the control loop (scalar fast path);
* ``eval_batch``: many points, term-major over cache-sized blocks so the exponentials vectorize
  (batch path), spread over the cores;
* ``trace_point``: one point, also returning every term's membership and every rule's
  activation (traced path).

What makes them fast (measured; see docs/benchmarks.md):

* Scalar: one compiled ``infer`` does every step in its own body (calls between compiled
  functions that pass arrays are not free) and LLVM inlines it into each entry point; its
  arrays are "borrowed" (no reference counting: numba's atomic incref/decref pairs cost more
  than the arithmetic), its scratch lives on the stack, and its indices are unsigned (numba
  adds a negative-index wraparound to every signed array access).
* Batch: every step is a loop over a block of points with a branch-free body: the membership
  kind, the join operator and the consequent kind are chosen outside the loops (a switch in a
  loop keeps LLVM from vectorizing it); runs of plain rules share one pass; the sums live on
  the stack, where LLVM can see they alias nothing; and the functions holding the loops ask
  for 512-bit vectors where the CPU has them.
* ``fastmath={"contract"}`` only (FMA contraction): NaN and infinity keep their meaning.
  ``error_model="numpy"``: no zero-division branches inside loops (every division is guarded
  by the equations or by validated parameters).

Numba has no vectorizable ``exp`` without Intel's SVML patch (not in the PyPI llvmlite), so
``vexp`` is a branch-free polynomial exp that LLVM can vectorize.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic
from numba.np.arrayobj import populate_array

MF_CODES: dict[str, int] = {
    "gaussian": 0,
    "triangular": 1,
    "trapezoidal": 2,
    "bell": 3,
    "sigmoid": 4,
    "gaussian2": 5,
    "piecewise": 6,
}
MAX_POINTS = 32

AND_PRODUCT, AND_MIN = 0, 1
OR_MAX, OR_PROBOR = 0, 1
DEFUZZ_WEIGHTED_AVERAGE, DEFUZZ_WEIGHTED_SUM = 0, 1
CONN_AND, CONN_OR = 0, 1

STATUS_OK, STATUS_NO_FIRE, STATUS_NONFINITE = 0, 1, 2

# Header of I: sizes, methods, then offsets of each section in I or F.
H_NIN, H_NTERM, H_NRULE, H_AND, H_OR, H_DEFUZZ = 0, 1, 2, 3, 4, 5
H_T_INPUT, H_T_KIND, H_T_POFF = 6, 7, 8  # sections of I, one entry per term
H_R_CONN, H_R_NCL, H_R_CL0, H_R_LIN = 9, 10, 11, 12  # sections of I, one entry per rule
H_C_TERM, H_C_NEG = 13, 14  # sections of I, one entry per clause
H_F_LO, H_F_HI, H_F_WEIGHT, H_F_CONS = 15, 16, 17, 18  # sections of F
HEADER = 19
F_FALLBACK = 0  # F[0]: output when no rule fires

_FM = {"contract"}  # FMA contraction only: keeps NaN/inf semantics intact
_BLOCK = 256  # points per batch block: its rows stay in the L1 cache
_STACK = 64  # scalar scratch of up to this many values lives on the stack

_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238
_LN2_LO = 1.9082149292705877e-10
_SHIFT = 6755399441055744.0  # 1.5 * 2^52: adding it rounds to an integer
_SHIFT_BITS = 0x4338000000000000  # its bits
# Minimax (relative error) coefficients of exp(r) = 1 + r (E1 + r (E2 + ...)), |r| <= ln2/2,
# from a Remez exchange in long double: 4.4e-16 in theory, 6.7e-16 measured in double
# arithmetic against numpy.exp (the constant term is exactly 1, so exp(0) == 1).
_E1 = 1.0000000000000122
_E2 = 0.500000000000001
_E3 = 0.16666666666492996
_E4 = 0.04166666666652142
_E5 = 0.008333333404074095
_E6 = 0.0013888888947998317
_E7 = 0.00019841149836803242
_E8 = 2.4801487130488936e-05
_E9 = 2.7647742170619797e-06
_E10 = 2.7632726895835825e-07


def _jit(**options: object) -> Callable[..., object]:
    jit: Callable[..., object] = nb.njit(cache=True, fastmath=_FM, error_model="numpy",
                                         **options)
    return jit


# --- intrinsics ----------------------------------------------------------------------------


@intrinsic
def _bits_to_f64(typingctx, bits):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


@intrinsic
def _f64_to_bits(typingctx, x):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        return builder.bitcast(args[0], ir.IntType(64))

    return types.int64(types.float64), codegen


def _borrowed(context, builder, ty, val):  # noqa: ANN001, ANN202
    if isinstance(ty, types.Array):
        ary = context.make_array(ty)(context, builder, value=val)
        ary.meminfo = cgutils.get_null_value(ary.meminfo.type)
        return ary._getvalue()
    for k, ety in enumerate(ty):  # a tuple of arrays
        val = builder.insert_value(
            val, _borrowed(context, builder, ety, builder.extract_value(val, k)), k)
    return val


def _borrow_codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
    return _borrowed(context, builder, signature.args[0], args[0])


def _borrowable(ty: types.Type) -> bool:
    return isinstance(ty, types.Array) or (
        isinstance(ty, types.BaseTuple) and all(isinstance(t, types.Array) for t in ty))


@intrinsic
def _borrow(typingctx, arr):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """The same array (or tuple of arrays) without its reference count, for use while the
    caller holds it: inner functions then pay no atomic incref/decref. It must not outlive
    the call."""
    if not _borrowable(arr):
        return None
    return arr(arr), _borrow_codegen


@intrinsic
def _borrow_ro(typingctx, arr):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """Like _borrow, typed readonly so that every caller shares one compiled ``infer``."""
    if not isinstance(arr, types.Array):
        return None
    return arr.copy(readonly=True)(arr), _borrow_codegen


@intrinsic
def _keep(typingctx, arr):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """Does nothing, but counts as a use of arr, which keeps it alive until this point."""

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        return context.get_dummy_value()

    return types.none(arr), codegen


@intrinsic
def _stack_empty(typingctx, n):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """An uninitialized float64 array of n (a literal) elements in the caller's stack frame;
    it must not escape the function."""
    if not isinstance(n, types.IntegerLiteral):
        return None
    size = n.literal_value
    arrty = types.Array(types.float64, 1, "C")

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        ptr = cgutils.alloca_once(builder, ir.DoubleType(), size=size)
        ary = context.make_array(arrty)(context, builder)
        intp = context.get_value_type(types.intp)
        populate_array(ary, data=ptr,
                       shape=cgutils.pack_array(builder, [ir.Constant(intp, size)]),
                       strides=cgutils.pack_array(builder, [ir.Constant(intp, 8)]),
                       itemsize=ir.Constant(intp, 8), meminfo=None)
        return ary._getvalue()

    return arrty(n), codegen


@intrinsic
def _num_threads(typingctx):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """numba.get_num_threads() by symbol name: numba's own version embeds a ctypes pointer,
    which keeps the calling function out of the on-disk cache."""
    nb.get_num_threads()  # starts the threading layer, which provides the symbol

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        fnty = ir.FunctionType(cgutils.intp_t, [])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "get_num_threads")
        return builder.call(fn, [])

    return types.intp(), codegen


@intrinsic
def _inline_in_callers(typingctx):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """Marks the calling function for LLVM to inline wherever it is called: numba compiles
    it once, and the callers still pay no call (numba's own inline="always" would type and
    lower the whole body again in every caller)."""

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        attrs = builder.function.attributes
        attrs.discard("noinline")
        attrs.add("alwaysinline")
        return context.get_dummy_value()

    return types.none(), codegen


@intrinsic
def _prefer_wide_vectors(typingctx):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    """Lets LLVM vectorize the calling function with 512-bit registers where the CPU has
    them (its x86 tuning prefers 256 bits, which halves the exponentials' throughput). The
    string attribute is one llvmlite does not list, so it is added past its check; nothing
    happens where that is impossible or the CPU lacks AVX-512."""

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        with contextlib.suppress(AttributeError, TypeError):  # other llvmlite versions
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        return context.get_dummy_value()

    return types.none(), codegen


# --- exp -----------------------------------------------------------------------------------


@_jit(inline="always")
def vexp(x: float) -> float:
    """exp(x) for any float: x = k ln2 + r with |r| <= ln2/2, exp(r) by a degree-10 minimax
    polynomial (|rel. error| < 7e-16), times 2^k built in the exponent bits."""
    x = -745.5 if x < -745.5 else x
    x = 709.7 if x > 709.7 else x
    t = x * _LOG2E + _SHIFT  # k = round(x / ln2) lands in the low mantissa bits of t
    k = t - _SHIFT
    r = x - k * _LN2_HI - k * _LN2_LO
    p = 1.0 + r * (_E1 + r * (_E2 + r * (_E3 + r * (_E4 + r * (_E5 + r * (
        _E6 + r * (_E7 + r * (_E8 + r * (_E9 + r * _E10)))))))))
    ki = _f64_to_bits(t) - _SHIFT_BITS
    k1 = ki >> 1
    # Two factors keep 2^k normal down to exp(-745), where the result is subnormal.
    return p * _bits_to_f64((k1 + 1023) << 52) * _bits_to_f64((ki - k1 + 1023) << 52)


# --- membership equations ------------------------------------------------------------------


@_jit(inline="always")
def mf_gaussian(x: float, c: float, s: float) -> float:
    d = x - c
    return vexp(d * d * (-0.5 / (s * s)))  # the factor is loop-invariant in the batch path


@_jit(inline="always")
def mf_triangular(x: float, a: float, b: float, c: float) -> float:
    # One division, selected operands: branch-free, so the batch loop vectorizes.
    up = x < b
    y = (x - a if up else c - x) / (b - a if up else c - b)
    y = 1.0 if x == b else y
    return 0.0 if x < a or x > c else y


@_jit(inline="always")
def mf_trapezoidal(x: float, a: float, b: float, c: float, d: float) -> float:
    up = x < b
    y = (x - a if up else d - x) / (b - a if up else d - c)
    y = 1.0 if b <= x <= c else y
    return 0.0 if x < a or x > d else y


@_jit(inline="always")
def mf_bell(x: float, c: float, w: float, s: float) -> float:
    return 1.0 / (1.0 + abs((x - c) / w) ** (2.0 * s))


@_jit(inline="always")
def mf_sigmoid(x: float, c: float, s: float) -> float:
    return 1.0 / (1.0 + vexp(-s * (x - c)))


@_jit(inline="always")
def mf_gaussian2(x: float, c1: float, s1: float, c2: float, s2: float) -> float:
    left = mf_gaussian(x, c1, s1) if x < c1 else 1.0
    right = mf_gaussian(x, c2, s2) if x > c2 else 1.0
    return left * right


@_jit(inline="always")
def mf_piecewise(x: float, F: np.ndarray, off: int) -> float:
    n = np.int64(F[off])
    x0 = F[off + 1]
    if x <= x0:
        return F[off + 2]
    for i in range(1, n):
        xi = F[off + 1 + 2 * i]
        if x <= xi:
            xp = F[off + 1 + 2 * (i - 1)]
            yp = F[off + 2 + 2 * (i - 1)]
            yi = F[off + 2 + 2 * i]
            return yp + (yi - yp) * (x - xp) / (xi - xp)
    return F[off + 2 * n]


@_jit(inline="always")
def mf_value(kind: int, F: np.ndarray, off: int, x: float) -> float:
    """Membership of x in the term whose parameters start at F[off]."""
    if kind == 0:
        return mf_gaussian(x, F[off], F[off + 1])
    if kind == 1:
        return mf_triangular(x, F[off], F[off + 1], F[off + 2])
    if kind == 2:
        return mf_trapezoidal(x, F[off], F[off + 1], F[off + 2], F[off + 3])
    if kind == 3:
        return mf_bell(x, F[off], F[off + 1], F[off + 2])
    if kind == 4:
        return mf_sigmoid(x, F[off], F[off + 1])
    if kind == 5:
        return mf_gaussian2(x, F[off], F[off + 1], F[off + 2], F[off + 3])
    return mf_piecewise(x, F, off)


@_jit()
def mf_eval_array(kind: int, params: np.ndarray, xs: np.ndarray, out: np.ndarray) -> None:
    """Membership of every x in one term (plots, checks); NaN in gives NaN out."""
    for i in range(xs.size):
        x = xs[i]
        out[i] = x if x != x else mf_value(kind, params, 0, x)


# --- inference steps -----------------------------------------------------------------------


@_jit(inline="always")
def clip(x: float, lo: float, hi: float) -> float:
    x = lo if x < lo else x
    return hi if x > hi else x


@_jit(inline="always")
def join(acc: float, deg: float, op: int) -> float:
    """Combine two antecedent degrees: 0 product, 1 minimum, 2 maximum, 3 probabilistic OR."""
    if op == 0:
        return acc * deg
    if op == 1:
        return acc if acc < deg else deg
    if op == 2:
        return acc if acc > deg else deg
    return acc + deg - acc * deg


@_jit(inline="always")
def rule_op(conn: int, and_method: int, or_method: int) -> int:
    """The join operator code of a rule, from its connective and the controller's methods."""
    if conn == CONN_AND:
        return 0 if and_method == AND_PRODUCT else 1
    return 2 if or_method == OR_MAX else 3


@_jit(inline="always")
def defuzzify(num: float, den: float, method: int, fallback: float) -> float:
    if den <= 0.0:
        return fallback
    return num / den if method == DEFUZZ_WEIGHTED_AVERAGE else num


# --- scalar and traced paths ---------------------------------------------------------------


@_jit()
def infer(I: np.ndarray, F: np.ndarray, x: np.ndarray, xc: np.ndarray, mu: np.ndarray,
          act: np.ndarray, z: np.ndarray) -> tuple[float, int]:
    """(output, status) for the point x. Fills xc (clipped inputs, may alias x) and, unless
    an input is not finite, mu (term memberships), act and z (each rule's activation and
    consequent). All paths call it with the same array types, so it is compiled once."""
    _inline_in_callers()
    u = np.uint64  # unsigned indices: no negative-index wraparound on each access
    nin = u(I[H_NIN])
    lo = u(I[H_F_LO])
    hi = u(I[H_F_HI])
    finite = True
    for i in range(nin):
        v = x[i]
        finite &= math.isfinite(v)
        xc[i] = clip(v, F[lo + i], F[hi + i])
    if not finite:
        return np.nan, STATUS_NONFINITE
    # Section offsets are read once into locals: stores to mu may alias I, so I[I[k] + i]
    # would be re-read at every step.
    tin = u(I[H_T_INPUT])
    tkind = u(I[H_T_KIND])
    tpoff = u(I[H_T_POFF])
    for t in range(u(I[H_NTERM])):
        mu[t] = mf_value(I[tkind + t], F, u(I[tpoff + t]), xc[u(I[tin + t])])
    conn = u(I[H_R_CONN])
    ncl = u(I[H_R_NCL])
    cl0 = u(I[H_R_CL0])
    lin = u(I[H_R_LIN])
    cterm = u(I[H_C_TERM])
    cneg = u(I[H_C_NEG])
    wts = u(I[H_F_WEIGHT])
    cons = u(I[H_F_CONS])
    and_m = I[H_AND]
    or_m = I[H_OR]
    num = 0.0
    den = 0.0
    for r in range(u(I[H_NRULE])):
        op = rule_op(I[conn + r], and_m, or_m)
        c0 = u(I[cl0 + r])
        m = mu[u(I[cterm + c0])]
        acc = 1.0 - m if I[cneg + c0] != 0 else m
        for c in range(c0 + u(1), c0 + u(I[ncl + r])):
            m = mu[u(I[cterm + c])]
            acc = join(acc, 1.0 - m if I[cneg + c] != 0 else m, op)
        w = F[wts + r] * acc
        base = cons + r * (nin + u(1))
        zr = F[base + nin]
        if I[lin + r] != 0:
            for i in range(nin):
                zr += F[base + i] * xc[i]
        act[r] = w
        z[r] = zr
        num += w * zr
        den += w
    if den <= 0.0:
        return F[F_FALLBACK], STATUS_NO_FIRE
    return defuzzify(num, den, I[H_DEFUZZ], F[F_FALLBACK]), STATUS_OK


@_jit(inline="always")
def _scratch(n: int) -> np.ndarray:
    """Room for n float64 values: on the stack when they fit, else on the heap."""
    return _stack_empty(_STACK) if n <= _STACK else np.empty(n)


@_jit(inline="always")
def _status(I: np.ndarray, F: np.ndarray, xc: np.ndarray) -> tuple[float, int]:
    """(output, status) for the raw inputs in the scratch array xc (clipped in place)."""
    I = _borrow_ro(I)
    F = _borrow_ro(F)
    mu = _scratch(I[H_NTERM])
    act = _scratch(I[H_NRULE])
    z = _scratch(I[H_NRULE])
    return infer(I, F, xc, xc, mu, act, z)


@_jit(inline="always")
def _fast(I: np.ndarray, F: np.ndarray, xc: np.ndarray) -> float:
    y, status = _status(I, F, xc)
    return y if status == STATUS_OK else np.nan


@_jit()
def eval_status(I: np.ndarray, F: np.ndarray, x: np.ndarray) -> tuple[float, int]:
    """(output, status) for one point: the entry point for compiled callers (simulator)."""
    nin = I[H_NIN]
    xc = _scratch(nin)
    for i in range(nin):
        xc[i] = x[i]
    return _status(I, F, xc)


_SIG_I = types.Array(types.int64, 1, "C", readonly=True)
_SIG_F = types.Array(types.float64, 1, "C", readonly=True)


@_jit(signature_or_function=types.float64(_SIG_I, _SIG_F, types.float64))
def eval_point1(I: np.ndarray, F: np.ndarray, a: float) -> float:
    """Output for one point, or NaN when it is not a plain result (non-finite input, no rule
    fired): the caller then takes the checked slow path. Likewise eval_point2/3/_n."""
    xc = _stack_empty(1)
    xc[0] = a
    return _fast(I, F, xc)


@_jit(signature_or_function=types.float64(_SIG_I, _SIG_F, types.float64, types.float64))
def eval_point2(I: np.ndarray, F: np.ndarray, a: float, b: float) -> float:
    xc = _stack_empty(2)
    xc[0] = a
    xc[1] = b
    return _fast(I, F, xc)


@_jit(signature_or_function=types.float64(_SIG_I, _SIG_F, types.float64, types.float64,
                                          types.float64))
def eval_point3(I: np.ndarray, F: np.ndarray, a: float, b: float, c: float) -> float:
    xc = _stack_empty(3)
    xc[0] = a
    xc[1] = b
    xc[2] = c
    return _fast(I, F, xc)


@_jit(signature_or_function=types.float64(_SIG_I, _SIG_F, types.Array(types.float64, 1, "C")))
def eval_point_n(I: np.ndarray, F: np.ndarray, x: np.ndarray) -> float:
    nin = I[H_NIN]
    xc = _scratch(nin)
    for i in range(nin):
        xc[i] = x[i]
    return _fast(I, F, xc)


@_jit()
def trace_point(I: np.ndarray, F: np.ndarray, x: np.ndarray, xc: np.ndarray, mu: np.ndarray,
                act: np.ndarray, z: np.ndarray) -> tuple[float, int]:
    """Like eval_status, also filling clipped inputs, term memberships, rule activations and
    rule consequents (the last three unless an input is not finite)."""
    nin = I[H_NIN]
    nterm = I[H_NTERM]
    nrule = I[H_NRULE]
    xs = _scratch(nin)
    for i in range(nin):
        xs[i] = x[i]
    mus = _scratch(nterm)
    acts = _scratch(nrule)
    zs = _scratch(nrule)
    y, status = infer(_borrow_ro(I), _borrow_ro(F), xs, xs, mus, acts, zs)
    for i in range(nin):
        xc[i] = xs[i]
    if status != STATUS_NONFINITE:
        for t in range(nterm):
            mu[t] = mus[t]
        for r in range(nrule):
            act[r] = acts[r]
            z[r] = zs[r]
    return y, status


# --- batch path ----------------------------------------------------------------------------


@_jit()
def _term_rows(kind: int, F: np.ndarray, off: int, buf: np.ndarray, src: int, dst: int,
               m: int) -> None:
    """Row dst of buf = memberships of the values in row src. One loop per kind with its
    parameters hoisted, so each loop body is branch-free and vectorizes."""
    _prefer_wide_vectors()
    if kind == 0:
        c = F[off]
        s = F[off + 1]
        for p in range(m):
            buf[dst, p] = mf_gaussian(buf[src, p], c, s)
    elif kind == 1:
        a = F[off]
        b = F[off + 1]
        c = F[off + 2]
        for p in range(m):
            buf[dst, p] = mf_triangular(buf[src, p], a, b, c)
    elif kind == 2:
        a = F[off]
        b = F[off + 1]
        c = F[off + 2]
        d = F[off + 3]
        for p in range(m):
            buf[dst, p] = mf_trapezoidal(buf[src, p], a, b, c, d)
    elif kind == 3:
        c = F[off]
        w = F[off + 1]
        s = F[off + 2]
        for p in range(m):
            buf[dst, p] = mf_bell(buf[src, p], c, w, s)
    elif kind == 4:
        c = F[off]
        s = F[off + 1]
        for p in range(m):
            buf[dst, p] = mf_sigmoid(buf[src, p], c, s)
    elif kind == 5:
        c1 = F[off]
        s1 = F[off + 1]
        c2 = F[off + 2]
        s2 = F[off + 3]
        for p in range(m):
            buf[dst, p] = mf_gaussian2(buf[src, p], c1, s1, c2, s2)
    else:
        for p in range(m):
            buf[dst, p] = mf_piecewise(buf[src, p], F, off)


@_jit(inline="always")
def _join_rows(op: int, buf: np.ndarray, W: int, row: int, neg: bool, m: int) -> None:
    """Row W = join(W, degree of the clause on term row `row`). op is a literal at each call,
    so the loop specializes."""
    for p in range(m):
        mu = buf[row, p]
        buf[W, p] = join(buf[W, p], 1.0 - mu if neg else mu, op)


@_jit(inline="always")
def _accumulate(buf: np.ndarray, prev: int, row: int, neg: bool, weight: float, zc: float,
                Z: int, num: np.ndarray, den: np.ndarray, m: int) -> None:
    """num += w z and den += w with w = weight * prev * (degree of the clause on row `row`);
    z is row Z, or the constant zc when Z < 0 (a literal at each call)."""
    for p in range(m):
        mu = buf[row, p]
        wp = weight * (buf[prev, p] * (1.0 - mu if neg else mu))
        num[p] += wp * (buf[Z, p] if Z >= 0 else zc)
        den[p] += wp


@_jit(inline="always")
def _accumulate2(buf: np.ndarray, g: np.ndarray, num: np.ndarray, den: np.ndarray,
                 m: int) -> None:
    """_accumulate for two plain rules in one pass: g holds (prev, row, weight, z) of each."""
    a0, b0, k0, z0 = np.int64(g[0]), np.int64(g[1]), g[2], g[3]
    a1, b1, k1, z1 = np.int64(g[4]), np.int64(g[5]), g[6], g[7]
    for p in range(m):
        w0 = k0 * (buf[a0, p] * buf[b0, p])
        w1 = k1 * (buf[a1, p] * buf[b1, p])
        num[p] = num[p] + w0 * z0 + w1 * z1
        den[p] = den[p] + w0 + w1


@_jit(inline="always")
def _accumulate4(buf: np.ndarray, g: np.ndarray, num: np.ndarray, den: np.ndarray,
                 m: int) -> None:
    """_accumulate for four plain rules in one pass (num and den are read and written once
    instead of four times)."""
    a0, b0, k0, z0 = np.int64(g[0]), np.int64(g[1]), g[2], g[3]
    a1, b1, k1, z1 = np.int64(g[4]), np.int64(g[5]), g[6], g[7]
    a2, b2, k2, z2 = np.int64(g[8]), np.int64(g[9]), g[10], g[11]
    a3, b3, k3, z3 = np.int64(g[12]), np.int64(g[13]), g[14], g[15]
    for p in range(m):
        w0 = k0 * (buf[a0, p] * buf[b0, p])
        w1 = k1 * (buf[a1, p] * buf[b1, p])
        w2 = k2 * (buf[a2, p] * buf[b2, p])
        w3 = k3 * (buf[a3, p] * buf[b3, p])
        num[p] = num[p] + w0 * z0 + w1 * z1 + w2 * z2 + w3 * z3
        den[p] = den[p] + w0 + w1 + w2 + w3


@_jit()
def _block(I: np.ndarray, F: np.ndarray, X: np.ndarray, s: int, m: int, buf: np.ndarray,
           out: np.ndarray, status: np.ndarray) -> None:
    """Points s .. s+m-1 of X into out and status, term-major: every step is a loop over the
    points. Rows of buf: the clipped inputs, the term memberships, then W (joined degree),
    Z (linear consequent) and ONE (ones, filled by the caller). The sums of w z and of w
    are on the stack, where LLVM sees they alias nothing (no run-time overlap checks)."""
    _prefer_wide_vectors()
    nin = I[H_NIN]
    nterm = I[H_NTERM]
    W = nin + nterm
    Z = W + 1
    ONE = W + 2
    num = _stack_empty(_BLOCK)
    den = _stack_empty(_BLOCK)
    g = _stack_empty(16)
    for p in range(m):
        num[p] = 0.0
        den[p] = 0.0
    lo = I[H_F_LO]
    hi = I[H_F_HI]
    # Unsigned point indices: X[i, s + p] with a signed s gets a wraparound select per
    # access, which turns the loads (and the stores into out) into gathers and scatters.
    su = np.uint64(s)
    mu_ = np.uint64(m)
    nbad = 0
    for i in range(nin):
        lo_i = F[lo + i]
        hi_i = F[hi + i]
        xi = X[i]
        for p in range(mu_):
            v = xi[su + p]
            ok = v - v == 0.0  # v is finite
            nbad += not ok
            # A non-finite point is computed on a harmless value and flagged at the end.
            buf[i, p] = clip(v, lo_i, hi_i) if ok else lo_i
    tin = I[H_T_INPUT]
    tkind = I[H_T_KIND]
    tpoff = I[H_T_POFF]
    for t in range(nterm):
        _term_rows(I[tkind + t], F, I[tpoff + t], buf, I[tin + t], nin + t, m)
    conn = I[H_R_CONN]
    ncl = I[H_R_NCL]
    cl0 = I[H_R_CL0]
    lin = I[H_R_LIN]
    cterm = I[H_C_TERM]
    cneg = I[H_C_NEG]
    wts = I[H_F_WEIGHT]
    cons = I[H_F_CONS]
    and_m = I[H_AND]
    or_m = I[H_OR]
    nrule = I[H_NRULE]
    # Runs of up to four "plain" rules (constant consequent, one clause or a product of two,
    # no NOT) are accumulated in one pass; any other rule on its own. Rules keep their order.
    ng = 0
    r = 0
    while True:
        while r < nrule and ng < 4 and I[lin + r] == 0:
            c0 = I[cl0 + r]
            n = I[ncl + r]
            if n == 1 and I[cneg + c0] == 0:
                a = ONE
            elif (n == 2 and I[cneg + c0] == 0 and I[cneg + c0 + 1] == 0
                  and rule_op(I[conn + r], and_m, or_m) == 0):
                a = nin + I[cterm + c0]
            else:
                break
            g[4 * ng] = a
            g[4 * ng + 1] = nin + I[cterm + c0 + n - 1]
            g[4 * ng + 2] = F[wts + r]
            g[4 * ng + 3] = F[cons + r * (nin + 1) + nin]
            ng += 1
            r += 1
        if ng:
            if ng == 4:
                _accumulate4(buf, g, num, den, m)
            else:
                if ng >= 2:
                    _accumulate2(buf, g, num, den, m)
                    for k in range(4):
                        g[k] = g[k + 8]
                if ng != 2:
                    _accumulate(buf, np.int64(g[0]), np.int64(g[1]), False, g[2], g[3], -1,
                                num, den, m)
            ng = 0
            continue
        if r >= nrule:
            break
        op = rule_op(I[conn + r], and_m, or_m)
        c0 = I[cl0 + r]
        last = c0 + I[ncl + r] - 1
        base = cons + r * (nin + 1)
        zc = F[base + nin]
        linear = I[lin + r] != 0
        if linear:
            for p in range(m):
                buf[Z, p] = zc
            for i in range(nin):
                coef = F[base + i]
                for p in range(m):
                    buf[Z, p] += coef * buf[i, p]
        # The accumulation multiplies row `prev` by the degree of clause `row`: a product
        # rule's last clause is joined there; other rules are joined in W, times ONE.
        if last == c0:
            prev = ONE
            row = nin + I[cterm + c0]
            neg = I[cneg + c0] != 0
        elif op == 0 and last == c0 + 1 and I[cneg + c0] == 0:
            prev = nin + I[cterm + c0]
            row = nin + I[cterm + last]
            neg = I[cneg + last] != 0
        else:
            row = nin + I[cterm + c0]
            neg = I[cneg + c0] != 0
            for p in range(m):
                mu = buf[row, p]
                buf[W, p] = 1.0 - mu if neg else mu
            end = last if op == 0 else last + 1
            for c in range(c0 + 1, end):
                row = nin + I[cterm + c]
                neg = I[cneg + c] != 0
                if op == 0:
                    _join_rows(0, buf, W, row, neg, m)
                elif op == 1:
                    _join_rows(1, buf, W, row, neg, m)
                elif op == 2:
                    _join_rows(2, buf, W, row, neg, m)
                else:
                    _join_rows(3, buf, W, row, neg, m)
            prev = W
            if op == 0:
                row = nin + I[cterm + last]
                neg = I[cneg + last] != 0
            else:
                row = ONE
                neg = False
        if linear:
            _accumulate(buf, prev, row, neg, F[wts + r], zc, Z, num, den, m)
        else:
            _accumulate(buf, prev, row, neg, F[wts + r], zc, -1, num, den, m)
        r += 1
    method = I[H_DEFUZZ]
    fallback = F[F_FALLBACK]
    for p in range(mu_):
        d = den[p]
        out[su + p] = defuzzify(num[p], d, method, fallback)
        status[su + p] = STATUS_OK if d > 0.0 else STATUS_NO_FIRE
    if nbad:
        for p in range(mu_):
            for i in range(nin):
                if not math.isfinite(X[i][su + p]):
                    out[su + p] = np.nan
                    status[su + p] = STATUS_NONFINITE


@_jit()
def _chunk(I: np.ndarray, F: np.ndarray, X: np.ndarray, b0: int, b1: int, out: np.ndarray,
           status: np.ndarray) -> None:
    """Blocks b0 .. b1-1 of the points, with one scratch buffer for all of them (rows padded
    so that they are not 4 KiB apart: loads from one row would wait on stores to another)."""
    n = out.size
    nrow = I[H_NIN] + I[H_NTERM] + 3
    owner = np.empty((nrow, _BLOCK + 8))
    buf = _borrow(owner)
    buf[nrow - 1] = 1.0  # row ONE
    for blk in range(b0, b1):
        s = blk * _BLOCK
        _block(I, F, X, s, min(n, s + _BLOCK) - s, buf, out, status)
    _keep(owner)  # holds the buffer until here: numba frees a variable after its last use


@_jit(parallel=True)
def eval_batch(I: np.ndarray, F: np.ndarray, X: np.ndarray, out: np.ndarray,
               status: np.ndarray) -> None:
    """Outputs for the points in the columns of X (n_inputs x n) into out; status[p] gets the
    STATUS_* code of point p (non-finite points get NaN, no-fire points the fallback).

    X may also be a tuple of n_inputs arrays of n points each (the caller's input arrays as
    they are, saving the copy into one array): X[i] is input i either way."""
    I = _borrow_ro(I)
    F = _borrow_ro(F)
    X = _borrow(X)
    out = _borrow(out)
    status = _borrow(status)
    nblk = (out.size + _BLOCK - 1) // _BLOCK
    nchunk = min(_num_threads(), nblk)
    if nchunk <= 1:
        _chunk(I, F, X, 0, nblk, out, status)
    else:
        # One chunk of consecutive blocks per thread, each with its own buffer.
        per = (nblk + nchunk - 1) // nchunk
        for ch in nb.prange(nchunk):
            _chunk(I, F, X, ch * per, min(nblk, (ch + 1) * per), out, status)
