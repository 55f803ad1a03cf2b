"""Compiled inference kernels: the one copy of every membership equation and inference step.

A controller is packed into two flat arrays, ``I`` (int64: sizes, methods, offsets, indices)
and ``F`` (float64: ranges, parameters, weights, consequents), so a call from Python pays for
two array arguments only. Three entry points share the same equations:

* ``eval_point*``: one point, for the control loop (scalar fast path);
* ``eval_batch``: many points, term-major over cache-sized blocks so the exponentials vectorize
  (batch path), spread over the cores;
* ``trace_point``: one point, also returning every term's membership and every rule's
  activation (traced path).

Numba has no vectorizable ``exp`` without Intel's SVML patch (not in the PyPI llvmlite), so
``vexp`` is a branch-free polynomial exp (|rel. error| < 4e-16) that LLVM can vectorize.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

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
_BLOCK = 512

_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238
_LN2_LO = 1.9082149292705877e-10


@intrinsic
def _bits_to_f64(typingctx, bits):  # type: ignore[no-untyped-def]  # noqa: ANN001, ANN202
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@nb.njit(inline="always", fastmath=_FM, cache=True)
def vexp(x: float) -> float:
    """exp(x) for any float, built from 2^k and a degree-11 polynomial on |r| <= ln2/2."""
    x = -745.5 if x < -745.5 else x
    x = 709.7 if x > 709.7 else x
    k = math.floor(x * _LOG2E + 0.5)
    r = x - k * _LN2_HI - k * _LN2_LO
    p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (
        1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0 + r * (1.0 / 40320.0 + r * (
            1.0 / 362880.0 + r * (1.0 / 3628800.0 + r * (1.0 / 39916800.0)))))))))))
    ki = np.int64(k)
    k1 = ki >> 1
    # Two factors keep 2^k normal down to exp(-745), where the result is subnormal.
    return p * _bits_to_f64((k1 + 1023) << 52) * _bits_to_f64((ki - k1 + 1023) << 52)


# --- membership equations ------------------------------------------------------------------


@nb.njit(inline="always", fastmath=_FM, cache=True)
def mf_gaussian(x: float, c: float, s: float) -> float:
    d = x - c
    return vexp(-(d * d) / (2.0 * s * s))


@nb.njit(inline="always", fastmath=_FM, cache=True)
def mf_triangular(x: float, a: float, b: float, c: float) -> float:
    if x < a or x > c:
        return 0.0
    if x == b:
        return 1.0
    if x < b:
        return (x - a) / (b - a)
    return (c - x) / (c - b)


@nb.njit(inline="always", fastmath=_FM, cache=True)
def mf_trapezoidal(x: float, a: float, b: float, c: float, d: float) -> float:
    if x < a or x > d:
        return 0.0
    if b <= x <= c:
        return 1.0
    if x < b:
        return (x - a) / (b - a)
    return (d - x) / (d - c)


@nb.njit(inline="always", fastmath=_FM, cache=True)
def mf_bell(x: float, c: float, w: float, s: float) -> float:
    return 1.0 / (1.0 + abs((x - c) / w) ** (2.0 * s))


@nb.njit(inline="always", fastmath=_FM, cache=True)
def mf_sigmoid(x: float, c: float, s: float) -> float:
    return 1.0 / (1.0 + vexp(-s * (x - c)))


@nb.njit(inline="always", fastmath=_FM, cache=True)
def mf_gaussian2(x: float, c1: float, s1: float, c2: float, s2: float) -> float:
    left = mf_gaussian(x, c1, s1) if x < c1 else 1.0
    right = mf_gaussian(x, c2, s2) if x > c2 else 1.0
    return left * right


@nb.njit(inline="always", fastmath=_FM, cache=True)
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


@nb.njit(inline="always", fastmath=_FM, cache=True)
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


@nb.njit(cache=True, fastmath=_FM)
def mf_eval_array(kind: int, params: np.ndarray, xs: np.ndarray, out: np.ndarray) -> None:
    """Membership of every x in one term (plots, checks); NaN in gives NaN out."""
    for i in range(xs.size):
        x = xs[i]
        out[i] = x if x != x else mf_value(kind, params, 0, x)


# --- inference steps -----------------------------------------------------------------------


@nb.njit(inline="always", fastmath=_FM, cache=True)
def clip(x: float, lo: float, hi: float) -> float:
    x = lo if x < lo else x
    return hi if x > hi else x


@nb.njit(inline="always", fastmath=_FM, cache=True)
def join(acc: float, deg: float, op: int) -> float:
    """Combine two antecedent degrees: 0 product, 1 minimum, 2 maximum, 3 probabilistic OR."""
    if op == 0:
        return acc * deg
    if op == 1:
        return acc if acc < deg else deg
    if op == 2:
        return acc if acc > deg else deg
    return acc + deg - acc * deg


@nb.njit(inline="always", cache=True)
def rule_op(conn: int, and_method: int, or_method: int) -> int:
    """The join operator code of a rule, from its connective and the controller's methods."""
    if conn == CONN_AND:
        return 0 if and_method == AND_PRODUCT else 1
    return 2 if or_method == OR_MAX else 3


