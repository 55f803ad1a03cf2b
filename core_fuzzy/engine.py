"""The compiled controller: a spec packed once into arrays, evaluated by the kernels.

``Controller.evaluate`` is the checked scalar fast path, ``evaluate_batch`` the vectorized
path and ``trace`` the explaining path; all three run the same kernel equations.
"""

from __future__ import annotations

import math
import numbers
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core_fuzzy import kernels as K
from core_fuzzy.errors import NonFiniteInputError, NumericalError, SpecError
from core_fuzzy.findings import reference_findings
from core_fuzzy.spec import ControllerSpec

_MISSING: Any = object()

# Numba's default threading layer must not run two parallel kernels at once.
_BATCH_LOCK = threading.Lock()


@dataclass(frozen=True)
class NoFireEvent:
    """No rule fired for ``count`` point(s); the fallback output was used."""

    controller: str
    count: int
    fallback: float
    point: tuple[float, ...] | None  # the inputs, for a single evaluation


@dataclass(frozen=True)
class RuleTrace:
    """One rule at one point: why it contributes what it does."""

    index: int  # 1-based
    text: str
    activation: float  # weight x joined antecedent degree (firing strength)
    normalized: float  # activation / sum of activations (0 when none fire)
    consequent: float  # the rule's output value z
    contribution: float  # normalized x consequent (weighted average) or activation x z (sum)


@dataclass(frozen=True)
class Trace:
    """The inference at one point, rule by rule."""

    controller: str
    inputs: dict[str, float]
    clipped: dict[str, float]
    memberships: dict[str, dict[str, float]]
    rules: list[RuleTrace]
    total_activation: float
    fired: bool
    output: float

    def top(self, n: int = 3) -> list[RuleTrace]:
        """The n rules with the largest activation."""
        return sorted(self.rules, key=lambda r: -r.activation)[:n]


@dataclass
class Stats:
    """Counts of reported events since the controller was compiled."""

    no_fire: int = 0
    listeners: list[Callable[[NoFireEvent], None]] = field(default_factory=list)


def pack(spec: ControllerSpec) -> tuple[np.ndarray, np.ndarray]:
    """Pack a spec into the kernels' (I, F) arrays; raises SpecError on dangling references."""
    problems = reference_findings(spec)
    if problems:
        raise SpecError(f"controller {spec.name!r}: " + " ".join(p.message for p in problems))
    n_in = len(spec.inputs)
    term_index: dict[tuple[str, str], int] = {}
    t_input: list[int] = []
    t_kind: list[int] = []
    t_poff: list[int] = []
    params: list[float] = []
    f_head = 1  # F[0] is the fallback
    lo = [v.range[0] for v in spec.inputs]
    hi = [v.range[1] for v in spec.inputs]
    n_rules = len(spec.rules)
    weights = [r.weight for r in spec.rules]
    cons: list[float] = []
    r_lin: list[int] = []
    out_terms = {t.name: t.consequent for t in spec.output.terms}
    for rule in spec.rules:
        c = out_terms[rule.then]
        if c.kind == "linear":
            cons += [*c.coefficients, c.constant]
            r_lin.append(1)
        else:
            cons += [0.0] * n_in + [c.value]
            r_lin.append(0)
    f_lo = f_head
    f_hi = f_lo + n_in
    f_w = f_hi + n_in
    f_cons = f_w + n_rules
    f_par = f_cons + len(cons)
    for i, var in enumerate(spec.inputs):
        for term in var.terms:
            term_index[(var.name, term.name)] = len(t_input)
            t_input.append(i)
            t_kind.append(term.mf.code)
            t_poff.append(f_par + len(params))
            params += term.mf.params()
    r_conn: list[int] = []
    r_ncl: list[int] = []
    r_cl0: list[int] = []
    c_term: list[int] = []
    c_neg: list[int] = []
    for rule in spec.rules:
        r_conn.append(K.CONN_AND if rule.connective == "and" else K.CONN_OR)
        r_cl0.append(len(c_term))
        r_ncl.append(len(rule.when))
        for clause in rule.when:
            c_term.append(term_index[(clause.input, clause.term)])
            c_neg.append(1 if clause.negated else 0)
    header = [0] * K.HEADER
    header[K.H_NIN] = n_in
    header[K.H_NTERM] = len(t_input)
    header[K.H_NRULE] = n_rules
    header[K.H_AND] = K.AND_PRODUCT if spec.and_method == "product" else K.AND_MIN
    header[K.H_OR] = K.OR_MAX if spec.or_method == "max" else K.OR_PROBOR
    header[K.H_DEFUZZ] = (K.DEFUZZ_WEIGHTED_AVERAGE if spec.defuzzifier == "weighted_average"
                          else K.DEFUZZ_WEIGHTED_SUM)
    body: list[int] = []
    for slot, section in ((K.H_T_INPUT, t_input), (K.H_T_KIND, t_kind), (K.H_T_POFF, t_poff),
                          (K.H_R_CONN, r_conn), (K.H_R_NCL, r_ncl), (K.H_R_CL0, r_cl0),
                          (K.H_R_LIN, r_lin), (K.H_C_TERM, c_term), (K.H_C_NEG, c_neg)):
        header[slot] = K.HEADER + len(body)
        body += section
    header[K.H_F_LO] = f_lo
    header[K.H_F_HI] = f_hi
    header[K.H_F_WEIGHT] = f_w
    header[K.H_F_CONS] = f_cons
    ints = np.array(header + body, dtype=np.int64)
    floats = np.array([spec.fallback_value(), *lo, *hi, *weights, *cons, *params],
                      dtype=np.float64)
    ints.setflags(write=False)
    floats.setflags(write=False)
    return ints, floats