@nb.njit(cache=True)
def sections(I: np.ndarray) -> tuple:  # type: ignore[type-arg]
    """Offsets of the packed sections, read once per call into locals: re-reading them in
    inner loops (I[I[k] + i]) is several times slower, and array views cost reference
    counting."""
    return (I[H_T_INPUT], I[H_T_KIND], I[H_T_POFF], I[H_R_CONN], I[H_R_NCL], I[H_R_CL0],
            I[H_R_LIN], I[H_C_TERM], I[H_C_NEG], I[H_F_LO], I[H_F_HI], I[H_F_WEIGHT],
            I[H_F_CONS])


@nb.njit(fastmath=_FM, cache=True)
def clip_inputs(nin: int, F: np.ndarray, lo: int, hi: int, x: np.ndarray,
                xc: np.ndarray) -> bool:
    """Clip x into xc (which may be x itself); False when some input is not finite."""
    for i in range(nin):
        v = x[i]
        if not math.isfinite(v):
            return False
        xc[i] = clip(v, F[lo + i], F[hi + i])
    return True


@nb.njit(fastmath=_FM, cache=True)
def rule_activation(op: int, c0: int, ncl: int, I: np.ndarray, cterm: int, cneg: int,
                    weight: float, mu: np.ndarray) -> float:
    """Rule weight times the joined degree of its clauses, from the term memberships mu."""
    acc = 0.0
    for c in range(c0, c0 + ncl):
        m = mu[I[cterm + c]]
        d = 1.0 - m if I[cneg + c] != 0 else m
        acc = d if c == c0 else join(acc, d, op)
    return weight * acc


@nb.njit(fastmath=_FM, cache=True)
def rule_consequent(nin: int, F: np.ndarray, cons: int, r: int, linear: bool,
                    xc: np.ndarray) -> float:
    """The rule's output: its constant, plus the linear terms for first-order rules."""
    base = cons + r * (nin + 1)
    z = F[base + nin]
    if linear:
        for i in range(nin):
            z += F[base + i] * xc[i]
    return z


@nb.njit(inline="always", fastmath=_FM, cache=True)
def defuzzify(num: float, den: float, method: int, fallback: float) -> float:
    if den <= 0.0:
        return fallback
    return num / den if method == DEFUZZ_WEIGHTED_AVERAGE else num


@nb.njit(fastmath=_FM, cache=True)
def infer(I: np.ndarray, F: np.ndarray, x: np.ndarray, xc: np.ndarray, mu: np.ndarray,
          act: np.ndarray, z: np.ndarray, keep: bool) -> tuple[float, int]:
    """(output, status) for the point x. Fills xc (clipped inputs, may alias x) and mu (term
    memberships); with keep, also act and z (each rule's activation and consequent)."""
    (tin, tkind, tpoff, conn, ncl, cl0, lin, cterm, cneg, lo, hi, wts, cons) = sections(I)
    nin = I[H_NIN]
    if not clip_inputs(nin, F, lo, hi, x, xc):
        return np.nan, STATUS_NONFINITE
    for t in range(I[H_NTERM]):
        mu[t] = mf_value(I[tkind + t], F, I[tpoff + t], xc[I[tin + t]])
    and_m = I[H_AND]
    or_m = I[H_OR]
    num = 0.0
    den = 0.0
    for r in range(I[H_NRULE]):
        w = rule_activation(rule_op(I[conn + r], and_m, or_m), I[cl0 + r], I[ncl + r], I,
                            cterm, cneg, F[wts + r], mu)
        zr = rule_consequent(nin, F, cons, r, I[lin + r] != 0, xc)
        if keep:
            act[r] = w
            z[r] = zr
        num += w * zr
        den += w
    if den <= 0.0:
        return F[F_FALLBACK], STATUS_NO_FIRE
    return defuzzify(num, den, I[H_DEFUZZ], F[F_FALLBACK]), STATUS_OK


@nb.njit(cache=True)
def _fast(I: np.ndarray, F: np.ndarray, buf: np.ndarray) -> float:
    nin = I[H_NIN]
    xc = buf[:nin]
    y, status = infer(I, F, xc, xc, buf[nin:], buf, buf, False)
    return y if status == STATUS_OK else np.nan


@nb.njit(cache=True)
def scratch(I: np.ndarray) -> np.ndarray:
    """A buffer for one point: the inputs, then the term memberships."""
    return np.empty(I[H_NIN] + I[H_NTERM])


@nb.njit(cache=True, fastmath=_FM)
def eval_status(I: np.ndarray, F: np.ndarray, x: np.ndarray) -> tuple[float, int]:
    """(output, status) for one point: the entry point for compiled callers (simulator)."""
    buf = scratch(I)
    nin = I[H_NIN]
    return infer(I, F, x, buf[:nin], buf[nin:], buf, buf, False)


_SIG_I = types.Array(types.int64, 1, "C", readonly=True)
_SIG_F = types.Array(types.float64, 1, "C", readonly=True)


@nb.njit(types.float64(_SIG_I, _SIG_F, types.float64), cache=True, fastmath=_FM)
def eval_point1(I: np.ndarray, F: np.ndarray, a: float) -> float:
    """Output for one point, or NaN when it is not a plain result (non-finite input, no rule
    fired): the caller then takes the checked slow path. Likewise eval_point2/3/_n."""
    buf = scratch(I)
    buf[0] = a
    return _fast(I, F, buf)


@nb.njit(types.float64(_SIG_I, _SIG_F, types.float64, types.float64), cache=True, fastmath=_FM)
def eval_point2(I: np.ndarray, F: np.ndarray, a: float, b: float) -> float:
    buf = scratch(I)
    buf[0] = a
    buf[1] = b
    return _fast(I, F, buf)


@nb.njit(types.float64(_SIG_I, _SIG_F, types.float64, types.float64, types.float64),
         cache=True, fastmath=_FM)
def eval_point3(I: np.ndarray, F: np.ndarray, a: float, b: float, c: float) -> float:
    buf = scratch(I)
    buf[0] = a
    buf[1] = b
    buf[2] = c
    return _fast(I, F, buf)


@nb.njit(types.float64(_SIG_I, _SIG_F, types.Array(types.float64, 1, "C")), cache=True,
         fastmath=_FM)
def eval_point_n(I: np.ndarray, F: np.ndarray, x: np.ndarray) -> float:
    buf = scratch(I)
    for i in range(I[H_NIN]):
        buf[i] = x[i]
    return _fast(I, F, buf)


@nb.njit(cache=True, fastmath=_FM)
def trace_point(I: np.ndarray, F: np.ndarray, x: np.ndarray, xc: np.ndarray, mu: np.ndarray,
                act: np.ndarray, z: np.ndarray) -> tuple[float, int]:
    """Like eval_status, also filling clipped inputs, term memberships, rule activations and
    rule consequents."""
    return infer(I, F, x, xc, mu, act, z, True)