class Controller:
    """A compiled TSK controller.

    ``evaluate(*inputs) -> float`` checks its inputs (NaN or infinity raise
    ``NonFiniteInputError``), clips them to their ranges, and reports a point where no rule
    fires (the spec's ``no_fire`` fallback is returned, ``stats.no_fire`` counts it and each
    listener is called). The arrays ``I`` and ``F`` and ``core_fuzzy.kernels.eval_status`` are
    the unchecked entry for compiled callers.
    """

    evaluate: Callable[..., float]

    def __init__(self, spec: ControllerSpec) -> None:
        self.spec = spec
        self.name = spec.name
        self.input_names: tuple[str, ...] = tuple(spec.input_names)
        self.output_name = spec.output.name
        self.I, self.F = pack(spec)
        self.stats = Stats()
        self._rule_text = [r.text(spec.output.name) for r in spec.rules]
        self.evaluate = self._make_fast_path()

    def __repr__(self) -> str:
        return (f"Controller({self.name!r}, inputs={list(self.input_names)}, "
                f"output={self.output_name!r}, rules={len(self.spec.rules)})")

    def __call__(self, *inputs: float) -> float:
        return self.evaluate(*inputs)

    @property
    def fallback(self) -> float:
        return float(self.F[K.F_FALLBACK])

    def on_no_fire(self, listener: Callable[[NoFireEvent], None]) -> None:
        """Call ``listener`` each time the fallback output is used."""
        self.stats.listeners.append(listener)

    def _make_fast_path(self) -> Callable[..., float]:
        n = len(self.input_names)
        ints, floats = self.I, self.F
        slow = self._slow
        arity = self._arity_error
        missing = _MISSING
        # y - y == 0 is False for NaN and +-inf alike: one comparison guards the fast path.
        if n == 1:
            k1 = K.eval_point1

            def evaluate(a: float = missing, *extra: float) -> float:  # type: ignore[assignment]
                if extra or a is missing:
                    raise arity((a, *extra))
                try:
                    y = k1(ints, floats, a)
                except TypeError:
                    return slow((a,))
                return y if y - y == 0.0 else slow((a,))
        elif n == 2:
            k2 = K.eval_point2

            def evaluate(a: float = missing, b: float = missing,  # type: ignore[assignment,misc]
                         *extra: float) -> float:
                if extra or b is missing:
                    raise arity((a, b, *extra))
                try:
                    y = k2(ints, floats, a, b)
                except TypeError:
                    return slow((a, b))
                return y if y - y == 0.0 else slow((a, b))
        elif n == 3:
            k3 = K.eval_point3

            def evaluate(a: float = missing, b: float = missing,  # type: ignore[assignment,misc]
                         c: float = missing, *extra: float) -> float:
                if extra or c is missing:
                    raise arity((a, b, c, *extra))
                try:
                    y = k3(ints, floats, a, b, c)
                except TypeError:
                    return slow((a, b, c))
                return y if y - y == 0.0 else slow((a, b, c))
        else:
            kn = K.eval_point_n

            def evaluate(*inputs: float) -> float:  # type: ignore[misc]
                if len(inputs) != n:
                    raise arity(inputs)
                y = kn(ints, floats, self._as_point(inputs))
                return y if y - y == 0.0 else slow(inputs)

        evaluate.__doc__ = (f"Output {self.output_name} of {self.name} for inputs "
                            f"{', '.join(self.input_names)}.")
        return evaluate

    def _arity_error(self, given: tuple[object, ...]) -> TypeError:
        count = sum(v is not _MISSING for v in given)
        n = len(self.input_names)
        return TypeError(f"controller {self.name!r} takes {n} inputs "
                         f"({', '.join(self.input_names)}), got {count}")

    def _bad_type(self, inputs: tuple[object, ...]) -> TypeError:
        for name, v in zip(self.input_names, inputs, strict=True):
            if not isinstance(v, numbers.Real):
                return TypeError(f"controller {self.name!r}: input {name!r} must be a number, "
                                 f"got {type(v).__name__} {v!r}")
        return TypeError(f"controller {self.name!r}: inputs must be numbers, got {inputs!r}")

    def _as_point(self, inputs: tuple[object, ...]) -> np.ndarray:
        if not all(isinstance(v, numbers.Real) for v in inputs):
            raise self._bad_type(inputs)
        x = np.empty(len(inputs), dtype=np.float64)
        for i, (name, v) in enumerate(zip(self.input_names, inputs, strict=True)):
            try:
                x[i] = float(v)  # type: ignore[arg-type]
            except OverflowError:
                raise NonFiniteInputError(self.name, name, math.inf) from None
        return x

    def _raise_nonfinite(self, x: np.ndarray) -> None:
        for name, v in zip(self.input_names, x, strict=True):
            if not np.isfinite(v):
                raise NonFiniteInputError(self.name, name, float(v))

    def _slow(self, inputs: tuple[float, ...]) -> float:
        x = self._as_point(inputs)
        y, status = K.eval_status(self.I, self.F, x)
        if status == K.STATUS_NONFINITE:
            self._raise_nonfinite(x)
        if status == K.STATUS_NO_FIRE:
            self._report(1, tuple(float(v) for v in x))
            return float(y)
        if not np.isfinite(y):
            raise NumericalError(f"controller {self.name!r}: output is {y} at inputs "
                                 f"{dict(zip(self.input_names, x.tolist(), strict=True))}")
        return float(y)

    def _report(self, count: int, point: tuple[float, ...] | None) -> None:
        self.stats.no_fire += count
        event = NoFireEvent(self.name, count, self.fallback, point)
        for listener in self.stats.listeners:
            listener(event)

    def evaluate_batch(self, *arrays: np.ndarray | float) -> np.ndarray:
        """Outputs for many points at once; the arrays broadcast against each other."""
        n = len(self.input_names)
        if len(arrays) != n:
            raise TypeError(f"controller {self.name!r} takes {n} input arrays "
                            f"({', '.join(self.input_names)}), got {len(arrays)}")
        raw = [np.asarray(a) for a in arrays]
        for name, a in zip(self.input_names, raw, strict=True):
            if a.dtype.kind not in "biuf":
                raise TypeError(f"controller {self.name!r}: input {name!r} must be numeric, "
                                f"got an array of {a.dtype}")
        try:
            cols = np.broadcast_arrays(*(a.astype(np.float64, copy=False) for a in raw))
        except (ValueError, TypeError) as exc:
            raise TypeError(f"controller {self.name!r}: input arrays must be numeric and "
                            f"broadcastable: {exc}") from None
        shape = cols[0].shape
        size = cols[0].size
        X: np.ndarray | tuple[np.ndarray, ...]
        same = [a.astype(np.float64, copy=False) for a in raw]
        if (all(a.shape == shape and a.flags.c_contiguous for a in same)
                and len({a.flags.writeable for a in same}) == 1):
            # The caller's arrays as they are (no broadcasting, no copy): a tuple for the kernel.
            X = tuple(a.reshape(-1) for a in same)
        else:
            X = np.empty((n, size), dtype=np.float64)
            for i, c in enumerate(cols):
                X[i] = c.ravel()
        out = np.empty(size, dtype=np.float64)
        status = np.empty(size, dtype=np.int8)
        if size:
            with _BATCH_LOCK:
                K.eval_batch(self.I, self.F, X, out, status)
        if size and status.max() != K.STATUS_OK:
            bad = np.flatnonzero(status == K.STATUS_NONFINITE)
            if bad.size:
                p = int(bad[0])
                where = np.unravel_index(p, shape) if shape else ()
                for name, col in zip(self.input_names, X, strict=True):
                    v = col[p]
                    if not np.isfinite(v):
                        label = f"{name}[{', '.join(map(str, where))}]" if shape else name
                        raise NonFiniteInputError(self.name, label, float(v))
            n_nofire = int(np.count_nonzero(status == K.STATUS_NO_FIRE))
            self._report(n_nofire, None)
        if not np.all(np.isfinite(out)):
            raise NumericalError(f"controller {self.name!r}: non-finite output from finite "
                                 "inputs (parameters overflow)")
        return out.reshape(shape)

    def trace(self, *inputs: float) -> Trace:
        """The inference at one point, rule by rule (same equations as ``evaluate``)."""
        n = len(self.input_names)
        if len(inputs) != n:
            raise TypeError(f"controller {self.name!r} takes {n} inputs "
                            f"({', '.join(self.input_names)}), got {len(inputs)}")
        x = self._as_point(inputs)
        n_terms = int(self.I[K.H_NTERM])
        n_rules = len(self.spec.rules)
        xc = np.empty(n)
        mu = np.empty(n_terms)
        act = np.empty(n_rules)
        z = np.empty(n_rules)
        y, status = K.trace_point(self.I, self.F, x, xc, mu, act, z)
        if status == K.STATUS_NONFINITE:
            self._raise_nonfinite(x)
        fired = status == K.STATUS_OK
        if fired and not np.isfinite(y):
            raise NumericalError(f"controller {self.name!r}: output is {y} at inputs "
                                 f"{dict(zip(self.input_names, x.tolist(), strict=True))}")
        if not fired:
            self._report(1, tuple(float(v) for v in x))
        total = float(act.sum())
        rules = []
        wsum = self.spec.defuzzifier == "weighted_sum"
        for r in range(n_rules):
            norm = float(act[r] / total) if total > 0 else 0.0
            rules.append(RuleTrace(
                index=r + 1, text=self._rule_text[r], activation=float(act[r]),
                normalized=norm, consequent=float(z[r]),
                contribution=float(act[r] * z[r]) if wsum else norm * float(z[r])))
        memberships: dict[str, dict[str, float]] = {}
        t = 0
        for var in self.spec.inputs:
            memberships[var.name] = {}
            for term in var.terms:
                memberships[var.name][term.name] = float(mu[t])
                t += 1
        return Trace(
            controller=self.name,
            inputs=dict(zip(self.input_names, map(float, x), strict=True)),
            clipped=dict(zip(self.input_names, map(float, xc), strict=True)),
            memberships=memberships, rules=rules, total_activation=total, fired=fired,
            output=float(y))


def compile_spec(spec: ControllerSpec) -> Controller:
    """Compile a spec into a controller (raises SpecError on dangling references)."""
    return Controller(spec)