@nb.njit(fastmath=_FM, cache=True)
def _term_block(kind: int, F: np.ndarray, off: int, xr: np.ndarray, row: np.ndarray,
                m: int) -> None:
    # One loop per kind so each loop body is branch-free and vectorizes.
    if kind == 0:
        c = F[off]
        s = F[off + 1]
        for p in range(m):
            row[p] = mf_gaussian(xr[p], c, s)
    elif kind == 1:
        a = F[off]
        b = F[off + 1]
        c = F[off + 2]
        for p in range(m):
            row[p] = mf_triangular(xr[p], a, b, c)
    elif kind == 2:
        a = F[off]
        b = F[off + 1]
        c = F[off + 2]
        d = F[off + 3]
        for p in range(m):
            row[p] = mf_trapezoidal(xr[p], a, b, c, d)
    elif kind == 4:
        c = F[off]
        s = F[off + 1]
        for p in range(m):
            row[p] = mf_sigmoid(xr[p], c, s)
    elif kind == 5:
        c1 = F[off]
        s1 = F[off + 1]
        c2 = F[off + 2]
        s2 = F[off + 3]
        for p in range(m):
            row[p] = mf_gaussian2(xr[p], c1, s1, c2, s2)
    else:
        for p in range(m):
            row[p] = mf_value(kind, F, off, xr[p])


@nb.njit(cache=True, parallel=True, fastmath=_FM)
def eval_batch(I: np.ndarray, F: np.ndarray, X: np.ndarray, out: np.ndarray,
               status: np.ndarray) -> None:
    """Outputs for the points in the columns of X (n_inputs x n) into out; status[p] gets the
    STATUS_* code of point p (non-finite points get NaN, no-fire points the fallback)."""
    (tin, tkind, tpoff, conn, ncl, cl0, lin, cterm, cneg, lo, hi, wts, cons) = sections(I)
    n = X.shape[1]
    nin = I[H_NIN]
    nterm = I[H_NTERM]
    nrule = I[H_NRULE]
    and_m = I[H_AND]
    or_m = I[H_OR]
    method = I[H_DEFUZZ]
    fallback = F[F_FALLBACK]
    nblk = (n + _BLOCK - 1) // _BLOCK
    nchunk = min(nb.get_num_threads(), max(nblk, 1))
    per = (nblk + nchunk - 1) // nchunk
    for ch in nb.prange(nchunk):
        # Buffers are per thread and reused across its blocks: allocation is not free.
        xc = np.empty((nin, _BLOCK))
        mu = np.empty((nterm, _BLOCK))
        w = np.empty(_BLOCK)
        num = np.empty(_BLOCK)
        den = np.empty(_BLOCK)
        bad = np.empty(_BLOCK, dtype=np.uint8)
        for blk in range(ch * per, min(nblk, (ch + 1) * per)):
            s = blk * _BLOCK
            m = min(n, s + _BLOCK) - s
            for p in range(m):
                bad[p] = 0
                num[p] = 0.0
                den[p] = 0.0
            for i in range(nin):
                xr = X[i, s:s + m]
                row = xc[i]
                lo_i = F[lo + i]
                hi_i = F[hi + i]
                for p in range(m):
                    v = xr[p]
                    ok = math.isfinite(v)
                    bad[p] |= not ok
                    # Non-finite points are computed on a harmless value and discarded.
                    row[p] = clip(v, lo_i, hi_i) if ok else lo_i
            for t in range(nterm):
                _term_block(I[tkind + t], F, I[tpoff + t], xc[I[tin + t]], mu[t], m)
            for r in range(nrule):
                op = rule_op(I[conn + r], and_m, or_m)
                c0 = I[cl0 + r]
                for c in range(c0, c0 + I[ncl + r]):
                    row = mu[I[cterm + c]]
                    neg = I[cneg + c] != 0
                    if c == c0:
                        for p in range(m):
                            w[p] = 1.0 - row[p] if neg else row[p]
                    else:
                        for p in range(m):
                            w[p] = join(w[p], 1.0 - row[p] if neg else row[p], op)
                weight = F[wts + r]
                base = cons + r * (nin + 1)
                zc = F[base + nin]
                if I[lin + r] == 0:
                    for p in range(m):
                        wp = weight * w[p]
                        num[p] += wp * zc
                        den[p] += wp
                else:
                    for p in range(m):
                        z = zc
                        for i in range(nin):
                            z += F[base + i] * xc[i, p]
                        wp = weight * w[p]
                        num[p] += wp * z
                        den[p] += wp
            for p in range(m):
                if bad[p] != 0:
                    out[s + p] = np.nan
                    status[s + p] = STATUS_NONFINITE
                elif den[p] <= 0.0:
                    out[s + p] = fallback
                    status[s + p] = STATUS_NO_FIRE
                else:
                    out[s + p] = defuzzify(num[p], den[p], method, fallback)
                    status[s + p] = STATUS_OK
